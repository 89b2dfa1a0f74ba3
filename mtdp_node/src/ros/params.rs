//! The node's parameter set: names (a contract with external tools), types, defaults,
//! validation, and the values declared on the ROS node (so the rcl_interfaces parameter
//! services report them).
//!
//! Values come from [`super::args`] (parameter files and `-p`); defaults that depend on the
//! checkpoint (`sampler`, `num_inference_steps`, `timestep_spacing`, `n_action_steps`) are
//! resolved by [`NodeParams::resolve`] once the checkpoint's [`PolicyConfig`] is known.

use std::collections::BTreeMap;
use std::path::PathBuf;

use ros2_client::ParameterValue;

use super::args::RawValue;
use crate::config::PolicyConfig;
use crate::diffusion::{SamplerKind, SamplerSpec, TimestepSpacing};

/// A bad or missing parameter; the message names the parameter.
#[derive(Debug, thiserror::Error)]
#[error("parameter `{name}`: {msg}")]
pub struct ParamError {
    pub name: String,
    pub msg: String,
}

fn perr(name: &str, msg: impl Into<String>) -> ParamError {
    ParamError {
        name: name.into(),
        msg: msg.into(),
    }
}

/// Reliability of a topic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reliability {
    BestEffort,
    Reliable,
}

/// QoS of one topic class (keep-last `depth`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TopicQos {
    pub reliability: Reliability,
    pub depth: usize,
}

/// The low-dim message type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProprioType {
    JointState,
    Float32MultiArray,
}

/// How `~/reset` maps std_srvs/Trigger onto DDS topics. RMW implementations differ:
/// rmw_fastrtps (the Jazzy default) uses the "enhanced" RPC-over-DDS mapping (request id in
/// the sample's inline QoS), rmw_cyclonedds puts a 16-byte request header in the payload.
/// `Both` serves the two on the same topics (each server ignores requests it cannot decode).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServiceMappingChoice {
    Both,
    Enhanced,
    Cyclone,
}

impl ServiceMappingChoice {
    pub fn mappings(self) -> Vec<ros2_client::ServiceMapping> {
        use ros2_client::ServiceMapping as M;
        match self {
            Self::Both => vec![M::Enhanced, M::Cyclone],
            Self::Enhanced => vec![M::Enhanced],
            Self::Cyclone => vec![M::Cyclone],
        }
    }
    fn name(self) -> &'static str {
        match self {
            Self::Both => "both",
            Self::Enhanced => "enhanced",
            Self::Cyclone => "cyclone",
        }
    }
}

/// Every parameter of the node, typed.
#[derive(Clone, Debug)]
pub struct NodeParams {
    pub checkpoint: PathBuf,
    /// `None`: the checkpoint's sampler.
    pub sampler: Option<SamplerKind>,
    pub num_inference_steps: Option<usize>,
    pub timestep_spacing: Option<TimestepSpacing>,
    pub seed: u64,
    pub control_rate_hz: f64,
    /// `None`: the checkpoint's Ta.
    pub n_action_steps: Option<usize>,
    pub image_topics: Vec<String>,
    pub proprio_topic: String,
    pub proprio_type: ProprioType,
    pub proprio_joint_names: Vec<String>,
    pub action_topic: String,
    pub action_frame_id: String,
    pub obs_max_age_s: f64,
    /// Observations of the cameras and proprio match when their stamps differ by at most this.
    pub stamp_tolerance_s: f64,
    pub action_joint_names: Vec<String>,
    pub image_qos: TopicQos,
    pub proprio_qos: TopicQos,
    pub action_qos: TopicQos,
    pub diagnostics_period_s: f64,
    pub reset_service_mapping: ServiceMappingChoice,
    /// Weight storage of the batch-1 fast path (`None`: `MTDP_WEIGHTS`, else f32).
    pub weights: Option<crate::fast::WeightPrecision>,
    /// Threads of the fast path (`None`: `MTDP_THREADS`, else the cores up to 4).
    pub threads: Option<usize>,
    /// Keep the candle copy of the network beside the fast copy (default false: the node
    /// predicts at batch 1 only, so the weights are held once).
    pub keep_reference_network: bool,
    /// Read every time from `/clock` (rosgraph_msgs/Clock) instead of the system clock.
    pub use_sim_time: bool,
}

