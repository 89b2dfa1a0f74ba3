//! Imports LeRobot `DiffusionPolicy` folders (what `save_pretrained` writes: `config.json`,
//! `model.safetensors` and, from LeRobot 0.4 on, the pre / post processor files with the
//! normalization statistics) into our self-describing checkpoint. Nothing of LeRobot is run:
//! the folder is read as data.
//!
//! - [`config`]: `config.json`, every inference field read and checked, unknown fields refused;
//! - [`stats`]: the statistics of either layout as per-key affine maps;
//! - [`weights`]: the state_dict names mapped to ours and the condition columns reordered.
//!
//! What the checkpoint holds: a `dp_unet` model (LeRobot's UNet is diffusion_policy's
//! `ConditionalUnet1D` without local conditioning), the image encoder (ResNet-18 trunk with
//! GroupNorm or BatchNorm, SpatialSoftmax + Linear + ReLU head, one shared or one per camera,
//! resize then center crop with torchvision's rounding, per-channel normalization from the
//! statistics), the DDPM / DDIM scheduler as LeRobot builds it (diffusers' defaults for what
//! LeRobot does not set: `leading` spacing, `set_alpha_to_one`, `steps_offset` 0), and the
//! executed slice `[n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)` (`select_action`'s).
//!
//! Names: camera `observation.images.top` becomes `top` (`observation.image` becomes `image`);
//! the low-dim vector is `state` (LeRobot's `observation.state`) then `environment_state`.

pub mod config;
pub mod stats;
pub mod weights;

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::checkpoint::Checkpoint;
use crate::config::{CameraSpec, LowDimSpec, ObsSpec, PolicyConfig};
use crate::diffusion::{
    BetaSchedule, PredictionType, SamplerKind, SamplerSpec, ScheduleConfig, TimestepSpacing,
};
use crate::model::{dp_unet, ModelConfig};
use crate::normalizer::LinearNormalizer;
use crate::policy::Policy;
use crate::vision::crop::CenterRounding;
use crate::vision::{ImageNorm, PoolHead, VisionConfig, VisionNorm};
use crate::{Error, Result};

use config::{camera_name, FeatureType, LeRobotConfig};

/// Our name of `observation.state`.
pub const STATE: &str = "state";
/// Our name of `observation.environment_state`.
pub const ENV_STATE: &str = "environment_state";

/// What [`import_lerobot_dir`] returns: (config, tensors, metadata), as
/// [`crate::import_dp::Imported`].
pub type Imported = crate::import_dp::Imported;

/// Reads a LeRobot policy folder. The tensors are named as our checkpoint stores them
/// (`model.*`, `obs_encoder.*`, `normalizer.params_dict.<key>.{scale,offset}`); the metadata
/// holds `source`, `lerobot.stats_layout` (`processors` or `in_model`), `lerobot.config` (the
/// whole `config.json`) and `lerobot.note` where something was left out.
pub fn import_lerobot_dir(dir: &Path) -> Result<Imported> {
    let cfg_path = dir.join("config.json");
    if !dir.is_dir() {
        return Err(Error::checkpoint(
            dir,
            "not a folder (a LeRobot policy is a folder with config.json and model.safetensors)",
        ));
    }
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::checkpoint(
                dir,
                "no config.json: not a LeRobot policy folder (save_pretrained writes config.json \
                 and model.safetensors)",
            )
        } else {
            Error::Io {
                path: cfg_path.clone(),
                source: e,
            }
        }
    })?;
    let cfg = LeRobotConfig::parse(&text).map_err(|e| Error::checkpoint(dir, e.to_string()))?;
    let model_path = dir.join("model.safetensors");
    if !model_path.exists() {
        return Err(Error::checkpoint(
            dir,
            "no model.safetensors beside config.json",
        ));
    }
    let raw = candle_core::safetensors::load(&model_path, &Device::Cpu)
        .map_err(|e| Error::checkpoint(&model_path, format!("cannot read the weights: {e}")))?;
    let raw: BTreeMap<String, Tensor> = raw.into_iter().collect();
    let stats = stats::Stats::read(dir, &raw).map_err(|e| Error::checkpoint(dir, e.to_string()))?;
    let mapped = map(&cfg, &raw, &stats).map_err(|e| Error::checkpoint(dir, e.to_string()))?;
    let (policy_cfg, tensors, notes) = mapped;
    // Building the policy checks every weight's name and shape against the config.
    let mut norm_tensors = BTreeMap::new();
    for (k, t) in &tensors {
        if k.starts_with("normalizer.") {
            norm_tensors.insert(k.clone(), t.clone());
        }
    }
    let normalizer = LinearNormalizer::from_tensors("normalizer.", norm_tensors.iter())?;
    let weights: BTreeMap<String, Tensor> = tensors
        .iter()
        .filter(|(k, _)| !k.starts_with("normalizer."))
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect();
    Policy::from_tensors(policy_cfg.clone(), weights, normalizer, &Device::Cpu).map_err(|e| {
        Error::checkpoint(
            &model_path,
            format!("the weights do not fit config.json: {e}"),
        )
    })?;
    let mut meta = BTreeMap::new();
    meta.insert(
        "source".to_string(),
        dir.file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default(),
    );
    meta.insert(
        "lerobot.stats_layout".to_string(),
        match stats.layout {
            stats::Layout::Processors => "processors",
            stats::Layout::InModel => "in_model",
        }
        .to_string(),
    );
    if !notes.is_empty() {
        meta.insert("lerobot.note".to_string(), notes.join(" "));
    }
    meta.insert("lerobot.config".to_string(), text);
    Ok((policy_cfg, tensors, meta))
}

