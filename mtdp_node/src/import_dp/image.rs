//! diffusion_policy's three image policies mapped onto our image-conditioned policy:
//! `DiffusionUnetHybridImagePolicy` and `DiffusionTransformerHybridImagePolicy` (robomimic's
//! `ObservationEncoder`) and `DiffusionUnetImagePolicy` (diffusion_policy's
//! `MultiImageObsEncoder`). The facts this module follows are listed, with their sources, in
//! `tests/fixtures/dp_image_FACTS.md`.
//!
//! # Observation layout we choose
//!
//! Our encoder emits, per observation step, the camera features in `obs.cameras` order and then
//! the low-dim vectors in `obs.low_dim` order. We list **both in `shape_meta['obs']` order**: so
//! `mtdp predict`'s `obs` input is the low-dim keys concatenated in shape_meta order (the order
//! the task yaml lists them), and each camera is the tensor named after its key. diffusion_policy
//! orders the features differently — robomimic keeps shape_meta order with low-dim keys where
//! they stand (`[agent_pos, image]`), `MultiImageObsEncoder` sorts (rgb keys sorted, then
//! low-dim keys sorted) — so the network's condition inputs are permuted to match ours:
//! every FiLM `model.*.cond_encoder.1.weight` of the UNet (after the `diffusion_step_embed_dim`
//! time columns, once per observation step) or the transformer's `model.cond_obs_emb.weight`.
//! The permuted network computes exactly the reference function.
//!
//! # Hybrid policies (robomimic `ObservationEncoder`)
//!
//! The encoder's settings are not in the cfg: diffusion_policy always builds robomimic's
//! `VisualCore(ResNet18Conv, SpatialSoftmax(32 keypoints), Linear(64, 64))` followed by the
//! encoder's ReLU, one per rgb key; only `crop_shape`, `obs_encoder_group_norm` and
//! `eval_fixed_crop` come from `cfg.policy`. Weights: `obs_nets.<key>.backbone.nets.<i>.*`
//! (the trunk as an `nn.Sequential`: child 0 `conv1`, 1 `bn1`, 4..7 `layer1..4`) become our
//! `obs_encoder.obs_nets.<key>.<torchvision name>`, `pool.nets.*` stays, `nets.3.*` (the Linear)
//! becomes `out.*`. robomimic registers the trunk and the pool twice (`nets.0.*`, `nets.1.*` are
//! the same tensors): one copy is kept and the other must be equal. The `pool.temperature`
//! buffer sets the softmax temperature; the `pos_x` / `pos_y` buffers must be the grid our head
//! builds. The eval crop (`eval_fixed_crop: true`) is a center crop with Python's round half to
//! even; `crop_shape: null` means no crop.
//!
//! # `DiffusionUnetImagePolicy` (`MultiImageObsEncoder`)
//!
//! Per rgb key: optional resize (`resize_shape`, bilinear; antialiased only with
//! [`ImportOptions::resize_antialias`]), optional crop (`crop_shape`; a center crop in eval when
//! `random_crop: true`, **no crop at all** when `random_crop: false`, a diffusion_policy bug we
//! reproduce), torchvision ResNet-18 with global average pooling (512 features). Weights
//! `key_model_map.<key>.*` (`key_model_map.rgb.*` with `share_rgb_model`) become
//! `obs_encoder.obs_nets.<key or rgb>.*`. With `share_rgb_model` the BatchNorm layers stay even
//! when `use_group_norm` is set (diffusion_policy only replaces them in per-key copies): we copy
//! that quirk and say so in the metadata note. Only `get_resnet('resnet18')` is supported (no R3M,
//! no per-key model dict, no other torchvision kwargs).
//!
//! # Normalization
//!
//! Low-dim keys and `action` keep diffusion_policy's per-key `scale` / `offset`. An rgb key's
//! range normalizer (one `scale` and one `offset` for every element) and, for
//! `imagenet_norm`, the ImageNet `Normalize` that follows it are folded into one affine map per
//! channel (our [`ImageNorm::Normalizer`]), applied after resize and crop (per-channel affine maps
//! commute with both).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use serde_json::Value as Json;

use super::mapping::{
    check_transformer, check_unet, class_name, size_value, Checks, Header, Mapped, Section,
};
use super::ImportOptions;
use crate::checkpoint::{check_declared_sizes, strict_var_builder, StrictWeights};
use crate::config::{CameraSpec, LowDimSpec, ObsSpec, PolicyConfig};
use crate::import_lerobot::weights::permute_condition_columns;
use crate::model::{dp_transformer, dp_unet, ModelConfig, TransformerDims};
use crate::normalizer::{Affine, LinearNormalizer};
use crate::policy::Policy;
use crate::vision::crop::CenterRounding;
use crate::vision::resnet::{feature_map_size, sequential_child_name, RESNET18_WIDTH};
use crate::vision::{ImageNorm, PoolHead, VisionConfig, VisionNorm};
use crate::{Error, Result};

/// The image policy classes this module maps.
pub const SUPPORTED: &[&str] = &[
    "DiffusionUnetHybridImagePolicy",
    "DiffusionTransformerHybridImagePolicy",
    "DiffusionUnetImagePolicy",
];

/// The networks the image policies build themselves (their cfg has no `model` section).
const UNET_TARGET: &str = "diffusion_policy.model.diffusion.conditional_unet1d.ConditionalUnet1D";
const TRANSFORMER_TARGET: &str =
    "diffusion_policy.model.diffusion.transformer_for_diffusion.TransformerForDiffusion";

/// torchvision's ImageNet statistics (`MultiImageObsEncoder` with `imagenet_norm`).
const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// Whether `class` (a policy `_target_`'s last component) is one of [`SUPPORTED`].
pub(crate) fn is_image_policy(class: &str) -> bool {
    SUPPORTED.contains(&class)
}

