//! The transformer families on the engine: DP-Transformer (MLP or self-attention condition
//! encoder, causal masks), MTDP (the four Modulated Attention variants) and DP-DiT, forward
//! and backward layer by layer.
//!
//! Every block is a [`super::block::Block`]; the families differ only in which sublayers a
//! block has and which are modulated (the blocks of `nn::modulation` and `nn::transformer`,
//! same weight names) and in their condition paths.

use std::ops::Range;

use super::block::{
    self, modulated_block, plain_layer, sized, zeroed, Block, BlockCtx, BlockScratch, BlockTape,
    ModulatedWidths,
};
use super::gemm::Isa;
use super::ops::{self, Dense, MaskRng, Norm, NormTape};
use super::params::Layout;
use crate::model::{ModelConfig, TransformerDims};
use crate::nn::modulation::Variant;
use crate::{Error, Result};

/// Which family a [`TransformerNet`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    DpTransformer,
    Mtdp,
    DpDit,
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

impl Dims {
    /// The sizes of a network of `d` with `s` condition tokens.
    fn of(d: &TransformerDims, s: usize) -> Self {
        Self {
            n: d.n_emb,
            heads: d.n_head,
            l: d.horizon,
            s,
            input_dim: d.input_dim,
            output_dim: d.output_dim,
            cond_dim: d.cond_dim,
            n_obs_steps: d.n_obs_steps,
        }
    }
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
    s: BlockScratch,
    dmemory: Vec<f32>,
    dsilu_c: Vec<f32>,
    dc: Vec<f32>,
    dtok: Vec<f32>,
    /// The gradient of the condition input (b, To, cond_dim), when asked for.
    pub dcond: Vec<f32>,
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

impl TransformerNet {
    /// What this network's blocks need to know of it.
    fn block_ctx(&self, train: bool) -> BlockCtx<'_> {
        BlockCtx {
            n: self.dims.n,
            heads: self.dims.heads,
            p_drop: self.p_drop,
            causal: self.causal.as_deref(),
            memory_mask: self.memory_mask.as_deref(),
            train,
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
                let n = c.dims.n_emb;
                let s = c.dims.memory_tokens();
                let masked = c.causal_attn && c.dims.cond_dim > 0;
                Self {
                    kind: Kind::DpTransformer,
                    dims: Dims::of(&c.dims, s),
                    input_emb: Dense::new(l, "model.input_emb", c.dims.input_dim, n)?,
                    pos_emb: l.range("model.pos_emb", &[1, c.dims.horizon, n])?,
                    cond: Condition::Memory(cond_path(l, n, c.dims.cond_dim, s, c.n_cond_layers)?),
                    blocks: (0..c.dims.n_layer)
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
                        Dense::new(l, "model.head", n, c.dims.output_dim)?,
                    ),
                    causal: c.causal_attn.then(|| ops::causal_mask(c.dims.horizon)),
                    memory_mask: masked.then(|| ops::memory_mask(c.dims.horizon, s)),
                    p_drop_emb: c.dims.p_drop_emb,
                    p_drop: c.dims.p_drop_attn,
                }
            }
            ModelConfig::Mtdp(c) => {
                let n = c.dims.n_emb;
                let s = c.dims.memory_tokens();
                let masked = c.causal_attn && c.dims.cond_dim > 0;
                Self {
                    kind: Kind::Mtdp,
                    dims: Dims::of(&c.dims, s),
                    input_emb: Dense::new(l, "model.input_emb", c.dims.input_dim, n)?,
                    pos_emb: l.range("model.pos_emb", &[1, c.dims.horizon, n])?,
                    cond: Condition::MemoryAndProj(
                        cond_path(l, n, c.dims.cond_dim, s, c.n_cond_layers)?,
                        Dense::new(l, "model.cond_proj", s * n, n)?,
                    ),
                    blocks: (0..c.dims.n_layer)
                        .map(|i| {
                            modulated_block(
                                l,
                                &format!("model.decoder.layers.{i}"),
                                ModulatedWidths {
                                    n,
                                    c_dim: n,
                                    hidden: 4 * n,
                                },
                                c.variant,
                                c.causal_attn,
                                masked,
                            )
                        })
                        .collect::<Result<_>>()?,
                    fin: Final::Modulated(
                        Dense::new(l, "model.final_layer.adaLN_modulation.1", n, 2 * n)?,
                        Dense::new(l, "model.head", n, c.dims.output_dim)?,
                    ),
                    causal: c.causal_attn.then(|| ops::causal_mask(c.dims.horizon)),
                    memory_mask: masked.then(|| ops::memory_mask(c.dims.horizon, s)),
                    p_drop_emb: c.dims.p_drop_emb,
                    p_drop: c.dims.p_drop_attn,
                }
            }
            ModelConfig::DpDit(c) => {
                let n = c.dims.n_emb;
                Self {
                    kind: Kind::DpDit,
                    dims: Dims::of(&c.dims, 0),
                    input_emb: Dense::new(l, "model.input_emb", c.dims.input_dim, n)?,
                    pos_emb: l.range("model.pos_emb", &[1, c.dims.horizon, n])?,
                    cond: Condition::Dit {
                        t0: Dense::new(l, "model.t_embedder.mlp.0", n, n)?,
                        t2: Dense::new(l, "model.t_embedder.mlp.2", n, n)?,
                        cond_emb: if c.dims.cond_dim > 0 {
                            Some(Dense::new(
                                l,
                                "model.cond_emb",
                                c.dims.n_obs_steps * c.dims.cond_dim,
                                n,
                            )?)
                        } else {
                            None
                        },
                    },
                    blocks: (0..c.dims.n_layer)
                        .map(|i| {
                            modulated_block(
                                l,
                                &format!("model.blocks.{i}"),
                                ModulatedWidths {
                                    n,
                                    c_dim: n,
                                    hidden: 4 * n,
                                },
                                Variant::DitSelfAttention,
                                false,
                                false,
                            )
                        })
                        .collect::<Result<_>>()?,
                    fin: Final::Modulated(
                        Dense::new(l, "model.final_layer.adaLN_modulation.1", n, 2 * n)?,
                        Dense::new(l, "model.head", n, c.dims.output_dim)?,
                    ),
                    causal: None,
                    memory_mask: None,
                    p_drop_emb: c.dims.p_drop_emb,
                    p_drop: c.dims.p_drop_attn,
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
        let block_macs = |blk: &Block, r: f64, mrows: f64| blk.macs(b as f64, r, mrows);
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
                    sized(&mut tape.s.scratch, b * n);
                    e.forward(isa, p, cond, b, &mut tape.s.scratch);
                    tape.c
                        .iter_mut()
                        .zip(&tape.s.scratch)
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
            block::forward(
                &self.block_ctx(false),
                isa,
                p,
                blk,
                bt,
                &mut x,
                (b, l, d.s),
                &memory,
                &silu_c,
                rng.as_deref_mut(),
                &mut tape.s.scratch,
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
            sized(&mut tape.s.scratch, b * to * n);
            e.forward(isa, p, cond, b * to, &mut tape.s.scratch);
        }
        let pos = &p[cp.pos_emb.clone()];
        for bi in 0..b {
            let tok = &mut tape.tokens[bi * s * n..(bi + 1) * s * n];
            tok[..n].copy_from_slice(&tape.temb[bi * n..(bi + 1) * n]);
            if s > 1 {
                tok[n..].copy_from_slice(&tape.s.scratch[bi * to * n..(bi + 1) * to * n]);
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
                    block::forward(
                        &self.block_ctx(false),
                        isa,
                        p,
                        blk,
                        bt,
                        &mut x,
                        (b, s, 0),
                        &[],
                        &[],
                        rng.as_deref_mut(),
                        &mut tape.s.scratch,
                    );
                }
                tape.enc_blocks = bts;
                tape.memory.copy_from_slice(&x);
            }
        }
        Ok(())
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
        sized(&mut t.s.dh, rows * n);
        // --- output ---
        match &self.fin {
            Final::Norm(norm, head) => {
                head.backward(isa, p, &t.fin_h, dpred, rows, Some(&mut t.s.dh), false, g);
                norm.backward(
                    p,
                    &t.fin_norm,
                    &t.s.dh,
                    rows,
                    &mut t.dx,
                    false,
                    g,
                    &mut t.s.scratch,
                );
            }
            Final::Modulated(ada, head) => {
                head.backward(isa, p, &t.fin_h, dpred, rows, Some(&mut t.s.dh), false, g);
                zeroed(&mut t.s.dm, b * 2 * n);
                ops::modulate_backward(
                    &mut t.s.dh,
                    &t.fin_norm.xhat,
                    b,
                    l,
                    n,
                    &t.fin_m,
                    &mut t.s.dm,
                    2,
                    0,
                    1,
                );
                Norm::plain(n).backward(
                    p,
                    &t.fin_norm,
                    &t.s.dh,
                    rows,
                    &mut t.dx,
                    false,
                    g,
                    &mut t.s.scratch,
                );
                ada.backward(isa, p, &t.silu_c, &t.s.dm, b, Some(&mut t.dsilu_c), true, g);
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
            block::backward(
                &self.block_ctx(t.train),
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
                &mut t.s,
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
                sized(&mut t.s.dh, b * n);
                t2.backward(
                    isa,
                    p,
                    &t.dit_h1,
                    &t.dc,
                    b,
                    Some(&mut t.s.dh[..b * n]),
                    false,
                    g,
                );
                ops::silu_backward(&t.dit_h0, &mut t.s.dh[..b * n]);
                t0.backward(isa, p, &t.temb, &t.s.dh[..b * n], b, None, false, g);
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
                sized(&mut t.s.dbig, b * s * 4 * n);
                c.backward(
                    isa,
                    p,
                    &t.enc_g,
                    dmemory,
                    b * s,
                    Some(&mut t.s.dbig),
                    false,
                    g,
                );
                ops::mish_backward(&t.enc_a, &mut t.s.dbig);
                a.backward(
                    isa,
                    p,
                    &t.tokens,
                    &t.s.dbig,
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
                    block::backward(
                        &self.block_ctx(t.train),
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
                        &mut t.s,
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
            sized(&mut t.s.scratch, b * to * n);
            for bi in 0..b {
                t.s.scratch[bi * to * n..(bi + 1) * to * n]
                    .copy_from_slice(&t.dtok[(bi * s + 1) * n..(bi + 1) * s * n]);
            }
            let ds = std::mem::take(&mut t.s.scratch);
            let dcond = want_dcond.then_some(&mut t.dcond[..]);
            e.backward(isa, p, cond, &ds, b * to, dcond, false, g);
            t.s.scratch = ds;
        }
    }
}
