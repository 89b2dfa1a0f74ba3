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
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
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
