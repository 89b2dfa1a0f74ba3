//! torchvision's ResNet-18 with GroupNorm in place of BatchNorm: the image backbone of the
//! image policies (diffusion_policy's `get_resnet("resnet18")` with `fc = Identity` and
//! `replace_bn_with_gn`). Imported policies that kept BatchNorm evaluate it with its running
//! statistics ([`VisionNorm::BatchNorm`], same names plus `running_mean` / `running_var`).
//!
//! # Structure (input (B, 3, H, W), H = W = 84 gives the sizes in brackets)
//!
//! | name | layer | output |
//! |---|---|---|
//! | `conv1` | Conv2d(3, 64, 7, stride 2, pad 3, no bias) | (B, 64, 42, 42) |
//! | `bn1` | GroupNorm(4, 64), ReLU | |
//! | | MaxPool(3, stride 2, pad 1) | (B, 64, 21, 21) |
//! | `layer1.{0,1}` | BasicBlock(64 -> 64) | (B, 64, 21, 21) |
//! | `layer2.{0,1}` | BasicBlock(64 -> 128, first stride 2) | (B, 128, 11, 11) |
//! | `layer3.{0,1}` | BasicBlock(128 -> 256, first stride 2) | (B, 256, 6, 6) |
//! | `layer4.{0,1}` | BasicBlock(256 -> 512, first stride 2) | (B, 512, 3, 3) |
//! | | global average pool (`fc` = Identity) | (B, 512) |
//!
//! A BasicBlock is `conv1` (3x3, stride s, pad 1, no bias) -> `bn1` -> ReLU -> `conv2` (3x3,
//! pad 1, no bias) -> `bn2`, plus the identity or, where the stride or the width changes,
//! `downsample.0` (1x1 conv, stride s, no bias) -> `downsample.1` (norm); then ReLU. Every norm
//! is `GroupNorm(C / 16, C)` with eps 1e-5 and affine `weight` / `bias`. The weight names are
//! exactly torchvision's `state_dict` keys (`conv1.weight`, `bn1.weight`, `bn1.bias`,
//! `layer2.0.downsample.0.weight`, ...), so a torchvision / diffusion_policy state dict loads
//! one to one. Fresh weights follow torchvision's init: convs Kaiming-normal (fan-out, ReLU
//! gain), norms weight 1 and bias 0.
//!
//! Every layer here is differentiable with `train` set. candle's `max_pool2d` has no backward
//! pass unless the kernel equals the stride, so in training the 3x3 / stride-2 max pool is
//! composed from `narrow`, `reshape` and `maximum` (same values; see [`max_pool_3x3_s2`]); in
//! evaluation it uses candle's pooling kernel. Convolutions: see [`super::conv`] (im2col +
//! matmul, with a col2im backward in training); norms: see
//! [`super::group_norm`]. The inference kernels (`train = false`) have no backward pass: pass
//! `train = true` whenever gradients are needed.

use candle_core::{Tensor, D};
use candle_nn::VarBuilder;

use super::batch_norm::BatchNorm;
pub use super::conv::Conv2d;
pub use super::group_norm::GroupNorm;
use super::VisionNorm;
use crate::{Error, Result};

/// The norm after each convolution: GroupNorm(C / 16, C), or BatchNorm in evaluation mode.
#[derive(Clone, Debug)]
enum Norm {
    Group(GroupNorm),
    Batch(BatchNorm),
}

impl Norm {
    fn new(norm: VisionNorm, channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(match norm {
            VisionNorm::GroupNorm => Norm::Group(GroupNorm::for_resnet(channels, vb)?),
            VisionNorm::BatchNorm => Norm::Batch(BatchNorm::new(channels, vb)?),
        })
    }

    fn forward_t(&self, x: &Tensor, relu: bool, train: bool) -> Result<Tensor> {
        match self {
            Norm::Group(n) => n.forward_t(x, relu, train),
            Norm::Batch(n) => n.forward_t(x, relu, train),
        }
    }
}

