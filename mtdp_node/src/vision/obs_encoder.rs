//! The observation encoder: one observation step (one image per camera, plus the low-dim
//! vector) -> one feature vector, laid out as [`ObsSpec::feature_dim`] counts it.
//!
//! # Pipeline, per camera (in [`ObsSpec::cameras`] order)
//!
//! 1. check the images are (N, 3, height, width) as the camera's [`CameraSpec`] says (images
//!    from a camera of another size go through [`super::crop::fit`] first);
//! 2. resize to [`CameraSpec::resize`] if set (bilinear as torchvision's `Resize`, antialiased
//!    unless [`CameraSpec::resize_antialias`] is off);
//! 3. crop to [`CameraSpec::crop`]: random per image when training, center otherwise (rounded
//!    as [`CameraSpec::center_rounding`] says);
//! 4. map [0, 1] as [`VisionConfig::image_norm`] says: `2x - 1` (diffusion_policy's image
//!    range normalizer), or a per-channel affine map from the policy's normalizer (set with
//!    [`ObsEncoder::set_image_affine`]; per-channel affine maps commute with resizing and
//!    cropping, so applying it here equals applying it to the raw frame);
//! 5. ResNet-18 trunk ([`super::resnet`]), then the head of [`VisionConfig::pool`]:
//!    global average pool (512 features) or SpatialSoftmax + Linear + ReLU (`out_dim`).
//!
//! The output is the per-camera features concatenated in camera order, then the low-dim
//! vector (already normalized by the caller): (N, cameras * camera_dim + low_dim).
//!
//! `train = true`: random crops and differentiable layers (backprop reaches every parameter).
//! `train = false`: center crops and the fast inference kernels, which have no backward pass.
//! With `share_rgb_model`, cameras whose crops have the same size go through the trunk as one
//! batch (GroupNorm is per sample, so this equals encoding them one by one).
//!
//! # Weight names (under the prefix the caller's `VarBuilder` carries, e.g. `obs_encoder`)
//!
//! - `obs_nets.<camera>.<torchvision name>` for each camera's trunk (`obs_nets.image.conv1.weight`,
//!   `obs_nets.image.layer4.1.bn2.bias`, ...); with `share_rgb_model` one trunk named
//!   `obs_nets.rgb.*`.
//! - SpatialSoftmax head: `obs_nets.<camera>.pool.nets.{weight,bias}` and
//!   `obs_nets.<camera>.out.{weight,bias}` (LeRobot's head names).
//!
//! Mapping reference checkpoints: diffusion_policy's `MultiImageObsEncoder` stores the trunks
//! as `obs_encoder.key_model_map.<key>.*` (`key_model_map.rgb.*` when shared): rename
//! `key_model_map` to `obs_nets`. It also orders cameras by sorted key, so list the cameras
//! sorted in the spec to reproduce its feature layout. LeRobot's `rgb_encoder` keeps the trunk
//! as an `nn.Sequential` (`backbone.0` = `conv1`, `backbone.1` = `bn1`, `backbone.4..7` =
//! `layer1..4`) next to `pool.nets` and `out`.

use candle_core::{Tensor, D};
use candle_nn::VarBuilder;
use rand::RngCore;

use super::crop::{center_crop_with, random_crop, resize, ResizeMode};
use super::resnet::ResNet18;
use super::spatial_softmax::SpatialSoftmaxHead;
use super::{ImageNorm, PoolHead, VisionConfig};
use crate::config::{CameraSpec, ObsSpec};
use crate::{Error, Result};

/// How a trunk's feature map becomes a vector.
#[derive(Clone, Debug)]
enum Head {
    GlobalAvg,
    SpatialSoftmax(SpatialSoftmaxHead),
}

/// One trunk and its head.
#[derive(Clone, Debug)]
struct CameraNet {
    backbone: ResNet18,
    head: Head,
}

