//! LeRobot's normalization statistics, in either layout, as our per-key affine maps.
//!
//! - v0.4 and later: `policy_preprocessor.json` names a `normalizer_processor` step whose
//!   `state_file` holds flat keys `<feature>.<stat>`; `policy_postprocessor.json` names the
//!   `unnormalizer_processor` of the actions. Each step's `config` carries its `eps`, the
//!   feature types and the `norm_map` (which take precedence over `config.json`'s mapping),
//!   and optionally `normalize_observation_keys`.
//! - Before v0.4: buffers inside `model.safetensors`, `normalize_inputs.buffer_<key with _ for
//!   .>.<stat>` and `unnormalize_outputs.buffer_action.<stat>` (or, where 0.3 did not save that
//!   one, `normalize_targets.buffer_action.<stat>`, the same values).
//!
//! The formulas differ between the two (both read from LeRobot's sources):
//! - v0.4+: MEAN_STD `(x - mean) / (std + eps)`, MIN_MAX `2 (x - min) / d - 1` with
//!   `d = max - min`, or `eps` where that is 0; QUANTILES / QUANTILE10 the same with q01 / q99
//!   or q10 / q90. The inverse of MEAN_STD is `y std + mean` (no eps).
//! - before: MEAN_STD `(x - mean) / (std + 1e-8)`, MIN_MAX `2 (x - min) / (max - min + 1e-8) - 1`;
//!   inverses `y std + mean` and `(y + 1) / 2 (max - min) + min`.
//!
//! An observation map is built from the forward formula, the action map from the inverse one
//! (the node only ever unnormalizes actions), each in f64 and stored as f32 scale / offset.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde_json::Value as Json;

use super::config::{parse_norm_map, FeatureType, LeRobotConfig, NormMode};
use crate::normalizer::Affine;
use crate::{Error, Result};

/// Where the statistics came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// v0.4+ processor files.
    Processors,
    /// Buffers inside `model.safetensors` (before v0.4).
    InModel,
}

/// The epsilon of the pre-0.4 `Normalize` module.
const LEGACY_EPS: f64 = 1e-8;

/// Statistics of one direction (observations or actions).
struct StatSet {
    /// `<feature>` -> `<stat>` -> values.
    stats: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    eps: f64,
    /// Feature type -> mode, from the processor's config (v0.4+).
    norm_map: Option<BTreeMap<FeatureType, NormMode>>,
    /// Only these keys are normalized (v0.4+ `normalize_observation_keys`), if set.
    only: Option<Vec<String>>,
}

/// Every statistic the policy needs, as affine maps keyed by LeRobot feature key.
pub struct Stats {
    pub layout: Layout,
    inputs: StatSet,
    outputs: StatSet,
}

fn values(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
}

fn read_json(path: &Path) -> Result<Json> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })?;
    serde_json::from_str(&text).map_err(|e| Error::checkpoint(path, format!("not valid JSON: {e}")))
}

/// The step of a processor pipeline whose `registry_name` is `name`: (its config, its state
/// file path).
fn processor_step(dir: &Path, file: &str, name: &str) -> Result<(Json, std::path::PathBuf)> {
    let path = dir.join(file);
    let pipe = read_json(&path)?;
    let steps = pipe
        .get("steps")
        .and_then(Json::as_array)
        .ok_or_else(|| Error::checkpoint(&path, "no `steps` list"))?;
    let step = steps
        .iter()
        .find(|s| s.get("registry_name").and_then(Json::as_str) == Some(name))
        .ok_or_else(|| {
            Error::checkpoint(
                &path,
                format!("no `{name}` step: the policy's statistics are not in this pipeline"),
            )
        })?;
    let state = step
        .get("state_file")
        .and_then(Json::as_str)
        .ok_or_else(|| Error::checkpoint(&path, format!("the `{name}` step has no state_file")))?;
    if state.contains('/') || state.contains('\\') || state.starts_with('.') {
        return Err(Error::checkpoint(
            &path,
            format!("state_file `{state}` must be a file name inside the policy folder"),
        ));
    }
    let cfg = step.get("config").cloned().unwrap_or(Json::Null);
    Ok((cfg, dir.join(state)))
}

fn step_set(cfg: &Json, state: &Path) -> Result<StatSet> {
    let tensors = candle_core::safetensors::load(state, &Device::Cpu)
        .map_err(|e| Error::checkpoint(state, format!("cannot read the statistics: {e}")))?;
    let mut stats: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    for (k, t) in &tensors {
        let Some((feature, stat)) = k.rsplit_once('.') else {
            return Err(Error::checkpoint(
                state,
                format!("statistic `{k}` is not named `<feature>.<stat>`"),
            ));
        };
        stats
            .entry(feature.to_string())
            .or_default()
            .insert(stat.to_string(), values(t)?);
    }
    let eps = match cfg.get("eps") {
        None | Some(Json::Null) => 1e-8,
        Some(v) => v
            .as_f64()
            .filter(|e| e.is_finite() && *e >= 0.0)
            .ok_or_else(|| Error::checkpoint(state, format!("the step's eps is {v}")))?,
    };
    let norm_map = match cfg.get("norm_map") {
        Some(Json::Object(m)) => {
            Some(parse_norm_map(m).map_err(|e| Error::checkpoint(state, format!("norm_map.{e}")))?)
        }
        _ => None,
    };
    let only = cfg
        .get("normalize_observation_keys")
        .and_then(Json::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect()
        });
    Ok(StatSet {
        stats,
        eps,
        norm_map,
        only,
    })
}

