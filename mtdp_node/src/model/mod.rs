//! The noise-prediction networks.
//!
//! Every network maps a noisy action trajectory `sample` (B, horizon, action_dim), the diffusion
//! `timestep` (B,) and the observation condition `cond` (B, To, obs_feature_dim) to a tensor
//! shaped like `sample` (the predicted noise, or the clean sample).
//!
//! | family | file | what it is |
//! |---|---|---|
//! | `dp_transformer` | [`dp_transformer`] | diffusion_policy's TransformerForDiffusion |
//! | `dp_unet` | [`dp_unet`] | diffusion_policy's ConditionalUnet1D |
//! | `mtdp` | [`mtdp`] | DP-Transformer with Modulated Attention decoder blocks (4 variants) |
//! | `dp_dit` | [`dp_dit`] | DiT blocks over the action tokens, no encoder-decoder |
//! | `mudp` | [`mudp`] | DP-UNet with one Modulated Attention block per down / up stage |
//!
//! Weight names equal the PyTorch `state_dict` of the reference modules, so checkpoints load as
//! they are.

pub mod dp_dit;
pub mod dp_transformer;
pub mod dp_unet;
pub mod mtdp;
pub mod mudp;
pub mod transformer_dims;

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

pub use transformer_dims::TransformerDims;

use crate::config::PolicyConfig;
use crate::{Error, Result};

/// A network that predicts the noise (or the clean sample) of a noisy action trajectory.
pub trait NoiseModel: Send + Sync {
    /// `sample` (B, T, Da), `timestep` (B,) of any numeric dtype, `cond` (B, To, Dc).
    /// `train` enables dropout.
    fn forward_t(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor>;

    /// A copy of the network for fast batch-1 inference ([`crate::fast`]); `None` where there
    /// is none (the default).
    fn fast(
        &self,
        _opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        Ok(None)
    }

    /// Whether this is the stand-in of a released network (`Policy::release_reference_network`).
    fn released(&self) -> bool {
        false
    }

    /// Inference forward (no dropout).
    fn forward(&self, sample: &Tensor, timestep: &Tensor, cond: Option<&Tensor>) -> Result<Tensor> {
        self.forward_t(sample, timestep, cond, false)
    }
}

/// The network of a policy, tagged by family.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(tag = "family", rename_all = "snake_case")]
pub enum ModelConfig {
    DpTransformer(dp_transformer::Config),
    DpUnet(dp_unet::Config),
    Mtdp(mtdp::Config),
    DpDit(dp_dit::Config),
    Mudp(mudp::Config),
}

/// The model families: the one list that configs, presets, the CLI and error messages learn
/// the families from. A new family is a variant here, one in [`ModelConfig`] and its
/// `model/<family>.rs`; every `match` over this enum then says what else it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    DpTransformer,
    DpUnet,
    Mtdp,
    DpDit,
    Mudp,
}

impl Family {
    pub const ALL: [Family; 5] = [
        Family::DpTransformer,
        Family::DpUnet,
        Family::Mtdp,
        Family::DpDit,
        Family::Mudp,
    ];

    /// The name configs use (the `family:` tag of a [`ModelConfig`]).
    pub fn name(self) -> &'static str {
        match self {
            Self::DpTransformer => "dp_transformer",
            Self::DpUnet => "dp_unet",
            Self::Mtdp => "mtdp",
            Self::DpDit => "dp_dit",
            Self::Mudp => "mudp",
        }
    }

    /// Whether the family takes a Modulated Attention [`mtdp::Variant`] (`mtdp:<variant>`).
    pub fn has_variants(self) -> bool {
        matches!(self, Self::Mtdp)
    }

    /// The names, comma-separated (for error messages and help texts).
    pub fn names() -> String {
        Self::ALL.map(Self::name).join(", ")
    }
}

impl std::fmt::Display for Family {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Family {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| Error::Unknown {
                kind: "model family",
                name: s.into(),
                expected: Self::names(),
            })
    }
}

impl ModelConfig {
    /// The family.
    pub fn kind(&self) -> Family {
        match self {
            Self::DpTransformer(_) => Family::DpTransformer,
            Self::DpUnet(_) => Family::DpUnet,
            Self::Mtdp(_) => Family::Mtdp,
            Self::DpDit(_) => Family::DpDit,
            Self::Mudp(_) => Family::Mudp,
        }
    }

