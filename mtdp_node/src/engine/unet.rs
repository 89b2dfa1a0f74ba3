//! The UNet families on the engine: DP-UNet (diffusion_policy's `ConditionalUnet1D`) and MUDP
//! (the same trunk with a Modulated Attention block second in every down / up stage), forward
//! and backward stage by stage.
//!
//! Activations are channel-last, `(b, t, c)`: the sample `(b, horizon, action_dim)` is the
//! first stage's input as it is, and the last 1x1 convolution writes the prediction in the
//! same layout. Convolutions are im2col GEMMs ([`super::conv`]); GroupNorm, Mish and FiLM are
//! element-wise. Weight names are the checkpoint's (`model.down_modules.0.0.blocks.0.block.0`).

use super::block::ModulatedWidths;
use super::block::{self, modulated_block, sized, Block, BlockCtx, BlockScratch, BlockTape};
use super::conv::{Conv, ConvScratch, ConvTape};
use super::gemm::Isa;
use super::group_norm::{GroupNorm, GroupNormTape};
use super::ops::{self, Dense};
use super::params::Layout;
use super::transformer::Input;
use crate::model::dp_unet;
use crate::model::ModelConfig;
use crate::nn::modulation::Variant;
use crate::{Error, Result};

/// `Conv1d(k, pad k/2) -> GroupNorm -> Mish` (`block.0`, `block.1`).
#[derive(Clone, Debug)]
struct ConvBlock {
    conv: Conv,
    gn: GroupNorm,
}

#[derive(Clone, Debug, Default)]
struct ConvBlockTape {
    conv: ConvTape,
    pre: Vec<f32>,
    gn: GroupNormTape,
    /// GroupNorm's output (Mish's input).
    a: Vec<f32>,
    /// The block's output.
    h: Vec<f32>,
}

impl ConvBlock {
    fn new(
        l: &Layout,
        p: &str,
        c_in: usize,
        c_out: usize,
        k: usize,
        groups: usize,
    ) -> Result<Self> {
        Ok(Self {
            conv: Conv::new(l, &format!("{p}.block.0"), (c_in, c_out, k), 1, k / 2)?,
            gn: GroupNorm::new(l, &format!("{p}.block.1"), c_out, groups)?,
        })
    }

    fn forward(&self, isa: Isa, p: &[f32], x: &[f32], b: usize, t: usize, tp: &mut ConvBlockTape) {
        let n = b * t * self.conv.c_out;
        sized(&mut tp.pre, n);
        sized(&mut tp.a, n);
        sized(&mut tp.h, n);
        self.conv
            .forward(isa, p, x, b, t, &mut tp.pre, &mut tp.conv);
        self.gn.forward(p, &tp.pre, b, t, &mut tp.a, &mut tp.gn);
        ops::mish(&tp.a, &mut tp.h);
    }

    /// `dh` is consumed (overwritten); dx written, or added with `acc`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        tp: &ConvBlockTape,
        dh: &mut [f32],
        dx: Option<&mut [f32]>,
        acc: bool,
        g: &mut [f32],
        s: &mut Scratch,
    ) {
        ops::mish_backward(&tp.a, dh);
        sized(&mut s.dpre, dh.len());
        self.gn.backward(p, &tp.gn, dh, &mut s.dpre, false, g);
        let dpre = std::mem::take(&mut s.dpre);
        self.conv
            .backward(isa, &tp.conv, &dpre, dx, acc, g, &mut s.conv);
        s.dpre = dpre;
    }

    fn macs(&self, b: usize, t: usize) -> f64 {
        self.conv.macs(b, t)
    }
}

/// diffusion_policy's `ConditionalResidualBlock1D`.
#[derive(Clone, Debug)]
struct ResBlock {
    b0: ConvBlock,
    b1: ConvBlock,
    /// `cond_encoder.1` on Mish(global): scale and bias (or bias only) per channel.
    cond: Dense,
    residual: Option<Conv>,
    c_out: usize,
    predict_scale: bool,
}

#[derive(Clone, Debug, Default)]
struct ResTape {
    b0: ConvBlockTape,
    b1: ConvBlockTape,
    embed: Vec<f32>,
    film: Vec<f32>,
    res: ConvTape,
    b: usize,
    t: usize,
}

/// The backward's scratch of the whole network.
#[derive(Clone, Debug, Default)]
struct Scratch {
    conv: ConvScratch,
    block: BlockScratch,
    dpre: Vec<f32>,
    dfilm: Vec<f32>,
    dh0: Vec<f32>,
    dembed: Vec<f32>,
    dmemory: Vec<f32>,
    dtime: Vec<f32>,
}

