//! # mtdp: Modulated Transformer Diffusion Policy, in Rust
//!
//! The policy library behind the `mtdp` CLI and the `mtdp_node` ROS 2 node.
//!
//! - [`diffusion`]: noise schedules and samplers (DDPM, DDIM, DPM-Solver++ 2M).
//! - [`nn`]: layers shared by the networks (attention with PyTorch weight names,
//!   transformer layers, adaLN-Zero modulation, 1-D conv blocks).
//! - [`model`]: the noise-prediction networks (DP-Transformer, DP-UNet, MTDP, DP-DiT, MUDP).
//! - [`fast`]: the batch-1 inference path of every family (plain f32 kernels).
//! - [`engine`] (feature `train`): the fast training engine: forward and hand-written backward
//!   of the transformer families over bf16 (AMX / AVX-512 BF16) or f32 GEMMs, fused AdamW and EMA.
//! - [`vision`]: the image encoder (ResNet-18, GroupNorm option, pooling heads, crops).
//! - [`dataset`] (feature `train`): training datasets (replay-buffer zarr, robomimic HDF5) and
//!   sequence sampling.
//! - [`normalizer`]: diffusion_policy's LinearNormalizer.
//! - [`policy`]: observation window in, action chunk out; also the training loss.
//! - [`checkpoint`]: the self-describing safetensors checkpoint.
//! - [`train`] (feature `train`): the trainer, its config, optimizer, EMA and log plots.
//! - [`import_dp`], [`import_lerobot`] (feature `import`): reading diffusion_policy `.ckpt` files
//!   without executing pickled code, and LeRobot policy folders.
//! - [`ros`]: the ROS 2 node (parameters, lifecycle, observation windows, the inference loop).
//!
//! Without the features `train` and `import` (both on by default) the library is the
//! inference core the node needs, and links no HDF5, zarrs or plotters.

pub mod bench;
pub mod checkpoint;
pub mod config;
#[cfg(feature = "train")]
pub mod dataset;
pub mod diffusion;
pub mod engine;
pub mod error;
pub mod fast;
#[cfg(feature = "import")]
pub mod import_dp;
#[cfg(feature = "import")]
pub mod import_lerobot;
pub mod model;
pub mod nn;
pub mod normalizer;
pub mod policy;
pub mod presets;
#[cfg(feature = "train")]
pub mod train;
pub mod vision;

pub use error::{Error, Result};
pub mod ros;
