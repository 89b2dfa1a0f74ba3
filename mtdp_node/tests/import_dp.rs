//! Importing real diffusion_policy workspace checkpoints (tests/fixtures/*.ckpt).

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::max_abs;
use mtdp::checkpoint::{strict_var_builder, Checkpoint, StrictWeights};
use mtdp::diffusion::{BetaSchedule, PredictionType, SamplerKind, SamplerSpec, TimestepSpacing};
use mtdp::import_dp::{convert, import_dp_checkpoint, mapping};
use mtdp::model::ModelConfig;
use mtdp::policy::{ObsBatch, Policy, PredictOptions};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mtdp_import_dp_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn first(t: &Tensor, n: usize) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()[..n].to_vec()
}

fn assert_close(got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() <= tol, "got {got:?}, want {want:?}");
    }
}

#[test]
fn transformer_checkpoint_maps_to_the_readme_config() {
    let (cfg, tensors, meta) =
        import_dp_checkpoint(&fixture("dp_transformer_lowdim_pusht.ckpt")).unwrap();
    assert_eq!(meta["state_dict"], "ema_model");
    assert_eq!(meta["source"], "dp_transformer_lowdim_pusht.ckpt");
    assert!(meta["dp.model_target"].ends_with("TransformerForDiffusion"));
    assert!(meta["dp.policy_target"].ends_with("DiffusionTransformerLowdimPolicy"));
    assert!(meta["dp.scheduler_target"].ends_with("DDPMScheduler"));
    let dp_cfg: serde_json::Value = serde_json::from_str(&meta["dp.cfg"]).unwrap();
    assert_eq!(dp_cfg["policy"]["model"]["n_emb"], 64);

    assert_eq!(
        (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps),
        (16, 2, 8)
    );
    assert_eq!(cfg.action_dim, 2);
    assert_eq!(cfg.obs.low_dim.len(), 1);
    assert_eq!(
        (cfg.obs.low_dim[0].name.as_str(), cfg.obs.low_dim[0].dim),
        ("obs", 20)
    );
    assert_eq!(cfg.task, "pusht_lowdim");
    let ModelConfig::DpTransformer(m) = &cfg.model else {
        panic!("expected dp_transformer, got {:?}", cfg.model)
    };
    assert_eq!((m.dims.n_emb, m.dims.n_layer, m.dims.n_head), (64, 2, 4));
    assert_eq!(
        (m.dims.input_dim, m.dims.output_dim, m.dims.cond_dim),
        (2, 2, 20)
    );
    assert_eq!((m.dims.horizon, m.dims.n_obs_steps), (16, 2));
    assert!(m.time_as_cond);
    assert_eq!(m.n_cond_layers, 0);
    assert_eq!(cfg.schedule.num_train_timesteps, 100);
    assert_eq!(cfg.schedule.beta_schedule, BetaSchedule::SquaredcosCapV2);
    assert_eq!(cfg.schedule.prediction_type, PredictionType::Epsilon);
    assert!(cfg.schedule.clip_sample);
    assert_eq!(cfg.sampler.kind, SamplerKind::Ddpm);

    // buffers dropped, normalizer reduced to scale / offset
    assert!(!tensors.contains_key("model.mask"));
    assert!(!tensors.contains_key("model.memory_mask"));
    assert!(!tensors.contains_key("model._dummy_variable"));
    assert!(!tensors.keys().any(|k| k.contains("input_stats")));
    assert_eq!(tensors["model.input_emb.weight"].dims(), &[64, 2]);
    assert_eq!(tensors["model.pos_emb"].dims(), &[1, 16, 64]);
    assert_eq!(tensors["model.cond_pos_emb"].dims(), &[1, 3, 64]);
    assert_eq!(tensors["normalizer.params_dict.obs.scale"].dims(), &[20]);
    assert_eq!(tensors["normalizer.params_dict.action.offset"].dims(), &[2]);

    // values read independently from the raw storages (Python pickletools + struct):
    // ema_model's, which differ from the raw model's (model.head.bias there = [0.0365, 0.0061])
    assert_close(
        &first(&tensors["model.head.bias"], 2),
        &[0.0836126, -0.0266655],
        1e-6,
    );
    assert_close(
        &first(&tensors["model.encoder.0.bias"], 4),
        &[-0.0480054, -0.1016705, -0.0242075, 0.0410354],
        1e-6,
    );
    assert_close(
        &first(&tensors["normalizer.params_dict.obs.scale"], 4),
        &[0.0050051, 0.0050048, 0.0050048, 0.0050016],
        1e-6,
    );
}

