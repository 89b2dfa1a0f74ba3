//! DP-Transformer: diffusion_policy's `TransformerForDiffusion`.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::transformer_dims::TransformerDims;
use crate::nn::embedding::SinusoidalPosEmb;
use crate::nn::transformer::{causal_mask, memory_mask, DecoderLayer, Encoder};
use crate::nn::{dropout, mish, LayerNorm, Linear, DP_INIT};
use crate::Result;

/// Arguments of `TransformerForDiffusion.__init__`, same names.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Config {
    #[serde(flatten)]
    pub dims: TransformerDims,
    #[serde(default)]
    pub causal_attn: bool,
    #[serde(default = "d_true")]
    pub time_as_cond: bool,
    /// 0: per-token MLP condition encoder; > 0: that many TransformerEncoder layers.
    #[serde(default)]
    pub n_cond_layers: usize,
}

fn d_true() -> bool {
    true
}

/// The condition encoder: a per-token MLP (`encoder.0`, `encoder.2`) or a TransformerEncoder.
#[derive(Clone, Debug)]
pub(crate) enum CondEncoder {
    Mlp(Linear, Linear),
    Transformer(Encoder),
}

impl CondEncoder {
    pub(crate) fn new(
        cfg_layers: usize,
        n_emb: usize,
        n_head: usize,
        p_drop: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(if cfg_layers > 0 {
            CondEncoder::Transformer(Encoder::new(cfg_layers, n_emb, n_head, p_drop, vb)?)
        } else {
            CondEncoder::Mlp(
                Linear::with_init(n_emb, 4 * n_emb, DP_INIT, vb.pp("0"))?,
                Linear::with_init(4 * n_emb, n_emb, DP_INIT, vb.pp("2"))?,
            )
        })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            CondEncoder::Mlp(a, b) => b.forward(&mish(&a.forward(x)?)?),
            CondEncoder::Transformer(e) => e.forward_t(x, None, train),
        }
    }
}

/// Sizes of the condition path.
#[derive(Clone, Copy, Debug)]
pub(crate) struct CondPathConfig {
    pub n_emb: usize,
    pub n_head: usize,
    pub cond_dim: usize,
    /// Number of condition tokens (1 + To when observations condition the model).
    pub t_cond: usize,
    pub n_cond_layers: usize,
    pub p_drop_emb: f64,
    pub p_drop_attn: f64,
}

/// The condition path shared by DP-Transformer and MTDP: `[time token, obs tokens]` + learned
/// positions, through the condition encoder. Names: `cond_obs_emb`, `cond_pos_emb`, `encoder`.
#[derive(Clone, Debug)]
pub(crate) struct CondPath {
    pub time_emb: SinusoidalPosEmb,
    pub cond_obs_emb: Option<Linear>,
    pub cond_pos_emb: Tensor,
    pub encoder: CondEncoder,
    pub p_drop_emb: f64,
}

impl CondPath {
    pub(crate) fn new(c: &CondPathConfig, vb: &VarBuilder) -> Result<Self> {
        let CondPathConfig {
            n_emb,
            n_head,
            cond_dim,
            t_cond,
            n_cond_layers,
            p_drop_emb,
            p_drop_attn,
        } = *c;
        Ok(Self {
            time_emb: SinusoidalPosEmb::new(n_emb, vb.device())?,
            cond_obs_emb: if cond_dim > 0 {
                Some(Linear::with_init(
                    cond_dim,
                    n_emb,
                    DP_INIT,
                    vb.pp("cond_obs_emb"),
                )?)
            } else {
                None
            },
            cond_pos_emb: vb.get_with_hints((1, t_cond, n_emb), "cond_pos_emb", DP_INIT)?,
            encoder: CondEncoder::new(n_cond_layers, n_emb, n_head, p_drop_attn, vb.pp("encoder"))?,
            p_drop_emb,
        })
    }

    /// `t` (B,) f32, `cond` (B, To, Dc) -> encoder output (B, 1 + To, n_emb).
    pub(crate) fn forward_t(
        &self,
        t: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let time = self.time_emb.forward(t)?.unsqueeze(1)?;
        let tokens = match (&self.cond_obs_emb, cond) {
            (Some(emb), Some(c)) => Tensor::cat(&[time, emb.forward(c)?], 1)?,
            (Some(_), None) => {
                return Err(crate::Error::input(
                    "this model is conditioned on observations: cond is required",
                ))
            }
            (None, _) => time,
        };
        let tc = tokens.dim(1)?;
        let x = tokens.broadcast_add(&self.cond_pos_emb.narrow(1, 0, tc)?)?;
        let x = dropout(&x, self.p_drop_emb, train)?;
        self.encoder.forward_t(&x, train)
    }
}

enum Body {
    /// BERT-style encoder over `[time token, action tokens]` (time not a condition).
    EncoderOnly { encoder: Encoder },
    EncoderDecoder {
        cond: CondPath,
        decoder: Vec<DecoderLayer>,
        memory_mask: Option<Tensor>,
    },
}

/// diffusion_policy's `TransformerForDiffusion`.
pub struct TransformerForDiffusion {
    pub(crate) input_emb: Linear,
    pub(crate) pos_emb: Tensor,
    body: Body,
    time_emb: SinusoidalPosEmb,
    pub(crate) mask: Option<Tensor>,
    pub(crate) ln_f: LayerNorm,
    pub(crate) head: Linear,
    p_drop_emb: f64,
}