impl CameraNet {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let backbone = ResNet18::with_width(cfg.norm, cfg.width, vb.clone())?;
        let head = match &cfg.pool {
            PoolHead::GlobalAvg => Head::GlobalAvg,
            PoolHead::SpatialSoftmax {
                num_keypoints,
                out_dim,
                temperature,
            } => Head::SpatialSoftmax(SpatialSoftmaxHead::with_temperature(
                backbone.out_channels(),
                *num_keypoints,
                *out_dim,
                *temperature,
                vb,
            )?),
        };
        Ok(Self { backbone, head })
    }

    /// Preprocessed images (N, 3, h, w) in [-1, 1] -> (N, F).
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match &self.head {
            Head::GlobalAvg => self.backbone.forward_t(x, train),
            Head::SpatialSoftmax(head) => {
                head.forward_t(&self.backbone.forward_features(x, train)?, train)
            }
        }
    }
}

/// Images of every camera + low-dim vector -> one feature vector per sample.
#[derive(Clone, Debug)]
pub struct ObsEncoder {
    cameras: Vec<CameraSpec>,
    /// One per camera, or a single shared one.
    nets: Vec<CameraNet>,
    camera_dim: usize,
    low_dim: usize,
    image_norm: ImageNorm,
    /// Per camera, with [`ImageNorm::Normalizer`]: (1, 3, 1, 1) scale and offset.
    image_affines: Vec<Option<(Tensor, Tensor)>>,
}

impl ObsEncoder {
    /// Builds (or loads through `vb`) the encoder of `spec`; names as in the module docs.
    pub fn new(spec: &ObsSpec, vb: VarBuilder) -> Result<Self> {
        let mut nets = Vec::new();
        let mut camera_dim = 0;
        if !spec.cameras.is_empty() {
            let cfg = spec.vision.as_ref().ok_or_else(|| {
                Error::config("obs.cameras is set but obs.vision (the image encoder) is missing")
            })?;
            camera_dim = cfg.feature_dim();
            for (i, cam) in spec.cameras.iter().enumerate() {
                check_camera(cam)?;
                if spec.cameras[..i].iter().any(|c| c.name == cam.name) {
                    return Err(Error::config(format!(
                        "camera `{}` is listed twice in obs.cameras",
                        cam.name
                    )));
                }
            }
            let vb = vb.pp("obs_nets");
            if cfg.share_rgb_model {
                nets.push(CameraNet::new(cfg, vb.pp("rgb"))?);
            } else {
                for cam in &spec.cameras {
                    nets.push(CameraNet::new(cfg, vb.pp(&cam.name))?);
                }
            }
        }
        Ok(Self {
            cameras: spec.cameras.clone(),
            nets,
            camera_dim,
            low_dim: spec.low_dim_total(),
            image_norm: spec
                .vision
                .as_ref()
                .map(|v| v.image_norm)
                .unwrap_or_default(),
            image_affines: vec![None; spec.cameras.len()],
        })
    }

    /// How images in [0, 1] are mapped before the trunk.
    pub fn image_norm(&self) -> ImageNorm {
        self.image_norm
    }

    /// Sets camera `idx`'s per-channel map `x * scale + offset` (3 values each), used with
    /// [`ImageNorm::Normalizer`].
    pub fn set_image_affine(&mut self, idx: usize, scale: &Tensor, offset: &Tensor) -> Result<()> {
        let cam = self
            .cameras
            .get(idx)
            .ok_or_else(|| Error::config(format!("camera index {idx} out of range")))?;
        if scale.dims() != [3] || offset.dims() != [3] {
            return Err(Error::config(format!(
                "camera `{}`: the image normalizer needs 3 values per channel map, got scale \
                 {:?} and offset {:?}",
                cam.name,
                scale.dims(),
                offset.dims()
            )));
        }
        self.image_affines[idx] =
            Some((scale.reshape((1, 3, 1, 1))?, offset.reshape((1, 3, 1, 1))?));
        Ok(())
    }
    /// The cameras, in input order.
    pub fn cameras(&self) -> &[CameraSpec] {
        &self.cameras
    }

    /// Features one camera contributes.
    pub fn camera_dim(&self) -> usize {
        self.camera_dim
    }

    /// Size of the whole output vector (equals [`ObsSpec::feature_dim`]).
    pub fn feature_dim(&self) -> usize {
        self.cameras.len() * self.camera_dim + self.low_dim
    }

