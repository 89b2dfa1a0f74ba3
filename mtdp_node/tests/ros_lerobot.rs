//! A LeRobot policy served over DDS: the `gn_shared_ddim` fixture (two cameras, shared
//! GroupNorm encoder, state, DDIM 10) imported with `mtdp import-lerobot`, served by the real
//! `mtdp_node` binary from a parameter file; a ros2-client peer publishes two patterned rgb8
//! frames per camera plus joint states. The first chunk equals `mtdp predict` on the same window
//! with the node's seed (within 1e-4), and differs from the prediction with another seed.

mod common;
mod ros_common;

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use msg_bridge::msg::diagnostic_msgs::DiagnosticArray;
use msg_bridge::msg::sensor_msgs::{Image, JointState};
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use ros_common::*;

const H: usize = 72;
const W: usize = 88;
const SEED: u64 = 7;
const STATE_NAMES: [&str; 5] = ["j0", "j1", "j2", "j3", "j4"];

/// A deterministic pattern per camera and step.
fn pixels(cam: usize, step: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(H * W * 3);
    for y in 0..H {
        for x in 0..W {
            for c in 0..3 {
                v.push(((x * 7 + y * 3 + c * 50 + cam * 91 + step * 37) % 256) as u8);
            }
        }
    }
    v
}

fn state(step: usize) -> Vec<f64> {
    // inside the fixture's statistics; dimension 3 is constant (0.25) in them
    let s = step as f64;
    vec![
        1.0 + 0.3 * s,
        -0.8 + 0.1 * s,
        0.2 - 0.4 * s,
        0.25,
        -1.0 + 0.5 * s,
    ]
}

fn mtdp(args: &[&std::ffi::OsStr]) {
    common::succeeded(&common::run_mtdp(args), "mtdp");
}

/// `mtdp predict` with `seed` on the two published steps: the executed actions (Ta, A).
fn predict(dir: &Path, ckpt: &Path, seed: u64) -> Vec<Vec<f32>> {
    let dev = Device::Cpu;
    let mut ts: HashMap<String, Tensor> = HashMap::new();
    for (cam, name) in ["top", "wrist"].iter().enumerate() {
        let mut frames = Vec::new();
        for step in 0..2 {
            let hwc: Vec<f32> = pixels(cam, step)
                .iter()
                .map(|b| *b as f32 / 255.0)
                .collect();
            let t = Tensor::from_vec(hwc, (H, W, 3), &dev)
                .unwrap()
                .permute((2, 0, 1))
                .unwrap();
            frames.push(t);
        }
        ts.insert(
            name.to_string(),
            Tensor::stack(&frames, 0).unwrap().unsqueeze(0).unwrap(),
        );
    }
    let obs: Vec<f32> = (0..2).flat_map(state).map(|v| v as f32).collect();
    ts.insert(
        "obs".into(),
        Tensor::from_vec(obs, (1, 2, 5), &dev).unwrap(),
    );
    let input = dir.join(format!("in_{seed}.safetensors"));
    let output = dir.join(format!("out_{seed}.safetensors"));
    candle_core::safetensors::save(&ts, &input).unwrap();
    mtdp(&[
        "predict".as_ref(),
        ckpt.as_os_str(),
        "--input".as_ref(),
        input.as_os_str(),
        "--output".as_ref(),
        output.as_os_str(),
        "--seed".as_ref(),
        seed.to_string().as_ref(),
    ]);
    let out = candle_core::safetensors::load(&output, &dev).unwrap();
    out["action"].get(0).unwrap().to_vec2::<f32>().unwrap()
}

fn max_diff(chunk: &JointTrajectory, want: &[Vec<f32>]) -> f64 {
    assert_eq!(chunk.points.len(), want.len(), "chunk length");
    chunk
        .points
        .iter()
        .zip(want)
        .flat_map(|(p, w)| {
            p.positions
                .iter()
                .zip(w)
                .map(|(a, b)| (a - *b as f64).abs())
        })
        .fold(0.0, f64::max)
}

#[test]
fn ros_node_serves_an_imported_lerobot_policy() {
    let dir = common::unpacked_fixture_dir("lerobot/gn_shared_ddim");
    let ckpt = dir.join("imported.safetensors");
    mtdp(&[
        "import-lerobot".as_ref(),
        dir.as_os_str(),
        "-o".as_ref(),
        ckpt.as_os_str(),
    ]);
    let params = dir.join("node.yaml");
    std::fs::write(
        &params,
        format!(
            "/**:\n  ros__parameters:\n    checkpoint: {}\n    seed: {SEED}\n    control_rate_hz: 10.0\n    obs_max_age_s: 5.0\n    image_topics: [/top/image_raw, /wrist/image_raw]\n    proprio_joint_names: [{}]\n    action_joint_names: [a0, a1, a2]\n",
            ckpt.display(),
            STATE_NAMES.join(", ")
        ),
    )
    .unwrap();
    let domain = domain_for(80);
    let _node = spawn_node_binary(domain, &params);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let diags = peer.collect::<DiagnosticArray>("/diagnostics", reliable(10));
    let cams = [
        peer.publisher::<Image>("/top/image_raw", best_effort(2)),
        peer.publisher::<Image>("/wrist/image_raw", best_effort(2)),
    ];
    let js = peer.publisher::<JointState>("/joint_states", best_effort(10));
    // the node is up and matched once its diagnostics arrive
    let t0 = Instant::now();
    while diags.lock().is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no /diagnostics from the node"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(1000));
    let start = Instant::now();
    let base = now_ns();
    for step in 0..2 {
        let stamp = base + step as i64 * 100_000_000;
        for (cam, p) in cams.iter().enumerate() {
            let mut img = image(stamp, W as u32, H as u32, 0);
            img.data = pixels(cam, step);
            p.publish(img).unwrap();
        }
        js.publish(joints(stamp, &STATE_NAMES, &state(step)))
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    let t1 = Instant::now();
    let first = loop {
        if let Some(c) = chunks_after(&chunks, start).into_iter().next() {
            break c;
        }
        assert!(
            t1.elapsed() < Duration::from_secs(30),
            "no chunk from the node"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let same = max_diff(&first, &predict(&dir, &ckpt, SEED));
    eprintln!("node chunk vs mtdp predict (seed {SEED}): max abs diff {same:e}");
    assert!(same <= 1e-4, "node and mtdp predict differ by {same}");
    let other = max_diff(&first, &predict(&dir, &ckpt, SEED + 1));
    assert!(other > 1e-3, "another seed gave the same chunk ({other})");
    let _ = std::fs::remove_dir_all(&dir);
}
