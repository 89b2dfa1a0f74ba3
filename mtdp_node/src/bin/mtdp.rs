//! `mtdp`: the command-line tool of the MTDP project.
//!
//! `info`, `init`, `import-dp`, `predict`, `bench`, `train`: see `mtdp --help`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use clap::{Parser, Subcommand};

use mtdp::checkpoint::{varmap_tensors, Checkpoint};
use mtdp::diffusion::{SamplerKind, SamplerSpec, TimestepSpacing};
use mtdp::normalizer::{Affine, LinearNormalizer};
use mtdp::policy::{ObsBatch, Policy, PredictOptions};

#[path = "shared/env.rs"]
mod env;

#[derive(Parser)]
#[command(
    name = "mtdp",
    version,
    about = "MTDP / MUDP / Diffusion Policy: inspect, convert, run, benchmark and train policies"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print a checkpoint's configuration and parameter count.
    Info {
        checkpoint: PathBuf,
        /// Print the whole config as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write a randomly initialised checkpoint (identity normalizer) of a model at a preset size.
    Init {
        /// `family[:variant]`: dp_transformer, dp_unet, mtdp[:m_self_attention|m_cross_attention|dit_self_attention|dit_cross_attention], dp_dit, mudp.
        #[arg(long)]
        model: String,
        /// paper-image, pusht-lowdim or tiny.
        #[arg(long, default_value = "tiny")]
        preset: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Convert a diffusion_policy workspace checkpoint (.ckpt) without executing pickled code.
    ImportDp {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Antialias DiffusionUnetImagePolicy's `resize_shape` resize (torchvision >= 0.17; the
        /// default, off, is what diffusion_policy's pinned torchvision 0.13 did).
        #[arg(long)]
        resize_antialias: bool,
    },
    /// Convert a LeRobot DiffusionPolicy folder (config.json, model.safetensors, processor
    /// files) into our checkpoint.
    ImportLerobot {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Predict action chunks for observations stored in a safetensors file.
    Predict {
        checkpoint: PathBuf,
        /// `obs` (B, To, obs_dim) (low-dim part), one (B, To, 3, H, W) tensor per camera in
        /// [0, 1], optional `init_noise` (B, horizon, action_dim) and `step_noises`
        /// (K, B, horizon, action_dim): the noises of the K stochastic sampler steps, in order.
        #[arg(long)]
        input: PathBuf,
        /// Receives `action` (B, Ta, action_dim) and `action_pred` (B, horizon, action_dim).
        #[arg(long)]
        output: PathBuf,
        #[command(flatten)]
        sampler: SamplerArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Time forward passes and whole chunks at batch 1 (see benches/ for the PyTorch side).
    Bench(BenchArgs),
    /// Time the batch-1 kernels of this CPU (dense layers at the transformer's and UNet's
    /// shapes with f32 and f16 weights, GELU, Mish), one thread.
    BenchKernels {
        /// Time the training engine's GEMM paths instead: GFLOP/s of every instruction-set
        /// path this CPU has (bf16 and f32) on the shapes of a training step, one core.
        #[arg(long)]
        gemm: bool,
    },
    /// Train a policy from a YAML config (config/train/*.yaml).
    Train {
        #[arg(long)]
        config: PathBuf,
        /// Overrides the config's dataset path.
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Stop after this many optimizer steps (the LR schedule still spans num_epochs).
        #[arg(long)]
        max_steps: Option<u64>,
        /// Run folder (default runs/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the run in --out exactly where it stopped.
        #[arg(long)]
        resume: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Draw training logs side by side: one panel per --panel (comma-separated train_log.csv
    /// files, drawn blue, red, green, purple; training loss thin, validation thick).
    PlotLogs {
        #[arg(long, required = true)]
        panel: Vec<String>,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Time training steps of the fast engine on random batches of a training config's shapes
    /// (forward + backward + AdamW + EMA; see benches/compare.sh --train for PyTorch's side).
    BenchTrain {
        #[arg(long)]
        config: PathBuf,
        /// Timed steps (after warm-up).
        #[arg(long, default_value_t = 20)]
        steps: usize,
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Overrides the config's batch size.
        #[arg(long)]
        batch: Option<usize>,
        /// Overrides the config's data-parallel workers.
        #[arg(long)]
        workers: Option<usize>,
        /// Overrides the config's precision (auto, f32, bf16).
        #[arg(long)]
        precision: Option<String>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

#[derive(clap::Args)]
struct BenchArgs {
    /// `family[:variant]` at a preset size (alternative: --checkpoint).
    #[arg(long, conflicts_with = "checkpoint")]
    model: Option<String>,
    #[arg(long, default_value = "paper-image")]
    preset: String,
    /// Benchmark a checkpoint instead of a random model.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[command(flatten)]
    sampler: SamplerArgs,
    /// Timed runs (after warm-up).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Weight storage of the fast path: f32 (default; or MTDP_WEIGHTS) or f16.
    #[arg(long)]
    weights: Option<String>,
}

#[derive(clap::Args, Clone)]
struct SamplerArgs {
    /// ddpm, ddim or dpmpp (default: the checkpoint's).
    #[arg(long)]
    sampler: Option<String>,
    /// Number of inference steps.
    #[arg(long)]
    steps: Option<usize>,
    /// leading, trailing or linspace.
    #[arg(long)]
    spacing: Option<String>,
    /// DDIM eta (0 = deterministic).
    #[arg(long)]
    eta: Option<f64>,
}

impl SamplerArgs {
    fn resolve(&self, default: &SamplerSpec) -> Result<SamplerSpec> {
        let mut s = default.clone();
        if let Some(k) = &self.sampler {
            s.kind = k.parse::<SamplerKind>()?;
            if self.steps.is_none() {
                s.num_inference_steps = match s.kind {
                    SamplerKind::Ddpm => 100,
                    SamplerKind::Ddim => 16,
                    SamplerKind::Dpmpp => 10,
                };
            }
        }
        if let Some(n) = self.steps {
            s.num_inference_steps = n;
        }
        if let Some(sp) = &self.spacing {
            s.timestep_spacing = sp.parse::<TimestepSpacing>()?;
        }
        if let Some(e) = self.eta {
            s.eta = e;
        }
        Ok(s)
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {}", one_line(&e));
        std::process::exit(1);
    }
}

/// The error and its causes on one line, leaving out causes the message already quotes.
fn one_line(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let m = cause.to_string();
        if !out.contains(&m) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&m);
        }
    }
    out
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Info { checkpoint, json } => info(&checkpoint, json),
        Cmd::Init {
            model,
            preset,
            seed,
            output,
        } => init(&model, &preset, seed, &output),
        Cmd::ImportDp {
            input,
            output,
            resize_antialias,
        } => {
            let opts = mtdp::import_dp::ImportOptions { resize_antialias };
            let meta = mtdp::import_dp::convert_with(&input, &output, &opts)?;
            if let Some(note) = meta.get("dp.note") {
                println!("note: {note}");
            }
            println!("wrote {}", output.display());
            Ok(())
        }
        Cmd::ImportLerobot { input, output } => {
            let meta = mtdp::import_lerobot::convert(&input, &output)?;
            if let Some(note) = meta.get("lerobot.note") {
                println!("note: {note}");
            }
            println!("wrote {}", output.display());
            Ok(())
        }
        Cmd::Predict {
            checkpoint,
            input,
            output,
            sampler,
            seed,
        } => predict(&checkpoint, &input, &output, &sampler, seed),
        Cmd::Bench(args) => bench(&args),
        Cmd::BenchKernels { gemm: false } => {
            for line in mtdp::fast::kernels::speed::report() {
                println!("{line}");
            }
            Ok(())
        }
        Cmd::BenchKernels { gemm: true } => {
            print!("{}", mtdp::engine::gemm::bench::report());
            Ok(())
        }
        Cmd::PlotLogs { panel, output } => {
            let panels = panel
                .iter()
                .map(|p| {
                    p.split(',')
                        .map(|f| mtdp::train::plot::read_log(std::path::Path::new(f)))
                        .collect::<mtdp::Result<Vec<_>>>()
                })
                .collect::<mtdp::Result<Vec<_>>>()?;
            mtdp::train::plot::compare_curves(&output, &panels)?;
            println!("wrote {}", output.display());
            Ok(())
        }
        Cmd::BenchTrain {
            config,
            steps,
            warmup,
            batch,
            workers,
            precision,
            json,
        } => {
            let mut cfg = mtdp::train::TrainConfig::load(&config)?;
            if let Some(b) = batch {
                cfg.batch_size = b;
            }
            if let Some(w) = workers {
                cfg.workers = w;
            }
            if let Some(p) = precision {
                cfg.precision = serde_yaml::from_str(&p)
                    .with_context(|| format!("--precision {p}: use auto, f32 or bf16"))?;
            }
            let r = mtdp::train::bench::bench_train(&cfg, steps, warmup)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} ({}), batch {}, {} worker(s), {} [{}]: {:.1} ms/step, {:.1} samples/s, {:.1} GFLOP/s{}",
                    r.name,
                    r.model,
                    r.batch,
                    r.workers,
                    r.precision,
                    r.isa,
                    r.step_ms_median,
                    r.samples_per_s,
                    r.gflops,
                    r.peak_fraction
                        .map(|f| format!(" ({:.1} % of the AMX peak)", f * 100.0))
                        .unwrap_or_default()
                );
            }
            Ok(())
        }
        Cmd::Train {
            config,
            dataset,
            max_steps,
            out,
            resume,
            quiet,
        } => {
            // The reference engine (candle): its CPU pool spin-waits at a barrier after every
            // parallel elementwise op, which costs more than the op at training batch sizes
            // (docs/training-log.md), so elementwise ops run on the calling thread unless
            // CANDLE_NUM_THREADS says otherwise; matrix products still use every core. candle
            // reads only this variable (once, before the first tensor op): it has no API.
            if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
                std::env::set_var("CANDLE_NUM_THREADS", "1");
            }
            let cfg = mtdp::train::TrainConfig::load(&config)?;
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let s2 = stop.clone();
            ctrlc::set_handler(move || {
                if s2.swap(true, std::sync::atomic::Ordering::SeqCst) {
                    std::process::exit(130);
                }
                eprintln!("\nstopping: saving a checkpoint (Ctrl-C again to quit at once)");
            })
            .context("installing the Ctrl-C handler")?;
            let opts = mtdp::train::TrainOptions {
                dataset,
                max_steps,
                out_dir: out,
                resume,
                stop: Some(stop),
                progress: !quiet,
                profile: std::env::var_os("MTDP_PROFILE").is_some(),
            };
            // Data-parallel workers each take one core: their matrix products run on the
            // calling thread too (candle reads RAYON_NUM_THREADS at every product).
            let workers = mtdp::train::planned_workers(&cfg, &opts);
            if workers > 1 && std::env::var_os("RAYON_NUM_THREADS").is_none() {
                std::env::set_var("RAYON_NUM_THREADS", "1");
            }
            if !quiet {
                let (engine, precision) = cfg.resolved_engine()?;
                eprintln!(
                    "training with {workers} data-parallel worker(s), engine {engine:?}, {} GEMMs",
                    precision.name()
                );
            }
            let r = mtdp::train::train(&cfg, &opts)?;
            println!(
                "{} steps ({} epochs) in {}: loss {:.4} -> {:.4}, best val {}, {:.1} samples/s{}",
                r.steps,
                r.epochs,
                r.out_dir.display(),
                r.first_loss,
                r.last_loss,
                r.best_val_loss
                    .map(|v| format!("{v:.4}"))
                    .unwrap_or_else(|| "n/a".into()),
                r.samples_per_s,
                if r.stopped_early {
                    " (stopped early; continue with --resume)"
                } else {
                    ""
                }
            );
            Ok(())
        }
    }
}

