//! The batch-1 fast path (`mtdp::fast`) computes what the candle modules compute: every
//! family and variant (the transformers causal or not, with an MLP or a transformer condition
//! encoder; the UNets with FiLM scale + bias or bias only), with every weight random (so that
//! zero-initialised gates and projections do not hide mistakes), on one forward and on whole
//! DDPM / DDIM chunks, with one and with two threads; and half-precision weights stay within
//! their stated error.

mod common;

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use common::max_abs_slice;
use mtdp::config::PolicyConfig;
use mtdp::diffusion::{SamplerKind, SamplerSpec, TimestepSpacing};
use mtdp::fast::{FastOptions, WeightPrecision};
use mtdp::model::ModelConfig;
use mtdp::normalizer::{Affine, LinearNormalizer};
use mtdp::policy::{randn, Policy, PredictOptions};

/// A policy of `cfg` with every weight drawn from N(0, 0.1^2) (biases included).
fn random_policy(cfg: PolicyConfig, seed: u64, threads: usize) -> Policy {
    random_policy_with(cfg, seed, fast_opts(threads, WeightPrecision::F32))
}

fn fast_opts(threads: usize, weights: WeightPrecision) -> FastOptions {
    FastOptions {
        threads,
        weights,
        ..Default::default()
    }
}

fn random_policy_with(cfg: PolicyConfig, seed: u64, fast: FastOptions) -> Policy {
    let dev = Device::Cpu;
    let mut norm = LinearNormalizer::default();
    norm.insert("action", Affine::identity(cfg.action_dim, &dev).unwrap());
    for l in &cfg.obs.low_dim {
        norm.insert(l.name.clone(), Affine::identity(l.dim, &dev).unwrap());
    }
    let (p, vm) = Policy::init_trainable(cfg.clone(), norm.clone(), seed, &dev).unwrap();
    drop(p);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed + 1);
    let mut weights = BTreeMap::new();
    for (name, t) in mtdp::checkpoint::varmap_tensors(&vm).unwrap() {
        let r = (randn(&mut rng, t.dims(), &dev).unwrap() * 0.1).unwrap();
        weights.insert(name, r);
    }
    let mut policy = Policy::from_tensors(cfg, weights, norm, &dev).unwrap();
    assert!(policy.enable_fast_path(Some(fast)).unwrap());
    policy
}

fn configs() -> Vec<(String, PolicyConfig)> {
    let mut out = vec![];
    for model in [
        "dp_transformer",
        "mtdp:m_self_attention",
        "mtdp:m_cross_attention",
        "mtdp:dit_self_attention",
        "mtdp:dit_cross_attention",
        "dp_dit",
        "dp_unet",
        "mudp",
    ] {
        let cfg = mtdp::presets::policy_config("tiny", model).unwrap();
        out.push((model.to_string(), cfg.clone()));
        let mut nc = cfg.clone();
        match &mut nc.model {
            ModelConfig::DpTransformer(c) => {
                c.causal_attn = false;
                c.n_cond_layers = 2;
            }
            ModelConfig::Mtdp(c) => {
                c.causal_attn = false;
                c.n_cond_layers = 2;
            }
            ModelConfig::DpUnet(c) => {
                c.cond_predict_scale = false;
                out.push((format!("{model} (FiLM bias only)"), nc));
                // three levels (two down- and two up-samplings) and the paper's kernel 5
                let mut deep = cfg.clone();
                if let ModelConfig::DpUnet(c) = &mut deep.model {
                    c.down_dims = vec![8, 16, 32];
                    c.kernel_size = 5;
                }
                out.push((format!("{model} (3 levels, kernel 5)"), deep));
                continue;
            }
            ModelConfig::Mudp(c) => {
                c.unet.cond_predict_scale = false;
                out.push((format!("{model} (FiLM bias only)"), nc));
                continue;
            }
            _ => continue,
        }
        out.push((format!("{model} (non-causal, 2 encoder layers)"), nc));
    }
    out
}

