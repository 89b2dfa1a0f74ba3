//! Fast batch-1 forwards of the transformer family: DP-Transformer, MTDP (all four variants)
//! and DP-DiT.
//!
//! What does not depend on the timestep is computed once per chunk, when the session starts:
//! the observation tokens of the condition path (with the per-token MLP encoder), their keys
//! and values in every cross-attention, the observation part of DP-DiT's condition vector.
//! Each step then recomputes only the time token and the action tokens, in preallocated
//! buffers.

use super::kernels;
use super::layers::{
    values, FDecoderLayer, FEncoderLayer, FLayerNorm, FLinear, FModBlock, MemoryKv, Scratch,
};
use super::pool::Pool;
use super::{FastModel, FastOptions, FastSession, WeightPrecision};
use crate::model::dp_dit::DpDit;
use crate::model::dp_transformer::{CondEncoder, CondPath, TransformerForDiffusion};
use crate::model::mtdp::Mtdp;
use crate::{Error, Result};

/// The sinusoidal time embedding: `[sin(t f), cos(t f)]`.
pub(super) fn time_embedding(freqs: &[f32], t: f32, out: &mut [f32]) {
    let half = freqs.len();
    for (i, f) in freqs.iter().enumerate() {
        let a = t * f;
        out[i] = a.sin();
        out[half + i] = a.cos();
    }
}

enum FCondEncoder {
    Mlp(FLinear, FLinear),
    Transformer(Vec<FEncoderLayer>),
}

/// The condition path `[time, obs tokens] + cond_pos_emb -> encoder`.
struct FCondPath {
    freqs: Vec<f32>,
    obs_emb: Option<FLinear>,
    pos: Vec<f32>,
    encoder: FCondEncoder,
    n: usize,
    /// Condition tokens (1 + To, or 1 without observations).
    rows: usize,
    cond_dim: usize,
}

impl FCondPath {
    fn from(c: &CondPath, p: WeightPrecision) -> Result<Self> {
        let (_, rows, n) = c.cond_pos_emb.dims3()?;
        let cond_dim = match &c.cond_obs_emb {
            Some(l) => l.weight.dim(1)?,
            None => 0,
        };
        Ok(Self {
            freqs: values(&c.time_emb.freqs)?,
            obs_emb: c
                .cond_obs_emb
                .as_ref()
                .map(|l| FLinear::from(l, p))
                .transpose()?,
            pos: values(&c.cond_pos_emb)?,
            encoder: match &c.encoder {
                CondEncoder::Mlp(a, b) => {
                    FCondEncoder::Mlp(FLinear::from(a, p)?, FLinear::from(b, p)?)
                }
                CondEncoder::Transformer(e) => FCondEncoder::Transformer(
                    e.layers
                        .iter()
                        .map(|l| FEncoderLayer::from(l, n, p))
                        .collect::<Result<_>>()?,
                ),
            },
            n,
            rows,
            cond_dim,
        })
    }

    /// Whether the memory rows of the observations are the same at every step.
    fn obs_rows_constant(&self) -> bool {
        matches!(self.encoder, FCondEncoder::Mlp(..))
    }

    /// The time token of timestep `t` with its position, into `row` (width n).
    fn time_token(&self, t: f32, row: &mut [f32]) {
        time_embedding(&self.freqs, t, row);
        for (v, p) in row.iter_mut().zip(&self.pos[..self.n]) {
            *v += p;
        }
    }

    /// The token embeddings before the encoder: (rows, n) into `tokens`; `t` fills row 0.
    fn tokens(&self, pool: &Pool, cond: Option<&[f32]>, t: f32, tokens: &mut [f32]) -> Result<()> {
        let n = self.n;
        self.time_token(t, &mut tokens[..n]);
        if let Some(emb) = &self.obs_emb {
            let c = cond.ok_or_else(|| {
                Error::input("this model is conditioned on observations: cond is required")
            })?;
            let to = self.rows - 1;
            if c.len() != to * self.cond_dim {
                return Err(Error::input(format!(
                    "cond has {} values, expected {to} x {}",
                    c.len(),
                    self.cond_dim
                )));
            }
            let obs = &mut tokens[n..self.rows * n];
            emb.forward(pool, c, to, obs);
            for (v, p) in obs.iter_mut().zip(&self.pos[n..]) {
                *v += p;
            }
        }
        Ok(())
    }

