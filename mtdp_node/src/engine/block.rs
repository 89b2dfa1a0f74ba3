//! The transformer block of the engine: a list of pre-norm sublayers (self-attention,
//! cross-attention, feed-forward) on a residual stream, optionally adaLN-modulated, with its
//! forward and backward. DP-Transformer's layers, MTDP's and DP-DiT's Modulated Attention
//! blocks ([`super::transformer`]) and MUDP's stage blocks ([`super::unet`]) are lists of these.
//!
//! A sublayer computes `x <- x + [gate *] dropout(f(norm(x) [* (1 + scale) + shift]))`; the
//! backward walks the list in reverse.

use super::gemm::Isa;
use super::math;
use super::ops::{self, AttnShape, Dense, MaskRng, Norm, NormTape};
use super::params::Layout;
use crate::nn::modulation::Variant;
use crate::Result;

/// What a block's forward and backward need to know of its network.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BlockCtx<'a> {
    /// Token width.
    pub n: usize,
    pub heads: usize,
    /// Attention / FFN dropout.
    pub p_drop: f64,
    /// The additive causal mask of self-attention, where a sublayer asks for it.
    pub causal: Option<&'a [f32]>,
    /// The additive memory mask of cross-attention, where a sublayer asks for it.
    pub memory_mask: Option<&'a [f32]>,
    /// Whether the forward ran with dropout.
    pub train: bool,
}

impl BlockCtx<'_> {
    /// The attention shape of `b` samples, `l` query and `s` key tokens.
    pub fn attn_shape(&self, b: usize, l: usize, s: usize) -> AttnShape {
        AttnShape {
            b,
            l,
            s,
            heads: self.heads,
            e: self.n,
        }
    }
}

/// The backward's scratch buffers, shared by every block of a network.
#[derive(Clone, Debug, Default)]
pub(crate) struct BlockScratch {
    pub dm: Vec<f32>,
    pub dh: Vec<f32>,
    pub dhin: Vec<f32>,
    pub dy: Vec<f32>,
    pub dq: Vec<f32>,
    pub dkv: Vec<f32>,
    pub dbig: Vec<f32>,
    pub scratch: Vec<f32>,
}

impl Block {
    /// Multiply-adds of the dense layers over `rows` token rows, `mrows` memory rows and `b`
    /// samples (the modulation).
    pub fn macs(&self, b: f64, rows: f64, mrows: f64) -> f64 {
        let dense = |x: &Dense, r: f64| r * (x.inp * x.out) as f64;
        let mut m = self.ada.as_ref().map_or(0.0, |a| dense(a, b));
        for s in &self.subs {
            m += match &s.kind {
                SubKind::SelfAttn {
                    in_proj, out_proj, ..
                } => dense(in_proj, rows) + dense(out_proj, rows),
                SubKind::CrossAttn {
                    q, kv, out_proj, ..
                } => dense(q, rows) + dense(kv, mrows) + dense(out_proj, rows),
                SubKind::Ffn { l1, l2 } => dense(l1, rows) + dense(l2, rows),
            };
        }
        m
    }
}

#[derive(Clone, Debug)]
pub(crate) enum SubKind {
    SelfAttn {
        in_proj: Dense,
        out_proj: Dense,
        causal: bool,
    },
    CrossAttn {
        q: Dense,
        kv: Dense,
        out_proj: Dense,
        masked: bool,
    },
    Ffn {
        l1: Dense,
        l2: Dense,
    },
}

/// One pre-norm sublayer; `modulation` = chunk indices (shift, scale, gate) of the block's
/// adaLN output.
#[derive(Clone, Debug)]
pub(crate) struct Sub {
    pub(crate) kind: SubKind,
    pub(crate) norm: Norm,
    pub(crate) modulation: Option<(usize, usize, usize)>,
}

#[derive(Clone, Debug)]
pub(crate) struct Block {
    pub(crate) subs: Vec<Sub>,
    /// `adaLN_modulation.1`: silu(c) -> 6 n.
    pub(crate) ada: Option<Dense>,
}

