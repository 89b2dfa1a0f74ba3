//! Latency benchmark on the image config: the real `mtdp_node` binary, PushT image checkpoint
//! (camera `image` 96x96 center-cropped to 84, ResNet-18 GroupNorm + SpatialSoftmax(32) -> 64,
//! agent_pos 2; network at the paper-image size, randomly initialised), DDIM 10 steps. A
//! ros2-client peer resets the node, publishes To = 2 steps (rgb8 96x96 image + joint state) and
//! times publishing the second step -> receiving the chunk.
//! `MTDP_BENCH_MODELS="dp_transformer mtdp" cargo test [--release] -p mtdp_node --test
//! ros_bench_image -- --ignored --nocapture`

mod ros_common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::Device;
use msg_bridge::msg::sensor_msgs::{Image, JointState};
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use mtdp::checkpoint::varmap_tensors;
use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::normalizer::{Affine, LinearNormalizer};
use mtdp::policy::Policy;
use mtdp::vision::{PoolHead, VisionConfig, VisionNorm};
use ros_common::*;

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

#[test]
#[ignore = "benchmark"]
fn ros_bench_image_latency() {
    let models =
        std::env::var("MTDP_BENCH_MODELS").unwrap_or_else(|_| "dp_transformer mtdp".into());
    let reps: usize = std::env::var("MTDP_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    for (k, model) in models.split_whitespace().enumerate() {
        let dir = std::env::temp_dir().join(format!("mtdp_bench_img_{}_{k}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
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
        let domain = domain_for(60 + k as u32);
        let mut child = Command::new(env!("CARGO_BIN_EXE_mtdp_node"))
            .args(["--ros-args", "--params-file"])
            .arg(&p)
            .env("ROS_DOMAIN_ID", domain.to_string())
            .env("ROS_LOCALHOST_ONLY", "1")
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut peer = Peer::new(domain);
        let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
        let img = peer.publisher::<Image>("/top/image_raw", best_effort(2));
        let js = peer.publisher::<JointState>("/joint_states", best_effort(10));
        let step = |v: u8| {
            let t = now_ns();
            img.publish(image(t, 96, 96, v)).unwrap();
            js.publish(joints(t, &["agent_x", "agent_y"], &[100.0, 200.0]))
                .unwrap();
        };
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
            let end = t + Duration::from_secs(20);
            while chunks.lock().len() == n0 && Instant::now() < end {
                std::thread::sleep(Duration::from_micros(200));
            }
            if let Some((at, c)) = chunks.lock().get(n0).cloned() {
                assert_eq!(c.points.len(), 8);
                if rep >= 3 {
                    lat.push(at.duration_since(t).as_secs_f64() * 1e3);
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = child.kill();
        let _ = child.wait();
        lat.sort_by(f64::total_cmp);
        assert!(lat.len() >= reps / 2, "{model}: only {} chunks", lat.len());
        let q = |p: f64| lat[((p * lat.len() as f64).ceil() as usize).clamp(1, lat.len()) - 1];
        println!(
            "LATENCY {model} image config (96x96 -> crop 84, ResNet-18 GN + SpatialSoftmax), DDIM 10: obs in -> chunk out p50 {:.1} ms, p99 {:.1} ms, min {:.1} ms ({} runs)",
            q(0.5),
            q(0.99),
            lat[0],
            lat.len()
        );
    }
}
