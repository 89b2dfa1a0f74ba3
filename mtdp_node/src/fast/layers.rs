//! Fast-path copies of the transformer layers (weights as plain `f32` vectors), built from
//! the candle modules of [`crate::nn`], with forwards over caller-owned buffers.

use candle_core::Tensor;

use super::kernels::{self, OutPtr};
use super::pool::{split, Pool};
use crate::nn::attention::MultiheadAttention;
use crate::nn::modulation::{AdaLnZero, ModulatedBlock};
use crate::nn::transformer::{DecoderLayer, EncoderLayer, FeedForward};
use crate::nn::{LayerNorm, Linear};
use crate::Result;

pub(crate) fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?)
}

/// A dense layer, `y = x W^T + b`, W in PyTorch's (out, in) layout.
pub(crate) struct FLinear {
    pub w: Vec<f32>,
    pub b: Option<Vec<f32>>,
    pub n_in: usize,
    pub n_out: usize,
}

impl FLinear {
    pub fn from(l: &Linear) -> Result<Self> {
        let (n_out, n_in) = l.weight.dims2()?;
        Ok(Self {
            w: values(&l.weight)?,
            b: l.bias.as_ref().map(values).transpose()?,
            n_in,
            n_out,
        })
    }

    pub fn from_parts(w: &Tensor, b: &Tensor) -> Result<Self> {
        let (n_out, n_in) = w.dims2()?;
        Ok(Self {
            w: values(w)?,
            b: Some(values(b)?),
            n_in,
            n_out,
        })
    }

    /// `y` (m, n_out) from `x` (m, n_in); output columns split across the pool.
    pub fn forward(&self, pool: &Pool, x: &[f32], m: usize, y: &mut [f32]) {
        self.forward_strided(pool, x, m, y, self.n_out, 0);
    }

    /// Writes the output into columns `off..off + n_out` of `y`, whose rows have `ldy` values.
    pub fn forward_strided(
        &self,
        pool: &Pool,
        x: &[f32],
        m: usize,
        y: &mut [f32],
        ldy: usize,
        off: usize,
    ) {
        assert!(x.len() >= m * self.n_in && ldy >= off + self.n_out && y.len() >= m * ldy);
        assert!(m == 0 || y.len() >= (m - 1) * ldy + off + self.n_out);
        // SAFETY: y.add(off) stays inside y (checked above).
        let out = OutPtr(unsafe { y.as_mut_ptr().add(off) });
        // Two parts per thread, so that a thread that starts late is made up for.
        let parts = if m * self.n_in * self.n_out < 32 * 1024 || pool.threads() == 1 {
            1
        } else {
            (2 * pool.threads()).min(self.n_out.div_ceil(8))
        };
        let work = |part: usize| {
            let (a, b) = split(self.n_out, parts, part, 8);
            if a < b {
                // SAFETY: sizes checked above; each part writes only its own columns a..b.
                unsafe {
                    kernels::linear_cols(
                        x,
                        m,
                        self.n_in,
                        &self.w,
                        self.b.as_deref(),
                        out,
                        ldy,
                        a,
                        b,
                    )
                };
            }
        };
        pool.run(parts, &work);
    }
}

/// A LayerNorm (affine or not).
pub(crate) struct FLayerNorm {
    w: Option<Vec<f32>>,
    b: Option<Vec<f32>>,
    eps: f32,
    n: usize,
}

impl FLayerNorm {
    pub fn from(l: &LayerNorm, n: usize) -> Result<Self> {
        Ok(Self {
            w: l.weight.as_ref().map(values).transpose()?,
            b: l.bias.as_ref().map(values).transpose()?,
            eps: l.eps as f32,
            n,
        })
    }

    pub fn forward(&self, x: &[f32], y: &mut [f32]) {
        kernels::layer_norm(x, self.n, self.w.as_deref(), self.b.as_deref(), self.eps, y);
    }
}