/// Whether the state_dict tensor `name` is read for an image policy's encoder (bookkeeping
/// buffers are not).
pub(crate) fn keeps_encoder_tensor(name: &str) -> bool {
    name.starts_with("obs_encoder.")
        && !name.ends_with(".num_batches_tracked")
        && !name.ends_with("._dummy_variable")
}

/// One `shape_meta['obs']` entry.
#[derive(Clone, Debug)]
struct ObsKey {
    name: String,
    kind: Kind,
}

#[derive(Clone, Copy, Debug)]
enum Kind {
    /// `type: rgb`, shape [3, h, w].
    Rgb { h: usize, w: usize },
    /// `type: low_dim` (or no type), shape [d].
    LowDim(usize),
}

/// `shape_meta['obs']`, in its order.
fn obs_keys(meta: &Section) -> Result<Vec<ObsKey>> {
    let obs = meta.sub("obs")?;
    let Some(entries) = obs.v.as_object() else {
        return Err(Error::config(format!("{} is not a mapping", obs.path)));
    };
    let mut out = Vec::new();
    for name in entries.keys() {
        let e = obs.sub(name)?;
        let shape = e
            .usize_list("shape")?
            .ok_or_else(|| Error::config(format!("{}.shape is missing", e.path)))?;
        let kind = match e.str_opt("type")?.unwrap_or("low_dim") {
            "rgb" => match shape.as_slice() {
                [3, h, w] if *h > 0 && *w > 0 => Kind::Rgb { h: *h, w: *w },
                s => {
                    return Err(Error::config(format!(
                        "{}.shape is {s:?}: an rgb key must be [3, height, width]",
                        e.path
                    )))
                }
            },
            "low_dim" => match shape.as_slice() {
                [d] if *d > 0 => Kind::LowDim(*d),
                s => {
                    return Err(Error::config(format!(
                        "{}.shape is {s:?}: only one-dimensional low-dim keys ([D]) are supported",
                        e.path
                    )))
                }
            },
            other => {
                return Err(Error::config(format!(
                    "{}.type `{other}` is not supported (rgb, low_dim)",
                    e.path
                )))
            }
        };
        if name == "action" || name == "obs" {
            return Err(Error::config(format!(
                "observation key `{name}` collides with our names for the action / the low-dim \
                 input"
            )));
        }
        out.push(ObsKey {
            name: name.clone(),
            kind,
        });
    }
    if out.is_empty() {
        return Err(Error::config(format!("{} is empty", obs.path)));
    }
    Ok(out)
}

/// The low-dim keys of `keys`, in their order.
fn low_dims(keys: &[ObsKey]) -> Vec<LowDimSpec> {
    keys.iter()
        .filter_map(|k| match k.kind {
            Kind::LowDim(dim) => Some(LowDimSpec {
                name: k.name.clone(),
                dim,
            }),
            Kind::Rgb { .. } => None,
        })
        .collect()
}

/// `shape_meta['action']['shape']` = [A].
fn action_dim(meta: &Section) -> Result<usize> {
    let a = meta.sub("action")?;
    match a.usize_list("shape")?.as_deref() {
        Some([d]) if *d > 0 => Ok(*d),
        other => Err(Error::config(format!(
            "{}.shape should be [action_dim], found {other:?}",
            a.path
        ))),
    }
}

/// A `[h, w]` value of the cfg (`key` names it in errors).
fn hw(sec: &Section, key: &str, v: &Json) -> Result<(usize, usize)> {
    match v.as_array().map(|a| a.as_slice()) {
        Some([h, w]) => match (size_value(h), size_value(w)) {
            (Some(h), Some(w)) if h > 0 && w > 0 => Ok((h, w)),
            _ => Err(sec.bad(key, "[height, width] of positive integers", v)),
        },
        _ => Err(sec.bad(key, "[height, width]", v)),
    }
}

/// The encoder as we rebuild it, with diffusion_policy's feature layout for the permutation.
struct Encoder {
    /// The rgb keys, in shape_meta order.
    cameras: Vec<CameraSpec>,
    /// The low-dim keys, in shape_meta order (the order `obs` concatenates them in).
    low_dim: Vec<LowDimSpec>,
    vision: Option<VisionConfig>,
    /// Whether the camera maps include torchvision's ImageNet `Normalize`.
    imagenet: bool,
    /// diffusion_policy's per-step features: (key, width) in its order.
    dp_layout: Vec<(String, usize)>,
    /// `obs_encoder.*` named as ours.
    tensors: BTreeMap<String, Tensor>,
    notes: Vec<String>,
}

