//! Training end to end on tiny datasets written by the Python packages users make them with
//! (zarr v2 for diffusion_policy's replay buffer, h5py for robomimic): the loss falls, the EMA
//! policy reproduces a training window's actions (it memorised them), a stopped run resumes
//! exactly (also after Ctrl-C of the `mtdp train` CLI), and bad datasets give errors naming
//! the file and the key.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};
use mtdp::policy::{ObsBatch, Policy, PredictOptions};
use mtdp::train::{planned_workers, train, TrainConfig, TrainOptions};

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("MTDP_PYTHON") {
        return p.into();
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

/// Writes `pusht.zarr` (2 episodes) and `demo.hdf5` (2 demos): obs_t = [sin, cos, t/20, 1],
/// action_t = 50 * [obs0 + obs1, obs0 - obs1] + 100 (smooth, learnable).
fn make_data(dir: &Path) {
    let script = r#"
import sys, numpy as np, zarr, h5py
d = sys.argv[1]
def ep(n, ph):
    t = np.arange(n)
    obs = np.stack([np.sin(t / 4 + ph), np.cos(t / 4 + ph), t / 20, np.ones(n)], 1).astype(np.float32)
    act = (50 * np.stack([obs[:, 0] + obs[:, 1], obs[:, 0] - obs[:, 1]], 1) + 100).astype(np.float32)
    return obs, act
eps = [ep(24, 0.0), ep(20, 1.3)]
obs = np.concatenate([e[0] for e in eps]); act = np.concatenate([e[1] for e in eps])
root = zarr.open_group(d + '/pusht.zarr', mode='w')
root.create_dataset('data/state', data=obs, chunks=(8, 4))
root.create_dataset('data/action', data=act, chunks=(8, 2))
root.create_dataset('meta/episode_ends', data=np.array([24, 44], dtype=np.int64))
with h5py.File(d + '/demo.hdf5', 'w') as f:
    for i, (o, a) in enumerate(eps):
        g = f.create_group(f'data/demo_{i}')
        g.create_dataset('obs/robot0_eef_pos', data=o.astype(np.float64))
        g.create_dataset('actions', data=a.astype(np.float64))
        g.attrs['num_samples'] = len(a)
    f['data'].attrs['env_args'] = '{}'
"#;
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .arg(dir)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run {} ({e}): run `make setup` to create the project venv",
                python().display()
            )
        });
    assert!(
        out.status.success(),
        "{}: run `make setup`\n{}",
        python().display(),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn config(dir: &Path, format: &str, key: &str, steps_epochs: u64) -> TrainConfig {
    serde_yaml::from_str(&config_yaml(dir, format, key, steps_epochs)).unwrap()
}

fn config_yaml(dir: &Path, format: &str, key: &str, steps_epochs: u64) -> String {
    let (path, fmt) = match format {
        "zarr" => (dir.join("pusht.zarr"), "replay_zarr"),
        _ => (dir.join("demo.hdf5"), "robomimic_hdf5"),
    };
    let yaml = format!(
        r#"
name: tiny_{format}
seed: 3
dataset: {{path: "{path}", format: {fmt}, layout: keys, val_ratio: 0.0}}
policy:
  horizon: 8
  n_obs_steps: 2
  n_action_steps: 4
  action_dim: 2
  obs: {{low_dim: [{{name: {key}, dim: 4}}]}}
  model: {{family: mtdp, variant: m_self_attention, input_dim: 2, output_dim: 2, horizon: 8, n_obs_steps: 2, cond_dim: 4, n_layer: 2, n_head: 2, n_emb: 32, causal_attn: true}}
  sampler: {{kind: ddim, num_inference_steps: 10}}
optimizer: {{lr: 3.0e-3, weight_decay: 0.0}}
lr_schedule: constant
lr_warmup_steps: 10
ema: {{power: 0.75, max_value: 0.99}}
batch_size: 16
num_epochs: {steps_epochs}
checkpoint_every_epochs: 1000
val_every_epochs: 1000
log_every_steps: 1
"#,
        path = path.display()
    );
    yaml
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mtdp-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn fit_and_memorise(format: &str, key: &str) {
    let dir = tmp(format);
    make_data(&dir);
    let cfg = config(&dir, format, key, 700);
    let r = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(dir.join("run")),
            ..Default::default()
        },
    )
    .unwrap();
    // the loss of the last steps (mean of 20) against the first step
    let log = std::fs::read_to_string(dir.join("run/train_log.csv")).unwrap();
    let losses: Vec<f64> = log
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(2)?.parse().ok())
        .collect();
    let tail: f64 = losses[losses.len() - 20..].iter().sum::<f64>() / 20.0;
    eprintln!(
        "{format}: {} steps, first loss {:.4}, last-20 mean {tail:.4}",
        r.steps, losses[0]
    );
    assert!(
        tail < losses[0] / 5.0,
        "{format}: loss fell only {:.4} -> {tail:.4}",
        losses[0]
    );
    // the EMA policy reproduces a training window: episode 0, steps 4..12 (obs 4, 5)
    let p = Policy::load(&dir.join("run/latest.safetensors")).unwrap();
    let obs_at = |t: f32| [(t / 4.0).sin(), (t / 4.0).cos(), t / 20.0, 1.0];
    let o: Vec<f32> = [4.0, 5.0].iter().flat_map(|&t| obs_at(t)).collect();
    let mut batch = ObsBatch::default();
    batch.low_dim.insert(
        key.into(),
        Tensor::from_vec(o, (1, 2, 4), &Device::Cpu).unwrap(),
    );
    let chunk = p
        .predict(
            &batch,
            &PredictOptions {
                seed: 1,
                ..Default::default()
            },
        )
        .unwrap();
    let pred = chunk
        .action
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // executed steps are [To-1, To-1+Ta) of the window starting at obs step 4: t = 5..9
    let mut worst = 0f32;
    for (i, t) in (5..9).enumerate() {
        let ob = obs_at(t as f32);
        let want = [
            50.0 * (ob[0] + ob[1]) + 100.0,
            50.0 * (ob[0] - ob[1]) + 100.0,
        ];
        for j in 0..2 {
            worst = worst.max((pred[2 * i + j] - want[j]).abs());
        }
    }
    // the actions span about 140 units; 10% of that is the tolerance
    eprintln!("{format}: worst action error {worst:.2} (units; actions span ~140)");
    assert!(worst < 14.0, "{format}: memorised window off by {worst}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn zarr_training_fits_and_memorises() {
    fit_and_memorise("zarr", "state");
}

