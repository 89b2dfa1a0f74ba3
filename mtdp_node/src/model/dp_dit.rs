//! DP-DiT: DiT blocks over the action tokens, conditioned on time + observation features.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::mtdp::ModulatedHead;
use super::transformer_dims::TransformerDims;
use crate::nn::embedding::SinusoidalPosEmb;
use crate::nn::modulation::{ModulatedBlock, Variant};
use crate::nn::{dropout, silu, Linear, DP_INIT};
use crate::Result;

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Config {
    #[serde(flatten)]
    pub dims: TransformerDims,
}

/// DP-DiT: `c = t_embedder(t) + cond_emb(flatten(obs))`; DiT blocks (adaLN-Zero self-attention
/// + FFN) over the action tokens; DiT's final layer with a zero-initialised head.
pub struct DpDit {
    pub(crate) input_emb: Linear,
    pub(crate) pos_emb: Tensor,
    pub(crate) time_freq: SinusoidalPosEmb,
    pub(crate) t_mlp0: Linear,
    pub(crate) t_mlp2: Linear,
    pub(crate) cond_emb: Option<Linear>,
    pub(crate) blocks: Vec<ModulatedBlock>,
    pub(crate) final_layer: ModulatedHead,
    p_drop_emb: f64,
}

impl DpDit {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let n = cfg.dims.n_emb;
        let blocks = (0..cfg.dims.n_layer)
            .map(|i| {
                ModulatedBlock::new(
                    Variant::DitSelfAttention,
                    n,
                    cfg.dims.n_head,
                    n,
                    4 * n,
                    cfg.dims.p_drop_attn,
                    vb.pp(format!("blocks.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            input_emb: Linear::with_init(cfg.dims.input_dim, n, DP_INIT, vb.pp("input_emb"))?,
            pos_emb: vb.get_with_hints((1, cfg.dims.horizon, n), "pos_emb", DP_INIT)?,
            time_freq: SinusoidalPosEmb::new(n, vb.device())?,
            t_mlp0: Linear::with_init(n, n, DP_INIT, vb.pp("t_embedder.mlp.0"))?,
            t_mlp2: Linear::with_init(n, n, DP_INIT, vb.pp("t_embedder.mlp.2"))?,
            cond_emb: if cfg.dims.cond_dim > 0 {
                Some(Linear::with_init(
                    cfg.dims.n_obs_steps * cfg.dims.cond_dim,
                    n,
                    DP_INIT,
                    vb.pp("cond_emb"),
                )?)
            } else {
                None
            },
            blocks,
            final_layer: ModulatedHead::new(n, n, cfg.dims.output_dim, true, &vb)?,
            p_drop_emb: cfg.dims.p_drop_emb,
        })
    }
}

impl super::NoiseModel for DpDit {
    fn forward_t(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let b = sample.dim(0)?;
        let t = super::timesteps_f32(timestep, b)?;
        let mut c = self
            .t_mlp2
            .forward(&silu(&self.t_mlp0.forward(&self.time_freq.forward(&t)?)?)?)?;
        if let Some(emb) = &self.cond_emb {
            let obs = cond.ok_or_else(|| {
                crate::Error::input("this model is conditioned on observations: cond is required")
            })?;
            c = (c + emb.forward(&obs.reshape((b, ()))?)?)?;
        }
        let x = self.input_emb.forward(sample)?;
        let n = x.dim(1)?;
        let mut x = dropout(
            &x.broadcast_add(&self.pos_emb.narrow(1, 0, n)?)?,
            self.p_drop_emb,
            train,
        )?;
        for blk in &self.blocks {
            x = blk.forward_t(&x, None, &c, None, None, train)?;
        }
        self.final_layer.forward_t(&x, &c, train)
    }

    fn fast(
        &self,
        opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        Ok(Some(Box::new(crate::fast::transformer::FastDit::from(
            self, opts,
        )?)))
    }
}