/// Maps an image policy: `raw` holds the kept `model.*`, `obs_encoder.*` and normalizer
/// tensors. Returns the mapping and the tensors of our checkpoint.
pub(crate) fn map(
    header: &Header,
    raw: BTreeMap<String, Tensor>,
    opts: &ImportOptions,
) -> Result<(Mapped, BTreeMap<String, Tensor>)> {
    let policy = &header.policy;
    let class = header.class().to_string();
    let (horizon, n_obs_steps, n_action_steps) = header.horizons()?;
    let meta = match policy.sub("shape_meta") {
        Ok(m) => m,
        Err(_) => header.root.sub("shape_meta")?,
    };
    let action_dim = action_dim(&meta)?;
    let mut checks = Checks::default();
    let enc = match class.as_str() {
        "DiffusionUnetImagePolicy" => {
            multi_image(policy, obs_keys(&meta)?, &raw, opts, &mut checks)?
        }
        _ => robomimic(policy, obs_keys(&meta)?, &raw, &mut checks)?,
    };
    let Encoder {
        cameras,
        low_dim,
        vision,
        imagenet,
        dp_layout,
        tensors: enc_tensors,
        mut notes,
    } = enc;
    let obs = ObsSpec {
        cameras,
        low_dim,
        vision,
    };
    let per_step = obs.feature_dim();
    let dp_total: usize = dp_layout.iter().map(|(_, d)| d).sum();
    if dp_total != per_step {
        return Err(Error::config(format!(
            "internal: diffusion_policy's feature layout has {dp_total} values, ours {per_step}"
        )));
    }
    let order = column_order(&obs, &dp_layout)?;
    let identity = order.iter().enumerate().all(|(i, &o)| i == o);

    let (model, model_target) = if class == "DiffusionTransformerHybridImagePolicy" {
        if !header.flag("obs_as_cond", true)? {
            return Err(Error::config(
                "cfg.policy.obs_as_cond = false (observations by inpainting into the trajectory) \
                 is not supported: only obs_as_cond = true",
            ));
        }
        if header.flag("pred_action_steps_only", false)? {
            return Err(Error::config(
                "cfg.policy.pred_action_steps_only = true (the network predicts only the Ta \
                 executed steps) is not supported: our policies predict the whole horizon",
            ));
        }
        // defaults of DiffusionTransformerHybridImagePolicy.__init__
        let c = dp_transformer::Config {
            dims: TransformerDims {
                input_dim: action_dim,
                output_dim: action_dim,
                horizon,
                n_obs_steps,
                cond_dim: per_step,
                n_layer: policy.usize_or("n_layer", 8)?,
                n_head: policy.usize_or("n_head", 4)?,
                n_emb: policy.usize_or("n_emb", 256)?,
                p_drop_emb: policy.f64_or("p_drop_emb", 0.0)?,
                p_drop_attn: policy.f64_or("p_drop_attn", 0.3)?,
            },
            causal_attn: policy.bool_or("causal_attn", true)?,
            time_as_cond: policy.bool_or("time_as_cond", true)?,
            n_cond_layers: policy.usize_or("n_cond_layers", 0)?,
        };
        check_transformer(&c, "cfg.policy", &raw, &mut checks)?;
        (ModelConfig::DpTransformer(c), TRANSFORMER_TARGET)
    } else {
        if !header.flag("obs_as_global_cond", true)? {
            return Err(Error::config(
                "cfg.policy.obs_as_global_cond = false (observations by inpainting into the \
                 trajectory) is not supported: only obs_as_global_cond = true",
            ));
        }
        // defaults of DiffusionUnet{Hybrid,}ImagePolicy.__init__
        let c = dp_unet::Config {
            input_dim: action_dim,
            local_cond_dim: 0,
            global_cond_dim: per_step * n_obs_steps,
            n_obs_steps,
            diffusion_step_embed_dim: policy.usize_or("diffusion_step_embed_dim", 256)?,
            down_dims: policy
                .usize_list("down_dims")?
                .unwrap_or_else(|| vec![256, 512, 1024]),
            kernel_size: policy.usize_or("kernel_size", 5)?,
            n_groups: policy.usize_or("n_groups", 8)?,
            cond_predict_scale: policy.bool_or("cond_predict_scale", true)?,
        };
        check_unet(&c, "cfg.policy", &raw, &mut checks)?;
        (ModelConfig::DpUnet(c), UNET_TARGET)
    };

    // normalizer: low-dim keys and action as they are, cameras folded into one map each
    let mut norm = LinearNormalizer::default();
    for l in &obs.low_dim {
        norm.insert(
            l.name.clone(),
            vector_affine(&raw, &l.name, l.dim, &mut checks)?,
        );
    }
    norm.insert(
        "action",
        vector_affine(&raw, "action", action_dim, &mut checks)?,
    );
    for c in &obs.cameras {
        norm.insert(c.name.clone(), image_affine(&raw, &c.name, imagenet)?);
    }
    checks.finish()?;

    // network weights, with the condition columns in our order
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    for (name, t) in &raw {
        if name.starts_with("model.") {
            tensors.insert(name.clone(), t.clone());
        }
    }
    if !identity {
        let (lead, steps, which) = match &model {
            ModelConfig::DpUnet(c) => (c.diffusion_step_embed_dim, n_obs_steps, "unet"),
            _ => (0, 1, "transformer"),
        };
        for (name, t) in tensors.iter_mut() {
            let film = which == "unet" && name.ends_with(".cond_encoder.1.weight");
            if film || (which == "transformer" && name == "model.cond_obs_emb.weight") {
                *t = permute_condition_columns(t, lead, steps, &order)
                    .map_err(|e| Error::config(format!("`{name}`: {e}")))?;
            }
        }
        notes.push(format!(
            "Observation features: diffusion_policy's encoder emits [{}], ours [{}] (cameras, \
             then low-dim keys, each in shape_meta order; `obs` is the low-dim keys in that \
             order): the condition columns of the network were permuted to match.",
            dp_layout
                .iter()
                .map(|(k, _)| k.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            obs.cameras
                .iter()
                .map(|c| c.name.as_str())
                .chain(obs.low_dim.iter().map(|l| l.name.as_str()))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    tensors.extend(enc_tensors);

    let (schedule, sampler, scheduler_target) = header.scheduler()?;
    let config = PolicyConfig {
        model,
        schedule,
        sampler,
        horizon,
        n_obs_steps,
        n_action_steps,
        action_start: None,
        action_dim,
        obs,
        task: header.task()?,
    };
    // sizes first: `validate` adds them up
    check_declared_sizes(&config).map_err(Error::config)?;
    config.validate()?;
    // build it: every weight's name and shape checked against the config
    let weights = StrictWeights::new(
        tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.clone()))
            .collect(),
    );
    Policy::new(
        config.clone(),
        strict_var_builder(&weights, &Device::Cpu),
        norm.clone(),
    )
    .map_err(|e| Error::config(format!("the weights do not fit the mapped config: {e}")))?;
    weights
        .finish(&["model.", "obs_encoder."])
        .map_err(|e| Error::config(format!("the weights do not fit the mapped config: {e}")))?;
    tensors.extend(norm.to_tensors("normalizer."));
    Ok((
        Mapped {
            config,
            policy_target: header.policy_target.clone(),
            model_target: model_target.to_string(),
            scheduler_target,
            notes,
        },
        tensors,
    ))
}

/// For each of our per-step feature columns, the diffusion_policy column it reads.
fn column_order(obs: &ObsSpec, dp_layout: &[(String, usize)]) -> Result<Vec<usize>> {
    let mut offsets = BTreeMap::new();
    let mut off = 0;
    for (k, d) in dp_layout {
        offsets.insert(k.as_str(), (off, *d));
        off += d;
    }
    let cam_dim = obs.vision.as_ref().map(|v| v.feature_dim()).unwrap_or(0);
    let ours = obs
        .cameras
        .iter()
        .map(|c| (c.name.as_str(), cam_dim))
        .chain(obs.low_dim.iter().map(|l| (l.name.as_str(), l.dim)));
    let mut order = Vec::with_capacity(off);
    for (k, d) in ours {
        let (o, dd) = offsets.get(k).copied().ok_or_else(|| {
            Error::config(format!(
                "internal: `{k}` is not in diffusion_policy's feature layout"
            ))
        })?;
        if dd != d {
            return Err(Error::config(format!(
                "internal: `{k}` has {dd} features in diffusion_policy's layout, {d} in ours"
            )));
        }
        order.extend(o..o + d);
    }
    Ok(order)
}

/// Both halves of a normalizer entry, or an error naming the missing one.
fn norm_pair<'t>(raw: &'t BTreeMap<String, Tensor>, key: &str) -> Result<(&'t Tensor, &'t Tensor)> {
    let get = |part: &str| {
        let name = format!("normalizer.params_dict.{key}.{part}");
        raw.get(&name).ok_or_else(|| {
            Error::config(format!(
                "the state_dict has no `{name}` (was the normalizer never fitted?)"
            ))
        })
    };
    Ok((get("scale")?, get("offset")?))
}

/// A low-dim key's (or the action's) map, `dim` values each.
fn vector_affine(
    raw: &BTreeMap<String, Tensor>,
    key: &str,
    dim: usize,
    checks: &mut Checks,
) -> Result<Affine> {
    let (s, o) = norm_pair(raw, key)?;
    for (part, t) in [("scale", s), ("offset", o)] {
        checks.eq(
            &format!("size of `normalizer.params_dict.{key}.{part}` (shape_meta)"),
            dim,
            t.elem_count(),
        );
    }
    Ok(Affine {
        scale: s.to_dtype(DType::F32)?.flatten_all()?,
        offset: o.to_dtype(DType::F32)?.flatten_all()?,
    })
}

/// The one value of an image normalizer part: diffusion_policy applies `x * scale + offset`
/// after `x.reshape(-1, scale.shape[0])`, which is per channel only for a single value (or
/// equal values).
fn single_value(t: &Tensor, name: &str) -> Result<f64> {
    let v = t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    match v.first() {
        Some(&first) if v.iter().all(|x| *x == first) && first.is_finite() => Ok(first),
        _ => Err(Error::config(format!(
            "`{name}` holds {v:?}: an image normalizer must be one finite value for every \
             element (diffusion_policy's image range normalizer: scale [2], offset [-1])"
        ))),
    }
}

/// A camera's per-channel map from [0, 1]: diffusion_policy's range normalizer, then (with
/// `imagenet`) `(x - mean[c]) / std[c]`.
fn image_affine(raw: &BTreeMap<String, Tensor>, key: &str, imagenet: bool) -> Result<Affine> {
    let (s, o) = norm_pair(raw, key)?;
    let s = single_value(s, &format!("normalizer.params_dict.{key}.scale"))?;
    let o = single_value(o, &format!("normalizer.params_dict.{key}.offset"))?;
    let (scale, offset): (Vec<f32>, Vec<f32>) = (0..3)
        .map(|c| {
            let (m, d) = if imagenet {
                (IMAGENET_MEAN[c], IMAGENET_STD[c])
            } else {
                (0.0, 1.0)
            };
            ((s / d) as f32, ((o - m) / d) as f32)
        })
        .unzip();
    Ok(Affine {
        scale: Tensor::new(scale, &Device::Cpu)?,
        offset: Tensor::new(offset, &Device::Cpu)?,
    })
}

/// An error for a state_dict tensor the encoder mapping does not know.
fn unknown(name: &str, what: &str) -> Error {
    Error::config(format!(
        "state_dict tensor `{name}` is not part of {what} as this importer knows it"
    ))
}

/// Whether a trunk's weights hold BatchNorm running statistics (else GroupNorm).
fn has_batch_norm(tensors: &BTreeMap<String, Tensor>, net_prefix: &str) -> bool {
    tensors.contains_key(&format!("{net_prefix}.bn1.running_mean"))
}

fn norm_name(n: VisionNorm) -> &'static str {
    match n {
        VisionNorm::GroupNorm => "GroupNorm",
        VisionNorm::BatchNorm => "BatchNorm",
    }
}