#[derive(Clone, Debug, Default)]
pub(crate) struct SubTape {
    norm: NormTape,
    /// The sublayer function's input (after norm and modulation).
    hin: Vec<f32>,
    /// Its output after dropout.
    h: Vec<f32>,
    drop: Vec<f32>,
    /// Attention: the projections (qkv, or q and kv), probabilities, their dropout, the heads.
    qkv: Vec<f32>,
    kv: Vec<f32>,
    p: Vec<f32>,
    pdrop: Vec<f32>,
    y: Vec<f32>,
    /// FFN: GELU's derivative at the pre-activation, the activation (after dropout), the
    /// dropout mask.
    a1: Vec<f32>,
    g: Vec<f32>,
    gdrop: Vec<f32>,
}

#[derive(Clone, Debug, Default)]
pub(crate) struct BlockTape {
    subs: Vec<SubTape>,
    m: Vec<f32>,
}

pub(crate) fn zeroed(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

pub(crate) fn sized(v: &mut Vec<f32>, n: usize) {
    v.resize(n, 0.0);
}

/// The sublayers of DP's pre-norm layers and of a Modulated Attention block.
fn attn_denses(l: &Layout, prefix: &str, n: usize) -> Result<(Dense, Dense)> {
    Ok((
        Dense::named(
            l,
            &format!("{prefix}.in_proj_weight"),
            &format!("{prefix}.in_proj_bias"),
            n,
            3 * n,
        )?,
        Dense::new(l, &format!("{prefix}.out_proj"), n, n)?,
    ))
}

fn self_attn(l: &Layout, prefix: &str, n: usize, causal: bool) -> Result<SubKind> {
    let (in_proj, out_proj) = attn_denses(l, prefix, n)?;
    Ok(SubKind::SelfAttn {
        in_proj,
        out_proj,
        causal,
    })
}

fn cross_attn(l: &Layout, prefix: &str, n: usize, masked: bool) -> Result<SubKind> {
    let (in_proj, out_proj) = attn_denses(l, prefix, n)?;
    Ok(SubKind::CrossAttn {
        q: in_proj.rows(0, n),
        kv: in_proj.rows(n, 2 * n),
        out_proj,
        masked,
    })
}

fn ffn(l: &Layout, prefix: &str, n: usize, hidden: usize) -> Result<SubKind> {
    Ok(SubKind::Ffn {
        l1: Dense::new(l, &format!("{prefix}.linear1"), n, hidden)?,
        l2: Dense::new(l, &format!("{prefix}.linear2"), hidden, n)?,
    })
}

/// `nn.TransformerEncoderLayer` / `nn.TransformerDecoderLayer` (pre-norm, affine norms).
pub(crate) fn plain_layer(
    l: &Layout,
    p: &str,
    n: usize,
    cross: Option<bool>,
    causal: bool,
) -> Result<Block> {
    let mut subs = vec![Sub {
        kind: self_attn(l, &format!("{p}.self_attn"), n, causal)?,
        norm: Norm::affine(l, &format!("{p}.norm1"), n)?,
        modulation: None,
    }];
    let mut ffn_norm = "norm2";
    if let Some(masked) = cross {
        subs.push(Sub {
            kind: cross_attn(l, &format!("{p}.multihead_attn"), n, masked)?,
            norm: Norm::affine(l, &format!("{p}.norm2"), n)?,
            modulation: None,
        });
        ffn_norm = "norm3";
    }
    subs.push(Sub {
        kind: ffn(l, p, n, 4 * n)?,
        norm: Norm::affine(l, &format!("{p}.{ffn_norm}"), n)?,
        modulation: None,
    });
    Ok(Block { subs, ada: None })
}

/// The widths of a Modulated Attention block: tokens `n`, the modulation input `c_dim`
/// (`adaLN_modulation.1`: silu(c) -> 6 n) and the FFN's hidden layer.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ModulatedWidths {
    pub n: usize,
    pub c_dim: usize,
    pub hidden: usize,
}

