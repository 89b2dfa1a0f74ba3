//! One entry point over the engine's network families: [`Network`] (a transformer or a UNet
//! net) and its [`NetTape`], so that the training step does not care which it runs.

use super::gemm::Isa;
use super::ops::MaskRng;
use super::params::Layout;
use super::transformer::{Input, Tape, TransformerNet};
use super::unet::{UnetNet, UnetTape};
use crate::model::ModelConfig;
use crate::Result;

/// A network the engine trains.
#[derive(Clone, Debug)]
pub enum Network {
    Transformer(TransformerNet),
    Unet(UnetNet),
}

/// A [`Network`]'s tape (what the forward keeps for the backward).
#[derive(Clone, Debug)]
pub enum NetTape {
    Transformer(Box<Tape>),
    Unet(Box<UnetTape>),
}

impl Network {
    /// The network of `cfg` over the parameters of `layout` (names `model.*`).
    pub fn new(cfg: &ModelConfig, layout: &Layout) -> Result<Self> {
        if let Some(t) = TransformerNet::new(cfg, layout)? {
            return Ok(Self::Transformer(t));
        }
        match UnetNet::new(cfg, layout)? {
            Some(u) => Ok(Self::Unet(u)),
            None => Err(crate::Error::config(format!(
                "engine: fast does not train the {} family; use engine: reference",
                cfg.family()
            ))),
        }
    }

    /// An empty tape for this network.
    pub fn tape(&self) -> NetTape {
        match self {
            Self::Transformer(_) => NetTape::Transformer(Box::default()),
            Self::Unet(_) => NetTape::Unet(Box::default()),
        }
    }

    /// Forward of a batch (the prediction in [`NetTape::pred`]); with `rng`, dropout is active.
    pub fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        inp: &Input,
        tape: &mut NetTape,
        rng: Option<&mut MaskRng>,
    ) -> Result<()> {
        match (self, tape) {
            (Self::Transformer(n), NetTape::Transformer(t)) => n.forward(isa, p, inp, t, rng),
            // the UNet families have no dropout
            (Self::Unet(n), NetTape::Unet(t)) => n.forward(isa, p, inp, t),
            _ => Err(crate::Error::input(
                "fast engine: a tape of another network",
            )),
        }
    }

    /// Backward from `dpred` after [`Self::forward`] on the same tape; adds every parameter's
    /// gradient into `g`, and with `want_dcond` leaves d(cond) in [`NetTape::dcond`].
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        inp: &Input,
        dpred: &[f32],
        g: &mut [f32],
        tape: &mut NetTape,
        want_dcond: bool,
    ) -> Result<()> {
        match (self, tape) {
            (Self::Transformer(n), NetTape::Transformer(t)) => {
                n.backward(isa, p, inp, dpred, g, t, want_dcond)
            }
            (Self::Unet(n), NetTape::Unet(t)) => n.backward(isa, p, inp, dpred, g, t, want_dcond),
            _ => Err(crate::Error::input(
                "fast engine: a tape of another network",
            )),
        }
    }

    /// Multiply-adds of one forward at batch `b` and horizon `horizon` (x 2 for FLOPs).
    pub fn forward_macs(&self, b: usize, horizon: usize) -> f64 {
        match self {
            Self::Transformer(n) => n.forward_macs(b),
            Self::Unet(n) => n.forward_macs(b, horizon),
        }
    }
}

impl NetTape {
    /// The last forward's prediction (b, horizon, action_dim).
    pub fn pred(&self) -> &[f32] {
        match self {
            Self::Transformer(t) => &t.pred,
            Self::Unet(t) => &t.pred,
        }
    }

    /// The last backward's d(cond), when it was asked for.
    pub fn dcond(&self) -> &[f32] {
        match self {
            Self::Transformer(t) => &t.dcond,
            Self::Unet(t) => &t.dcond,
        }
    }
}