/// The hybrids' robomimic `ObservationEncoder`.
fn robomimic(
    policy: &Section,
    keys: Vec<ObsKey>,
    raw: &BTreeMap<String, Tensor>,
    checks: &mut Checks,
) -> Result<Encoder> {
    const WHAT: &str = "robomimic's ObservationEncoder(VisualCore(ResNet18Conv, SpatialSoftmax, \
                        Linear)) that diffusion_policy's hybrid policies build";
    // defaults of the hybrid policies' __init__: crop_shape (76, 76)
    let crop = match policy.v.get("crop_shape") {
        None => Some((76, 76)),
        Some(Json::Null) => None,
        Some(v) => Some(hw(policy, "crop_shape", v)?),
    };
    let group_norm = policy.bool_or("obs_encoder_group_norm", false)?;
    let eval_fixed_crop = policy.bool_or("eval_fixed_crop", false)?;
    let mut notes = Vec::new();
    let mut cameras = Vec::new();
    let mut dp_layout = Vec::new();
    let rgb: Vec<&str> = keys
        .iter()
        .filter(|k| matches!(k.kind, Kind::Rgb { .. }))
        .map(|k| k.name.as_str())
        .collect();

    // weights: ours by name, and the aliases to compare
    let mut tensors = BTreeMap::new();
    let mut buffers = BTreeMap::new();
    let mut aliases = Vec::new();
    for (name, t) in raw {
        let Some(rest) = name.strip_prefix("obs_encoder.") else {
            continue;
        };
        let rest = rest
            .strip_prefix("obs_nets.")
            .ok_or_else(|| unknown(name, WHAT))?;
        let (cam, inner) = rest.split_once('.').ok_or_else(|| unknown(name, WHAT))?;
        if !rgb.contains(&cam) {
            return Err(Error::config(format!(
                "state_dict tensor `{name}` is the encoder of `{cam}`, which is not an rgb key of \
                 shape_meta (rgb keys: {})",
                rgb.join(", ")
            )));
        }
        let ours = |inner: &str| -> Result<String> {
            let tail = if let Some(b) = inner.strip_prefix("backbone.nets.") {
                let (idx, tail) = b.split_once('.').ok_or_else(|| unknown(name, WHAT))?;
                let child = sequential_child_name(idx).ok_or_else(|| unknown(name, WHAT))?;
                format!("{child}.{tail}")
            } else if matches!(
                inner,
                "pool.nets.weight"
                    | "pool.nets.bias"
                    | "pool.temperature"
                    | "pool.pos_x"
                    | "pool.pos_y"
            ) {
                inner.to_string()
            } else if let Some(p) = inner.strip_prefix("nets.3.") {
                match p {
                    "weight" | "bias" => format!("out.{p}"),
                    _ => return Err(unknown(name, WHAT)),
                }
            } else {
                return Err(unknown(name, WHAT));
            };
            Ok(format!("obs_encoder.obs_nets.{cam}.{tail}"))
        };
        if let Some(a) = inner.strip_prefix("nets.0.") {
            aliases.push((
                name.clone(),
                format!("obs_encoder.obs_nets.{cam}.backbone.{a}"),
            ));
            ours(&format!("backbone.{a}"))?;
        } else if let Some(a) = inner.strip_prefix("nets.1.") {
            aliases.push((name.clone(), format!("obs_encoder.obs_nets.{cam}.pool.{a}")));
            ours(&format!("pool.{a}"))?;
        } else if matches!(inner, "pool.temperature" | "pool.pos_x" | "pool.pos_y") {
            // buffers: read into the config and checked below, not weights of ours
            buffers.insert(ours(inner)?, t.clone());
        } else {
            tensors.insert(ours(inner)?, t.clone());
        }
    }
    for (alias, canonical) in &aliases {
        let (a, c) = match (raw.get(alias), raw.get(canonical)) {
            (Some(a), Some(c)) => (a, c),
            _ => {
                return Err(Error::config(format!(
                    "state_dict tensor `{alias}` has no `{canonical}` beside it (robomimic's \
                     VisualCore registers its backbone and pool twice)"
                )))
            }
        };
        if !same_values(a, c)? {
            return Err(Error::config(format!(
                "state_dict tensors `{alias}` and `{canonical}` differ, but they are one tensor \
                 in robomimic's VisualCore (its backbone / pool registered twice)"
            )));
        }
    }

    // the heads: one configuration for all cameras
    let mut head: Option<(usize, usize, f64, VisionNorm, String)> = None;
    let want = if group_norm {
        VisionNorm::GroupNorm
    } else {
        VisionNorm::BatchNorm
    };
    let mut wrong_norm = Vec::new();
    for key in &keys {
        match key.kind {
            Kind::LowDim(d) => dp_layout.push((key.name.clone(), d)),
            Kind::Rgb { h, w } => {
                let cam = &key.name;
                if let Some((ch, cw)) = crop {
                    if ch >= h || cw >= w {
                        return Err(Error::config(format!(
                            "cfg.policy.crop_shape [{ch}, {cw}] must be smaller than rgb key \
                             `{cam}`'s {h}x{w} images (diffusion_policy's and robomimic's \
                             CropRandomizer assert it)"
                        )));
                    }
                }
                let mut spec = CameraSpec::new(cam.clone(), h, w, crop);
                spec.center_rounding = CenterRounding::HalfEven;
                let p = format!("obs_encoder.obs_nets.{cam}");
                let get = |n: &str| {
                    let name = format!("{p}.{n}");
                    tensors.get(&name).or(buffers.get(&name)).ok_or_else(|| {
                        Error::config(format!(
                            "the state_dict has no `obs_encoder.obs_nets.{cam}.{}` (rgb key \
                             `{cam}`'s encoder)",
                            robomimic_name(n)
                        ))
                    })
                };
                let kp = get("pool.nets.weight")?.dim(0)?;
                let out = get("out.weight")?;
                let out_dim = out.dim(0)?;
                checks.eq(
                    &format!("inputs of `{p}.nets.3.weight` vs 2 x keypoints"),
                    2 * kp,
                    out.dims().get(1).copied().unwrap_or(0),
                );
                let temp = get("pool.temperature")?;
                let temperature = single_value(temp, &format!("{p}.pool.temperature"))?;
                let (nh, nw) = spec.network_size();
                let (fh, fw) = feature_map_size(nh, nw);
                check_grid(get("pool.pos_x")?, get("pool.pos_y")?, &p, (fh, fw), checks)?;
                let norm = if has_batch_norm(&tensors, &p) {
                    VisionNorm::BatchNorm
                } else {
                    VisionNorm::GroupNorm
                };
                if norm != want {
                    wrong_norm.push(format!("`{cam}`"));
                }
                match &head {
                    None => head = Some((kp, out_dim, temperature, norm, cam.clone())),
                    Some((k0, o0, t0, n0, c0)) => {
                        if (*k0, *o0, *n0) != (kp, out_dim, norm) || *t0 != temperature {
                            return Err(Error::config(format!(
                                "the encoders of `{c0}` and `{cam}` differ ({k0} vs {kp} \
                                 keypoints, {o0} vs {out_dim} features, temperature {t0} vs \
                                 {temperature}, {} vs {}): our encoder has one configuration \
                                 for all cameras",
                                norm_name(*n0),
                                norm_name(norm)
                            )));
                        }
                    }
                }
                dp_layout.push((cam.clone(), out_dim));
                cameras.push(spec);
            }
        }
    }
    if !wrong_norm.is_empty() {
        checks.push(format!(
            "obs_encoder_group_norm: the cfg says {group_norm} ({}), the weights of rgb key(s) {} \
             hold {}",
            norm_name(want),
            wrong_norm.join(", "),
            match want {
                VisionNorm::GroupNorm => "BatchNorm running statistics",
                VisionNorm::BatchNorm => "no BatchNorm running statistics (GroupNorm)",
            }
        ));
    }
    if crop.is_some() && !eval_fixed_crop && !cameras.is_empty() {
        notes.push(
            "cfg.policy.eval_fixed_crop is false: diffusion_policy's robomimic CropRandomizer \
             crops at random in evaluation too; this checkpoint takes the center crop."
                .to_string(),
        );
    }
    let vision = head.map(|(kp, out_dim, temperature, norm, _)| VisionConfig {
        norm,
        pool: PoolHead::SpatialSoftmax {
            num_keypoints: kp,
            out_dim,
            temperature,
        },
        share_rgb_model: false,
        width: RESNET18_WIDTH,
        image_norm: ImageNorm::Normalizer,
    });
    Ok(Encoder {
        cameras,
        low_dim: low_dims(&keys),
        vision,
        imagenet: false,
        dp_layout,
        tensors,
        notes,
    })
}

