//! The transformer families on the engine: DP-Transformer (MLP or self-attention condition
//! encoder, causal masks), MTDP (the four Modulated Attention variants) and DP-DiT, forward
//! and backward layer by layer.
//!
//! Every block is a list of pre-norm sublayers (self-attention, cross-attention, feed-forward)
//! on the residual stream `x <- x + [gate *] dropout(f(norm(x) [* (1 + scale) + shift]))`; the
//! families differ only in which sublayers a block has and which are modulated (the blocks of
//! `nn::modulation` and `nn::transformer`, same weight names). The backward walks the same
//! list in reverse.

use std::ops::Range;

use super::gemm::Isa;
use super::math;
use super::ops::{self, AttnShape, Dense, MaskRng, Norm, NormTape};
use super::params::Layout;
use crate::model::mtdp::Variant;
use crate::model::ModelConfig;
use crate::{Error, Result};

/// Which family a [`TransformerNet`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    DpTransformer,
    Mtdp,
    DpDit,
}

#[derive(Clone, Debug)]
enum SubKind {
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
struct Sub {
    kind: SubKind,
    norm: Norm,
    modulation: Option<(usize, usize, usize)>,
}

#[derive(Clone, Debug)]
struct Block {
    subs: Vec<Sub>,
    /// `adaLN_modulation.1`: silu(c) -> 6 n.
    ada: Option<Dense>,
}

#[derive(Clone, Debug)]
enum CondEncoder {
    Mlp(Dense, Dense),
    Layers(Vec<Block>),
}

/// The condition path of DP-Transformer / MTDP: `[time, obs tokens] + cond_pos_emb -> encoder`.
#[derive(Clone, Debug)]
struct CondPath {
    obs_emb: Option<Dense>,
    pos_emb: Range<usize>,
    encoder: CondEncoder,
}

#[derive(Clone, Debug)]
enum Condition {
    /// DP-Transformer: the memory only.
    Memory(CondPath),
    /// MTDP: the memory and `c = cond_proj(flatten(memory))`.
    MemoryAndProj(CondPath, Dense),
    /// DP-DiT: `c = t_mlp2(silu(t_mlp0(temb))) + cond_emb(flatten(obs))`.
    Dit {
        t0: Dense,
        t2: Dense,
        cond_emb: Option<Dense>,
    },
}

#[derive(Clone, Debug)]
enum Final {
    /// `ln_f` then `head`.
    Norm(Norm, Dense),
    /// DiT's final layer: modulated plain LN (shift 0, scale 1 of `ada`), then `head`.
    Modulated(Dense, Dense),
}

/// Sizes of a transformer network.
#[derive(Clone, Copy, Debug)]
pub struct Dims {
    pub n: usize,
    pub heads: usize,
    /// Action tokens.
    pub l: usize,
    /// Condition tokens (memory length; 0 for DP-DiT).
    pub s: usize,
    pub input_dim: usize,
    pub output_dim: usize,
    pub cond_dim: usize,
    pub n_obs_steps: usize,
}

/// A transformer-family network over a flat parameter buffer.
#[derive(Clone, Debug)]
pub struct TransformerNet {
    kind: Kind,
    pub dims: Dims,
    input_emb: Dense,
    pos_emb: Range<usize>,
    cond: Condition,
    blocks: Vec<Block>,
    fin: Final,
    causal: Option<Vec<f32>>,
    memory_mask: Option<Vec<f32>>,
    p_drop_emb: f64,
    p_drop: f64,
}

/// One batch of network inputs: `sample` (b, l, input_dim), timesteps `t` (b), `cond`
/// (b, To, cond_dim).
#[derive(Clone, Copy, Debug)]
pub struct Input<'a> {
    pub b: usize,
    pub sample: &'a [f32],
    pub t: &'a [f32],
    pub cond: Option<&'a [f32]>,
}

