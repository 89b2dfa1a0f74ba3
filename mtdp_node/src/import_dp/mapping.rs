//! Maps a diffusion_policy cfg (as JSON) and its state_dict shapes to our [`PolicyConfig`].
//!
//! Hyperparameters come from `cfg.policy` (`model`, `noise_scheduler`, horizons, dims); where a
//! key is absent the reference constructor's default applies. Whatever the weight shapes reveal
//! (embedding width, layer counts, input / condition sizes, FiLM mode) is cross-checked, and a
//! disagreement is an error naming both numbers. Policies we cannot run faithfully (inpainting
//! conditioning, `pred_action_steps_only`) are refused with the reason.
//!
//! [`policy_config`] maps the lowdim policies; the image policies go through
//! [`super::image`], which shares this module's cfg reading (`Header`, `Section`, the
//! scheduler) and weight checks (`check_unet`, `check_transformer`, `Checks`).

use std::collections::BTreeMap;

use candle_core::Tensor;
use serde_json::Value as Json;

use crate::config::{LowDimSpec, ObsSpec, PolicyConfig};
use crate::diffusion::{
    BetaSchedule, PredictionType, SamplerKind, SamplerSpec, ScheduleConfig, TimestepSpacing,
};
use crate::model::{dp_transformer, dp_unet, ModelConfig, TransformerDims};
use crate::{Error, Result};

/// The result of the mapping, with the reference class names for the metadata.
#[derive(Debug)]
pub struct Mapped {
    pub config: PolicyConfig,
    pub policy_target: String,
    pub model_target: String,
    pub scheduler_target: String,
    /// Behaviour of the reference that our config cannot express exactly.
    pub notes: Vec<String>,
}

/// A view of one cfg section with typed getters whose errors name the full key.
pub(crate) struct Section<'a> {
    pub(crate) path: String,
    pub(crate) v: &'a Json,
}

impl<'a> Section<'a> {
    pub(crate) fn sub(&self, key: &str) -> Result<Section<'a>> {
        match self.v.get(key) {
            Some(v @ Json::Object(_)) => Ok(Section {
                path: format!("{}.{key}", self.path),
                v,
            }),
            Some(other) => Err(Error::config(format!(
                "{}.{key} is not a mapping (found {other})",
                self.path
            ))),
            None => Err(Error::config(format!("{}.{key} is missing", self.path))),
        }
    }
    pub(crate) fn raw(&self, key: &str) -> Option<&'a Json> {
        self.v.get(key).filter(|v| !v.is_null())
    }
    pub(crate) fn bad(&self, key: &str, want: &str, found: &Json) -> Error {
        let hint = match found {
            Json::String(s) if s.contains("${") => {
                " (an interpolation with a custom resolver, which the importer cannot evaluate)"
            }
            _ => "",
        };
        Error::config(format!(
            "{}.{key} should be {want}, found {found}{hint}",
            self.path
        ))
    }
    fn usize_opt(&self, key: &str) -> Result<Option<usize>> {
        match self.raw(key) {
            None => Ok(None),
            Some(v) => size_value(v)
                .map(Some)
                .ok_or_else(|| self.bad(key, SIZE_WANTED, v)),
        }
    }
    fn usize_req(&self, key: &str) -> Result<usize> {
        self.usize_opt(key)?
            .ok_or_else(|| Error::config(format!("{}.{key} is missing", self.path)))
    }
    pub(crate) fn usize_or(&self, key: &str, d: usize) -> Result<usize> {
        Ok(self.usize_opt(key)?.unwrap_or(d))
    }
    pub(crate) fn f64_or(&self, key: &str, d: f64) -> Result<f64> {
        match self.raw(key) {
            None => Ok(d),
            Some(v) => v.as_f64().ok_or_else(|| self.bad(key, "a number", v)),
        }
    }
    pub(crate) fn bool_or(&self, key: &str, d: bool) -> Result<bool> {
        match self.raw(key) {
            None => Ok(d),
            Some(v) => v.as_bool().ok_or_else(|| self.bad(key, "true or false", v)),
        }
    }
    pub(crate) fn str_opt(&self, key: &str) -> Result<Option<&'a str>> {
        match self.raw(key) {
            None => Ok(None),
            Some(v) => v
                .as_str()
                .map(Some)
                .ok_or_else(|| self.bad(key, "a string", v)),
        }
    }
    pub(crate) fn usize_list(&self, key: &str) -> Result<Option<Vec<usize>>> {
        match self.raw(key) {
            None => Ok(None),
            Some(Json::Array(a)) => a
                .iter()
                .map(size_value)
                .collect::<Option<Vec<_>>>()
                .map(Some)
                .ok_or_else(|| self.bad(key, "a list of such integers", &Json::Array(a.clone()))),
            Some(v) => Err(self.bad(key, "a list of integers", v)),
        }
    }
}