impl ResBlock {
    #[allow(clippy::too_many_arguments)]
    fn new(
        l: &Layout,
        p: &str,
        c_in: usize,
        c_out: usize,
        cond_dim: usize,
        u: &dp_unet::Config,
    ) -> Result<Self> {
        let (k, groups) = (u.kernel_size, u.n_groups);
        let cond_out = if u.cond_predict_scale {
            2 * c_out
        } else {
            c_out
        };
        Ok(Self {
            b0: ConvBlock::new(l, &format!("{p}.blocks.0"), c_in, c_out, k, groups)?,
            b1: ConvBlock::new(l, &format!("{p}.blocks.1"), c_out, c_out, k, groups)?,
            cond: Dense::new(l, &format!("{p}.cond_encoder.1"), cond_dim, cond_out)?,
            residual: if c_in != c_out {
                Some(Conv::new(
                    l,
                    &format!("{p}.residual_conv"),
                    (c_in, c_out, 1),
                    1,
                    0,
                )?)
            } else {
                None
            },
            c_out,
            predict_scale: u.cond_predict_scale,
        })
    }

    /// `y` (b, t, c_out) from `x` (b, t, c_in) and `mg` = Mish(global) (b, cond_dim).
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        x: &[f32],
        mg: &[f32],
        b: usize,
        t: usize,
        y: &mut Vec<f32>,
        tp: &mut ResTape,
    ) {
        let c = self.c_out;
        tp.b = b;
        tp.t = t;
        self.b0.forward(isa, p, x, b, t, &mut tp.b0);
        sized(&mut tp.embed, b * self.cond.out);
        self.cond.forward(isa, p, mg, b, &mut tp.embed);
        sized(&mut tp.film, b * t * c);
        for bi in 0..b {
            let e = &tp.embed[bi * self.cond.out..(bi + 1) * self.cond.out];
            let (scale, bias) = if self.predict_scale {
                (Some(&e[..c]), &e[c..])
            } else {
                (None, e)
            };
            let r = bi * t * c..(bi + 1) * t * c;
            for (o, h) in tp.film[r.clone()]
                .chunks_exact_mut(c)
                .zip(tp.b0.h[r].chunks_exact(c))
            {
                match scale {
                    Some(s) => {
                        for j in 0..c {
                            o[j] = s[j] * h[j] + bias[j];
                        }
                    }
                    None => {
                        for j in 0..c {
                            o[j] = h[j] + bias[j];
                        }
                    }
                }
            }
        }
        let film = std::mem::take(&mut tp.film);
        self.b1.forward(isa, p, &film, b, t, &mut tp.b1);
        tp.film = film;
        sized(y, b * t * c);
        match &self.residual {
            Some(rc) => rc.forward(isa, p, x, b, t, y, &mut tp.res),
            None => y.copy_from_slice(&x[..b * t * c]),
        }
        y.iter_mut().zip(&tp.b1.h).for_each(|(y, h)| *y += h);
    }

    /// From `dy` (consumed): `dx` written (when asked for), `dmg` added into.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        tp: &ResTape,
        mg: &[f32],
        dy: &mut [f32],
        mut dx: Option<&mut [f32]>,
        dmg: &mut [f32],
        g: &mut [f32],
        s: &mut Scratch,
    ) {
        let (b, t, c) = (tp.b, tp.t, self.c_out);
        // the residual path first: it reads dy before b1's backward consumes it
        match (&self.residual, dx.as_deref_mut()) {
            (Some(rc), dx) => rc.backward(isa, &tp.res, dy, dx, false, g, &mut s.conv),
            (None, Some(dx)) => dx[..b * t * c].copy_from_slice(&dy[..b * t * c]),
            (None, None) => {}
        }
        let mut dfilm = std::mem::take(&mut s.dfilm);
        sized(&mut dfilm, b * t * c);
        self.b1
            .backward(isa, p, &tp.b1, dy, Some(&mut dfilm), false, g, s);
        // FiLM
        let mut dembed = std::mem::take(&mut s.dembed);
        dembed.clear();
        dembed.resize(b * self.cond.out, 0.0);
        let mut dh0 = std::mem::take(&mut s.dh0);
        sized(&mut dh0, b * t * c);
        for bi in 0..b {
            let e = &tp.embed[bi * self.cond.out..(bi + 1) * self.cond.out];
            let de = &mut dembed[bi * self.cond.out..(bi + 1) * self.cond.out];
            let r = bi * t * c..(bi + 1) * t * c;
            for ((d, h), dh) in dfilm[r.clone()]
                .chunks_exact(c)
                .zip(tp.b0.h[r.clone()].chunks_exact(c))
                .zip(dh0[r].chunks_exact_mut(c))
            {
                if self.predict_scale {
                    let (ds, db) = de.split_at_mut(c);
                    for j in 0..c {
                        ds[j] += d[j] * h[j];
                        db[j] += d[j];
                        dh[j] = d[j] * e[j];
                    }
                } else {
                    for j in 0..c {
                        de[j] += d[j];
                    }
                    dh.copy_from_slice(d);
                }
            }
        }
        self.cond
            .backward(isa, p, mg, &dembed, b, Some(dmg), true, g);
        self.b0.backward(isa, p, &tp.b0, &mut dh0, dx, true, g, s);
        s.dfilm = dfilm;
        s.dembed = dembed;
        s.dh0 = dh0;
    }

    fn macs(&self, b: usize, t: usize) -> f64 {
        self.b0.macs(b, t)
            + self.b1.macs(b, t)
            + (b * self.cond.inp * self.cond.out) as f64
            + self.residual.as_ref().map_or(0.0, |r| r.macs(b, t))
    }
}