#[derive(Clone, Debug, Default)]
struct SubTape {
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
struct BlockTape {
    subs: Vec<SubTape>,
    m: Vec<f32>,
}

/// Everything a forward keeps for its backward, and the backward's scratch; reused across
/// steps (buffers keep their capacity).
#[derive(Clone, Debug, Default)]
pub struct Tape {
    b: usize,
    train: bool,
    // condition path
    tokens: Vec<f32>,
    tok_drop: Vec<f32>,
    enc_a: Vec<f32>,
    enc_g: Vec<f32>,
    enc_blocks: Vec<BlockTape>,
    memory: Vec<f32>,
    temb: Vec<f32>,
    dit_h0: Vec<f32>,
    dit_h1: Vec<f32>,
    c: Vec<f32>,
    silu_c: Vec<f32>,
    // decoder
    x0_drop: Vec<f32>,
    x: Vec<f32>,
    blocks: Vec<BlockTape>,
    fin_norm: NormTape,
    fin_h: Vec<f32>,
    fin_m: Vec<f32>,
    pub pred: Vec<f32>,
    // backward scratch
    dx: Vec<f32>,
    dh: Vec<f32>,
    dhin: Vec<f32>,
    dbig: Vec<f32>,
    dy: Vec<f32>,
    dq: Vec<f32>,
    dkv: Vec<f32>,
    dmemory: Vec<f32>,
    dm: Vec<f32>,
    dsilu_c: Vec<f32>,
    dc: Vec<f32>,
    dtok: Vec<f32>,
    scratch: Vec<f32>,
    /// The gradient of the condition input (b, To, cond_dim), when asked for.
    pub dcond: Vec<f32>,
}

fn zeroed(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

fn sized(v: &mut Vec<f32>, n: usize) {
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

fn ffn(l: &Layout, prefix: &str, n: usize) -> Result<SubKind> {
    Ok(SubKind::Ffn {
        l1: Dense::new(l, &format!("{prefix}.linear1"), n, 4 * n)?,
        l2: Dense::new(l, &format!("{prefix}.linear2"), 4 * n, n)?,
    })
}

/// `nn.TransformerEncoderLayer` / `nn.TransformerDecoderLayer` (pre-norm, affine norms).
fn plain_layer(l: &Layout, p: &str, n: usize, cross: Option<bool>, causal: bool) -> Result<Block> {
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
        kind: ffn(l, p, n)?,
        norm: Norm::affine(l, &format!("{p}.{ffn_norm}"), n)?,
        modulation: None,
    });
    Ok(Block { subs, ada: None })
}

/// A Modulated Attention block (`nn::modulation::ModulatedBlock`) of `variant`.
fn modulated_block(
    l: &Layout,
    p: &str,
    n: usize,
    variant: Variant,
    causal: bool,
    masked: bool,
) -> Result<Block> {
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
        kind: ffn(l, p, n)?,
        norm: Norm::plain(n),
        modulation: Some((3, 4, 5)),
    });
    Ok(Block {
        subs,
        ada: Some(Dense::new(l, &format!("{p}.adaLN_modulation.1"), n, 6 * n)?),
    })
}

fn cond_path(
    l: &Layout,
    n: usize,
    cond_dim: usize,
    s: usize,
    n_cond_layers: usize,
) -> Result<CondPath> {
    let _ = s;
    Ok(CondPath {
        obs_emb: if cond_dim > 0 {
            Some(Dense::new(l, "model.cond_obs_emb", cond_dim, n)?)
        } else {
            None
        },
        pos_emb: l.range("model.cond_pos_emb", &[1, s, n])?,
        encoder: if n_cond_layers > 0 {
            CondEncoder::Layers(
                (0..n_cond_layers)
                    .map(|i| plain_layer(l, &format!("model.encoder.layers.{i}"), n, None, false))
                    .collect::<Result<_>>()?,
            )
        } else {
            CondEncoder::Mlp(
                Dense::new(l, "model.encoder.0", n, 4 * n)?,
                Dense::new(l, "model.encoder.2", 4 * n, n)?,
            )
        },
    })
}

/// A fresh dropout mask of `n` values in `buf` while training with `p > 0`, else none.
fn drop_mask<'a>(
    rng: Option<&mut MaskRng>,
    buf: &'a mut Vec<f32>,
    n: usize,
    p: f64,
) -> Option<&'a [f32]> {
    let r = rng.filter(|_| p > 0.0)?;
    r.fill(buf, n, p);
    Some(&buf[..])
}

impl TransformerNet {
    /// The attention shape of `b` samples, `l` query and `s` key tokens of this network.
    fn attn_shape(&self, b: usize, l: usize, s: usize) -> AttnShape {
        AttnShape {
            b,
            l,
            s,
            heads: self.dims.heads,
            e: self.dims.n,
        }
    }