impl TransformerForDiffusion {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let obs_as_cond = cfg.dims.cond_dim > 0;
        if obs_as_cond && !cfg.time_as_cond {
            return Err(crate::Error::config(
                "dp_transformer: observations as condition require time_as_cond = true",
            ));
        }
        let mut t = cfg.dims.horizon;
        let mut t_cond = 1;
        if !cfg.time_as_cond {
            t += 1;
            t_cond -= 1;
        }
        if obs_as_cond {
            t_cond += cfg.dims.n_obs_steps;
        }
        let dev = vb.device().clone();
        let encoder_only = t_cond == 0;
        let body = if encoder_only {
            Body::EncoderOnly {
                encoder: Encoder::new(
                    cfg.dims.n_layer,
                    cfg.dims.n_emb,
                    cfg.dims.n_head,
                    cfg.dims.p_drop_attn,
                    vb.pp("encoder"),
                )?,
            }
        } else {
            let cond = CondPath::new(
                &CondPathConfig {
                    n_emb: cfg.dims.n_emb,
                    n_head: cfg.dims.n_head,
                    cond_dim: cfg.dims.cond_dim,
                    t_cond,
                    n_cond_layers: cfg.n_cond_layers,
                    p_drop_emb: cfg.dims.p_drop_emb,
                    p_drop_attn: cfg.dims.p_drop_attn,
                },
                &vb,
            )?;
            let decoder = (0..cfg.dims.n_layer)
                .map(|i| {
                    DecoderLayer::new(
                        cfg.dims.n_emb,
                        cfg.dims.n_head,
                        cfg.dims.p_drop_attn,
                        vb.pp(format!("decoder.layers.{i}")),
                    )
                })
                .collect::<Result<_>>()?;
            let memory_mask = if cfg.causal_attn && cfg.time_as_cond && obs_as_cond {
                Some(memory_mask(t, t_cond, &dev)?)
            } else {
                None
            };
            Body::EncoderDecoder {
                cond,
                decoder,
                memory_mask,
            }
        };
        Ok(Self {
            input_emb: Linear::with_init(
                cfg.dims.input_dim,
                cfg.dims.n_emb,
                DP_INIT,
                vb.pp("input_emb"),
            )?,
            pos_emb: vb.get_with_hints((1, t, cfg.dims.n_emb), "pos_emb", DP_INIT)?,
            body,
            time_emb: SinusoidalPosEmb::new(cfg.dims.n_emb, &dev)?,
            mask: if cfg.causal_attn {
                Some(causal_mask(t, &dev)?)
            } else {
                None
            },
            ln_f: LayerNorm::new(cfg.dims.n_emb, vb.pp("ln_f"))?,
            head: Linear::with_init(cfg.dims.n_emb, cfg.dims.output_dim, DP_INIT, vb.pp("head"))?,
            p_drop_emb: cfg.dims.p_drop_emb,
        })
    }
}

impl TransformerForDiffusion {
    /// The condition path, decoder layers and memory mask (None for the encoder-only form).
    pub(crate) fn encoder_decoder(&self) -> Option<(&CondPath, &[DecoderLayer], Option<&Tensor>)> {
        match &self.body {
            Body::EncoderOnly { .. } => None,
            Body::EncoderDecoder {
                cond,
                decoder,
                memory_mask,
            } => Some((cond, decoder, memory_mask.as_ref())),
        }
    }
}

impl super::NoiseModel for TransformerForDiffusion {
    fn fast(
        &self,
        opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        Ok(
            crate::fast::transformer::FastDpTransformer::from(self, opts)?
                .map(|m| Box::new(m) as Box<dyn crate::fast::FastModel>),
        )
    }

    fn forward_t(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let b = sample.dim(0)?;
        let t = super::timesteps_f32(timestep, b)?;
        let input = self.input_emb.forward(sample)?;
        let x = match &self.body {
            Body::EncoderOnly { encoder } => {
                let time = self.time_emb.forward(&t)?.unsqueeze(1)?;
                let tokens = Tensor::cat(&[time, input], 1)?;
                let n = tokens.dim(1)?;
                let x = tokens.broadcast_add(&self.pos_emb.narrow(1, 0, n)?)?;
                let x = dropout(&x, self.p_drop_emb, train)?;
                let x = encoder.forward_t(&x, self.mask.as_ref(), train)?;
                x.narrow(1, 1, n - 1)?
            }
            Body::EncoderDecoder {
                cond: path,
                decoder,
                memory_mask,
            } => {
                let memory = path.forward_t(&t, cond, train)?;
                let n = input.dim(1)?;
                let mut x = input.broadcast_add(&self.pos_emb.narrow(1, 0, n)?)?;
                x = dropout(&x, self.p_drop_emb, train)?;
                for layer in decoder {
                    x = layer.forward_t(
                        &x,
                        &memory,
                        self.mask.as_ref(),
                        memory_mask.as_ref(),
                        train,
                    )?;
                }
                x
            }
        };
        let x = self.ln_f.forward_t(&x, train)?;
        self.head.forward(&x)
    }
}
