//! The fast training engine: forward and hand-written backward passes of the networks over
//! batched GEMM kernels ([`gemm`]), on one flat `f32` parameter buffer ([`params`]). Its image
//! encoder ([`resnet`]) also serves inference ([`crate::fast::vision`]), so the module is part
//! of the lean build too (the optimizer, [`optim`], comes with the `train` feature).
//!
//! The networks are built from a checkpoint's config and tensors by name; the candle modules
//! of [`crate::model`] stay the reference the engine is tested against (forward and
//! gradients).

pub mod block;
pub mod conv;
pub mod conv2d;
pub mod gemm;
pub mod group_norm;
pub(crate) mod im2col;
pub mod math;
pub mod net;
pub mod ops;
pub mod params;
pub mod resnet;
pub mod transformer;
pub mod unet;

#[cfg(feature = "train")]
pub mod optim;