    /// The network of `cfg` over the parameters of `layout` (names `model.*`), or `None` for a
    /// family that is not a transformer.
    pub fn new(cfg: &ModelConfig, layout: &Layout) -> Result<Option<Self>> {
        let l = layout;
        let net = match cfg {
            ModelConfig::DpTransformer(c) => {
                if !c.time_as_cond {
                    return Err(Error::config(
                        "engine: fast does not train the encoder-only DP-Transformer \
                         (time_as_cond: false); use engine: reference",
                    ));
                }
                let n = c.n_emb;
                let s = 1 + if c.cond_dim > 0 { c.n_obs_steps } else { 0 };
                let masked = c.causal_attn && c.cond_dim > 0;
                Self {
                    kind: Kind::DpTransformer,
                    dims: Dims {
                        n,
                        heads: c.n_head,
                        l: c.horizon,
                        s,
                        input_dim: c.input_dim,
                        output_dim: c.output_dim,
                        cond_dim: c.cond_dim,
                        n_obs_steps: c.n_obs_steps,
                    },
                    input_emb: Dense::new(l, "model.input_emb", c.input_dim, n)?,
                    pos_emb: l.range("model.pos_emb", &[1, c.horizon, n])?,
                    cond: Condition::Memory(cond_path(l, n, c.cond_dim, s, c.n_cond_layers)?),
                    blocks: (0..c.n_layer)
                        .map(|i| {
                            plain_layer(
                                l,
                                &format!("model.decoder.layers.{i}"),
                                n,
                                Some(masked),
                                c.causal_attn,
                            )
                        })
                        .collect::<Result<_>>()?,
                    fin: Final::Norm(
                        Norm::affine(l, "model.ln_f", n)?,
                        Dense::new(l, "model.head", n, c.output_dim)?,
                    ),
                    causal: c.causal_attn.then(|| ops::causal_mask(c.horizon)),
                    memory_mask: masked.then(|| ops::memory_mask(c.horizon, s)),
                    p_drop_emb: c.p_drop_emb,
                    p_drop: c.p_drop_attn,
                }
            }
            ModelConfig::Mtdp(c) => {
                let n = c.n_emb;
                let s = 1 + if c.cond_dim > 0 { c.n_obs_steps } else { 0 };
                let masked = c.causal_attn && c.cond_dim > 0;
                Self {
                    kind: Kind::Mtdp,
                    dims: Dims {
                        n,
                        heads: c.n_head,
                        l: c.horizon,
                        s,
                        input_dim: c.input_dim,
                        output_dim: c.output_dim,
                        cond_dim: c.cond_dim,
                        n_obs_steps: c.n_obs_steps,
                    },
                    input_emb: Dense::new(l, "model.input_emb", c.input_dim, n)?,
                    pos_emb: l.range("model.pos_emb", &[1, c.horizon, n])?,
                    cond: Condition::MemoryAndProj(
                        cond_path(l, n, c.cond_dim, s, c.n_cond_layers)?,
                        Dense::new(l, "model.cond_proj", s * n, n)?,
                    ),
                    blocks: (0..c.n_layer)
                        .map(|i| {
                            modulated_block(
                                l,
                                &format!("model.decoder.layers.{i}"),
                                n,
                                c.variant,
                                c.causal_attn,
                                masked,
                            )
                        })
                        .collect::<Result<_>>()?,
                    fin: Final::Modulated(
                        Dense::new(l, "model.final_layer.adaLN_modulation.1", n, 2 * n)?,
                        Dense::new(l, "model.head", n, c.output_dim)?,
                    ),
                    causal: c.causal_attn.then(|| ops::causal_mask(c.horizon)),
                    memory_mask: masked.then(|| ops::memory_mask(c.horizon, s)),
                    p_drop_emb: c.p_drop_emb,
                    p_drop: c.p_drop_attn,
                }
            }
            ModelConfig::DpDit(c) => {
                let n = c.n_emb;
                Self {
                    kind: Kind::DpDit,
                    dims: Dims {
                        n,
                        heads: c.n_head,
                        l: c.horizon,
                        s: 0,
                        input_dim: c.input_dim,
                        output_dim: c.output_dim,
                        cond_dim: c.cond_dim,
                        n_obs_steps: c.n_obs_steps,
                    },
                    input_emb: Dense::new(l, "model.input_emb", c.input_dim, n)?,
                    pos_emb: l.range("model.pos_emb", &[1, c.horizon, n])?,
                    cond: Condition::Dit {
                        t0: Dense::new(l, "model.t_embedder.mlp.0", n, n)?,
                        t2: Dense::new(l, "model.t_embedder.mlp.2", n, n)?,
                        cond_emb: if c.cond_dim > 0 {
                            Some(Dense::new(
                                l,
                                "model.cond_emb",
                                c.n_obs_steps * c.cond_dim,
                                n,
                            )?)
                        } else {
                            None
                        },
                    },
                    blocks: (0..c.n_layer)
                        .map(|i| {
                            modulated_block(
                                l,
                                &format!("model.blocks.{i}"),
                                n,
                                Variant::DitSelfAttention,
                                false,
                                false,
                            )
                        })
                        .collect::<Result<_>>()?,
                    fin: Final::Modulated(
                        Dense::new(l, "model.final_layer.adaLN_modulation.1", n, 2 * n)?,
                        Dense::new(l, "model.head", n, c.output_dim)?,
                    ),
                    causal: None,
                    memory_mask: None,
                    p_drop_emb: c.p_drop_emb,
                    p_drop: c.p_drop_attn,
                }
            }
            ModelConfig::DpUnet(_) | ModelConfig::Mudp(_) => return Ok(None),
        };
        if net.dims.heads == 0 || !net.dims.n.is_multiple_of(net.dims.heads) {
            return Err(Error::config(format!(
                "n_emb {} is not divisible by n_head {}",
                net.dims.n, net.dims.heads
            )));
        }
        Ok(Some(net))
    }

