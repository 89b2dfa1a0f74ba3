//! Properties of the networks the paper adds (MTDP's four variants, DP-DiT, MUDP) and of the
//! baselines: output shapes, adaLN-Zero identity at initialisation, every parameter trains,
//! and a save -> load round trip gives identical outputs.

mod common;

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, VarMap};
use mtdp::checkpoint::{seeded_var_builder, varmap_tensors, Checkpoint};
use mtdp::model::mtdp::Variant;
use mtdp::model::ModelConfig;
use mtdp::nn::modulation::ModulatedBlock;
use mtdp::normalizer::{Affine, LinearNormalizer};
use mtdp::policy::{ObsBatch, Policy, PredictOptions};
use mtdp::presets::{model_config, policy_config};
use rand::SeedableRng;

const ALL_MODELS: &[&str] = &[
    "dp_transformer",
    "dp_unet",
    "mtdp:m_self_attention",
    "mtdp:m_cross_attention",
    "mtdp:dit_self_attention",
    "mtdp:dit_cross_attention",
    "dp_dit",
    "mudp",
];

fn inputs(b: usize, horizon: usize, da: usize, to: usize, dc: usize) -> (Tensor, Tensor, Tensor) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let dev = Device::Cpu;
    let x = mtdp::policy::randn(&mut rng, &[b, horizon, da], &dev).unwrap();
    let c = mtdp::policy::randn(&mut rng, &[b, to, dc], &dev).unwrap();
    let t = Tensor::new(&[3f32, 50., 99.][..b], &dev).unwrap();
    (x, t, c)
}

fn build(model: &str, seed: u64) -> (ModelConfig, VarMap, Box<dyn mtdp::model::NoiseModel>) {
    let cfg = model_config("tiny", model).unwrap();
    let vm = VarMap::new();
    let net = cfg
        .build(seeded_var_builder(&vm, seed, &Device::Cpu).pp("model"))
        .unwrap();
    (cfg, vm, net)
}

#[test]
fn every_family_predicts_the_sample_shape() {
    for m in ALL_MODELS {
        let (_, _, net) = build(m, 0);
        let (x, t, c) = inputs(3, 16, 2, 2, 20);
        let y = net.forward(&x, &t, Some(&c)).unwrap();
        assert_eq!(y.dims(), x.dims(), "{m}");
        let v = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|a| a.is_finite()), "{m}: non-finite output");
    }
}

#[test]
fn modulated_blocks_start_as_the_identity() {
    let dev = Device::Cpu;
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let x = mtdp::policy::randn(&mut rng, &[2, 10, 32], &dev).unwrap();
    let mem = mtdp::policy::randn(&mut rng, &[2, 3, 32], &dev).unwrap();
    let c = mtdp::policy::randn(&mut rng, &[2, 32], &dev).unwrap();
    for v in Variant::ALL {
        let vm = VarMap::new();
        let blk =
            ModulatedBlock::new(v, 32, 4, 32, 128, 0.0, seeded_var_builder(&vm, 3, &dev)).unwrap();
        let y = blk
            .forward_t(&x, Some(&mem), &c, None, None, false)
            .unwrap();
        let (d, _) = common::max_abs_diff(&y, &x);
        assert!(
            d == 0.0,
            "{}: block at init changed its input by {d}",
            v.name()
        );
        // and it is not the identity once the modulation is non-zero
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.contains("adaLN_modulation") || name.contains("out_proj") {
                let r = mtdp::policy::randn(&mut rng, var.dims(), &dev).unwrap();
                var.set(&(r * 0.1).unwrap()).unwrap();
            }
        }
        let y = blk
            .forward_t(&x, Some(&mem), &c, None, None, false)
            .unwrap();
        let (d, _) = common::max_abs_diff(&y, &x);
        assert!(d > 1e-3, "{}: block ignores its sublayers", v.name());
    }
}

#[test]
fn dit_variants_ignore_what_they_do_not_have() {
    // dit_self_attention has no cross-attention: the memory must not matter.
    let dev = Device::Cpu;
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let x = mtdp::policy::randn(&mut rng, &[1, 6, 32], &dev).unwrap();
    let c = mtdp::policy::randn(&mut rng, &[1, 32], &dev).unwrap();
    let vm = VarMap::new();
    let blk = ModulatedBlock::new(
        Variant::DitSelfAttention,
        32,
        4,
        32,
        64,
        0.0,
        seeded_var_builder(&vm, 3, &dev),
    )
    .unwrap();
    for var in vm.all_vars() {
        let r = mtdp::policy::randn(&mut rng, var.dims(), &dev).unwrap();
        var.set(&(r * 0.1).unwrap()).unwrap();
    }
    let m1 = mtdp::policy::randn(&mut rng, &[1, 3, 32], &dev).unwrap();
    let m2 = mtdp::policy::randn(&mut rng, &[1, 3, 32], &dev).unwrap();
    let y1 = blk.forward_t(&x, Some(&m1), &c, None, None, false).unwrap();
    let y2 = blk.forward_t(&x, Some(&m2), &c, None, None, false).unwrap();
    assert_eq!(common::max_abs_diff(&y1, &y2).0, 0.0);
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert!(
        !names.iter().any(|n| n.starts_with("multihead_attn")),
        "{names:?}"
    );
}

