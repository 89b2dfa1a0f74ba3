//! The image side of an image policy on the engine: the ResNet-18 GroupNorm trunk at any
//! width, its global-average or SpatialSoftmax head, and the per-camera encoder that writes
//! the condition rows, with the backward of each.
//!
//! The networks follow [`crate::vision`] exactly (same structure, same weight names under
//! `obs_encoder.obs_nets.<camera>.` or `.rgb.` for a shared trunk), built from the flat
//! buffer's [`Layout`] by name; the candle modules there are the reference these are tested
//! against. Images come in preprocessed (resized, cropped and mapped to the trunk's range by
//! the policy's data side) and channel-last, `(n, h, w, 3)`; every activation is channel-last
//! too, so GroupNorm is [`super::group_norm`] over `h * w` steps and the convolutions are
//! [`super::conv2d`]'s im2col GEMMs.
//!
//! Only GroupNorm trunks train here (BatchNorm is inference-only, for imported policies).

use super::conv2d::{Conv2d, Conv2dScratch, Conv2dTape};
use super::gemm::Isa;
use super::group_norm::{GroupNorm, GroupNormTape};
use super::math::{add_in_place, max_in_place, relu, relu_backward};
use super::ops::Dense;
use super::params::Layout;
use crate::config::ObsSpec;
use crate::vision::spatial_softmax::pos_grid_values;
use crate::vision::{PoolHead, VisionConfig, VisionNorm};
use crate::{Error, Result};

/// GroupNorm(C / 16, C), as [`crate::vision::group_norm::GroupNorm::for_resnet`].
fn resnet_norm(l: &Layout, prefix: &str, c: usize) -> Result<GroupNorm> {
    GroupNorm::new(l, prefix, c, c / 16)
}

/// torchvision's BasicBlock: conv-GN-ReLU-conv-GN plus the identity (or a 1x1 conv + GN
/// downsample), then ReLU.
#[derive(Clone, Debug)]
struct Block {
    conv1: Conv2d,
    gn1: GroupNorm,
    conv2: Conv2d,
    gn2: GroupNorm,
    down: Option<(Conv2d, GroupNorm)>,
    c_in: usize,
    c_out: usize,
}

#[derive(Clone, Debug, Default)]
struct BlockTape {
    /// Input size.
    h: usize,
    w: usize,
    c1: Conv2dTape,
    g1: GroupNormTape,
    /// ReLU(GN1(conv1 x)).
    a1: Vec<f32>,
    c2: Conv2dTape,
    g2: GroupNormTape,
    cd: Conv2dTape,
    gd: GroupNormTape,
    /// The downsampled identity, GN(conv x).
    idn: Vec<f32>,
    /// The block's output, ReLU(GN2(conv2 a1) + identity).
    out: Vec<f32>,
}

impl Block {
    fn new(l: &Layout, prefix: &str, c_in: usize, c_out: usize, stride: usize) -> Result<Self> {
        let down = if stride != 1 || c_in != c_out {
            Some((
                Conv2d::new(
                    l,
                    &format!("{prefix}.downsample.0"),
                    (c_in, c_out, 1),
                    stride,
                    0,
                    false,
                )?,
                resnet_norm(l, &format!("{prefix}.downsample.1"), c_out)?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: Conv2d::new(
                l,
                &format!("{prefix}.conv1"),
                (c_in, c_out, 3),
                stride,
                1,
                false,
            )?,
            gn1: resnet_norm(l, &format!("{prefix}.bn1"), c_out)?,
            conv2: Conv2d::new(
                l,
                &format!("{prefix}.conv2"),
                (c_out, c_out, 3),
                1,
                1,
                false,
            )?,
            gn2: resnet_norm(l, &format!("{prefix}.bn2"), c_out)?,
            down,
            c_in,
            c_out,
        })
    }

    fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        self.conv1.out_size(h, w)
    }

    fn freeze(&mut self) {
        self.conv1.freeze();
        self.conv2.freeze();
        if let Some((c, _)) = &mut self.down {
            c.freeze();
        }
    }

