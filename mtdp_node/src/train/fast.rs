//! The training step on the fast engine ([`crate::engine`]): the network's forward and
//! backward on the engine's kernels, AdamW and the EMA fused over one flat buffer.
//!
//! The data side is shared with the reference engine: [`Policy::training_inputs`] draws the
//! same noise and timesteps from the same per-step streams, so both engines see identical
//! batches. An image policy's vision encoder still runs on candle autograd: the engine hands
//! back d(cond), and the encoder's gradients come from one backward of `sum(cond * dcond)`.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::dataset::sequence::SequenceDataset;
use crate::engine::gemm::{Isa, Precision};
use crate::engine::net::{NetTape, Network};
use crate::engine::ops::MaskRng;
use crate::engine::optim::{FlatAdamW, FlatEma};
use crate::engine::params::Layout;
use crate::engine::transformer::Input;
use crate::policy::Policy;
use crate::train::ema::EmaConfig;
use crate::train::optim::AdamWConfig;
use crate::{Error, Result};

/// One data-parallel worker's buffers, kept across steps.
struct Worker {
    tape: NetTape,
    grads: Vec<f32>,
}

/// What a step of the fast engine reports.
pub struct FastStep {
    pub loss: f64,
    pub samples: usize,
    pub t_fwd: f64,
    pub t_bwd: f64,
}

/// The fast engine's training state: parameters, gradients, optimizer moments and EMA in
/// flat buffers of one [`Layout`].
pub struct FastBackend {
    net: Network,
    /// The action horizon (the UNet's sequence length).
    horizon: usize,
    layout: Layout,
    pub isa: Isa,
    params: Vec<f32>,
    grads: Vec<f32>,
    opt: FlatAdamW,
    ema: FlatEma,
    workers: Vec<Worker>,
    /// The vision encoder's variables (trained through candle) and their ranges.
    vision: Vec<(Range<usize>, Var)>,
}

/// Whether the fast engine trains `policy`'s network: every family, except diffusion_policy's
/// encoder-only DP-Transformer (`time_as_cond: false`).
pub fn supports(cfg: &crate::config::PolicyConfig) -> bool {
    !matches!(&cfg.model, crate::model::ModelConfig::DpTransformer(c) if !c.time_as_cond)
}

/// The GEMM path of `precision` on this machine, or why there is none.
pub fn isa_for(precision: Precision) -> Result<Isa> {
    Isa::best(precision).ok_or_else(|| {
        Error::config(format!(
            "precision: {} needs AMX or AVX-512 BF16, which this CPU does not have \
             (use precision: auto to train in f32 where bf16 is missing)",
            precision.name()
        ))
    })
}

fn tensor_values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

impl FastBackend {
    /// The engine over the initial values of `vars` (the same initialisation as the
    /// reference engine's).
    pub fn new(
        policy: &Policy,
        vars: &BTreeMap<String, Var>,
        isa: Isa,
        workers: usize,
        adam: AdamWConfig,
        ema: EmaConfig,
    ) -> Result<Self> {
        let shapes: Vec<(String, Vec<usize>)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect();
        let layout = Layout::new(shapes.iter().map(|(k, s)| (k.as_str(), s.as_slice())));
        let net = Network::new(&policy.config().model, &layout)?;
        let mut params = vec![0f32; layout.len()];
        let mut vision = vec![];
        for s in layout.slots() {
            let v = &vars[&s.name];
            params[s.range.clone()].copy_from_slice(&tensor_values(v.as_tensor())?);
            if s.name.starts_with("obs_encoder.") {
                vision.push((s.range.clone(), v.clone()));
            }
        }
        let opt = FlatAdamW::new(&layout, adam);
        let ema = FlatEma::new(&params, ema);
        Ok(Self {
            grads: vec![0.0; layout.len()],
            workers: (0..workers.max(1))
                .map(|_| Worker {
                    tape: net.tape(),
                    grads: vec![0.0; layout.len()],
                })
                .collect(),
            horizon: policy.config().horizon,
            net,
            layout,
            isa,
            params,
            opt,
            ema,
            vision,
        })
    }

    /// Forward and backward of one batch split over the workers (`shards`); shard `k` draws
    /// its noise from `StdRng(seed_k)` and its dropout masks from `drop_seed_k`.
    pub fn compute(
        &mut self,
        policy: &Policy,
        data: &SequenceDataset,
        shards: &[&[usize]],
        seeds: &[(u64, u64)],
    ) -> Result<FastStep> {
        self.compute_with(
            |k| ShardData::from_dataset(policy, data, shards[k], seeds[k]),
            shards.len(),
        )
    }