    /// Runs the encoder over `rows` rows of `x` in place (first `first` rows only for the MLP).
    fn encode(&self, pool: &Pool, x: &mut [f32], first: usize, s: &mut Scratch) {
        let n = self.n;
        match &self.encoder {
            FCondEncoder::Mlp(a, b) => {
                let h = &mut s.hidden[..first * a.n_out];
                a.forward(pool, &x[..first * n], first, h);
                kernels::mish(h);
                b.forward(pool, h, first, &mut s.out[..first * n]);
                x[..first * n].copy_from_slice(&s.out[..first * n]);
            }
            FCondEncoder::Transformer(layers) => {
                for l in layers {
                    l.forward(pool, x, self.rows, n, s);
                }
            }
        }
    }
}

/// Memory (condition tokens after the encoder) of one chunk, updated per step.
struct CondState {
    tokens: Vec<f32>,
    memory: Vec<f32>,
}

impl CondState {
    fn start(path: &FCondPath, pool: &Pool, cond: Option<&[f32]>, s: &mut Scratch) -> Result<Self> {
        let mut tokens = vec![0.0; path.rows * path.n];
        path.tokens(pool, cond, 0.0, &mut tokens)?;
        let mut memory = tokens.clone();
        if path.obs_rows_constant() {
            path.encode(pool, &mut memory, path.rows, s);
        }
        Ok(Self { tokens, memory })
    }

    /// Updates the memory for timestep `t`. Returns true when every row changed (a transformer
    /// condition encoder), false when only the time row did.
    fn step(&mut self, path: &FCondPath, pool: &Pool, t: f32, s: &mut Scratch) -> bool {
        let n = path.n;
        path.time_token(t, &mut self.tokens[..n]);
        if path.obs_rows_constant() {
            self.memory[..n].copy_from_slice(&self.tokens[..n]);
            path.encode(pool, &mut self.memory, 1, s);
            false
        } else {
            self.memory.copy_from_slice(&self.tokens);
            path.encode(pool, &mut self.memory, path.rows, s);
            true
        }
    }
}

/// Refreshes cross-attention keys/values: row 0 only, or all rows.
fn refresh_kv(
    ca: &super::layers::FMha,
    pool: &Pool,
    memory: &[f32],
    n: usize,
    all: bool,
    kv: &mut MemoryKv,
) {
    let rows = if all { kv.rows } else { 1 };
    ca.fill_kv(pool, &memory[..rows * n], rows, &mut kv.kv);
}

struct Common {
    input_emb: FLinear,
    pos: Vec<f32>,
    mask: Option<Vec<f32>>,
    mem_mask: Option<Vec<f32>>,
    horizon: usize,
    n: usize,
    out_dim: usize,
}

impl Common {
    /// Sizes from `pos_emb` (1, horizon, n); the output width from the head.
    fn new(
        input_emb: &crate::nn::Linear,
        pos_emb: &candle_core::Tensor,
        mask: Option<&candle_core::Tensor>,
        mem_mask: Option<&candle_core::Tensor>,
        head: &crate::nn::Linear,
        p: WeightPrecision,
    ) -> Result<Self> {
        let (_, horizon, n) = pos_emb.dims3()?;
        Ok(Self {
            input_emb: FLinear::from(input_emb, p)?,
            pos: values(pos_emb)?,
            mask: mask.map(values).transpose()?,
            mem_mask: mem_mask.map(values).transpose()?,
            horizon,
            n,
            out_dim: head.weight.dim(0)?,
        })
    }

    /// Scratch buffers for the action tokens and `cond_rows` condition tokens.
    fn scratch(&self, cond_rows: usize) -> Scratch {
        let rows = self.horizon.max(cond_rows);
        Scratch::new(rows, self.n, 4 * self.n, rows)
    }

    fn embed(&self, pool: &Pool, x_in: &[f32], x: &mut [f32]) -> Result<()> {
        let need = self.horizon * self.input_emb.n_in;
        if x_in.len() != need {
            return Err(Error::input(format!(
                "sample has {} values, expected {} x {}",
                x_in.len(),
                self.horizon,
                self.input_emb.n_in
            )));
        }
        self.input_emb.forward(pool, x_in, self.horizon, x);
        for (v, p) in x.iter_mut().zip(&self.pos) {
            *v += p;
        }
        Ok(())
    }
}

