//! Fast-path copies of the layers (dense weights packed into panels, f32 or f16; see
//! [`super::packed`]), built from the candle modules of [`crate::nn`], with forwards over
//! caller-owned buffers.

use candle_core::Tensor;

use super::buffer::WeightBuf;
use super::kernels::{self, OutPtr};
use super::packed;
use super::pool::{split, Pool};
use super::WeightPrecision;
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

/// The weight matrix of a dense layer, packed into panels ([`packed`]), in full or half
/// precision.
pub(crate) enum Weights {
    F32(WeightBuf<f32>),
    /// IEEE half precision; products and sums stay in f32.
    F16(WeightBuf<half::f16>),
}

impl Weights {
    fn panels(&self) -> packed::Panels<'_> {
        match self {
            Self::F32(w) => packed::Panels::F32(w),
            Self::F16(w) => packed::Panels::F16(w),
        }
    }
}

/// A dense layer, `y = x W^T + b`, W given in PyTorch's (out, in) layout.
pub(crate) struct FLinear {
    pub w: Weights,
    pub b: Option<Vec<f32>>,
    pub n_in: usize,
    pub n_out: usize,
}

impl FLinear {
    /// Packs `w` (out, in) in precision `p` and copies `b` (biases stay f32).
    pub fn new(w: &Tensor, b: Option<&Tensor>, p: WeightPrecision) -> Result<Self> {
        let (n_out, n_in) = w.dims2()?;
        let v = values(w)?;
        Ok(Self {
            w: match p {
                WeightPrecision::F32 => Weights::F32(packed::pack(&v, n_out, n_in)),
                WeightPrecision::F16 => Weights::F16(packed::pack(&v, n_out, n_in)),
            },
            b: b.map(values).transpose()?,
            n_in,
            n_out,
        })
    }

    pub fn from(l: &Linear, p: WeightPrecision) -> Result<Self> {
        Self::new(&l.weight, l.bias.as_ref(), p)
    }

    /// `y` (m, n_out) from `x` (m, n_in); output columns split across the pool.
    pub fn forward(&self, pool: &Pool, x: &[f32], m: usize, y: &mut [f32]) {
        self.forward_outputs(pool, x, m, 0..self.n_out, y);
    }

