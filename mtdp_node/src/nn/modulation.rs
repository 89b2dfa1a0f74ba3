//! Modulated Attention: adaLN-Zero modulation (DiT) and the transformer block of MTDP / MUDP.
//!
//! A conditioning vector `c` (B, C) is mapped by `SiLU -> Linear` (zero-initialised) to
//! shift / scale / gate vectors; a modulated sublayer computes
//! `x + gate * f(LN(x) * (1 + scale) + shift)`. Because the gates start at zero every
//! modulated sublayer starts as the identity. Sublayers that are *not* modulated (the plain
//! cross-attention of `m_self_attention`, the plain self-attention of `m_cross_attention`) have
//! their output projection zero-initialised instead, so the whole block starts as the identity.
//! See `docs/architecture.md` for the reasons.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::attention::MultiheadAttention;
use super::transformer::FeedForward;
use super::{dropout, silu, LayerNorm, Linear};
use crate::Result;

/// The four Modulated Attention variants of the paper (Fig. 2).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// (a) modulated self-attention + FFN, plain cross-attention (the paper's choice).
    #[default]
    MSelfAttention,
    /// (b) plain self-attention, modulated cross-attention + FFN.
    MCrossAttention,
    /// (c) modulated self-attention + FFN, no cross-attention (DiT block).
    DitSelfAttention,
    /// (d) modulated cross-attention + FFN, no self-attention.
    DitCrossAttention,
}

impl Variant {
    pub const ALL: [Variant; 4] = [
        Variant::MSelfAttention,
        Variant::MCrossAttention,
        Variant::DitSelfAttention,
        Variant::DitCrossAttention,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            Variant::MSelfAttention => "m_self_attention",
            Variant::MCrossAttention => "m_cross_attention",
            Variant::DitSelfAttention => "dit_self_attention",
            Variant::DitCrossAttention => "dit_cross_attention",
        }
    }
}

impl std::str::FromStr for Variant {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        Variant::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| crate::Error::Unknown {
                kind: "MTDP variant",
                name: s.into(),
                expected: Variant::ALL.map(|v| v.name()).join(", "),
            })
    }
}

/// `x * (1 + scale) + shift`, with `shift`, `scale` (B, N) broadcast over the tokens of `x` (B, L, N).
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let scale = (scale.unsqueeze(1)? + 1.0)?;
    Ok(x.broadcast_mul(&scale)?
        .broadcast_add(&shift.unsqueeze(1)?)?)
}

/// `gate` (B, N) times `h` (B, L, N).
pub fn gated(h: &Tensor, gate: &Tensor) -> Result<Tensor> {
    Ok(h.broadcast_mul(&gate.unsqueeze(1)?)?)
}

/// `SiLU -> Linear(c_dim, k * n)`, zero-initialised, named `adaLN_modulation.1` as in DiT.
#[derive(Clone, Debug)]
pub struct AdaLnZero {
    pub(crate) linear: Linear,
    chunks: usize,
}

impl AdaLnZero {
    pub fn new(c_dim: usize, n: usize, chunks: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            linear: Linear::zeros(c_dim, chunks * n, vb.pp("adaLN_modulation.1"))?,
            chunks,
        })
    }

    /// `c` (B, C) -> `chunks` tensors of shape (B, n).
    pub fn forward(&self, c: &Tensor) -> Result<Vec<Tensor>> {
        let m = self.linear.forward(&silu(c)?)?;
        Ok(m.chunk(self.chunks, 1)?)
    }
}

/// One Modulated Attention block (the MTDP decoder layer), in one of the four variants.
///
/// Names: `self_attn`, `multihead_attn`, `linear1`/`linear2` (FFN), `norm1..3`, and
/// `adaLN_modulation.1`. Modulated sublayers use LayerNorm without affine parameters (eps 1e-6,
/// as DiT); plain sublayers use DP's affine LayerNorm.
#[derive(Clone, Debug)]
pub struct ModulatedBlock {
    pub(crate) variant: Variant,
    pub(crate) self_attn: Option<MultiheadAttention>,
    pub(crate) cross_attn: Option<MultiheadAttention>,
    pub(crate) ff: FeedForward,
    pub(crate) norm1: LayerNorm,
    pub(crate) norm2: LayerNorm,
    pub(crate) norm3: LayerNorm,
    pub(crate) ada: AdaLnZero,
    p_drop: f64,
}