/// What a size of the cfg must be (sums and products of such sizes cannot overflow).
const SIZE_WANTED: &str = "an integer in 0..=16777216";
const _: () = assert!(crate::checkpoint::limits::MAX_INT == 16_777_216);

/// A size of the cfg: a non-negative integer up to [`crate::checkpoint::limits::MAX_INT`].
pub(crate) fn size_value(v: &Json) -> Option<usize> {
    v.as_u64()
        .filter(|u| *u <= crate::checkpoint::limits::MAX_INT)
        .and_then(|u| usize::try_from(u).ok())
}

/// Size `i` of a weight's shape (0 when the weight has fewer dimensions: the shape checks then
/// report the mismatch).
fn dim(shape: &[usize], i: usize) -> usize {
    shape.get(i).copied().unwrap_or(0)
}

/// The last dotted component of a `_target_` (the class name).
pub(crate) fn class_name(target: &str) -> &str {
    target.rsplit('.').next().unwrap_or(target)
}

/// Shape of a required weight, or an error naming it.
fn shape<'t>(tensors: &'t BTreeMap<String, Tensor>, name: &str) -> Result<&'t [usize]> {
    tensors
        .get(name)
        .map(|t| t.dims())
        .ok_or_else(|| Error::config(format!("the state_dict has no `{name}`")))
}

/// Number of `prefix<i>.` groups present (i = 0, 1, ...).
fn count_indexed(tensors: &BTreeMap<String, Tensor>, prefix: &str) -> usize {
    (0..)
        .take_while(|i| {
            let p = format!("{prefix}{i}.");
            tensors.keys().any(|k| k.starts_with(&p))
        })
        .count()
}

/// Collects "cfg says X, the weights say Y" disagreements.
#[derive(Default)]
pub(crate) struct Checks(Vec<String>);

impl Checks {
    pub(crate) fn eq(&mut self, what: &str, cfg: usize, weights: usize) {
        if cfg != weights {
            self.0.push(format!(
                "{what}: the cfg says {cfg}, the weights say {weights}"
            ));
        }
    }
    /// Records a disagreement said in words.
    pub(crate) fn push(&mut self, what: String) {
        self.0.push(what);
    }
    pub(crate) fn finish(self) -> Result<()> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(Error::config(format!(
                "the cfg and the weights disagree: {}",
                self.0.join("; ")
            )))
        }
    }
}

/// What every diffusion_policy workspace cfg has, read once for the lowdim ([`policy_config`])
/// and the image ([`super::image`]) mappings: the root and `policy` sections and the policy's
/// `_target_`; the horizons, scheduler and task are read on request.
pub(crate) struct Header<'a> {
    pub(crate) root: Section<'a>,
    pub(crate) policy: Section<'a>,
    /// `cfg.policy._target_` (the policy class, fully qualified).
    pub(crate) policy_target: String,
}

impl<'a> Header<'a> {
    pub(crate) fn parse(cfg: &'a Json) -> Result<Self> {
        let root = Section {
            path: "cfg".into(),
            v: cfg,
        };
        let policy = root.sub("policy")?;
        let policy_target = policy
            .str_opt("_target_")?
            .ok_or_else(|| Error::config("cfg.policy._target_ is missing"))?
            .to_string();
        Ok(Self {
            root,
            policy,
            policy_target,
        })
    }

    /// The policy class name (the last component of its `_target_`).
    pub(crate) fn class(&self) -> &str {
        class_name(&self.policy_target)
    }

    /// A policy-level number: the policy section first, then the top level of the cfg.
    pub(crate) fn num(&self, key: &str) -> Result<usize> {
        match self.policy.usize_opt(key)? {
            Some(v) => Ok(v),
            None => self.root.usize_req(key),
        }
    }