#[test]
fn gradient_steps_move_every_parameter() {
    for m in ALL_MODELS {
        let (_, vm, net) = build(m, 11);
        let mut vars: Vec<(String, Var)> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let mut opt = candle_nn::SGD::new(vm.all_vars(), 0.05).unwrap();
        let (x, t, c) = inputs(3, 16, 2, 2, 20);
        let target = (x.clone() * 0.5).unwrap();
        let loss_of = || {
            let y = net.forward_t(&x, &t, Some(&c), true).unwrap();
            (y - &target).unwrap().sqr().unwrap().mean_all().unwrap()
        };
        // adaLN-Zero gates (and DP-DiT's zero head) start at zero, so the sublayers behind
        // them receive their first gradient only once the gates have moved: two steps first.
        let l_start = loss_of().to_scalar::<f32>().unwrap();
        for _ in 0..2 {
            opt.backward_step(&loss_of()).unwrap();
        }
        // third step: every parameter has a non-zero gradient (with SGD: every parameter moves;
        // comparing values instead would miss updates below f32 resolution) ...
        let grads = loss_of().backward().unwrap();
        let no_grad: Vec<&str> = vars
            .iter()
            .filter(|(_, v)| {
                grads
                    .get(v.as_tensor())
                    .map(|g| {
                        g.abs()
                            .unwrap()
                            .max_all()
                            .unwrap()
                            .to_scalar::<f32>()
                            .unwrap()
                            == 0.0
                    })
                    .unwrap_or(true)
            })
            .map(|(n, _)| n.as_str())
            .collect();
        assert!(
            no_grad.is_empty(),
            "{m}: parameters without gradient: {no_grad:?}"
        );
        opt.step(&grads).unwrap();
        // ... and the steps made progress on the loss
        let l_end = loss_of().to_scalar::<f32>().unwrap();
        assert!(
            l_end < l_start,
            "{m}: loss did not fall ({l_start} -> {l_end})"
        );
    }
}

#[test]
fn save_then_load_gives_identical_predictions() {
    let dir = std::env::temp_dir().join(format!("mtdp-props-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let dev = Device::Cpu;
    for m in ALL_MODELS {
        let cfg = policy_config("tiny", m).unwrap();
        let mut norm = LinearNormalizer::default();
        norm.insert(
            "action",
            Affine::fit(
                &Tensor::new(&[[0f32, 1.], [2., 5.]], &dev).unwrap(),
                Default::default(),
            )
            .unwrap(),
        );
        norm.insert("obs", Affine::identity(20, &dev).unwrap());
        let (policy, vm) = Policy::init_trainable(cfg, norm, 5, &dev).unwrap();
        // give adaLN / zero-init layers non-zero values so the round trip is meaningful
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        for v in vm.all_vars() {
            let r = mtdp::policy::randn(&mut rng, v.dims(), &dev).unwrap();
            v.set(&(v.as_tensor() + (r * 0.05).unwrap()).unwrap())
                .unwrap();
        }
        let path = dir.join(format!("{}.safetensors", m.replace(':', "_")));
        policy
            .save(&path, varmap_tensors(&vm).unwrap(), &BTreeMap::new())
            .unwrap();
        let loaded = Policy::load(&path).unwrap();
        let mut obs = ObsBatch::default();
        obs.low_dim.insert(
            "obs".into(),
            mtdp::policy::randn(&mut rng, &[2, 2, 20], &dev).unwrap(),
        );
        let opts = PredictOptions {
            seed: 3,
            ..Default::default()
        };
        let a = policy.predict(&obs, &opts).unwrap();
        let b = loaded.predict(&obs, &opts).unwrap();
        assert_eq!(
            common::max_abs_diff(&a.action_pred, &b.action_pred).0,
            0.0,
            "{m}"
        );
        assert_eq!(a.action.dims(), &[2, 8, 2]);
        let ck = Checkpoint::load(&path, &dev).unwrap();
        assert_eq!(ck.config.model.family(), m.split(':').next().unwrap());
        assert!(ck.tensors.values().all(|t| t.dtype() == DType::F32));
    }
    std::fs::remove_dir_all(&dir).ok();
}