/// MUDP's stage block: a Modulated Attention block over the horizon axis (`MudpBlock` of
/// `model::mudp`).
#[derive(Clone, Debug)]
struct MudpBlock {
    block: Block,
    time_emb: Dense,
    obs_emb: Dense,
    c: usize,
    heads: usize,
}

#[derive(Clone, Debug, Default)]
struct MudpTape {
    bt: BlockTape,
    memory: Vec<f32>,
    pe: Vec<f32>,
}

#[derive(Clone, Debug)]
enum Second {
    Res(Box<ResBlock>),
    Mudp(MudpBlock),
}

#[derive(Clone, Debug, Default)]
struct SecondTape {
    res: ResTape,
    mudp: MudpTape,
}

#[derive(Clone, Debug)]
struct Stage {
    res: ResBlock,
    second: Second,
    /// The down- or upsampling convolution after the stage.
    resample: Option<Conv>,
}

#[derive(Clone, Debug, Default)]
struct StageTape {
    /// The stage's input (up stages: `[x, skip]`).
    input: Vec<f32>,
    res: ResTape,
    second: SecondTape,
    /// The second block's output (a skip connection of the down stages).
    out: Vec<f32>,
    resample: ConvTape,
    t: usize,
}

/// The sizes of a UNet network.
#[derive(Clone, Copy, Debug)]
pub struct UnetDims {
    pub input_dim: usize,
    /// Flattened observation condition (n_obs_steps * obs_dim).
    pub global_cond_dim: usize,
    pub n_obs_steps: usize,
    /// The step embedding's width.
    pub step_dim: usize,
}

/// A UNet-family network over a flat parameter buffer.
#[derive(Clone, Debug)]
pub struct UnetNet {
    pub dims: UnetDims,
    step1: Dense,
    step2: Dense,
    down: Vec<Stage>,
    mid: Vec<ResBlock>,
    up: Vec<Stage>,
    fin: ConvBlock,
    fin_conv: Conv,
    mudp: bool,
}

/// Everything a forward keeps for its backward, and the backward's scratch.
#[derive(Clone, Debug, Default)]
pub struct UnetTape {
    b: usize,
    t: usize,
    temb: Vec<f32>,
    s1: Vec<f32>,
    s1m: Vec<f32>,
    tstep: Vec<f32>,
    global: Vec<f32>,
    /// Mish(global) (the FiLM encoders' input) and SiLU(global) (MUDP's modulation input).
    mg: Vec<f32>,
    sg: Vec<f32>,
    down: Vec<StageTape>,
    mid: Vec<ResTape>,
    up: Vec<StageTape>,
    fin_in: Vec<f32>,
    fin: ConvBlockTape,
    fin_conv: ConvTape,
    pub pred: Vec<f32>,
    /// The gradient of the condition input (b, To, obs_dim), when asked for.
    pub dcond: Vec<f32>,
    s: Scratch,
}