    /// A policy-level flag, likewise (DP's configs set `obs_as_cond` etc. at the top and
    /// interpolate them).
    pub(crate) fn flag(&self, key: &str, default: bool) -> Result<bool> {
        match self.policy.raw(key) {
            Some(_) => self.policy.bool_or(key, default),
            None => self.root.bool_or(key, default),
        }
    }

    /// `(horizon, n_obs_steps, n_action_steps)`.
    pub(crate) fn horizons(&self) -> Result<(usize, usize, usize)> {
        Ok((
            self.num("horizon")?,
            self.num("n_obs_steps")?,
            self.num("n_action_steps")?,
        ))
    }

    /// `cfg.policy.noise_scheduler`: the schedule, the sampler (with the policy's
    /// `num_inference_steps` and `eta`) and the scheduler's `_target_`.
    pub(crate) fn scheduler(&self) -> Result<(ScheduleConfig, SamplerSpec, String)> {
        let sched = self.policy.sub("noise_scheduler")?;
        let target = sched
            .str_opt("_target_")?
            .ok_or_else(|| Error::config("cfg.policy.noise_scheduler._target_ is missing"))?
            .to_string();
        let (schedule, sampler) = scheduler(&sched, &target, &self.policy)?;
        Ok((schedule, sampler, target))
    }

    /// `cfg.task_name`, else `cfg.task.name`, else empty.
    pub(crate) fn task(&self) -> Result<String> {
        Ok(self
            .root
            .str_opt("task_name")?
            .map(str::to_string)
            .or_else(|| {
                self.root
                    .sub("task")
                    .ok()
                    .and_then(|t| t.str_opt("name").ok().flatten().map(str::to_string))
            })
            .unwrap_or_default())
    }
}

/// Maps `cfg` (the workspace cfg as JSON) and the kept tensors of a lowdim policy to our config.
pub fn policy_config(cfg: &Json, tensors: &BTreeMap<String, Tensor>) -> Result<Mapped> {
    let header = Header::parse(cfg)?;
    let policy = &header.policy;
    let policy_target = header.policy_target.clone();
    let pclass = header.class();
    check_lowdim_class(pclass, &policy_target)?;
    let model = policy.sub("model")?;
    let model_target = model
        .str_opt("_target_")?
        .ok_or_else(|| Error::config("cfg.policy.model._target_ is missing"))?
        .to_string();
    let pnum = |key: &str| header.num(key);
    let pflag = |key: &str, default: bool| header.flag(key, default);
    let (horizon, n_obs_steps, n_action_steps) = header.horizons()?;
    let mut notes = vec![];
    let mut action_start = None;

    let obs_dim = pnum("obs_dim")?;
    let action_dim = pnum("action_dim")?;
    if pflag("pred_action_steps_only", false)? {
        return Err(Error::config(
            "cfg.policy.pred_action_steps_only = true (the network predicts only the Ta executed \
             steps) is not supported: our policies predict the whole horizon",
        ));
    }

    let mut checks = Checks::default();
    let model_cfg = if pclass == "DiffusionTransformerLowdimPolicy" {
        if !pflag("obs_as_cond", false)? {
            return Err(Error::config(
                "cfg.policy.obs_as_cond = false (observations by inpainting into the trajectory) \
                 is not supported: only obs_as_cond = true",
            ));
        }
        if class_name(&model_target) != "TransformerForDiffusion" {
            return Err(Error::config(format!(
                "cfg.policy.model._target_ `{model_target}` is not TransformerForDiffusion"
            )));
        }
        transformer(&model, horizon, n_obs_steps, tensors, &mut checks)?
    } else {
        if pflag("obs_as_local_cond", false)? {
            return Err(Error::config(
                "cfg.policy.obs_as_local_cond = true is not supported: only obs_as_global_cond",
            ));
        }
        if !pflag("obs_as_global_cond", false)? {
            return Err(Error::config(
                "cfg.policy.obs_as_global_cond = false (observations by inpainting into the \
                 trajectory) is not supported: only obs_as_global_cond = true",
            ));
        }
        if class_name(&model_target) != "ConditionalUnet1D" {
            return Err(Error::config(format!(
                "cfg.policy.model._target_ `{model_target}` is not ConditionalUnet1D"
            )));
        }
        if !pflag("oa_step_convention", false)? {
            action_start = Some(n_obs_steps);
            notes.push(format!(
                "cfg.policy.oa_step_convention is false: diffusion_policy executes predicted \
                 steps [To, To+Ta) = [{n_obs_steps}, {}); so does this checkpoint (action_start).",
                n_obs_steps + n_action_steps
            ));
        }
        unet(&model, n_obs_steps, obs_dim, tensors, &mut checks)?
    };

    check_ends(&model_cfg, action_dim, obs_dim, horizon, &mut checks);
    check_normalizer(tensors, obs_dim, action_dim, &mut checks)?;
    checks.finish()?;

    let (schedule, sampler, scheduler_target) = header.scheduler()?;
    let task = header.task()?;
    let config = PolicyConfig {
        model: model_cfg,
        schedule,
        sampler,
        horizon,
        n_obs_steps,
        n_action_steps,
        action_start,
        action_dim,
        obs: ObsSpec {
            cameras: vec![],
            low_dim: vec![LowDimSpec {
                name: "obs".into(),
                dim: obs_dim,
            }],
            vision: None,
        },
        task,
    };
    // sizes first: `validate` adds them up
    crate::checkpoint::check_declared_sizes(&config).map_err(Error::config)?;
    config.validate()?;
    check_weights(&config, tensors)?;
    Ok(Mapped {
        config,
        policy_target,
        model_target,
        scheduler_target,
        notes,
    })
}