/// Names of all parameters, for warnings about unknown ones.
pub const NAMES: &[&str] = &[
    "checkpoint",
    "sampler",
    "num_inference_steps",
    "timestep_spacing",
    "seed",
    "control_rate_hz",
    "n_action_steps",
    "image_topics",
    "proprio_topic",
    "proprio_type",
    "proprio_joint_names",
    "action_topic",
    "action_frame_id",
    "obs_max_age_s",
    "stamp_tolerance_s",
    "action_joint_names",
    "image_qos_reliability",
    "image_qos_depth",
    "proprio_qos_reliability",
    "proprio_qos_depth",
    "action_qos_reliability",
    "action_qos_depth",
    "diagnostics_period_s",
    "reset_service_mapping",
    "weights",
    "threads",
    "keep_reference_network",
    "use_sim_time",
];

struct Reader<'a>(&'a BTreeMap<String, RawValue>);

impl Reader<'_> {
    fn string(&self, name: &str) -> Result<Option<String>, ParamError> {
        match self.0.get(name) {
            None => Ok(None),
            Some(RawValue::String(s)) => Ok(Some(s.clone())),
            Some(v) => Err(perr(name, format!("expected a string, got {v:?}"))),
        }
    }
    fn boolean(&self, name: &str) -> Result<Option<bool>, ParamError> {
        match self.0.get(name) {
            None => Ok(None),
            Some(RawValue::Bool(b)) => Ok(Some(*b)),
            Some(v) => Err(perr(name, format!("expected true or false, got {v:?}"))),
        }
    }
    fn float(&self, name: &str) -> Result<Option<f64>, ParamError> {
        match self.0.get(name) {
            None => Ok(None),
            Some(RawValue::Double(d)) => Ok(Some(*d)),
            Some(RawValue::Int(i)) => Ok(Some(*i as f64)),
            Some(v) => Err(perr(name, format!("expected a number, got {v:?}"))),
        }
    }
    fn uint(&self, name: &str) -> Result<Option<u64>, ParamError> {
        match self.0.get(name) {
            None => Ok(None),
            Some(RawValue::Int(i)) if *i >= 0 => Ok(Some(*i as u64)),
            Some(v) => Err(perr(
                name,
                format!("expected a non-negative integer, got {v:?}"),
            )),
        }
    }
    fn strings(&self, name: &str) -> Result<Option<Vec<String>>, ParamError> {
        match self.0.get(name) {
            None => Ok(None),
            Some(RawValue::Array(items)) => items
                .iter()
                .map(|i| match i {
                    RawValue::String(s) => Ok(s.clone()),
                    v => Err(perr(
                        name,
                        format!("expected an array of strings, got element {v:?}"),
                    )),
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Some),
            Some(v) => Err(perr(
                name,
                format!("expected an array of strings, got {v:?}"),
            )),
        }
    }
    fn qos(
        &self,
        prefix: &str,
        default: Reliability,
        depth: usize,
    ) -> Result<TopicQos, ParamError> {
        let rname = format!("{prefix}_qos_reliability");
        let reliability = match self.string(&rname)?.as_deref() {
            None => default,
            Some("best_effort") => Reliability::BestEffort,
            Some("reliable") => Reliability::Reliable,
            Some(o) => {
                return Err(perr(
                    &rname,
                    format!("`{o}`: expected best_effort or reliable"),
                ))
            }
        };
        let dname = format!("{prefix}_qos_depth");
        let depth = self.uint(&dname)?.map(|d| d as usize).unwrap_or(depth);
        if depth == 0 {
            return Err(perr(&dname, "must be at least 1"));
        }
        Ok(TopicQos { reliability, depth })
    }
}