/// Scratch buffers of one sequence's attention and feed-forward, sized for `rows` tokens.
pub(crate) struct Scratch {
    pub norm: Vec<f32>,
    pub qkv: Vec<f32>,
    pub att: Vec<f32>,
    pub out: Vec<f32>,
    pub hidden: Vec<f32>,
    pub scores: Vec<f32>,
}

impl Scratch {
    pub fn new(rows: usize, n: usize, hidden: usize, max_keys: usize) -> Self {
        Self {
            norm: vec![0.0; rows * n],
            qkv: vec![0.0; rows * 3 * n],
            att: vec![0.0; rows * n],
            out: vec![0.0; rows * n],
            hidden: vec![0.0; rows * hidden],
            scores: vec![0.0; max_keys.max(1)],
        }
    }
}

/// Keys and values of a constant memory, computed once per chunk.
pub(crate) struct MemoryKv {
    pub kv: Vec<f32>,
    pub rows: usize,
}

/// `nn.MultiheadAttention` (batch 1).
pub(crate) struct FMha {
    qkv: FLinear,
    q: FLinear,
    kv: FLinear,
    out: FLinear,
    n_head: usize,
    e: usize,
}

impl FMha {
    pub fn from(a: &MultiheadAttention) -> Result<Self> {
        let e = a.embed_dim;
        Ok(Self {
            qkv: FLinear::from_parts(&a.w_qkv, &a.b_qkv)?,
            q: FLinear::from_parts(&a.w_q, &a.b_q)?,
            kv: FLinear::from_parts(&a.w_kv, &a.b_kv)?,
            out: FLinear::from(&a.out_proj)?,
            n_head: a.n_head,
            e,
        })
    }

    /// Self-attention of `s.norm` (l rows) into `s.out`.
    pub fn self_attn(&self, pool: &Pool, l: usize, mask: Option<&[f32]>, s: &mut Scratch) {
        let e = self.e;
        self.qkv.forward(pool, &s.norm, l, &mut s.qkv);
        let qkv = &s.qkv[..l * 3 * e];
        kernels::attention(
            qkv,
            3 * e,
            &qkv[e..],
            3 * e,
            &qkv[2 * e..],
            3 * e,
            l,
            l,
            self.n_head,
            e / self.n_head,
            mask,
            &mut s.scores,
            &mut s.att,
        );
        self.out.forward(pool, &s.att, l, &mut s.out);
    }

    /// Keys and values of `memory` (rows of width e).
    pub fn memory_kv(&self, pool: &Pool, memory: &[f32], rows: usize) -> MemoryKv {
        let mut kv = vec![0.0; rows * 2 * self.e];
        self.fill_kv(pool, memory, rows, &mut kv);
        MemoryKv { kv, rows }
    }

    /// Keys and values of the first `rows` memory rows into the first rows of `kv`.
    pub fn fill_kv(&self, pool: &Pool, memory: &[f32], rows: usize, kv: &mut [f32]) {
        self.kv.forward(pool, memory, rows, kv);
    }

    /// Cross-attention of `s.norm` (l rows) to memory keys/values into `s.out`.
    pub fn cross_attn(
        &self,
        pool: &Pool,
        l: usize,
        mem: &MemoryKv,
        mask: Option<&[f32]>,
        s: &mut Scratch,
    ) {
        let e = self.e;
        self.q.forward(pool, &s.norm, l, &mut s.qkv);
        kernels::attention(
            &s.qkv,
            e,
            &mem.kv,
            2 * e,
            &mem.kv[e..],
            2 * e,
            l,
            mem.rows,
            self.n_head,
            e / self.n_head,
            mask,
            &mut s.scores,
            &mut s.att,
        );
        self.out.forward(pool, &s.att, l, &mut s.out);
    }
}

/// `linear1 -> GELU -> linear2` of `s.norm` into `s.out`.
pub(crate) struct FFeedForward {
    l1: FLinear,
    l2: FLinear,
}