fn info(path: &std::path::Path, json: bool) -> Result<()> {
    let ck = Checkpoint::load(path, &Device::Cpu)?;
    let cfg = ck.config.clone();
    let meta = ck.metadata.clone();
    let n_params: usize = ck
        .tensors
        .iter()
        .filter(|(k, _)| k.starts_with("model.") || k.starts_with("obs_encoder."))
        .map(|(_, t)| t.elem_count())
        .sum();
    // building the policy checks every weight's name and shape
    let _ = Policy::from_checkpoint(ck, path)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    println!("checkpoint: {}", path.display());
    if let Some(src) = meta.get("mtdp.source") {
        let kind = if meta.contains_key("mtdp.lerobot.config") {
            format!(
                "a LeRobot policy folder, statistics {}",
                meta.get("mtdp.lerobot.stats_layout")
                    .map(String::as_str)
                    .unwrap_or("?")
            )
        } else if meta.contains_key("mtdp.dp.cfg") {
            format!(
                "a diffusion_policy checkpoint, {} weights",
                meta.get("mtdp.state_dict")
                    .map(String::as_str)
                    .unwrap_or("?")
            )
        } else {
            "imported".to_string()
        };
        println!("imported from: {src} ({kind})");
    }
    for key in ["mtdp.lerobot.note", "mtdp.dp.note"] {
        if let Some(note) = meta.get(key) {
            println!("note: {note}");
        }
    }
    println!(
        "model: {}{}",
        cfg.model.family(),
        cfg.model
            .variant()
            .map(|v| format!(" ({v})"))
            .unwrap_or_default()
    );
    println!("parameters: {n_params} ({:.2} M)", n_params as f64 / 1e6);
    println!(
        "horizon {}, n_obs_steps {}, n_action_steps {}, action_dim {}",
        cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps, cfg.action_dim
    );
    for c in &cfg.obs.cameras {
        let mut line = format!(
            "camera {}: expects 3x{}x{} in [0, 1]",
            c.name, c.height, c.width
        );
        if let Some((h, w)) = c.resize {
            line.push_str(&format!(", resized to {h}x{w}"));
        }
        if let Some((h, w)) = c.crop {
            line.push_str(&format!(", cropped to {h}x{w}"));
        }
        println!("{line}");
    }
    if let Some(v) = &cfg.obs.vision {
        println!(
            "image encoder: ResNet-18 width {} ({:?}), {:?}, images mapped by {:?}{}",
            v.width,
            v.norm,
            v.pool,
            v.image_norm,
            if v.share_rgb_model && cfg.obs.cameras.len() > 1 {
                ", shared by the cameras"
            } else {
                ""
            }
        );
    }
    // offsets in the low-dim `obs` vector (what `mtdp predict --input` and the proprio topic carry)
    let mut off = 0;
    for l in &cfg.obs.low_dim {
        println!(
            "low-dim {}: {} values (obs[{off}..{}])",
            l.name,
            l.dim,
            off + l.dim
        );
        off += l.dim;
    }
    let s = &cfg.sampler;
    println!(
        "sampler: {:?} {} steps ({:?} spacing)",
        s.kind, s.num_inference_steps, s.timestep_spacing
    );
    if !cfg.task.is_empty() {
        println!("task: {}", cfg.task);
    }
    Ok(())
}

