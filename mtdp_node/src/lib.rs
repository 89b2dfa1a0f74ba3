//! # mtdp: Modulated Transformer Diffusion Policy, in Rust
//!
//! The policy library behind the `mtdp` CLI and the `mtdp_node` ROS 2 node.
//!
//! - [`diffusion`]: noise schedules and samplers (DDPM, DDIM, DPM-Solver++ 2M).
//! - [`nn`]: layers shared by the networks (attention with PyTorch weight names,
//!   transformer layers, adaLN-Zero modulation, 1-D conv blocks).
//! - [`model`]: the noise-prediction networks (DP-Transformer, DP-UNet, MTDP, DP-DiT, MUDP).
//! - [`fast`]: the batch-1 inference path of every family (plain f32 kernels).
//! - [`engine`]: the fast training engine: forward and hand-written backward of the
//!   transformer families over bf16 (AMX / AVX-512 BF16) or f32 GEMMs, fused AdamW and EMA.
//! - [`vision`]: the image encoder (ResNet-18, GroupNorm option, pooling heads, crops).
//! - [`dataset`]: training datasets (replay-buffer zarr, robomimic HDF5) and sequence sampling.
//! - [`normalizer`]: diffusion_policy's LinearNormalizer.
//! - [`policy`]: observation window in, action chunk out; also the training loss.
//! - [`checkpoint`]: the self-describing safetensors checkpoint.
//! - [`import_dp`]: reading diffusion_policy `.ckpt` files without executing pickled code.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod diffusion;
pub mod engine;
pub mod error;
pub mod fast;
pub mod import_dp;
pub mod import_lerobot;
pub mod model;
pub mod nn;
pub mod normalizer;
pub mod policy;
pub mod presets;
pub mod train;
pub mod vision;

pub use error::{Error, Result};
pub mod ros;