impl Stats {
    /// Reads the statistics: the processor files when `policy_preprocessor.json` exists, else
    /// the buffers among `weights` (the tensors of `model.safetensors`).
    pub fn read(dir: &Path, weights: &BTreeMap<String, Tensor>) -> Result<Self> {
        if dir.join("policy_preprocessor.json").exists() {
            let (icfg, istate) =
                processor_step(dir, "policy_preprocessor.json", "normalizer_processor")?;
            let (ocfg, ostate) =
                processor_step(dir, "policy_postprocessor.json", "unnormalizer_processor")?;
            return Ok(Self {
                layout: Layout::Processors,
                inputs: step_set(&icfg, &istate)?,
                outputs: step_set(&ocfg, &ostate)?,
            });
        }
        let legacy = |prefix: &str| -> Result<StatSet> {
            let mut stats: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
            for (k, t) in weights {
                if let Some(rest) = k.strip_prefix(prefix) {
                    if let Some((buf, stat)) = rest.rsplit_once('.') {
                        stats
                            .entry(buf.to_string())
                            .or_default()
                            .insert(stat.to_string(), values(t)?);
                    }
                }
            }
            Ok(StatSet {
                stats,
                eps: LEGACY_EPS,
                norm_map: None,
                only: None,
            })
        };
        let inputs = legacy("normalize_inputs.buffer_")?;
        let mut outputs = legacy("unnormalize_outputs.buffer_")?;
        // LeRobot 0.3 drops `unnormalize_outputs.buffer_action.*` on save when it shares memory
        // with `normalize_targets` (statistics given as numpy arrays, the training path), and
        // loads it back as inf; the same statistics are in `normalize_targets`.
        if !outputs.stats.contains_key("action") {
            let targets = legacy("normalize_targets.buffer_")?;
            if let Some(a) = targets.stats.get("action") {
                outputs.stats.insert("action".into(), a.clone());
            }
        }
        if inputs.stats.is_empty() && outputs.stats.is_empty() {
            return Err(Error::checkpoint(
                dir,
                "no statistics: neither policy_preprocessor.json (LeRobot 0.4+) nor \
                 `normalize_inputs.buffer_*` tensors in model.safetensors (before 0.4)",
            ));
        }
        Ok(Self {
            layout: Layout::InModel,
            inputs,
            outputs,
        })
    }

    /// The map of input feature `key` (of type `kind`, `dim` values per element; cameras have
    /// 3, one per channel): `x * scale + offset`.
    pub fn input_affine(
        &self,
        cfg: &LeRobotConfig,
        key: &str,
        kind: FeatureType,
        dim: usize,
    ) -> Result<Affine> {
        let set = &self.inputs;
        let skip = set
            .only
            .as_ref()
            .is_some_and(|o| !o.iter().any(|k| k == key));
        let mode = if skip {
            NormMode::Identity
        } else {
            self.mode(set, cfg, kind)
        };
        self.affine(set, key, mode, dim, false)
    }

    /// The map whose inverse unnormalizes the actions.
    pub fn action_affine(&self, cfg: &LeRobotConfig, dim: usize) -> Result<Affine> {
        let mode = self.mode(&self.outputs, cfg, FeatureType::Action);
        self.affine(&self.outputs, "action", mode, dim, true)
    }

    fn mode(&self, set: &StatSet, cfg: &LeRobotConfig, kind: FeatureType) -> NormMode {
        match &set.norm_map {
            Some(m) => m.get(&kind).copied().unwrap_or(NormMode::Identity),
            None => cfg.mode(kind),
        }
    }