fn init(model: &str, preset: &str, seed: u64, output: &std::path::Path) -> Result<()> {
    let cfg = mtdp::presets::policy_config(preset, model)?;
    let dev = Device::Cpu;
    let mut norm = LinearNormalizer::default();
    norm.insert("action", Affine::identity(cfg.action_dim, &dev)?);
    for l in &cfg.obs.low_dim {
        norm.insert(l.name.clone(), Affine::identity(l.dim, &dev)?);
    }
    let (policy, varmap) = Policy::init_trainable(cfg, norm, seed, &dev)?;
    let mut extra = BTreeMap::new();
    extra.insert(
        "note".to_string(),
        format!("random init (seed {seed}), preset {preset}"),
    );
    policy.save(output, varmap_tensors(&varmap)?, &extra)?;
    println!("wrote {}", output.display());
    Ok(())
}

fn predict(
    ckpt: &std::path::Path,
    input: &std::path::Path,
    output: &std::path::Path,
    sampler: &SamplerArgs,
    seed: u64,
) -> Result<()> {
    let policy = Policy::load_with(ckpt, Some(env::fast_options()?))?;
    let cfg = policy.config().clone();
    let ts = candle_core::safetensors::load(input, &Device::Cpu)
        .with_context(|| format!("reading {}", input.display()))?;
    let mut obs = ObsBatch::default();
    for c in &cfg.obs.cameras {
        let t = ts.get(&c.name).with_context(|| {
            format!(
                "{}: no tensor `{}` (camera of this policy)",
                input.display(),
                c.name
            )
        })?;
        obs.images.insert(c.name.clone(), t.clone());
    }
    if !cfg.obs.low_dim.is_empty() {
        let o = ts.get("obs").with_context(|| {
            format!(
                "{}: no tensor `obs` (the low-dim observation)",
                input.display()
            )
        })?;
        if o.rank() != 3 || o.dim(2)? != cfg.obs.low_dim_total() {
            bail!(
                "{}: `obs` has shape {:?}, expected (B, To, {})",
                input.display(),
                o.dims(),
                cfg.obs.low_dim_total()
            );
        }
        let mut off = 0;
        for l in &cfg.obs.low_dim {
            obs.low_dim.insert(l.name.clone(), o.narrow(2, off, l.dim)?);
            off += l.dim;
        }
    }
    let opts = PredictOptions {
        sampler: Some(sampler.resolve(&cfg.sampler)?),
        seed,
        init_noise: ts.get("init_noise").cloned(),
        step_noises: ts.get("step_noises").cloned(),
    };
    let chunk = policy.predict(&obs, &opts)?;
    let out: Vec<(&str, Tensor)> =
        vec![("action", chunk.action), ("action_pred", chunk.action_pred)];
    safetensors::tensor::serialize_to_file(out.iter().map(|(k, t)| (*k, t)), None, output)
        .with_context(|| format!("writing {}", output.display()))?;
    println!("wrote {}", output.display());
    Ok(())
}

