//! The real `mtdp_node` binary serving a real (tiny, randomly initialised) checkpoint over
//! loopback DDS: a ros2-client peer publishes PushT low-dim joint states at 10 Hz.
//!
//! Checks: chunks of Ta points x action dim, finite, 1/rate apart, contiguous; parameters read
//! back through the rcl_interfaces services; `~/reset` clears the history; the latency
//! benchmark (ignored by default, see the function) measures observation in -> chunk out.
//!
//! Checkpoints come from `mtdp init --model <family> --preset <preset>`.

mod ros_common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use ros2_client::ParameterValue;

use msg_bridge::msg::sensor_msgs::JointState;
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use ros_common::*;

fn kp_names() -> Vec<String> {
    let mut v: Vec<String> = (0..9)
        .flat_map(|i| [format!("kp{i}_x"), format!("kp{i}_y")])
        .collect();
    v.extend(["agent_x".to_string(), "agent_y".to_string()]);
    v
}

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mtdp_ros_node_{}_{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `mtdp init --model <model> --preset <preset>` into `dir`.
fn make_checkpoint(dir: &Path, model: &str, preset: &str) -> PathBuf {
    let p = dir.join(format!("{}_{preset}.safetensors", model.replace(':', "_")));
    let out = Command::new(env!("CARGO_BIN_EXE_mtdp"))
        .args([
            "init", "--model", model, "--preset", preset, "--seed", "0", "--output",
        ])
        .arg(&p)
        .output()
        .expect("run mtdp init");
    assert!(
        out.status.success(),
        "mtdp init failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    p
}

/// A node serving `params` on `domain`, and the test's peer there with what every test here
/// starts from: the action chunks it receives and a `/joint_states` publisher.
struct Served {
    peer: Peer,
    chunks: Log<JointTrajectory>,
    js: ros2_client::Publisher<JointState>,
    /// Last: fields drop in order, so the node is stopped after the peer is gone.
    _node: NodeProc,
}

fn serve(domain: u16, params: &Path) -> Served {
    let node = spawn_node_binary(domain, params);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let js = peer.publisher::<JointState>("/joint_states", best_effort(10));
    Served {
        peer,
        chunks,
        js,
        _node: node,
    }
}

fn write_params(dir: &Path, ckpt: &Path, extra: &str) -> PathBuf {
    let p = dir.join("node.yaml");
    let names = kp_names().join(", ");
    std::fs::write(
        &p,
        format!(
            "/**:\n  ros__parameters:\n    checkpoint: {}\n    sampler: ddim\n    num_inference_steps: 10\n    control_rate_hz: 10.0\n    proprio_joint_names: [{names}]\n    action_joint_names: [action_x, action_y]\n{extra}",
            ckpt.display()
        ),
    )
    .unwrap();
    p
}

/// A PushT-like state: 20 values, with `i` moving the agent.
fn state(i: usize) -> Vec<f64> {
    (0..20).map(|k| 100.0 + k as f64 + i as f64).collect()
}

fn publish_steps(js: &ros2_client::Publisher<JointState>, from: usize, n: usize) {
    let names: Vec<String> = kp_names();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    for i in from..from + n {
        js.publish(joints(now_ns(), &names, &state(i))).unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn ros_node_serves_a_real_checkpoint() {
    let dir = tmpdir("serve");
    let ckpt = make_checkpoint(&dir, "mtdp", "tiny");
    // large obs_max_age_s so that, without the reset, one fresh step would complete a window
    let params = write_params(&dir, &ckpt, "    obs_max_age_s: 5.0\n");
    let mut s = serve(domain_for(20), &params);

    let t0 = Instant::now();
    publish_steps(&s.js, 0, 40);
    let got = chunks_after(&s.chunks, t0);
    // 4 s of observations, chunks of Ta = 8 steps = 0.8 s
    assert!(got.len() >= 3, "{} chunks", got.len());
    for c in &got {
        assert_eq!(c.joint_names, vec!["action_x", "action_y"]);
        assert_eq!(c.points.len(), 8);
        for (i, p) in c.points.iter().enumerate() {
            assert_eq!(p.positions.len(), 2);
            assert!(p.positions.iter().all(|v| v.is_finite()));
            assert!((p.time_from_start.as_secs_f64() - i as f64 * 0.1).abs() < 1e-9);
        }
    }
    for w in got.windows(2) {
        let dt = w[1].header.stamp.as_secs_f64() - w[0].header.stamp.as_secs_f64();
        assert!(dt > 0.8 - 1e-6, "chunks overlap ({dt} s apart)");
    }
    let contiguous = got
        .windows(2)
        .filter(|w| {
            (w[1].header.stamp.as_secs_f64() - w[0].header.stamp.as_secs_f64() - 0.8).abs() < 1e-6
        })
        .count();
    assert!(
        contiguous >= got.len() - 2,
        "{contiguous} of {} contiguous",
        got.len() - 1
    );

    // parameters through the rcl_interfaces services
    let vals = s.peer.get_parameters(
        "/mtdp_node",
        &[
            "checkpoint",
            "sampler",
            "num_inference_steps",
            "n_action_steps",
            "control_rate_hz",
            "proprio_topic",
            "action_topic",
        ],
    );
    assert_eq!(
        vals,
        vec![
            ParameterValue::String(ckpt.display().to_string()),
            ParameterValue::String("ddim".into()),
            ParameterValue::Integer(10),
            ParameterValue::Integer(8),
            ParameterValue::Double(10.0),
            ParameterValue::String("joint_states".into()),
            ParameterValue::String("~/action_chunk".into()),
        ]
    );

    // reset: after it, one fresh step is not enough (To = 2), the second one is
    std::thread::sleep(Duration::from_millis(1000)); // the last chunk runs out
    let r: TriggerResponse = s
        .peer
        .call(
            "/mtdp_node/reset",
            "std_srvs",
            "Trigger",
            TriggerRequest::default(),
            Duration::from_secs(5),
        )
        .expect("reset answered");
    assert!(r.success);
    let t_reset = Instant::now();
    publish_steps(&s.js, 100, 1);
    std::thread::sleep(Duration::from_millis(400));
    assert!(
        chunks_after(&s.chunks, t_reset).is_empty(),
        "a chunk from one fresh observation"
    );
    publish_steps(&s.js, 101, 1);
    std::thread::sleep(Duration::from_millis(700));
    assert!(
        !chunks_after(&s.chunks, t_reset).is_empty(),
        "no chunk after two fresh observations"
    );
}

/// A UNet-family checkpoint (MUDP) served on the fast path with half-precision weights and one
/// thread, selected by the parameter file; the parameters report what was chosen.
#[test]
fn ros_node_serves_mudp_with_half_precision_weights() {
    let dir = tmpdir("mudp_f16");
    let ckpt = make_checkpoint(&dir, "mudp", "tiny");
    let params = write_params(&dir, &ckpt, "    weights: f16\n    threads: 1\n");
    let mut s = serve(domain_for(23), &params);
    let t0 = Instant::now();
    publish_steps(&s.js, 0, 30);
    let got = chunks_after(&s.chunks, t0);
    assert!(got.len() >= 2, "{} chunks", got.len());
    for c in &got {
        assert_eq!(c.points.len(), 8);
        assert!(c
            .points
            .iter()
            .all(|p| p.positions.len() == 2 && p.positions.iter().all(|v| v.is_finite())));
    }
    let vals = s.peer.get_parameters("/mtdp_node", &["weights", "threads"]);
    assert_eq!(
        vals,
        vec![
            ParameterValue::String("f16".into()),
            ParameterValue::Integer(1)
        ]
    );
}

/// Observation in -> chunk out, end to end over DDS: reset, publish To = 2 steps, time from
/// publishing the second to receiving the chunk; repeated. Prints p50 / p99.
/// `MTDP_BENCH_MODELS="dp_transformer mtdp" MTDP_BENCH_PRESET=paper-image cargo test -p
/// mtdp_node --test ros_node -- --ignored --nocapture` (release builds: add `--release`).
#[test]
#[ignore = "benchmark"]
fn ros_node_latency_benchmark() {
    let models =
        std::env::var("MTDP_BENCH_MODELS").unwrap_or_else(|_| "dp_transformer mtdp".into());
    let preset = std::env::var("MTDP_BENCH_PRESET").unwrap_or_else(|_| "paper-image".into());
    let reps: usize = std::env::var("MTDP_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    for (k, model) in models.split_whitespace().enumerate() {
        let dir = tmpdir(&format!("bench{k}"));
        let ckpt = make_checkpoint(&dir, model, &preset);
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
        let mut lat = Vec::new();
        for rep in 0..reps + 3 {
            let _: Option<TriggerResponse> = s.peer.call(
                "/mtdp_node/reset",
                "std_srvs",
                "Trigger",
                TriggerRequest::default(),
                Duration::from_secs(5),
            );
            let n0 = s.chunks.lock().len();
            s.js.publish(joints(now_ns(), &nm, &vec![0.1; cfg_dim]))
                .unwrap();
            std::thread::sleep(Duration::from_millis(100));
            let t = Instant::now();
            s.js.publish(joints(now_ns(), &nm, &vec![0.2; cfg_dim]))
                .unwrap();
            let end = t + Duration::from_secs(10);
            while s.chunks.lock().len() == n0 && Instant::now() < end {
                std::thread::sleep(Duration::from_micros(200));
            }
            let got = s.chunks.lock().get(n0).map(|(at, _)| *at);
            if let Some(at) = got {
                if rep >= 3 {
                    lat.push(at.duration_since(t).as_secs_f64() * 1e3);
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        lat.sort_by(f64::total_cmp);
        assert!(lat.len() >= reps / 2, "{model}: only {} chunks", lat.len());
        let q = |p: f64| lat[((p * lat.len() as f64).ceil() as usize).clamp(1, lat.len()) - 1];
        println!(
            "LATENCY {model} preset {preset} DDIM 10: obs in -> chunk out p50 {:.1} ms, p99 {:.1} ms ({} runs)",
            q(0.5),
            q(0.99),
            lat.len()
        );
    }
}
