//! The training loop.
//!
//! Reproducible and resumable: step k always uses the RNG seeded from (seed, k) and the batch
//! order of epoch e is a function of (seed, e), so `--resume` after a stop continues exactly as
//! if the run had not stopped (the LR schedule spans `num_epochs`; `max_steps` only stops early).
//!
//! The run folder holds `train_log.csv` (`step,epoch,loss,lr,grad_norm,ema_decay,val_loss,
//! samples_per_s,elapsed_s`), `loss.png`, `latest.safetensors` (the shipped weights: EMA unless
//! `use_ema: false`), `best.safetensors` (lowest validation loss), `epoch_NNNN.safetensors`
//! every `checkpoint_every_epochs`, `latest.state.safetensors` (raw weights, EMA, optimizer
//! moments: what `--resume` reads) and `config.yaml` (the config used). With
//! [`TrainOptions::profile`] every step prints its forward / backward / optimizer times to
//! stderr.
//!
//! Two engines train the same policies from the same data streams: `reference` (candle
//! autograd) and `fast` ([`crate::engine`], see [`super::fast`]); the run's metadata records
//! the engine, the precision and the GEMM path.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::SeedableRng;

use super::config::Engine;
use super::ema::Ema;
use super::fast::FastBackend;
use super::lr::lr_at;
use super::optim::AdamW;
use super::plot::loss_curve;
use super::TrainConfig;
use crate::dataset::sequence::{Batch, EpochPlan, SequenceConfig, SequenceDataset};
use crate::dataset::LoadedDataset;
use crate::normalizer::{Affine, LinearNormalizer};
use crate::policy::{ObsBatch, Policy};
use crate::{Error, Result};

/// Command-line overrides and controls of one run.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    pub dataset: Option<PathBuf>,
    pub max_steps: Option<u64>,
    pub out_dir: Option<PathBuf>,
    pub resume: bool,
    /// Set to stop cleanly (save, then return) at the next step boundary.
    pub stop: Option<Arc<AtomicBool>>,
    /// Draw a progress bar (on stderr).
    pub progress: bool,
    /// Print every step's forward / backward / optimizer times to stderr.
    pub profile: bool,
}

/// What a finished (or stopped) run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub out_dir: PathBuf,
    pub steps: u64,
    pub epochs: u64,
    pub first_loss: f64,
    pub last_loss: f64,
    pub best_val_loss: Option<f64>,
    pub samples_per_s: f64,
    pub stopped_early: bool,
}