/// Channels of the final feature map of torchvision's ResNet-18.
pub const RESNET18_CHANNELS: usize = 512;

/// Channels of torchvision's stem and first stage.
pub const RESNET18_WIDTH: usize = 64;

/// torchvision's `BasicBlock` (expansion 1).
#[derive(Clone, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    bn1: Norm,
    conv2: Conv2d,
    bn2: Norm,
    downsample: Option<(Conv2d, Norm)>,
}

impl BasicBlock {
    fn new(
        c_in: usize,
        c_out: usize,
        stride: usize,
        norm: VisionNorm,
        vb: VarBuilder,
    ) -> Result<Self> {
        let downsample = if stride != 1 || c_in != c_out {
            let ds = vb.pp("downsample");
            Some((
                Conv2d::new(c_in, c_out, 1, stride, 0, ds.pp("0"))?,
                Norm::new(norm, c_out, ds.pp("1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: Conv2d::new(c_in, c_out, 3, stride, 1, vb.pp("conv1"))?,
            bn1: Norm::new(norm, c_out, vb.pp("bn1"))?,
            conv2: Conv2d::new(c_out, c_out, 3, 1, 1, vb.pp("conv2"))?,
            bn2: Norm::new(norm, c_out, vb.pp("bn2"))?,
            downsample,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self
            .bn1
            .forward_t(&self.conv1.forward_t(x, train)?, true, train)?;
        let y = self
            .bn2
            .forward_t(&self.conv2.forward_t(&y, train)?, false, train)?;
        let identity = match &self.downsample {
            Some((conv, norm)) => norm.forward_t(&conv.forward_t(x, train)?, false, train)?,
            None => x.clone(),
        };
        Ok((y + identity)?.relu()?)
    }
}

/// ResNet-18 trunk (everything but `fc`).
#[derive(Clone, Debug)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: Norm,
    layers: Vec<[BasicBlock; 2]>,
    out_channels: usize,
}

impl ResNet18 {
    /// Builds (or loads, depending on `vb`) the trunk; `vb` is the prefix under which the
    /// torchvision names live (e.g. `obs_encoder.obs_nets.image`).
    pub fn new(norm: VisionNorm, vb: VarBuilder) -> Result<Self> {
        Self::with_width(norm, RESNET18_WIDTH, vb)
    }

    /// The same structure with `width` channels in the stem and first stage (the stages have
    /// width, 2 width, 4 width and 8 width channels; torchvision's is 64). Every norm stays
    /// `GroupNorm(C / 16, C)`, so `width` must be a positive multiple of 16.
    pub fn with_width(norm: VisionNorm, width: usize, vb: VarBuilder) -> Result<Self> {
        if width == 0 || (norm == VisionNorm::GroupNorm && !width.is_multiple_of(16)) {
            return Err(Error::config(format!(
                "obs.vision.width must be a positive multiple of 16 (GroupNorm uses C / 16 \
                 groups), got {width}"
            )));
        }
        let conv1 = Conv2d::new(3, width, 7, 2, 3, vb.pp("conv1"))?;
        let bn1 = Norm::new(norm, width, vb.pp("bn1"))?;
        let mut layers = Vec::with_capacity(4);
        let mut c_in = width;
        for (i, c_out) in [width, 2 * width, 4 * width, 8 * width]
            .into_iter()
            .enumerate()
        {
            let stride = if i == 0 { 1 } else { 2 };
            let lv = vb.pp(format!("layer{}", i + 1));
            layers.push([
                BasicBlock::new(c_in, c_out, stride, norm, lv.pp("0"))?,
                BasicBlock::new(c_out, c_out, 1, norm, lv.pp("1"))?,
            ]);
            c_in = c_out;
        }
        Ok(Self {
            conv1,
            bn1,
            layers,
            out_channels: c_in,
        })
    }

    /// Channels of the layer4 feature map (512 for torchvision's width).
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// The layer4 feature map (B, 8 width, h, w) of images (B, 3, H, W); see
    /// [`feature_map_size`] for h and w.
    pub fn forward_features(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4().map_err(|_| {
            Error::input(format!("ResNet expects (B, 3, H, W), got {:?}", x.shape()))
        })?;
        if c != 3 || h == 0 || w == 0 {
            return Err(Error::input(format!(
                "ResNet expects (B, 3, H, W), got {:?}",
                x.shape()
            )));
        }
        let y = self
            .bn1
            .forward_t(&self.conv1.forward_t(x, train)?, true, train)?;
        let mut y = max_pool_3x3_s2(&y, train)?;
        for blocks in &self.layers {
            for block in blocks {
                y = block.forward_t(&y, train)?;
            }
        }
        Ok(y)
    }

    /// The global-average-pooled features (B, 8 width) (torchvision's output with `fc = Identity`).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        global_avg_pool(&self.forward_features(x, train)?)
    }
}

/// Mean over the spatial dimensions: (B, C, h, w) -> (B, C).
pub fn global_avg_pool(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    Ok((x.reshape((b, c, h * w))?.sum(D::Minus1)? / (h * w) as f64)?)
}

/// Spatial size of the layer4 feature map for an (H, W) input: five halvings, each
/// `(n - 1) / 2 + 1` (84 -> 3, 76 -> 3, 96 -> 3, 224 -> 7).
pub fn feature_map_size(h: usize, w: usize) -> (usize, usize) {
    let halve = |n: usize| (n.max(1) - 1) / 2 + 1;
    let f = |mut n: usize| {
        for _ in 0..5 {
            n = halve(n);
        }
        n
    };
    (f(h), f(w))
}

/// `MaxPool2d(kernel 3, stride 2, padding 1)` of a non-negative (post-ReLU) input.
///
/// Zero padding stands in for PyTorch's -inf padding: every window holds at least one real
/// element, and all of them are >= 0 here, so the maxima are the same. With `train` the pool is
/// composed from differentiable ops (candle's pooling kernel has no backward pass for a kernel
/// larger than its stride); otherwise candle's kernel runs.
pub fn max_pool_3x3_s2(x: &Tensor, train: bool) -> Result<Tensor> {
    let xp = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    if !train {
        return Ok(xp.max_pool2d_with_stride(3, 2)?);
    }
    let rows = max3_stride2(&xp, 2)?;
    max3_stride2(&rows, 3)
}

/// Along `dim` of a padded tensor (length L = n + 2): out[i] = max(x[2i], x[2i+1], x[2i+2]) for
/// i < (n - 1) / 2 + 1.
fn max3_stride2(x: &Tensor, dim: usize) -> Result<Tensor> {
    let len = x.dim(dim)?;
    let n_out = (len - 3) / 2 + 1;
    // One more zero on the right so that the window starting at 2 can be split in pairs too.
    let x = x.pad_with_zeros(dim, 0, 1)?;
    let mut split: Vec<usize> = x.dims().to_vec();
    split[dim] = n_out;
    split.insert(dim + 1, 2);
    let pairs = x.narrow(dim, 0, 2 * n_out)?.reshape(split.as_slice())?;
    let next = x.narrow(dim, 2, 2 * n_out)?.reshape(split.as_slice())?;
    let m = pairs
        .narrow(dim + 1, 0, 1)?
        .maximum(&pairs.narrow(dim + 1, 1, 1)?)?
        .maximum(&next.narrow(dim + 1, 0, 1)?)?;
    Ok(m.squeeze(dim + 1)?)
}

/// The torchvision name of child `idx` of `nn.Sequential(*resnet.children()[:-2])` (the trunk
/// as LeRobot and robomimic store it): 0 `conv1`, 1 `bn1`, 4..7 `layer1..4`; the ReLU (2) and
/// the max pool (3) have no weights, so they have no name here.
pub fn sequential_child_name(idx: &str) -> Option<&'static str> {
    Some(match idx {
        "0" => "conv1",
        "1" => "bn1",
        "4" => "layer1",
        "5" => "layer2",
        "6" => "layer3",
        "7" => "layer4",
        _ => return None,
    })
}