/// robomimic's name of one of our per-camera tensor names (for error messages).
fn robomimic_name(ours: &str) -> String {
    match ours.strip_prefix("out.") {
        Some(p) => format!("nets.3.{p}"),
        None => ours.to_string(),
    }
}

/// Whether two tensors hold the same shape and values.
fn same_values(a: &Tensor, b: &Tensor) -> Result<bool> {
    if a.dims() != b.dims() {
        return Ok(false);
    }
    let a = a.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let b = b.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(a.iter()
        .zip(&b)
        .all(|(x, y)| x.to_bits() == y.to_bits() || x == y))
}

/// robomimic's SpatialSoftmax grid buffers `pos_x`, `pos_y` (each `(1, h*w)`) must be the grid
/// our head rebuilds: `pos_x[y*w + x] = linspace(-1, 1, w)[x]`, `pos_y[y*w + x] =
/// linspace(-1, 1, h)[y]`. `p` is the camera's tensor prefix.
fn check_grid(
    pos_x: &Tensor,
    pos_y: &Tensor,
    p: &str,
    (h, w): (usize, usize),
    checks: &mut Checks,
) -> Result<()> {
    let n = pos_x.elem_count();
    if n != h * w || pos_y.elem_count() != h * w {
        checks.push(format!(
            "`{p}.pool.pos_x` / `pos_y` have {n} / {} positions, but the cfg's image and crop \
             sizes give a {h}x{w} feature map ({} positions): the cfg does not match the trained \
             encoder",
            pos_y.elem_count(),
            h * w
        ));
        return Ok(());
    }
    let lin = |k: usize, len: usize| {
        if len <= 1 {
            -1.0
        } else {
            -1.0 + 2.0 * k as f64 / (len - 1) as f64
        }
    };
    for (t, is_x) in [(pos_x, true), (pos_y, false)] {
        let v = t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        for (i, got) in v.iter().enumerate() {
            let (y, x) = (i / w, i % w);
            let want = if is_x { lin(x, w) } else { lin(y, h) };
            if (got - want).abs() > 1e-6 {
                return Err(Error::config(format!(
                    "`{p}.pool.{}`[{i}] is {got}, expected {want}: the keypoint grid is not \
                     robomimic's meshgrid(linspace(-1, 1, {w}), linspace(-1, 1, {h})) layout",
                    if is_x { "pos_x" } else { "pos_y" }
                )));
            }
        }
    }
    Ok(())
}