/// A seed for step `step` of a run seeded with `seed` (splitmix64 of both).
fn step_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed
        .wrapping_add(step.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(0x6A09_E667_F3BC_C909);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

pub(crate) fn to_obs_batch(
    policy_cfg: &crate::config::PolicyConfig,
    b: &Batch,
    dev: &Device,
) -> Result<(ObsBatch, Tensor)> {
    let mut obs = ObsBatch::default();
    for c in &policy_cfg.obs.cameras {
        let a = b
            .obs
            .get(&c.name)
            .ok_or_else(|| Error::input(format!("batch has no camera `{}`", c.name)))?;
        obs.images.insert(c.name.clone(), a.to_tensor(dev)?);
    }
    for l in &policy_cfg.obs.low_dim {
        let a = b
            .obs
            .get(&l.name)
            .ok_or_else(|| Error::input(format!("batch has no low-dim key `{}`", l.name)))?;
        obs.low_dim.insert(l.name.clone(), a.to_tensor(dev)?);
    }
    Ok((obs, b.action.to_tensor(dev)?))
}

/// Fits the normalizer on the training buffer: every low-dim key and `action`.
fn fit_normalizer(
    cfg: &TrainConfig,
    ds: &SequenceDataset,
    dev: &Device,
) -> Result<LinearNormalizer> {
    let mut n = LinearNormalizer::default();
    let buf = ds.buffer();
    for l in &cfg.policy.obs.low_dim {
        n.insert(
            l.name.clone(),
            Affine::fit(&buf.rows_tensor(&l.name, dev)?, cfg.normalizer)?,
        );
    }
    n.insert(
        "action",
        Affine::fit(&buf.rows_tensor("action", dev)?, cfg.normalizer)?,
    );
    Ok(n)
}

/// (step, loss) points of a curve.
type Series = Vec<(u64, f64)>;

struct CsvLog {
    file: std::fs::File,
}

const CSV_HEADER: &str = "step,epoch,loss,lr,grad_norm,ema_decay,val_loss,samples_per_s,elapsed_s";

impl CsvLog {
    /// Opens the log; on resume keeps only the rows up to `resume_step`.
    fn open(path: &Path, resume_step: Option<u64>) -> Result<(Self, Series, Series)> {
        let io = |e| Error::Io {
            path: path.into(),
            source: e,
        };
        let mut kept = vec![CSV_HEADER.to_string()];
        let (mut train, mut val) = (vec![], vec![]);
        if let (Some(rs), Ok(text)) = (resume_step, std::fs::read_to_string(path)) {
            for line in text.lines().skip(1) {
                let f: Vec<&str> = line.split(',').collect();
                let step: u64 = f.first().and_then(|s| s.parse().ok()).unwrap_or(u64::MAX);
                if step <= rs {
                    kept.push(line.to_string());
                    if let Some(l) = f.get(2).and_then(|s| s.parse().ok()) {
                        train.push((step, l));
                    }
                    if let Some(v) = f.get(6).and_then(|s| s.parse().ok()) {
                        val.push((step, v));
                    }
                }
            }
        }
        let mut file = std::fs::File::create(path).map_err(io)?;
        writeln!(file, "{}", kept.join("\n")).map_err(io)?;
        Ok((Self { file }, train, val))
    }

    fn row(&mut self, fields: &[String]) {
        let _ = writeln!(self.file, "{}", fields.join(","));
        let _ = self.file.flush();
    }
}

/// The optimizer state of the engine a run trains on.
enum EngineState {
    /// candle autograd, AdamW and EMA over candle tensors.
    Reference { opt: AdamW, ema: Ema },
    /// The fast engine (flat buffers).
    Fast(Box<FastBackend>),
}

/// What one optimizer step reports.
struct StepOut {
    loss: f64,
    samples: usize,
    gnorm: f64,
    decay: f64,
    t_fwd: f64,
    t_bwd: f64,
    t_opt: f64,
}

struct Run<'a> {
    cfg: &'a TrainConfig,
    out: PathBuf,
    policy: Policy,
    vars: BTreeMap<String, Var>,
    engine: EngineState,
    /// `engine`, `precision` and `isa` of this run, as written to its metadata.
    engine_meta: [(&'static str, String); 3],
    step: u64,
    epoch: u64,
    batch_in_epoch: usize,
    best_val: Option<f64>,
    /// Data-parallel workers (see [`TrainConfig::workers`]).
    workers: usize,
}

/// What one shard of a step returns: its loss, its sample count, its gradients and the
/// forward / backward times.
struct ShardOut {
    loss: f64,
    samples: usize,
    grads: GradStore,
    t_fwd: f64,
    t_bwd: f64,
}

/// Salt of shard `k`'s random streams; shard 0 keeps the step's own streams, so one worker
/// gives exactly the single-threaded run.
fn shard_salt(k: usize) -> u64 {
    (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// Splits a batch's sample indices into at most `n` contiguous shards of near-equal size.
fn shards(idx: &[usize], n: usize) -> Vec<&[usize]> {
    let n = n.clamp(1, idx.len().max(1));
    let (q, r) = (idx.len() / n, idx.len() % n);
    let mut out = Vec::with_capacity(n);
    let mut s = 0;
    for k in 0..n {
        let len = q + usize::from(k < r);
        out.push(&idx[s..s + len]);
        s += len;
    }
    out
}

impl Run<'_> {
    /// Forward and backward of one shard of step `self.step` (on the calling thread).
    fn shard_step(&self, data: &SequenceDataset, idx: &[usize], k: usize) -> Result<ShardOut> {
        let cfg = self.cfg;
        let dev = Device::Cpu;
        let batch = data.batch(idx)?;
        let (obs, act) = to_obs_batch(&cfg.policy, &batch, &dev)?;
        let mut rng = StdRng::seed_from_u64(step_seed(cfg.seed, self.step) ^ shard_salt(k));
        crate::nn::seed_dropout(step_seed(cfg.seed ^ 0xD0D0, self.step) ^ shard_salt(k));
        let tp = Instant::now();
        let loss = self.policy.loss(&obs, &act, &mut rng)?;
        let loss_v = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let t_fwd = tp.elapsed().as_secs_f64();
        if !loss_v.is_finite() {
            return Err(Error::input(format!(
                "loss is {loss_v} at step {}: training diverged (lower the learning rate)",
                self.step
            )));
        }
        let tp = Instant::now();
        let grads = loss.backward()?;
        Ok(ShardOut {
            loss: loss_v,
            samples: idx.len(),
            grads,
            t_fwd,
            t_bwd: tp.elapsed().as_secs_f64(),
        })
    }

    /// Forward and backward of a whole batch, split over the workers: the mean loss and the
    /// gradients of the mean (each shard's weighted by its share of the samples).
    fn batch_step(&self, data: &SequenceDataset, idx: &[usize]) -> Result<ShardOut> {
        let parts = shards(idx, self.workers);
        if parts.len() == 1 {
            return self.shard_step(data, idx, 0);
        }
        let start = Instant::now();
        let outs: Vec<Result<ShardOut>> = std::thread::scope(|s| {
            let handles: Vec<_> = parts
                .iter()
                .enumerate()
                .map(|(k, part)| s.spawn(move || self.shard_step(data, part, k)))
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(Error::input("a training worker thread panicked")))
                })
                .collect()
        });
        let outs: Vec<ShardOut> = outs.into_iter().collect::<Result<_>>()?;
        let total: usize = outs.iter().map(|o| o.samples).sum();
        let w = |o: &ShardOut| o.samples as f64 / total as f64;
        let mut grads = GradStore::default();
        for var in self.vars.values() {
            let mut acc: Option<Tensor> = None;
            for o in &outs {
                if let Some(g) = o.grads.get(var.as_tensor()) {
                    let g = (g * w(o))?;
                    acc = Some(match acc {
                        Some(a) => (a + g)?,
                        None => g,
                    });
                }
            }
            if let Some(a) = acc {
                grads.insert(var.as_tensor(), a);
            }
        }
        // the slowest shard's forward; "backward" is the rest of the step's wall time (the
        // shards' backward passes and the gradient reduction)
        let t_fwd = outs.iter().map(|o| o.t_fwd).fold(0.0, f64::max);
        Ok(ShardOut {
            loss: outs.iter().map(|o| o.loss * w(o)).sum(),
            samples: total,
            grads,
            t_fwd,
            t_bwd: (start.elapsed().as_secs_f64() - t_fwd).max(0.0),
        })
    }

    /// One optimizer step on the batch `idx` at learning rate `lr`.
    fn train_step(&mut self, data: &SequenceDataset, idx: &[usize], lr: f64) -> Result<StepOut> {
        let step = self.step;
        let check = |loss: f64| -> Result<()> {
            if loss.is_finite() {
                Ok(())
            } else {
                Err(Error::input(format!(
                    "loss is {loss} at step {step}: training diverged (lower the learning \
                     rate); the last checkpoint and state are kept, --resume continues from them"
                )))
            }
        };
        if let EngineState::Fast(fast) = &mut self.engine {
            let parts = shards(idx, self.workers);
            let seeds: Vec<(u64, u64)> = (0..parts.len())
                .map(|k| {
                    (
                        step_seed(self.cfg.seed, step) ^ shard_salt(k),
                        step_seed(self.cfg.seed ^ 0xD0D0, step) ^ shard_salt(k),
                    )
                })
                .collect();
            let st = fast.compute(&self.policy, data, &parts, &seeds)?;
            check(st.loss)?;
            let tp = Instant::now();
            let (gnorm, decay) = fast.apply(lr)?;
            return Ok(StepOut {
                loss: st.loss,
                samples: st.samples,
                gnorm,
                decay,
                t_fwd: st.t_fwd,
                t_bwd: st.t_bwd,
                t_opt: tp.elapsed().as_secs_f64(),
            });
        }
        let out = self.batch_step(data, idx)?;
        check(out.loss)?;
        let tp = Instant::now();
        let EngineState::Reference { opt, ema } = &mut self.engine else {
            unreachable!("the fast engine returned above");
        };
        let gnorm = opt.step(&out.grads, lr)?;
        let decay = ema.update(&self.vars)?;
        Ok(StepOut {
            loss: out.loss,
            samples: out.samples,
            gnorm,
            decay,
            t_fwd: out.t_fwd,
            t_bwd: out.t_bwd,
            t_opt: tp.elapsed().as_secs_f64(),
        })
    }

    fn raw_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        match &self.engine {
            EngineState::Fast(f) => f.raw_weights(),
            EngineState::Reference { .. } => self
                .vars
                .iter()
                .map(|(k, v)| Ok((k.clone(), v.as_tensor().detach().copy()?)))
                .collect(),
        }
    }

    fn ema_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        match &self.engine {
            EngineState::Fast(f) => f.ema_weights(),
            EngineState::Reference { ema, .. } => Ok(ema.weights.clone()),
        }
    }

    fn shipped_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        if self.cfg.use_ema {
            self.ema_weights()
        } else {
            self.raw_weights()
        }
    }

    fn meta(&self, extra: &[(&str, String)]) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("train.name".into(), self.cfg.name.clone());
        m.insert("train.step".into(), self.step.to_string());
        m.insert("train.epoch".into(), self.epoch.to_string());
        m.insert(
            "train.weights".into(),
            if self.cfg.use_ema { "ema" } else { "raw" }.into(),
        );
        for (k, v) in self.engine_meta.iter() {
            m.insert(format!("train.{k}"), v.clone());
        }
        for (k, v) in extra {
            m.insert((*k).into(), v.clone());
        }
        m
    }

    fn save_policy(&self, name: &str, extra: &[(&str, String)]) -> Result<()> {
        self.policy.save(
            &self.out.join(name),
            self.shipped_weights()?,
            &self.meta(extra),
        )
    }

    /// Everything `--resume` needs.
    fn save_state(&self) -> Result<()> {
        let mut t = BTreeMap::new();
        for (k, v) in self.raw_weights()? {
            t.insert(format!("raw.{k}"), v);
        }
        for (k, v) in self.ema_weights()? {
            t.insert(format!("ema.{k}"), v);
        }
        let ema_updates = match &self.engine {
            EngineState::Reference { opt, ema } => {
                t.extend(opt.state_tensors()?);
                ema.updates()
            }
            EngineState::Fast(f) => {
                t.extend(f.opt_tensors()?);
                f.ema_updates()
            }
        };
        let mut meta: HashMap<String, String> = HashMap::new();
        meta.insert("step".into(), self.step.to_string());
        meta.insert("epoch".into(), self.epoch.to_string());
        meta.insert("batch_in_epoch".into(), self.batch_in_epoch.to_string());
        meta.insert("ema_updates".into(), ema_updates.to_string());
        for (k, v) in self.engine_meta.iter() {
            meta.insert((*k).into(), v.clone());
        }
        meta.insert(
            "best_val".into(),
            self.best_val.map(|v| v.to_string()).unwrap_or_default(),
        );
        meta.insert("name".into(), self.cfg.name.clone());
        meta.insert("workers".into(), self.workers.to_string());
        let path = self.out.join("latest.state.safetensors");
        let tmp = self.out.join("latest.state.safetensors.tmp");
        let data: Vec<(String, Tensor)> = t.into_iter().collect();
        safetensors::tensor::serialize_to_file(
            data.iter().map(|(k, v)| (k.as_str(), v)),
            Some(meta),
            &tmp,
        )
        .map_err(|e| Error::checkpoint(&path, format!("cannot write: {e}")))?;
        std::fs::rename(&tmp, &path).map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?;
        Ok(())
    }

    fn load_state(&mut self) -> Result<()> {
        let path = self.out.join("latest.state.safetensors");
        let bytes = std::fs::read(&path).map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| Error::checkpoint(&path, format!("not a training state file: {e}")))?;
        let meta = meta.metadata().clone().unwrap_or_default();
        let get = |k: &str| -> Result<u64> {
            meta.get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| Error::checkpoint(&path, format!("training state has no `{k}`")))
        };
        if meta.get("name") != Some(&self.cfg.name) {
            return Err(Error::checkpoint(
                &path,
                format!(
                    "belongs to run `{}`, not `{}`",
                    meta.get("name").cloned().unwrap_or_default(),
                    self.cfg.name
                ),
            ));
        }
        for key in ["engine", "precision"] {
            let ours = &self
                .engine_meta
                .iter()
                .find(|(k, _)| *k == key)
                .map(|(_, v)| v.clone());
            // states written before the fast engine existed are the reference engine's, f32
            let saved = meta
                .get(key)
                .cloned()
                .unwrap_or_else(|| if key == "engine" { "reference" } else { "f32" }.to_string());
            if ours.as_ref() != Some(&saved) {
                return Err(Error::checkpoint(
                    &path,
                    format!(
                        "was trained with {key}: {saved}, the config asks for {}: set {key}: \
                         {saved} to resume it exactly",
                        ours.clone().unwrap_or_default()
                    ),
                ));
            }
        }
        let ts = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
        self.step = get("step")?;
        self.epoch = get("epoch")?;
        self.batch_in_epoch = get("batch_in_epoch")? as usize;
        self.best_val = meta.get("best_val").and_then(|v| v.parse().ok());
        self.workers = state_workers(&meta);
        let ema_updates = get("ema_updates")?;
        let EngineState::Reference { opt, ema } = &mut self.engine else {
            if let EngineState::Fast(f) = &mut self.engine {
                f.restore(&ts, self.step, ema_updates)?;
                f.set_workers(self.workers);
            }
            return Ok(());
        };
        for (k, v) in &self.vars {
            let t = ts.get(&format!("raw.{k}")).ok_or_else(|| {
                Error::checkpoint(
                    &path,
                    format!("no weight `raw.{k}` (was the model config changed?)"),
                )
            })?;
            if t.dims() != v.dims() {
                return Err(Error::checkpoint(
                    &path,
                    format!(
                        "`raw.{k}` has shape {:?}, the model has {:?}",
                        t.dims(),
                        v.dims()
                    ),
                ));
            }
            v.set(t)?;
        }
        let ema_weights: BTreeMap<String, Tensor> = self
            .vars
            .keys()
            .map(|k| {
                ts.get(&format!("ema.{k}"))
                    .cloned()
                    .map(|t| (k.clone(), t))
                    .ok_or_else(|| Error::checkpoint(&path, format!("no EMA weight `ema.{k}`")))
            })
            .collect::<Result<_>>()?;
        ema.restore(ema_weights, ema_updates);
        opt.load_state(&ts, self.step)?;
        Ok(())
    }

    /// Mean denoising loss of the shipped weights on (up to `val_batches`) validation batches,
    /// with a fixed RNG so that values are comparable across epochs.
    fn validate(&self, val: &SequenceDataset) -> Result<Option<f64>> {
        if val.is_empty() {
            return Ok(None);
        }
        let p = Policy::from_tensors(
            self.policy.config().clone(),
            self.shipped_weights()?,
            self.policy.normalizer().clone(),
            &Device::Cpu,
        )?;
        let plan = EpochPlan::new(val.len(), self.cfg.batch_size, None, false);
        let n = if self.cfg.val_batches == 0 {
            plan.n_batches()
        } else {
            plan.n_batches().min(self.cfg.val_batches)
        };
        let mut rng = StdRng::seed_from_u64(step_seed(self.cfg.seed, u64::MAX));
        let mut total = 0.0;
        for b in 0..n {
            let batch = val.batch(plan.batch(b))?;
            let (obs, act) = to_obs_batch(p.config(), &batch, &Device::Cpu)?;
            total += p.loss_t(&obs, &act, &mut rng, false)?.to_scalar::<f32>()? as f64;
        }
        Ok(Some(total / n.max(1) as f64))
    }

    /// Validates (see [`Self::validate`]), logs the row of `epoch` and keeps `best` up to date.
    fn validate_and_log(
        &mut self,
        val: &SequenceDataset,
        epoch: u64,
        prog: &mut Progress,
    ) -> Result<()> {
        let Some(v) = self.validate(val)? else {
            return Ok(());
        };
        prog.val(self.step, epoch, v);
        if self.best_val.map(|b| v < b).unwrap_or(true) {
            self.best_val = Some(v);
            self.save_policy("best.safetensors", &[("train.val_loss", v.to_string())])?;
        }
        Ok(())
    }

    /// The end of an epoch: validation every `val_every_epochs` (and after the last), an
    /// `epoch_NNNN` checkpoint every `checkpoint_every_epochs`, `latest` and the resumable
    /// state always.
    fn end_epoch(&mut self, val: &SequenceDataset, prog: &mut Progress) -> Result<()> {
        let cfg = self.cfg;
        self.epoch += 1;
        self.batch_in_epoch = 0;
        let e = self.epoch;
        if e.is_multiple_of(cfg.val_every_epochs) || e == cfg.num_epochs {
            self.validate_and_log(val, e - 1, prog)?;
        }
        if e.is_multiple_of(cfg.checkpoint_every_epochs) {
            self.save_policy(&format!("epoch_{e:04}.safetensors"), &[])?;
        }
        self.save_policy("latest.safetensors", &[])?;
        self.save_state()?;
        prog.curve(&self.out);
        Ok(())
    }

    /// The run of `cfg` in `out`: its data, the policy initialised from `cfg.seed` with the
    /// normalizer fitted on the training windows, the engine; with `opts.resume` the saved
    /// state (weights, optimizer, position) loaded over it.
    fn open<'a>(
        cfg: &'a TrainConfig,
        opts: &TrainOptions,
        out: &Path,
    ) -> Result<(Run<'a>, LoadedDataset)> {
        let dev = Device::Cpu;
        let seq = SequenceConfig::for_policy(&cfg.policy);
        let data = cfg.dataset.load(&cfg.policy.obs, &seq)?;
        if data.train.is_empty() {
            return Err(Error::dataset(
                &cfg.dataset.path,
                "no training windows (too few or too short episodes?)",
            ));
        }
        let normalizer = fit_normalizer(cfg, &data.train, &dev)?;
        let (policy, varmap) =
            Policy::init_trainable(cfg.policy.clone(), normalizer, cfg.seed, &dev)?;
        let vars = crate::checkpoint::varmap_vars(&varmap)?;
        let workers = planned_workers(cfg, opts);
        let (engine, engine_meta) = build_engine(cfg, &policy, &vars, workers)?;
        let mut run = Run {
            cfg,
            out: out.to_path_buf(),
            policy,
            vars,
            engine,
            engine_meta,
            step: 0,
            epoch: 0,
            batch_in_epoch: 0,
            best_val: None,
            workers,
        };
        if opts.resume {
            run.load_state()?;
        }
        Ok((run, data))
    }
}