impl UnetNet {
    /// The network of `cfg` over the parameters of `layout` (names `model.*`), or `None` for a
    /// family that is not a UNet.
    pub fn new(cfg: &ModelConfig, layout: &Layout) -> Result<Option<Self>> {
        let (u, mudp) = match cfg {
            ModelConfig::DpUnet(u) => (u, None),
            ModelConfig::Mudp(m) => (&m.unet, Some(m)),
            _ => return Ok(None),
        };
        if u.down_dims.is_empty() {
            return Err(Error::config("dp_unet: down_dims must not be empty"));
        }
        let l = layout;
        let dsed = u.diffusion_step_embed_dim;
        let cond_dim = dsed + u.global_cond_dim;
        let obs_dim = u.global_cond_dim.checked_div(u.n_obs_steps).unwrap_or(0);
        let mut all = vec![u.input_dim];
        all.extend(&u.down_dims);
        let in_out: Vec<(usize, usize)> = all.windows(2).map(|w| (w[0], w[1])).collect();
        let second = |p: &str, c: usize| -> Result<Second> {
            Ok(match mudp {
                None => Second::Res(Box::new(ResBlock::new(l, p, c, c, cond_dim, u)?)),
                Some(m) => {
                    if m.n_head == 0 || !c.is_multiple_of(m.n_head) {
                        return Err(Error::config(format!(
                            "mudp: channel count {c} is not divisible by n_head {}",
                            m.n_head
                        )));
                    }
                    Second::Mudp(MudpBlock {
                        block: modulated_block(
                            l,
                            p,
                            ModulatedWidths {
                                n: c,
                                c_dim: cond_dim,
                                hidden: m.mlp_ratio * c,
                            },
                            Variant::MSelfAttention,
                            false,
                            false,
                        )?,
                        time_emb: Dense::new(l, &format!("{p}.cond_time_emb"), dsed, c)?,
                        obs_emb: Dense::new(l, &format!("{p}.cond_obs_emb"), obs_dim.max(1), c)?,
                        c,
                        heads: m.n_head,
                    })
                }
            })
        };
        let n = in_out.len();
        let mut down = vec![];
        for (i, &(di, do_)) in in_out.iter().enumerate() {
            let p = format!("model.down_modules.{i}");
            down.push(Stage {
                res: ResBlock::new(l, &format!("{p}.0"), di, do_, cond_dim, u)?,
                second: second(&format!("{p}.1"), do_)?,
                resample: if i + 1 < n {
                    Some(Conv::new(l, &format!("{p}.2.conv"), (do_, do_, 3), 2, 1)?)
                } else {
                    None
                },
            });
        }
        let mid_dim = *all.last().unwrap_or(&u.input_dim);
        let mid = (0..2)
            .map(|i| {
                ResBlock::new(
                    l,
                    &format!("model.mid_modules.{i}"),
                    mid_dim,
                    mid_dim,
                    cond_dim,
                    u,
                )
            })
            .collect::<Result<_>>()?;
        let mut up = vec![];
        for (i, &(di, do_)) in in_out[1..].iter().rev().enumerate() {
            let p = format!("model.up_modules.{i}");
            up.push(Stage {
                res: ResBlock::new(l, &format!("{p}.0"), 2 * do_, di, cond_dim, u)?,
                second: second(&format!("{p}.1"), di)?,
                resample: if i + 1 < n {
                    Some(Conv::up2(l, &format!("{p}.2.conv"), di, di)?)
                } else {
                    None
                },
            });
        }
        let start = u.down_dims[0];
        Ok(Some(Self {
            dims: UnetDims {
                input_dim: u.input_dim,
                global_cond_dim: u.global_cond_dim,
                n_obs_steps: u.n_obs_steps,
                step_dim: dsed,
            },
            step1: Dense::new(l, "model.diffusion_step_encoder.1", dsed, 4 * dsed)?,
            step2: Dense::new(l, "model.diffusion_step_encoder.3", 4 * dsed, dsed)?,
            down,
            mid,
            up,
            // diffusion_policy's final block has 8 groups whatever n_groups says
            fin: ConvBlock::new(l, "model.final_conv.0", start, start, u.kernel_size, 8)?,
            fin_conv: Conv::new(l, "model.final_conv.1", (start, u.input_dim, 1), 1, 0)?,
            mudp: mudp.is_some(),
        }))
    }

    fn cond_width(&self) -> usize {
        self.dims.step_dim + self.dims.global_cond_dim
    }

    /// MUDP's observation tokens in its memory (none without a global condition).
    fn obs_tokens(&self) -> usize {
        if self.dims.global_cond_dim > 0 {
            self.dims.n_obs_steps
        } else {
            0
        }
    }

    /// The horizon of a batch, from the sample's length.
    fn horizon(&self, inp: &Input) -> Result<usize> {
        let d = self.dims;
        let per = inp.b * d.input_dim;
        if per == 0 || !inp.sample.len().is_multiple_of(per) || inp.t.len() != inp.b {
            return Err(Error::input(format!(
                "fast engine: sample has {} values and t {}, expected b {} x horizon x {}",
                inp.sample.len(),
                inp.t.len(),
                inp.b,
                d.input_dim
            )));
        }
        let t = inp.sample.len() / per;
        let stages = self.down.iter().filter(|s| s.resample.is_some()).count();
        if !t.is_multiple_of(1 << stages) {
            return Err(Error::input(format!(
                "fast engine: horizon {t} is not divisible by 2^{stages} (the UNet's \
                 down-sampling stages)"
            )));
        }
        Ok(t)
    }