#[test]
fn unet_checkpoint_maps_to_the_readme_config() {
    let (cfg, tensors, meta) = import_dp_checkpoint(&fixture("dp_unet_lowdim_pusht.ckpt")).unwrap();
    assert_eq!(meta["state_dict"], "ema_model");
    assert!(meta["dp.model_target"].ends_with("ConditionalUnet1D"));
    // the fixture's cfg has no oa_step_convention (reference default false): noted, not hidden
    assert!(meta["dp.note"].contains("oa_step_convention"), "{meta:?}");
    assert_eq!(
        (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps),
        (16, 2, 8)
    );
    assert_eq!((cfg.action_dim, cfg.obs.low_dim_total()), (2, 20));
    let ModelConfig::DpUnet(m) = &cfg.model else {
        panic!("expected dp_unet, got {:?}", cfg.model)
    };
    assert_eq!(m.down_dims, vec![32, 64, 128]);
    assert_eq!((m.kernel_size, m.n_groups), (5, 8));
    assert!(m.cond_predict_scale);
    assert_eq!(
        (m.input_dim, m.global_cond_dim, m.local_cond_dim),
        (2, 40, 0)
    );
    assert_eq!(
        tensors["model.down_modules.0.0.cond_encoder.1.weight"].dims(),
        &[64, m.diffusion_step_embed_dim + 40]
    );
    // ema weights (raw model's final_conv.1.bias = [0.0198, 0.0098])
    assert_close(
        &first(&tensors["model.final_conv.1.bias"], 2),
        &[0.0005095, 0.0189444],
        1e-6,
    );
    assert_close(
        &first(&tensors["model.diffusion_step_encoder.1.bias"], 4),
        &[-0.0068117, 0.0103528, 0.0032152, 0.0144923],
        1e-6,
    );
}

#[test]
fn converted_files_load_and_build_without_mismatch() {
    for name in ["dp_transformer_lowdim_pusht", "dp_unet_lowdim_pusht"] {
        let out = tmp(&format!("{name}.safetensors"));
        let meta = convert(&fixture(&format!("{name}.ckpt")), &out).unwrap();
        assert_eq!(meta["state_dict"], "ema_model");
        let ck = Checkpoint::load(&out, &Device::Cpu).unwrap();
        assert_eq!(ck.metadata["mtdp.state_dict"], "ema_model");
        assert_eq!(ck.config.horizon, 16);
        let (_, tensors, _) = import_dp_checkpoint(&fixture(&format!("{name}.ckpt"))).unwrap();
        assert_eq!(ck.tensors.len(), tensors.len());
        let map: HashMap<String, Tensor> = ck.tensors.clone();
        let strict = StrictWeights::new(map);
        let vb = strict_var_builder(&strict, &Device::Cpu);
        ck.config.model.build(vb.pp("model")).unwrap();
        strict.finish(&["model."]).unwrap();
        // the file holds exactly the imported tensors, bit for bit
        for (k, t) in &tensors {
            let d = (&ck.tensors[k] - t).unwrap().abs().unwrap();
            let d = d
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert_eq!(d, 0.0, "{name}: {k} changed on the way through the file");
        }
    }
}

