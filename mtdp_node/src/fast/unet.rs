//! Fast batch-1 forwards of the UNet family: DP-UNet (diffusion_policy's `ConditionalUnet1D`)
//! and MUDP (the same trunk with a Modulated Attention block in every down / up stage).
//!
//! Feature maps are kept token-major, `(T, C)`, so that every convolution is one dense layer
//! over im2col rows: a kernel-`k` convolution from `C_in` to `C_out` channels is a dense layer
//! with `C_in * k` inputs whose weight is PyTorch's `(C_out, C_in, k)` tensor as stored (row
//! `o` lists `c0k0, c0k1, .., c1k0, ..`, the order the im2col rows use). The transposed
//! convolution of the up stages (kernel 4, stride 2, padding 1) is split into its two output
//! phases, each a two-tap convolution over the input, so no multiplication by an inserted
//! zero is done. At horizon 16 the network reads its ~1 GB of weights once per step and
//! computes little with each, which is why the weights may be kept in half precision
//! ([`super::WeightPrecision::F16`]).
//!
//! Once per chunk: the observation part of the global condition, and in MUDP the keys and
//! values of the observation tokens in every block's cross-attention.

use super::kernels;
use super::layers::{values, FLinear, FModBlock, MemoryKv, Scratch};
use super::pool::Pool;
use super::{FastModel, FastOptions, FastSession};
use crate::model::dp_unet::{CondResBlock, ConditionalUnet1D, Conv1dBlock, StageBlock};
use crate::{Error, Result};

/// `im2col` of a token-major map `x` (l_in, c): row `t` of `col` (l_out, c * k) holds
/// `x[stride * t + j - pad][ch]` at `ch * k + j` (zero outside the map).
#[allow(clippy::too_many_arguments)]
fn im2col(
    x: &[f32],
    l_in: usize,
    c: usize,
    k: usize,
    stride: usize,
    pad: usize,
    l_out: usize,
    col: &mut [f32],
) {
    for t in 0..l_out {
        let row = &mut col[t * c * k..(t + 1) * c * k];
        for j in 0..k {
            let src = (stride * t + j) as isize - pad as isize;
            if src < 0 || src as usize >= l_in {
                for ch in 0..c {
                    row[ch * k + j] = 0.0;
                }
            } else {
                let xr = &x[src as usize * c..(src as usize + 1) * c];
                for (ch, v) in xr.iter().enumerate() {
                    row[ch * k + j] = *v;
                }
            }
        }
    }
}

/// A 1-D convolution (`Conv1d`, kernel k, stride, padding) as a dense layer over im2col rows.
pub(crate) struct FConv1d {
    lin: FLinear,
    k: usize,
    stride: usize,
    pad: usize,
    c_in: usize,
}

impl FConv1d {
    fn from(c: &candle_nn::Conv1d, opts: &FastOptions) -> Result<Self> {
        let (c_out, c_in, k) = c.weight().dims3()?;
        let cfg = c.config();
        if cfg.dilation != 1 || cfg.groups != 1 {
            return Err(Error::config(
                "fast UNet: only plain convolutions (dilation 1, groups 1)",
            ));
        }
        let w = c.weight().reshape((c_out, c_in * k))?;
        Ok(Self {
            lin: FLinear::new(&w, c.bias(), opts.weights)?,
            k,
            stride: cfg.stride,
            pad: cfg.padding,
            c_in,
        })
    }

    fn c_out(&self) -> usize {
        self.lin.n_out
    }

    fn out_len(&self, l_in: usize) -> usize {
        (l_in + 2 * self.pad - self.k) / self.stride + 1
    }