    /// Multiply-adds of the dense layers and convolutions of one forward at batch `b` and
    /// horizon `t` (x 2 for FLOPs; the backward costs twice the forward).
    pub fn forward_macs(&self, b: usize, t: usize) -> f64 {
        let dense = |x: &Dense, r: usize| (r * x.inp * x.out) as f64;
        let mut m = dense(&self.step1, b) + dense(&self.step2, b);
        let second = |s: &Second, t: usize| match s {
            Second::Res(r) => r.macs(b, t),
            Second::Mudp(mb) => {
                mb.block.macs(
                    b as f64,
                    (b * t) as f64,
                    (b * (1 + self.dims.n_obs_steps)) as f64,
                ) + dense(&mb.time_emb, b)
                    + dense(&mb.obs_emb, b * self.dims.n_obs_steps)
            }
        };
        let mut tl = t;
        for s in &self.down {
            m += s.res.macs(b, tl) + second(&s.second, tl);
            if let Some(c) = &s.resample {
                m += c.macs(b, tl);
                tl = c.t_out(tl);
            }
        }
        m += self.mid.iter().map(|r| r.macs(b, tl)).sum::<f64>();
        for s in &self.up {
            m += s.res.macs(b, tl) + second(&s.second, tl);
            if let Some(c) = &s.resample {
                m += c.macs(b, tl);
                tl = c.t_out(tl);
            }
        }
        m + self.fin.macs(b, tl) + self.fin_conv.macs(b, tl)
    }