#[test]
fn fast_forward_matches_candle_for_every_family() {
    let dev = Device::Cpu;
    for (name, cfg) in configs() {
        for threads in [1, 2] {
            let policy = random_policy(cfg.clone(), 7, threads);
            let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
            let cond = randn(&mut rng, &[1, cfg.n_obs_steps, cfg.obs.feature_dim()], &dev).unwrap();
            let cond_v = cond.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let fast = policy.fast_model().expect("fast path");
            let mut session = fast.session(Some(&cond_v)).unwrap();
            // Several steps in one session: the per-chunk caches must not go stale.
            for t in [99u32, 50, 0] {
                let x = randn(&mut rng, &[1, cfg.horizon, cfg.action_dim], &dev).unwrap();
                let want = policy
                    .model()
                    .forward(&x, &Tensor::new(&[t as f32], &dev).unwrap(), Some(&cond))
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let mut got = vec![0f32; want.len()];
                let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                session.forward(&xv, t as f32, &mut got).unwrap();
                let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
                let err = max_abs_slice(&got, &want);
                assert!(
                    err <= 2e-5 * scale,
                    "{name}, {threads} thread(s), t={t}: max abs error {err} (output scale {scale})"
                );
            }
        }
    }
}

#[test]
fn fast_chunks_match_candle_chunks() {
    let dev = Device::Cpu;
    for (name, cfg) in configs() {
        let mut policy = random_policy(cfg.clone(), 11, 2);
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(5);
        let cond = randn(&mut rng, &[1, cfg.n_obs_steps, cfg.obs.feature_dim()], &dev).unwrap();
        for (kind, steps) in [(SamplerKind::Ddpm, 100), (SamplerKind::Ddim, 10)] {
            let opts = PredictOptions {
                sampler: Some(SamplerSpec {
                    kind,
                    num_inference_steps: steps,
                    timestep_spacing: TimestepSpacing::Leading,
                    eta: 0.0,
                }),
                seed: 9,
                init_noise: None,
                step_noises: None,
            };
            let fast = policy.sample_actions(&cond, &opts).unwrap().action_pred;
            policy.disable_fast_path();
            let slow = policy.sample_actions(&cond, &opts).unwrap().action_pred;
            assert!(policy
                .enable_fast_path(Some(fast_opts(2, WeightPrecision::F32)))
                .unwrap());
            let a = fast.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = slow.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let err = max_abs_slice(&a, &b);
            assert!(
                err <= 1e-4,
                "{name} {kind:?} {steps}: chunks differ by {err}"
            );
        }
    }
}

#[test]
fn fast_session_rejects_wrong_sizes() {
    let cfg = mtdp::presets::policy_config("tiny", "mtdp").unwrap();
    let policy = random_policy(cfg.clone(), 1, 1);
    let fast = policy.fast_model().unwrap();
    let err = fast
        .session(Some(&[0.0; 3]))
        .err()
        .expect("short cond must fail");
    assert!(err.to_string().contains("cond has 3 values"), "{err}");
    let cond = vec![0.0; cfg.n_obs_steps * cfg.obs.feature_dim()];
    let mut s = fast.session(Some(&cond)).unwrap();
    let mut out = vec![0.0; cfg.horizon * cfg.action_dim];
    let err = s
        .forward(&[0.0; 5], 10.0, &mut out)
        .expect_err("short sample must fail");
    assert!(err.to_string().contains("sample has 5 values"), "{err}");
}