    /// `x` (l_in, c_in) -> `y` (out_len, c_out); `col` is scratch. Returns the output length.
    fn forward(
        &self,
        pool: &Pool,
        x: &[f32],
        l_in: usize,
        col: &mut [f32],
        y: &mut [f32],
    ) -> usize {
        let l_out = self.out_len(l_in);
        if self.k == 1 && self.stride == 1 && self.pad == 0 {
            self.lin.forward(pool, &x[..l_in * self.c_in], l_in, y);
        } else {
            let col = &mut col[..l_out * self.c_in * self.k];
            im2col(
                x,
                l_in,
                self.c_in,
                self.k,
                self.stride,
                self.pad,
                l_out,
                col,
            );
            self.lin.forward(pool, col, l_out, y);
        }
        l_out
    }
}

/// `ConvTranspose1d(c, c, 4, stride 2, padding 1)` as two phases: output `2m` takes taps 3 and
/// 1 of inputs `m - 1` and `m`, output `2m + 1` taps 2 and 0 of inputs `m` and `m + 1`.
struct FUpsample {
    even: FLinear,
    odd: FLinear,
    c: usize,
}

impl FUpsample {
    fn from(u: &candle_nn::ConvTranspose1d, opts: &FastOptions) -> Result<Self> {
        let cfg = u.config();
        let (c_in, c_out, k) = u.weight().dims3()?;
        if (k, cfg.stride, cfg.padding, cfg.output_padding, cfg.dilation) != (4, 2, 1, 0, 1)
            || c_in != c_out
        {
            return Err(Error::config(
                "fast UNet: upsampling must be ConvTranspose1d(c, c, 4, stride 2, padding 1)",
            ));
        }
        let w = values(u.weight())?; // [ci][co][k]
        let c = c_in;
        let phase = |taps: [usize; 2]| {
            let mut m = vec![0f32; c * 2 * c];
            for o in 0..c {
                for ci in 0..c {
                    for (slot, &tap) in taps.iter().enumerate() {
                        m[o * 2 * c + ci * 2 + slot] = w[(ci * c + o) * k + tap];
                    }
                }
            }
            candle_core::Tensor::from_vec(m, (c, 2 * c), &candle_core::Device::Cpu)
        };
        Ok(Self {
            even: FLinear::new(&phase([3, 1])?, u.bias(), opts.weights)?,
            odd: FLinear::new(&phase([2, 0])?, u.bias(), opts.weights)?,
            c,
        })
    }

    /// `x` (l, c) -> `y` (2l, c). `col` and `tmp` are scratch.
    fn forward(
        &self,
        pool: &Pool,
        x: &[f32],
        l: usize,
        col: &mut [f32],
        tmp: &mut [f32],
        y: &mut [f32],
    ) -> usize {
        let c = self.c;
        for (lin, first) in [(&self.even, -1isize), (&self.odd, 0isize)] {
            // phase rows: [x[m + first], x[m + first + 1]] interleaved per channel
            let col = &mut col[..l * 2 * c];
            for m in 0..l {
                for slot in 0..2 {
                    let src = m as isize + first + slot as isize;
                    let row = &mut col[m * 2 * c..(m + 1) * 2 * c];
                    if src < 0 || src as usize >= l {
                        for ch in 0..c {
                            row[ch * 2 + slot] = 0.0;
                        }
                    } else {
                        let xr = &x[src as usize * c..(src as usize + 1) * c];
                        for (ch, v) in xr.iter().enumerate() {
                            row[ch * 2 + slot] = *v;
                        }
                    }
                }
            }
            let out = &mut tmp[..l * c];
            lin.forward(pool, col, l, out);
            let parity = usize::from(first == 0);
            for m in 0..l {
                y[(2 * m + parity) * c..(2 * m + parity + 1) * c]
                    .copy_from_slice(&out[m * c..(m + 1) * c]);
            }
        }
        2 * l
    }
}

/// GroupNorm over a token-major map (l, c): statistics per group of channels over all tokens.
struct FGroupNorm {
    w: Vec<f32>,
    b: Vec<f32>,
    groups: usize,
    eps: f32,
}