    /// Forward of a batch; the prediction (b, horizon, input_dim) is left in `tape.pred`.
    pub fn forward(&self, isa: Isa, p: &[f32], inp: &Input, tape: &mut UnetTape) -> Result<()> {
        let d = self.dims;
        let b = inp.b;
        let t = self.horizon(inp)?;
        let cw = self.cond_width();
        let cond = match (d.global_cond_dim, inp.cond) {
            (0, _) => &[][..],
            (need, Some(c)) if c.len() == b * need => c,
            (need, _) => {
                return Err(Error::input(format!(
                    "fast engine: cond must hold {} values (b {b} x {need})",
                    b * need
                )))
            }
        };
        tape.b = b;
        tape.t = t;
        // --- global condition: [step encoder(t), flatten(cond)] ---
        let dsed = d.step_dim;
        sized(&mut tape.temb, b * dsed);
        ops::time_embedding(inp.t, dsed, &mut tape.temb);
        sized(&mut tape.s1, b * 4 * dsed);
        sized(&mut tape.s1m, b * 4 * dsed);
        sized(&mut tape.tstep, b * dsed);
        self.step1.forward(isa, p, &tape.temb, b, &mut tape.s1);
        ops::mish(&tape.s1, &mut tape.s1m);
        self.step2.forward(isa, p, &tape.s1m, b, &mut tape.tstep);
        sized(&mut tape.global, b * cw);
        for bi in 0..b {
            let row = &mut tape.global[bi * cw..(bi + 1) * cw];
            row[..dsed].copy_from_slice(&tape.tstep[bi * dsed..(bi + 1) * dsed]);
            row[dsed..]
                .copy_from_slice(&cond[bi * d.global_cond_dim..(bi + 1) * d.global_cond_dim]);
        }
        sized(&mut tape.mg, b * cw);
        ops::mish(&tape.global, &mut tape.mg);
        if self.mudp {
            sized(&mut tape.sg, b * cw);
            ops::silu(&tape.global, &mut tape.sg);
        }
        // --- down, mid, up ---
        tape.down.resize_with(self.down.len(), Default::default);
        tape.up.resize_with(self.up.len(), Default::default);
        tape.mid.resize_with(self.mid.len(), Default::default);
        let mut x = inp.sample.to_vec();
        let mut tl = t;
        let ctx = Ctx { isa, p, b, cond };
        for (stage, st) in self.down.iter().zip(tape.down.iter_mut()) {
            st.input.clear();
            st.input.extend_from_slice(&x);
            x = self.stage_forward(&ctx, stage, st, tl, &tape.mg, &tape.sg, &tape.global);
            tl = st.t_after(stage);
        }
        for (m, mt) in self.mid.iter().zip(tape.mid.iter_mut()) {
            let mut y = vec![];
            m.forward(isa, p, &x, &tape.mg, b, tl, &mut y, mt);
            x = y;
        }
        for (k, (stage, st)) in self.up.iter().zip(tape.up.iter_mut()).enumerate() {
            // the skip of the down stage at the same depth, counted from the bottom
            let skip = &tape.down[self.down.len() - 1 - k].out;
            let (cx, cs) = (x.len() / (b * tl), skip.len() / (b * tl));
            st.input.clear();
            for r in 0..b * tl {
                st.input.extend_from_slice(&x[r * cx..(r + 1) * cx]);
                st.input.extend_from_slice(&skip[r * cs..(r + 1) * cs]);
            }
            let input = std::mem::take(&mut st.input);
            x = self.stage_forward_from(
                &ctx,
                stage,
                st,
                &input,
                tl,
                &tape.mg,
                &tape.sg,
                &tape.global,
            );
            st.input = input;
            tl = st.t_after(stage);
        }
        tape.fin_in = x;
        self.fin.forward(isa, p, &tape.fin_in, b, tl, &mut tape.fin);
        sized(&mut tape.pred, b * tl * d.input_dim);
        self.fin_conv.forward(
            isa,
            p,
            &tape.fin.h,
            b,
            tl,
            &mut tape.pred,
            &mut tape.fin_conv,
        );
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn stage_forward(
        &self,
        ctx: &Ctx,
        stage: &Stage,
        st: &mut StageTape,
        t: usize,
        mg: &[f32],
        sg: &[f32],
        global: &[f32],
    ) -> Vec<f32> {
        let input = std::mem::take(&mut st.input);
        let y = self.stage_forward_from(ctx, stage, st, &input, t, mg, sg, global);
        st.input = input;
        y
    }

    /// One stage from `x` (b, t, c_in): res block, second block (output kept in `st.out`),
    /// resampling; returns the stage's output.
    #[allow(clippy::too_many_arguments)]
    fn stage_forward_from(
        &self,
        ctx: &Ctx,
        stage: &Stage,
        st: &mut StageTape,
        x: &[f32],
        t: usize,
        mg: &[f32],
        sg: &[f32],
        global: &[f32],
    ) -> Vec<f32> {
        let (isa, p, b) = (ctx.isa, ctx.p, ctx.b);
        st.t = t;
        let mut h = vec![];
        stage.res.forward(isa, p, x, mg, b, t, &mut h, &mut st.res);
        match &stage.second {
            Second::Res(r) => {
                r.forward(isa, p, &h, mg, b, t, &mut st.out, &mut st.second.res);
            }
            Second::Mudp(m) => {
                self.mudp_forward(ctx, m, &mut h, t, sg, global, &mut st.second.mudp);
                st.out = h;
            }
        }
        match &stage.resample {
            Some(c) => {
                let mut y = vec![0f32; b * c.t_out(t) * c.c_out];
                c.forward(isa, p, &st.out, b, t, &mut y, &mut st.resample);
                y
            }
            None => st.out.clone(),
        }
    }

    /// MUDP's block on `x` (b, t, c) in place.
    #[allow(clippy::too_many_arguments)]
    fn mudp_forward(
        &self,
        ctx: &Ctx,
        m: &MudpBlock,
        x: &mut [f32],
        t: usize,
        sg: &[f32],
        global: &[f32],
        mt: &mut MudpTape,
    ) {
        let (isa, p, b) = (ctx.isa, ctx.p, ctx.b);
        let d = self.dims;
        let (c, dsed, cw) = (m.c, d.step_dim, self.cond_width());
        let to = self.obs_tokens();
        let s = 1 + to;
        mt.pe = crate::model::mudp::position_code_values(t, c);
        for r in x.chunks_exact_mut(t * c) {
            r.iter_mut().zip(&mt.pe).for_each(|(x, q)| *x += q);
        }
        // memory: [cond_time_emb(step embedding), cond_obs_emb(obs tokens)]
        let mut tstep = vec![0f32; b * dsed];
        for bi in 0..b {
            tstep[bi * dsed..(bi + 1) * dsed].copy_from_slice(&global[bi * cw..bi * cw + dsed]);
        }
        let mut time_tok = vec![0f32; b * c];
        m.time_emb.forward(isa, p, &tstep, b, &mut time_tok);
        let mut obs_tok = vec![0f32; b * to * c];
        if to > 0 {
            m.obs_emb.forward(isa, p, ctx.cond, b * to, &mut obs_tok);
        }
        sized(&mut mt.memory, b * s * c);
        for bi in 0..b {
            let mem = &mut mt.memory[bi * s * c..(bi + 1) * s * c];
            mem[..c].copy_from_slice(&time_tok[bi * c..(bi + 1) * c]);
            mem[c..].copy_from_slice(&obs_tok[bi * to * c..(bi + 1) * to * c]);
        }
        let bctx = m.ctx(false);
        let mut scratch = vec![];
        let memory = std::mem::take(&mut mt.memory);
        block::forward(
            &bctx,
            isa,
            p,
            &m.block,
            &mut mt.bt,
            x,
            (b, t, s),
            &memory,
            sg,
            None,
            &mut scratch,
        );
        mt.memory = memory;
        for r in x.chunks_exact_mut(t * c) {
            r.iter_mut().zip(&mt.pe).for_each(|(x, q)| *x -= q);
        }
    }

    /// Backward from `dpred` (b, horizon, input_dim) after [`Self::forward`] on the same tape:
    /// adds every parameter's gradient into `g`; with `want_dcond` also leaves d(cond) in
    /// `tape.dcond`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        inp: &Input,
        dpred: &[f32],
        g: &mut [f32],
        tape: &mut UnetTape,
        want_dcond: bool,
    ) -> Result<()> {
        let d = self.dims;
        let b = tape.b;
        if inp.b != b || dpred.len() != tape.pred.len() {
            return Err(Error::input(
                "fast engine: backward called with another batch than the forward",
            ));
        }
        let cw = self.cond_width();
        let cond = if d.global_cond_dim > 0 {
            inp.cond.unwrap_or(&[])
        } else {
            &[]
        };
        let mut s = std::mem::take(&mut tape.s);
        let dsed = d.step_dim;
        let mut dmg = vec![0f32; b * cw];
        let mut dsg = vec![0f32; b * cw];
        let mut dcond_obs = vec![0f32; cond.len()];
        // MUDP's time tokens add into the step embedding's gradient
        s.dtime.clear();
        s.dtime.resize(b * dsed, 0.0);
        // --- output ---
        let tl_out = tape.pred.len() / (b * d.input_dim);
        let c0 = self.fin.conv.c_out;
        let mut dh = vec![0f32; b * tl_out * c0];
        self.fin_conv.backward(
            isa,
            &tape.fin_conv,
            dpred,
            Some(&mut dh),
            false,
            g,
            &mut s.conv,
        );
        let mut dx = vec![0f32; b * tl_out * c0];
        self.fin
            .backward(isa, p, &tape.fin, &mut dh, Some(&mut dx), false, g, &mut s);
        let ctx = Ctx { isa, p, b, cond };
        let mut acc = Grads {
            dmg: &mut dmg,
            dsg: &mut dsg,
            dcond_obs: &mut dcond_obs,
            g,
        };
        // --- up stages, last first; d(skip) per down stage ---
        let nd = self.down.len();
        let mut dskips: Vec<Vec<f32>> = vec![vec![]; nd];
        for (k, (stage, st)) in self.up.iter().zip(tape.up.iter()).enumerate().rev() {
            let din = self.stage_backward(&ctx, stage, st, tape, dx, None, &mut acc, &mut s, true);
            // split d[x, skip]
            let rows = b * st.t;
            let skip_c = tape.down[nd - 1 - k].out.len() / rows;
            let cx = din.len() / rows - skip_c;
            let mut dxx = Vec::with_capacity(rows * cx);
            let mut dsk = Vec::with_capacity(rows * skip_c);
            for row in din.chunks_exact(cx + skip_c) {
                dxx.extend_from_slice(&row[..cx]);
                dsk.extend_from_slice(&row[cx..]);
            }
            dskips[nd - 1 - k] = dsk;
            dx = dxx;
        }
        // --- mid, last first ---
        for (m, mt) in self.mid.iter().zip(tape.mid.iter()).rev() {
            let mut din = vec![0f32; dx.len()];
            m.backward(
                isa,
                p,
                mt,
                &tape.mg,
                &mut dx,
                Some(&mut din),
                acc.dmg,
                acc.g,
                &mut s,
            );
            dx = din;
        }
        // --- down stages, last first ---
        for (i, (stage, st)) in self.down.iter().zip(tape.down.iter()).enumerate().rev() {
            let dsk = std::mem::take(&mut dskips[i]);
            let skip = (!dsk.is_empty()).then_some(&dsk[..]);
            dx = self.stage_backward(&ctx, stage, st, tape, dx, skip, &mut acc, &mut s, i > 0);
        }
        // --- global condition ---
        ops::mish_backward(&tape.global, &mut dmg);
        if self.mudp {
            ops::silu_backward(&tape.global, &mut dsg);
            dmg.iter_mut().zip(&dsg).for_each(|(a, b)| *a += b);
        }
        let mut dtstep = std::mem::take(&mut s.dtime);
        for (bi, o) in dtstep.chunks_exact_mut(dsed).enumerate() {
            o.iter_mut()
                .zip(&dmg[bi * cw..bi * cw + dsed])
                .for_each(|(o, a)| *o += a);
        }
        let mut ds1 = vec![0f32; b * 4 * dsed];
        self.step2
            .backward(isa, p, &tape.s1m, &dtstep, b, Some(&mut ds1), false, g);
        ops::mish_backward(&tape.s1, &mut ds1);
        self.step1
            .backward(isa, p, &tape.temb, &ds1, b, None, false, g);
        s.dtime = dtstep;
        if want_dcond {
            let gd = d.global_cond_dim;
            tape.dcond.clear();
            tape.dcond.resize(b * gd, 0.0);
            for (bi, o) in tape.dcond.chunks_exact_mut(gd.max(1)).enumerate().take(b) {
                o.iter_mut()
                    .zip(&dmg[bi * cw + dsed..(bi + 1) * cw])
                    .for_each(|(o, a)| *o = *a);
            }
            tape.dcond
                .iter_mut()
                .zip(&dcond_obs)
                .for_each(|(o, a)| *o += a);
        }
        tape.s = s;
        Ok(())
    }