    /// `x` (n, h, w, c_in) -> `t.out` (n, ho, wo, c_out); `z` is scratch.
    fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        x: &[f32],
        (n, h, w): (usize, usize, usize),
        t: &mut BlockTape,
        z: &mut Vec<f32>,
    ) {
        let (ho, wo) = self.out_size(h, w);
        let len = n * ho * wo * self.c_out;
        (t.h, t.w) = (h, w);
        z.resize(len, 0.0);
        t.a1.resize(len, 0.0);
        t.out.resize(len, 0.0);
        self.conv1.forward(isa, p, x, (n, h, w), z, &mut t.c1);
        self.gn1.forward(p, z, n, ho * wo, &mut t.a1, &mut t.g1);
        relu(&mut t.a1);
        self.conv2.forward(isa, p, &t.a1, (n, ho, wo), z, &mut t.c2);
        self.gn2.forward(p, z, n, ho * wo, &mut t.out, &mut t.g2);
        match &self.down {
            Some((conv, gn)) => {
                conv.forward(isa, p, x, (n, h, w), z, &mut t.cd);
                t.idn.resize(len, 0.0);
                gn.forward(p, z, n, ho * wo, &mut t.idn, &mut t.gd);
                add_in_place(&mut t.out, &t.idn);
            }
            None => add_in_place(&mut t.out, &x[..len]),
        }
        relu(&mut t.out);
    }

    /// From d(out) (`d`, overwritten) to d(x), written into `dx`; adds the parameter
    /// gradients into `g`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        t: &BlockTape,
        d: &mut [f32],
        dx: &mut Vec<f32>,
        g: &mut [f32],
        s: &mut TrunkScratch,
    ) {
        let n = t.c1.batch();
        let (h, w) = (t.h, t.w);
        let len = d.len();
        relu_backward(d, &t.out);
        dx.resize(n * h * w * self.c_in, 0.0);
        // the identity path first, so that the main path can add into dx
        match &self.down {
            Some((conv, gn)) => {
                s.dz.resize(len, 0.0);
                gn.backward(p, &t.gd, d, &mut s.dz, false, g);
                conv.backward(isa, &t.cd, &s.dz, Some(dx), false, g, &mut s.conv);
            }
            None => dx.copy_from_slice(d),
        }
        s.dz.resize(len, 0.0);
        self.gn2.backward(p, &t.g2, d, &mut s.dz, false, g);
        s.da.resize(len, 0.0);
        self.conv2
            .backward(isa, &t.c2, &s.dz, Some(&mut s.da), false, g, &mut s.conv);
        relu_backward(&mut s.da, &t.a1);
        self.gn1.backward(p, &t.g1, &s.da, &mut s.dz, false, g);
        self.conv1
            .backward(isa, &t.c1, &s.dz, Some(dx), true, g, &mut s.conv);
    }

    fn macs(&self, n: usize, h: usize, w: usize) -> f64 {
        let (ho, wo) = self.out_size(h, w);
        self.conv1.macs(n, h, w)
            + self.conv2.macs(n, ho, wo)
            + self.down.as_ref().map_or(0.0, |(c, _)| c.macs(n, h, w))
    }
}

/// The pooling head of a trunk.
#[derive(Clone, Debug)]
enum Head {
    GlobalAvg,
    SpatialSoftmax {
        /// The 1x1 keypoint conv as a dense layer over pixels (K, C).
        nets: Dense,
        /// `Linear(2K, out_dim)`, then ReLU.
        out: Dense,
        kp: usize,
        temperature: f32,
    },
}

#[derive(Clone, Debug, Default)]
struct HeadTape {
    /// Softmax over positions, (n, hw, K).
    attn: Vec<f32>,
    /// Keypoints (n, 2K).
    kp: Vec<f32>,
    /// The head's output (n, out_dim), after the ReLU.
    out: Vec<f32>,
}

/// One camera's network: the trunk and its head.
#[derive(Clone, Debug)]
pub struct TrunkNet {
    stem: Conv2d,
    stem_gn: GroupNorm,
    blocks: Vec<Block>,
    head: Head,
    width: usize,
    feature_dim: usize,
}

/// What a [`TrunkNet`]'s forward keeps for its backward.
#[derive(Clone, Debug, Default)]
pub struct TrunkTape {
    n: usize,
    h: usize,
    w: usize,
    stem: Conv2dTape,
    stem_gn: GroupNormTape,
    /// ReLU(GN(conv1 x)), (n, h1, w1, width).
    stem_out: Vec<f32>,
    /// Per pooled output, the index of its maximum in `stem_out`.
    pool_idx: Vec<u32>,
    pool_out: Vec<f32>,
    blocks: Vec<BlockTape>,
    head: HeadTape,
    /// The features (n, feature_dim).
    pub features: Vec<f32>,
    scratch: TrunkScratch,
}

