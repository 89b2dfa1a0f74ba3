//! The batch-1 fast path of the transformer family (DP-Transformer, MTDP, DP-DiT).
//!
//! A robot asks for one action chunk at a time: batch 1, ten to sixteen action tokens, a
//! hundred denoising steps. At that size a tensor library spends most of its time dispatching
//! and allocating rather than computing, so the deployed forward runs here instead: the same
//! weights copied into plain `f32` buffers, dense layers as cache-friendly dot-product
//! kernels split across a small spinning thread pool, every buffer allocated once per chunk,
//! and the work that does not depend on the timestep done once per chunk (see
//! [`transformer`]). The candle modules stay the reference: the tests require both paths to
//! agree (`tests/fast_path.rs`), and `MTDP_FAST=0` switches the fast path off.

pub mod kernels;
mod layers;
pub mod pool;
pub mod transformer;

use crate::Result;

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

/// Threads of the fast path: `MTDP_THREADS`, else `RAYON_NUM_THREADS`, else the available
/// cores up to 4 (more do not pay at batch 1).
pub fn default_threads() -> usize {
    ["MTDP_THREADS", "RAYON_NUM_THREADS"]
        .iter()
        .find_map(|k| std::env::var(k).ok()?.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get().min(4))
                .unwrap_or(1)
        })
}

/// Whether the fast path may be used (`MTDP_FAST=0` turns it off).
pub fn enabled() -> bool {
    !matches!(
        std::env::var("MTDP_FAST").as_deref(),
        Ok("0") | Ok("off") | Ok("false")
    )
}