/// Refuses every policy class but the two lowdim ones this mapping takes, saying where the
/// others go (the image importer) or that they are not supported.
fn check_lowdim_class(pclass: &str, policy_target: &str) -> Result<()> {
    match pclass {
        "DiffusionTransformerLowdimPolicy" | "DiffusionUnetLowdimPolicy" => Ok(()),
        c if super::image::is_image_policy(c) => Err(Error::config(format!(
            "`{policy_target}` is an image policy: this mapping takes the lowdim \
                 DiffusionTransformerLowdimPolicy and DiffusionUnetLowdimPolicy; \
                 import_dp_checkpoint (`mtdp import-dp`) maps it through import_dp::image"
        ))),
        c if c.contains("Image") || c.contains("Hybrid") || c.contains("Video") => {
            Err(Error::config(format!(
                "`{policy_target}` is an image policy that is not supported (supported image \
                 policies: {}; lowdim: DiffusionTransformerLowdimPolicy, \
                 DiffusionUnetLowdimPolicy)",
                super::image::SUPPORTED.join(", ")
            )))
        }
        _ => Err(Error::config(format!(
            "policy `{policy_target}` is not supported (supported: \
                 DiffusionTransformerLowdimPolicy, DiffusionUnetLowdimPolicy, {})",
            super::image::SUPPORTED.join(", ")
        ))),
    }
}

/// The network's ends must match the policy's dims.
fn check_ends(
    model_cfg: &ModelConfig,
    action_dim: usize,
    obs_dim: usize,
    horizon: usize,
    checks: &mut Checks,
) {
    match model_cfg {
        ModelConfig::DpTransformer(c) => {
            checks.eq(
                "policy.model.input_dim vs policy.action_dim",
                action_dim,
                c.dims.input_dim,
            );
            checks.eq(
                "policy.model.output_dim vs policy.action_dim",
                action_dim,
                c.dims.output_dim,
            );
            checks.eq(
                "policy.model.cond_dim vs policy.obs_dim",
                obs_dim,
                c.dims.cond_dim,
            );
            checks.eq(
                "policy.model.horizon vs policy.horizon",
                horizon,
                c.dims.horizon,
            );
        }
        ModelConfig::DpUnet(c) => {
            checks.eq(
                "policy.model.input_dim vs policy.action_dim",
                action_dim,
                c.input_dim,
            );
        }
        _ => {}
    }
}

/// The fitted normalizer's obs and action scale / offset must exist, of the policy's sizes.
fn check_normalizer(
    tensors: &BTreeMap<String, Tensor>,
    obs_dim: usize,
    action_dim: usize,
    checks: &mut Checks,
) -> Result<()> {
    for (key, dim) in [("obs", obs_dim), ("action", action_dim)] {
        for part in ["scale", "offset"] {
            let name = format!("normalizer.params_dict.{key}.{part}");
            match tensors.get(&name) {
                Some(t) => checks.eq(&format!("size of `{name}`"), dim, t.elem_count()),
                None => {
                    return Err(Error::config(format!(
                        "the state_dict has no `{name}` (was the normalizer never fitted?)"
                    )))
                }
            }
        }
    }
    Ok(())
}