#[derive(Clone, Debug, Default)]
struct TrunkScratch {
    z: Vec<f32>,
    dz: Vec<f32>,
    da: Vec<f32>,
    d: Vec<f32>,
    dx: Vec<f32>,
    conv: Conv2dScratch,
}

/// `MaxPool2d(3, stride 2, padding 1)` of (n, h, w, c): output (n, ho, wo, c) and, per
/// output, the flat index of the first maximum of its window (PyTorch's choice of the
/// element that receives the gradient).
fn max_pool_forward(
    x: &[f32],
    (n, h, w, c): (usize, usize, usize, usize),
    y: &mut Vec<f32>,
    idx: &mut Vec<u32>,
) -> (usize, usize) {
    let (ho, wo) = ((h.max(1) - 1) / 2 + 1, (w.max(1) - 1) / 2 + 1);
    y.resize(n * ho * wo * c, 0.0);
    idx.resize(n * ho * wo * c, 0);
    for bi in 0..n {
        for oy in 0..ho {
            for ox in 0..wo {
                let o = ((bi * ho + oy) * wo + ox) * c;
                let (yr, ir) = (&mut y[o..o + c], &mut idx[o..o + c]);
                yr.fill(f32::NEG_INFINITY);
                for iy in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h) {
                    for ix in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w) {
                        let s = ((bi * h + iy) * w + ix) * c;
                        max_in_place(yr, ir, &x[s..s + c], s as u32);
                    }
                }
            }
        }
    }
    (ho, wo)
}

impl TrunkNet {
    /// The trunk of `cfg` under `prefix` (e.g. `obs_encoder.obs_nets.image`).
    pub fn new(l: &Layout, prefix: &str, cfg: &VisionConfig) -> Result<Self> {
        if cfg.norm != VisionNorm::GroupNorm {
            return Err(Error::config(
                "fast engine: only GroupNorm trunks train (BatchNorm is inference-only); \
                 use engine: reference",
            ));
        }
        let width = cfg.width;
        if width == 0 || !width.is_multiple_of(16) {
            return Err(Error::config(format!(
                "obs.vision.width must be a positive multiple of 16, got {width}"
            )));
        }
        let stem = Conv2d::new(l, &format!("{prefix}.conv1"), (3, width, 7), 2, 3, false)?;
        let stem_gn = resnet_norm(l, &format!("{prefix}.bn1"), width)?;
        let mut blocks = vec![];
        let mut c_in = width;
        for (i, c_out) in [width, 2 * width, 4 * width, 8 * width]
            .into_iter()
            .enumerate()
        {
            let stride = if i == 0 { 1 } else { 2 };
            let lp = format!("{prefix}.layer{}", i + 1);
            blocks.push(Block::new(l, &format!("{lp}.0"), c_in, c_out, stride)?);
            blocks.push(Block::new(l, &format!("{lp}.1"), c_out, c_out, 1)?);
            c_in = c_out;
        }
        let head = match &cfg.pool {
            PoolHead::GlobalAvg => Head::GlobalAvg,
            PoolHead::SpatialSoftmax {
                num_keypoints,
                out_dim,
                temperature,
            } => Head::SpatialSoftmax {
                nets: Dense::new(l, &format!("{prefix}.pool.nets"), c_in, *num_keypoints)?,
                out: Dense::new(l, &format!("{prefix}.out"), 2 * num_keypoints, *out_dim)?,
                kp: *num_keypoints,
                temperature: *temperature as f32,
            },
        };
        Ok(Self {
            stem,
            stem_gn,
            blocks,
            head,
            width,
            feature_dim: cfg.feature_dim(),
        })
    }

    /// Features per image.
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    /// Declares the weights fixed (inference; see [`Conv2d::freeze`]).
    pub fn freeze(&mut self) {
        self.stem.freeze();
        self.blocks.iter_mut().for_each(Block::freeze);
    }

    /// Channels of the last feature map.
    fn trunk_channels(&self) -> usize {
        8 * self.width
    }