impl FGroupNorm {
    fn forward(&self, x: &mut [f32], l: usize) {
        let c = self.w.len();
        let per = c / self.groups;
        let x = &mut x[..l * c];
        for g in 0..self.groups {
            let chans = g * per..(g + 1) * per;
            let (mut sum, mut sq) = (0f64, 0f64);
            for row in x.chunks_exact(c) {
                for v in &row[chans.clone()] {
                    sum += *v as f64;
                    sq += (*v as f64) * (*v as f64);
                }
            }
            let n = (l * per) as f64;
            let mean = sum / n;
            let var = (sq / n - mean * mean).max(0.0);
            let inv = (1.0 / (var + self.eps as f64).sqrt()) as f32;
            let mean = mean as f32;
            for row in x.chunks_exact_mut(c) {
                for ch in chans.clone() {
                    row[ch] = (row[ch] - mean) * inv * self.w[ch] + self.b[ch];
                }
            }
        }
    }
}

/// `Conv1d -> GroupNorm -> Mish`.
struct FConvBlock {
    conv: FConv1d,
    norm: FGroupNorm,
}

impl FConvBlock {
    fn from(b: &Conv1dBlock, opts: &FastOptions) -> Result<Self> {
        Ok(Self {
            conv: FConv1d::from(&b.conv, opts)?,
            norm: FGroupNorm {
                w: values(&b.norm_weight)?,
                b: values(&b.norm_bias)?,
                groups: b.groups,
                eps: 1e-5,
            },
        })
    }

    fn forward(&self, pool: &Pool, x: &[f32], l: usize, col: &mut [f32], y: &mut [f32]) -> usize {
        let l_out = self.conv.forward(pool, x, l, col, y);
        self.norm.forward(y, l_out);
        kernels::mish(&mut y[..l_out * self.conv.c_out()]);
        l_out
    }
}

/// `ConditionalResidualBlock1D`.
pub struct FResBlock {
    block0: FConvBlock,
    block1: FConvBlock,
    cond_encoder: FLinear,
    residual: Option<FLinear>,
    predict_scale: bool,
}

impl FResBlock {
    pub(crate) fn from(b: &CondResBlock, opts: &FastOptions) -> Result<Self> {
        let residual = match &b.residual_conv {
            Some(c) => {
                let (o, i, _) = c.weight().dims3()?;
                Some(FLinear::new(
                    &c.weight().reshape((o, i))?,
                    c.bias(),
                    opts.weights,
                )?)
            }
            None => None,
        };
        Ok(Self {
            block0: FConvBlock::from(&b.block0, opts)?,
            block1: FConvBlock::from(&b.block1, opts)?,
            cond_encoder: FLinear::from(&b.cond_encoder, opts.weights)?,
            residual,
            predict_scale: b.predict_scale,
        })
    }

    fn c_out(&self) -> usize {
        self.block0.conv.c_out()
    }

    /// `x` (l, c_in) -> `y` (l, c_out); `mish_g` is Mish of the global condition.
    fn forward(
        &self,
        pool: &Pool,
        x: &[f32],
        l: usize,
        mish_g: &[f32],
        s: &mut UnetScratch,
        y: &mut [f32],
    ) {
        let c = self.c_out();
        let h = &mut s.h[..l * c];
        self.block0.forward(pool, x, l, &mut s.col, h);
        let film = &mut s.film[..self.cond_encoder.n_out];
        self.cond_encoder.forward(pool, mish_g, 1, film);
        for row in h.chunks_exact_mut(c) {
            if self.predict_scale {
                let (scale, bias) = film.split_at(c);
                for ((v, sc), b) in row.iter_mut().zip(scale).zip(bias) {
                    *v = *v * sc + b;
                }
            } else {
                row.iter_mut().zip(film.iter()).for_each(|(v, b)| *v += b);
            }
        }
        self.block1.forward(pool, h, l, &mut s.col, y);
        let y = &mut y[..l * c];
        match &self.residual {
            Some(r) => {
                let res = &mut s.res[..l * c];
                r.forward(pool, &x[..l * r.n_in], l, res);
                kernels::residual(y, res, c, None);
            }
            None => kernels::residual(y, &x[..l * c], c, None),
        }
    }
}

