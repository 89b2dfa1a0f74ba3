//! Training-step benchmark of the fast engine on random batches of a training config's
//! shapes: samples/s of forward + backward + AdamW + EMA (no data loading), the dense layers'
//! GFLOP/s and, on AMX, the fraction of the matrix unit's measured peak.
//!
//! `mtdp bench-train --config config/train/pusht_lowdim_mtdp.yaml --steps 20 --json`

use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::Serialize;

use super::fast::{isa_for, FastBackend, ShardData};
use super::TrainConfig;
use crate::engine::gemm::Isa;
use crate::normalizer::{Affine, LinearNormalizer};
use crate::policy::{randn, ObsBatch, Policy};
use crate::{Error, Result};

/// What one training benchmark measured.
#[derive(Serialize, Debug, Clone)]
pub struct TrainBenchReport {
    pub name: String,
    pub model: String,
    pub batch: usize,
    pub workers: usize,
    pub engine: String,
    pub precision: String,
    pub isa: String,
    pub params: usize,
    pub step_ms_median: f64,
    pub samples_per_s: f64,
    /// FLOPs of the dense layers per step (forward + backward), and their rate.
    pub flops_per_step: f64,
    pub gflops: f64,
    /// The matrix unit's peak over the workers' cores (AMX runs only).
    pub peak_gflops: Option<f64>,
    pub peak_fraction: Option<f64>,
}

fn random_obs(
    cfg: &TrainConfig,
    b: usize,
    rng: &mut rand::rngs::StdRng,
) -> Result<(ObsBatch, Tensor)> {
    let p = &cfg.policy;
    let dev = Device::Cpu;
    let mut obs = ObsBatch::default();
    for c in &p.obs.cameras {
        let x = randn(rng, &[b, p.n_obs_steps, 3, c.height, c.width], &dev)?;
        obs.images
            .insert(c.name.clone(), ((x * 0.2)? + 0.5)?.clamp(0f32, 1f32)?);
    }
    for l in &p.obs.low_dim {
        obs.low_dim.insert(
            l.name.clone(),
            randn(rng, &[b, p.n_obs_steps, l.dim], &dev)?,
        );
    }
    Ok((obs, randn(rng, &[b, p.horizon, p.action_dim], &dev)?))
}

/// Times `steps` fast-engine steps of `cfg` (after `warmup`) at its batch size and workers.
pub fn bench_train(cfg: &TrainConfig, steps: usize, warmup: usize) -> Result<TrainBenchReport> {
    let (engine, precision) = cfg.resolved_engine()?;
    if engine != super::config::Engine::Fast {
        return Err(Error::config(
            "bench-train times the fast engine (`mtdp train` times either engine)",
        ));
    }
    let isa = isa_for(precision)?;
    let dev = Device::Cpu;
    let p = &cfg.policy;
    let mut norm = LinearNormalizer::default();
    norm.insert("action", Affine::identity(p.action_dim, &dev)?);
    for l in &p.obs.low_dim {
        norm.insert(l.name.clone(), Affine::identity(l.dim, &dev)?);
    }
    let (policy, vm) = Policy::init_trainable(p.clone(), norm, cfg.seed, &dev)?;
    let vars = crate::checkpoint::varmap_vars(&vm)?;
    let params: usize = vars.values().map(|v| v.elem_count()).sum();
    let workers = cfg.resolved_workers();
    let mut fast = FastBackend::new(
        &policy,
        &vars,
        isa,
        workers,
        cfg.optimizer.clone(),
        cfg.ema.clone(),
    )?;
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(cfg.seed);
    let b = cfg.batch_size;
    let sizes: Vec<usize> = (0..workers)
        .map(|k| b / workers + usize::from(k < b % workers))
        .filter(|&s| s > 0)
        .collect();
    let shards: Vec<(ObsBatch, Tensor)> = sizes
        .iter()
        .map(|&s| random_obs(cfg, s, &mut rng))
        .collect::<Result<_>>()?;
    let mut times = vec![];
    for i in 0..warmup + steps {
        let t0 = Instant::now();
        let st = fast.compute_with(
            |k| ShardData::from_obs(&policy, &shards[k].0, &shards[k].1, (i as u64, k as u64)),
            shards.len(),
        )?;
        if !st.loss.is_finite() {
            return Err(Error::input(format!(
                "bench-train: loss is {} at step {i}",
                st.loss
            )));
        }
        fast.apply(1e-4)?;
        if i >= warmup {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let med = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
    let flops = 2.0 * fast.macs_per_sample() * b as f64;
    let gflops = flops / med / 1e9;
    let peak = (isa == Isa::Amx)
        .then(crate::engine::gemm::bench::amx_peak_gflops)
        .flatten()
        .map(|p| {
            p * workers.min(std::thread::available_parallelism().map_or(1, |n| n.get())) as f64
        });
    Ok(TrainBenchReport {
        name: cfg.name.clone(),
        model: p.model.family().to_string()
            + &p.model
                .variant()
                .map(|v| format!(":{v}"))
                .unwrap_or_default(),
        batch: b,
        workers,
        engine: "fast".into(),
        precision: precision.name().into(),
        isa: isa.name().into(),
        params,
        step_ms_median: med * 1e3,
        samples_per_s: b as f64 / med,
        flops_per_step: flops,
        gflops,
        peak_gflops: peak,
        peak_fraction: peak.map(|p| gflops / p),
    })
}