    /// Features `t.features` (n, feature_dim) of images `x` (n, h, w, 3).
    pub fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        x: &[f32],
        (n, h, w): (usize, usize, usize),
        t: &mut TrunkTape,
    ) -> Result<()> {
        if x.len() != n * h * w * 3 || h == 0 || w == 0 {
            return Err(Error::input(format!(
                "fast engine: {} image values for {n} images of {h}x{w}x3",
                x.len()
            )));
        }
        (t.n, t.h, t.w) = (n, h, w);
        let c = self.width;
        let (h1, w1) = self.stem.out_size(h, w);
        let s = &mut t.scratch;
        s.z.resize(n * h1 * w1 * c, 0.0);
        t.stem_out.resize(n * h1 * w1 * c, 0.0);
        self.stem
            .forward(isa, p, x, (n, h, w), &mut s.z, &mut t.stem);
        self.stem_gn
            .forward(p, &s.z, n, h1 * w1, &mut t.stem_out, &mut t.stem_gn);
        relu(&mut t.stem_out);
        let (mut hh, mut ww) = max_pool_forward(
            &t.stem_out,
            (n, h1, w1, c),
            &mut t.pool_out,
            &mut t.pool_idx,
        );
        t.blocks.resize_with(self.blocks.len(), Default::default);
        for (i, b) in self.blocks.iter().enumerate() {
            let (done, rest) = t.blocks.split_at_mut(i);
            let input: &[f32] = match done.last() {
                Some(prev) => &prev.out,
                None => &t.pool_out,
            };
            b.forward(isa, p, input, (n, hh, ww), &mut rest[0], &mut s.z);
            (hh, ww) = b.out_size(hh, ww);
        }
        let fmap = &t.blocks[t.blocks.len() - 1].out;
        let (hw, ch) = (hh * ww, self.trunk_channels());
        t.features.resize(n * self.feature_dim, 0.0);
        match &self.head {
            Head::GlobalAvg => {
                for bi in 0..n {
                    let f = &mut t.features[bi * ch..(bi + 1) * ch];
                    f.fill(0.0);
                    for px in fmap[bi * hw * ch..(bi + 1) * hw * ch].chunks_exact(ch) {
                        f.iter_mut().zip(px).for_each(|(a, v)| *a += v);
                    }
                    f.iter_mut().for_each(|a| *a /= hw as f32);
                }
            }
            Head::SpatialSoftmax {
                nets,
                out,
                kp,
                temperature,
            } => {
                let k = *kp;
                let ht = &mut t.head;
                ht.attn.resize(n * hw * k, 0.0);
                nets.forward(isa, p, fmap, n * hw, &mut ht.attn);
                let grid = pos_grid_values(hh, ww);
                ht.kp.resize(n * 2 * k, 0.0);
                for bi in 0..n {
                    let a = &mut ht.attn[bi * hw * k..(bi + 1) * hw * k];
                    for j in 0..k {
                        let mut m = f32::NEG_INFINITY;
                        for px in 0..hw {
                            a[px * k + j] /= temperature;
                            m = m.max(a[px * k + j]);
                        }
                        let mut sum = 0f32;
                        for px in 0..hw {
                            let e = (a[px * k + j] - m).exp();
                            a[px * k + j] = e;
                            sum += e;
                        }
                        let (mut ex, mut ey) = (0f32, 0f32);
                        for px in 0..hw {
                            let v = a[px * k + j] / sum;
                            a[px * k + j] = v;
                            ex += v * grid[2 * px];
                            ey += v * grid[2 * px + 1];
                        }
                        ht.kp[bi * 2 * k + 2 * j] = ex;
                        ht.kp[bi * 2 * k + 2 * j + 1] = ey;
                    }
                }
                out.forward(isa, p, &ht.kp, n, &mut t.features);
                relu(&mut t.features);
                ht.out.clone_from(&t.features);
            }
        }
        Ok(())
    }

    /// From d(features) (n, feature_dim) after [`Self::forward`] on `t`: adds every
    /// parameter's gradient into `g` (the images get none).
    pub fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        dfeat: &[f32],
        g: &mut [f32],
        t: &mut TrunkTape,
    ) -> Result<()> {
        let n = t.n;
        if dfeat.len() != n * self.feature_dim {
            return Err(Error::input(format!(
                "fast engine: {} feature gradients for {n} images of {} features",
                dfeat.len(),
                self.feature_dim
            )));
        }
        let (mut hh, mut ww) = self.stem.out_size(t.h, t.w);
        (hh, ww) = ((hh - 1) / 2 + 1, (ww - 1) / 2 + 1);
        let mut sizes = vec![(hh, ww)];
        for b in &self.blocks {
            (hh, ww) = b.out_size(hh, ww);
            sizes.push((hh, ww));
        }
        let (hw, ch) = (hh * ww, self.trunk_channels());
        let TrunkTape {
            blocks,
            head,
            scratch: s,
            ..
        } = t;
        let fmap = &blocks[blocks.len() - 1].out;
        // d(feature map) into s.d
        s.d.resize(n * hw * ch, 0.0);
        match &self.head {
            Head::GlobalAvg => {
                for bi in 0..n {
                    let df = &dfeat[bi * ch..(bi + 1) * ch];
                    for px in s.d[bi * hw * ch..(bi + 1) * hw * ch].chunks_exact_mut(ch) {
                        px.iter_mut().zip(df).for_each(|(d, v)| *d = v / hw as f32);
                    }
                }
            }
            Head::SpatialSoftmax {
                nets,
                out,
                kp,
                temperature,
            } => {
                let k = *kp;
                let mut dz = dfeat.to_vec();
                relu_backward(&mut dz, &head.out);
                let mut dkp = vec![0f32; n * 2 * k];
                out.backward(isa, p, &head.kp, &dz, n, Some(&mut dkp), false, g);
                let grid = pos_grid_values(hh, ww);
                // d(logits) (n, hw, K)
                let mut dl = vec![0f32; n * hw * k];
                for bi in 0..n {
                    let a = &head.attn[bi * hw * k..(bi + 1) * hw * k];
                    let dlb = &mut dl[bi * hw * k..(bi + 1) * hw * k];
                    for j in 0..k {
                        let (gx, gy) = (dkp[bi * 2 * k + 2 * j], dkp[bi * 2 * k + 2 * j + 1]);
                        let mut dot = 0f32;
                        for px in 0..hw {
                            let da = gx * grid[2 * px] + gy * grid[2 * px + 1];
                            dlb[px * k + j] = da;
                            dot += a[px * k + j] * da;
                        }
                        for px in 0..hw {
                            dlb[px * k + j] = a[px * k + j] * (dlb[px * k + j] - dot) / temperature;
                        }
                    }
                }
                nets.backward(isa, p, fmap, &dl, n * hw, Some(&mut s.d), false, g);
            }
        }
        // back through the blocks
        for i in (0..self.blocks.len()).rev() {
            let (hi, wi) = sizes[i];
            let mut d = std::mem::take(&mut s.d);
            let mut dx = std::mem::take(&mut s.dx);
            self.blocks[i].backward(isa, p, &blocks[i], &mut d, &mut dx, g, s);
            debug_assert_eq!(dx.len(), n * hi * wi * self.blocks[i].c_in);
            s.d = dx;
            s.dx = d;
        }
        // max pool, stem ReLU, GN, conv (no input gradient)
        let (h1, w1) = self.stem.out_size(t.h, t.w);
        let c = self.width;
        s.da.clear();
        s.da.resize(n * h1 * w1 * c, 0.0);
        for (&i, &d) in t.pool_idx.iter().zip(&s.d) {
            s.da[i as usize] += d;
        }
        relu_backward(&mut s.da, &t.stem_out);
        s.dz.resize(n * h1 * w1 * c, 0.0);
        self.stem_gn
            .backward(p, &t.stem_gn, &s.da, &mut s.dz, false, g);
        self.stem
            .backward(isa, &t.stem, &s.dz, None, false, g, &mut s.conv);
        Ok(())
    }

    /// Multiply-adds of one forward over `n` images of `h x w`.
    pub fn forward_macs(&self, n: usize, h: usize, w: usize) -> f64 {
        let mut m = self.stem.macs(n, h, w);
        let (h1, w1) = self.stem.out_size(h, w);
        let (mut hh, mut ww) = ((h1 - 1) / 2 + 1, (w1 - 1) / 2 + 1);
        for b in &self.blocks {
            m += b.macs(n, hh, ww);
            (hh, ww) = b.out_size(hh, ww);
        }
        if let Head::SpatialSoftmax { nets, out, .. } = &self.head {
            m += (n * hh * ww * nets.inp * nets.out + n * out.inp * out.out) as f64;
        }
        m
    }
}