/// Fast DP-Transformer (encoder-decoder form).
pub struct FastDpTransformer {
    common: Common,
    cond: FCondPath,
    layers: Vec<FDecoderLayer>,
    ln_f: FLayerNorm,
    head: FLinear,
    pool: Pool,
}

impl FastDpTransformer {
    /// `None` for the encoder-only form (time not a condition), which keeps the candle path.
    pub fn from(m: &TransformerForDiffusion, opts: &FastOptions) -> Result<Option<Self>> {
        let p = opts.weights;
        let Some((cond, decoder, mem_mask)) = m.encoder_decoder() else {
            return Ok(None);
        };
        let common = Common::new(
            &m.input_emb,
            &m.pos_emb,
            m.mask.as_ref(),
            mem_mask,
            &m.head,
            p,
        )?;
        let n = common.n;
        Ok(Some(Self {
            common,
            cond: FCondPath::from(cond, p)?,
            layers: decoder
                .iter()
                .map(|l| FDecoderLayer::from(l, n, p))
                .collect::<Result<_>>()?,
            ln_f: FLayerNorm::from(&m.ln_f, n)?,
            head: FLinear::from(&m.head, p)?,
            pool: Pool::new(opts.threads).with_kernels(opts.kernels),
        }))
    }
}

struct DpTransformerSession<'a> {
    m: &'a FastDpTransformer,
    cond: CondState,
    kv: Vec<MemoryKv>,
    x: Vec<f32>,
    s: Scratch,
}

impl FastModel for FastDpTransformer {
    fn session<'a>(&'a self, cond: Option<&[f32]>) -> Result<Box<dyn FastSession + 'a>> {
        let c = &self.common;
        let mut s = c.scratch(self.cond.rows);
        let state = CondState::start(&self.cond, &self.pool, cond, &mut s)?;
        let kv = self
            .layers
            .iter()
            .map(|l| {
                l.cross()
                    .memory_kv(&self.pool, &state.memory, self.cond.rows)
            })
            .collect();
        Ok(Box::new(DpTransformerSession {
            m: self,
            cond: state,
            kv,
            x: vec![0.0; c.horizon * c.n],
            s,
        }))
    }

    fn threads(&self) -> usize {
        self.pool.threads()
    }
}

impl FastSession for DpTransformerSession<'_> {
    fn forward(&mut self, sample: &[f32], t: f32, out: &mut [f32]) -> Result<()> {
        let m = self.m;
        let (c, pool) = (&m.common, &m.pool);
        let all = self.cond.step(&m.cond, pool, t, &mut self.s);
        for (l, kv) in m.layers.iter().zip(self.kv.iter_mut()) {
            refresh_kv(l.cross(), pool, &self.cond.memory, c.n, all, kv);
        }
        c.embed(pool, sample, &mut self.x)?;
        for (l, kv) in m.layers.iter().zip(&self.kv) {
            l.forward(
                pool,
                &mut self.x,
                c.horizon,
                c.n,
                kv,
                c.mask.as_deref(),
                c.mem_mask.as_deref(),
                &mut self.s,
            );
        }
        m.ln_f.forward(&self.x, &mut self.s.norm);
        check_out(out, c)?;
        m.head.forward(pool, &self.s.norm, c.horizon, out);
        Ok(())
    }
}

fn check_out(out: &[f32], c: &Common) -> Result<()> {
    if out.len() != c.horizon * c.out_dim {
        return Err(Error::input(format!(
            "output buffer has {} values, expected {} x {}",
            out.len(),
            c.horizon,
            c.out_dim
        )));
    }
    Ok(())
}

/// DiT's final layer: modulated LayerNorm and the head.
struct FFinal {
    ada: FLinear,
    head: FLinear,
}

fn mod_blocks(
    blocks: &[crate::nn::modulation::ModulatedBlock],
    n: usize,
    p: WeightPrecision,
) -> Result<Vec<FModBlock>> {
    blocks.iter().map(|b| FModBlock::from(b, n, p)).collect()
}