    /// Encodes all cameras and appends the low-dim vector: (N, [`Self::feature_dim`]).
    ///
    /// `images[i]` is camera i's batch (N, 3, height, width) in [0, 1]; `low_dim` is (N, D),
    /// already normalized, required when the spec has low-dim entries. `rng` draws the random
    /// crops and is required when `train` is set and a camera crops.
    /// [`Self::preprocess_cameras`] then [`Self::encode_preprocessed`].
    pub fn forward_t(
        &self,
        images: &[Tensor],
        low_dim: Option<&Tensor>,
        train: bool,
        rng: Option<&mut dyn RngCore>,
    ) -> Result<Tensor> {
        let xs = self.preprocess_cameras(images, train, rng)?;
        self.encode_preprocessed(&xs, low_dim, train)
    }

    /// Steps 1-4 of the pipeline for every camera (shape check, resize, crop, image map):
    /// the trunks' inputs (N, 3, h, w), camera by camera (the random crops are drawn from
    /// `rng` in that order).
    pub fn preprocess_cameras(
        &self,
        images: &[Tensor],
        train: bool,
        mut rng: Option<&mut dyn RngCore>,
    ) -> Result<Vec<Tensor>> {
        if images.len() != self.cameras.len() {
            return Err(Error::input(format!(
                "expected {} camera image batches ({}), got {}",
                self.cameras.len(),
                self.camera_names(),
                images.len()
            )));
        }
        let n = match images.first() {
            Some(x) => x.dim(0)?,
            None => return Ok(vec![]),
        };
        images
            .iter()
            .enumerate()
            .map(|(i, x)| self.preprocess(i, x, n, train, reborrow(&mut rng)))
            .collect()
    }

    /// Step 5 and the layout: the trunks and heads over preprocessed images (what
    /// [`Self::preprocess_cameras`] returns), then the low-dim vector appended.
    pub fn encode_preprocessed(
        &self,
        xs: &[Tensor],
        low_dim: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        if xs.len() != self.cameras.len() {
            return Err(Error::input(format!(
                "expected {} preprocessed camera batches ({}), got {}",
                self.cameras.len(),
                self.camera_names(),
                xs.len()
            )));
        }
        let n = match (xs.first(), low_dim) {
            (Some(x), _) => x.dim(0)?,
            (None, Some(l)) => l.dim(0)?,
            (None, None) => {
                return Err(Error::input(
                    "the observation has neither images nor a low-dim vector",
                ))
            }
        };
        let mut parts = Vec::with_capacity(self.cameras.len() + 1);
        if self.nets.len() == 1 && self.cameras.len() > 1 {
            // Shared trunk: one pass over all cameras when their crops have the same size.
            if xs.iter().all(|x| x.dims() == xs[0].dims()) {
                let f = self.nets[0].forward_t(&Tensor::cat(xs, 0)?, train)?;
                for i in 0..xs.len() {
                    parts.push(f.narrow(0, i * n, n)?);
                }
            } else {
                for x in xs {
                    parts.push(self.nets[0].forward_t(x, train)?);
                }
            }
        } else {
            for (i, x) in xs.iter().enumerate() {
                parts.push(self.nets[i].forward_t(x, train)?);
            }
        }
        match low_dim {
            Some(l) => {
                let dims = l.dims();
                if dims != [n, self.low_dim] {
                    return Err(Error::input(format!(
                        "low-dim observation: expected ({n}, {}), got {:?}",
                        self.low_dim,
                        l.shape()
                    )));
                }
                if self.low_dim > 0 {
                    parts.push(l.clone());
                }
            }
            None if self.low_dim > 0 => {
                return Err(Error::input(format!(
                    "the observation needs a low-dim vector of {} values",
                    self.low_dim
                )))
            }
            None => {}
        }
        if parts.len() == 1 {
            return Ok(parts.remove(0));
        }
        Ok(Tensor::cat(&parts, D::Minus1)?)
    }