    fn affine(
        &self,
        set: &StatSet,
        key: &str,
        mode: NormMode,
        dim: usize,
        inverse: bool,
    ) -> Result<Affine> {
        let dev = Device::Cpu;
        let (scale, offset): (Vec<f64>, Vec<f64>) = if mode == NormMode::Identity {
            (vec![1.0; dim], vec![0.0; dim])
        } else {
            let stat_key = match self.layout {
                Layout::Processors => key.to_string(),
                Layout::InModel => key.replace('.', "_"),
            };
            let stats = set.stats.get(&stat_key).ok_or_else(|| {
                Error::config(format!(
                    "no statistics for `{key}` ({mode:?} normalization): the policy folder's \
                     statistics hold {}",
                    set.stats.keys().cloned().collect::<Vec<_>>().join(", ")
                ))
            })?;
            let get = |name: &str| -> Result<&Vec<f64>> {
                let v = stats.get(name).ok_or_else(|| {
                    Error::config(format!(
                        "`{key}`: {mode:?} normalization needs the statistic `{name}`, which \
                         is missing"
                    ))
                })?;
                if v.len() != dim {
                    return Err(Error::config(format!(
                        "`{key}`: statistic `{name}` has {} values, the feature has {dim}",
                        v.len()
                    )));
                }
                if let Some(x) = v.iter().find(|x| !x.is_finite()) {
                    return Err(Error::config(format!(
                        "`{key}`: statistic `{name}` holds {x} (statistics never set?)"
                    )));
                }
                Ok(v)
            };
            let legacy = self.layout == Layout::InModel;
            match mode {
                NormMode::Identity => unreachable!("handled above"),
                NormMode::MeanStd => {
                    let (mean, std) = (get("mean")?, get("std")?);
                    // forward (x - mean) / (std + eps); inverse y std + mean
                    let d: Vec<f64> = std
                        .iter()
                        .map(|s| if inverse { *s } else { s + set.eps })
                        .collect();
                    let constant: Vec<bool> = std.iter().map(|s| *s == 0.0).collect();
                    let (mut sc, mut off) = from_denominators(&d, mean, 1.0, key)?;
                    if !inverse {
                        pin_constant(&mut sc, &mut off, &constant, 0.0);
                    }
                    (sc, off)
                }
                NormMode::MinMax | NormMode::Quantiles | NormMode::Quantile10 => {
                    let (lo, hi) = match mode {
                        NormMode::MinMax => ("min", "max"),
                        NormMode::Quantiles => ("q01", "q99"),
                        _ => ("q10", "q90"),
                    };
                    if legacy && mode != NormMode::MinMax {
                        return Err(Error::config(format!(
                            "`{key}`: {mode:?} normalization with statistics inside \
                             model.safetensors (LeRobot before 0.4 had no such mode)"
                        )));
                    }
                    let (mn, mx) = (get(lo)?, get(hi)?);
                    let d: Vec<f64> = mn
                        .iter()
                        .zip(mx)
                        .map(|(a, b)| {
                            let r = b - a;
                            if legacy {
                                if inverse {
                                    r
                                } else {
                                    r + set.eps
                                }
                            } else if r == 0.0 {
                                set.eps
                            } else {
                                r
                            }
                        })
                        .collect();
                    // y = 2 (x - lo) / d - 1 = (x - (lo + d / 2)) / (d / 2)
                    let half: Vec<f64> = d.iter().map(|v| v / 2.0).collect();
                    let centre: Vec<f64> = mn.iter().zip(&half).map(|(a, h)| a + h).collect();
                    let constant: Vec<bool> = mn.iter().zip(mx).map(|(a, b)| a == b).collect();
                    let (mut sc, mut off) = from_denominators(&half, &centre, 1.0, key)?;
                    if !inverse {
                        pin_constant(&mut sc, &mut off, &constant, -1.0);
                    }
                    (sc, off)
                }
            }
        };
        let f32v =
            |v: Vec<f64>| -> Result<Tensor> { Ok(Tensor::new(v, &dev)?.to_dtype(DType::F32)?) };
        Ok(Affine {
            scale: f32v(scale)?,
            offset: f32v(offset)?,
        })
    }
}

/// A constant input dimension (zero std or range): LeRobot divides by its eps there, so its
/// output at the constant is exact (0 for MEAN_STD, -1 for MIN_MAX) but `x * scale + offset`
/// with a scale of 1e8 in f32 would lose it to rounding. Such a dimension maps every input to
/// LeRobot's value at the constant (any other input would be ~1e8 in LeRobot, far outside
/// what the network saw in training).
fn pin_constant(scale: &mut [f64], offset: &mut [f64], constant: &[bool], value: f64) {
    for ((s, o), c) in scale.iter_mut().zip(offset.iter_mut()).zip(constant) {
        if *c {
            *s = 0.0;
            *o = value;
        }
    }
}

/// `y = (x - centre) / d * gain` as (scale, offset).
fn from_denominators(
    d: &[f64],
    centre: &[f64],
    gain: f64,
    key: &str,
) -> Result<(Vec<f64>, Vec<f64>)> {
    if let Some(v) = d.iter().find(|v| v.abs() == 0.0 || !v.is_finite()) {
        return Err(Error::config(format!(
            "`{key}`: a normalization denominator is {v} (a zero standard deviation or range \
             with eps 0)"
        )));
    }
    let scale: Vec<f64> = d.iter().map(|v| gain / v).collect();
    let offset: Vec<f64> = centre.iter().zip(&scale).map(|(c, s)| -c * s).collect();
    Ok((scale, offset))
}