/// Runs the Modulated Attention blocks over `x`: each block's modulation from SiLU(c), then
/// the block; `kv(i)` gives block i's memory keys/values (None without cross-attention).
#[allow(clippy::too_many_arguments)]
fn run_blocks<'k>(
    blocks: &[FModBlock],
    pool: &Pool,
    c: &Common,
    silu_c: &[f32],
    mods: &mut [f32],
    x: &mut [f32],
    kv: impl Fn(usize) -> Option<&'k MemoryKv>,
    s: &mut Scratch,
) -> Result<()> {
    for (i, b) in blocks.iter().enumerate() {
        let w = b.ada.width();
        b.ada.forward(pool, silu_c, &mut mods[..w]);
        b.forward(
            pool,
            x,
            c.horizon,
            c.n,
            &mods[..w],
            kv(i),
            c.mask.as_deref(),
            c.mem_mask.as_deref(),
            s,
        )?;
    }
    Ok(())
}

impl FFinal {
    fn from(f: &crate::model::mtdp::ModulatedHead, p: WeightPrecision) -> Result<Self> {
        Ok(Self {
            ada: FLinear::from(&f.ada.linear, p)?,
            head: FLinear::from(&f.head, p)?,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        pool: &Pool,
        x: &[f32],
        c: &Common,
        silu_c: &[f32],
        mods: &mut [f32],
        s: &mut Scratch,
        out: &mut [f32],
    ) -> Result<()> {
        let n = c.n;
        self.ada.forward(pool, silu_c, 1, &mut mods[..2 * n]);
        kernels::layer_norm(x, n, None, None, 1e-6, &mut s.norm);
        kernels::modulate(&mut s.norm[..c.horizon * n], n, &mods[..n], &mods[n..2 * n]);
        check_out(out, c)?;
        self.head.forward(pool, &s.norm, c.horizon, out);
        Ok(())
    }
}

/// Fast MTDP (every variant).
pub struct FastMtdp {
    common: Common,
    cond: FCondPath,
    cond_proj: FLinear,
    blocks: Vec<FModBlock>,
    fin: FFinal,
    pool: Pool,
}

impl FastMtdp {
    pub fn from(m: &Mtdp, opts: &FastOptions) -> Result<Self> {
        let p = opts.weights;
        let common = Common::new(
            &m.input_emb,
            &m.pos_emb,
            m.mask.as_ref(),
            m.memory_mask.as_ref(),
            &m.final_layer.head,
            p,
        )?;
        let n = common.n;
        Ok(Self {
            common,
            cond: FCondPath::from(&m.cond, p)?,
            cond_proj: FLinear::from(&m.cond_proj, p)?,
            blocks: mod_blocks(&m.blocks, n, p)?,
            fin: FFinal::from(&m.final_layer, p)?,
            pool: Pool::new(opts.threads).with_kernels(opts.kernels),
        })
    }
}

struct MtdpSession<'a> {
    m: &'a FastMtdp,
    cond: CondState,
    kv: Vec<Option<MemoryKv>>,
    x: Vec<f32>,
    c: Vec<f32>,
    silu_c: Vec<f32>,
    mods: Vec<f32>,
    s: Scratch,
}

impl FastModel for FastMtdp {
    fn session<'a>(&'a self, cond: Option<&[f32]>) -> Result<Box<dyn FastSession + 'a>> {
        let c = &self.common;
        let mut s = c.scratch(self.cond.rows);
        let state = CondState::start(&self.cond, &self.pool, cond, &mut s)?;
        let kv = self
            .blocks
            .iter()
            .map(|b| {
                b.cross()
                    .map(|ca| ca.memory_kv(&self.pool, &state.memory, self.cond.rows))
            })
            .collect();
        let width = self.blocks.iter().map(|b| b.ada.width()).max().unwrap_or(0);
        Ok(Box::new(MtdpSession {
            m: self,
            cond: state,
            kv,
            x: vec![0.0; c.horizon * c.n],
            c: vec![0.0; c.n],
            silu_c: vec![0.0; c.n],
            mods: vec![0.0; width.max(2 * c.n)],
            s,
        }))
    }

    fn threads(&self) -> usize {
        self.pool.threads()
    }
}