#[test]
fn broken_files_give_one_clear_error() {
    let good = std::fs::read(fixture("dp_transformer_lowdim_pusht.ckpt")).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated", good[..good.len() / 2].to_vec()),
        (
            "random",
            (0..4096u32)
                .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
                .collect(),
        ),
        ("empty", vec![]),
    ];
    for (what, bytes) in cases {
        let p = tmp(&format!("{what}.ckpt"));
        std::fs::write(&p, &bytes).unwrap();
        let err = import_dp_checkpoint(&p)
            .err()
            .unwrap_or_else(|| panic!("{what} imported"));
        let msg = err.to_string();
        assert!(msg.contains(&format!("{what}.ckpt")), "{what}: {msg}");
        assert!(
            msg.contains("zip") || msg.contains("truncated"),
            "{what}: unhelpful message: {msg}"
        );
    }
    // a missing file is an IO error naming the path
    let err = import_dp_checkpoint(Path::new("/nonexistent/x.ckpt")).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/x.ckpt"));
}

/// The imported policy + DDIM (10 steps, eta 0) from the reference's `init_noise` reproduces
/// the reference predictions. Needs `Policy::load` / `predict` and the DDIM sampler.
#[test]
fn imported_policies_reproduce_the_reference_predictions() {
    for name in ["dp_transformer_lowdim_pusht", "dp_unet_lowdim_pusht"] {
        let out = tmp(&format!("{name}.parity.safetensors"));
        convert(&fixture(&format!("{name}.ckpt")), &out).unwrap();
        let exp = candle_core::safetensors::load(
            fixture(&format!("{name}.expected.safetensors")),
            &Device::Cpu,
        )
        .unwrap();
        let policy = Policy::load(&out).unwrap();
        let mut obs = ObsBatch::default();
        obs.low_dim.insert("obs".into(), exp["obs"].clone());
        let opts = PredictOptions {
            sampler: Some(SamplerSpec {
                kind: SamplerKind::Ddim,
                num_inference_steps: 10,
                timestep_spacing: TimestepSpacing::Leading,
                eta: 0.0,
            }),
            seed: 0,
            init_noise: Some(exp["init_noise"].clone()),
            step_noises: None,
        };
        let chunk = policy.predict(&obs, &opts).unwrap();
        let err = max_abs(&chunk.action_pred, &exp["action_pred"]);
        eprintln!("{name}: Policy::predict max |action_pred - reference| = {err:e}");
        assert!(err < 1e-2, "{name} action_pred: max abs error {err}");
        // The reference UNet lowdim policy (oa_step_convention = false) executes steps
        // [To, To+Ta), the transformer [To-1, To-1+Ta): the imported config says which
        // (`action_start`), so the executed actions equal the fixture's for both.
        if name.contains("unet") {
            assert_eq!(
                policy.config().action_start,
                Some(policy.config().n_obs_steps)
            );
        }
        let err = max_abs(&chunk.action, &exp["action"]);
        eprintln!("{name}: Policy::predict max |action - reference| = {err:e}");
        assert!(err < 1e-2, "{name} action: max abs error {err}");
    }
}

