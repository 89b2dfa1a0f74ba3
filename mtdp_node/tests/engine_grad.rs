//! The training engine (`mtdp::engine`) computes what candle autograd computes: for every
//! transformer family and variant (causal or not, MLP or self-attention condition encoder) and
//! both UNet families (FiLM scale+bias or bias only, kernels 3 and 5, two and three levels),
//! with every weight random (so zero-initialised gates and heads hide nothing), the forward
//! equals the candle module's and every parameter's gradient, and the condition's, equals
//! `loss.backward()`'s. f32 GEMM paths within 1e-4 relative per tensor (max abs difference
//! over max(1, max |ref|)); bf16 paths within the bound of [`BF16_TOL`].

mod common;

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, Var};
use common::{rel, values};
use mtdp::config::PolicyConfig;
use mtdp::engine::gemm::{Isa, Precision};
use mtdp::engine::net::Network;
use mtdp::engine::params::Layout;
use mtdp::engine::transformer::Input;
use mtdp::model::ModelConfig;
use mtdp::policy::randn;

/// bf16 keeps 8 significant bits: every GEMM input is off by up to 2^-9 relative, so one
/// product carries ~2^-9 / sqrt(k)..2^-9 relative error and a gradient that passes through a
/// handful of layers about 1 %. The bound: 3e-2 of max(1, max |ref|) per tensor.
const BF16_TOL: f32 = 3e-2;

fn configs() -> Vec<(String, PolicyConfig)> {
    let mut out = vec![];
    for model in [
        "dp_transformer",
        "mtdp:m_self_attention",
        "mtdp:m_cross_attention",
        "mtdp:dit_self_attention",
        "mtdp:dit_cross_attention",
        "dp_dit",
    ] {
        let cfg = mtdp::presets::policy_config("tiny", model).unwrap();
        out.push((model.to_string(), cfg.clone()));
        // head width 32: the 16-lane attention kernels (the tiny preset's 8 takes the general
        // ones)
        let mut wide = cfg.clone();
        match &mut wide.model {
            ModelConfig::DpTransformer(c) => (c.dims.n_emb, c.dims.n_head) = (64, 2),
            ModelConfig::Mtdp(c) => (c.dims.n_emb, c.dims.n_head) = (64, 2),
            ModelConfig::DpDit(c) => (c.dims.n_emb, c.dims.n_head) = (64, 2),
            _ => {}
        }
        out.push((format!("{model} (head width 32)"), wide));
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
            _ => continue,
        }
        out.push((format!("{model} (non-causal, 2 encoder layers)"), nc));
    }
    for model in ["dp_unet", "mudp"] {
        let cfg = mtdp::presets::policy_config("tiny", model).unwrap();
        out.push((model.to_string(), cfg.clone()));
        // three levels (two downsamplings, one upsampling per level below the top), kernel 5,
        // FiLM with bias only
        let mut deep = cfg.clone();
        let unet = match &mut deep.model {
            ModelConfig::DpUnet(c) => c,
            ModelConfig::Mudp(c) => &mut c.unet,
            _ => unreachable!(),
        };
        unet.down_dims = vec![16, 32, 64];
        unet.kernel_size = 5;
        unet.cond_predict_scale = false;
        out.push((
            format!("{model} (3 levels, kernel 5, bias-only FiLM)"),
            deep,
        ));
    }
    out
}

struct Case {
    vars: BTreeMap<String, Var>,
    model: Box<dyn mtdp::model::NoiseModel>,
    sample: Tensor,
    t: Tensor,
    cond: Var,
    target: Tensor,
}

fn case(cfg: &PolicyConfig, b: usize, seed: u64) -> Case {
    let dev = Device::Cpu;
    let vm = candle_nn::VarMap::new();
    let vb = mtdp::checkpoint::seeded_var_builder(&vm, seed, &dev);
    let model = cfg.model.build(vb.pp("model")).unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed + 1);
    let vars = mtdp::checkpoint::varmap_vars(&vm).unwrap();
    for v in vars.values() {
        let r = (randn(&mut rng, v.dims(), &dev).unwrap() * 0.1).unwrap();
        v.set(&r).unwrap();
    }
    let (h, da, to, dc) = (
        cfg.horizon,
        cfg.action_dim,
        cfg.n_obs_steps,
        cfg.obs.feature_dim(),
    );
    let ts: Vec<u32> = (0..b as u32).map(|i| (i * 37 + 5) % 100).collect();
    Case {
        vars,
        model,
        sample: randn(&mut rng, &[b, h, da], &dev).unwrap(),
        t: Tensor::from_vec(ts, b, &dev).unwrap(),
        cond: Var::from_tensor(&randn(&mut rng, &[b, to, dc], &dev).unwrap()).unwrap(),
        target: randn(&mut rng, &[b, h, da], &dev).unwrap(),
    }
}

