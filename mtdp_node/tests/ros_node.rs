//! The real `mtdp_node` binary serving a real (tiny, randomly initialised) checkpoint over
//! loopback DDS: a ros2-client peer publishes PushT low-dim joint states at 10 Hz.
//!
//! Checks: chunks of Ta points x action dim, finite, 1/rate apart, contiguous; parameters read
//! back through the rcl_interfaces services; `~/reset` clears the history. (Observation in ->
//! chunk out latency: `cargo bench -p mtdp_node --bench ros_latency`.)
//!
//! Checkpoints come from `mtdp init --model <family> --preset <preset>`.

mod ros_common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ros2_client::ParameterValue;

use msg_bridge::msg::sensor_msgs::JointState;
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use ros_common::*;

fn kp_names() -> Vec<String> {
    let mut v: Vec<String> = (0..9)
        .flat_map(|i| [format!("kp{i}_x"), format!("kp{i}_y")])
        .collect();
    v.extend(["agent_x".to_string(), "agent_y".to_string()]);
    v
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