fn transformer(
    m: &Section,
    horizon: usize,
    n_obs_steps: usize,
    tensors: &BTreeMap<String, Tensor>,
    checks: &mut Checks,
) -> Result<ModelConfig> {
    // defaults of TransformerForDiffusion.__init__
    let c = dp_transformer::Config {
        dims: TransformerDims {
            input_dim: m.usize_req("input_dim")?,
            output_dim: m.usize_req("output_dim")?,
            horizon: m.usize_or("horizon", horizon)?,
            n_obs_steps: m.usize_or("n_obs_steps", n_obs_steps)?,
            cond_dim: m.usize_or("cond_dim", 0)?,
            n_layer: m.usize_or("n_layer", 12)?,
            n_head: m.usize_or("n_head", 12)?,
            n_emb: m.usize_or("n_emb", 768)?,
            p_drop_emb: m.f64_or("p_drop_emb", 0.1)?,
            p_drop_attn: m.f64_or("p_drop_attn", 0.1)?,
        },
        causal_attn: m.bool_or("causal_attn", false)?,
        time_as_cond: m.bool_or("time_as_cond", true)?,
        n_cond_layers: m.usize_or("n_cond_layers", 0)?,
    };
    if !m.bool_or("obs_as_cond", true)? || c.dims.cond_dim == 0 {
        return Err(Error::config(
            "cfg.policy.model has obs_as_cond = false / cond_dim = 0: an unconditioned \
             (inpainting) transformer is not supported",
        ));
    }
    if c.dims.n_obs_steps != n_obs_steps {
        checks.eq(
            "policy.model.n_obs_steps vs policy.n_obs_steps",
            n_obs_steps,
            c.dims.n_obs_steps,
        );
    }
    check_transformer(&c, "cfg.policy.model", tensors, checks)?;
    Ok(ModelConfig::DpTransformer(c))
}

/// Cross-checks a `TransformerForDiffusion` config against its weights (`model.*`); `section`
/// names where the cfg keeps its fields, for the errors.
pub(crate) fn check_transformer(
    c: &dp_transformer::Config,
    section: &str,
    tensors: &BTreeMap<String, Tensor>,
    checks: &mut Checks,
) -> Result<()> {
    if c.dims.n_head == 0 || !c.dims.n_emb.is_multiple_of(c.dims.n_head) {
        return Err(Error::config(format!(
            "{section}.n_emb ({}) is not divisible by n_head ({})",
            c.dims.n_emb, c.dims.n_head
        )));
    }
    let w = shape(tensors, "model.input_emb.weight")?;
    checks.eq(
        "n_emb (model.input_emb.weight rows)",
        c.dims.n_emb,
        dim(w, 0),
    );
    checks.eq(
        "input_dim (model.input_emb.weight columns)",
        c.dims.input_dim,
        *w.last().unwrap_or(&0),
    );
    let w = shape(tensors, "model.head.weight")?;
    checks.eq(
        "output_dim (model.head.weight rows)",
        c.dims.output_dim,
        dim(w, 0),
    );
    let w = shape(tensors, "model.cond_obs_emb.weight")?;
    checks.eq(
        "cond_dim (model.cond_obs_emb.weight columns)",
        c.dims.cond_dim,
        *w.last().unwrap_or(&0),
    );
    let t_tokens = c.dims.horizon + usize::from(!c.time_as_cond);
    let w = shape(tensors, "model.pos_emb")?;
    checks.eq(
        "horizon (model.pos_emb tokens)",
        t_tokens,
        *w.get(1).unwrap_or(&0),
    );
    let t_cond = 1 + c.dims.n_obs_steps - usize::from(!c.time_as_cond);
    let w = shape(tensors, "model.cond_pos_emb")?;
    checks.eq(
        "1 + n_obs_steps (model.cond_pos_emb tokens)",
        t_cond,
        *w.get(1).unwrap_or(&0),
    );
    checks.eq(
        "n_layer (model.decoder.layers.*)",
        c.dims.n_layer,
        count_indexed(tensors, "model.decoder.layers."),
    );
    let enc_layers = count_indexed(tensors, "model.encoder.layers.");
    checks.eq(
        "n_cond_layers (model.encoder.layers.*)",
        c.n_cond_layers,
        enc_layers,
    );
    Ok(())
}