    /// Multiply-adds of the dense layers of one forward at batch `b` (x 2 for FLOPs; the
    /// backward costs twice the forward).
    pub fn forward_macs(&self, b: usize) -> f64 {
        let d = self.dims;
        let (rows, mem) = ((b * d.l) as f64, (b * d.s) as f64);
        let dense = |x: &Dense, r: f64| r * (x.inp * x.out) as f64;
        let mut m = dense(&self.input_emb, rows);
        let block_macs = |blk: &Block, r: f64, mrows: f64| {
            let mut m = blk.ada.as_ref().map_or(0.0, |a| dense(a, b as f64));
            for s in &blk.subs {
                m += match &s.kind {
                    SubKind::SelfAttn {
                        in_proj, out_proj, ..
                    } => dense(in_proj, r) + dense(out_proj, r),
                    SubKind::CrossAttn {
                        q, kv, out_proj, ..
                    } => dense(q, r) + dense(kv, mrows) + dense(out_proj, r),
                    SubKind::Ffn { l1, l2 } => dense(l1, r) + dense(l2, r),
                };
            }
            m
        };
        match &self.cond {
            Condition::Memory(cp) | Condition::MemoryAndProj(cp, _) => {
                if let Some(e) = &cp.obs_emb {
                    m += dense(e, (b * d.n_obs_steps) as f64);
                }
                match &cp.encoder {
                    CondEncoder::Mlp(a, c) => m += dense(a, mem) + dense(c, mem),
                    CondEncoder::Layers(bl) => {
                        m += bl.iter().map(|x| block_macs(x, mem, mem)).sum::<f64>()
                    }
                }
                if let Condition::MemoryAndProj(_, p) = &self.cond {
                    m += dense(p, b as f64);
                }
            }
            Condition::Dit { t0, t2, cond_emb } => {
                m += dense(t0, b as f64) + dense(t2, b as f64);
                if let Some(e) = cond_emb {
                    m += dense(e, b as f64);
                }
            }
        }
        m += self
            .blocks
            .iter()
            .map(|x| block_macs(x, rows, mem))
            .sum::<f64>();
        m += match &self.fin {
            Final::Norm(_, h) => dense(h, rows),
            Final::Modulated(a, h) => dense(a, b as f64) + dense(h, rows),
        };
        m
    }