    /// [`Self::compute`] over the shard inputs `make(k)`, k < `n_shards` (at most one per
    /// worker).
    pub fn compute_with(
        &mut self,
        make: impl Fn(usize) -> Result<ShardData> + Sync,
        n_shards: usize,
    ) -> Result<FastStep> {
        let start = Instant::now();
        let (net, params, isa, vision) = (&self.net, &self.params, self.isa, &self.vision);
        let make = &make;

        let run = move |k: usize, w: &mut Worker| {
            let _ftz = crate::engine::math::flush_denormals();
            let d = make(k)?;
            shard(net, params, isa, vision, &d, w)
        };
        let run = &run;
        // shard 0 on this thread, the others on their own
        let mut ws = self.workers.iter_mut().take(n_shards.max(1));
        let w0 = ws.next();
        let outs: Vec<Result<(f64, usize, f64)>> = std::thread::scope(|s| {
            let handles: Vec<_> = ws
                .enumerate()
                .map(|(k, w)| s.spawn(move || run(k + 1, w)))
                .collect();
            let mut outs = vec![match w0 {
                Some(w) => run(0, w),
                None => Err(Error::input("the fast engine has no worker")),
            }];
            outs.extend(handles.into_iter().map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(Error::input("a training worker thread panicked")))
            }));
            outs
        });
        let outs: Vec<(f64, usize, f64)> = outs.into_iter().collect::<Result<_>>()?;
        let total: usize = outs.iter().map(|o| o.1).sum();
        self.grads.iter_mut().for_each(|g| *g = 0.0);
        let mut loss = 0.0;
        for (w, o) in self.workers.iter().zip(&outs) {
            let wt = (o.1 as f64 / total.max(1) as f64) as f32;
            loss += o.0 * o.1 as f64 / total.max(1) as f64;
            self.grads
                .iter_mut()
                .zip(&w.grads)
                .for_each(|(g, x)| *g += wt * x);
        }
        let t_fwd = outs.iter().map(|o| o.2).fold(0.0, f64::max);
        Ok(FastStep {
            loss,
            samples: total,
            t_fwd,
            t_bwd: (start.elapsed().as_secs_f64() - t_fwd).max(0.0),
        })
    }

    /// AdamW and the EMA update; returns (gradient norm, EMA decay).
    pub fn apply(&mut self, lr: f64) -> Result<(f64, f64)> {
        // Adam's second moments of tiny gradients are denormal
        let _ftz = crate::engine::math::flush_denormals();
        let norm = self.opt.step(&mut self.params, &self.grads, lr)?;
        let decay = self.ema.update(&self.params);
        self.sync_vision()?;
        Ok((norm, decay))
    }

    /// Copies the vision encoder's parameters into its candle variables.
    fn sync_vision(&self) -> Result<()> {
        for (r, v) in &self.vision {
            v.set(&Tensor::from_slice(
                &self.params[r.clone()],
                v.dims(),
                &Device::Cpu,
            )?)?;
        }
        Ok(())
    }

    fn tensors(&self, buf: &[f32], prefix: &str) -> Result<BTreeMap<String, Tensor>> {
        self.layout
            .slots()
            .iter()
            .map(|s| {
                Ok((
                    format!("{prefix}{}", s.name),
                    Tensor::from_slice(&buf[s.range.clone()], s.shape.as_slice(), &Device::Cpu)?,
                ))
            })
            .collect()
    }

    pub fn raw_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        self.tensors(&self.params, "")
    }

    pub fn ema_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        self.tensors(&self.ema.weights, "")
    }

    pub fn ema_updates(&self) -> u64 {
        self.ema.updates
    }

    /// The optimizer moments, named as the reference engine names them.
    pub fn opt_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut t = self.tensors(&self.opt.m, "adam.m.")?;
        t.extend(self.tensors(&self.opt.v, "adam.v.")?);
        Ok(t)
    }

    /// Restores a saved state (the reference engine's names: `raw.`, `ema.`, `adam.m.`,
    /// `adam.v.`).
    pub fn restore(
        &mut self,
        ts: &HashMap<String, Tensor>,
        step: u64,
        ema_updates: u64,
    ) -> Result<()> {
        let slots = self.layout.slots().to_vec();
        for s in &slots {
            for (prefix, buf) in [
                ("raw.", &mut self.params),
                ("ema.", &mut self.ema.weights),
                ("adam.m.", &mut self.opt.m),
                ("adam.v.", &mut self.opt.v),
            ] {
                let key = format!("{prefix}{}", s.name);
                let t = ts.get(&key).ok_or_else(|| {
                    Error::config(format!(
                        "resume state has no `{key}` (was the model config changed?)"
                    ))
                })?;
                let v = tensor_values(t)?;
                if v.len() != s.range.len() {
                    return Err(Error::config(format!(
                        "resume state: `{key}` has {} values, the model needs {}",
                        v.len(),
                        s.range.len()
                    )));
                }
                buf[s.range.clone()].copy_from_slice(&v);
            }
        }
        self.opt.step = step;
        self.ema.updates = ema_updates;
        self.sync_vision()
    }

    /// Sets the number of data-parallel workers (a resumed run keeps its own).
    pub fn set_workers(&mut self, n: usize) {
        let len = self.layout.len();
        let net = &self.net;
        self.workers.resize_with(n.max(1), || Worker {
            tape: net.tape(),
            grads: vec![0.0; len],
        });
    }

    /// Multiply-adds of one training step's dense layers per sample (forward + backward).
    pub fn macs_per_sample(&self) -> f64 {
        3.0 * self.net.forward_macs(1, self.horizon)
    }
}