impl FFeedForward {
    pub fn from(f: &FeedForward) -> Result<Self> {
        Ok(Self {
            l1: FLinear::from(&f.linear1)?,
            l2: FLinear::from(&f.linear2)?,
        })
    }

    pub fn forward(&self, pool: &Pool, l: usize, s: &mut Scratch) {
        let h = &mut s.hidden[..l * self.l1.n_out];
        self.l1.forward(pool, &s.norm, l, h);
        kernels::gelu_erf(h);
        self.l2.forward(pool, h, l, &mut s.out);
    }
}

/// A pre-norm `nn.TransformerEncoderLayer` (the condition encoder of `n_cond_layers > 0`).
pub(crate) struct FEncoderLayer {
    sa: FMha,
    ff: FFeedForward,
    norm1: FLayerNorm,
    norm2: FLayerNorm,
}

impl FEncoderLayer {
    pub fn from(l: &EncoderLayer, n: usize) -> Result<Self> {
        Ok(Self {
            sa: FMha::from(&l.self_attn)?,
            ff: FFeedForward::from(&l.ff)?,
            norm1: FLayerNorm::from(&l.norm1, n)?,
            norm2: FLayerNorm::from(&l.norm2, n)?,
        })
    }

    pub fn forward(&self, pool: &Pool, x: &mut [f32], l: usize, n: usize, s: &mut Scratch) {
        let x = &mut x[..l * n];
        self.norm1.forward(x, &mut s.norm);
        self.sa.self_attn(pool, l, None, s);
        kernels::residual(x, &s.out[..l * n], n, None);
        self.norm2.forward(x, &mut s.norm);
        self.ff.forward(pool, l, s);
        kernels::residual(x, &s.out[..l * n], n, None);
    }
}

/// A pre-norm `nn.TransformerDecoderLayer` (DP-Transformer).
pub(crate) struct FDecoderLayer {
    sa: FMha,
    ca: FMha,
    ff: FFeedForward,
    norm1: FLayerNorm,
    norm2: FLayerNorm,
    norm3: FLayerNorm,
}

impl FDecoderLayer {
    pub fn from(l: &DecoderLayer, n: usize) -> Result<Self> {
        Ok(Self {
            sa: FMha::from(&l.self_attn)?,
            ca: FMha::from(&l.multihead_attn)?,
            ff: FFeedForward::from(&l.ff)?,
            norm1: FLayerNorm::from(&l.norm1, n)?,
            norm2: FLayerNorm::from(&l.norm2, n)?,
            norm3: FLayerNorm::from(&l.norm3, n)?,
        })
    }

    pub fn cross(&self) -> &FMha {
        &self.ca
    }

    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        pool: &Pool,
        x: &mut [f32],
        l: usize,
        n: usize,
        mem: &MemoryKv,
        mask: Option<&[f32]>,
        mem_mask: Option<&[f32]>,
        s: &mut Scratch,
    ) {
        let x = &mut x[..l * n];
        self.norm1.forward(x, &mut s.norm);
        self.sa.self_attn(pool, l, mask, s);
        kernels::residual(x, &s.out[..l * n], n, None);
        self.norm2.forward(x, &mut s.norm);
        self.ca.cross_attn(pool, l, mem, mem_mask, s);
        kernels::residual(x, &s.out[..l * n], n, None);
        self.norm3.forward(x, &mut s.norm);
        self.ff.forward(pool, l, s);
        kernels::residual(x, &s.out[..l * n], n, None);
    }
}

/// `SiLU -> Linear` producing the shift / scale / gate vectors of a modulated block.
pub(crate) struct FAdaLn {
    lin: FLinear,
}

impl FAdaLn {
    pub fn from(a: &AdaLnZero) -> Result<Self> {
        Ok(Self {
            lin: FLinear::from(&a.linear)?,
        })
    }