/// Imports the folder `input` and writes it as our checkpoint at `output`.
pub fn convert(input: &Path, output: &Path) -> Result<BTreeMap<String, String>> {
    let (cfg, tensors, meta) = import_lerobot_dir(input)?;
    Checkpoint::save(output, &cfg, &tensors, &meta)?;
    Ok(meta)
}

type Mapped = (PolicyConfig, BTreeMap<String, Tensor>, Vec<String>);

fn map(
    cfg: &LeRobotConfig,
    raw: &BTreeMap<String, Tensor>,
    stats: &stats::Stats,
) -> Result<Mapped> {
    let mut notes = Vec::new();
    let state = cfg.state()?;
    let env = cfg.env_state();
    let cams: Vec<&config::Feature> = cfg.cameras().collect();
    for f in &cfg.inputs {
        let used = f.kind == FeatureType::Visual
            || std::ptr::eq(f, state)
            || env.is_some_and(|e| std::ptr::eq(f, e));
        if !used {
            notes.push(format!(
                "input feature `{}` ({}) is not used by LeRobot's diffusion policy and is left out.",
                f.key,
                f.kind.name()
            ));
        }
    }
    let vec_dim = |f: &config::Feature| -> Result<usize> {
        match f.shape.as_slice() {
            [d] if *d > 0 => Ok(*d),
            s => Err(Error::config(format!(
                "feature `{}` has shape {s:?}, expected one positive size",
                f.key
            ))),
        }
    };
    let s_dim = vec_dim(state)?;
    let e_dim = env.map(vec_dim).transpose()?.unwrap_or(0);
    let a_dim = vec_dim(&cfg.action)?;
    let names: Vec<String> = cams
        .iter()
        .map(|c| camera_name(&c.key))
        .collect::<Result<_>>()?;
    for (i, n) in names.iter().enumerate() {
        if names[..i].contains(n) {
            return Err(Error::config(format!(
                "two image features map to the camera name `{n}`"
            )));
        }
    }
    let mut cameras = Vec::new();
    for (c, name) in cams.iter().zip(&names) {
        let (h, w) = match c.shape.as_slice() {
            [3, h, w] if *h > 0 && *w > 0 => (*h, *w),
            s => {
                return Err(Error::config(format!(
                    "image feature `{}` has shape {s:?}, expected [3, height, width]",
                    c.key
                )))
            }
        };
        let mut spec = CameraSpec::new(name.clone(), h, w, cfg.crop_shape);
        spec.resize = cfg.resize_shape;
        spec.center_rounding = CenterRounding::HalfEven;
        cameras.push(spec);
    }
    if !cameras.is_empty() && !cfg.separate_encoders {
        let first = (cameras[0].height, cameras[0].width);
        if cameras.iter().any(|c| (c.height, c.width) != first) {
            return Err(Error::config(
                "cameras of different sizes need use_separate_rgb_encoder_per_camera (LeRobot \
                 refuses them too)",
            ));
        }
    }
    let k = cfg.num_keypoints;
    let vision = (!cameras.is_empty()).then(|| VisionConfig {
        norm: if cfg.use_group_norm {
            VisionNorm::GroupNorm
        } else {
            VisionNorm::BatchNorm
        },
        pool: PoolHead::SpatialSoftmax {
            num_keypoints: k,
            out_dim: 2 * k,
            temperature: 1.0,
        },
        share_rgb_model: !cfg.separate_encoders,
        width: crate::vision::resnet::RESNET18_WIDTH,
        image_norm: ImageNorm::Normalizer,
    });
    let mut low_dim = vec![LowDimSpec {
        name: STATE.into(),
        dim: s_dim,
    }];
    if e_dim > 0 {
        low_dim.push(LowDimSpec {
            name: ENV_STATE.into(),
            dim: e_dim,
        });
    }
    let obs = ObsSpec {
        cameras,
        low_dim,
        vision,
    };
    let per_step = obs.feature_dim();
    let to = cfg.n_obs_steps;
    let schedule = ScheduleConfig {
        num_train_timesteps: cfg.num_train_timesteps,
        beta_start: cfg.beta_start,
        beta_end: cfg.beta_end,
        beta_schedule: match cfg.beta_schedule.as_str() {
            "linear" => BetaSchedule::Linear,
            "scaled_linear" => BetaSchedule::ScaledLinear,
            "squaredcos_cap_v2" => BetaSchedule::SquaredcosCapV2,
            other => {
                return Err(Error::config(format!(
                    "config.json: beta_schedule `{other}` is not supported (linear, \
                     scaled_linear, squaredcos_cap_v2)"
                )))
            }
        },
        clip_sample: cfg.clip_sample,
        clip_sample_range: cfg.clip_sample_range,
        prediction_type: match cfg.prediction_type.as_str() {
            "epsilon" => PredictionType::Epsilon,
            "sample" => PredictionType::Sample,
            other => {
                return Err(Error::config(format!(
                    "config.json: prediction_type `{other}` is not supported (epsilon, sample)"
                )))
            }
        },
        set_alpha_to_one: true,
        steps_offset: 0,
    };
    if cfg.num_inference_steps == 0 || cfg.num_inference_steps > cfg.num_train_timesteps {
        return Err(Error::config(format!(
            "config.json: num_inference_steps {} must be in 1..={} (num_train_timesteps)",
            cfg.num_inference_steps, cfg.num_train_timesteps
        )));
    }
    let sampler = SamplerSpec {
        kind: match cfg.scheduler {
            config::SchedulerType::Ddpm => SamplerKind::Ddpm,
            config::SchedulerType::Ddim => SamplerKind::Ddim,
        },
        num_inference_steps: cfg.num_inference_steps,
        timestep_spacing: TimestepSpacing::Leading,
        eta: 0.0,
    };
    let model = ModelConfig::DpUnet(dp_unet::Config {
        input_dim: a_dim,
        local_cond_dim: 0,
        global_cond_dim: to * per_step,
        n_obs_steps: to,
        diffusion_step_embed_dim: cfg.diffusion_step_embed_dim,
        down_dims: cfg.down_dims.clone(),
        kernel_size: cfg.kernel_size,
        n_groups: cfg.n_groups,
        cond_predict_scale: cfg.film_scale,
    });
    let policy = PolicyConfig {
        model,
        schedule,
        sampler,
        horizon: cfg.horizon,
        n_obs_steps: to,
        n_action_steps: cfg.n_action_steps,
        action_start: None,
        action_dim: a_dim,
        obs,
        task: String::new(),
    };
    policy.validate()?;

    // weights
    let mut tensors = BTreeMap::new();
    for (key, t) in raw {
        if let Some(name) = weights::rename(key, &names, cfg.separate_encoders)? {
            if tensors.insert(name.clone(), t.clone()).is_some() {
                return Err(Error::config(format!(
                    "model.safetensors: two tensors map to `{name}` (one with `._orig_mod`?)"
                )));
            }
        }
    }
    check_pos_grids(&policy, raw, &names, cfg.separate_encoders)?;
    // condition order: LeRobot [state, cameras, env] -> ours [cameras, state, env]
    let cam_total = per_step - s_dim - e_dim;
    let order: Vec<usize> = (0..cam_total)
        .map(|p| s_dim + p)
        .chain(0..s_dim)
        .chain((0..e_dim).map(|p| s_dim + cam_total + p))
        .collect();
    if cam_total > 0 {
        let lead = cfg.diffusion_step_embed_dim;
        for (name, t) in tensors.iter_mut() {
            if name.starts_with("model.") && name.ends_with(".cond_encoder.1.weight") {
                *t = weights::permute_condition_columns(t, lead, to, &order)
                    .map_err(|e| Error::config(format!("`{name}`: {e}")))?;
            }
        }
    }
    // statistics
    let mut norm = LinearNormalizer::default();
    norm.insert(
        STATE,
        stats.input_affine(cfg, &state.key, FeatureType::State, s_dim)?,
    );
    if let Some(e) = env {
        norm.insert(
            ENV_STATE,
            stats.input_affine(cfg, &e.key, FeatureType::Env, e_dim)?,
        );
    }
    for (c, name) in cams.iter().zip(&names) {
        norm.insert(
            name.clone(),
            stats.input_affine(cfg, &c.key, FeatureType::Visual, 3)?,
        );
    }
    norm.insert("action", stats.action_affine(cfg, a_dim)?);
    tensors.extend(norm.to_tensors("normalizer."));
    Ok((policy, tensors, notes))
}

/// LeRobot's `pos_grid` has one row per position of the trunk's feature map: its size must be
/// the one our encoder computes from the camera's (resized, cropped) image size.
fn check_pos_grids(
    policy: &PolicyConfig,
    raw: &BTreeMap<String, Tensor>,
    names: &[String],
    separate: bool,
) -> Result<()> {
    for (net, grid) in weights::pos_grids(raw, names, separate) {
        let cam = if net == "rgb" {
            policy.obs.cameras.first()
        } else {
            policy.obs.cameras.iter().find(|c| c.name == net)
        };
        let Some(cam) = cam else { continue };
        let (h, w) = cam.network_size();
        let (fh, fw) = crate::vision::resnet::feature_map_size(h, w);
        if grid.dims() != [fh * fw, 2] {
            return Err(Error::config(format!(
                "`pos_grid` of encoder `{net}` has shape {:?}, but a {h}x{w} image gives a \
                 {fh}x{fw} feature map ({} positions): the image size in config.json does not \
                 match the trained encoder",
                grid.dims(),
                fh * fw
            )));
        }
    }
    Ok(())
}
