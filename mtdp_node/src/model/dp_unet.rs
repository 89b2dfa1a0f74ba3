//! DP-UNet: diffusion_policy's `ConditionalUnet1D`.

use candle_core::{Module, Tensor};
use candle_nn::{
    Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig, GroupNorm, VarBuilder,
};
use serde::{Deserialize, Serialize};

use crate::nn::embedding::SinusoidalPosEmb;
use crate::nn::{mish, Linear};
use crate::Result;

/// Arguments of `ConditionalUnet1D.__init__`, same names (plus the number of obs steps that
/// make up `global_cond_dim`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Config {
    pub input_dim: usize,
    /// Per-timestep local condition size: kept for the format of diffusion_policy's argument
    /// list; only 0 (none) is supported (obs_as_global_cond).
    #[serde(default)]
    pub local_cond_dim: usize,
    /// Flattened observation condition: n_obs_steps * per-step feature size.
    pub global_cond_dim: usize,
    pub n_obs_steps: usize,
    #[serde(default = "d_step")]
    pub diffusion_step_embed_dim: usize,
    #[serde(default = "d_down")]
    pub down_dims: Vec<usize>,
    #[serde(default = "d_kernel")]
    pub kernel_size: usize,
    #[serde(default = "d_groups")]
    pub n_groups: usize,
    #[serde(default = "d_true")]
    pub cond_predict_scale: bool,
}

fn d_step() -> usize {
    128
}
fn d_down() -> Vec<usize> {
    vec![512, 1024, 2048]
}
fn d_kernel() -> usize {
    5
}
fn d_groups() -> usize {
    8
}
fn d_true() -> bool {
    true
}

/// `conv`'s map on `x` (B, C, L), computed as a height-1 2-D convolution.
///
/// candle-core 0.11.1's 1-D convolution returns wrong kernel gradients for batches of more than
/// one sequence (its backward convolves with a non-contiguous kernel; the 2-D path gets the
/// same gradient right), so every convolution of the UNets goes through `conv2d`: the same
/// forward, and gradients that `tests/engine_grad.rs` checks against the training engine's.
pub(crate) fn conv1d(conv: &Conv1d, x: &Tensor) -> Result<Tensor> {
    let cfg = conv.config();
    conv1d_raw(x, conv.weight(), conv.bias(), cfg.padding, cfg.stride)
}

/// `x` (B, C_in, L) convolved with `w` (C_out, C_in, K) through `conv2d` (see [`conv1d`]).
fn conv1d_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    let x = if padding > 0 {
        x.pad_with_zeros(2, padding, padding)?
    } else {
        x.clone()
    };
    // only the positions the strided windows reach: candle's 2-D backward sizes the input
    // gradient from the height alone and would miss a trailing column no window covers
    let (l, k) = (x.dim(2)?, w.dim(2)?);
    let used = (l - k) / stride * stride + k;
    let x = if used < l { x.narrow(2, 0, used)? } else { x };
    let y = x
        .unsqueeze(2)?
        .conv2d(&w.unsqueeze(2)?, 0, stride, 1, 1)?
        .squeeze(2)?;
    Ok(match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1))?)?,
        None => y,
    })
}

/// `Conv1d(k, pad k/2) -> GroupNorm -> Mish` (`block.0`, `block.1`).
#[derive(Clone, Debug)]
pub(crate) struct Conv1dBlock {
    pub(crate) conv: Conv1d,
    norm: GroupNorm,
    /// The GroupNorm's affine weight and bias (candle's `GroupNorm` keeps them private) and
    /// group count, for the fast path.
    pub(crate) norm_weight: Tensor,
    pub(crate) norm_bias: Tensor,
    pub(crate) groups: usize,
}

impl Conv1dBlock {
    pub(crate) fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        groups: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cfg = Conv1dConfig {
            padding: k / 2,
            ..Default::default()
        };
        let nvb = vb.pp("block.1");
        let norm_weight = nvb.get_with_hints(c_out, "weight", candle_nn::Init::Const(1.0))?;
        let norm_bias = nvb.get_with_hints(c_out, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            conv: candle_nn::conv1d(c_in, c_out, k, cfg, vb.pp("block.0"))?,
            norm: GroupNorm::new(norm_weight.clone(), norm_bias.clone(), c_out, groups, 1e-5)?,
            norm_weight,
            norm_bias,
            groups,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        mish(&self.norm.forward(&conv1d(&self.conv, x)?)?)
    }
}