/// MUDP's Modulated Attention block over the horizon (see `model::mudp`).
pub struct FMudpBlock {
    block: FModBlock,
    time_emb: FLinear,
    obs_emb: FLinear,
    step_dim: usize,
}

impl FMudpBlock {
    pub(crate) fn new(
        block: &crate::nn::modulation::ModulatedBlock,
        time_emb: &crate::nn::Linear,
        obs_emb: &crate::nn::Linear,
        step_dim: usize,
        opts: &FastOptions,
    ) -> Result<Self> {
        let c = time_emb.weight.dim(0)?;
        let b = FModBlock::from(block, c, opts.weights)?;
        if b.cross().is_none() {
            return Err(Error::config(
                "MUDP block without cross-attention (its memory holds the time and obs tokens)",
            ));
        }
        Ok(Self {
            block: b,
            time_emb: FLinear::from(time_emb, opts.weights)?,
            obs_emb: FLinear::from(obs_emb, opts.weights)?,
            step_dim,
        })
    }

    fn c(&self) -> usize {
        self.time_emb.n_out
    }

    /// The memory `[time token, obs tokens]` with the obs rows' keys and values (once per
    /// chunk); row 0 is filled at every step.
    fn memory(&self, pool: &Pool, obs: Option<(&[f32], usize)>) -> MemoryKv {
        let c = self.c();
        let rows = 1 + obs.map_or(0, |o| o.1);
        let mut tokens = vec![0f32; rows * c];
        if let Some((o, to)) = obs {
            self.obs_emb.forward(pool, o, to, &mut tokens[c..]);
        }
        match self.block.cross() {
            Some(ca) => ca.memory_kv(pool, &tokens, rows),
            None => MemoryKv {
                kv: vec![],
                rows: 0,
            },
        }
    }

    /// `x` (l, c) in place: `block(x + pe, [time, obs], global) - pe`.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        pool: &Pool,
        x: &mut [f32],
        l: usize,
        pe: &[f32],
        global: &[f32],
        silu_g: &[f32],
        mem: &mut MemoryKv,
        s: &mut UnetScratch,
    ) -> Result<()> {
        let c = self.c();
        let x = &mut x[..l * c];
        x.iter_mut().zip(pe).for_each(|(v, p)| *v += p);
        let tok = &mut s.time_tok[..c];
        self.time_emb
            .forward(pool, &global[..self.step_dim], 1, tok);
        if let Some(ca) = self.block.cross() {
            ca.fill_kv(pool, tok, 1, &mut mem.kv);
        }
        let mods = &mut s.mods[..self.block.ada.width()];
        self.block.ada.forward(pool, silu_g, mods);
        self.block
            .forward(pool, x, l, c, mods, Some(mem), None, None, &mut s.attn)?;
        x.iter_mut().zip(pe).for_each(|(v, p)| *v -= p);
        Ok(())
    }
}

/// The second block of a stage.
pub enum FStage {
    Res(Box<FResBlock>),
    Mudp(Box<FMudpBlock>),
}

struct FDown {
    res: FResBlock,
    second: FStage,
    down: Option<FConv1d>,
}

struct FUp {
    res: FResBlock,
    second: FStage,
    up: Option<FUpsample>,
}

/// Scratch of one forward. Every buffer is sized for the longest length times the widest
/// map, which over-allocates the deep stages a little and keeps the sizing obvious.
pub(crate) struct UnetScratch {
    col: Vec<f32>,
    h: Vec<f32>,
    res: Vec<f32>,
    film: Vec<f32>,
    tmp: Vec<f32>,
    attn: Scratch,
    mods: Vec<f32>,
    time_tok: Vec<f32>,
}

/// Fast DP-UNet / MUDP trunk.
pub struct FastUnet {
    freqs: Vec<f32>,
    step_l1: FLinear,
    step_l2: FLinear,
    down: Vec<FDown>,
    mid: Vec<FResBlock>,
    up: Vec<FUp>,
    final_block: FConvBlock,
    final_conv: FLinear,
    global_cond_dim: usize,
    n_obs_steps: usize,
    input_dim: usize,
    pool: Pool,
}