/// A `resize_shape` / `crop_shape` of `MultiImageObsEncoder`: `[h, w]`, null, or one per key.
fn per_key_hw(enc: &Section, key: &str, cam: &str) -> Result<Option<(usize, usize)>> {
    match enc.raw(key) {
        None => Ok(None),
        Some(Json::Object(m)) => {
            let v = m.get(cam).ok_or_else(|| {
                Error::config(format!(
                    "{}.{key} is a per-key mapping without an entry for rgb key `{cam}`",
                    enc.path
                ))
            })?;
            Ok(Some(hw(enc, &format!("{key}.{cam}"), v)?))
        }
        Some(v) => Ok(Some(hw(enc, key, v)?)),
    }
}

/// `DiffusionUnetImagePolicy`'s `MultiImageObsEncoder`.
fn multi_image(
    policy: &Section,
    keys: Vec<ObsKey>,
    raw: &BTreeMap<String, Tensor>,
    opts: &ImportOptions,
    checks: &mut Checks,
) -> Result<Encoder> {
    const WHAT: &str = "diffusion_policy's MultiImageObsEncoder with a torchvision resnet18";
    let enc = policy.sub("obs_encoder")?;
    let target = enc
        .str_opt("_target_")?
        .ok_or_else(|| Error::config("cfg.policy.obs_encoder._target_ is missing"))?;
    if class_name(target) != "MultiImageObsEncoder" {
        return Err(Error::config(format!(
            "cfg.policy.obs_encoder._target_ `{target}` is not supported: only diffusion_policy's \
             MultiImageObsEncoder"
        )));
    }
    // the encoder reads its own shape_meta (a copy of the policy's)
    let keys = match enc.sub("shape_meta") {
        Ok(m) => obs_keys(&m)?,
        Err(_) => keys,
    };
    let model = enc.sub("rgb_model")?;
    let Some(model_target) = model.str_opt("_target_")? else {
        return Err(Error::config(
            "cfg.policy.obs_encoder.rgb_model is a per-key mapping of models (no `_target_`): \
             only one get_resnet('resnet18') model, shared or copied per rgb key, is supported",
        ));
    };
    let r3m = "R3M (diffusion_policy's get_r3m) is not supported: only torchvision's resnet18 \
               through get_resnet";
    match class_name(model_target) {
        "get_resnet" => {}
        "get_r3m" => {
            return Err(Error::config(format!(
                "cfg.policy.obs_encoder.rgb_model._target_ `{model_target}`: {r3m}"
            )))
        }
        _ => {
            return Err(Error::config(format!(
                "cfg.policy.obs_encoder.rgb_model._target_ `{model_target}` is not supported: \
                 only diffusion_policy's get_resnet with name resnet18"
            )))
        }
    }
    match model.str_opt("name")? {
        Some("resnet18") => {}
        Some(other) => {
            return Err(Error::config(format!(
                "cfg.policy.obs_encoder.rgb_model.name `{other}` is not supported: only resnet18"
            )))
        }
        None => {
            return Err(Error::config(
                "cfg.policy.obs_encoder.rgb_model.name is missing (only resnet18 is supported)",
            ))
        }
    }
    if let Some(w @ ("r3m" | "R3M")) = model.str_opt("weights")? {
        return Err(Error::config(format!(
            "cfg.policy.obs_encoder.rgb_model.weights `{w}`: {r3m}"
        )));
    }
    if let Some(obj) = model.v.as_object() {
        if let Some(k) = obj
            .keys()
            .find(|k| !matches!(k.as_str(), "_target_" | "name" | "weights"))
        {
            return Err(Error::config(format!(
                "cfg.policy.obs_encoder.rgb_model.{k} (passed on to torchvision's resnet18) is \
                 not supported"
            )));
        }
    }
    let random_crop = enc.bool_or("random_crop", true)?;
    let use_group_norm = enc.bool_or("use_group_norm", false)?;
    let share = enc.bool_or("share_rgb_model", false)?;
    let imagenet = enc.bool_or("imagenet_norm", false)?;
    let norm = if use_group_norm && !share {
        VisionNorm::GroupNorm
    } else {
        VisionNorm::BatchNorm
    };
    let mut notes = Vec::new();
    if share && use_group_norm {
        notes.push(
            "cfg.policy.obs_encoder has share_rgb_model and use_group_norm: diffusion_policy \
             replaces BatchNorm by GroupNorm only in per-key model copies, so the shared resnet \
             keeps BatchNorm; so does this checkpoint."
                .to_string(),
        );
    }

    let mut cameras = Vec::new();
    let mut rgb = Vec::new();
    let mut low = Vec::new();
    let mut resized = false;
    let mut dropped_crop = false;
    for key in &keys {
        match key.kind {
            Kind::LowDim(d) => low.push((key.name.clone(), d)),
            Kind::Rgb { h, w } => {
                let cam = &key.name;
                let resize = per_key_hw(&enc, "resize_shape", cam)?;
                let crop = per_key_hw(&enc, "crop_shape", cam)?;
                let (ph, pw) = resize.unwrap_or((h, w));
                let crop = match crop {
                    Some((ch, cw)) if random_crop => {
                        if ch >= ph || cw >= pw {
                            return Err(Error::config(format!(
                                "cfg.policy.obs_encoder.crop_shape [{ch}, {cw}] must be smaller \
                                 than rgb key `{cam}`'s {ph}x{pw} images after the resize \
                                 (diffusion_policy's CropRandomizer asserts it)"
                            )));
                        }
                        Some((ch, cw))
                    }
                    Some(_) => {
                        dropped_crop = true;
                        None
                    }
                    None => None,
                };
                let mut spec = CameraSpec::new(cam.clone(), h, w, crop);
                spec.resize = resize;
                spec.resize_antialias = opts.resize_antialias;
                spec.center_rounding = CenterRounding::HalfEven;
                resized |= resize.is_some_and(|r| r != (h, w));
                rgb.push(cam.clone());
                cameras.push(spec);
            }
        }
    }
    if share {
        if let Some(first) = cameras.first() {
            if let Some(c) = cameras
                .iter()
                .find(|c| c.network_size() != first.network_size())
            {
                return Err(Error::config(format!(
                    "share_rgb_model with rgb keys `{}` ({:?}) and `{}` ({:?}) of different \
                     sizes after resize and crop: diffusion_policy batches them through one \
                     resnet and cannot run this",
                    first.name,
                    first.network_size(),
                    c.name,
                    c.network_size()
                )));
            }
        }
    }
    if resized {
        notes.push(if opts.resize_antialias {
            "resize_shape: resized with antialiasing (torchvision >= 0.17, chosen with \
             --resize-antialias)."
                .to_string()
        } else {
            "resize_shape: resized without antialiasing, as the torchvision 0.13 that \
             diffusion_policy pins did for tensors; import with --resize-antialias for a \
             checkpoint trained with torchvision >= 0.17."
                .to_string()
        });
    }
    if dropped_crop {
        notes.push(
            "cfg.policy.obs_encoder.random_crop is false: diffusion_policy then applies no crop \
             at all (its CenterCrop is overwritten by the normalizer), and neither does this \
             checkpoint."
                .to_string(),
        );
    }

    // weights
    let nets: Vec<String> = if share {
        vec!["rgb".to_string()]
    } else {
        rgb.clone()
    };
    let mut tensors = BTreeMap::new();
    for (name, t) in raw {
        let Some(rest) = name.strip_prefix("obs_encoder.") else {
            continue;
        };
        let rest = rest
            .strip_prefix("key_model_map.")
            .ok_or_else(|| unknown(name, WHAT))?;
        let (net, tv) = rest.split_once('.').ok_or_else(|| unknown(name, WHAT))?;
        if !nets.iter().any(|n| n == net) {
            return Err(Error::config(format!(
                "state_dict tensor `{name}` is a model for `{net}`, but with share_rgb_model \
                 {share} the encoder has models for: {}",
                nets.join(", ")
            )));
        }
        let trunk = ["conv1.", "bn1.", "layer1.", "layer2.", "layer3.", "layer4."];
        if !trunk.iter().any(|p| tv.starts_with(p)) {
            return Err(unknown(name, WHAT));
        }
        tensors.insert(format!("obs_encoder.obs_nets.{net}.{tv}"), t.clone());
    }
    for net in &nets {
        let bn = has_batch_norm(&tensors, &format!("obs_encoder.obs_nets.{net}"));
        let got = if bn {
            VisionNorm::BatchNorm
        } else {
            VisionNorm::GroupNorm
        };
        if got != norm {
            checks.push(format!(
                "obs_encoder.use_group_norm / share_rgb_model: the cfg says {} (use_group_norm \
                 {use_group_norm}, share_rgb_model {share}), the weights of \
                 `key_model_map.{net}` hold {}",
                norm_name(norm),
                norm_name(got)
            ));
        }
    }
    let vision = (!cameras.is_empty()).then_some(VisionConfig {
        norm,
        pool: PoolHead::GlobalAvg,
        share_rgb_model: share,
        width: RESNET18_WIDTH,
        image_norm: ImageNorm::Normalizer,
    });
    let feat = vision.as_ref().map(|v| v.feature_dim()).unwrap_or(0);
    // diffusion_policy's order: rgb keys sorted, then low-dim keys sorted
    let mut sorted_rgb = rgb.clone();
    sorted_rgb.sort();
    low.sort();
    let dp_layout = sorted_rgb
        .into_iter()
        .map(|k| (k, feat))
        .chain(low)
        .collect();
    Ok(Encoder {
        cameras,
        low_dim: low_dims(&keys),
        vision,
        imagenet,
        dp_layout,
        tensors,
        notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensors(entries: &[(&str, &[f32])]) -> BTreeMap<String, Tensor> {
        entries
            .iter()
            .map(|(k, v)| (k.to_string(), Tensor::new(*v, &Device::Cpu).unwrap()))
            .collect()
    }

    #[test]
    fn image_maps_fold_the_range_normalizer_and_imagenet() {
        let raw = tensors(&[
            ("normalizer.params_dict.image.scale", &[2.0]),
            ("normalizer.params_dict.image.offset", &[-1.0]),
        ]);
        let a = image_affine(&raw, "image", false).unwrap();
        assert_eq!(a.scale.to_vec1::<f32>().unwrap(), [2.0; 3]);
        assert_eq!(a.offset.to_vec1::<f32>().unwrap(), [-1.0; 3]);
        let a = image_affine(&raw, "image", true).unwrap();
        let (s, o) = (
            a.scale.to_vec1::<f32>().unwrap(),
            a.offset.to_vec1::<f32>().unwrap(),
        );
        for c in 0..3 {
            // ((2x - 1) - mean) / std at x = 0 and x = 1
            let want = |x: f64| ((2.0 * x - 1.0) - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            assert!((o[c] as f64 - want(0.0)).abs() < 1e-5);
            assert!(((s[c] + o[c]) as f64 - want(1.0)).abs() < 1e-5);
        }
        // a per-element vector is not a per-channel map
        let raw = tensors(&[
            ("normalizer.params_dict.image.scale", &[2.0, 1.0, 2.0]),
            ("normalizer.params_dict.image.offset", &[-1.0, -1.0, -1.0]),
        ]);
        let e = image_affine(&raw, "image", false).unwrap_err().to_string();
        assert!(e.contains("one finite value"), "{e}");
    }

    #[test]
    fn column_order_maps_ours_onto_the_reference_layout() {
        let obs = ObsSpec {
            cameras: vec![
                CameraSpec::new("wrist", 8, 8, None),
                CameraSpec::new("top", 8, 8, None),
            ],
            low_dim: vec![
                LowDimSpec {
                    name: "vel".into(),
                    dim: 1,
                },
                LowDimSpec {
                    name: "pos".into(),
                    dim: 2,
                },
            ],
            vision: Some(VisionConfig {
                pool: PoolHead::SpatialSoftmax {
                    num_keypoints: 1,
                    out_dim: 2,
                    temperature: 1.0,
                },
                ..VisionConfig::default()
            }),
        };
        // reference: [top(2), wrist(2), pos(2), vel(1)]
        let dp: Vec<(String, usize)> = [("top", 2), ("wrist", 2), ("pos", 2), ("vel", 1)]
            .iter()
            .map(|(k, d)| (k.to_string(), *d))
            .collect();
        assert_eq!(column_order(&obs, &dp).unwrap(), [2, 3, 0, 1, 6, 4, 5]);
    }

    #[test]
    fn bookkeeping_buffers_are_not_read() {
        assert!(keeps_encoder_tensor(
            "obs_encoder.obs_nets.image.backbone.nets.0.weight"
        ));
        assert!(!keeps_encoder_tensor(
            "obs_encoder.obs_nets.image.backbone.nets.1.num_batches_tracked"
        ));
        assert!(!keeps_encoder_tensor("obs_encoder._dummy_variable"));
        assert!(!keeps_encoder_tensor("model.mask"));
    }
}
