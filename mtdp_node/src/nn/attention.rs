//! Multi-head attention with `torch.nn.MultiheadAttention`'s parameters
//! (`in_proj_weight` (3E, E), `in_proj_bias` (3E), `out_proj.{weight,bias}`), batch first.

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use super::{dropout, softmax_last, Linear, DP_INIT};
use crate::Result;

#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    w_q: Tensor,
    w_kv: Tensor,
    pub(crate) w_qkv: Tensor,
    b_q: Tensor,
    b_kv: Tensor,
    pub(crate) b_qkv: Tensor,
    pub(crate) out_proj: Linear,
    pub(crate) n_head: usize,
    pub(crate) embed_dim: usize,
    p_drop: f64,
}

impl MultiheadAttention {
    pub fn new(embed_dim: usize, n_head: usize, p_drop: f64, vb: VarBuilder) -> Result<Self> {
        Self::build(embed_dim, n_head, p_drop, false, vb)
    }

    /// Like [`Self::new`] but `out_proj` starts at zero, so the sublayer's output starts at zero.
    pub fn new_zero_out(
        embed_dim: usize,
        n_head: usize,
        p_drop: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::build(embed_dim, n_head, p_drop, true, vb)
    }

    fn build(
        embed_dim: usize,
        n_head: usize,
        p_drop: f64,
        zero_out: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        if n_head == 0 || !embed_dim.is_multiple_of(n_head) {
            return Err(crate::Error::config(format!(
                "embedding size {embed_dim} is not divisible by n_head {n_head}"
            )));
        }
        let e = embed_dim;
        let w_qkv = vb.get_with_hints((3 * e, e), "in_proj_weight", DP_INIT)?;
        let b_qkv = vb.get_with_hints(3 * e, "in_proj_bias", Init::Const(0.0))?;
        let out_proj = if zero_out {
            Linear::zeros(e, e, vb.pp("out_proj"))?
        } else {
            Linear::with_init(e, e, DP_INIT, vb.pp("out_proj"))?
        };
        Ok(Self {
            w_q: w_qkv.narrow(0, 0, e)?,
            w_kv: w_qkv.narrow(0, e, 2 * e)?,
            b_q: b_qkv.narrow(0, 0, e)?,
            b_kv: b_qkv.narrow(0, e, 2 * e)?,
            w_qkv,
            b_qkv,
            out_proj,
            n_head,
            embed_dim,
            p_drop,
        })
    }

    fn project(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
        super::matmul_t(x, w, Some(b))
    }

    /// (B, L, E) -> (B, H, L, D)
    fn heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let d = self.embed_dim / self.n_head;
        Ok(x.reshape((b, l, self.n_head, d))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    /// Self-attention of `x` (B, L, E); `mask` (L, L) is additive (0 / -inf).
    pub fn self_attn(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let e = self.embed_dim;
        let qkv = Self::project(x, &self.w_qkv, &self.b_qkv)?;
        let q = qkv.narrow(2, 0, e)?;
        let k = qkv.narrow(2, e, e)?;
        let v = qkv.narrow(2, 2 * e, e)?;
        self.attend(&q, &k, &v, mask, train)
    }

    /// Cross-attention from `x` (B, L, E) to `memory` (B, S, E); `mask` (L, S) additive.
    pub fn cross_attn(
        &self,
        x: &Tensor,
        memory: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let e = self.embed_dim;
        let q = Self::project(x, &self.w_q, &self.b_q)?;
        let kv = Self::project(memory, &self.w_kv, &self.b_kv)?;
        let k = kv.narrow(2, 0, e)?;
        let v = kv.narrow(2, e, e)?;
        self.attend(&q, &k, &v, mask, train)
    }

    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (b, l, e) = q.dims3()?;
        let d = e / self.n_head;
        let q = self.heads(q)?;
        let k = self.heads(k)?;
        let v = self.heads(v)?;
        let mut att = (q.matmul(&k.t()?)? * (1.0 / (d as f64).sqrt()))?;
        if let Some(m) = mask {
            att = att.broadcast_add(m)?;
        }
        let att = softmax_last(&att, train)?;
        let att = dropout(&att, self.p_drop, train)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, l, e))?;
        self.out_proj.forward(&y)
    }
}