fn unet(
    m: &Section,
    n_obs_steps: usize,
    obs_dim: usize,
    tensors: &BTreeMap<String, Tensor>,
    checks: &mut Checks,
) -> Result<ModelConfig> {
    // defaults of ConditionalUnet1D.__init__
    let c = dp_unet::Config {
        input_dim: m.usize_req("input_dim")?,
        local_cond_dim: m.usize_or("local_cond_dim", 0)?,
        global_cond_dim: m.usize_or("global_cond_dim", 0)?,
        n_obs_steps,
        diffusion_step_embed_dim: m.usize_or("diffusion_step_embed_dim", 256)?,
        down_dims: m
            .usize_list("down_dims")?
            .unwrap_or_else(|| vec![256, 512, 1024]),
        kernel_size: m.usize_or("kernel_size", 3)?,
        n_groups: m.usize_or("n_groups", 8)?,
        cond_predict_scale: m.bool_or("cond_predict_scale", false)?,
    };
    if c.local_cond_dim != 0 {
        return Err(Error::config(
            "cfg.policy.model.local_cond_dim is set: local conditioning is not supported",
        ));
    }
    checks.eq(
        "policy.model.global_cond_dim vs obs_dim * n_obs_steps",
        obs_dim * n_obs_steps,
        c.global_cond_dim,
    );
    check_unet(&c, "cfg.policy.model", tensors, checks)?;
    Ok(ModelConfig::DpUnet(c))
}

/// Cross-checks a `ConditionalUnet1D` config against its weights (`model.*`); `section` names
/// where the cfg keeps its fields, for the errors.
pub(crate) fn check_unet(
    c: &dp_unet::Config,
    section: &str,
    tensors: &BTreeMap<String, Tensor>,
    checks: &mut Checks,
) -> Result<()> {
    if c.down_dims.is_empty() {
        return Err(Error::config(format!("{section}.down_dims is empty")));
    }
    let d = c.diffusion_step_embed_dim;
    let w = shape(tensors, "model.diffusion_step_encoder.1.weight")?;
    checks.eq(
        "diffusion_step_embed_dim (model.diffusion_step_encoder.1)",
        d,
        *w.get(1).unwrap_or(&0),
    );
    checks.eq(
        "number of down_dims (model.down_modules.*)",
        c.down_dims.len(),
        count_indexed(tensors, "model.down_modules."),
    );
    let mut c_in = c.input_dim;
    for (i, &dd) in c.down_dims.iter().enumerate() {
        let name = format!("model.down_modules.{i}.0.blocks.0.block.0.weight");
        let Ok(w) = shape(tensors, &name) else { break };
        checks.eq(&format!("down_dims[{i}] ({name})"), dd, dim(w, 0));
        checks.eq(
            &format!("input channels of {name}"),
            c_in,
            *w.get(1).unwrap_or(&0),
        );
        checks.eq(
            &format!("kernel_size ({name})"),
            c.kernel_size,
            *w.get(2).unwrap_or(&0),
        );
        c_in = dd;
    }
    let w = shape(tensors, "model.down_modules.0.0.cond_encoder.1.weight")?;
    checks.eq(
        "diffusion_step_embed_dim + global_cond_dim (FiLM input)",
        d + c.global_cond_dim,
        *w.get(1).unwrap_or(&0),
    );
    let film = c.down_dims[0] * if c.cond_predict_scale { 2 } else { 1 };
    checks.eq(
        "FiLM outputs (cond_predict_scale doubles them)",
        film,
        dim(w, 0),
    );
    Ok(())
}