/// diffusion_policy's `ConditionalResidualBlock1D`: two conv blocks with FiLM from the global
/// condition in between (`scale * x + bias`, or `x + bias`), 1x1 residual conv if channels change.
#[derive(Clone, Debug)]
pub(crate) struct CondResBlock {
    pub(crate) block0: Conv1dBlock,
    pub(crate) block1: Conv1dBlock,
    pub(crate) cond_encoder: Linear,
    pub(crate) residual_conv: Option<Conv1d>,
    c_out: usize,
    pub(crate) predict_scale: bool,
}

impl CondResBlock {
    pub(crate) fn new(
        c_in: usize,
        c_out: usize,
        cond_dim: usize,
        k: usize,
        groups: usize,
        predict_scale: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cond_channels = if predict_scale { 2 * c_out } else { c_out };
        Ok(Self {
            block0: Conv1dBlock::new(c_in, c_out, k, groups, vb.pp("blocks.0"))?,
            block1: Conv1dBlock::new(c_out, c_out, k, groups, vb.pp("blocks.1"))?,
            cond_encoder: Linear::new(cond_dim, cond_channels, vb.pp("cond_encoder.1"))?,
            residual_conv: if c_in != c_out {
                Some(candle_nn::conv1d(
                    c_in,
                    c_out,
                    1,
                    Default::default(),
                    vb.pp("residual_conv"),
                )?)
            } else {
                None
            },
            c_out,
            predict_scale,
        })
    }

    /// `x` (B, C_in, T), `cond` (B, cond_dim) -> (B, C_out, T).
    pub(crate) fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let out = self.block0.forward(x)?;
        let embed = self.cond_encoder.forward(&mish(cond)?)?;
        let out = if self.predict_scale {
            let scale = embed.narrow(1, 0, self.c_out)?.unsqueeze(2)?;
            let bias = embed.narrow(1, self.c_out, self.c_out)?.unsqueeze(2)?;
            out.broadcast_mul(&scale)?.broadcast_add(&bias)?
        } else {
            out.broadcast_add(&embed.unsqueeze(2)?)?
        };
        let out = self.block1.forward(&out)?;
        let res = match &self.residual_conv {
            Some(c) => conv1d(c, x)?,
            None => x.clone(),
        };
        Ok((out + res)?)
    }
}

/// `Conv1d(dim, dim, 3, stride 2, pad 1)` (`conv`).
pub(crate) fn downsample(dim: usize, vb: VarBuilder) -> Result<Conv1d> {
    let cfg = Conv1dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    Ok(candle_nn::conv1d(dim, dim, 3, cfg, vb.pp("conv"))?)
}

/// `ConvTranspose1d(dim, dim, 4, stride 2, pad 1)` (`conv`).
///
/// candle has no backward pass for transposed convolutions, so while training the same map is
/// computed as zero insertion + padding + an ordinary convolution with the flipped, transposed
/// kernel (equal to the native op; a unit test checks it).
#[derive(Clone, Debug)]
pub(crate) struct Upsample {
    pub(crate) native: ConvTranspose1d,
}

impl Upsample {
    const K: usize = 4;
    const STRIDE: usize = 2;
    const PAD: usize = 1;

    pub(crate) fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = ConvTranspose1dConfig {
            padding: Self::PAD,
            stride: Self::STRIDE,
            ..Default::default()
        };
        Ok(Self {
            native: candle_nn::conv_transpose1d(dim, dim, Self::K, cfg, vb.pp("conv"))?,
        })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            return Ok(self.native.forward(x)?);
        }
        let (b, c, l) = x.dims3()?;
        let s = Self::STRIDE;
        // zero insertion: (B, C, L) -> (B, C, (L-1)*s + 1)
        let z = Tensor::zeros((b, c, l, s - 1), x.dtype(), x.device())?;
        let up = Tensor::cat(&[&x.unsqueeze(3)?, &z], 3)?
            .reshape((b, c, l * s))?
            .narrow(2, 0, (l - 1) * s + 1)?;
        let pad = Self::K - 1 - Self::PAD;
        let up = up.pad_with_zeros(2, pad, pad)?;
        // kernel (C_in, C_out, K) -> (C_out, C_in, K) flipped along K
        let w = self.native.weight();
        let flip = Tensor::new((0..Self::K as u32).rev().collect::<Vec<_>>(), x.device())?;
        let w = w.transpose(0, 1)?.contiguous()?.index_select(&flip, 2)?;
        conv1d_raw(&up, &w, self.native.bias(), 0, 1)
    }
}

