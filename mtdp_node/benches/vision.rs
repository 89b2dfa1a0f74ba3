//! Timings of the image encoder through candle (the reference path): ResNet-18 GN forward on
//! 84x84 at batch 1 and 2, a robomimic-like observation encoder (2 cameras 84x84 cropped to
//! 76, SpatialSoftmax 32 -> 64, To = 2 samples), and a training step of the trunk at batch 8
//! on 76x76 crops. Random weights (timing does not depend on them).
//!
//! `cargo bench -p mtdp_node --bench vision [-- --runs 40]`

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::vision::{ObsEncoder, PoolHead, ResNet18, VisionConfig, VisionNorm};

/// (median, min) milliseconds of `runs` calls after 5 warm-up calls.
fn time_ms(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    for _ in 0..5 {
        f()?;
    }
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = std::time::Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok((times[runs / 2], times[0]))
}

fn camera(name: &str, crop: Option<(usize, usize)>) -> CameraSpec {
    CameraSpec {
        name: name.into(),
        height: 84,
        width: 84,
        crop,
        resize: None,
        resize_antialias: true,
        center_rounding: Default::default(),
    }
}

fn main() -> Result<()> {
    let mut runs = 40usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--runs" => match args.next().and_then(|v| v.parse().ok()) {
                Some(n) if n > 0 => runs = n,
                _ => bail!("--runs takes a positive number"),
            },
            // `cargo bench` passes --bench to every bench binary
            "--bench" => {}
            other => bail!("unknown argument {other} (expected --runs N)"),
        }
    }
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let net = ResNet18::new(
        VisionNorm::GroupNorm,
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )?;
    for b in [1, 2] {
        let x = Tensor::rand(0f32, 1.0, (b, 3, 84, 84), &dev)?;
        let (med, min) = time_ms(runs, || {
            net.forward_t(&x, false)?.to_vec2::<f32>()?;
            Ok(())
        })?;
        println!("resnet18 GN 84x84 batch {b}: median {med:.2} ms, min {min:.2} ms");
    }

    let spec = ObsSpec {
        cameras: vec![
            camera("agentview_image", Some((76, 76))),
            camera("robot0_eye_in_hand_image", Some((76, 76))),
        ],
        low_dim: vec![LowDimSpec {
            name: "robot0_eef_pos".into(),
            dim: 5,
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
    let enc = ObsEncoder::new(
        &spec,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev),
    )?;
    let images: Vec<Tensor> = spec
        .cameras
        .iter()
        .map(|c| Tensor::rand(0f32, 1.0, (2, 3, c.height, c.width), &dev))
        .collect::<candle_core::Result<_>>()?;
    let low = Tensor::zeros((2, 5), DType::F32, &dev)?;
    let (med, min) = time_ms(runs, || {
        enc.forward_t(&images, Some(&low), false, None)?
            .to_vec2::<f32>()?;
        Ok(())
    })?;
    println!("obs encoder, 2 cameras 84->76, batch 2: median {med:.2} ms, min {min:.2} ms");

    let x = Tensor::rand(0f32, 1.0, (8, 3, 76, 76), &dev)?;
    let mut best = (f64::INFINITY, f64::INFINITY);
    for _ in 0..4 {
        let t = std::time::Instant::now();
        let y = net.forward_t(&x, true)?;
        let fwd = t.elapsed().as_secs_f64() * 1e3;
        let grads = y.sqr()?.mean_all()?.backward()?;
        let bwd = t.elapsed().as_secs_f64() * 1e3 - fwd;
        if grads.get(varmap.all_vars()[0].as_tensor()).is_none() {
            bail!("the backward pass gave no gradient for the trunk's first weight");
        }
        best = (best.0.min(fwd), best.1.min(bwd));
    }
    println!(
        "resnet18 GN train step, batch 8 at 76x76: forward {:.0} ms, backward {:.0} ms (best of 4)",
        best.0, best.1
    );
    Ok(())
}