/// The fixture with `state_dicts.ema_model` renamed (same length), as a run without EMA.
fn without_ema() -> PathBuf {
    use std::io::{Read, Write};
    let src = std::fs::File::open(fixture("dp_transformer_lowdim_pusht.ckpt")).unwrap();
    let mut zin = zip::ZipArchive::new(src).unwrap();
    let out = tmp("no_ema.ckpt");
    let mut zout = zip::ZipWriter::new(std::fs::File::create(&out).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..zin.len() {
        let mut f = zin.by_index(i).unwrap();
        let name = f.name().unwrap().into_owned();
        let mut buf = vec![];
        f.read_to_end(&mut buf).unwrap();
        if name.ends_with("data.pkl") {
            let from = b"X\x09\x00\x00\x00ema_model";
            let pos = buf.windows(from.len()).position(|w| w == from).unwrap();
            buf[pos + from.len() - 1] = b'X';
        }
        zout.start_file(name, opts).unwrap();
        zout.write_all(&buf).unwrap();
    }
    zout.finish().unwrap();
    out
}

#[test]
fn without_ema_the_raw_model_weights_are_taken() {
    let (_, tensors, meta) = import_dp_checkpoint(&without_ema()).unwrap();
    assert_eq!(meta["state_dict"], "model");
    assert_close(
        &first(&tensors["model.head.bias"], 2),
        &[0.0364982, 0.0061242],
        1e-6,
    );
}

/// Edits the transformer fixture's cfg and maps it again against the real weights.
fn map_edited(edit: impl FnOnce(&mut serde_json::Value)) -> String {
    let (_, tensors, meta) =
        import_dp_checkpoint(&fixture("dp_transformer_lowdim_pusht.ckpt")).unwrap();
    let mut cfg: serde_json::Value = serde_json::from_str(&meta["dp.cfg"]).unwrap();
    edit(&mut cfg);
    match mapping::policy_config(&cfg, &tensors) {
        Ok(m) => panic!("edited cfg was accepted: {:?}", m.config),
        Err(e) => e.to_string(),
    }
}

#[test]
fn cfg_weight_disagreements_and_unsupported_policies_are_named() {
    let e = map_edited(|c| c["policy"]["model"]["n_emb"] = 128.into());
    assert!(
        e.contains("n_emb") && e.contains("128") && e.contains("64"),
        "{e}"
    );
    let e = map_edited(|c| c["policy"]["model"]["n_layer"] = 3.into());
    assert!(
        e.contains("n_layer") && e.contains('3') && e.contains('2'),
        "{e}"
    );
    let e = map_edited(|c| c["policy"]["obs_dim"] = 10.into());
    assert!(e.contains("obs_dim") && e.contains("10"), "{e}");
    let e = map_edited(|c| {
        c["policy"]["_target_"] =
            "diffusion_policy.policy.diffusion_transformer_hybrid_image_policy.DiffusionTransformerHybridImagePolicy".into()
    });
    assert!(e.contains("image policy"), "{e}");
    let e = map_edited(|c| c["policy"]["pred_action_steps_only"] = true.into());
    assert!(e.contains("pred_action_steps_only"), "{e}");
    let e = map_edited(|c| c["policy"]["obs_as_cond"] = false.into());
    assert!(e.contains("inpainting"), "{e}");
    let e = map_edited(|c| c["policy"]["model"]["n_head"] = "${eval:'2*2'}".into());
    assert!(e.contains("n_head") && e.contains("custom resolver"), "{e}");
    let e =
        map_edited(|c| c["policy"]["noise_scheduler"]["prediction_type"] = "v_prediction".into());
    assert!(e.contains("v_prediction"), "{e}");
}

/// diffusers' `DDIMScheduler` with diffusion_policy's settings (squaredcos_cap_v2, 100 train
/// steps, clip_sample, set_alpha_to_one, eta 0, leading spacing), written out here as a test
/// oracle: it checks the imported weights and normalizer end to end without the library's
/// sampler and policy.
fn reference_ddim(
    model: &dyn mtdp::model::NoiseModel,
    cond: &Tensor,
    init: &Tensor,
    steps: usize,
) -> Tensor {
    let t_train = 100usize;
    let abar = |t: f64| {
        ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
            .cos()
            .powi(2)
    };
    let mut ac = Vec::with_capacity(t_train);
    let mut prod = 1.0f64;
    for i in 0..t_train {
        let beta = (1.0 - abar((i + 1) as f64 / t_train as f64) / abar(i as f64 / t_train as f64))
            .min(0.999);
        prod *= 1.0 - beta;
        ac.push(prod);
    }
    let ratio = t_train / steps;
    let mut x = init.clone();
    for k in (0..steps).rev() {
        let t = k * ratio;
        let a_t = ac[t];
        let a_prev = if t >= ratio { ac[t - ratio] } else { 1.0 };
        let ts = Tensor::new(&[t as f32], &Device::Cpu).unwrap();
        let eps = model.forward(&x, &ts, Some(cond)).unwrap();
        let x0 = ((&x - (&eps * (1.0 - a_t).sqrt()).unwrap()).unwrap() / a_t.sqrt())
            .unwrap()
            .clamp(-1f32, 1f32)
            .unwrap();
        x = ((x0 * a_prev.sqrt()).unwrap() + (eps * (1.0 - a_prev).sqrt()).unwrap()).unwrap();
    }
    x
}

/// The library's sampler (`mtdp::diffusion`) over the imported schedule.
fn library_ddim(
    model: &dyn mtdp::model::NoiseModel,
    schedule: &mtdp::diffusion::ScheduleConfig,
    cond: &Tensor,
    init: &Tensor,
    steps: usize,
) -> Tensor {
    let sched = mtdp::diffusion::NoiseSchedule::new(schedule).unwrap();
    let spec = SamplerSpec {
        kind: SamplerKind::Ddim,
        num_inference_steps: steps,
        timestep_spacing: TimestepSpacing::Leading,
        eta: 0.0,
    };
    let mut sampler = mtdp::diffusion::make_sampler(&sched, &spec).unwrap();
    let ts: Vec<usize> = sampler.timesteps().to_vec();
    assert_eq!(ts, (0..steps).rev().map(|k| k * 10).collect::<Vec<_>>());
    let mut x = init.clone();
    for (i, t) in ts.iter().enumerate() {
        let tt = Tensor::new(&[*t as f32], &Device::Cpu).unwrap();
        let eps = model.forward(&x, &tt, Some(cond)).unwrap();
        x = sampler.step(&eps, i, &x, None).unwrap();
    }
    x
}

#[test]
fn imported_weights_reproduce_the_reference_with_an_oracle_sampler() {
    for name in ["dp_transformer_lowdim_pusht", "dp_unet_lowdim_pusht"] {
        let (cfg, tensors, _) = import_dp_checkpoint(&fixture(&format!("{name}.ckpt"))).unwrap();
        let exp = candle_core::safetensors::load(
            fixture(&format!("{name}.expected.safetensors")),
            &Device::Cpu,
        )
        .unwrap();
        let map: HashMap<String, Tensor> = tensors.clone().into_iter().collect();
        let strict = StrictWeights::new(map);
        let model = cfg
            .model
            .build(strict_var_builder(&strict, &Device::Cpu).pp("model"))
            .unwrap();
        let p = |k: &str| tensors[&format!("normalizer.params_dict.{k}")].clone();
        let (os, oo, a_s, ao) = (
            p("obs.scale"),
            p("obs.offset"),
            p("action.scale"),
            p("action.offset"),
        );
        let to = cfg.n_obs_steps;
        let nobs = exp["obs"]
            .broadcast_mul(&os)
            .unwrap()
            .broadcast_add(&oo)
            .unwrap()
            .narrow(1, 0, to)
            .unwrap();
        let naction = reference_ddim(model.as_ref(), &nobs, &exp["init_noise"], 10);
        let unnorm = |x: Tensor| x.broadcast_sub(&ao).unwrap().broadcast_div(&a_s).unwrap();
        let action_pred = unnorm(naction);
        // the library's DDIM over the schedule mapped from the cfg agrees too
        let lib = library_ddim(model.as_ref(), &cfg.schedule, &nobs, &exp["init_noise"], 10);
        let err_lib = max_abs(&unnorm(lib), &exp["action_pred"]);
        eprintln!("{name}: library DDIM max |action_pred - reference| = {err_lib:e}");
        assert!(
            err_lib < 1e-2,
            "{name}: library DDIM max abs error {err_lib}"
        );
        let err = max_abs(&action_pred, &exp["action_pred"]);
        eprintln!("{name}: max |action_pred - reference| = {err:e}");
        assert!(err < 1e-2, "{name}: max abs error {err}");
        // the reference UNet lowdim policy runs with oa_step_convention = false: its executed
        // actions start at To, the transformer's at To - 1 (the README's info says To - 1 for both)
        let start = if name.contains("unet") { to } else { to - 1 };
        let action = action_pred.narrow(1, start, cfg.n_action_steps).unwrap();
        let err_a = max_abs(&action, &exp["action"]);
        assert!(err_a < 1e-2, "{name}: action max abs error {err_a}");
    }
}
