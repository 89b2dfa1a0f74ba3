//! The engine's image encoder (`mtdp::engine::resnet`) computes what candle autograd computes
//! through `mtdp::vision::ObsEncoder`: the ResNet-18 GroupNorm trunk at a narrow width, both
//! heads (SpatialSoftmax with a temperature, global average), one trunk per camera or one
//! shared, images of odd and unequal sizes, every weight random. The condition rows equal the
//! candle encoder's output and every parameter's gradient equals `loss.backward()`'s: f32
//! GEMM paths within 1e-4 relative per tensor (max abs difference over max(1, max |ref|)).
//!
//! The bf16 paths are held to the conditioning of the computation itself: at random weights
//! the trunk's gradients (GroupNorm over a few pixels in the last stages, ReLU and max-pool
//! switches) move by up to tens of percent when the weights move by one bf16 step, so a fixed
//! bound would either fail a correct kernel or pass a broken one. The test measures that
//! sensitivity (the exact f32 path with every weight and pixel scaled by `1 + u`, `u` uniform
//! in +-2^-8), and a bf16 path's error must stay within [`BF16_FACTOR`] times it per tensor
//! (a bf16 GEMM rounds its weights, activations and gradients: three such perturbations), and
//! within [`BF16_TOL`] where the sensitivity is smaller than that.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{rel, values};
use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::engine::gemm::{Isa, Precision};
use mtdp::engine::params::Layout;
use mtdp::engine::resnet::{CameraBatch, VisionNet, VisionTape};
use mtdp::policy::randn;
use mtdp::vision::{ObsEncoder, PoolHead, VisionConfig, VisionNorm};

/// The bf16 paths' bound where the computation is well conditioned (the condition rows, and
/// tensors whose measured sensitivity is below `BF16_TOL / BF16_FACTOR`).
const BF16_TOL: f32 = 5e-2;
/// A bf16 path's error over the measured bf16-step sensitivity, per tensor (seen: up to 3.0).
const BF16_FACTOR: f32 = 4.0;

fn spec(cameras: Vec<CameraSpec>, pool: PoolHead, share: bool, width: usize) -> ObsSpec {
    ObsSpec {
        cameras,
        low_dim: vec![LowDimSpec {
            name: "agent_pos".into(),
            dim: 3,
        }],
        vision: Some(VisionConfig {
            norm: VisionNorm::GroupNorm,
            pool,
            share_rgb_model: share,
            width,
            image_norm: Default::default(),
        }),
    }
}

/// (N, 3, H, W) in [0, 1] -> the trunk's input, channel-last and mapped by `2x - 1`.
fn nhwc(t: &Tensor) -> Vec<f32> {
    values(&t.affine(2.0, -1.0).unwrap().permute((0, 2, 3, 1)).unwrap())
}

