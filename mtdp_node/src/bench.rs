//! Inference benchmark: per-forward and per-chunk latency of a policy, its FLOP count, the
//! achieved GFLOP/s against the machine's measured f32 matmul peak, and peak memory.
//!
//! `mtdp bench --model mtdp --preset paper-image --sampler ddpm --steps 100 --json`

use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::Serialize;

use crate::config::PolicyConfig;
use crate::diffusion::SamplerSpec;
use crate::model::ModelConfig;
use crate::policy::{randn, Policy, PredictOptions};
use crate::Result;

/// What one benchmark run measured.
#[derive(Serialize, Debug, Clone)]
pub struct BenchReport {
    pub model: String,
    pub params: usize,
    pub sampler: String,
    pub steps: usize,
    pub runs: usize,
    pub threads: usize,
    /// Whether the batch-1 fast path ran (false: the candle modules; `MTDP_FAST=0`).
    pub fast_path: bool,
    /// How the fast path stores its weights (`f32` or `f16`; `f32` for the candle modules).
    pub weights: String,
    pub forward_ms_median: f64,
    pub forward_ms_p90: f64,
    pub chunk_ms_median: f64,
    pub chunk_ms_p90: f64,
    pub flops_per_forward: f64,
    pub gflops: f64,
    pub peak_gflops: f64,
    pub peak_fraction: f64,
    pub peak_rss_mb: f64,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    if v.is_empty() {
        return f64::NAN;
    }
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i]
}

/// Peak resident memory of this process (VmHWM), in MiB.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|kb| kb.parse::<f64>().ok())
            })
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// The machine's f32 matmul throughput (GFLOP/s) at 1024^3, best of a few runs.
pub fn matmul_peak_gflops() -> Result<f64> {
    let n = 1024usize;
    let dev = Device::Cpu;
    let a = Tensor::ones((n, n), candle_core::DType::F32, &dev)?;
    let b = Tensor::ones((n, n), candle_core::DType::F32, &dev)?;
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        let c = a.matmul(&b)?;
        let _ = c.sum_all()?.to_scalar::<f32>()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n as f64).powi(3) / best / 1e9)
}

