//! LeRobot's `config.json` (a `DiffusionConfig` saved by `save_pretrained`) read field by field.
//!
//! Every field that changes what inference computes is read and checked; fields that only
//! matter to training or to the hub are listed in [`IGNORED`]; any other field is refused, so a
//! newer LeRobot that adds a behaviour-changing option fails with a line naming it instead of
//! being served wrongly. No default of any LeRobot version is assumed: a missing inference
//! field is an error (defaults changed across versions).

use std::collections::BTreeMap;

use serde_json::Value as Json;

use crate::{Error, Result};

/// Fields that do not change inference (training, optimizer, hub and device options).
pub const IGNORED: &[&str] = &[
    "type",
    "device",
    "use_amp",
    "use_peft",
    "push_to_hub",
    "repo_id",
    "private",
    "tags",
    "license",
    "pretrained_path",
    "drop_n_last_frames",
    "crop_is_random",
    "pretrained_backbone_weights",
    "compile_model",
    "compile_mode",
    "do_mask_loss_for_padding",
    "optimizer_lr",
    "optimizer_betas",
    "optimizer_eps",
    "optimizer_weight_decay",
    "scheduler_name",
    "scheduler_warmup_steps",
];

/// The fields read (everything else but [`IGNORED`] is refused).
const READ: &[&str] = &[
    "n_obs_steps",
    "horizon",
    "n_action_steps",
    "input_features",
    "output_features",
    "normalization_mapping",
    "vision_backbone",
    "resize_shape",
    "crop_ratio",
    "crop_shape",
    "use_group_norm",
    "spatial_softmax_num_keypoints",
    "use_separate_rgb_encoder_per_camera",
    "down_dims",
    "kernel_size",
    "n_groups",
    "diffusion_step_embed_dim",
    "use_film_scale_modulation",
    "noise_scheduler_type",
    "num_train_timesteps",
    "beta_schedule",
    "beta_start",
    "beta_end",
    "prediction_type",
    "clip_sample",
    "clip_sample_range",
    "num_inference_steps",
];

/// LeRobot's feature types.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum FeatureType {
    State,
    Visual,
    Env,
    Action,
}

impl FeatureType {
    /// The type of a LeRobot feature type name (`STATE`, `VISUAL`, `ENV`, `ACTION`).
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "STATE" => Self::State,
            "VISUAL" => Self::Visual,
            "ENV" => Self::Env,
            "ACTION" => Self::Action,
            _ => return None,
        })
    }

    /// The name used in `normalization_mapping`.
    pub fn name(self) -> &'static str {
        match self {
            Self::State => "STATE",
            Self::Visual => "VISUAL",
            Self::Env => "ENV",
            Self::Action => "ACTION",
        }
    }
}

/// LeRobot's normalization modes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormMode {
    Identity,
    MeanStd,
    MinMax,
    /// 1st / 99th percentiles (`q01`, `q99`).
    Quantiles,
    /// 10th / 90th percentiles (`q10`, `q90`).
    Quantile10,
}

impl NormMode {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "IDENTITY" => Self::Identity,
            "MEAN_STD" => Self::MeanStd,
            "MIN_MAX" => Self::MinMax,
            "QUANTILES" => Self::Quantiles,
            "QUANTILE10" => Self::Quantile10,
            _ => return None,
        })
    }
    pub const NAMES: &'static str = "IDENTITY, MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10";
}

/// One input or output feature.
#[derive(Clone, Debug, PartialEq)]
pub struct Feature {
    pub key: String,
    pub kind: FeatureType,
    pub shape: Vec<usize>,
}

/// The noise scheduler class LeRobot builds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SchedulerType {
    Ddpm,
    Ddim,
}