/// One shard's inputs, as the network sees them.
pub struct ShardData {
    pub b: usize,
    pub sample: Vec<f32>,
    pub t: Vec<f32>,
    pub cond: Vec<f32>,
    pub target: Vec<f32>,
    /// The condition tensor with the vision encoder's graph (image policies).
    pub cond_graph: Option<Tensor>,
    pub drop_seed: u64,
}

impl ShardData {
    /// A batch given as observations and actions (dataset units), through the policy's data
    /// side, drawing from `StdRng(seed)`.
    pub fn from_obs(
        policy: &Policy,
        obs: &crate::policy::ObsBatch,
        act: &Tensor,
        (seed, drop_seed): (u64, u64),
    ) -> Result<Self> {
        let mut rng = StdRng::seed_from_u64(seed);
        crate::nn::seed_dropout(drop_seed);
        let ti = policy.training_inputs(obs, act, &mut rng, true)?;
        Ok(Self {
            b: act.dim(0)?,
            sample: tensor_values(&ti.noisy)?,
            t: tensor_values(&ti.timesteps)?,
            cond: tensor_values(&ti.cond)?,
            target: tensor_values(&ti.target)?,
            cond_graph: policy.config().obs.has_images().then_some(ti.cond),
            drop_seed,
        })
    }

    /// The batch `idx` of `data` through the policy's data side (normalizer, vision encoder,
    /// noise, timesteps), drawing from `StdRng(seed)`.
    pub fn from_dataset(
        policy: &Policy,
        data: &SequenceDataset,
        idx: &[usize],
        (seed, drop_seed): (u64, u64),
    ) -> Result<Self> {
        let batch = data.batch(idx)?;
        let (obs, act) = super::trainer::to_obs_batch(policy.config(), &batch, &Device::Cpu)?;
        Self::from_obs(policy, &obs, &act, (seed, drop_seed))
    }
}

/// One shard: returns (loss, samples, forward seconds); leaves its gradients in `w.grads`.
fn shard(
    net: &Network,
    params: &[f32],
    isa: Isa,
    vision: &[(Range<usize>, Var)],
    d: &ShardData,
    w: &mut Worker,
) -> Result<(f64, usize, f64)> {
    let tp = Instant::now();
    let input = Input {
        b: d.b,
        sample: &d.sample,
        t: &d.t,
        cond: Some(&d.cond),
    };
    let mut mrng = MaskRng::new(d.drop_seed);
    net.forward(isa, params, &input, &mut w.tape, Some(&mut mrng))?;
    let pred = w.tape.pred();
    let n = pred.len() as f64;
    let mut loss = 0f64;
    let mut dpred = vec![0f32; pred.len()];
    for ((g, &p), &y) in dpred.iter_mut().zip(pred).zip(&d.target) {
        let e = p - y;
        loss += (e as f64) * (e as f64);
        *g = (2.0 * e as f64 / n) as f32;
    }
    let loss = loss / n;
    let t_fwd = tp.elapsed().as_secs_f64();
    w.grads.iter_mut().for_each(|g| *g = 0.0);
    let graph = d.cond_graph.as_ref().filter(|_| !vision.is_empty());
    net.backward(
        isa,
        params,
        &input,
        &dpred,
        &mut w.grads,
        &mut w.tape,
        graph.is_some(),
    )?;
    if let Some(cond) = graph {
        let dcond = Tensor::from_slice(w.tape.dcond(), cond.dims(), &Device::Cpu)?;
        let surrogate = (cond * dcond)?.sum_all()?;
        let gs = surrogate.backward()?;
        for (r, v) in vision {
            if let Some(g) = gs.get(v.as_tensor()) {
                let g = tensor_values(g)?;
                w.grads[r.clone()]
                    .iter_mut()
                    .zip(&g)
                    .for_each(|(a, b)| *a += b);
            }
        }
    }
    Ok((loss, d.b, t_fwd))
}