    /// One stage's backward from the gradient of its output (after resampling), plus the
    /// gradient of its skip connection (down stages); returns the gradient of its input
    /// (empty when `want_dx` is false).
    #[allow(clippy::too_many_arguments)]
    fn stage_backward(
        &self,
        ctx: &Ctx,
        stage: &Stage,
        st: &StageTape,
        tape: &UnetTape,
        dout: Vec<f32>,
        dskip: Option<&[f32]>,
        acc: &mut Grads,
        s: &mut Scratch,
        want_dx: bool,
    ) -> Vec<f32> {
        let (isa, p) = (ctx.isa, ctx.p);
        let mut dh = match &stage.resample {
            Some(c) => {
                let mut v = vec![0f32; st.out.len()];
                c.backward(
                    isa,
                    &st.resample,
                    &dout,
                    Some(&mut v),
                    false,
                    acc.g,
                    &mut s.conv,
                );
                v
            }
            None => dout,
        };
        if let Some(dsk) = dskip {
            dh.iter_mut().zip(dsk).for_each(|(a, b)| *a += b);
        }
        let mut dres = match &stage.second {
            Second::Res(r) => {
                let mut v = vec![0f32; st.out.len()];
                r.backward(
                    isa,
                    p,
                    &st.second.res,
                    &tape.mg,
                    &mut dh,
                    Some(&mut v),
                    acc.dmg,
                    acc.g,
                    s,
                );
                v
            }
            Second::Mudp(m) => {
                self.mudp_backward(ctx, m, &st.second.mudp, &mut dh, st.t, tape, acc, s);
                dh
            }
        };
        let mut dx = if want_dx {
            vec![0f32; st.input.len()]
        } else {
            vec![]
        };
        stage.res.backward(
            isa,
            p,
            &st.res,
            &tape.mg,
            &mut dres,
            want_dx.then_some(&mut dx[..]),
            acc.dmg,
            acc.g,
            s,
        );
        dx
    }