#[test]
fn robomimic_training_fits_and_memorises() {
    fit_and_memorise("hdf5", "robot0_eef_pos");
}

fn raw_weights(run: &Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(run.join("latest.state.safetensors"), &Device::Cpu).unwrap()
}

/// The largest absolute difference between two runs' raw weights.
fn max_weight_diff(a: &Path, b: &Path) -> f32 {
    let (a, b) = (raw_weights(a), raw_weights(b));
    assert_eq!(a.len(), b.len());
    let mut worst = 0f32;
    for (k, ta) in &a {
        let d = (ta - &b[k])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        worst = worst.max(d);
    }
    worst
}

#[test]
fn resume_continues_exactly() {
    resume_case(1);
}

/// Data-parallel training (two workers, each with its own shard of every batch) resumes exactly
/// too, keeps the worker count it started with even when the config on `--resume` says another,
/// and is a different run from the single-worker one (its shards draw their own noise).
#[test]
fn data_parallel_resume_continues_exactly() {
    let dir = resume_case(2);
    let single = dir.join("single");
    let cfg = config(&dir, "zarr", "state", 20);
    let mut one = cfg.clone();
    one.workers = 1;
    train(
        &one,
        &TrainOptions {
            out_dir: Some(single.clone()),
            max_steps: Some(12),
            ..Default::default()
        },
    )
    .unwrap();
    let d = max_weight_diff(&single, &dir.join("straight"));
    assert!(d > 1e-4, "one and two workers gave the same weights ({d})");
    // a run started with 2 workers and resumed under a config that says 1 continues with 2
    let mixed = dir.join("mixed");
    let mut two = cfg.clone();
    two.workers = 2;
    train(
        &two,
        &TrainOptions {
            out_dir: Some(mixed.clone()),
            max_steps: Some(6),
            ..Default::default()
        },
    )
    .unwrap();
    train(
        &one,
        &TrainOptions {
            out_dir: Some(mixed.clone()),
            max_steps: Some(12),
            resume: true,
            ..Default::default()
        },
    )
    .unwrap();
    let d = max_weight_diff(&mixed, &dir.join("straight"));
    assert!(
        d <= 1e-6,
        "resumed with another config's workers: differs by {d}"
    );
    // what the CLI reads before training, to give each worker one core
    let resume = TrainOptions {
        out_dir: Some(mixed.clone()),
        resume: true,
        ..Default::default()
    };
    assert_eq!(planned_workers(&one, &resume), 2);
    assert_eq!(planned_workers(&one, &TrainOptions::default()), 1);
    std::fs::remove_dir_all(&dir).ok();
}

