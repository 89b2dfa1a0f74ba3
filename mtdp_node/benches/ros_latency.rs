//! Observation in -> chunk out latency of the real `mtdp_node` binary over loopback DDS: a
//! ros2-client peer resets the node, publishes To = 2 observation steps and times publishing
//! the second one -> receiving the chunk (DDIM 10, randomly initialised networks; p50 / p99).
//!
//! `cargo bench -p mtdp_node --bench ros_latency -- [--models "dp_transformer mtdp"]
//! [--preset paper-image] [--reps 30] [--image]`
//!
//! Low-dim: checkpoints from `mtdp init --model <family> --preset <preset>`. `--image`: the
//! PushT image config instead (camera `image` 96x96 center-cropped to 84, ResNet-18 GroupNorm +
//! SpatialSoftmax(32) -> 64, agent_pos 2; network at the paper-image size).

#[path = "../tests/ros_common/mod.rs"]
mod ros_common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use candle_core::Device;
use msg_bridge::msg::sensor_msgs::Image;
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use mtdp::checkpoint::varmap_tensors;
use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::normalizer::{Affine, LinearNormalizer};
use mtdp::policy::Policy;
use mtdp::vision::{PoolHead, VisionConfig, VisionNorm};
use ros_common::*;

fn main() -> Result<()> {
    let (mut models, mut preset, mut reps, mut image) = (
        "dp_transformer mtdp".to_string(),
        "paper-image".to_string(),
        30usize,
        false,
    );
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| match args.next() {
            Some(v) => Ok(v),
            None => bail!("{name} needs a value"),
        };
        match a.as_str() {
            "--models" => models = value("--models")?,
            "--preset" => preset = value("--preset")?,
            "--reps" => match value("--reps")?.parse() {
                Ok(n) if n > 0 => reps = n,
                _ => bail!("--reps takes a positive number"),
            },
            "--image" => image = true,
            // `cargo bench` passes --bench to every bench binary
            "--bench" => {}
            other => {
                bail!("unknown argument {other} (expected --models, --preset, --reps N, --image)")
            }
        }
    }
    if image {
        image_config(&models, reps);
    } else {
        lowdim(&models, &preset, reps);
    }
    Ok(())
}

/// Low-dim observations at `preset`'s size: publish To = 2 joint states, time the second ->
/// the chunk.
fn lowdim(models: &str, preset: &str, reps: usize) {
    for (k, model) in models.split_whitespace().enumerate() {
        let dir = tmpdir(&format!("bench{k}"));
        let ckpt = make_checkpoint(&dir, model, preset);
        let cfg_dim = if preset == "paper-image" { 66 } else { 20 };
        let names: Vec<String> = (0..cfg_dim).map(|i| format!("q{i}")).collect();
        let p = dir.join("node.yaml");
        std::fs::write(
            &p,
            format!(
                "/**:\n  ros__parameters:\n    checkpoint: {}\n    sampler: ddim\n    num_inference_steps: 10\n    proprio_joint_names: [{}]\n    action_joint_names: [action_x, action_y]\n",
                ckpt.display(),
                names.join(", ")
            ),
        )
        .unwrap();
        let mut s = serve(domain_for(40 + k as u32), &p);
        let nm: Vec<&str> = names.iter().map(String::as_str).collect();
        let step = |v: u8| {
            s.js.publish(joints(now_ns(), &nm, &vec![f64::from(v) / 100.0; cfg_dim]))
                .unwrap()
        };
        let lat = measure(&mut s.peer, &s.chunks, reps, Duration::from_secs(10), step);
        let (p50, p99) = quantiles(&lat, reps, model);
        println!(
            "LATENCY {model} preset {preset} DDIM 10: obs in -> chunk out p50 {p50:.1} ms, p99 {p99:.1} ms ({} runs)",
            lat.len()
        );
    }
}