    /// Only the output features `outs` (a range of weight rows): `y` is (m, outs.len()).
    /// Attention uses it to take the query, or the keys and values, from the packed
    /// `in_proj` weight.
    pub fn forward_outputs(
        &self,
        pool: &Pool,
        x: &[f32],
        m: usize,
        outs: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        let (k, n) = (self.n_in, outs.len());
        assert!(outs.end <= self.n_out && x.len() >= m * k && y.len() >= m * n);
        let w = self.w.panels();
        let b = self.b.as_deref();
        let out = OutPtr(y.as_mut_ptr());
        let isa = pool.isa();
        // Parts of whole panel pairs; two per thread, so that a thread that starts late is
        // made up for.
        let unit = 2 * packed::NR;
        let parts = if m * k * n < 32 * 1024 || pool.threads() == 1 {
            1
        } else {
            (2 * pool.threads()).min(n.div_ceil(unit))
        };
        let work = |part: usize| {
            let (a, b_end) = split(n, parts, part, unit);
            if a < b_end {
                // SAFETY: sizes checked above; each part writes only its own columns.
                unsafe {
                    packed::linear(
                        isa,
                        x,
                        m,
                        k,
                        w,
                        b,
                        out,
                        n,
                        outs.start,
                        outs.start + a,
                        outs.start + b_end,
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

/// Shift, scale and gate of one modulated sublayer.
type Modulation<'a> = (&'a [f32], &'a [f32], &'a [f32]);

/// One pre-norm residual sublayer over `x` (rows of width `n`):
/// `x += gate * f(LN(x) * (1 + scale) + shift)`, or `x += f(LN(x))` without modulation.
/// `f` reads `s.norm` and writes `s.out`.
fn sublayer(
    x: &mut [f32],
    n: usize,
    norm: &FLayerNorm,
    modulation: Option<Modulation>,
    s: &mut Scratch,
    f: impl FnOnce(&mut Scratch),
) {
    let len = x.len();
    norm.forward(x, &mut s.norm);
    if let Some((shift, scale, _)) = modulation {
        kernels::modulate(&mut s.norm[..len], n, shift, scale);
    }
    f(s);
    kernels::residual(x, &s.out[..len], n, modulation.map(|m| m.2));
}

/// Keys and values of a constant memory, computed once per chunk.
pub(crate) struct MemoryKv {
    pub kv: Vec<f32>,
    pub rows: usize,
}

/// `nn.MultiheadAttention` (batch 1). `in_proj` packs the query, key and value projections
/// (rows `0..e`, `e..2e`, `2e..3e`), as PyTorch's `in_proj_weight`.
pub(crate) struct FMha {
    in_proj: FLinear,
    out: FLinear,
    n_head: usize,
    e: usize,
}

impl FMha {
    pub fn from(a: &MultiheadAttention, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            in_proj: FLinear::new(&a.w_qkv, Some(&a.b_qkv), p)?,
            out: FLinear::from(&a.out_proj, p)?,
            n_head: a.n_head,
            e: a.embed_dim,
        })
    }

    /// Self-attention of `s.norm` (l rows) into `s.out`.
    pub fn self_attn(&self, pool: &Pool, l: usize, mask: Option<&[f32]>, s: &mut Scratch) {
        let e = self.e;
        self.in_proj.forward(pool, &s.norm, l, &mut s.qkv);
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
        let e = self.e;
        self.in_proj
            .forward_outputs(pool, memory, rows, e..3 * e, kv);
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
        self.in_proj
            .forward_outputs(pool, &s.norm, l, 0..e, &mut s.qkv);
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
    pub fn from(f: &FeedForward, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            l1: FLinear::from(&f.linear1, p)?,
            l2: FLinear::from(&f.linear2, p)?,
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
    pub fn from(l: &EncoderLayer, n: usize, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            sa: FMha::from(&l.self_attn, p)?,
            ff: FFeedForward::from(&l.ff, p)?,
            norm1: FLayerNorm::from(&l.norm1, n)?,
            norm2: FLayerNorm::from(&l.norm2, n)?,
        })
    }

    pub fn forward(&self, pool: &Pool, x: &mut [f32], l: usize, n: usize, s: &mut Scratch) {
        let x = &mut x[..l * n];
        sublayer(x, n, &self.norm1, None, s, |s| {
            self.sa.self_attn(pool, l, None, s)
        });
        sublayer(x, n, &self.norm2, None, s, |s| self.ff.forward(pool, l, s));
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
    pub fn from(l: &DecoderLayer, n: usize, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            sa: FMha::from(&l.self_attn, p)?,
            ca: FMha::from(&l.multihead_attn, p)?,
            ff: FFeedForward::from(&l.ff, p)?,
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
        sublayer(x, n, &self.norm1, None, s, |s| {
            self.sa.self_attn(pool, l, mask, s)
        });
        sublayer(x, n, &self.norm2, None, s, |s| {
            self.ca.cross_attn(pool, l, mem, mem_mask, s)
        });
        sublayer(x, n, &self.norm3, None, s, |s| self.ff.forward(pool, l, s));
    }
}

/// `SiLU -> Linear` producing the shift / scale / gate vectors of a modulated block.
pub(crate) struct FAdaLn {
    lin: FLinear,
}

impl FAdaLn {
    pub fn from(a: &AdaLnZero, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            lin: FLinear::from(&a.linear, p)?,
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
    variant: crate::nn::modulation::Variant,
    sa: Option<FMha>,
    ca: Option<FMha>,
    ff: FFeedForward,
    norm1: FLayerNorm,
    norm2: FLayerNorm,
    norm3: FLayerNorm,
    pub ada: FAdaLn,
}

impl FModBlock {
    pub fn from(b: &ModulatedBlock, n: usize, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            variant: b.variant,
            sa: b.self_attn.as_ref().map(|a| FMha::from(a, p)).transpose()?,
            ca: b
                .cross_attn
                .as_ref()
                .map(|a| FMha::from(a, p))
                .transpose()?,
            ff: FFeedForward::from(&b.ff, p)?,
            norm1: FLayerNorm::from(&b.norm1, n)?,
            norm2: FLayerNorm::from(&b.norm2, n)?,
            norm3: FLayerNorm::from(&b.norm3, n)?,
            ada: FAdaLn::from(&b.ada, p)?,
        })
    }

    pub fn cross(&self) -> Option<&FMha> {
        self.ca.as_ref()
    }

    /// Width of the feed-forward hidden layer.
    pub fn hidden(&self) -> usize {
        self.ff.l1.n_out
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
        use crate::nn::modulation::Variant;
        let v = |i: usize| &m[i * n..(i + 1) * n];
        let attn_mod = Some((v(0), v(1), v(2)));
        // which attention sublayer the first three vectors modulate; the other one is plain
        let (sa_mod, ca_mod) = match self.variant {
            Variant::MSelfAttention | Variant::DitSelfAttention => (attn_mod, None),
            Variant::MCrossAttention | Variant::DitCrossAttention => (None, attn_mod),
        };
        let x = &mut x[..l * n];
        if let Some(sa) = &self.sa {
            sublayer(x, n, &self.norm1, sa_mod, s, |s| {
                sa.self_attn(pool, l, mask, s)
            });
        }
        if let Some(ca) = &self.ca {
            let mem = mem.ok_or_else(|| {
                crate::Error::input(format!(
                    "Modulated Attention variant {} needs the encoder output",
                    self.variant.name()
                ))
            })?;
            sublayer(x, n, &self.norm2, ca_mod, s, |s| {
                ca.cross_attn(pool, l, mem, mem_mask, s)
            });
        }
        let ff_mod = Some((v(3), v(4), v(5)));
        sublayer(x, n, &self.norm3, ff_mod, s, |s| {
            self.ff.forward(pool, l, s)
        });
        Ok(())
    }
}