fn check(name: &str, spec: &ObsSpec, n: usize, seed: u64) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = ObsEncoder::new(
        spec,
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("obs_encoder"),
    )
    .unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
    let vars = mtdp::checkpoint::varmap_vars(&vm).unwrap();
    // every weight random: norm scales around 1, shifts and the heads' biases around 0,
    // convolutions and linears at He scale (so activations neither vanish nor explode)
    for (k, v) in &vars {
        let r = randn(&mut rng, v.dims(), &dev).unwrap();
        let r = if v.rank() == 1 && k.ends_with(".weight") {
            r.affine(0.2, 1.0).unwrap()
        } else if v.rank() == 1 {
            (r * 0.2).unwrap()
        } else {
            let fan_in: usize = v.dims()[1..].iter().product();
            (r * (2.0 / fan_in as f64).sqrt()).unwrap()
        };
        v.set(&r).unwrap();
    }
    let images: Vec<Tensor> = spec
        .cameras
        .iter()
        .map(|c| {
            let r = randn(&mut rng, &[n, 3, c.height, c.width], &dev).unwrap();
            r.affine(0.25, 0.5).unwrap().clamp(0f32, 1f32).unwrap()
        })
        .collect();
    let low = randn(&mut rng, &[n, 3], &dev).unwrap();
    let out = enc.forward_t(&images, Some(&low), true, None).unwrap();
    let f = out.dim(1).unwrap();
    let r = randn(&mut rng, &[n, f], &dev).unwrap();
    let grads = (&out * &r).unwrap().sum_all().unwrap().backward().unwrap();

    let shapes: Vec<(String, Vec<usize>)> = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    let layout = Layout::new(shapes.iter().map(|(k, s)| (k.as_str(), s.as_slice())));
    let net = VisionNet::new(spec, &layout).unwrap().unwrap();
    assert_eq!(net.feature_dim(), f);
    let mut p = vec![0f32; layout.len()];
    for s in layout.slots() {
        p[s.range.clone()].copy_from_slice(&values(vars[&s.name].as_tensor()));
    }
    let pixels: Vec<Vec<f32>> = images.iter().map(nhwc).collect();
    let batches = camera_batches(&pixels, &spec.cameras);
    let (want_out, dcond, low) = (values(&out), values(&r), values(&low));
    // candle's gradient of every slot, in layout order
    let want: Vec<Vec<f32>> = layout
        .slots()
        .iter()
        .map(|s| values(grads.get(vars[&s.name].as_tensor()).unwrap()))
        .collect();
    // the sensitivity: how far the exact path's gradients move with weights and pixels off by
    // a bf16 step, the largest over three draws (one draw underestimates it)
    let mut sensitivity = vec![0f32; layout.slots().len()];
    for draw in 0..3u64 {
        let mut st = 0x9e37_79b9_7f4a_7c15u64 ^ draw;
        let mut jitter = |v: &mut f32| {
            st = st
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            let u = (st >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0;
            *v *= 1.0 + u / 256.0;
        };
        let mut pp = p.clone();
        pp.iter_mut().for_each(&mut jitter);
        let mut px = pixels.clone();
        px.iter_mut().flatten().for_each(&mut jitter);
        let cams = camera_batches(&px, &spec.cameras);
        let isa = Isa::best(Precision::F32).unwrap_or(Isa::Portable);
        let (mut tape, mut cond) = (VisionTape::default(), vec![]);
        let mut g = vec![0f32; layout.len()];
        net.forward(isa, &pp, &cams, &low, n, &mut cond, &mut tape)
            .unwrap();
        net.backward(isa, &pp, &dcond, &mut g, &mut tape).unwrap();
        for ((s, want), sens) in layout.slots().iter().zip(&want).zip(&mut sensitivity) {
            *sens = sens.max(rel(&g[s.range.clone()], want));
        }
    }
    let mut ran = vec![];
    for isa in Isa::available() {
        let tol = match isa.precision() {
            Precision::F32 => 1e-4,
            Precision::Bf16 => BF16_TOL,
        };
        let mut tape = VisionTape::default();
        let mut cond = vec![];
        let mut g = vec![0f32; layout.len()];
        // twice: the second pass reuses the tape's buffers and must give the same result
        for _ in 0..2 {
            g.iter_mut().for_each(|v| *v = 0.0);
            net.forward(isa, &p, &batches, &low, n, &mut cond, &mut tape)
                .unwrap();
            net.backward(isa, &p, &dcond, &mut g, &mut tape).unwrap();
        }
        let e = rel(&cond, &want_out);
        assert!(
            e < tol,
            "{name} [{}]: condition rows off by {e}",
            isa.name()
        );
        let mut worst = (0f32, String::new());
        for ((s, want), &sens) in layout.slots().iter().zip(&want).zip(&sensitivity) {
            let e = rel(&g[s.range.clone()], want);
            let tol = match isa.precision() {
                Precision::F32 => tol,
                Precision::Bf16 => tol.max(BF16_FACTOR * sens),
            };
            assert!(
                e < tol,
                "{name} [{}]: gradient of {} off by {e} (tolerance {tol}; a bf16-step \
                 perturbation of the exact path moves it by {sens})",
                isa.name(),
                s.name
            );
            if e > worst.0 {
                worst = (e, s.name.clone());
            }
        }
        ran.push(format!(
            "{} (worst {:.1e}, {})",
            isa.name(),
            worst.0,
            worst.1
        ));
    }
    eprintln!("{name}: {}", ran.join("; "));
}

/// One camera batch per camera of `cams` over its channel-last pixels.
fn camera_batches<'a>(pixels: &'a [Vec<f32>], cams: &[CameraSpec]) -> Vec<CameraBatch<'a>> {
    pixels
        .iter()
        .zip(cams)
        .map(|(px, c)| CameraBatch {
            pixels: px,
            h: c.height,
            w: c.width,
        })
        .collect()
}

#[test]
fn two_cameras_spatial_softmax_with_temperature() {
    let s = spec(
        vec![
            CameraSpec::new("agentview", 40, 40, None),
            CameraSpec::new("wrist", 48, 36, None),
        ],
        PoolHead::SpatialSoftmax {
            num_keypoints: 8,
            out_dim: 12,
            temperature: 0.7,
        },
        false,
        16,
    );
    check("two cameras, SpatialSoftmax", &s, 3, 1);
}

#[test]
fn shared_trunk_global_average_on_odd_sizes() {
    let s = spec(
        vec![
            CameraSpec::new("left", 37, 33, None),
            CameraSpec::new("right", 29, 45, None),
        ],
        PoolHead::GlobalAvg,
        true,
        16,
    );
    check("shared trunk, global average", &s, 2, 2);
}

#[test]
fn wider_trunk_single_camera() {
    let s = spec(
        vec![CameraSpec::new("image", 58, 58, None)],
        PoolHead::SpatialSoftmax {
            num_keypoints: 16,
            out_dim: 32,
            temperature: 1.0,
        },
        false,
        32,
    );
    check("width 32, 58x58", &s, 2, 3);
}