/// The inference-relevant content of a LeRobot `DiffusionConfig`.
#[derive(Clone, Debug)]
pub struct LeRobotConfig {
    pub n_obs_steps: usize,
    pub horizon: usize,
    pub n_action_steps: usize,
    /// In `input_features` order.
    pub inputs: Vec<Feature>,
    pub action: Feature,
    pub normalization: BTreeMap<FeatureType, NormMode>,
    pub resize_shape: Option<(usize, usize)>,
    pub crop_shape: Option<(usize, usize)>,
    pub use_group_norm: bool,
    pub num_keypoints: usize,
    pub separate_encoders: bool,
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    pub diffusion_step_embed_dim: usize,
    pub film_scale: bool,
    pub scheduler: SchedulerType,
    pub num_train_timesteps: usize,
    pub beta_schedule: String,
    pub beta_start: f64,
    pub beta_end: f64,
    pub prediction_type: String,
    pub clip_sample: bool,
    pub clip_sample_range: f64,
    pub num_inference_steps: usize,
}

/// The largest size accepted for any dimension (as for our own checkpoints).
const MAX_SIZE: u64 = crate::checkpoint::limits::MAX_INT;

struct Fields<'a> {
    obj: &'a serde_json::Map<String, Json>,
}

impl<'a> Fields<'a> {
    fn get(&self, key: &str) -> Result<&'a Json> {
        self.obj.get(key).ok_or_else(|| {
            Error::config(format!(
                "config.json: `{key}` is missing (every inference field is read from the file; \
                 LeRobot's defaults changed between versions)"
            ))
        })
    }
    fn bad(key: &str, want: &str, v: &Json) -> Error {
        Error::config(format!("config.json: `{key}` should be {want}, found {v}"))
    }
    fn size(key: &str, v: &Json) -> Result<usize> {
        v.as_u64()
            .filter(|u| *u <= MAX_SIZE)
            .map(|u| u as usize)
            .ok_or_else(|| Self::bad(key, "a non-negative integer", v))
    }
    fn usize(&self, key: &str) -> Result<usize> {
        Self::size(key, self.get(key)?)
    }
    fn positive(&self, key: &str) -> Result<usize> {
        let v = self.usize(key)?;
        if v == 0 {
            return Err(Error::config(format!(
                "config.json: `{key}` must be positive"
            )));
        }
        Ok(v)
    }
    fn f64(&self, key: &str) -> Result<f64> {
        let v = self.get(key)?;
        v.as_f64()
            .filter(|f| f.is_finite())
            .ok_or_else(|| Self::bad(key, "a finite number", v))
    }
    fn bool(&self, key: &str) -> Result<bool> {
        let v = self.get(key)?;
        v.as_bool()
            .ok_or_else(|| Self::bad(key, "true or false", v))
    }
    fn str(&self, key: &str) -> Result<&'a str> {
        let v = self.get(key)?;
        v.as_str().ok_or_else(|| Self::bad(key, "a string", v))
    }
    fn list(key: &str, v: &Json) -> Result<Vec<usize>> {
        match v {
            Json::Array(a) => a.iter().map(|x| Self::size(key, x)).collect(),
            _ => Err(Self::bad(key, "a list of integers", v)),
        }
    }
    fn pair_opt(&self, key: &str) -> Result<Option<(usize, usize)>> {
        match self.obj.get(key) {
            None | Some(Json::Null) => Ok(None),
            Some(v) => match Self::list(key, v)?.as_slice() {
                [h, w] if *h > 0 && *w > 0 => Ok(Some((*h, *w))),
                _ => Err(Self::bad(key, "null or [height, width] (positive)", v)),
            },
        }
    }
}

fn features(key: &str, v: &Json) -> Result<Vec<Feature>> {
    let Json::Object(m) = v else {
        return Err(Fields::bad(key, "a mapping of features", v));
    };
    m.iter()
        .map(|(name, f)| {
            let what = format!("{key}.{name}");
            let ty = f
                .get("type")
                .and_then(Json::as_str)
                .ok_or_else(|| Fields::bad(&what, "a feature with a `type`", f))?;
            let kind = FeatureType::parse(ty).ok_or_else(|| {
                Error::config(format!(
                    "config.json: `{what}` has type {ty}; supported: STATE, VISUAL, ENV, ACTION"
                ))
            })?;
            let shape = Fields::list(
                &format!("{what}.shape"),
                f.get("shape")
                    .ok_or_else(|| Fields::bad(&what, "a feature with a `shape`", f))?,
            )?;
            Ok(Feature {
                key: name.clone(),
                kind,
                shape,
            })
        })
        .collect()
}