    /// The family name as written in configs (`mtdp`, `dp_unet`, ...).
    pub fn family(&self) -> &'static str {
        self.kind().name()
    }

    /// The variant (MTDP only), e.g. `m_self_attention`.
    pub fn variant(&self) -> Option<String> {
        match self {
            Self::Mtdp(c) => Some(c.variant.name().to_string()),
            _ => None,
        }
    }

    /// Builds the network; weights come from `vb` (names as the PyTorch state_dict).
    pub fn build(&self, vb: VarBuilder) -> Result<Box<dyn NoiseModel>> {
        Ok(match self {
            Self::DpTransformer(c) => {
                Box::new(dp_transformer::TransformerForDiffusion::new(c, vb)?)
            }
            Self::DpUnet(c) => Box::new(dp_unet::ConditionalUnet1D::new(c, vb)?),
            Self::Mtdp(c) => Box::new(mtdp::Mtdp::new(c, vb)?),
            Self::DpDit(c) => Box::new(dp_dit::DpDit::new(c, vb)?),
            Self::Mudp(c) => Box::new(mudp::Mudp::new(c, vb)?),
        })
    }

    /// The network's (input_dim, cond_dim, horizon) must match the policy's.
    pub fn validate(&self, p: &PolicyConfig) -> Result<()> {
        let (inp, cond, horizon, to) = self.io_dims();
        let want_cond = p.obs.feature_dim();
        let mut errs = vec![];
        if inp != p.action_dim {
            errs.push(format!(
                "model input_dim {inp} != action_dim {}",
                p.action_dim
            ));
        }
        if cond != want_cond {
            errs.push(format!(
                "model cond_dim {cond} != observation feature size {want_cond}"
            ));
        }
        if let Some(h) = horizon {
            if h != p.horizon {
                errs.push(format!("model horizon {h} != policy horizon {}", p.horizon));
            }
        }
        if let Some(to) = to {
            if to != p.n_obs_steps {
                errs.push(format!(
                    "model n_obs_steps {to} != policy n_obs_steps {}",
                    p.n_obs_steps
                ));
            }
        }
        if errs.is_empty() {
            Ok(())
        } else {
            Err(Error::config(errs.join("; ")))
        }
    }

    /// (action input dim, per-step cond dim, horizon if fixed, To if fixed).
    fn io_dims(&self) -> (usize, usize, Option<usize>, Option<usize>) {
        match self {
            Self::DpTransformer(dp_transformer::Config { dims: d, .. })
            | Self::Mtdp(mtdp::Config { dims: d, .. })
            | Self::DpDit(dp_dit::Config { dims: d }) => (
                d.input_dim,
                d.cond_dim,
                Some(d.horizon),
                Some(d.n_obs_steps),
            ),
            Self::DpUnet(c) => (
                c.input_dim,
                c.global_cond_dim / c.n_obs_steps.max(1),
                None,
                Some(c.n_obs_steps),
            ),
            Self::Mudp(c) => (
                c.unet.input_dim,
                c.unet.global_cond_dim / c.unet.n_obs_steps.max(1),
                None,
                Some(c.unet.n_obs_steps),
            ),
        }
    }
}

/// Converts a timestep tensor of any dtype to f32 of shape (B,), broadcasting a scalar.
pub(crate) fn timesteps_f32(timestep: &Tensor, batch: usize) -> Result<Tensor> {
    let t = timestep.to_dtype(candle_core::DType::F32)?;
    let t = match t.rank() {
        0 => t.reshape(1)?,
        1 => t,
        r => {
            return Err(Error::input(format!(
                "timestep must be a scalar or (B,), got rank {r}"
            )))
        }
    };
    Ok(if t.dim(0)? == 1 && batch != 1 {
        t.broadcast_as(batch)?.contiguous()?
    } else {
        t
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The family names of [`Family`] are the `family:` tags serde reads and writes.
    #[test]
    fn family_names_are_the_config_tags() {
        for f in Family::ALL {
            let cfg = crate::presets::model_config("pusht-lowdim", f.name()).unwrap();
            assert_eq!(cfg.kind(), f);
            let yaml = serde_yaml::to_string(&cfg).unwrap();
            assert!(
                yaml.starts_with(&format!("family: {}\n", f.name())),
                "{yaml}"
            );
            assert_eq!(f.name().parse::<Family>().unwrap(), f);
        }
        let e = "unet".parse::<Family>().unwrap_err().to_string();
        assert!(
            e.contains("dp_transformer, dp_unet, mtdp, dp_dit, mudp"),
            "{e}"
        );
    }
}