/// A Modulated Attention block (`nn::modulation::ModulatedBlock`) of `variant`.
pub(crate) fn modulated_block(
    l: &Layout,
    p: &str,
    w: ModulatedWidths,
    variant: Variant,
    causal: bool,
    masked: bool,
) -> Result<Block> {
    let n = w.n;
    let mut subs = vec![];
    let attn_mod = Some((0, 1, 2));
    match variant {
        Variant::MSelfAttention | Variant::DitSelfAttention => {
            subs.push(Sub {
                kind: self_attn(l, &format!("{p}.self_attn"), n, causal)?,
                norm: Norm::plain(n),
                modulation: attn_mod,
            });
            if variant == Variant::MSelfAttention {
                subs.push(Sub {
                    kind: cross_attn(l, &format!("{p}.multihead_attn"), n, masked)?,
                    norm: Norm::affine(l, &format!("{p}.norm2"), n)?,
                    modulation: None,
                });
            }
        }
        Variant::MCrossAttention | Variant::DitCrossAttention => {
            if variant == Variant::MCrossAttention {
                subs.push(Sub {
                    kind: self_attn(l, &format!("{p}.self_attn"), n, causal)?,
                    norm: Norm::affine(l, &format!("{p}.norm1"), n)?,
                    modulation: None,
                });
            }
            subs.push(Sub {
                kind: cross_attn(l, &format!("{p}.multihead_attn"), n, masked)?,
                norm: Norm::plain(n),
                modulation: attn_mod,
            });
        }
    }
    subs.push(Sub {
        kind: ffn(l, p, n, w.hidden)?,
        norm: Norm::plain(n),
        modulation: Some((3, 4, 5)),
    });
    Ok(Block {
        subs,
        ada: Some(Dense::new(
            l,
            &format!("{p}.adaLN_modulation.1"),
            w.c_dim,
            6 * n,
        )?),
    })
}

/// A fresh dropout mask of `n` values in `buf` while training with `p > 0`, else none.
pub(crate) fn drop_mask<'a>(
    rng: Option<&mut MaskRng>,
    buf: &'a mut Vec<f32>,
    n: usize,
    p: f64,
) -> Option<&'a [f32]> {
    let r = rng.filter(|_| p > 0.0)?;
    r.fill(buf, n, p);
    Some(&buf[..])
}

