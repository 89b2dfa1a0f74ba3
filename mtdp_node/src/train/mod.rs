//! Training: diffusion_policy's recipe on the datasets users have, one YAML per run.
//!
//! - [`config`]: the training config (dataset, policy, optimizer, schedule, EMA, intervals).
//! - [`optim`]: AdamW with diffusion_policy's decay groups, gradient clipping.
//! - [`lr`]: warm-up + cosine learning-rate schedule.
//! - [`ema`]: the EMA of the weights (the weights that are evaluated and shipped).
//! - [`trainer`]: the loop: batches (data-parallel over the cores), loss, checkpoints,
//!   validation, logs, resume, Ctrl-C.
//! - [`fast`]: the training step on the fast engine ([`crate::engine`]).
//! - [`bench`]: the fast engine's step on random batches (`mtdp bench-train`).
//! - [`plot`]: the loss-curve PNGs.

pub mod bench;
pub mod config;
pub mod ema;
pub mod fast;
pub mod lr;
pub mod optim;
pub mod plot;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{planned_workers, train, TrainOptions, TrainSummary};