    /// Encodes one camera's images (N, 3, height, width) in [0, 1] -> (N, [`Self::camera_dim`])
    /// (what [`Self::forward_t`] computes for that camera; lets a caller cache per-frame features).
    pub fn encode_camera(
        &self,
        idx: usize,
        images: &Tensor,
        train: bool,
        rng: Option<&mut dyn RngCore>,
    ) -> Result<Tensor> {
        if idx >= self.cameras.len() {
            return Err(Error::input(format!(
                "camera index {idx} out of range ({} cameras: {})",
                self.cameras.len(),
                self.camera_names()
            )));
        }
        let n = images.dim(0).unwrap_or(0);
        let x = self.preprocess(idx, images, n, train, rng)?;
        let net = if self.nets.len() == 1 {
            &self.nets[0]
        } else {
            &self.nets[idx]
        };
        net.forward_t(&x, train)
    }

    fn camera_names(&self) -> String {
        self.cameras
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Shape check, resize, crop and the image map.
    fn preprocess(
        &self,
        idx: usize,
        x: &Tensor,
        n: usize,
        train: bool,
        rng: Option<&mut dyn RngCore>,
    ) -> Result<Tensor> {
        let cam = &self.cameras[idx];
        if x.dims() != [n, 3, cam.height, cam.width] {
            return Err(Error::input(format!(
                "camera `{}`: expected images ({n}, 3, {}, {}), got {:?}",
                cam.name,
                cam.height,
                cam.width,
                x.shape()
            )));
        }
        let x = match cam.resize {
            Some((h, w)) if (h, w) != (cam.height, cam.width) => {
                let mode = if cam.resize_antialias {
                    ResizeMode::BilinearAntialias
                } else {
                    ResizeMode::Bilinear
                };
                resize(x, h, w, mode)?
            }
            _ => x.clone(),
        };
        let x = match cam.crop {
            None => x,
            Some((h, w)) if train => {
                let rng = rng.ok_or_else(|| {
                    Error::input(format!(
                        "camera `{}`: the training random crop needs an RNG",
                        cam.name
                    ))
                })?;
                random_crop(&x, h, w, rng)?
            }
            Some((h, w)) => center_crop_with(&x, h, w, cam.center_rounding)?,
        };
        match self.image_norm {
            ImageNorm::Symmetric => Ok(x.affine(2.0, -1.0)?),
            ImageNorm::Normalizer => {
                let (scale, offset) = self.image_affines[idx].as_ref().ok_or_else(|| {
                    Error::config(format!(
                        "camera `{}`: obs.vision.image_norm is `normalizer` but the policy's \
                         normalizer has no entry `{}`",
                        cam.name, cam.name
                    ))
                })?;
                Ok(x.broadcast_mul(scale)?.broadcast_add(offset)?)
            }
        }
    }
}

/// A shorter-lived copy of the optional RNG (for one camera's crop).
fn reborrow<'s>(rng: &'s mut Option<&mut dyn RngCore>) -> Option<&'s mut dyn RngCore> {
    match rng {
        Some(r) => Some(&mut **r),
        None => None,
    }
}

fn check_camera(cam: &CameraSpec) -> Result<()> {
    if cam.name.is_empty() || cam.name.contains('.') {
        return Err(Error::config(format!(
            "camera name `{}` must be non-empty and without `.` (it names the camera's weights)",
            cam.name
        )));
    }
    if cam.height == 0 || cam.width == 0 {
        return Err(Error::config(format!(
            "camera `{}`: image size {}x{} must be positive",
            cam.name, cam.height, cam.width
        )));
    }
    if let Some((h, w)) = cam.resize {
        if h == 0 || w == 0 {
            return Err(Error::config(format!(
                "camera `{}`: resize {h}x{w} must be positive",
                cam.name
            )));
        }
    }
    let (ph, pw) = cam.pre_crop_size();
    if let Some((h, w)) = cam.crop {
        if h == 0 || w == 0 || h > ph || w > pw {
            return Err(Error::config(format!(
                "camera `{}`: crop {h}x{w} does not fit its {ph}x{pw} images",
                cam.name
            )));
        }
    }
    Ok(())
}
