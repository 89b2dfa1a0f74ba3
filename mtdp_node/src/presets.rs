//! Named configurations: the paper's network sizes and small ones for tests.
//!
//! A preset fixes the horizons, the observation layout and the network size; the family (and
//! MTDP variant) is chosen separately, so every family can be compared at the same size:
//! `mtdp bench --model mtdp:m_cross_attention --preset paper-image`.

use crate::config::{LowDimSpec, ObsSpec, PolicyConfig};
use crate::diffusion::{SamplerSpec, ScheduleConfig};
use crate::model::{
    dp_dit, dp_transformer, dp_unet, mtdp, mudp, Family, ModelConfig, TransformerDims,
};
use crate::{Error, Result};

/// The presets [`preset`] knows.
pub const PRESETS: &[&str] = &["paper-image", "pusht-lowdim", "tiny"];

struct Size {
    horizon: usize,
    to: usize,
    ta: usize,
    cond: usize,
    action: usize,
    n_layer: usize,
    n_head: usize,
    n_emb: usize,
    p_drop_attn: f64,
    causal: bool,
    down_dims: Vec<usize>,
    step_dim: usize,
    kernel: usize,
    groups: usize,
    obs_key: &'static str,
}

fn size(name: &str) -> Result<Size> {
    Ok(match name {
        // diffusion_policy's image configs: transformer horizon 10, UNet horizon 16; the
        // per-step condition is 66 features (64 from the image encoder + 2 agent_pos).
        "paper-image" => Size {
            horizon: 10,
            to: 2,
            ta: 8,
            cond: 66,
            action: 2,
            n_layer: 8,
            n_head: 4,
            n_emb: 256,
            p_drop_attn: 0.3,
            causal: true,
            down_dims: vec![512, 1024, 2048],
            step_dim: 128,
            kernel: 5,
            groups: 8,
            obs_key: "features",
        },
        // diffusion_policy's lowdim PushT (9 keypoints x 2 + agent_pos = 20 values).
        "pusht-lowdim" => Size {
            horizon: 16,
            to: 2,
            ta: 8,
            cond: 20,
            action: 2,
            n_layer: 8,
            n_head: 4,
            n_emb: 256,
            p_drop_attn: 0.01,
            causal: true,
            down_dims: vec![256, 512, 1024],
            step_dim: 128,
            kernel: 5,
            groups: 8,
            obs_key: "obs",
        },
        "tiny" => Size {
            horizon: 16,
            to: 2,
            ta: 8,
            cond: 20,
            action: 2,
            n_layer: 2,
            n_head: 4,
            n_emb: 32,
            p_drop_attn: 0.0,
            causal: true,
            down_dims: vec![16, 32],
            step_dim: 16,
            kernel: 3,
            groups: 4,
            obs_key: "obs",
        },
        _ => {
            return Err(Error::Unknown {
                kind: "preset",
                name: name.into(),
                expected: PRESETS.join(", "),
            })
        }
    })
}

/// Parses `family[:variant]` (e.g. `mtdp:dit_cross_attention`, `dp_unet`).
pub fn parse_model(spec: &str) -> Result<(Family, Option<mtdp::Variant>)> {
    let (family, variant) = match spec.split_once(':') {
        Some((f, v)) => (f, Some(v)),
        None => (spec, None),
    };
    let family: Family = family.parse()?;
    let variant = match variant {
        Some(v) if family.has_variants() => Some(v.parse()?),
        Some(v) => {
            return Err(Error::config(format!(
                "model family `{family}` has no variants (got `{v}`)"
            )))
        }
        None => None,
    };
    Ok((family, variant))
}

/// The network of `family` at the preset's size.
pub fn model_config(preset_name: &str, model: &str) -> Result<ModelConfig> {
    let s = size(preset_name)?;
    let (family, variant) = parse_model(model)?;
    let unet = dp_unet::Config {
        input_dim: s.action,
        local_cond_dim: 0,
        global_cond_dim: s.to * s.cond,
        n_obs_steps: s.to,
        diffusion_step_embed_dim: s.step_dim,
        down_dims: s.down_dims.clone(),
        kernel_size: s.kernel,
        n_groups: s.groups,
        cond_predict_scale: true,
    };
    let dims = TransformerDims {
        input_dim: s.action,
        output_dim: s.action,
        horizon: s.horizon,
        n_obs_steps: s.to,
        cond_dim: s.cond,
        n_layer: s.n_layer,
        n_head: s.n_head,
        n_emb: s.n_emb,
        p_drop_emb: 0.0,
        p_drop_attn: s.p_drop_attn,
    };
    Ok(match family {
        Family::DpTransformer => ModelConfig::DpTransformer(dp_transformer::Config {
            dims: dims.clone(),
            causal_attn: s.causal,
            time_as_cond: true,
            n_cond_layers: 0,
        }),
        Family::Mtdp => ModelConfig::Mtdp(mtdp::Config {
            dims: dims.clone(),
            causal_attn: s.causal,
            n_cond_layers: 0,
            variant: variant.unwrap_or_default(),
        }),
        Family::DpDit => ModelConfig::DpDit(dp_dit::Config { dims: dims.clone() }),
        Family::DpUnet => ModelConfig::DpUnet(unet),
        Family::Mudp => ModelConfig::Mudp(mudp::Config {
            unet,
            n_head: s.n_head,
            mlp_ratio: 4,
        }),
    })
}

/// A whole low-dim policy config (the observation is one vector of the preset's size).
pub fn policy_config(preset_name: &str, model: &str) -> Result<PolicyConfig> {
    let s = size(preset_name)?;
    let m = model_config(preset_name, model)?;
    let horizon = match &m {
        ModelConfig::DpUnet(_) | ModelConfig::Mudp(_) if preset_name == "paper-image" => 16,
        _ => s.horizon,
    };
    let cfg = PolicyConfig {
        model: m,
        schedule: ScheduleConfig::default(),
        sampler: SamplerSpec::default(),
        horizon,
        n_obs_steps: s.to,
        n_action_steps: s.ta,
        action_start: None,
        action_dim: s.action,
        obs: ObsSpec {
            cameras: vec![],
            low_dim: vec![LowDimSpec {
                name: s.obs_key.into(),
                dim: s.cond,
            }],
            vision: None,
        },
        task: preset_name.into(),
    };
    cfg.validate()?;
    Ok(cfg)
}
