//! Pre-norm (`norm_first=True`) transformer layers with `torch.nn.Transformer*Layer` names,
//! GELU (exact erf) feed-forward of width 4 x n_emb, as diffusion_policy builds them.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::attention::MultiheadAttention;
use super::{dropout, LayerNorm, Linear, DP_INIT};
use crate::Result;

/// `linear1 -> GELU -> dropout -> linear2`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    pub linear1: Linear,
    pub linear2: Linear,
    p_drop: f64,
}

impl FeedForward {
    pub fn new(n_emb: usize, hidden: usize, p_drop: f64, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            linear1: Linear::with_init(n_emb, hidden, DP_INIT, vb.pp("linear1"))?,
            linear2: Linear::with_init(hidden, n_emb, DP_INIT, vb.pp("linear2"))?,
            p_drop,
        })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.linear1.forward(x)?.gelu_erf()?;
        let h = dropout(&h, self.p_drop, train)?;
        self.linear2.forward(&h)
    }
}

/// `nn.TransformerEncoderLayer(norm_first=True, activation="gelu", batch_first=True)`.
#[derive(Clone, Debug)]
pub struct EncoderLayer {
    pub(crate) self_attn: MultiheadAttention,
    pub(crate) ff: FeedForward,
    pub(crate) norm1: LayerNorm,
    pub(crate) norm2: LayerNorm,
    p_drop: f64,
}

impl EncoderLayer {
    pub fn new(n_emb: usize, n_head: usize, p_drop: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::new(n_emb, n_head, p_drop, vb.pp("self_attn"))?,
            ff: FeedForward::new(n_emb, 4 * n_emb, p_drop, &vb)?,
            norm1: LayerNorm::new(n_emb, vb.pp("norm1"))?,
            norm2: LayerNorm::new(n_emb, vb.pp("norm2"))?,
            p_drop,
        })
    }

    pub fn forward_t(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let h = self
            .self_attn
            .self_attn(&self.norm1.forward_t(x, train)?, mask, train)?;
        let x = (x + dropout(&h, self.p_drop, train)?)?;
        let h = self
            .ff
            .forward_t(&self.norm2.forward_t(&x, train)?, train)?;
        Ok((x + dropout(&h, self.p_drop, train)?)?)
    }
}

/// A stack of encoder layers (`nn.TransformerEncoder`, no final norm): names `layers.{i}.*`.
#[derive(Clone, Debug)]
pub struct Encoder {
    pub(crate) layers: Vec<EncoderLayer>,
}

impl Encoder {
    pub fn new(
        n_layer: usize,
        n_emb: usize,
        n_head: usize,
        p_drop: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let layers = (0..n_layer)
            .map(|i| EncoderLayer::new(n_emb, n_head, p_drop, vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    pub fn forward_t(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward_t(&x, mask, train)?;
        }
        Ok(x)
    }
}

/// `nn.TransformerDecoderLayer(norm_first=True, activation="gelu", batch_first=True)`.
#[derive(Clone, Debug)]
pub struct DecoderLayer {
    pub(crate) self_attn: MultiheadAttention,
    pub(crate) multihead_attn: MultiheadAttention,
    pub(crate) ff: FeedForward,
    pub(crate) norm1: LayerNorm,
    pub(crate) norm2: LayerNorm,
    pub(crate) norm3: LayerNorm,
    p_drop: f64,
}

impl DecoderLayer {
    pub fn new(n_emb: usize, n_head: usize, p_drop: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::new(n_emb, n_head, p_drop, vb.pp("self_attn"))?,
            multihead_attn: MultiheadAttention::new(
                n_emb,
                n_head,
                p_drop,
                vb.pp("multihead_attn"),
            )?,
            ff: FeedForward::new(n_emb, 4 * n_emb, p_drop, &vb)?,
            norm1: LayerNorm::new(n_emb, vb.pp("norm1"))?,
            norm2: LayerNorm::new(n_emb, vb.pp("norm2"))?,
            norm3: LayerNorm::new(n_emb, vb.pp("norm3"))?,
            p_drop,
        })
    }

    pub fn forward_t(
        &self,
        x: &Tensor,
        memory: &Tensor,
        tgt_mask: Option<&Tensor>,
        memory_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let h = self
            .self_attn
            .self_attn(&self.norm1.forward_t(x, train)?, tgt_mask, train)?;
        let x = (x + dropout(&h, self.p_drop, train)?)?;
        let h = self.multihead_attn.cross_attn(
            &self.norm2.forward_t(&x, train)?,
            memory,
            memory_mask,
            train,
        )?;
        let x = (x + dropout(&h, self.p_drop, train)?)?;
        let h = self
            .ff
            .forward_t(&self.norm3.forward_t(&x, train)?, train)?;
        Ok((x + dropout(&h, self.p_drop, train)?)?)
    }
}

/// Additive causal mask (T, T): 0 on and below the diagonal, -inf above.
pub fn causal_mask(t: usize, device: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..t)
        .flat_map(|i| (0..t).map(move |j| if j <= i { 0.0 } else { f32::NEG_INFINITY }))
        .collect();
    Ok(Tensor::from_vec(v, (t, t), device)?)
}

/// diffusion_policy's memory mask (T, S): action token t sees condition tokens s with t >= s - 1
/// (the time token and the observations up to t).
pub fn memory_mask(t: usize, s: usize, device: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..t)
        .flat_map(|i| (0..s).map(move |j| if i + 1 >= j { 0.0 } else { f32::NEG_INFINITY }))
        .collect();
    Ok(Tensor::from_vec(v, (t, s), device)?)
}