/// One block's forward on the residual stream `x` (b*l, n); `(b, l, s)`: batch, tokens, memory tokens.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward(
    ctx: &BlockCtx,
    isa: Isa,
    p: &[f32],
    blk: &Block,
    bt: &mut BlockTape,
    x: &mut [f32],
    (b, l, s): (usize, usize, usize),
    memory: &[f32],
    silu_c: &[f32],
    mut rng: Option<&mut MaskRng>,
    scratch: &mut Vec<f32>,
) {
    let n = ctx.n;
    let rows = b * l;
    if bt.subs.len() != blk.subs.len() {
        bt.subs = vec![SubTape::default(); blk.subs.len()];
    }
    if let Some(ada) = &blk.ada {
        sized(&mut bt.m, b * 6 * n);
        ada.forward(isa, p, silu_c, b, &mut bt.m);
    }
    for (sub, st) in blk.subs.iter().zip(bt.subs.iter_mut()) {
        sized(&mut st.hin, rows * n);
        sub.norm.forward(p, x, rows, &mut st.hin, &mut st.norm);
        if let Some((sh, sc, _)) = sub.modulation {
            ops::modulate(&mut st.hin, b, l, n, &bt.m, 6, sh, sc);
        }
        sized(&mut st.h, rows * n);
        let pd = ctx.p_drop;
        match &sub.kind {
            SubKind::SelfAttn {
                in_proj,
                out_proj,
                causal,
            } => {
                sized(&mut st.qkv, rows * 3 * n);
                in_proj.forward(isa, p, &st.hin, rows, &mut st.qkv);
                let sh = ctx.attn_shape(b, l, l);
                let drop = drop_mask(rng.as_deref_mut(), &mut st.pdrop, b * ctx.heads * l * l, pd);
                sized(&mut st.y, rows * n);
                let mask = if *causal { ctx.causal } else { None };
                ops::attention(
                    sh,
                    &st.qkv,
                    3 * n,
                    &st.qkv[n..],
                    3 * n,
                    &st.qkv[2 * n..],
                    3 * n,
                    mask,
                    &mut st.p,
                    drop,
                    &mut st.y,
                    scratch,
                );
                out_proj.forward(isa, p, &st.y, rows, &mut st.h);
            }
            SubKind::CrossAttn {
                q,
                kv,
                out_proj,
                masked,
            } => {
                sized(&mut st.qkv, rows * n);
                q.forward(isa, p, &st.hin, rows, &mut st.qkv);
                sized(&mut st.kv, b * s * 2 * n);
                kv.forward(isa, p, memory, b * s, &mut st.kv);
                let sh = ctx.attn_shape(b, l, s);
                let drop = drop_mask(rng.as_deref_mut(), &mut st.pdrop, b * ctx.heads * l * s, pd);
                sized(&mut st.y, rows * n);
                let mask = if *masked { ctx.memory_mask } else { None };
                ops::attention(
                    sh,
                    &st.qkv,
                    n,
                    &st.kv,
                    2 * n,
                    &st.kv[n..],
                    2 * n,
                    mask,
                    &mut st.p,
                    drop,
                    &mut st.y,
                    scratch,
                );
                out_proj.forward(isa, p, &st.y, rows, &mut st.h);
            }
            SubKind::Ffn { l1, l2 } => {
                let hidden = l1.out;
                sized(&mut st.a1, rows * hidden);
                sized(&mut st.g, rows * hidden);
                l1.forward(isa, p, &st.hin, rows, &mut st.a1);
                // a1 becomes gelu'(pre-activation), all the backward needs of it
                math::gelu_keep_grad(&mut st.a1, &mut st.g);
                if let Some(r) = rng.as_deref_mut().filter(|_| pd > 0.0) {
                    r.fill(&mut st.gdrop, rows * hidden, pd);
                    ops::apply_mask(&mut st.g, &st.gdrop);
                }
                l2.forward(isa, p, &st.g, rows, &mut st.h);
            }
        }
        if let Some(r) = rng.as_deref_mut().filter(|_| pd > 0.0) {
            r.fill(&mut st.drop, rows * n, pd);
            ops::apply_mask(&mut st.h, &st.drop);
        }
        let gate = sub.modulation.map(|(_, _, g)| (&bt.m[..], 6, g));
        ops::residual(x, &st.h, b, l, n, gate);
    }
}