impl FastUnet {
    pub fn from(m: &ConditionalUnet1D, opts: &FastOptions) -> Result<Self> {
        let p = opts.weights;
        let second = |b: &dyn StageBlock| b.fast(opts);
        let down = m
            .down
            .iter()
            .map(|s| {
                Ok(FDown {
                    res: FResBlock::from(&s.res, opts)?,
                    second: second(s.second.as_ref())?,
                    down: s
                        .down
                        .as_ref()
                        .map(|d| FConv1d::from(d, opts))
                        .transpose()?,
                })
            })
            .collect::<Result<_>>()?;
        let up =
            m.up.iter()
                .map(|s| {
                    Ok(FUp {
                        res: FResBlock::from(&s.res, opts)?,
                        second: second(s.second.as_ref())?,
                        up: s
                            .up
                            .as_ref()
                            .map(|u| FUpsample::from(&u.native, opts))
                            .transpose()?,
                    })
                })
                .collect::<Result<_>>()?;
        let (o, i, _) = m.final_conv.weight().dims3()?;
        Ok(Self {
            freqs: values(&m.step_encoder.emb.freqs)?,
            step_l1: FLinear::from(&m.step_encoder.l1, p)?,
            step_l2: FLinear::from(&m.step_encoder.l2, p)?,
            down,
            mid: m
                .mid
                .iter()
                .map(|b| FResBlock::from(b, opts))
                .collect::<Result<_>>()?,
            up,
            final_block: FConvBlock::from(&m.final_block, opts)?,
            final_conv: FLinear::new(
                &m.final_conv.weight().reshape((o, i))?,
                m.final_conv.bias(),
                p,
            )?,
            global_cond_dim: m.global_cond_dim,
            n_obs_steps: m.n_obs_steps,
            input_dim: o,
            pool: Pool::new(opts.threads).with_kernels(opts.kernels),
        })
    }

    fn step_dim(&self) -> usize {
        self.step_l2.n_out
    }

    fn res_blocks(&self) -> impl Iterator<Item = &FResBlock> {
        fn second(s: &FStage) -> Option<&FResBlock> {
            match s {
                FStage::Res(r) => Some(r),
                FStage::Mudp(_) => None,
            }
        }
        self.down
            .iter()
            .flat_map(|d| std::iter::once(&d.res).chain(second(&d.second)))
            .chain(self.mid.iter())
            .chain(
                self.up
                    .iter()
                    .flat_map(|u| std::iter::once(&u.res).chain(second(&u.second))),
            )
    }

    fn mudp_blocks(&self) -> impl Iterator<Item = &FMudpBlock> {
        fn mudp(s: &FStage) -> Option<&FMudpBlock> {
            match s {
                FStage::Mudp(b) => Some(b.as_ref()),
                FStage::Res(_) => None,
            }
        }
        self.down
            .iter()
            .filter_map(|d| mudp(&d.second))
            .chain(self.up.iter().filter_map(|u| mudp(&u.second)))
    }

    fn scratch(&self, l: usize) -> UnetScratch {
        let (mut c_max, mut ck_max, mut film) = (self.input_dim, 1, 0);
        let mut conv = |c: &FConv1d| {
            c_max = c_max.max(c.c_in).max(c.c_out());
            ck_max = ck_max.max(c.c_in * c.k);
        };
        for r in self.res_blocks() {
            conv(&r.block0.conv);
            conv(&r.block1.conv);
            film = film.max(r.cond_encoder.n_out);
        }
        for d in &self.down {
            if let Some(c) = &d.down {
                conv(c);
            }
        }
        conv(&self.final_block.conv);
        for u in &self.up {
            if let Some(up) = &u.up {
                ck_max = ck_max.max(2 * up.c);
            }
        }
        let (mut cm, mut hidden, mut mods) = (1, 1, 1);
        for b in self.mudp_blocks() {
            cm = cm.max(b.c());
            hidden = hidden.max(b.block.hidden());
            mods = mods.max(b.block.ada.width());
        }
        let map = 2 * l * c_max;
        UnetScratch {
            col: vec![0.0; l * ck_max],
            h: vec![0.0; map],
            res: vec![0.0; map],
            film: vec![0.0; film],
            tmp: vec![0.0; map],
            attn: Scratch::new(l, cm, hidden, l.max(1 + self.n_obs_steps)),
            mods: vec![0.0; mods],
            time_tok: vec![0.0; cm],
        }
    }
}