/// The step encoder: `SinusoidalPosEmb(d) -> Linear(d, 4d) -> Mish -> Linear(4d, d)`
/// (`diffusion_step_encoder.1`, `.3`).
#[derive(Clone, Debug)]
pub(crate) struct StepEncoder {
    pub(crate) emb: SinusoidalPosEmb,
    pub(crate) l1: Linear,
    pub(crate) l2: Linear,
}

impl StepEncoder {
    pub(crate) fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            emb: SinusoidalPosEmb::new(d, vb.device())?,
            l1: Linear::new(d, 4 * d, vb.pp("1"))?,
            l2: Linear::new(4 * d, d, vb.pp("3"))?,
        })
    }

    pub(crate) fn forward(&self, t: &Tensor) -> Result<Tensor> {
        self.l2
            .forward(&mish(&self.l1.forward(&self.emb.forward(t)?)?)?)
    }
}

/// The second block of a down / up stage: a conditional residual block (DP-UNet) or, in MUDP,
/// a Modulated Attention block over the horizon axis.
pub(crate) trait StageBlock: Send + Sync {
    /// `x` (B, C, T), `global` (B, cond_dim), `t` (B,) the timesteps, `obs` (B, To, Dc).
    fn forward(
        &self,
        x: &Tensor,
        global: &Tensor,
        t: &Tensor,
        obs: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor>;

    /// The block's copy for the batch-1 fast path.
    fn fast(&self, opts: &crate::fast::FastOptions) -> Result<crate::fast::unet::FStage>;
}

impl StageBlock for CondResBlock {
    fn forward(
        &self,
        x: &Tensor,
        global: &Tensor,
        _t: &Tensor,
        _obs: Option<&Tensor>,
        _train: bool,
    ) -> Result<Tensor> {
        CondResBlock::forward(self, x, global)
    }

    fn fast(&self, opts: &crate::fast::FastOptions) -> Result<crate::fast::unet::FStage> {
        Ok(crate::fast::unet::FStage::Res(Box::new(
            crate::fast::unet::FResBlock::from(self, opts)?,
        )))
    }
}

pub(crate) struct DownStage {
    pub(crate) res: CondResBlock,
    pub(crate) second: Box<dyn StageBlock>,
    pub(crate) down: Option<Conv1d>,
}

pub(crate) struct UpStage {
    pub(crate) res: CondResBlock,
    pub(crate) second: Box<dyn StageBlock>,
    pub(crate) up: Option<Upsample>,
}

/// Builds the block that sits second in a stage, given (channels, cond_dim, its VarBuilder).
pub(crate) type SecondBlockFn<'a> =
    dyn Fn(usize, usize, VarBuilder) -> Result<Box<dyn StageBlock>> + 'a;

/// diffusion_policy's `ConditionalUnet1D`. With a custom second-block builder it is MUDP's trunk.
pub struct ConditionalUnet1D {
    pub(crate) step_encoder: StepEncoder,
    pub(crate) down: Vec<DownStage>,
    pub(crate) mid: Vec<CondResBlock>,
    pub(crate) up: Vec<UpStage>,
    pub(crate) final_block: Conv1dBlock,
    pub(crate) final_conv: Conv1d,
    pub(crate) n_obs_steps: usize,
    pub(crate) global_cond_dim: usize,
}

impl ConditionalUnet1D {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (k, g, ps) = (cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale);
        let res_second =
            move |c: usize, cond_dim: usize, vb: VarBuilder| -> Result<Box<dyn StageBlock>> {
                Ok(Box::new(CondResBlock::new(c, c, cond_dim, k, g, ps, vb)?))
            };
        Self::with_second_blocks(cfg, vb, &res_second)
    }

