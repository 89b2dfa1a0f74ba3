//! MTDP: the DP-Transformer with Modulated Attention decoder blocks.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::dp_transformer::{CondPath, CondPathConfig};
use super::transformer_dims::TransformerDims;
use crate::nn::modulation::{modulate, AdaLnZero, ModulatedBlock};
use crate::nn::transformer::{causal_mask, memory_mask};
use crate::nn::{dropout, LayerNorm, Linear, DP_INIT};
use crate::Result;

/// The Modulated Attention variant of an MTDP block (defined with the modulation code).
pub use crate::nn::modulation::Variant;

/// MTDP: DP-Transformer's arguments plus the variant.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Config {
    #[serde(flatten)]
    pub dims: TransformerDims,
    #[serde(default)]
    pub causal_attn: bool,
    #[serde(default)]
    pub n_cond_layers: usize,
    #[serde(default)]
    pub variant: Variant,
}

/// DiT's final layer: modulated LayerNorm (shift, scale from `c`) then the output head.
/// Names: `final_layer.adaLN_modulation.1`, `head`.
#[derive(Clone, Debug)]
pub(crate) struct ModulatedHead {
    pub(crate) ada: AdaLnZero,
    norm: LayerNorm,
    pub(crate) head: Linear,
}

impl ModulatedHead {
    pub(crate) fn new(
        n_emb: usize,
        c_dim: usize,
        out: usize,
        zero_head: bool,
        vb: &VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            ada: AdaLnZero::new(c_dim, n_emb, 2, vb.pp("final_layer"))?,
            norm: LayerNorm::no_affine(n_emb, 1e-6),
            head: if zero_head {
                Linear::zeros(n_emb, out, vb.pp("head"))?
            } else {
                Linear::with_init(n_emb, out, DP_INIT, vb.pp("head"))?
            },
        })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, c: &Tensor, train: bool) -> Result<Tensor> {
        let m = self.ada.forward(c)?;
        let h = modulate(&self.norm.forward_t(x, train)?, &m[0], &m[1])?;
        self.head.forward(&h)
    }
}

/// MTDP: DP-Transformer's condition encoder; every decoder layer a Modulated Attention block.
///
/// The modulation vector is `cond_proj(flatten(encoder output))`: one Linear over the
/// concatenated condition tokens `[time, obs_1..obs_To]` (see docs/architecture.md).
pub struct Mtdp {
    pub(crate) input_emb: Linear,
    pub(crate) pos_emb: Tensor,
    pub(crate) cond: CondPath,
    pub(crate) cond_proj: Linear,
    pub(crate) blocks: Vec<ModulatedBlock>,
    pub(crate) final_layer: ModulatedHead,
    pub(crate) mask: Option<Tensor>,
    pub(crate) memory_mask: Option<Tensor>,
    t_cond: usize,
    p_drop_emb: f64,
}

impl Mtdp {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let n = cfg.dims.n_emb;
        let t = cfg.dims.horizon;
        let t_cond = cfg.dims.memory_tokens();
        let dev = vb.device().clone();
        let cond = CondPath::new(
            &CondPathConfig {
                n_emb: n,
                n_head: cfg.dims.n_head,
                cond_dim: cfg.dims.cond_dim,
                t_cond,
                n_cond_layers: cfg.n_cond_layers,
                p_drop_emb: cfg.dims.p_drop_emb,
                p_drop_attn: cfg.dims.p_drop_attn,
            },
            &vb,
        )?;
        let blocks = (0..cfg.dims.n_layer)
            .map(|i| {
                ModulatedBlock::new(
                    cfg.variant,
                    n,
                    cfg.dims.n_head,
                    n,
                    4 * n,
                    cfg.dims.p_drop_attn,
                    vb.pp(format!("decoder.layers.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            input_emb: Linear::with_init(cfg.dims.input_dim, n, DP_INIT, vb.pp("input_emb"))?,
            pos_emb: vb.get_with_hints((1, t, n), "pos_emb", DP_INIT)?,
            cond,
            cond_proj: Linear::with_init(t_cond * n, n, DP_INIT, vb.pp("cond_proj"))?,
            blocks,
            final_layer: ModulatedHead::new(n, n, cfg.dims.output_dim, false, &vb)?,
            mask: if cfg.causal_attn {
                Some(causal_mask(t, &dev)?)
            } else {
                None
            },
            memory_mask: if cfg.causal_attn && cfg.dims.cond_dim > 0 {
                Some(memory_mask(t, t_cond, &dev)?)
            } else {
                None
            },
            t_cond,
            p_drop_emb: cfg.dims.p_drop_emb,
        })
    }

    /// Encoder output (B, 1 + To, n_emb) and the modulation vector (B, n_emb).
    pub fn condition(
        &self,
        t: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let memory = self.cond.forward_t(t, cond, train)?;
        let b = memory.dim(0)?;
        let c = self.cond_proj.forward(&memory.reshape((b, ()))?)?;
        debug_assert_eq!(memory.dim(1)?, self.t_cond);
        Ok((memory, c))
    }
}

impl super::NoiseModel for Mtdp {
    fn forward_t(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let b = sample.dim(0)?;
        let t = super::timesteps_f32(timestep, b)?;
        let (memory, c) = self.condition(&t, cond, train)?;
        let x = self.input_emb.forward(sample)?;
        let n = x.dim(1)?;
        let mut x = dropout(
            &x.broadcast_add(&self.pos_emb.narrow(1, 0, n)?)?,
            self.p_drop_emb,
            train,
        )?;
        for blk in &self.blocks {
            x = blk.forward_t(
                &x,
                Some(&memory),
                &c,
                self.mask.as_ref(),
                self.memory_mask.as_ref(),
                train,
            )?;
        }
        self.final_layer.forward_t(&x, &c, train)
    }

    fn fast(
        &self,
        opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        Ok(Some(Box::new(crate::fast::transformer::FastMtdp::from(
            self, opts,
        )?)))
    }
}