/// N steps, stop, resume, N steps equals 2N steps straight, with `workers` data-parallel
/// workers; returns the folder (with `straight/` and `split/`).
fn resume_case(workers: usize) -> PathBuf {
    let dir = tmp(&format!("resume{workers}"));
    make_data(&dir);
    let mut cfg = config(&dir, "zarr", "state", 20);
    cfg.workers = workers;
    let straight = dir.join("straight");
    train(
        &cfg,
        &TrainOptions {
            out_dir: Some(straight.clone()),
            max_steps: Some(12),
            ..Default::default()
        },
    )
    .unwrap();
    let split = dir.join("split");
    let first = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(split.clone()),
            max_steps: Some(6),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(first.stopped_early);
    // a second run into the same folder without --resume is refused
    let e = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(split.clone()),
            max_steps: Some(12),
            ..Default::default()
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("--resume"), "{e}");
    let second = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(split.clone()),
            max_steps: Some(12),
            resume: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(second.steps, 12);
    let worst = max_weight_diff(&straight, &split);
    assert!(
        worst <= 1e-6,
        "{workers} worker(s): resumed weights differ by {worst}"
    );
    dir
}

/// `mtdp train` stops cleanly on SIGINT: exit status 0, a loadable `latest` checkpoint and
/// training state at the step it stopped, and `--resume` continues from that step.
#[test]
fn ctrl_c_saves_and_resume_continues() {
    let dir = tmp("ctrlc");
    make_data(&dir);
    let cfg_path = dir.join("train.yaml");
    std::fs::write(&cfg_path, config_yaml(&dir, "zarr", "state", 1_000_000)).unwrap();
    let run = dir.join("run");
    let bin = env!("CARGO_BIN_EXE_mtdp");
    let child = Command::new(bin)
        .args(["train", "--quiet", "--config"])
        .arg(&cfg_path)
        .arg("--out")
        .arg(&run)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // wait until it has logged some steps, then interrupt it
    let log = run.join("train_log.csv");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |s| s.lines().count()) < 20 {
        assert!(
            t0.elapsed().as_secs() < 120,
            "no training steps logged in 120 s"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "exit {:?}\n{stdout}\n{stderr}",
        out.status
    );
    assert!(stderr.contains("stopping: saving a checkpoint"), "{stderr}");
    assert!(
        stdout.contains("stopped early; continue with --resume"),
        "{stdout}"
    );
    let steps: u64 = stdout.split_whitespace().next().unwrap().parse().unwrap();
    assert!(steps >= 19, "stopped after {steps} steps");
    Policy::load(&run.join("latest.safetensors")).expect("latest checkpoint loads");
    assert!(run.join("latest.state.safetensors").exists());
    // resume for 5 more steps: the log continues from the saved step
    let out = Command::new(bin)
        .args(["train", "--quiet", "--resume", "--max-steps"])
        .arg((steps + 5).to_string())
        .arg("--config")
        .arg(&cfg_path)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let resumed: u64 = String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(resumed, steps + 5);
    let last_step: u64 = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .last()
        .and_then(|l| l.split(',').next().map(str::to_owned))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(last_step, steps + 5);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_dataset_errors_name_the_file_and_key() {
    let dir = tmp("bad");
    make_data(&dir);
    let mut cfg = config(&dir, "zarr", "state", 1);
    cfg.policy.obs.low_dim[0].name = "velocity".into();
    let e = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(dir.join("r1")),
            ..Default::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("pusht.zarr") && e.contains("velocity"), "{e}");
    let mut cfg = config(&dir, "zarr", "state", 1);
    cfg.dataset.path = dir.join("missing.zarr");
    let e = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(dir.join("r2")),
            ..Default::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("missing.zarr"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Both engines train the same config: the run's metadata names the engine, precision and GEMM
/// path; the reference engine resumes exactly too; `--resume` under the other engine is
/// refused with the reason; an f32 fast run and the reference run start from the same weights
/// and stay close (same batches, same noise; only rounding differs).
#[test]
fn engines_record_themselves_and_resume_only_as_themselves() {
    use mtdp::train::config::{Engine, PrecisionChoice};
    let dir = tmp("engines");
    make_data(&dir);
    let base = config(&dir, "zarr", "state", 20);
    let run = |engine: Engine, precision: PrecisionChoice, out: &str, steps: u64, resume: bool| {
        let mut cfg = base.clone();
        cfg.engine = Some(engine);
        cfg.precision = precision;
        train(
            &cfg,
            &TrainOptions {
                out_dir: Some(dir.join(out)),
                max_steps: Some(steps),
                resume,
                ..Default::default()
            },
        )
    };
    run(Engine::Reference, PrecisionChoice::F32, "ref", 12, false).unwrap();
    run(
        Engine::Reference,
        PrecisionChoice::F32,
        "ref_split",
        6,
        false,
    )
    .unwrap();
    run(
        Engine::Reference,
        PrecisionChoice::F32,
        "ref_split",
        12,
        true,
    )
    .unwrap();
    let d = max_weight_diff(&dir.join("ref"), &dir.join("ref_split"));
    assert!(d <= 1e-6, "reference engine: resumed weights differ by {d}");
    run(Engine::Fast, PrecisionChoice::F32, "fast", 12, false).unwrap();
    let d = max_weight_diff(&dir.join("ref"), &dir.join("fast"));
    assert!(
        d > 0.0 && d < 2e-3,
        "fast f32 and reference after 12 steps differ by {d}"
    );
    let meta = |out: &str| {
        let bytes = std::fs::read(dir.join(out).join("latest.safetensors")).unwrap();
        let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        m.metadata().clone().unwrap_or_default()
    };
    let m = meta("fast");
    assert_eq!(m.get("mtdp.train.engine").map(String::as_str), Some("fast"));
    assert_eq!(
        m.get("mtdp.train.precision").map(String::as_str),
        Some("f32")
    );
    assert!(m.contains_key("mtdp.train.isa"), "{m:?}");
    assert_eq!(
        meta("ref").get("mtdp.train.engine").map(String::as_str),
        Some("reference")
    );
    // another engine (or precision) on --resume is refused, naming what the state has
    let e = run(Engine::Reference, PrecisionChoice::F32, "fast", 18, true)
        .err()
        .unwrap();
    assert!(e.to_string().contains("engine: fast"), "{e}");
    // the reference engine has no bf16
    let e = run(
        Engine::Reference,
        PrecisionChoice::Bf16,
        "refbf16",
        2,
        false,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("engine: fast"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A diverging run stops at the step whose loss is not finite, with a message naming it and
/// how to go on; a network the fast engine does not train is refused by `engine: fast` with
/// the engine to use, and trains on the reference engine by default.
#[test]
fn divergence_names_the_step_and_unsupported_families_name_the_engine() {
    let dir = tmp("diverge");
    make_data(&dir);
    let mut cfg = config(&dir, "zarr", "state", 20);
    cfg.optimizer.lr = 1e12;
    cfg.lr_warmup_steps = 0;
    let e = train(
        &cfg,
        &TrainOptions {
            out_dir: Some(dir.join("run")),
            max_steps: Some(40),
            ..Default::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("at step") || e.contains("gradient norm"),
        "divergence error: {e}"
    );
    // the UNets train on the fast engine; diffusion_policy's encoder-only DP-Transformer
    // (time_as_cond: false) does not, and is told which engine does
    let mut unet = config(&dir, "zarr", "state", 20);
    unet.engine = Some(mtdp::train::config::Engine::Fast);
    unet.policy.model = mtdp::presets::policy_config("tiny", "dp_unet")
        .unwrap()
        .model;
    let (engine, _) = unet.resolved_engine().unwrap();
    assert_eq!(engine, mtdp::train::config::Engine::Fast);
    let mut enc = config(&dir, "zarr", "state", 20);
    enc.engine = Some(mtdp::train::config::Engine::Fast);
    let mut model = mtdp::presets::policy_config("tiny", "dp_transformer")
        .unwrap()
        .model;
    if let mtdp::model::ModelConfig::DpTransformer(c) = &mut model {
        c.time_as_cond = false;
    }
    enc.policy.model = model;
    let e = enc.resolved_engine().err().unwrap().to_string();
    assert!(e.contains("engine: reference"), "{e}");
    enc.engine = None;
    let (engine, _) = enc.resolved_engine().unwrap();
    assert_eq!(engine, mtdp::train::config::Engine::Reference);
    std::fs::remove_dir_all(&dir).ok();
}