    /// MUDP's block backward: `dx` (b, t, c) in place.
    #[allow(clippy::too_many_arguments)]
    fn mudp_backward(
        &self,
        ctx: &Ctx,
        m: &MudpBlock,
        mt: &MudpTape,
        dx: &mut [f32],
        t: usize,
        tape: &UnetTape,
        acc: &mut Grads,
        s: &mut Scratch,
    ) {
        let (sg, global, g) = (&tape.sg[..], &tape.global[..], &mut *acc.g);
        let (isa, p, b) = (ctx.isa, ctx.p, ctx.b);
        let d = self.dims;
        let (c, dsed, cw) = (m.c, d.step_dim, self.cond_width());
        let to = self.obs_tokens();
        let sm = 1 + to;
        let mut dmemory = std::mem::take(&mut s.dmemory);
        dmemory.clear();
        dmemory.resize(b * sm * c, 0.0);
        block::backward(
            &m.ctx(true),
            isa,
            p,
            &m.block,
            &mt.bt,
            dx,
            (b, t, sm),
            &mt.memory,
            sg,
            &mut dmemory,
            acc.dsg,
            g,
            &mut s.block,
        );
        // memory tokens -> their embeddings
        let mut dtime = vec![0f32; b * c];
        let mut dobs = vec![0f32; b * to * c];
        for bi in 0..b {
            let mem = &dmemory[bi * sm * c..(bi + 1) * sm * c];
            dtime[bi * c..(bi + 1) * c].copy_from_slice(&mem[..c]);
            dobs[bi * to * c..(bi + 1) * to * c].copy_from_slice(&mem[c..]);
        }
        let mut tstep = vec![0f32; b * dsed];
        for bi in 0..b {
            tstep[bi * dsed..(bi + 1) * dsed].copy_from_slice(&global[bi * cw..bi * cw + dsed]);
        }
        m.time_emb
            .backward(isa, p, &tstep, &dtime, b, Some(&mut s.dtime), true, g);
        if to > 0 {
            m.obs_emb.backward(
                isa,
                p,
                ctx.cond,
                &dobs,
                b * to,
                Some(acc.dcond_obs),
                true,
                g,
            );
        }
        s.dmemory = dmemory;
    }
}

impl MudpBlock {
    fn ctx(&self, train: bool) -> BlockCtx<'static> {
        BlockCtx {
            n: self.c,
            heads: self.heads,
            p_drop: 0.0,
            causal: None,
            memory_mask: None,
            train,
        }
    }
}

/// What every stage of one pass shares.
struct Ctx<'a> {
    isa: Isa,
    p: &'a [f32],
    b: usize,
    /// The observation condition (b, To, obs_dim), empty without one.
    cond: &'a [f32],
}

/// The gradients a backward accumulates: d Mish(global), d SiLU(global), d(cond) through
/// MUDP's observation tokens, and the parameters'.
struct Grads<'a> {
    dmg: &'a mut [f32],
    dsg: &'a mut [f32],
    dcond_obs: &'a mut [f32],
    g: &'a mut [f32],
}

impl StageTape {
    /// The time length after the stage's resampling.
    fn t_after(&self, stage: &Stage) -> usize {
        stage.resample.as_ref().map_or(self.t, |c| c.t_out(self.t))
    }
}