/// Half-precision weights: each weight is rounded to 11 significant bits, so a forward is
/// within a few 1e-3 of the f32 result (relative to the output scale), and a whole DDIM chunk,
/// which clips and rescales at every step, stays within 1e-2 of it.
#[test]
fn half_precision_weights_stay_close() {
    let dev = Device::Cpu;
    for model in ["dp_transformer", "mtdp", "dp_unet", "mudp"] {
        let cfg = mtdp::presets::policy_config("tiny", model).unwrap();
        let mut policy = random_policy_with(cfg.clone(), 21, fast_opts(2, WeightPrecision::F16));
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(4);
        let cond = randn(&mut rng, &[1, cfg.n_obs_steps, cfg.obs.feature_dim()], &dev).unwrap();
        let cond_v = cond.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let x = randn(&mut rng, &[1, cfg.horizon, cfg.action_dim], &dev).unwrap();
        let t = Tensor::new(&[40f32], &dev).unwrap();
        let want = policy.model().forward(&x, &t, Some(&cond)).unwrap();
        let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut got = vec![0f32; want.len()];
        let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let fast = policy.fast_model().unwrap();
        fast.session(Some(&cond_v))
            .unwrap()
            .forward(&xv, 40.0, &mut got)
            .unwrap();
        let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = max_abs_slice(&got, &want);
        assert!(
            err <= 5e-3 * scale,
            "{model}: f16 forward error {err} (scale {scale})"
        );
        assert!(
            err > 0.0,
            "{model}: f16 weights gave the f32 result exactly: not in use?"
        );
        let po = PredictOptions {
            sampler: Some(SamplerSpec {
                kind: SamplerKind::Ddim,
                num_inference_steps: 10,
                timestep_spacing: TimestepSpacing::Leading,
                eta: 0.0,
            }),
            seed: 3,
            init_noise: None,
            step_noises: None,
        };
        let a = policy.sample_actions(&cond, &po).unwrap().action_pred;
        policy.disable_fast_path();
        let b = policy.sample_actions(&cond, &po).unwrap().action_pred;
        let err = max_abs_slice(
            &a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            &b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert!(err <= 1e-2, "{model}: f16 DDIM 10 chunk differs by {err}");
    }
}

#[test]
fn unet_session_rejects_a_horizon_it_cannot_halve() {
    let cfg = mtdp::presets::policy_config("tiny", "dp_unet").unwrap();
    let policy = random_policy(cfg.clone(), 1, 1);
    let fast = policy.fast_model().unwrap();
    let cond = vec![0.0; cfg.n_obs_steps * cfg.obs.feature_dim()];
    let mut s = fast.session(Some(&cond)).unwrap();
    let bad = vec![0.0; (cfg.horizon - 1) * cfg.action_dim];
    let mut out = vec![0.0; bad.len()];
    let err = s
        .forward(&bad, 10.0, &mut out)
        .expect_err("odd horizon must fail");
    assert!(err.to_string().contains("divisible by"), "{err}");
}

/// A node keeps only the fast copy: batch-1 chunks are unchanged, batches fail with an error
/// that says why, and the fast copy cannot be dropped or rebuilt by mistake.
#[test]
fn releasing_the_candle_network_keeps_batch_one_serving() {
    let dev = Device::Cpu;
    let cfg = mtdp::presets::policy_config("tiny", "mudp").unwrap();
    let mut policy = random_policy(cfg.clone(), 5, 2);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(8);
    let cond = randn(&mut rng, &[1, cfg.n_obs_steps, cfg.obs.feature_dim()], &dev).unwrap();
    let po = PredictOptions {
        sampler: Some(SamplerSpec {
            kind: SamplerKind::Ddim,
            num_inference_steps: 10,
            timestep_spacing: TimestepSpacing::Leading,
            eta: 0.0,
        }),
        seed: 2,
        init_noise: None,
        step_noises: None,
    };
    let before = policy.sample_actions(&cond, &po).unwrap().action_pred;
    policy.release_reference_network().unwrap();
    assert!(policy.reference_released());
    let after = policy.sample_actions(&cond, &po).unwrap().action_pred;
    let d = max_abs_slice(
        &before.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        &after.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    assert_eq!(d, 0.0);
    let two = Tensor::cat(&[&cond, &cond], 0).unwrap();
    let err = policy
        .sample_actions(&two, &po)
        .expect_err("batch 2 must fail");
    assert!(err.to_string().contains("released"), "{err}");
    policy.disable_fast_path();
    assert!(policy.fast_model().is_some(), "the only copy was dropped");
    assert!(policy
        .enable_fast_path(Some(fast_opts(1, WeightPrecision::F32)))
        .is_err());
}

/// Every dense-layer kernel this CPU runs (AVX-512, AVX2, portable; chosen through
/// [`FastOptions::kernels`], never the environment) gives the candle chunk, and
/// `enabled: false` builds no fast copy.
#[test]
fn every_kernel_isa_matches_candle() {
    use mtdp::fast::KernelIsa;
    let dev = Device::Cpu;
    let isas: Vec<KernelIsa> = [KernelIsa::Avx512, KernelIsa::Avx2, KernelIsa::Portable]
        .into_iter()
        .filter(|i| i.available())
        .collect();
    eprintln!("kernels on this machine: {isas:?}");
    for (name, cfg) in configs().into_iter().step_by(2) {
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(5);
        let cond = randn(&mut rng, &[1, cfg.n_obs_steps, cfg.obs.feature_dim()], &dev).unwrap();
        let opts = PredictOptions {
            sampler: Some(SamplerSpec {
                kind: SamplerKind::Ddim,
                num_inference_steps: 4,
                timestep_spacing: TimestepSpacing::Trailing,
                eta: 0.0,
            }),
            seed: 9,
            init_noise: None,
            step_noises: None,
        };
        let mut policy = random_policy(cfg.clone(), 11, 1);
        policy.disable_fast_path();
        let slow = policy.sample_actions(&cond, &opts).unwrap().action_pred;
        let b = slow.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for &isa in &isas {
            let fast = FastOptions {
                kernels: Some(isa),
                ..fast_opts(2, WeightPrecision::F32)
            };
            assert!(policy.enable_fast_path(Some(fast)).unwrap());
            let a = policy.sample_actions(&cond, &opts).unwrap().action_pred;
            let err = max_abs_slice(&a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), &b);
            assert!(err <= 1e-4, "{name} [{isa:?}]: chunks differ by {err}");
        }
        let off = FastOptions {
            enabled: false,
            ..fast_opts(1, WeightPrecision::F32)
        };
        assert!(!policy.enable_fast_path(Some(off)).unwrap());
        assert!(
            policy.fast_model().is_none(),
            "{name}: a fast copy with enabled: false"
        );
    }
}

/// With the fast path, an image policy's trunks run on the engine's kernels
/// (`mtdp::fast::vision`): the condition rows equal the candle encoder's (center crops, two
/// cameras of different sizes, one resized, SpatialSoftmax), at batch 1 and 3, with one and
/// two threads.
#[test]
fn image_encoder_on_the_engine_matches_candle() {
    use mtdp::config::CameraSpec;
    use mtdp::policy::ObsBatch;
    use mtdp::vision::{PoolHead, VisionConfig};
    let dev = Device::Cpu;
    let mut cfg = mtdp::presets::policy_config("tiny", "mtdp").unwrap();
    let front = CameraSpec::new("front", 48, 48, Some((42, 42)));
    let mut wrist = CameraSpec::new("wrist", 60, 52, None);
    wrist.resize = Some((40, 36));
    cfg.obs.cameras = vec![front, wrist];
    cfg.obs.vision = Some(VisionConfig {
        pool: PoolHead::SpatialSoftmax {
            num_keypoints: 6,
            out_dim: 10,
            temperature: 1.0,
        },
        width: 16,
        ..Default::default()
    });
    let fd = cfg.obs.feature_dim();
    if let ModelConfig::Mtdp(m) = &mut cfg.model {
        m.dims.cond_dim = fd;
    }
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
    for threads in [1, 2] {
        let mut policy = random_policy(cfg.clone(), 21, threads);
        for b in [1, 3] {
            let mut obs = ObsBatch::default();
            for c in &cfg.obs.cameras {
                let x = randn(&mut rng, &[b, cfg.n_obs_steps, 3, c.height, c.width], &dev)
                    .unwrap()
                    .affine(0.25, 0.5)
                    .unwrap()
                    .clamp(0f32, 1f32)
                    .unwrap();
                obs.images.insert(c.name.clone(), x);
            }
            for l in &cfg.obs.low_dim {
                let x = randn(&mut rng, &[b, cfg.n_obs_steps, l.dim], &dev).unwrap();
                obs.low_dim.insert(l.name.clone(), x);
            }
            assert!(policy.fast_vision().is_some(), "no engine image encoder");
            let fast = policy.encode_obs(&obs, false, None).unwrap();
            policy.disable_fast_path();
            assert!(policy.fast_vision().is_none());
            let slow = policy.encode_obs(&obs, false, None).unwrap();
            assert!(policy
                .enable_fast_path(Some(fast_opts(threads, WeightPrecision::F32)))
                .unwrap());
            assert_eq!(fast.dims(), &[b, cfg.n_obs_steps, fd]);
            let a = fast.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let s = slow.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let err = max_abs_slice(&a, &s);
            let scale = s.iter().map(|v| v.abs()).fold(1f32, f32::max);
            assert!(
                err / scale <= 1e-4,
                "batch {b}, {threads} threads: condition rows differ by {err}"
            );
        }
    }
}