/// The workers a saved run continues with: the ones it started with, so that resuming
/// reproduces a straight run exactly (states written before data-parallel training were
/// single-threaded: 1).
fn state_workers(meta: &HashMap<String, String>) -> usize {
    meta.get("workers")
        .and_then(|v| v.parse().ok())
        .unwrap_or(1)
}

/// The `__metadata__` of a safetensors file, read from its header alone (not the tensors).
fn read_header_metadata(path: &Path) -> Option<HashMap<String, String>> {
    let mut f = std::fs::File::open(path).ok()?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).ok()?;
    let mut header = vec![0u8; usize::try_from(u64::from_le_bytes(len)).ok()?];
    f.read_exact(&mut header).ok()?;
    let mut json: HashMap<String, serde_json::Value> = serde_json::from_slice(&header).ok()?;
    serde_json::from_value(json.remove("__metadata__")?).ok()
}

/// The optimizer state of the engine `cfg` asks for, and its metadata (`engine`,
/// `precision`, `isa`).
fn build_engine(
    cfg: &TrainConfig,
    policy: &Policy,
    vars: &BTreeMap<String, Var>,
    workers: usize,
) -> Result<(EngineState, [(&'static str, String); 3])> {
    let choice = cfg.resolved_engine()?;
    Ok(match choice {
        (Engine::Reference, _) => (
            EngineState::Reference {
                opt: AdamW::new(vars.clone(), cfg.optimizer.clone())?,
                ema: Ema::new(vars, cfg.ema.clone())?,
            },
            [
                ("engine", "reference".into()),
                ("precision", "f32".into()),
                ("isa", "candle".into()),
            ],
        ),
        (Engine::Fast, precision) => {
            let isa = super::fast::isa_for(precision)?;
            let fast = FastBackend::new(
                policy,
                vars,
                isa,
                workers,
                cfg.optimizer.clone(),
                cfg.ema.clone(),
            )?;
            (
                EngineState::Fast(Box::new(fast)),
                [
                    ("engine", "fast".into()),
                    ("precision", precision.name().into()),
                    ("isa", isa.name().into()),
                ],
            )
        }
    })
}

/// The data-parallel workers a run started with `opts` will use: the config's
/// ([`TrainConfig::resolved_workers`]) for a new run, the saved state's for `--resume`. The
/// binary reads this before any tensor work, to give each worker one core.
pub fn planned_workers(cfg: &TrainConfig, opts: &TrainOptions) -> usize {
    if !opts.resume {
        return cfg.resolved_workers();
    }
    let out = opts.out_dir.clone().unwrap_or_else(|| cfg.out_dir());
    read_header_metadata(&out.join("latest.state.safetensors"))
        .map_or(1, |meta| state_workers(&meta))
}

/// Trains the policy described by `cfg`.
pub fn train(cfg: &TrainConfig, opts: &TrainOptions) -> Result<TrainSummary> {
    let cfg = with_overrides(cfg, opts)?;
    let out = prepare_run_folder(&cfg, opts.resume)?;
    let (mut run, data) = Run::open(&cfg, opts, &out)?;
    let mut prog = Progress::open(&out, opts.resume.then_some(run.step))?;

    let bs = cfg.batch_size;
    let per_epoch = EpochPlan::new(data.train.len(), bs, None, false).n_batches() as u64;
    let total_steps = per_epoch * cfg.num_epochs;
    let max_steps = cfg.max_steps.unwrap_or(u64::MAX).min(total_steps);
    let bar = progress_bar(max_steps, opts.progress, run.step);
    let mut stopped = false;
    let stop_requested = || {
        opts.stop
            .as_ref()
            .map(|s| s.load(Ordering::SeqCst))
            .unwrap_or(false)
    };

    'epochs: while run.epoch < cfg.num_epochs {
        let plan = EpochPlan::new(data.train.len(), bs, Some((cfg.seed, run.epoch)), false);
        while run.batch_in_epoch < plan.n_batches() {
            if run.step >= max_steps || stop_requested() {
                stopped = run.step < total_steps;
                break 'epochs;
            }
            let lr = lr_at(
                cfg.lr_schedule,
                cfg.optimizer.lr,
                run.step,
                cfg.lr_warmup_steps,
                total_steps,
            );
            let s = run.train_step(&data.train, plan.batch(run.batch_in_epoch), lr)?;
            if opts.profile {
                eprintln!(
                    "{}",
                    profile_line(&run, s.samples, (s.t_fwd, s.t_bwd, s.t_opt))
                );
            }
            run.step += 1;
            run.batch_in_epoch += 1;
            let sps = prog.step(&run, &s, lr);
            bar.set_message(format!(
                "epoch {} loss {:.4} lr {lr:.2e} {sps:.0} samples/s",
                run.epoch, s.loss
            ));
            bar.set_position(run.step);
        }
        run.end_epoch(&data.val, &mut prog)?;
    }
    // a run stopped by max_steps inside an epoch ends with a validation of where it stopped
    // (a Ctrl-C stop does not wait for one)
    if stopped && run.batch_in_epoch > 0 && run.step >= max_steps && !stop_requested() {
        let epoch = run.epoch;
        run.validate_and_log(&data.val, epoch, &mut prog)?;
    }
    run.save_policy("latest.safetensors", &[])?;
    run.save_state()?;
    prog.curve(&out);
    bar.finish_and_clear();
    Ok(TrainSummary {
        out_dir: out,
        steps: run.step,
        epochs: run.epoch,
        first_loss: prog.first_loss,
        last_loss: prog.last_loss,
        best_val_loss: run.best_val,
        samples_per_s: prog.samples_per_s(),
        stopped_early: stopped,
    })
}

/// What a run has logged: `train_log.csv`, the curves of `loss.png`, the losses and samples of
/// this invocation (the summary's figures).
struct Progress {
    log: CsvLog,
    train_pts: Series,
    val_pts: Series,
    t0: Instant,
    first_loss: f64,
    last_loss: f64,
    samples_done: usize,
}

impl Progress {
    /// Opens `out/train_log.csv` (on resume keeping the rows up to `resume_step`).
    fn open(out: &Path, resume_step: Option<u64>) -> Result<Self> {
        let (log, train_pts, val_pts) = CsvLog::open(&out.join("train_log.csv"), resume_step)?;
        Ok(Self {
            log,
            train_pts,
            val_pts,
            t0: Instant::now(),
            first_loss: f64::NAN,
            last_loss: f64::NAN,
            samples_done: 0,
        })
    }

    fn samples_per_s(&self) -> f64 {
        self.samples_done as f64 / self.t0.elapsed().as_secs_f64().max(1e-9)
    }

    /// Records the step `run` has just made (a log row every `log_every_steps`, and the
    /// first); returns the samples/s so far.
    fn step(&mut self, run: &Run, s: &StepOut, lr: f64) -> f64 {
        self.samples_done += s.samples;
        if self.first_loss.is_nan() {
            self.first_loss = s.loss;
        }
        self.last_loss = s.loss;
        let sps = self.samples_per_s();
        if run.step.is_multiple_of(run.cfg.log_every_steps) || run.step == 1 {
            self.train_pts.push((run.step, s.loss));
            self.log.row(&[
                run.step.to_string(),
                run.epoch.to_string(),
                format!("{:.6}", s.loss),
                format!("{lr:.6e}"),
                format!("{:.4}", s.gnorm),
                format!("{:.6}", s.decay),
                String::new(),
                format!("{sps:.1}"),
                format!("{:.1}", self.t0.elapsed().as_secs_f64()),
            ]);
        }
        sps
    }

    /// Records validation loss `v` of `epoch` at `step`.
    fn val(&mut self, step: u64, epoch: u64, v: f64) {
        self.val_pts.push((step, v));
        self.log.row(&[
            step.to_string(),
            epoch.to_string(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            format!("{v:.6}"),
            String::new(),
            format!("{:.1}", self.t0.elapsed().as_secs_f64()),
        ]);
    }

    /// Redraws `out/loss.png` (a plotting failure does not stop training).
    fn curve(&self, out: &Path) {
        let _ = loss_curve(&out.join("loss.png"), &self.train_pts, &self.val_pts);
    }
}

/// `cfg` with the command line's dataset, step budget and run folder applied, validated.
fn with_overrides(cfg: &TrainConfig, opts: &TrainOptions) -> Result<TrainConfig> {
    let mut cfg = cfg.clone();
    if let Some(d) = &opts.dataset {
        cfg.dataset.path = d.clone();
    }
    if let Some(m) = opts.max_steps {
        cfg.max_steps = Some(m);
    }
    if let Some(o) = &opts.out_dir {
        cfg.out_dir = Some(o.clone());
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Creates the run folder (refusing to overwrite a run unless resuming, and to resume
/// nothing) and writes the resolved `config.yaml` into it.
fn prepare_run_folder(cfg: &TrainConfig, resume: bool) -> Result<PathBuf> {
    let out = cfg.out_dir();
    std::fs::create_dir_all(&out).map_err(|e| Error::Io {
        path: out.clone(),
        source: e,
    })?;
    let state_path = out.join("latest.state.safetensors");
    if !resume && state_path.exists() {
        return Err(Error::config(format!(
            "{} already holds a run: pass --resume to continue it, or choose another --out",
            out.display()
        )));
    }
    if resume && !state_path.exists() {
        return Err(Error::config(format!(
            "--resume: {} does not exist",
            state_path.display()
        )));
    }
    let yaml = serde_yaml::to_string(cfg).map_err(|e| Error::config(e.to_string()))?;
    std::fs::write(out.join("config.yaml"), yaml).map_err(|e| Error::Io {
        path: out.join("config.yaml"),
        source: e,
    })?;
    Ok(out)
}

/// The progress bar over `max_steps` (hidden unless `show`), at `start`.
fn progress_bar(max_steps: u64, show: bool, start: u64) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(max_steps)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:25}] {pos}/{len} steps, {per_sec}, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(start);
    bar
}

/// `--profile`'s line for one step: the phases' times (s) and, on the fast engine (which
/// counts its FLOPs), the dense layers' rate.
fn profile_line(run: &Run, samples: usize, (fwd, bwd, opt): (f64, f64, f64)) -> String {
    let total = fwd + bwd + opt;
    let rate = match &run.engine {
        EngineState::Fast(f) => format!(
            ", {:.1} GFLOP/s",
            2.0 * f.macs_per_sample() * samples as f64 / total / 1e9
        ),
        EngineState::Reference { .. } => String::new(),
    };
    format!(
        "step {}: forward {:.1} ms, backward {:.1} ms, optimizer+ema {:.1} ms, total {:.1} ms{rate}",
        run.step,
        fwd * 1e3,
        bwd * 1e3,
        opt * 1e3,
        total * 1e3
    )
}

#[cfg(test)]
mod tests {
    use super::{shard_salt, shards};

    #[test]
    fn shards_cover_the_batch_in_order() {
        let idx: Vec<usize> = (10..17).collect();
        let s = shards(&idx, 2);
        assert_eq!(s, vec![&idx[..4], &idx[4..]]);
        assert_eq!(shards(&idx, 1), vec![&idx[..]]);
        // never more shards than samples, never an empty one
        let s = shards(&idx[..2], 4);
        assert_eq!(s.len(), 2);
        assert!(s.iter().all(|p| p.len() == 1));
        let s = shards(&idx, 3);
        assert_eq!(s.iter().map(|p| p.len()).collect::<Vec<_>>(), vec![3, 2, 2]);
        assert_eq!(s.concat(), idx);
        // shard 0 keeps the single-worker random streams
        assert_eq!(shard_salt(0), 0);
        assert_ne!(shard_salt(1), shard_salt(2));
    }
}