/// One block's backward: adds into `dx` the stream's gradient (written by the caller as the
/// block output's), `dmemory`, `dsilu_c` and the parameters' gradients `g`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    ctx: &BlockCtx,
    isa: Isa,
    p: &[f32],
    blk: &Block,
    bt: &BlockTape,
    dx: &mut [f32],
    (b, l, s): (usize, usize, usize),
    memory: &[f32],
    silu_c: &[f32],
    dmemory: &mut [f32],
    dsilu_c: &mut [f32],
    g: &mut [f32],
    sc: &mut BlockScratch,
) {
    let n = ctx.n;
    let rows = b * l;
    if blk.ada.is_some() {
        zeroed(&mut sc.dm, b * 6 * n);
    }
    sized(&mut sc.dh, rows * n);
    sized(&mut sc.dhin, rows * n);
    let train_drop = ctx.train && ctx.p_drop > 0.0;
    for (sub, st) in blk.subs.iter().zip(bt.subs.iter()).rev() {
        // residual: d(h) = dx [* gate]
        match sub.modulation {
            Some((_, _, gi)) => {
                ops::gate_backward(dx, &st.h, b, l, n, &bt.m, &mut sc.dm, 6, gi, &mut sc.dh)
            }
            None => sc.dh.copy_from_slice(dx),
        }
        if train_drop {
            ops::apply_mask(&mut sc.dh, &st.drop);
        }
        match &sub.kind {
            SubKind::SelfAttn {
                in_proj,
                out_proj,
                causal: _,
            } => {
                sized(&mut sc.dy, rows * n);
                out_proj.backward(isa, p, &st.y, &sc.dh, rows, Some(&mut sc.dy), false, g);
                sized(&mut sc.dq, rows * n);
                zeroed(&mut sc.dkv, rows * 2 * n);
                let sh = ctx.attn_shape(b, l, l);
                let drop = train_drop.then_some(&st.pdrop[..]);
                ops::attention_backward(
                    sh,
                    &st.qkv,
                    3 * n,
                    &st.qkv[n..],
                    3 * n,
                    &st.qkv[2 * n..],
                    3 * n,
                    &st.p,
                    drop,
                    &sc.dy,
                    &mut sc.dq,
                    &mut sc.dkv,
                    &mut sc.scratch,
                );
                sized(&mut sc.dbig, rows * 3 * n);
                for r in 0..rows {
                    let o = &mut sc.dbig[r * 3 * n..(r + 1) * 3 * n];
                    o[..n].copy_from_slice(&sc.dq[r * n..(r + 1) * n]);
                    o[n..].copy_from_slice(&sc.dkv[r * 2 * n..(r + 1) * 2 * n]);
                }
                in_proj.backward(
                    isa,
                    p,
                    &st.hin,
                    &sc.dbig,
                    rows,
                    Some(&mut sc.dhin),
                    false,
                    g,
                );
            }
            SubKind::CrossAttn {
                q,
                kv,
                out_proj,
                masked: _,
            } => {
                sized(&mut sc.dy, rows * n);
                out_proj.backward(isa, p, &st.y, &sc.dh, rows, Some(&mut sc.dy), false, g);
                sized(&mut sc.dbig, rows * n);
                zeroed(&mut sc.dkv, b * s * 2 * n);
                let sh = ctx.attn_shape(b, l, s);
                let drop = train_drop.then_some(&st.pdrop[..]);
                ops::attention_backward(
                    sh,
                    &st.qkv,
                    n,
                    &st.kv,
                    2 * n,
                    &st.kv[n..],
                    2 * n,
                    &st.p,
                    drop,
                    &sc.dy,
                    &mut sc.dbig,
                    &mut sc.dkv,
                    &mut sc.scratch,
                );
                q.backward(
                    isa,
                    p,
                    &st.hin,
                    &sc.dbig,
                    rows,
                    Some(&mut sc.dhin),
                    false,
                    g,
                );
                kv.backward(isa, p, memory, &sc.dkv, b * s, Some(dmemory), true, g);
            }
            SubKind::Ffn { l1, l2 } => {
                sized(&mut sc.dbig, rows * l1.out);
                l2.backward(isa, p, &st.g, &sc.dh, rows, Some(&mut sc.dbig), false, g);
                if train_drop {
                    ops::apply_mask(&mut sc.dbig, &st.gdrop);
                }
                math::mul_in_place(&mut sc.dbig, &st.a1);
                l1.backward(
                    isa,
                    p,
                    &st.hin,
                    &sc.dbig,
                    rows,
                    Some(&mut sc.dhin),
                    false,
                    g,
                );
            }
        }
        if let Some((shift, scale, _)) = sub.modulation {
            ops::modulate_backward(
                &mut sc.dhin,
                &st.norm.xhat,
                b,
                l,
                n,
                &bt.m,
                &mut sc.dm,
                6,
                shift,
                scale,
            );
        }
        sub.norm
            .backward(p, &st.norm, &sc.dhin, rows, dx, true, g, &mut sc.scratch);
    }
    if let Some(ada) = &blk.ada {
        let dm = std::mem::take(&mut sc.dm);
        ada.backward(isa, p, silu_c, &dm, b, Some(dsilu_c), true, g);
        sc.dm = dm;
    }
}