/// Buffers of one sequence length (allocated at the first step of a chunk).
struct Sized_ {
    l: usize,
    s: UnetScratch,
    a: Vec<f32>,
    b: Vec<f32>,
    skips: Vec<Vec<f32>>,
    /// Position codes of the MUDP blocks, in block order.
    pes: Vec<Vec<f32>>,
}

struct UnetSession<'a> {
    m: &'a FastUnet,
    global: Vec<f32>,
    mish_g: Vec<f32>,
    silu_g: Vec<f32>,
    temb: Vec<f32>,
    hidden: Vec<f32>,
    mems: Vec<MemoryKv>,
    bufs: Option<Sized_>,
}

impl FastModel for FastUnet {
    fn session<'a>(&'a self, cond: Option<&[f32]>) -> Result<Box<dyn FastSession + 'a>> {
        let dsed = self.step_dim();
        let mut global = vec![0f32; dsed + self.global_cond_dim];
        let obs = if self.global_cond_dim > 0 {
            let c = cond.ok_or_else(|| {
                Error::input("this UNet is conditioned on observations: cond is required")
            })?;
            if c.len() != self.global_cond_dim {
                return Err(Error::input(format!(
                    "cond has {} values, the UNet expects {} ({} obs steps)",
                    c.len(),
                    self.global_cond_dim,
                    self.n_obs_steps
                )));
            }
            global[dsed..].copy_from_slice(c);
            Some((c, self.n_obs_steps.max(1)))
        } else {
            None
        };
        let mems = self
            .mudp_blocks()
            .map(|b| b.memory(&self.pool, obs))
            .collect();
        let n = global.len();
        Ok(Box::new(UnetSession {
            m: self,
            global,
            mish_g: vec![0.0; n],
            silu_g: vec![0.0; n],
            temb: vec![0.0; dsed],
            hidden: vec![0.0; self.step_l1.n_out],
            mems,
            bufs: None,
        }))
    }

    fn threads(&self) -> usize {
        self.pool.threads()
    }
}

impl Sized_ {
    /// The buffers for length `l`, kept from the last step when the length is the same.
    fn ensure<'b>(slot: &'b mut Option<Self>, m: &FastUnet, l: usize) -> &'b mut Self {
        if slot.as_ref().map(|b| b.l) != Some(l) {
            let s = m.scratch(l);
            let map = s.h.len();
            let mut pes = vec![];
            let mut len = l;
            for d in &m.down {
                if let FStage::Mudp(b) = &d.second {
                    pes.push(crate::model::mudp::position_code_values(len, b.c()));
                }
                if d.down.is_some() {
                    len /= 2;
                }
            }
            for u in &m.up {
                if let FStage::Mudp(b) = &u.second {
                    pes.push(crate::model::mudp::position_code_values(len, b.c()));
                }
                if u.up.is_some() {
                    len *= 2;
                }
            }
            *slot = Some(Self {
                l,
                s,
                a: vec![0.0; map],
                b: vec![0.0; map],
                skips: m.down.iter().map(|_| vec![0.0; map]).collect(),
                pes,
            });
        }
        slot.as_mut().expect("allocated above")
    }
}