/// Multiply-accumulate count of one network forward at batch 1, times two (FLOPs).
/// Dense layers and convolutions dominate; norms, activations and softmax are left out.
pub fn flops_per_forward(cfg: &PolicyConfig) -> f64 {
    let h = cfg.horizon as f64;
    let to = cfg.n_obs_steps as f64;
    let macs = match &cfg.model {
        ModelConfig::DpTransformer(c) => {
            let (n, tc) = (c.dims.n_emb as f64, 1.0 + to);
            let enc = if c.n_cond_layers > 0 {
                c.n_cond_layers as f64 * tc * 12.0 * n * n
            } else {
                tc * 8.0 * n * n
            };
            let attn = |q: f64, k: f64| q * k * n * 2.0;
            let dec = c.dims.n_layer as f64
                * (h * 4.0 * n * n
                    + attn(h, h)
                    + h * 2.0 * n * n
                    + tc * 2.0 * n * n
                    + attn(h, tc)
                    + h * 8.0 * n * n);
            enc + dec
                + h * (c.dims.input_dim as f64 + c.dims.output_dim as f64) * n
                + to * c.dims.cond_dim as f64 * n
        }
        ModelConfig::Mtdp(c) => {
            let (n, tc) = (c.dims.n_emb as f64, 1.0 + to);
            let enc = if c.n_cond_layers > 0 {
                c.n_cond_layers as f64 * tc * 12.0 * n * n
            } else {
                tc * 8.0 * n * n
            };
            let attn = |q: f64, k: f64| q * k * n * 2.0;
            let per = h * 4.0 * n * n
                + attn(h, h)
                + h * 2.0 * n * n
                + tc * 2.0 * n * n
                + attn(h, tc)
                + h * 8.0 * n * n
                + 6.0 * n * n;
            enc + c.dims.n_layer as f64 * per
                + tc * n * n
                + h * (c.dims.input_dim as f64 + c.dims.output_dim as f64) * n
                + to * c.dims.cond_dim as f64 * n
        }
        ModelConfig::DpDit(c) => {
            let n = c.dims.n_emb as f64;
            let per = h * 4.0 * n * n + h * h * n * 2.0 + h * 8.0 * n * n + 6.0 * n * n;
            c.dims.n_layer as f64 * per
                + h * (c.dims.input_dim as f64 + c.dims.output_dim as f64) * n
        }
        ModelConfig::DpUnet(u) | ModelConfig::Mudp(crate::model::mudp::Config { unet: u, .. }) => {
            let k = u.kernel_size as f64;
            let cond = (u.diffusion_step_embed_dim + u.global_cond_dim) as f64;
            let mut dims = vec![u.input_dim];
            dims.extend(&u.down_dims);
            let mut macs = 0.0;
            let mut len = h;
            let res = |cin: f64, cout: f64, len: f64| {
                len * k * (cin * cout + cout * cout)
                    + cond * 2.0 * cout
                    + if cin != cout { len * cin * cout } else { 0.0 }
            };
            let n_stage = dims.len() - 1;
            let mut lens = vec![];
            for i in 0..n_stage {
                let (a, b) = (dims[i] as f64, dims[i + 1] as f64);
                macs += res(a, b, len) + res(b, b, len);
                lens.push(len);
                if i + 1 < n_stage {
                    macs += (len / 2.0) * 3.0 * b * b;
                    len = (len / 2.0).ceil();
                }
            }
            let mid = *dims.last().unwrap_or(&1) as f64;
            macs += 2.0 * res(mid, mid, len);
            for i in (1..n_stage).rev() {
                let (a, b) = (dims[i] as f64, dims[i + 1] as f64);
                let l = lens[i - 1];
                macs += res(2.0 * b, a, l / 2.0) + res(a, a, l / 2.0) + l * 4.0 * a * a / 2.0;
            }
            let s = u.down_dims[0] as f64;
            macs + h * k * s * s + h * s * u.input_dim as f64
        }
    };
    2.0 * macs
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Times `policy` at batch 1: `runs` chunks (after `warmup`) with `spec`, plus as many single
/// forwards.
pub fn run(
    policy: &Policy,
    name: &str,
    spec: &SamplerSpec,
    runs: usize,
    warmup: usize,
) -> Result<BenchReport> {
    let cfg = policy.config();
    let dev = policy.device().clone();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let cond = randn(&mut rng, &[1, cfg.n_obs_steps, cfg.obs.feature_dim()], &dev)?;
    let x = randn(&mut rng, &[1, cfg.horizon, cfg.action_dim], &dev)?;
    let t = 50f32;
    let t_tensor = Tensor::new(&[t], &dev)?;
    // the forward the policy runs at batch 1: the fast path when there is one
    let fast = policy.fast_model();
    let x_v = x.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0f32; x_v.len()];
    let mut session = match fast {
        Some(f) => Some(f.session(Some(&cond.flatten_all()?.to_vec1::<f32>()?))?),
        None => None,
    };
    let mut fwd = vec![];
    for i in 0..(runs + warmup) {
        let s = Instant::now();
        match session.as_mut() {
            Some(session) => session.forward(&x_v, t, &mut out)?,
            None => {
                let y = policy.model().forward(&x, &t_tensor, Some(&cond))?;
                let _ = y.sum_all()?.to_scalar::<f32>()?;
            }
        }
        if i >= warmup {
            fwd.push(ms(s));
        }
    }
    let opts = PredictOptions {
        sampler: Some(spec.clone()),
        seed: 0,
        init_noise: None,
        step_noises: None,
    };
    let chunk_runs = runs.max(1);
    let mut chunk = vec![];
    for i in 0..(chunk_runs + warmup.min(2)) {
        let s = Instant::now();
        let c = policy.sample_actions(&cond, &opts)?;
        let _ = c.action.sum_all()?.to_scalar::<f32>()?;
        if i >= warmup.min(2) {
            chunk.push(ms(s));
        }
    }
    let flops = flops_per_forward(cfg);
    let fwd_med = percentile(&mut fwd, 0.5);
    let gflops = flops / (fwd_med / 1e3) / 1e9;
    let peak = matmul_peak_gflops()?;
    Ok(BenchReport {
        model: name.to_string(),
        params: 0,
        sampler: format!("{:?}", spec.kind).to_lowercase(),
        steps: spec.num_inference_steps,
        runs,
        threads: fast.map_or_else(candle_core::utils::get_num_threads, |f| f.threads()),
        fast_path: fast.is_some(),
        weights: policy
            .fast_options()
            .map_or("f32", |o| o.weights.name())
            .to_string(),
        forward_ms_median: fwd_med,
        forward_ms_p90: percentile(&mut fwd, 0.9),
        chunk_ms_median: percentile(&mut chunk, 0.5),
        chunk_ms_p90: percentile(&mut chunk, 0.9),
        flops_per_forward: flops,
        gflops,
        peak_gflops: peak,
        peak_fraction: gflops / peak,
        peak_rss_mb: peak_rss_mb(),
    })
}