/// Forward + backward on the engine with `isa`: (prediction, gradients by name, d(cond)).
fn engine_grads(
    c: &Case,
    cfg: &PolicyConfig,
    isa: Isa,
    off: usize,
) -> (Vec<f32>, BTreeMap<String, Vec<f32>>, Vec<f32>) {
    let shapes: Vec<(String, Vec<usize>)> = c
        .vars
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    let layout = Layout::new(shapes.iter().map(|(k, s)| (k.as_str(), s.as_slice())));
    let net = Network::new(&cfg.model, &layout).unwrap();
    // every buffer `off` floats past an allocation's start: the results must not depend on
    // where the buffers lie
    let shifted = |v: Vec<f32>| [vec![0f32; off], v].concat();
    let mut pbuf = shifted(vec![0f32; layout.len()]);
    let p = &mut pbuf[off..];
    for s in layout.slots() {
        p[s.range.clone()].copy_from_slice(&values(c.vars[&s.name].as_tensor()));
    }
    let p = &pbuf[off..];
    let (sample, t, cond, target) = (
        shifted(values(&c.sample)),
        shifted(values(&c.t)),
        shifted(values(c.cond.as_tensor())),
        values(&c.target),
    );
    let (sample, t, cond) = (&sample[off..], &t[off..], &cond[off..]);
    let b = c.sample.dim(0).unwrap();
    let input = Input {
        b,
        sample,
        t,
        cond: Some(cond),
    };
    let mut tape = net.tape();
    let mut gbuf = shifted(vec![0f32; layout.len()]);
    let g = &mut gbuf[off..];
    // twice: the second pass reuses the tape's buffers and must give the same result
    for _ in 0..2 {
        g.iter_mut().for_each(|v| *v = 0.0);
        net.forward(isa, p, &input, &mut tape, None).unwrap();
        let n = tape.pred().len() as f32;
        let dpred: Vec<f32> = tape
            .pred()
            .iter()
            .zip(&target)
            .map(|(p, y)| 2.0 * (p - y) / n)
            .collect();
        net.backward(isa, p, &input, &dpred, g, &mut tape, true)
            .unwrap();
    }
    let grads = layout
        .slots()
        .iter()
        .map(|s| (s.name.clone(), g[s.range.clone()].to_vec()))
        .collect();
    (tape.pred().to_vec(), grads, tape.dcond().to_vec())
}

#[test]
fn engine_gradients_match_candle_autograd_for_every_family() {
    let isas = Isa::available();
    eprintln!(
        "GEMM paths on this machine: {:?}",
        isas.iter().map(|i| i.name()).collect::<Vec<_>>()
    );
    let mut failures = vec![];
    for (name, cfg) in configs() {
        let c = case(&cfg, 3, 11);
        let pred = c
            .model
            .forward_t(&c.sample, &c.t, Some(c.cond.as_tensor()), true)
            .unwrap();
        let loss = (&pred - &c.target)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        let gs = loss.backward().unwrap();
        let want_pred = values(&pred);
        let want_dcond = values(gs.get(c.cond.as_tensor()).unwrap());
        for &isa in &isas {
            let tol = match isa.precision() {
                Precision::F32 => 1e-4,
                Precision::Bf16 => BF16_TOL,
            };
            let (got_pred, got, got_dcond) = engine_grads(&c, &cfg, isa, 0);
            let mut check = |what: String, e: f32| {
                if e > tol {
                    failures.push(format!(
                        "{name} [{}]: {what} off by {e} (tolerance {tol})",
                        isa.name()
                    ));
                }
            };
            let e_pred = rel(&got_pred, &want_pred);
            check("forward".into(), e_pred);
            let mut worst = (0f32, String::new());
            for (k, v) in &c.vars {
                let want = gs
                    .get(v.as_tensor())
                    .map(values)
                    .unwrap_or_else(|| vec![0.0; v.elem_count()]);
                let e = rel(&got[k], &want);
                check(format!("gradient of {k}"), e);
                if e > worst.0 {
                    worst = (e, k.clone());
                }
            }
            let e = rel(&got_dcond, &want_dcond);
            check("d(cond)".into(), e);
            eprintln!(
                "{name} [{}]: forward {e_pred:.1e}, worst gradient {:.1e} ({}), d(cond) {e:.1e}",
                isa.name(),
                worst.0,
                worst.1
            );
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The engine's results are bit for bit the same wherever its buffers lie and on whichever
/// thread it runs: a resumed training run equals an uninterrupted one only if they are.
#[test]
fn engine_results_do_not_depend_on_buffer_placement_or_thread() {
    for (name, cfg) in configs() {
        let c = case(&cfg, 3, 11);
        for isa in Isa::available() {
            let base = engine_grads(&c, &cfg, isa, 0);
            for off in 1..17 {
                let got = if off % 2 == 0 {
                    engine_grads(&c, &cfg, isa, off)
                } else {
                    std::thread::scope(|s| s.spawn(|| engine_grads(&c, &cfg, isa, off)).join())
                        .unwrap()
                };
                assert!(
                    got.0 == base.0,
                    "{name} [{}]: forward differs at offset {off}",
                    isa.name()
                );
                for (k, v) in &base.1 {
                    assert!(
                        got.1[k] == *v,
                        "{name} [{}]: gradient of {k} differs at offset {off}",
                        isa.name()
                    );
                }
                assert!(
                    got.2 == base.2,
                    "{name} [{}]: d(cond) differs at offset {off}",
                    isa.name()
                );
            }
        }
    }
}