    pub fn width(&self) -> usize {
        self.lin.n_out
    }

    /// `silu_c` is SiLU(c), computed once per step and shared by every block.
    pub fn forward(&self, pool: &Pool, silu_c: &[f32], out: &mut [f32]) {
        self.lin.forward(pool, silu_c, 1, out);
    }
}

/// One Modulated Attention block (MTDP decoder layer / DiT block).
pub(crate) struct FModBlock {
    variant: crate::model::mtdp::Variant,
    sa: Option<FMha>,
    ca: Option<FMha>,
    ff: FFeedForward,
    norm1: FLayerNorm,
    norm2: FLayerNorm,
    norm3: FLayerNorm,
    pub ada: FAdaLn,
}

impl FModBlock {
    pub fn from(b: &ModulatedBlock, n: usize) -> Result<Self> {
        Ok(Self {
            variant: b.variant,
            sa: b.self_attn.as_ref().map(FMha::from).transpose()?,
            ca: b.cross_attn.as_ref().map(FMha::from).transpose()?,
            ff: FFeedForward::from(&b.ff)?,
            norm1: FLayerNorm::from(&b.norm1, n)?,
            norm2: FLayerNorm::from(&b.norm2, n)?,
            norm3: FLayerNorm::from(&b.norm3, n)?,
            ada: FAdaLn::from(&b.ada)?,
        })
    }

    pub fn cross(&self) -> Option<&FMha> {
        self.ca.as_ref()
    }

    /// `m` holds this block's six modulation vectors (shift_a, scale_a, gate_a, shift_f,
    /// scale_f, gate_f), each of width n. `mem` is required by the variants with cross-attention.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        pool: &Pool,
        x: &mut [f32],
        l: usize,
        n: usize,
        m: &[f32],
        mem: Option<&MemoryKv>,
        mask: Option<&[f32]>,
        mem_mask: Option<&[f32]>,
        s: &mut Scratch,
    ) -> Result<()> {
        use crate::model::mtdp::Variant;
        let v = |i: usize| &m[i * n..(i + 1) * n];
        let x = &mut x[..l * n];
        let need_mem = || {
            mem.ok_or_else(|| {
                crate::Error::input(format!(
                    "Modulated Attention variant {} needs the encoder output",
                    self.variant.name()
                ))
            })
        };
        match self.variant {
            Variant::MSelfAttention | Variant::DitSelfAttention => {
                if let Some(sa) = &self.sa {
                    self.norm1.forward(x, &mut s.norm);
                    kernels::modulate(&mut s.norm[..l * n], n, v(0), v(1));
                    sa.self_attn(pool, l, mask, s);
                    kernels::residual(x, &s.out[..l * n], n, Some(v(2)));
                }
                if let Some(ca) = &self.ca {
                    self.norm2.forward(x, &mut s.norm);
                    ca.cross_attn(pool, l, need_mem()?, mem_mask, s);
                    kernels::residual(x, &s.out[..l * n], n, None);
                }
            }
            Variant::MCrossAttention | Variant::DitCrossAttention => {
                if let Some(sa) = &self.sa {
                    self.norm1.forward(x, &mut s.norm);
                    sa.self_attn(pool, l, mask, s);
                    kernels::residual(x, &s.out[..l * n], n, None);
                }
                if let Some(ca) = &self.ca {
                    self.norm2.forward(x, &mut s.norm);
                    kernels::modulate(&mut s.norm[..l * n], n, v(0), v(1));
                    ca.cross_attn(pool, l, need_mem()?, mem_mask, s);
                    kernels::residual(x, &s.out[..l * n], n, Some(v(2)));
                }
            }
        }
        self.norm3.forward(x, &mut s.norm);
        kernels::modulate(&mut s.norm[..l * n], n, v(3), v(4));
        self.ff.forward(pool, l, s);
        kernels::residual(x, &s.out[..l * n], n, Some(v(5)));
        Ok(())
    }
}