/// `reps` (+ 3 warm-up) rounds of: reset the node, `step(10)`, 100 ms, `step(20)`, wait up to
/// `timeout` for the chunk. Returns the milliseconds from the second step to the chunk, and each
/// chunk's point count, of the rounds after the warm-up.
fn measure(
    peer: &mut Peer,
    chunks: &Log<JointTrajectory>,
    reps: usize,
    timeout: Duration,
    step: impl Fn(u8),
) -> Vec<(f64, usize)> {
    let mut lat = Vec::new();
    for rep in 0..reps + 3 {
        let _: Option<TriggerResponse> = peer.call(
            "/mtdp_node/reset",
            "std_srvs",
            "Trigger",
            TriggerRequest::default(),
            Duration::from_secs(5),
        );
        let n0 = chunks.lock().len();
        step(10);
        std::thread::sleep(Duration::from_millis(100));
        let t = Instant::now();
        step(20);
        let end = t + timeout;
        while chunks.lock().len() == n0 && Instant::now() < end {
            std::thread::sleep(Duration::from_micros(200));
        }
        let got = chunks.lock().get(n0).map(|(at, c)| (*at, c.points.len()));
        if let (Some((at, points)), true) = (got, rep >= 3) {
            lat.push((at.duration_since(t).as_secs_f64() * 1e3, points));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    lat
}

/// p50 and p99 of the latencies (ms); at least half of the rounds must have given a chunk.
fn quantiles(lat: &[(f64, usize)], reps: usize, model: &str) -> (f64, f64) {
    let mut ms: Vec<f64> = lat.iter().map(|(t, _)| *t).collect();
    ms.sort_by(f64::total_cmp);
    assert!(
        !ms.is_empty() && ms.len() >= reps / 2,
        "{model}: only {} chunks",
        ms.len()
    );
    let q = |p: f64| ms[((p * ms.len() as f64).ceil() as usize).clamp(1, ms.len()) - 1];
    (q(0.5), q(0.99))
}

fn make_image_checkpoint(dir: &Path, model: &str) -> PathBuf {
    let mut cfg = mtdp::presets::policy_config("paper-image", model).unwrap();
    cfg.obs = ObsSpec {
        cameras: vec![CameraSpec {
            name: "image".into(),
            height: 96,
            width: 96,
            crop: Some((84, 84)),
            resize: None,
            resize_antialias: true,
            center_rounding: Default::default(),
        }],
        low_dim: vec![LowDimSpec {
            name: "agent_pos".into(),
            dim: 2,
        }],
        vision: Some(VisionConfig {
            norm: VisionNorm::GroupNorm,
            pool: PoolHead::SpatialSoftmax {
                num_keypoints: 32,
                out_dim: 64,
                temperature: 1.0,
            },
            share_rgb_model: false,
            width: 64,
            image_norm: Default::default(),
        }),
    };
    cfg.validate().unwrap();
    let dev = Device::Cpu;
    let mut norm = LinearNormalizer::default();
    norm.insert("action", Affine::identity(2, &dev).unwrap());
    norm.insert("agent_pos", Affine::identity(2, &dev).unwrap());
    let (policy, varmap) = Policy::init_trainable(cfg, norm, 0, &dev).unwrap();
    let p = dir.join(format!("pusht_image_{model}.safetensors"));
    policy
        .save(&p, varmap_tensors(&varmap).unwrap(), &BTreeMap::new())
        .unwrap();
    p
}

/// The PushT image config: publish To = 2 steps (rgb8 96x96 image + joint state), time the
/// second -> the chunk.
fn image_config(models: &str, reps: usize) {
    for (k, model) in models.split_whitespace().enumerate() {
        let dir = tmpdir(&format!("bench_img{k}"));
        let ckpt = make_image_checkpoint(&dir, model);
        let p = dir.join("node.yaml");
        std::fs::write(
            &p,
            format!(
                "/**:\n  ros__parameters:\n    checkpoint: {}\n    sampler: ddim\n    num_inference_steps: 10\n    image_topics: [/top/image_raw]\n    proprio_joint_names: [agent_x, agent_y]\n    action_joint_names: [action_x, action_y]\n",
                ckpt.display()
            ),
        )
        .unwrap();
        let mut s = serve(domain_for(60 + k as u32), &p);
        let img = s.peer.publisher::<Image>("/top/image_raw", best_effort(2));
        let step = |v: u8| {
            let t = now_ns();
            img.publish(image(t, 96, 96, v)).unwrap();
            s.js.publish(joints(t, &["agent_x", "agent_y"], &[100.0, 200.0]))
                .unwrap();
        };
        let lat = measure(&mut s.peer, &s.chunks, reps, Duration::from_secs(20), step);
        assert!(
            lat.iter().all(|(_, points)| *points == 8),
            "{model}: {lat:?}"
        );
        let (p50, p99) = quantiles(&lat, reps, model);
        let min = lat.iter().map(|(t, _)| *t).fold(f64::INFINITY, f64::min);
        println!(
            "LATENCY {model} image config (96x96 -> crop 84, ResNet-18 GN + SpatialSoftmax), DDIM 10: obs in -> chunk out p50 {p50:.1} ms, p99 {p99:.1} ms, min {min:.1} ms ({} runs)",
            lat.len()
        );
    }
}
