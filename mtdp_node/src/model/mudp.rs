//! MUDP: DP-UNet with a Modulated Attention block in every down and up stage.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::dp_unet::{ConditionalUnet1D, StageBlock};
use crate::nn::modulation::ModulatedBlock;
use crate::nn::modulation::Variant;
use crate::nn::{Linear, DP_INIT};
use crate::Result;

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Config {
    #[serde(flatten)]
    pub unet: super::dp_unet::Config,
    /// Heads of the Modulated Attention blocks.
    #[serde(default = "d_heads")]
    pub n_head: usize,
    /// FFN width of the Modulated Attention blocks, in multiples of the stage's channels.
    #[serde(default = "d_ratio")]
    pub mlp_ratio: usize,
}

fn d_ratio() -> usize {
    4
}

fn d_heads() -> usize {
    4
}

/// The Modulated Attention block of a MUDP stage, over the horizon axis.
///
/// Tokens are the UNet feature map's time steps (B, T, C) plus a fixed sinusoidal position
/// code; the cross-attention memory is `[time token, obs tokens]` projected to C
/// (`cond_time_emb`, `cond_obs_emb`); the modulation vector is the UNet's global condition.
struct MudpBlock {
    block: ModulatedBlock,
    cond_time_emb: Linear,
    cond_obs_emb: Linear,
    step_dim: usize,
    channels: usize,
    /// The position code of the last sequence length seen (the length is fixed per stage, so
    /// it is computed once instead of at every denoising step).
    pe_cache: parking_lot::Mutex<Option<(usize, Tensor)>>,
}

impl MudpBlock {
    fn new(
        c: usize,
        cond_dim: usize,
        step_dim: usize,
        obs_dim: usize,
        n_head: usize,
        mlp_ratio: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if n_head == 0 || !c.is_multiple_of(n_head) {
            return Err(crate::Error::config(format!(
                "mudp: channel count {c} is not divisible by n_head {n_head}"
            )));
        }
        Ok(Self {
            block: ModulatedBlock::new(
                Variant::MSelfAttention,
                c,
                n_head,
                cond_dim,
                mlp_ratio * c,
                0.0,
                vb.clone(),
            )?,
            cond_time_emb: Linear::with_init(step_dim, c, DP_INIT, vb.pp("cond_time_emb"))?,
            cond_obs_emb: Linear::with_init(obs_dim.max(1), c, DP_INIT, vb.pp("cond_obs_emb"))?,
            step_dim,
            channels: c,
            pe_cache: parking_lot::Mutex::new(None),
        })
    }
}

/// Sinusoidal position code (T, C) row-major, as in "Attention is all you need".
pub(crate) fn position_code_values(t: usize, c: usize) -> Vec<f32> {
    let mut v = vec![0f32; t * c];
    for p in 0..t {
        for i in 0..c {
            let k = (i / 2) as f64;
            let angle = p as f64 / 10000f64.powf(2.0 * k / c as f64);
            v[p * c + i] = if i % 2 == 0 { angle.sin() } else { angle.cos() } as f32;
        }
    }
    v
}

/// [`position_code_values`] as a (1, T, C) tensor.
fn position_code(t: usize, c: usize, dev: &candle_core::Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        position_code_values(t, c),
        (1, t, c),
        dev,
    )?)
}

impl StageBlock for MudpBlock {
    fn forward(
        &self,
        x: &Tensor,
        global: &Tensor,
        _t: &Tensor,
        obs: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (b, c, t) = x.dims3()?;
        debug_assert_eq!(c, self.channels);
        let pe = {
            let mut cache = self.pe_cache.lock();
            match &*cache {
                Some((len, pe)) if *len == t => pe.clone(),
                _ => {
                    let pe = position_code(t, c, x.device())?;
                    *cache = Some((t, pe.clone()));
                    pe
                }
            }
        };
        let tokens = x.transpose(1, 2)?.broadcast_add(&pe)?;
        let time_tok = self
            .cond_time_emb
            .forward(&global.narrow(1, 0, self.step_dim)?)?
            .unsqueeze(1)?;
        let memory = match obs {
            Some(o) => Tensor::cat(&[time_tok, self.cond_obs_emb.forward(o)?], 1)?,
            None => time_tok,
        };
        let y = self
            .block
            .forward_t(&tokens, Some(&memory), global, None, None, train)?;
        let y = y.broadcast_sub(&pe)?;
        debug_assert_eq!(y.dim(0)?, b);
        Ok(y.transpose(1, 2)?.contiguous()?)
    }

    fn fast(&self, opts: &crate::fast::FastOptions) -> Result<crate::fast::unet::FStage> {
        Ok(crate::fast::unet::FStage::Mudp(Box::new(
            crate::fast::unet::FMudpBlock::new(
                &self.block,
                &self.cond_time_emb,
                &self.cond_obs_emb,
                self.step_dim,
                opts,
            )?,
        )))
    }
}

/// MUDP: DP-UNet whose down / up stages have a Modulated Attention block as their second block.
pub struct Mudp {
    unet: ConditionalUnet1D,
}

impl Mudp {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let u = &cfg.unet;
        let step_dim = u.diffusion_step_embed_dim;
        let obs_dim = u.global_cond_dim.checked_div(u.n_obs_steps).unwrap_or(0);
        let (n_head, ratio) = (cfg.n_head, cfg.mlp_ratio);
        let second =
            move |c: usize, cond_dim: usize, vb: VarBuilder| -> Result<Box<dyn StageBlock>> {
                Ok(Box::new(MudpBlock::new(
                    c, cond_dim, step_dim, obs_dim, n_head, ratio, vb,
                )?))
            };
        Ok(Self {
            unet: ConditionalUnet1D::with_second_blocks(u, vb, &second)?,
        })
    }
}

impl super::NoiseModel for Mudp {
    fn forward_t(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        self.unet.forward_trunk(sample, timestep, cond, train)
    }

    fn fast(
        &self,
        opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        self.unet.fast(opts)
    }
}