impl ModulatedBlock {
    /// `n_emb`: token width; `c_dim`: size of the conditioning vector; `mlp_hidden`: FFN width.
    pub fn new(
        variant: Variant,
        n_emb: usize,
        n_head: usize,
        c_dim: usize,
        mlp_hidden: usize,
        p_drop: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let plain_norm = |name: &str| LayerNorm::new(n_emb, vb.pp(name));
        let mod_norm = || LayerNorm::no_affine(n_emb, 1e-6);
        let (has_sa, has_ca) = match variant {
            Variant::MSelfAttention | Variant::MCrossAttention => (true, true),
            Variant::DitSelfAttention => (true, false),
            Variant::DitCrossAttention => (false, true),
        };
        let sa_modulated = matches!(variant, Variant::MSelfAttention | Variant::DitSelfAttention);
        let ca_modulated = matches!(
            variant,
            Variant::MCrossAttention | Variant::DitCrossAttention
        );
        let self_attn = if has_sa {
            let a = if sa_modulated {
                MultiheadAttention::new(n_emb, n_head, p_drop, vb.pp("self_attn"))?
            } else {
                MultiheadAttention::new_zero_out(n_emb, n_head, p_drop, vb.pp("self_attn"))?
            };
            Some(a)
        } else {
            None
        };
        let cross_attn = if has_ca {
            let a = if ca_modulated {
                MultiheadAttention::new(n_emb, n_head, p_drop, vb.pp("multihead_attn"))?
            } else {
                MultiheadAttention::new_zero_out(n_emb, n_head, p_drop, vb.pp("multihead_attn"))?
            };
            Some(a)
        } else {
            None
        };
        let norm1 = if has_sa && !sa_modulated {
            plain_norm("norm1")?
        } else {
            mod_norm()
        };
        let norm2 = if has_ca && !ca_modulated {
            plain_norm("norm2")?
        } else {
            mod_norm()
        };
        Ok(Self {
            variant,
            self_attn,
            cross_attn,
            ff: FeedForward::new(n_emb, mlp_hidden, p_drop, &vb)?,
            norm1,
            norm2,
            norm3: mod_norm(),
            ada: AdaLnZero::new(c_dim, n_emb, 6, vb.clone())?,
            p_drop,
        })
    }

    /// `x` (B, L, N) action tokens, `memory` (B, S, N) condition tokens (ignored by
    /// `dit_self_attention`), `c` (B, C) the modulation vector.
    pub fn forward_t(
        &self,
        x: &Tensor,
        memory: Option<&Tensor>,
        c: &Tensor,
        tgt_mask: Option<&Tensor>,
        memory_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let m = self.ada.forward(c)?;
        let (shift_a, scale_a, gate_a, shift_f, scale_f, gate_f) =
            (&m[0], &m[1], &m[2], &m[3], &m[4], &m[5]);
        let p = self.p_drop;
        let need_memory = || {
            memory.ok_or_else(|| {
                crate::Error::input(format!(
                    "Modulated Attention variant {} needs the encoder output",
                    self.variant.name()
                ))
            })
        };
        let mut x = x.clone();
        match self.variant {
            Variant::MSelfAttention | Variant::DitSelfAttention => {
                let sa = self.self_attn.as_ref().expect("variant has self-attention");
                let h = modulate(&self.norm1.forward_t(&x, train)?, shift_a, scale_a)?;
                let h = sa.self_attn(&h, tgt_mask, train)?;
                x = (x + gated(&dropout(&h, p, train)?, gate_a)?)?;
                if let Some(ca) = &self.cross_attn {
                    let h = ca.cross_attn(
                        &self.norm2.forward_t(&x, train)?,
                        need_memory()?,
                        memory_mask,
                        train,
                    )?;
                    x = (x + dropout(&h, p, train)?)?;
                }
            }
            Variant::MCrossAttention | Variant::DitCrossAttention => {
                if let Some(sa) = &self.self_attn {
                    let h = sa.self_attn(&self.norm1.forward_t(&x, train)?, tgt_mask, train)?;
                    x = (x + dropout(&h, p, train)?)?;
                }
                let ca = self
                    .cross_attn
                    .as_ref()
                    .expect("variant has cross-attention");
                let h = modulate(&self.norm2.forward_t(&x, train)?, shift_a, scale_a)?;
                let h = ca.cross_attn(&h, need_memory()?, memory_mask, train)?;
                x = (x + gated(&dropout(&h, p, train)?, gate_a)?)?;
            }
        }
        let h = modulate(&self.norm3.forward_t(&x, train)?, shift_f, scale_f)?;
        let h = self.ff.forward_t(&h, train)?;
        Ok((x + gated(&dropout(&h, p, train)?, gate_f)?)?)
    }
}