fn bench(a: &BenchArgs) -> Result<()> {
    let dev = Device::Cpu;
    let (mut policy, name, params) = match (&a.checkpoint, &a.model) {
        (Some(path), _) => {
            let ck = Checkpoint::load(path, &dev)?;
            let params = ck
                .tensors
                .iter()
                .filter(|(k, _)| !k.starts_with("normalizer."))
                .map(|(_, t)| t.elem_count())
                .sum();
            let p = Policy::from_checkpoint(ck, path)?;
            let name = p.config().model.family().to_string()
                + &p.config()
                    .model
                    .variant()
                    .map(|v| format!(":{v}"))
                    .unwrap_or_default();
            (p, name, params)
        }
        (None, Some(model)) => {
            let cfg = mtdp::presets::policy_config(&a.preset, model)?;
            let mut norm = LinearNormalizer::default();
            norm.insert("action", Affine::identity(cfg.action_dim, &dev)?);
            for l in &cfg.obs.low_dim {
                norm.insert(l.name.clone(), Affine::identity(l.dim, &dev)?);
            }
            let (p, vm) = Policy::init_trainable(cfg.clone(), norm.clone(), 0, &dev)?;
            let weights = varmap_tensors(&vm)?;
            drop(p);
            drop(vm);
            let params = weights.values().map(|t| t.elem_count()).sum();
            (
                Policy::from_tensors(cfg, weights, norm, &dev)?,
                model.clone(),
                params,
            )
        }
        (None, None) => {
            bail!("give --model <family[:variant]> (with --preset) or --checkpoint <file>")
        }
    };
    // the fast path as the environment (MTDP_FAST, MTDP_THREADS, MTDP_ISA) and --weights say
    let mut opts = env::fast_options()?;
    if let Some(w) = &a.weights {
        opts.weights = w.parse().context("--weights")?;
    }
    if policy.fast_options() != Some(opts) {
        policy.disable_fast_path();
        policy.enable_fast_path(Some(opts))?;
    }
    let spec = a.sampler.resolve(&policy.config().sampler)?;
    let mut r = mtdp::bench::run(&policy, &name, &spec, a.runs, a.warmup)?;
    r.params = params;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{name} ({:.2} M params), {} x{}: forward {:.2} ms (p90 {:.2}), chunk {:.1} ms (p90 {:.1}); {:.1} GFLOP/s = {:.0}% of the {:.0} GFLOP/s matmul peak; peak RSS {:.0} MiB",
            params as f64 / 1e6, r.sampler, r.steps, r.forward_ms_median, r.forward_ms_p90, r.chunk_ms_median, r.chunk_ms_p90,
            r.gflops, 100.0 * r.peak_fraction, r.peak_gflops, r.peak_rss_mb
        );
    }
    Ok(())
}