impl FastSession for UnetSession<'_> {
    fn forward(&mut self, sample: &[f32], t: f32, out: &mut [f32]) -> Result<()> {
        let m = self.m;
        let pool = &m.pool;
        let da = m.input_dim;
        let levels = m.down.iter().filter(|d| d.down.is_some()).count();
        let l = sample.len() / da.max(1);
        if l == 0 || l * da != sample.len() || !l.is_multiple_of(1 << levels) {
            return Err(Error::input(format!(
                "sample has {} values: the UNet needs a horizon x {da} trajectory whose length \
                 is divisible by {}",
                sample.len(),
                1 << levels
            )));
        }
        if out.len() != l * da {
            return Err(Error::input(format!(
                "output buffer has {} values, expected {}",
                out.len(),
                l * da
            )));
        }
        // the global condition: [step embedding, obs]
        let dsed = m.step_dim();
        super::transformer::time_embedding(&m.freqs, t, &mut self.temb);
        m.step_l1.forward(pool, &self.temb, 1, &mut self.hidden);
        kernels::mish(&mut self.hidden);
        m.step_l2
            .forward(pool, &self.hidden, 1, &mut self.global[..dsed]);
        self.mish_g.copy_from_slice(&self.global);
        kernels::mish(&mut self.mish_g);
        kernels::silu(&self.global, &mut self.silu_g);
        let (global, mish_g, silu_g) = (&self.global, &self.mish_g, &self.silu_g);
        let mems = &mut self.mems;
        let bufs = Sized_::ensure(&mut self.bufs, m, l);
        let Sized_ {
            s,
            a,
            b,
            skips,
            pes,
            ..
        } = bufs;
        let mut mudp_i = 0;
        let mut run_second = |st: &FStage,
                              x: &mut Vec<f32>,
                              y: &mut Vec<f32>,
                              len: usize,
                              s: &mut UnetScratch|
         -> Result<()> {
            match st {
                FStage::Res(r) => {
                    r.forward(pool, x, len, mish_g, s, y);
                    std::mem::swap(x, y);
                }
                FStage::Mudp(blk) => {
                    blk.forward(
                        pool,
                        x,
                        len,
                        &pes[mudp_i],
                        global,
                        silu_g,
                        &mut mems[mudp_i],
                        s,
                    )?;
                    mudp_i += 1;
                }
            }
            Ok(())
        };
        let (x, y) = (a, b);
        x[..l * da].copy_from_slice(sample);
        let mut len = l;
        let mut c = da;
        for (i, d) in m.down.iter().enumerate() {
            d.res.forward(pool, x, len, mish_g, s, y);
            std::mem::swap(x, y);
            c = d.res.c_out();
            run_second(&d.second, x, y, len, s)?;
            skips[i][..len * c].copy_from_slice(&x[..len * c]);
            if let Some(dn) = &d.down {
                len = dn.forward(pool, x, len, &mut s.col, y);
                std::mem::swap(x, y);
            }
        }
        for r in &m.mid {
            r.forward(pool, x, len, mish_g, s, y);
            std::mem::swap(x, y);
            c = r.c_out();
        }
        for (i, u) in m.up.iter().enumerate() {
            let skip = &skips[m.down.len() - 1 - i];
            let cs = c; // the skip has as many channels as the map here
            for t in 0..len {
                let row = &mut y[t * (c + cs)..(t + 1) * (c + cs)];
                row[..c].copy_from_slice(&x[t * c..(t + 1) * c]);
                row[c..].copy_from_slice(&skip[t * cs..(t + 1) * cs]);
            }
            std::mem::swap(x, y);
            u.res.forward(pool, x, len, mish_g, s, y);
            std::mem::swap(x, y);
            c = u.res.c_out();
            run_second(&u.second, x, y, len, s)?;
            if let Some(up) = &u.up {
                len = up.forward(pool, x, len, &mut s.col, &mut s.tmp, y);
                std::mem::swap(x, y);
            }
        }
        m.final_block.forward(pool, x, len, &mut s.col, y);
        m.final_conv
            .forward(pool, &y[..len * m.final_conv.n_in], len, out);
        Ok(())
    }
}