    /// Forward of a batch; the prediction (b, l, output_dim) is left in `tape.pred`. With
    /// `rng` (training) dropout is active.
    pub fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        inp: &Input,
        tape: &mut Tape,
        mut rng: Option<&mut MaskRng>,
    ) -> Result<()> {
        let d = self.dims;
        let (b, n, l) = (inp.b, d.n, d.l);
        let rows = b * l;
        if inp.sample.len() != rows * d.input_dim || inp.t.len() != b {
            return Err(Error::input(format!(
                "fast engine: sample has {} values and t {}, expected {} and {b}",
                inp.sample.len(),
                inp.t.len(),
                rows * d.input_dim
            )));
        }
        if d.cond_dim > 0 {
            let need = b * d.n_obs_steps * d.cond_dim;
            match inp.cond {
                Some(c) if c.len() == need => {}
                _ => {
                    return Err(Error::input(format!(
                        "fast engine: cond must hold {need} values (b {b} x To {} x {})",
                        d.n_obs_steps, d.cond_dim
                    )))
                }
            }
        }
        tape.b = b;
        tape.train = rng.is_some();
        if tape.blocks.len() != self.blocks.len() {
            tape.blocks = vec![BlockTape::default(); self.blocks.len()];
        }
        // --- condition ---
        sized(&mut tape.c, b * n);
        match &self.cond {
            Condition::Memory(cp) | Condition::MemoryAndProj(cp, _) => {
                self.cond_forward(isa, p, cp, inp, tape, rng.as_deref_mut())?;
                if let Condition::MemoryAndProj(_, proj) = &self.cond {
                    proj.forward(isa, p, &tape.memory, b, &mut tape.c);
                }
            }
            Condition::Dit { t0, t2, cond_emb } => {
                sized(&mut tape.temb, b * n);
                ops::time_embedding(inp.t, n, &mut tape.temb);
                sized(&mut tape.dit_h0, b * n);
                sized(&mut tape.dit_h1, b * n);
                t0.forward(isa, p, &tape.temb, b, &mut tape.dit_h0);
                ops::silu(&tape.dit_h0, &mut tape.dit_h1);
                t2.forward(isa, p, &tape.dit_h1, b, &mut tape.c);
                if let (Some(e), Some(cond)) = (cond_emb, inp.cond) {
                    sized(&mut tape.scratch, b * n);
                    e.forward(isa, p, cond, b, &mut tape.scratch);
                    tape.c
                        .iter_mut()
                        .zip(&tape.scratch)
                        .for_each(|(a, c)| *a += c);
                }
            }
        }
        if self.kind != Kind::DpTransformer {
            sized(&mut tape.silu_c, b * n);
            ops::silu(&tape.c, &mut tape.silu_c);
        }
        // --- action tokens ---
        sized(&mut tape.x, rows * n);
        self.input_emb
            .forward(isa, p, inp.sample, rows, &mut tape.x);
        let pos = &p[self.pos_emb.clone()];
        for r in tape.x.chunks_exact_mut(l * n) {
            r.iter_mut().zip(pos).for_each(|(x, q)| *x += q);
        }
        if let Some(r) = rng.as_deref_mut().filter(|_| self.p_drop_emb > 0.0) {
            r.fill(&mut tape.x0_drop, rows * n, self.p_drop_emb);
            ops::apply_mask(&mut tape.x, &tape.x0_drop);
        }
        let mut x = std::mem::take(&mut tape.x);
        let memory = std::mem::take(&mut tape.memory);
        let silu_c = std::mem::take(&mut tape.silu_c);
        let mut blocks = std::mem::take(&mut tape.blocks);
        for (blk, bt) in self.blocks.iter().zip(blocks.iter_mut()) {
            self.block_forward(
                isa,
                p,
                blk,
                bt,
                &mut x,
                (b, l, d.s),
                &memory,
                &silu_c,
                rng.as_deref_mut(),
                &mut tape.scratch,
            );
        }
        tape.blocks = blocks;
        // --- output ---
        sized(&mut tape.fin_h, rows * n);
        sized(&mut tape.pred, rows * d.output_dim);
        match &self.fin {
            Final::Norm(norm, head) => {
                norm.forward(p, &x, rows, &mut tape.fin_h, &mut tape.fin_norm);
                head.forward(isa, p, &tape.fin_h, rows, &mut tape.pred);
            }
            Final::Modulated(ada, head) => {
                sized(&mut tape.fin_m, b * 2 * n);
                ada.forward(isa, p, &silu_c, b, &mut tape.fin_m);
                Norm::plain(n).forward(p, &x, rows, &mut tape.fin_h, &mut tape.fin_norm);
                ops::modulate(&mut tape.fin_h, b, l, n, &tape.fin_m, 2, 0, 1);
                head.forward(isa, p, &tape.fin_h, rows, &mut tape.pred);
            }
        }
        tape.x = x;
        tape.memory = memory;
        tape.silu_c = silu_c;
        Ok(())
    }

    fn cond_forward(
        &self,
        isa: Isa,
        p: &[f32],
        cp: &CondPath,
        inp: &Input,
        tape: &mut Tape,
        mut rng: Option<&mut MaskRng>,
    ) -> Result<()> {
        let d = self.dims;
        let (b, n, s, to) = (inp.b, d.n, d.s, d.n_obs_steps);
        sized(&mut tape.tokens, b * s * n);
        sized(&mut tape.temb, b * n);
        ops::time_embedding(inp.t, n, &mut tape.temb);
        if let (Some(e), Some(cond)) = (&cp.obs_emb, inp.cond) {
            sized(&mut tape.scratch, b * to * n);
            e.forward(isa, p, cond, b * to, &mut tape.scratch);
        }
        let pos = &p[cp.pos_emb.clone()];
        for bi in 0..b {
            let tok = &mut tape.tokens[bi * s * n..(bi + 1) * s * n];
            tok[..n].copy_from_slice(&tape.temb[bi * n..(bi + 1) * n]);
            if s > 1 {
                tok[n..].copy_from_slice(&tape.scratch[bi * to * n..(bi + 1) * to * n]);
            }
            tok.iter_mut().zip(pos).for_each(|(x, q)| *x += q);
        }
        if let Some(r) = rng.as_deref_mut().filter(|_| self.p_drop_emb > 0.0) {
            r.fill(&mut tape.tok_drop, b * s * n, self.p_drop_emb);
            ops::apply_mask(&mut tape.tokens, &tape.tok_drop);
        }
        sized(&mut tape.memory, b * s * n);
        match &cp.encoder {
            CondEncoder::Mlp(a, c) => {
                sized(&mut tape.enc_a, b * s * 4 * n);
                sized(&mut tape.enc_g, b * s * 4 * n);
                a.forward(isa, p, &tape.tokens, b * s, &mut tape.enc_a);
                ops::mish(&tape.enc_a, &mut tape.enc_g);
                c.forward(isa, p, &tape.enc_g, b * s, &mut tape.memory);
            }
            CondEncoder::Layers(layers) => {
                if tape.enc_blocks.len() != layers.len() {
                    tape.enc_blocks = vec![BlockTape::default(); layers.len()];
                }
                let mut x = tape.tokens.clone();
                let mut bts = std::mem::take(&mut tape.enc_blocks);
                for (blk, bt) in layers.iter().zip(bts.iter_mut()) {
                    self.block_forward(
                        isa,
                        p,
                        blk,
                        bt,
                        &mut x,
                        (b, s, 0),
                        &[],
                        &[],
                        rng.as_deref_mut(),
                        &mut tape.scratch,
                    );
                }
                tape.enc_blocks = bts;
                tape.memory.copy_from_slice(&x);
            }
        }
        Ok(())
    }

    /// One block on the residual stream `x` (b*l, n); `(b, l, s)`: batch, tokens, memory tokens.
    #[allow(clippy::too_many_arguments)]
    fn block_forward(
        &self,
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
        let d = self.dims;
        let n = d.n;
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
            let pd = self.p_drop;
            match &sub.kind {
                SubKind::SelfAttn {
                    in_proj,
                    out_proj,
                    causal,
                } => {
                    sized(&mut st.qkv, rows * 3 * n);
                    in_proj.forward(isa, p, &st.hin, rows, &mut st.qkv);
                    let sh = self.attn_shape(b, l, l);
                    let drop =
                        drop_mask(rng.as_deref_mut(), &mut st.pdrop, b * d.heads * l * l, pd);
                    sized(&mut st.y, rows * n);
                    let mask = if *causal {
                        self.causal.as_deref()
                    } else {
                        None
                    };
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
                    let sh = self.attn_shape(b, l, s);
                    let drop =
                        drop_mask(rng.as_deref_mut(), &mut st.pdrop, b * d.heads * l * s, pd);
                    sized(&mut st.y, rows * n);
                    let mask = if *masked {
                        self.memory_mask.as_deref()
                    } else {
                        None
                    };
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
                    sized(&mut st.a1, rows * 4 * n);
                    sized(&mut st.g, rows * 4 * n);
                    l1.forward(isa, p, &st.hin, rows, &mut st.a1);
                    // a1 becomes gelu'(pre-activation), all the backward needs of it
                    math::gelu_keep_grad(&mut st.a1, &mut st.g);
                    if let Some(r) = rng.as_deref_mut().filter(|_| pd > 0.0) {
                        r.fill(&mut st.gdrop, rows * 4 * n, pd);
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

    /// Backward from `dpred` (b, l, output_dim) after [`Self::forward`] on the same tape: adds
    /// every parameter's gradient into `g`; with `want_dcond` also leaves d(cond) in
    /// `tape.dcond`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        inp: &Input,
        dpred: &[f32],
        g: &mut [f32],
        tape: &mut Tape,
        want_dcond: bool,
    ) -> Result<()> {
        let d = self.dims;
        let (b, n, l, s) = (tape.b, d.n, d.l, d.s);
        let rows = b * l;
        if inp.b != b || dpred.len() != rows * d.output_dim {
            return Err(Error::input(
                "fast engine: backward called with another batch than the forward",
            ));
        }
        let t = tape;
        zeroed(&mut t.dsilu_c, b * n);
        zeroed(&mut t.dmemory, b * s * n);
        sized(&mut t.dx, rows * n);
        sized(&mut t.dh, rows * n);
        // --- output ---
        match &self.fin {
            Final::Norm(norm, head) => {
                head.backward(isa, p, &t.fin_h, dpred, rows, Some(&mut t.dh), false, g);
                norm.backward(
                    p,
                    &t.fin_norm,
                    &t.dh,
                    rows,
                    &mut t.dx,
                    false,
                    g,
                    &mut t.scratch,
                );
            }
            Final::Modulated(ada, head) => {
                head.backward(isa, p, &t.fin_h, dpred, rows, Some(&mut t.dh), false, g);
                zeroed(&mut t.dm, b * 2 * n);
                ops::modulate_backward(
                    &mut t.dh,
                    &t.fin_norm.xhat,
                    b,
                    l,
                    n,
                    &t.fin_m,
                    &mut t.dm,
                    2,
                    0,
                    1,
                );
                Norm::plain(n).backward(
                    p,
                    &t.fin_norm,
                    &t.dh,
                    rows,
                    &mut t.dx,
                    false,
                    g,
                    &mut t.scratch,
                );
                ada.backward(isa, p, &t.silu_c, &t.dm, b, Some(&mut t.dsilu_c), true, g);
            }
        }
        // --- blocks, last first ---
        let mut dx = std::mem::take(&mut t.dx);
        let mut dmemory = std::mem::take(&mut t.dmemory);
        let mut dsilu_c = std::mem::take(&mut t.dsilu_c);
        let blocks = std::mem::take(&mut t.blocks);
        let memory = std::mem::take(&mut t.memory);
        let silu_c = std::mem::take(&mut t.silu_c);
        for (blk, bt) in self.blocks.iter().zip(blocks.iter()).rev() {
            self.block_backward(
                isa,
                p,
                blk,
                bt,
                &mut dx,
                (b, l, s),
                &memory,
                &silu_c,
                &mut dmemory,
                &mut dsilu_c,
                g,
                t,
            );
        }
        t.blocks = blocks;
        // --- action tokens ---
        if !t.x0_drop.is_empty() && self.p_drop_emb > 0.0 && t.train {
            ops::apply_mask(&mut dx, &t.x0_drop);
        }
        let gpos = &mut g[self.pos_emb.clone()];
        for r in dx.chunks_exact(l * n) {
            gpos.iter_mut().zip(r).for_each(|(g, d)| *g += d);
        }
        self.input_emb
            .backward(isa, p, inp.sample, &dx, rows, None, false, g);
        t.dx = dx;
        // --- condition ---
        if want_dcond {
            zeroed(&mut t.dcond, b * d.n_obs_steps * d.cond_dim);
        }
        match &self.cond {
            Condition::Memory(cp) | Condition::MemoryAndProj(cp, _) => {
                if let Condition::MemoryAndProj(_, proj) = &self.cond {
                    sized(&mut t.dc, b * n);
                    t.dc.copy_from_slice(&dsilu_c);
                    ops::silu_backward(&t.c, &mut t.dc);
                    let dc = std::mem::take(&mut t.dc);
                    proj.backward(isa, p, &memory, &dc, b, Some(&mut dmemory), true, g);
                    t.dc = dc;
                }
                t.memory = memory;
                self.cond_backward(isa, p, cp, inp, &dmemory, g, t, want_dcond);
            }
            Condition::Dit { t0, t2, cond_emb } => {
                t.memory = memory;
                sized(&mut t.dc, b * n);
                t.dc.copy_from_slice(&dsilu_c);
                ops::silu_backward(&t.c, &mut t.dc);
                sized(&mut t.dh, b * n);
                t2.backward(
                    isa,
                    p,
                    &t.dit_h1,
                    &t.dc,
                    b,
                    Some(&mut t.dh[..b * n]),
                    false,
                    g,
                );
                ops::silu_backward(&t.dit_h0, &mut t.dh[..b * n]);
                t0.backward(isa, p, &t.temb, &t.dh[..b * n], b, None, false, g);
                if let (Some(e), Some(cond)) = (cond_emb, inp.cond) {
                    let dcond = want_dcond.then_some(&mut t.dcond[..]);
                    e.backward(isa, p, cond, &t.dc, b, dcond, false, g);
                }
            }
        }
        t.silu_c = silu_c;
        t.dmemory = dmemory;
        t.dsilu_c = dsilu_c;
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn cond_backward(
        &self,
        isa: Isa,
        p: &[f32],
        cp: &CondPath,
        inp: &Input,
        dmemory: &[f32],
        g: &mut [f32],
        t: &mut Tape,
        want_dcond: bool,
    ) {
        let d = self.dims;
        let (b, n, s, to) = (t.b, d.n, d.s, d.n_obs_steps);
        sized(&mut t.dtok, b * s * n);
        match &cp.encoder {
            CondEncoder::Mlp(a, c) => {
                sized(&mut t.dbig, b * s * 4 * n);
                c.backward(
                    isa,
                    p,
                    &t.enc_g,
                    dmemory,
                    b * s,
                    Some(&mut t.dbig),
                    false,
                    g,
                );
                ops::mish_backward(&t.enc_a, &mut t.dbig);
                a.backward(
                    isa,
                    p,
                    &t.tokens,
                    &t.dbig,
                    b * s,
                    Some(&mut t.dtok),
                    false,
                    g,
                );
            }
            CondEncoder::Layers(layers) => {
                let mut dx = dmemory.to_vec();
                let bts = std::mem::take(&mut t.enc_blocks);
                let mut none_m = vec![];
                let mut none_c = vec![];
                for (blk, bt) in layers.iter().zip(bts.iter()).rev() {
                    self.block_backward(
                        isa,
                        p,
                        blk,
                        bt,
                        &mut dx,
                        (b, s, 0),
                        &[],
                        &[],
                        &mut none_m,
                        &mut none_c,
                        g,
                        t,
                    );
                }
                t.enc_blocks = bts;
                t.dtok.copy_from_slice(&dx);
            }
        }
        if self.p_drop_emb > 0.0 && t.train && !t.tok_drop.is_empty() {
            ops::apply_mask(&mut t.dtok, &t.tok_drop);
        }
        let gpos = &mut g[cp.pos_emb.clone()];
        for r in t.dtok.chunks_exact(s * n) {
            gpos.iter_mut().zip(r).for_each(|(g, d)| *g += d);
        }
        if let (Some(e), Some(cond)) = (&cp.obs_emb, inp.cond) {
            // the obs tokens' gradients, (b*To, n)
            sized(&mut t.scratch, b * to * n);
            for bi in 0..b {
                t.scratch[bi * to * n..(bi + 1) * to * n]
                    .copy_from_slice(&t.dtok[(bi * s + 1) * n..(bi + 1) * s * n]);
            }
            let ds = std::mem::take(&mut t.scratch);
            let dcond = want_dcond.then_some(&mut t.dcond[..]);
            e.backward(isa, p, cond, &ds, b * to, dcond, false, g);
            t.scratch = ds;
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn block_backward(
        &self,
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
        t: &mut Tape,
    ) {
        let d = self.dims;
        let n = d.n;
        let rows = b * l;
        if blk.ada.is_some() {
            zeroed(&mut t.dm, b * 6 * n);
        }
        sized(&mut t.dh, rows * n);
        sized(&mut t.dhin, rows * n);
        let train_drop = t.train && self.p_drop > 0.0;
        for (sub, st) in blk.subs.iter().zip(bt.subs.iter()).rev() {
            // residual: d(h) = dx [* gate]
            match sub.modulation {
                Some((_, _, gi)) => {
                    ops::gate_backward(dx, &st.h, b, l, n, &bt.m, &mut t.dm, 6, gi, &mut t.dh)
                }
                None => t.dh.copy_from_slice(dx),
            }
            if train_drop {
                ops::apply_mask(&mut t.dh, &st.drop);
            }
            match &sub.kind {
                SubKind::SelfAttn {
                    in_proj,
                    out_proj,
                    causal: _,
                } => {
                    sized(&mut t.dy, rows * n);
                    out_proj.backward(isa, p, &st.y, &t.dh, rows, Some(&mut t.dy), false, g);
                    sized(&mut t.dq, rows * n);
                    zeroed(&mut t.dkv, rows * 2 * n);
                    let sh = self.attn_shape(b, l, l);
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
                        &t.dy,
                        &mut t.dq,
                        &mut t.dkv,
                        &mut t.scratch,
                    );
                    sized(&mut t.dbig, rows * 3 * n);
                    for r in 0..rows {
                        let o = &mut t.dbig[r * 3 * n..(r + 1) * 3 * n];
                        o[..n].copy_from_slice(&t.dq[r * n..(r + 1) * n]);
                        o[n..].copy_from_slice(&t.dkv[r * 2 * n..(r + 1) * 2 * n]);
                    }
                    in_proj.backward(isa, p, &st.hin, &t.dbig, rows, Some(&mut t.dhin), false, g);
                }
                SubKind::CrossAttn {
                    q,
                    kv,
                    out_proj,
                    masked: _,
                } => {
                    sized(&mut t.dy, rows * n);
                    out_proj.backward(isa, p, &st.y, &t.dh, rows, Some(&mut t.dy), false, g);
                    sized(&mut t.dbig, rows * n);
                    zeroed(&mut t.dkv, b * s * 2 * n);
                    let sh = self.attn_shape(b, l, s);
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
                        &t.dy,
                        &mut t.dbig,
                        &mut t.dkv,
                        &mut t.scratch,
                    );
                    q.backward(isa, p, &st.hin, &t.dbig, rows, Some(&mut t.dhin), false, g);
                    kv.backward(isa, p, memory, &t.dkv, b * s, Some(dmemory), true, g);
                }
                SubKind::Ffn { l1, l2 } => {
                    sized(&mut t.dbig, rows * 4 * n);
                    l2.backward(isa, p, &st.g, &t.dh, rows, Some(&mut t.dbig), false, g);
                    if train_drop {
                        ops::apply_mask(&mut t.dbig, &st.gdrop);
                    }
                    math::mul_in_place(&mut t.dbig, &st.a1);
                    l1.backward(isa, p, &st.hin, &t.dbig, rows, Some(&mut t.dhin), false, g);
                }
            }
            if let Some((sh, sc, _)) = sub.modulation {
                ops::modulate_backward(
                    &mut t.dhin,
                    &st.norm.xhat,
                    b,
                    l,
                    n,
                    &bt.m,
                    &mut t.dm,
                    6,
                    sh,
                    sc,
                );
            }
            sub.norm
                .backward(p, &st.norm, &t.dhin, rows, dx, true, g, &mut t.scratch);
        }
        if let Some(ada) = &blk.ada {
            let dm = std::mem::take(&mut t.dm);
            ada.backward(isa, p, silu_c, &dm, b, Some(dsilu_c), true, g);
            t.dm = dm;
        }
    }
}