impl FastSession for MtdpSession<'_> {
    fn forward(&mut self, sample: &[f32], t: f32, out: &mut [f32]) -> Result<()> {
        let m = self.m;
        let (c, pool) = (&m.common, &m.pool);
        let all = self.cond.step(&m.cond, pool, t, &mut self.s);
        for (b, kv) in m.blocks.iter().zip(self.kv.iter_mut()) {
            if let (Some(ca), Some(kv)) = (b.cross(), kv.as_mut()) {
                refresh_kv(ca, pool, &self.cond.memory, c.n, all, kv);
            }
        }
        m.cond_proj.forward(pool, &self.cond.memory, 1, &mut self.c);
        kernels::silu(&self.c, &mut self.silu_c);
        c.embed(pool, sample, &mut self.x)?;
        let kv = &self.kv;
        run_blocks(
            &m.blocks,
            pool,
            c,
            &self.silu_c,
            &mut self.mods,
            &mut self.x,
            |i| kv[i].as_ref(),
            &mut self.s,
        )?;
        m.fin.forward(
            pool,
            &self.x,
            c,
            &self.silu_c,
            &mut self.mods,
            &mut self.s,
            out,
        )
    }
}

/// Fast DP-DiT.
pub struct FastDit {
    common: Common,
    freqs: Vec<f32>,
    t0: FLinear,
    t2: FLinear,
    cond_emb: Option<FLinear>,
    blocks: Vec<FModBlock>,
    fin: FFinal,
    pool: Pool,
}

impl FastDit {
    pub fn from(m: &DpDit, opts: &FastOptions) -> Result<Self> {
        let p = opts.weights;
        let common = Common::new(&m.input_emb, &m.pos_emb, None, None, &m.final_layer.head, p)?;
        let n = common.n;
        Ok(Self {
            common,
            freqs: values(&m.time_freq.freqs)?,
            t0: FLinear::from(&m.t_mlp0, p)?,
            t2: FLinear::from(&m.t_mlp2, p)?,
            cond_emb: m
                .cond_emb
                .as_ref()
                .map(|l| FLinear::from(l, p))
                .transpose()?,
            blocks: mod_blocks(&m.blocks, n, p)?,
            fin: FFinal::from(&m.final_layer, p)?,
            pool: Pool::new(opts.threads).with_kernels(opts.kernels),
        })
    }
}

struct DitSession<'a> {
    m: &'a FastDit,
    obs_c: Vec<f32>,
    temb: Vec<f32>,
    h: Vec<f32>,
    c: Vec<f32>,
    silu_c: Vec<f32>,
    x: Vec<f32>,
    mods: Vec<f32>,
    s: Scratch,
}

impl FastModel for FastDit {
    fn session<'a>(&'a self, cond: Option<&[f32]>) -> Result<Box<dyn FastSession + 'a>> {
        let c = &self.common;
        let mut obs_c = vec![0.0; c.n];
        if let Some(emb) = &self.cond_emb {
            let v = cond.ok_or_else(|| {
                Error::input("this model is conditioned on observations: cond is required")
            })?;
            if v.len() != emb.n_in {
                return Err(Error::input(format!(
                    "cond has {} values, expected {}",
                    v.len(),
                    emb.n_in
                )));
            }
            emb.forward(&self.pool, v, 1, &mut obs_c);
        }
        let width = self.blocks.iter().map(|b| b.ada.width()).max().unwrap_or(0);
        Ok(Box::new(DitSession {
            m: self,
            obs_c,
            temb: vec![0.0; c.n],
            h: vec![0.0; self.t0.n_out],
            c: vec![0.0; c.n],
            silu_c: vec![0.0; c.n],
            x: vec![0.0; c.horizon * c.n],
            mods: vec![0.0; width.max(2 * c.n)],
            s: c.scratch(0),
        }))
    }

    fn threads(&self) -> usize {
        self.pool.threads()
    }
}

impl FastSession for DitSession<'_> {
    fn forward(&mut self, sample: &[f32], t: f32, out: &mut [f32]) -> Result<()> {
        let m = self.m;
        let (c, pool) = (&m.common, &m.pool);
        time_embedding(&m.freqs, t, &mut self.temb);
        m.t0.forward(pool, &self.temb, 1, &mut self.h);
        kernels::silu_inplace(&mut self.h);
        m.t2.forward(pool, &self.h, 1, &mut self.c);
        for (v, o) in self.c.iter_mut().zip(&self.obs_c) {
            *v += o;
        }
        kernels::silu(&self.c, &mut self.silu_c);
        c.embed(pool, sample, &mut self.x)?;
        run_blocks(
            &m.blocks,
            pool,
            c,
            &self.silu_c,
            &mut self.mods,
            &mut self.x,
            |_| None,
            &mut self.s,
        )?;
        m.fin.forward(
            pool,
            &self.x,
            c,
            &self.silu_c,
            &mut self.mods,
            &mut self.s,
            out,
        )
    }
}
