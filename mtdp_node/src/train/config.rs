//! The training config: one YAML file selects the dataset, the observation spec, the model
//! (any family and variant), the validation sampler, horizons, optimizer, LR schedule, EMA,
//! duration, checkpoint / validation intervals and the seed.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::ema::EmaConfig;
use super::lr::LrSchedule;
use super::optim::AdamWConfig;
use crate::config::PolicyConfig;
use crate::dataset::DatasetConfig;
use crate::engine::gemm::{Isa, Precision};
use crate::normalizer::NormMode;
use crate::{Error, Result};

fn d_true() -> bool {
    true
}
fn d_warmup() -> u64 {
    500
}
fn d_ckpt() -> u64 {
    50
}
fn d_val() -> u64 {
    10
}
fn d_log() -> u64 {
    10
}
fn d_val_batches() -> usize {
    8
}

#[derive(Serialize, Deserialize, Clone, Debug)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Run name (the default output folder is `runs/<name>`).
    pub name: String,
    #[serde(default)]
    pub seed: u64,
    pub dataset: DatasetConfig,
    pub policy: PolicyConfig,
    /// How low-dim observations and actions are normalized.
    #[serde(default)]
    pub normalizer: NormMode,
    #[serde(default)]
    pub optimizer: AdamWConfig,
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    #[serde(default = "d_warmup")]
    pub lr_warmup_steps: u64,
    #[serde(default)]
    pub ema: EmaConfig,
    /// Ship (and validate) the EMA weights.
    #[serde(default = "d_true")]
    pub use_ema: bool,
    pub batch_size: usize,
    /// Length of the run; the LR schedule spans exactly these epochs.
    pub num_epochs: u64,
    /// Stop early after this many optimizer steps (the LR schedule is unchanged).
    #[serde(default)]
    pub max_steps: Option<u64>,
    #[serde(default = "d_ckpt")]
    pub checkpoint_every_epochs: u64,
    #[serde(default = "d_val")]
    pub val_every_epochs: u64,
    /// Validation batches per validation (0 = all).
    #[serde(default = "d_val_batches")]
    pub val_batches: usize,
    #[serde(default = "d_log")]
    pub log_every_steps: u64,
    /// Data-parallel workers: each batch is split into this many shards whose forward and
    /// backward passes run on their own threads (one core each); the gradients are averaged,
    /// weighted by shard size. 0 (the default) = one per core, at most one per sample. Each
    /// shard draws its own noise, so the weights depend on this number (not on the machine once
    /// it is fixed); `--resume` keeps the number the run started with.
    #[serde(default)]
    pub workers: usize,
    #[serde(default)]
    pub out_dir: Option<PathBuf>,
    /// What computes the steps: `fast` (the engine of [`crate::engine`]) or `reference`
    /// (candle autograd). Absent: fast for the families it trains, else reference.
    #[serde(default)]
    pub engine: Option<Engine>,
    /// The fast engine's GEMM arithmetic: `bf16` (bf16 inputs, f32 accumulation; needs AMX or
    /// AVX-512 BF16), `f32`, or `auto` (the default: bf16 where the CPU has it, else f32).
    /// Weights, gradients and optimizer state are f32 either way.
    #[serde(default)]
    pub precision: PrecisionChoice,
}

/// The training engine.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Engine {
    Fast,
    Reference,
}

/// The `precision` key of a training config.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum PrecisionChoice {
    #[default]
    Auto,
    F32,
    Bf16,
}

impl TrainConfig {
    /// Reads a YAML config; relative dataset paths are taken from the current directory.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        let cfg: TrainConfig = serde_yaml::from_str(&text)
            .map_err(|e| Error::config(format!("{}: {e}", path.display())))?;
        cfg.validate()
            .map_err(|e| Error::config(format!("{}: {e}", path.display())))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        self.policy.validate()?;
        if self.batch_size == 0 {
            return Err(Error::config("batch_size must be positive"));
        }
        if self.num_epochs == 0 {
            return Err(Error::config("num_epochs must be positive"));
        }
        if self.checkpoint_every_epochs == 0 || self.val_every_epochs == 0 {
            return Err(Error::config(
                "checkpoint_every_epochs and val_every_epochs must be positive",
            ));
        }
        Ok(())
    }

    /// The number of data-parallel workers a run of this config uses on this machine.
    pub fn resolved_workers(&self) -> usize {
        let n = if self.workers == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            self.workers
        };
        n.clamp(1, self.batch_size.max(1))
    }

    /// The engine and GEMM precision this config trains with on this machine.
    pub fn resolved_engine(&self) -> Result<(Engine, Precision)> {
        let supported = super::fast::supports(&self.policy);
        let engine = match self.engine {
            Some(Engine::Fast) if !supported => {
                return Err(Error::config(format!(
                    "engine: fast does not train the {} family with time_as_cond: false; \
                     use engine: reference",
                    self.policy.model.family()
                )))
            }
            Some(e) => e,
            None if supported => Engine::Fast,
            None => Engine::Reference,
        };
        if engine == Engine::Reference {
            if self.precision == PrecisionChoice::Bf16 {
                return Err(Error::config(
                    "precision: bf16 needs engine: fast (the reference engine trains in f32)",
                ));
            }
            return Ok((engine, Precision::F32));
        }
        let precision = match self.precision {
            PrecisionChoice::F32 => Precision::F32,
            PrecisionChoice::Bf16 => {
                super::fast::isa_for(Precision::Bf16)?;
                Precision::Bf16
            }
            PrecisionChoice::Auto => {
                if Isa::best(Precision::Bf16).is_some() {
                    Precision::Bf16
                } else {
                    Precision::F32
                }
            }
        };
        Ok((engine, precision))
    }

    pub fn out_dir(&self) -> PathBuf {
        self.out_dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&self.name))
    }
}