fn scheduler(s: &Section, target: &str, policy: &Section) -> Result<(ScheduleConfig, SamplerSpec)> {
    let kind = match class_name(target) {
        "DDPMScheduler" => SamplerKind::Ddpm,
        "DDIMScheduler" => SamplerKind::Ddim,
        "DPMSolverMultistepScheduler" => SamplerKind::Dpmpp,
        other => {
            return Err(Error::config(format!(
                "noise scheduler `{other}` is not supported (DDPMScheduler, DDIMScheduler, \
                 DPMSolverMultistepScheduler are)"
            )))
        }
    };
    let beta_schedule = match s.str_opt("beta_schedule")?.unwrap_or("linear") {
        "linear" => BetaSchedule::Linear,
        "scaled_linear" => BetaSchedule::ScaledLinear,
        "squaredcos_cap_v2" => BetaSchedule::SquaredcosCapV2,
        other => {
            return Err(Error::config(format!(
                "cfg.policy.noise_scheduler.beta_schedule `{other}` is not supported"
            )))
        }
    };
    let prediction_type = match s.str_opt("prediction_type")?.unwrap_or("epsilon") {
        "epsilon" => PredictionType::Epsilon,
        "sample" => PredictionType::Sample,
        other => {
            return Err(Error::config(format!(
                "cfg.policy.noise_scheduler.prediction_type `{other}` is not supported (epsilon, sample)"
            )))
        }
    };
    if kind == SamplerKind::Ddpm {
        let v = s.str_opt("variance_type")?.unwrap_or("fixed_small");
        if v != "fixed_small" {
            return Err(Error::config(format!(
                "cfg.policy.noise_scheduler.variance_type `{v}` is not supported (fixed_small)"
            )));
        }
    }
    if s.bool_or("thresholding", false)? {
        return Err(Error::config(
            "cfg.policy.noise_scheduler.thresholding = true is not supported",
        ));
    }
    if s.raw("trained_betas").is_some() {
        return Err(Error::config(
            "cfg.policy.noise_scheduler.trained_betas is not supported",
        ));
    }
    let timestep_spacing = match s.str_opt("timestep_spacing")? {
        None => TimestepSpacing::Leading,
        Some(t) => t.parse()?,
    };
    let schedule = ScheduleConfig {
        num_train_timesteps: s.usize_or("num_train_timesteps", 1000)?,
        beta_start: s.f64_or("beta_start", 1e-4)?,
        beta_end: s.f64_or("beta_end", 0.02)?,
        beta_schedule,
        clip_sample: s.bool_or("clip_sample", true)?,
        clip_sample_range: s.f64_or("clip_sample_range", 1.0)?,
        prediction_type,
        set_alpha_to_one: s.bool_or("set_alpha_to_one", true)?,
        steps_offset: s.usize_or("steps_offset", 0)?,
    };
    let sampler = SamplerSpec {
        kind,
        num_inference_steps: policy
            .usize_or("num_inference_steps", schedule.num_train_timesteps)?,
        timestep_spacing,
        eta: policy.f64_or("eta", 0.0)?,
    };
    Ok((schedule, sampler))
}

/// Builds the network from the weights and fails listing every missing / unexpected / misshapen
/// weight, so an imported file always loads.
fn check_weights(config: &PolicyConfig, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
    let map = tensors
        .iter()
        .filter(|(k, _)| k.starts_with("model."))
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect();
    let strict = crate::checkpoint::StrictWeights::new(map);
    let vb = crate::checkpoint::strict_var_builder(&strict, &candle_core::Device::Cpu);
    config.model.build(vb.pp("model"))?;
    strict
        .finish(&["model."])
        .map_err(|e| Error::config(format!("the weights do not fit the mapped config: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cfg_sizes_out_of_range_are_errors_not_overflows() {
        // what the fuzzer found: obs_dim * n_obs_steps overflowed (a panic in debug builds)
        let cfg = serde_json::json!({
            "policy": {
                "_target_": "diffusion_policy.policy.DiffusionUnetLowdimPolicy",
                "model": {"_target_": "ConditionalUnet1D", "input_dim": 2},
                "noise_scheduler": {"_target_": "DDPMScheduler"},
                "horizon": 16,
                "n_obs_steps": 2,
                "n_action_steps": 8,
                "obs_dim": u64::MAX,
                "action_dim": 2,
            }
        });
        let e = policy_config(&cfg, &BTreeMap::new())
            .unwrap_err()
            .to_string();
        assert!(e.contains("obs_dim") && e.contains("0..=16777216"), "{e}");
        assert_eq!(size_value(&serde_json::json!(1 << 24)), Some(1 << 24));
        assert_eq!(size_value(&serde_json::json!((1 << 24) + 1)), None);
        assert_eq!(size_value(&serde_json::json!(-1)), None);
        assert_eq!(dim(&[], 0), 0);
    }
}