/// The observation encoder's image side: one trunk per camera (or one shared), writing each
/// camera's features into the condition rows beside the low-dim vector, as
/// [`crate::vision::ObsEncoder`] lays them out.
#[derive(Clone, Debug)]
pub struct VisionNet {
    /// One per camera, or a single shared one.
    nets: Vec<TrunkNet>,
    cameras: usize,
    camera_dim: usize,
    low_dim: usize,
}

/// What a [`VisionNet`]'s forward keeps: a trunk tape per camera.
#[derive(Clone, Debug, Default)]
pub struct VisionTape {
    cams: Vec<TrunkTape>,
    n: usize,
}

/// One camera's preprocessed images, channel-last (n, h, w, 3).
pub struct CameraBatch<'a> {
    pub pixels: &'a [f32],
    pub h: usize,
    pub w: usize,
}

impl VisionNet {
    /// The encoder of `obs` over the parameters `obs_encoder.obs_nets.*` of `l`; `None` when
    /// the observation has no camera.
    pub fn new(obs: &ObsSpec, l: &Layout) -> Result<Option<Self>> {
        if obs.cameras.is_empty() {
            return Ok(None);
        }
        let cfg = obs.vision.as_ref().ok_or_else(|| {
            Error::config("obs.cameras is set but obs.vision (the image encoder) is missing")
        })?;
        let prefix = "obs_encoder.obs_nets";
        let nets = if cfg.share_rgb_model {
            vec![TrunkNet::new(l, &format!("{prefix}.rgb"), cfg)?]
        } else {
            obs.cameras
                .iter()
                .map(|c| TrunkNet::new(l, &format!("{prefix}.{}", c.name), cfg))
                .collect::<Result<_>>()?
        };
        Ok(Some(Self {
            nets,
            cameras: obs.cameras.len(),
            camera_dim: cfg.feature_dim(),
            low_dim: obs.low_dim_total(),
        }))
    }