impl NodeParams {
    /// Types and checks the raw values; `checkpoint` and `action_joint_names` are required.
    pub fn from_raw(raw: &BTreeMap<String, RawValue>) -> Result<Self, ParamError> {
        let r = Reader(raw);
        let checkpoint: PathBuf = r
            .string("checkpoint")?
            .filter(|s| !s.is_empty())
            .ok_or_else(|| perr("checkpoint", "missing (give the policy checkpoint file)"))?
            .into();
        let sampler = r
            .string("sampler")?
            .map(|s| {
                s.parse::<SamplerKind>()
                    .map_err(|e| perr("sampler", e.to_string()))
            })
            .transpose()?;
        let timestep_spacing = r
            .string("timestep_spacing")?
            .map(|s| {
                s.parse::<TimestepSpacing>()
                    .map_err(|e| perr("timestep_spacing", e.to_string()))
            })
            .transpose()?;
        let num_inference_steps = r.uint("num_inference_steps")?.map(|n| n as usize);
        if num_inference_steps == Some(0) {
            return Err(perr("num_inference_steps", "must be at least 1"));
        }
        let n_action_steps = r.uint("n_action_steps")?.map(|n| n as usize);
        if n_action_steps == Some(0) {
            return Err(perr("n_action_steps", "must be at least 1"));
        }
        let positive = |name: &str, default: f64| -> Result<f64, ParamError> {
            let v = r.float(name)?.unwrap_or(default);
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(perr(name, format!("must be a positive number, got {v}")))
            }
        };
        let control_rate_hz = positive("control_rate_hz", 10.0)?;
        let obs_max_age_s = positive("obs_max_age_s", 0.5)?;
        let stamp_tolerance_s = positive("stamp_tolerance_s", 0.5 / control_rate_hz)?;
        let diagnostics_period_s = positive("diagnostics_period_s", 1.0)?;
        let action_joint_names = r
            .strings("action_joint_names")?
            .filter(|v| !v.is_empty())
            .ok_or_else(|| {
                perr(
                    "action_joint_names",
                    "missing (one name per action dimension)",
                )
            })?;
        let proprio_type = match r.string("proprio_type")?.as_deref() {
            None | Some("joint_state") => ProprioType::JointState,
            Some("float32_multi_array") => ProprioType::Float32MultiArray,
            Some(o) => {
                return Err(perr(
                    "proprio_type",
                    format!("`{o}`: expected joint_state or float32_multi_array"),
                ))
            }
        };
        let topic = |name: &str, default: &str| -> Result<String, ParamError> {
            let t = r.string(name)?.unwrap_or_else(|| default.to_string());
            if t.is_empty() {
                Err(perr(name, "empty topic name"))
            } else {
                Ok(t)
            }
        };
        let image_topics = r.strings("image_topics")?.unwrap_or_default();
        if image_topics.iter().any(|t| t.is_empty()) {
            return Err(perr("image_topics", "empty topic name"));
        }
        let reset_service_mapping = match r.string("reset_service_mapping")?.as_deref() {
            None | Some("both") => ServiceMappingChoice::Both,
            Some("enhanced") => ServiceMappingChoice::Enhanced,
            Some("cyclone") => ServiceMappingChoice::Cyclone,
            Some(o) => {
                return Err(perr(
                    "reset_service_mapping",
                    format!("`{o}`: expected both, enhanced or cyclone"),
                ))
            }
        };
        let weights = r
            .string("weights")?
            .map(|s| {
                s.parse::<crate::fast::WeightPrecision>()
                    .map_err(|e| perr("weights", e.to_string()))
            })
            .transpose()?;
        let threads = r.uint("threads")?.map(|n| n as usize);
        if threads == Some(0) {
            return Err(perr("threads", "must be at least 1"));
        }
        let keep_reference_network = r.boolean("keep_reference_network")?.unwrap_or(false);
        let use_sim_time = r.boolean("use_sim_time")?.unwrap_or(false);
        Ok(Self {
            weights,
            threads,
            keep_reference_network,
            use_sim_time,
            reset_service_mapping,
            checkpoint,
            sampler,
            num_inference_steps,
            timestep_spacing,
            seed: r.uint("seed")?.unwrap_or(0),
            control_rate_hz,
            n_action_steps,
            image_topics,
            proprio_topic: topic("proprio_topic", "/joint_states")?,
            proprio_type,
            proprio_joint_names: r.strings("proprio_joint_names")?.unwrap_or_default(),
            action_topic: topic("action_topic", "~/action_chunk")?,
            action_frame_id: r.string("action_frame_id")?.unwrap_or_default(),
            obs_max_age_s,
            stamp_tolerance_s,
            action_joint_names,
            image_qos: r.qos("image", Reliability::BestEffort, 2)?,
            proprio_qos: r.qos("proprio", Reliability::BestEffort, 10)?,
            action_qos: r.qos("action", Reliability::Reliable, 10)?,
            diagnostics_period_s,
        })
    }

    /// Resolves the checkpoint-dependent defaults and checks the parameters against the
    /// checkpoint (camera count, action dim, Ta range, low-dim size).
    pub fn resolve(&mut self, cfg: &PolicyConfig) -> Result<SamplerSpec, ParamError> {
        let cams = cfg.obs.cameras.len();
        if self.image_topics.len() != cams {
            return Err(perr(
                "image_topics",
                format!(
                    "has {} topics, the checkpoint has {cams} camera(s) ({})",
                    self.image_topics.len(),
                    cfg.obs
                        .cameras
                        .iter()
                        .map(|c| c.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        if self.action_joint_names.len() != cfg.action_dim {
            return Err(perr(
                "action_joint_names",
                format!(
                    "has {} names, the checkpoint's action has {} dimensions",
                    self.action_joint_names.len(),
                    cfg.action_dim
                ),
            ));
        }
        let lowdim = cfg.obs.low_dim_total();
        if !self.proprio_joint_names.is_empty() && self.proprio_joint_names.len() != lowdim {
            return Err(perr(
                "proprio_joint_names",
                format!(
                    "has {} names, the checkpoint's low-dim observation has {lowdim} values",
                    self.proprio_joint_names.len()
                ),
            ));
        }
        let max_ta = cfg.horizon + 1 - cfg.n_obs_steps;
        let ta = *self.n_action_steps.get_or_insert(cfg.n_action_steps);
        if ta > max_ta {
            return Err(perr(
                "n_action_steps",
                format!("{ta} exceeds horizon - n_obs_steps + 1 = {max_ta} of the checkpoint"),
            ));
        }
        let mut spec = cfg.sampler.clone();
        spec.kind = *self.sampler.get_or_insert(spec.kind);
        spec.num_inference_steps = *self
            .num_inference_steps
            .get_or_insert(spec.num_inference_steps);
        spec.timestep_spacing = *self.timestep_spacing.get_or_insert(spec.timestep_spacing);
        Ok(spec)
    }

    /// The values declared on the node (after [`Self::resolve`]).
    pub fn declared(&self) -> Vec<(&'static str, ParameterValue)> {
        use ParameterValue as P;
        let kind = |k: Option<SamplerKind>| match k {
            Some(SamplerKind::Ddpm) => "ddpm",
            Some(SamplerKind::Ddim) => "ddim",
            Some(SamplerKind::Dpmpp) => "dpmpp",
            None => "",
        };
        let spacing = |s: Option<TimestepSpacing>| match s {
            Some(TimestepSpacing::Leading) => "leading",
            Some(TimestepSpacing::Trailing) => "trailing",
            Some(TimestepSpacing::Linspace) => "linspace",
            None => "",
        };
        let rel = |q: TopicQos| match q.reliability {
            Reliability::BestEffort => "best_effort".to_string(),
            Reliability::Reliable => "reliable".to_string(),
        };
        vec![
            (
                "checkpoint",
                P::String(self.checkpoint.display().to_string()),
            ),
            ("sampler", P::String(kind(self.sampler).into())),
            (
                "num_inference_steps",
                P::Integer(self.num_inference_steps.unwrap_or(0) as i64),
            ),
            (
                "timestep_spacing",
                P::String(spacing(self.timestep_spacing).into()),
            ),
            ("seed", P::Integer(self.seed as i64)),
            (
                "weights",
                P::String(self.weights.map_or("", |w| w.name()).into()),
            ),
            ("threads", P::Integer(self.threads.unwrap_or(0) as i64)),
            (
                "keep_reference_network",
                P::Boolean(self.keep_reference_network),
            ),
            ("use_sim_time", P::Boolean(self.use_sim_time)),
            ("control_rate_hz", P::Double(self.control_rate_hz)),
            (
                "n_action_steps",
                P::Integer(self.n_action_steps.unwrap_or(0) as i64),
            ),
            ("image_topics", P::StringArray(self.image_topics.clone())),
            ("proprio_topic", P::String(self.proprio_topic.clone())),
            (
                "proprio_type",
                P::String(
                    match self.proprio_type {
                        ProprioType::JointState => "joint_state",
                        ProprioType::Float32MultiArray => "float32_multi_array",
                    }
                    .into(),
                ),
            ),
            (
                "proprio_joint_names",
                P::StringArray(self.proprio_joint_names.clone()),
            ),
            ("action_topic", P::String(self.action_topic.clone())),
            ("action_frame_id", P::String(self.action_frame_id.clone())),
            ("obs_max_age_s", P::Double(self.obs_max_age_s)),
            ("stamp_tolerance_s", P::Double(self.stamp_tolerance_s)),
            (
                "action_joint_names",
                P::StringArray(self.action_joint_names.clone()),
            ),
            ("image_qos_reliability", P::String(rel(self.image_qos))),
            ("image_qos_depth", P::Integer(self.image_qos.depth as i64)),
            ("proprio_qos_reliability", P::String(rel(self.proprio_qos))),
            (
                "proprio_qos_depth",
                P::Integer(self.proprio_qos.depth as i64),
            ),
            ("action_qos_reliability", P::String(rel(self.action_qos))),
            ("action_qos_depth", P::Integer(self.action_qos.depth as i64)),
            ("diagnostics_period_s", P::Double(self.diagnostics_period_s)),
            (
                "reset_service_mapping",
                P::String(self.reset_service_mapping.name().into()),
            ),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(pairs: &[(&str, RawValue)]) -> BTreeMap<String, RawValue> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect()
    }
    fn names(n: &[&str]) -> RawValue {
        RawValue::Array(n.iter().map(|s| RawValue::String(s.to_string())).collect())
    }

    #[test]
    fn defaults_and_required() {
        let base = raw(&[
            ("checkpoint", RawValue::String("c.safetensors".into())),
            ("action_joint_names", names(&["x", "y"])),
        ]);
        let p = NodeParams::from_raw(&base).unwrap();
        assert_eq!(p.control_rate_hz, 10.0);
        assert_eq!(p.obs_max_age_s, 0.5);
        assert_eq!(p.proprio_topic, "/joint_states");
        assert_eq!(p.action_topic, "~/action_chunk");
        assert_eq!(p.image_qos.reliability, Reliability::BestEffort);
        assert_eq!(p.action_qos.reliability, Reliability::Reliable);
        assert!(p.sampler.is_none() && p.n_action_steps.is_none());
        assert!(p.weights.is_none() && p.threads.is_none());

        let mut m = base.clone();
        m.remove("checkpoint");
        assert_eq!(NodeParams::from_raw(&m).unwrap_err().name, "checkpoint");
        let mut m = base.clone();
        m.remove("action_joint_names");
        assert_eq!(
            NodeParams::from_raw(&m).unwrap_err().name,
            "action_joint_names"
        );
        for (k, v) in [
            ("sampler", RawValue::String("euler".into())),
            ("control_rate_hz", RawValue::Double(-1.0)),
            ("seed", RawValue::String("x".into())),
            ("image_topics", RawValue::String("/a".into())),
            (
                "image_qos_reliability",
                RawValue::String("sometimes".into()),
            ),
            ("n_action_steps", RawValue::Int(0)),
            ("weights", RawValue::String("f8".into())),
            ("threads", RawValue::Int(0)),
            ("keep_reference_network", RawValue::String("yes".into())),
            ("use_sim_time", RawValue::Int(1)),
        ] {
            let mut m = base.clone();
            m.insert(k.into(), v);
            assert_eq!(NodeParams::from_raw(&m).unwrap_err().name, k);
        }
        let mut m = base;
        m.insert("sampler".into(), RawValue::String("ddim".into()));
        m.insert("control_rate_hz".into(), RawValue::Int(20));
        m.insert("weights".into(), RawValue::String("f16".into()));
        m.insert("threads".into(), RawValue::Int(1));
        let p = NodeParams::from_raw(&m).unwrap();
        assert_eq!(p.weights, Some(crate::fast::WeightPrecision::F16));
        assert_eq!(p.threads, Some(1));
        assert_eq!(p.sampler, Some(SamplerKind::Ddim));
        assert_eq!(p.control_rate_hz, 20.0);
    }
}