impl LeRobotConfig {
    /// Parses `config.json`'s text; errors name the field and what is supported.
    pub fn parse(text: &str) -> Result<Self> {
        let root: Json = serde_json::from_str(text)
            .map_err(|e| Error::config(format!("config.json is not valid JSON: {e}")))?;
        let Json::Object(obj) = &root else {
            return Err(Error::config("config.json is not a JSON object"));
        };
        match obj.get("type").and_then(Json::as_str) {
            Some("diffusion") => {}
            Some(other) => {
                return Err(Error::config(format!(
                    "config.json: policy type `{other}` is not supported (only LeRobot's \
                     `diffusion` policy is)"
                )))
            }
            None => {
                return Err(Error::config(
                    "config.json has no `type`: not a LeRobot policy folder",
                ))
            }
        }
        if let Some(k) = obj
            .keys()
            .find(|k| !READ.contains(&k.as_str()) && !IGNORED.contains(&k.as_str()))
        {
            return Err(Error::config(format!(
                "config.json: unknown field `{k}` (this importer reads LeRobot's DiffusionConfig \
                 fields {}; a field it does not know may change inference, so it refuses)",
                READ.join(", ")
            )));
        }
        let f = Fields { obj };
        let backbone = f.str("vision_backbone")?;
        let inputs = features("input_features", f.get("input_features")?)?;
        let outputs = features("output_features", f.get("output_features")?)?;
        let has_cameras = inputs.iter().any(|i| i.kind == FeatureType::Visual);
        if has_cameras && backbone != "resnet18" {
            return Err(Error::config(format!(
                "config.json: vision_backbone `{backbone}` is not supported (supported: resnet18)"
            )));
        }
        let action = match outputs.as_slice() {
            [a] if a.key == "action" && a.kind == FeatureType::Action => a.clone(),
            _ => {
                return Err(Error::config(format!(
                    "config.json: output_features should be exactly one ACTION feature `action`, \
                     found {}",
                    outputs
                        .iter()
                        .map(|o| o.key.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )))
            }
        };
        let normalization = match f.get("normalization_mapping")? {
            Json::Object(m) => parse_norm_map(m)
                .map_err(|e| Error::config(format!("config.json: normalization_mapping.{e}")))?,
            v => return Err(Fields::bad("normalization_mapping", "a mapping", v)),
        };
        let resize_shape = f.pair_opt("resize_shape")?;
        let crop_ratio = match obj.get("crop_ratio") {
            None | Some(Json::Null) => 1.0,
            Some(_) => f.f64("crop_ratio")?,
        };
        if !(crop_ratio > 0.0 && crop_ratio <= 1.0) {
            return Err(Error::config(format!(
                "config.json: crop_ratio must be in (0, 1], found {crop_ratio}"
            )));
        }
        // LeRobot's __post_init__: with a resize, the crop comes from crop_ratio (none at 1.0),
        // and crop_shape is overwritten.
        let crop_shape = match resize_shape {
            Some((h, w)) if crop_ratio < 1.0 => Some((
                (h as f64 * crop_ratio) as usize,
                (w as f64 * crop_ratio) as usize,
            )),
            Some(_) => None,
            None => f.pair_opt("crop_shape")?,
        };
        if let Some((h, w)) = crop_shape {
            if h == 0 || w == 0 {
                return Err(Error::config(format!(
                    "config.json: the crop {h}x{w} (from crop_ratio) is empty"
                )));
            }
        }
        let scheduler = match f.str("noise_scheduler_type")? {
            "DDPM" => SchedulerType::Ddpm,
            "DDIM" => SchedulerType::Ddim,
            other => {
                return Err(Error::config(format!(
                    "config.json: noise_scheduler_type `{other}` is not supported (DDPM, DDIM)"
                )))
            }
        };
        let num_train_timesteps = f.positive("num_train_timesteps")?;
        let num_inference_steps = match f.get("num_inference_steps")? {
            Json::Null => num_train_timesteps,
            v => Fields::size("num_inference_steps", v)?,
        };
        let down_dims = Fields::list("down_dims", f.get("down_dims")?)?;
        if down_dims.is_empty() || down_dims.contains(&0) {
            return Err(Error::config(
                "config.json: down_dims must be a non-empty list of positive sizes",
            ));
        }
        Ok(Self {
            n_obs_steps: f.positive("n_obs_steps")?,
            horizon: f.positive("horizon")?,
            n_action_steps: f.positive("n_action_steps")?,
            inputs,
            action,
            normalization,
            resize_shape,
            crop_shape,
            use_group_norm: f.bool("use_group_norm")?,
            num_keypoints: f.positive("spatial_softmax_num_keypoints")?,
            separate_encoders: f.bool("use_separate_rgb_encoder_per_camera")?,
            down_dims,
            kernel_size: f.positive("kernel_size")?,
            n_groups: f.positive("n_groups")?,
            diffusion_step_embed_dim: f.positive("diffusion_step_embed_dim")?,
            film_scale: f.bool("use_film_scale_modulation")?,
            scheduler,
            num_train_timesteps,
            beta_schedule: f.str("beta_schedule")?.to_string(),
            beta_start: f.f64("beta_start")?,
            beta_end: f.f64("beta_end")?,
            prediction_type: f.str("prediction_type")?.to_string(),
            clip_sample: f.bool("clip_sample")?,
            clip_sample_range: f.f64("clip_sample_range")?,
            num_inference_steps,
        })
    }

    /// The image features, in `input_features` order.
    pub fn cameras(&self) -> impl Iterator<Item = &Feature> {
        self.inputs.iter().filter(|i| i.kind == FeatureType::Visual)
    }

    /// `observation.state` (LeRobot requires it).
    pub fn state(&self) -> Result<&Feature> {
        self.inputs
            .iter()
            .find(|i| i.key == STATE_KEY && i.kind == FeatureType::State)
            .ok_or_else(|| {
                Error::config(format!(
                    "config.json: input_features has no STATE feature `{STATE_KEY}` (LeRobot's \
                     diffusion policy requires it)"
                ))
            })
    }

    /// `observation.environment_state`, if the policy has one.
    pub fn env_state(&self) -> Option<&Feature> {
        self.inputs
            .iter()
            .find(|i| i.key == ENV_KEY && i.kind == FeatureType::Env)
    }

    /// The normalization mode of a feature type (IDENTITY where the mapping has none, as LeRobot).
    pub fn mode(&self, kind: FeatureType) -> NormMode {
        self.normalization
            .get(&kind)
            .copied()
            .unwrap_or(NormMode::Identity)
    }
}

/// A feature-type -> mode mapping (`normalization_mapping`, or a processor step's `norm_map`).
/// Types no feature of ours has (REWARD, LANGUAGE) are skipped. The error is
/// `<type> is <value>; supported: ...`, for the caller to prefix with where the mapping stands.
pub fn parse_norm_map(
    m: &serde_json::Map<String, Json>,
) -> std::result::Result<BTreeMap<FeatureType, NormMode>, String> {
    let mut out = BTreeMap::new();
    for (k, v) in m {
        let Some(kind) = FeatureType::parse(k) else {
            continue;
        };
        let mode = v
            .as_str()
            .and_then(NormMode::parse)
            .ok_or_else(|| format!("{k} is {v}; supported: {}", NormMode::NAMES))?;
        out.insert(kind, mode);
    }
    Ok(out)
}

/// LeRobot's key of the robot state.
pub const STATE_KEY: &str = "observation.state";
/// LeRobot's key of the environment state.
pub const ENV_KEY: &str = "observation.environment_state";

/// Our camera name for a LeRobot image key: the key without `observation.images.`
/// (`observation.image` alone becomes `image`).
pub fn camera_name(key: &str) -> Result<String> {
    let name = key
        .strip_prefix("observation.images.")
        .or_else(|| key.strip_prefix("observation."))
        .unwrap_or(key);
    let name = name.replace('.', "_");
    if name.is_empty() {
        return Err(Error::config(format!(
            "image feature `{key}` gives an empty camera name"
        )));
    }
    Ok(name)
}