    /// Width of a condition row (cameras x camera features + low-dim).
    pub fn feature_dim(&self) -> usize {
        self.cameras * self.camera_dim + self.low_dim
    }

    /// Declares the weights fixed (inference): every tape packs the convolutions' weights
    /// once, so a tape must only ever see one parameter buffer.
    pub fn freeze(&mut self) {
        self.nets.iter_mut().for_each(TrunkNet::freeze);
    }

    fn net(&self, cam: usize) -> &TrunkNet {
        &self.nets[if self.nets.len() == 1 { 0 } else { cam }]
    }

    /// The condition rows `cond` (n, [`Self::feature_dim`]) of `n` observation steps: each
    /// camera's features, then `low` (n, low_dim, already normalized).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        images: &[CameraBatch],
        low: &[f32],
        n: usize,
        cond: &mut Vec<f32>,
        t: &mut VisionTape,
    ) -> Result<()> {
        if images.len() != self.cameras || low.len() != n * self.low_dim {
            return Err(Error::input(format!(
                "fast engine: the vision encoder needs {} cameras and {} low-dim values, got \
                 {} and {}",
                self.cameras,
                n * self.low_dim,
                images.len(),
                low.len()
            )));
        }
        let f = self.feature_dim();
        cond.resize(n * f, 0.0);
        t.cams.resize_with(self.cameras, Default::default);
        t.n = n;
        for (i, (img, tape)) in images.iter().zip(t.cams.iter_mut()).enumerate() {
            let net = self.net(i);
            net.forward(isa, p, img.pixels, (n, img.h, img.w), tape)?;
            let cd = self.camera_dim;
            for (row, feat) in cond.chunks_exact_mut(f).zip(tape.features.chunks_exact(cd)) {
                row[i * cd..(i + 1) * cd].copy_from_slice(feat);
            }
        }
        let off = self.cameras * self.camera_dim;
        if self.low_dim > 0 {
            for (row, l) in cond.chunks_exact_mut(f).zip(low.chunks_exact(self.low_dim)) {
                row[off..].copy_from_slice(l);
            }
        }
        Ok(())
    }

    /// From d(cond) (n, feature_dim) after [`Self::forward`]: adds the trunks' gradients into
    /// `g`.
    pub fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        dcond: &[f32],
        g: &mut [f32],
        t: &mut VisionTape,
    ) -> Result<()> {
        let (n, f, cd) = (t.n, self.feature_dim(), self.camera_dim);
        if dcond.len() != n * f {
            return Err(Error::input(format!(
                "fast engine: {} condition gradients for {n} rows of {f}",
                dcond.len()
            )));
        }
        let mut df = vec![0f32; n * cd];
        for (i, tape) in t.cams.iter_mut().enumerate() {
            for (d, row) in df.chunks_exact_mut(cd).zip(dcond.chunks_exact(f)) {
                d.copy_from_slice(&row[i * cd..(i + 1) * cd]);
            }
            self.net(i).backward(isa, p, &df, g, tape)?;
        }
        Ok(())
    }

    /// Multiply-adds of one forward over `n` steps of images of the given sizes.
    pub fn forward_macs(&self, n: usize, sizes: &[(usize, usize)]) -> f64 {
        sizes
            .iter()
            .enumerate()
            .map(|(i, &(h, w))| self.net(i).forward_macs(n, h, w))
            .sum()
    }
}
