//! Timings of the image encoder through candle (the reference path) and, beside each, on the
//! engine's kernels (`mtdp::fast::vision` at inference, `mtdp::engine::resnet` in training):
//! ResNet-18 GN forward on 84x84 at batch 1 and 2, a robomimic-like observation encoder (2
//! cameras 84x84 cropped to 76, SpatialSoftmax 32 -> 64, To = 2 samples), and a training step
//! of the trunk at batch 8 on 76x76 crops. Random weights (timing does not depend on them).
//!
//! `cargo bench -p mtdp_node --bench vision [-- --runs 40]`

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::engine::gemm::{Isa, Precision};
use mtdp::engine::params::Layout;
use mtdp::engine::resnet::{CameraBatch, VisionNet, VisionTape};
use mtdp::fast::vision::FastVision;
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
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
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
    let single = ObsSpec {
        cameras: vec![camera("image", None)],
        low_dim: vec![],
        vision: Some(VisionConfig::default()),
    };
    for b in [1, 2] {
        let (med, min) = engine_encode_ms(&single, b, threads, runs)?;
        println!("  engine ({threads} threads): median {med:.2} ms, min {min:.2} ms (batch {b})");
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
    let (med, min) = engine_encode_ms(&spec, 2, threads, runs)?;
    println!("  engine ({threads} threads): median {med:.2} ms, min {min:.2} ms");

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
    let (fwd, bwd) = engine_train_ms(&dev)?;
    println!("  engine (1 thread, f32): forward {fwd:.0} ms, backward {bwd:.0} ms (best of 4)");
    Ok(())
}

/// The engine's image encoder of `spec` at batch `b` (center crops included, as candle's
/// timing includes them).
fn engine_encode_ms(spec: &ObsSpec, b: usize, threads: usize, runs: usize) -> Result<(f64, f64)> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = ObsEncoder::new(
        spec,
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("obs_encoder"),
    )?;
    let tensors = mtdp::checkpoint::varmap_tensors(&vm)?;
    let Some(fv) = FastVision::new(spec, &tensors, threads)? else {
        bail!("no engine image encoder for this spec");
    };
    let images: Vec<Tensor> = spec
        .cameras
        .iter()
        .map(|c| Tensor::rand(0f32, 1.0, (b, 3, c.height, c.width), &dev))
        .collect::<candle_core::Result<_>>()?;
    let low = (spec.low_dim_total() > 0)
        .then(|| Tensor::zeros((b, spec.low_dim_total()), DType::F32, &dev))
        .transpose()?;
    time_ms(runs, || {
        let xs = enc.preprocess_cameras(&images, false, None)?;
        fv.encode(&xs, low.as_ref(), b)?;
        Ok(())
    })
}

/// (forward, backward) ms of the engine's trunk at batch 8 on 76x76, best of 4.
fn engine_train_ms(dev: &Device) -> Result<(f64, f64)> {
    let mut cam = camera("image", None);
    (cam.height, cam.width) = (76, 76);
    let spec = ObsSpec {
        cameras: vec![cam],
        low_dim: vec![],
        vision: Some(VisionConfig::default()),
    };
    let vm = VarMap::new();
    ObsEncoder::new(
        &spec,
        VarBuilder::from_varmap(&vm, DType::F32, dev).pp("obs_encoder"),
    )?;
    let tensors = mtdp::checkpoint::varmap_tensors(&vm)?;
    let shapes: Vec<(String, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    let layout = Layout::new(shapes.iter().map(|(k, s)| (k.as_str(), s.as_slice())));
    let Some(net) = VisionNet::new(&spec, &layout)? else {
        bail!("no engine image encoder");
    };
    let mut p = vec![0f32; layout.len()];
    for s in layout.slots() {
        p[s.range.clone()].copy_from_slice(&tensors[&s.name].flatten_all()?.to_vec1::<f32>()?);
    }
    let isa = Isa::best(Precision::F32).unwrap_or(Isa::Portable);
    let x = Tensor::rand(0f32, 1.0, (8, 76, 76, 3), dev)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let cams = [CameraBatch {
        pixels: &x,
        h: 76,
        w: 76,
    }];
    let (mut tape, mut cond) = (VisionTape::default(), vec![]);
    let mut g = vec![0f32; layout.len()];
    let mut best = (f64::INFINITY, f64::INFINITY);
    for _ in 0..4 {
        let t = std::time::Instant::now();
        net.forward(isa, &p, &cams, &[], 8, &mut cond, &mut tape)?;
        let fwd = t.elapsed().as_secs_f64() * 1e3;
        let dcond: Vec<f32> = cond.iter().map(|v| 2.0 * v / cond.len() as f32).collect();
        net.backward(isa, &p, &dcond, &mut g, &mut tape)?;
        let bwd = t.elapsed().as_secs_f64() * 1e3 - fwd;
        best = (best.0.min(fwd), best.1.min(bwd));
    }
    Ok(best)
}