    pub(crate) fn with_second_blocks(
        cfg: &Config,
        vb: VarBuilder,
        second: &SecondBlockFn,
    ) -> Result<Self> {
        if cfg.down_dims.is_empty() {
            return Err(crate::Error::config("dp_unet: down_dims must not be empty"));
        }
        if cfg.local_cond_dim != 0 {
            return Err(crate::Error::config(format!(
                "dp_unet: local_cond_dim {} is not supported: only a global observation \
                 condition (set local_cond_dim: 0)",
                cfg.local_cond_dim
            )));
        }
        for &d in &cfg.down_dims {
            if d % cfg.n_groups != 0 {
                return Err(crate::Error::config(format!(
                    "dp_unet: channel count {d} is not divisible by n_groups {}",
                    cfg.n_groups
                )));
            }
        }
        let (k, g, ps) = (cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale);
        let dsed = cfg.diffusion_step_embed_dim;
        let cond_dim = dsed + cfg.global_cond_dim;
        let mut all_dims = vec![cfg.input_dim];
        all_dims.extend(&cfg.down_dims);
        let in_out: Vec<(usize, usize)> = all_dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n_res = in_out.len();
        let start_dim = cfg.down_dims[0];

        let mut down = vec![];
        for (i, &(d_in, d_out)) in in_out.iter().enumerate() {
            let svb = vb.pp(format!("down_modules.{i}"));
            let is_last = i + 1 >= n_res;
            down.push(DownStage {
                res: CondResBlock::new(d_in, d_out, cond_dim, k, g, ps, svb.pp("0"))?,
                second: second(d_out, cond_dim, svb.pp("1"))?,
                down: if is_last {
                    None
                } else {
                    Some(downsample(d_out, svb.pp("2"))?)
                },
            });
        }
        let mid_dim = *all_dims.last().expect("non-empty");
        let mid = (0..2)
            .map(|i| {
                CondResBlock::new(
                    mid_dim,
                    mid_dim,
                    cond_dim,
                    k,
                    g,
                    ps,
                    vb.pp(format!("mid_modules.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        let mut up = vec![];
        for (i, &(d_in, d_out)) in in_out[1..].iter().rev().enumerate() {
            let svb = vb.pp(format!("up_modules.{i}"));
            let is_last = i + 1 >= n_res;
            up.push(UpStage {
                res: CondResBlock::new(2 * d_out, d_in, cond_dim, k, g, ps, svb.pp("0"))?,
                second: second(d_in, cond_dim, svb.pp("1"))?,
                up: if is_last {
                    None
                } else {
                    Some(Upsample::new(d_in, svb.pp("2"))?)
                },
            });
        }
        Ok(Self {
            step_encoder: StepEncoder::new(dsed, vb.pp("diffusion_step_encoder"))?,
            down,
            mid,
            up,
            // diffusion_policy builds the final block with Conv1dBlock's default of 8 groups,
            // whatever n_groups says; checkpoints depend on it.
            final_block: Conv1dBlock::new(start_dim, start_dim, k, 8, vb.pp("final_conv.0"))?,
            final_conv: candle_nn::conv1d(
                start_dim,
                cfg.input_dim,
                1,
                Default::default(),
                vb.pp("final_conv.1"),
            )?,
            n_obs_steps: cfg.n_obs_steps,
            global_cond_dim: cfg.global_cond_dim,
        })
    }

    /// The forward pass (MUDP's too: its trunk is this network with other second blocks).
    pub(crate) fn forward_trunk(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let b = sample.dim(0)?;
        let t = super::timesteps_f32(timestep, b)?;
        let mut global = self.step_encoder.forward(&t)?;
        if self.global_cond_dim > 0 {
            let c = cond.ok_or_else(|| {
                crate::Error::input("this UNet is conditioned on observations: cond is required")
            })?;
            let flat = c.reshape((b, ()))?;
            if flat.dim(1)? != self.global_cond_dim {
                return Err(crate::Error::input(format!(
                    "cond has {} features per sample, the UNet expects {} ({} obs steps)",
                    flat.dim(1)?,
                    self.global_cond_dim,
                    self.n_obs_steps
                )));
            }
            global = Tensor::cat(&[global, flat], 1)?;
        }
        let mut x = sample.transpose(1, 2)?.contiguous()?;
        let mut skips = vec![];
        for stage in &self.down {
            x = stage.res.forward(&x, &global)?;
            x = stage.second.forward(&x, &global, &t, cond, train)?;
            skips.push(x.clone());
            if let Some(d) = &stage.down {
                x = conv1d(d, &x)?;
            }
        }
        for m in &self.mid {
            x = m.forward(&x, &global)?;
        }
        for stage in &self.up {
            let skip = skips
                .pop()
                .ok_or_else(|| crate::Error::input("UNet skip stack underflow"))?;
            x = Tensor::cat(&[&x, &skip], 1)?;
            x = stage.res.forward(&x, &global)?;
            x = stage.second.forward(&x, &global, &t, cond, train)?;
            if let Some(u) = &stage.up {
                x = u.forward_t(&x, train)?;
            }
        }
        let x = conv1d(&self.final_conv, &self.final_block.forward(&x)?)?;
        Ok(x.transpose(1, 2)?.contiguous()?)
    }
}

impl super::NoiseModel for ConditionalUnet1D {
    fn forward_t(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        self.forward_trunk(sample, timestep, cond, train)
    }

    fn fast(
        &self,
        opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        Ok(Some(Box::new(crate::fast::unet::FastUnet::from(
            self, opts,
        )?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn training_upsample_equals_the_native_transposed_convolution() {
        let vm = candle_nn::VarMap::new();
        let vb = crate::checkpoint::seeded_var_builder(&vm, 4, &Device::Cpu);
        let up = Upsample::new(6, vb).unwrap();
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
        let x = crate::policy::randn(&mut rng, &[2, 6, 5], &Device::Cpu).unwrap();
        let a = up.forward_t(&x, false).unwrap();
        let b = up.forward_t(&x, true).unwrap();
        assert_eq!(a.dims(), &[2, 6, 10]);
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "max abs difference {d}");
    }

    /// The kernel gradient of a batch is the sum of the per-sequence kernel gradients (what
    /// candle's own 1-D convolution gets wrong), for every convolution shape the UNets use.
    #[test]
    fn conv1d_kernel_gradient_of_a_batch_is_the_sum_over_its_sequences() {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
        let mut randn = |dims: &[usize]| crate::policy::randn(&mut rng, dims, &dev).unwrap();
        // (k, padding, stride, length): 1x1 residual / final convs, blocks, downsampling
        for (k, pad, stride, l) in [
            (1, 0, 1, 7),
            (3, 1, 1, 8),
            (5, 2, 1, 8),
            (3, 1, 2, 8),
            (3, 1, 2, 7),
        ] {
            let x = randn(&[3, 4, l]);
            let w = candle_core::Var::from_tensor(&randn(&[5, 4, k])).unwrap();
            let cfg = Conv1dConfig {
                padding: pad,
                stride,
                ..Default::default()
            };
            let conv = Conv1d::new(w.as_tensor().clone(), None, cfg);
            let want_y = conv.forward(&x).unwrap();
            let y = conv1d(&conv, &x).unwrap();
            assert_eq!(y.dims(), want_y.dims());
            let r = randn(y.dims());
            let grad = |x: &Tensor, r: &Tensor| -> Vec<f32> {
                let loss = (conv1d(&conv, x).unwrap() * r).unwrap().sum_all().unwrap();
                let g = loss.backward().unwrap();
                g.get(w.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            };
            let batch = grad(&x, &r);
            let mut sum = vec![0f32; batch.len()];
            for i in 0..3 {
                let gi = grad(&x.narrow(0, i, 1).unwrap(), &r.narrow(0, i, 1).unwrap());
                sum.iter_mut().zip(gi).for_each(|(s, g)| *s += g);
            }
            let d = batch
                .iter()
                .zip(&sum)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(
                d < 1e-4,
                "k {k} stride {stride} length {l}: kernel gradient off by {d}"
            );
            let dy = (y - want_y).unwrap().abs().unwrap().max_all().unwrap();
            assert!(dy.to_scalar::<f32>().unwrap() < 1e-5);
        }
    }
}
