//! The batch-1 fast path of every family: the transformers (DP-Transformer, MTDP, DP-DiT, in
//! [`transformer`]) and the UNets (DP-UNet, MUDP, in [`unet`]).
//!
//! A robot asks for one action chunk at a time: batch 1, ten to sixteen action tokens, a
//! hundred denoising steps. At that size a tensor library spends most of its time dispatching
//! and allocating rather than computing, so the deployed forward runs here instead: the same
//! weights copied into plain `f32` buffers, dense layers as cache-friendly dot-product
//! kernels split across a small spinning thread pool, every buffer allocated once per chunk,
//! and the work that does not depend on the timestep done once per chunk (see
//! [`transformer`]). The candle modules stay the reference: the tests require both paths to
//! agree (`tests/fast_path.rs`); [`FastOptions::enabled`] switches the fast path off.

mod buffer;
pub mod kernels;
mod layers;
mod packed;
pub use packed::Isa as KernelIsa;
pub mod pool;
pub mod transformer;
pub mod unet;
pub mod vision;

use serde::{Deserialize, Serialize};

use crate::Result;

/// How the fast path stores the weights of its dense layers and convolutions. Products and
/// sums are f32 either way; half precision halves the bytes each denoising step streams, which
/// is what bounds the large UNets at batch 1.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum WeightPrecision {
    /// The checkpoint's values, bit for bit.
    #[default]
    F32,
    /// IEEE half precision (relative rounding error up to 2^-11 per weight).
    F16,
}

impl WeightPrecision {
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        }
    }
}

impl std::str::FromStr for WeightPrecision {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" | "float32" => Ok(Self::F32),
            "f16" | "fp16" | "float16" | "half" => Ok(Self::F16),
            other => Err(crate::Error::config(format!(
                "unknown weight precision {other:?}: use f32 or f16"
            ))),
        }
    }
}

/// How the fast copy of a network is built (the binaries fill it from their flags and the
/// environment; the library reads neither).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FastOptions {
    /// Threads the dense layers are split across.
    pub threads: usize,
    pub weights: WeightPrecision,
    /// `false`: no fast copy; every forward runs the candle modules.
    pub enabled: bool,
    /// The dense-layer kernels (`None`: the best of this CPU; a lesser one to compare with,
    /// the best one where the CPU lacks it).
    pub kernels: Option<KernelIsa>,
}

impl FastOptions {
    pub fn with_threads(self, threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            ..self
        }
    }
}

impl Default for FastOptions {
    fn default() -> Self {
        Self {
            threads: default_threads(),
            weights: WeightPrecision::F32,
            enabled: true,
            kernels: None,
        }
    }
}

/// A network copied for fast batch-1 inference.
pub trait FastModel: Send + Sync {
    /// Starts one chunk: `cond` (To x cond_dim values, row-major) is encoded once here.
    fn session<'a>(&'a self, cond: Option<&[f32]>) -> Result<Box<dyn FastSession + 'a>>;

    /// Threads the dense layers are split across.
    fn threads(&self) -> usize;
}

/// The denoising steps of one chunk.
pub trait FastSession {
    /// One network forward: `sample` (horizon x action_dim) at timestep `t` into `out`
    /// (horizon x output_dim).
    fn forward(&mut self, sample: &[f32], t: f32, out: &mut [f32]) -> Result<()>;
}

/// Threads of the fast path by default: the available cores up to 4 (more do not pay at
/// batch 1).
pub fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get().min(4))
        .unwrap_or(1)
}
