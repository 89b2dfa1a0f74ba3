//! The node's parameter set: names (a contract with external tools), types, defaults,
//! validation, and the values declared on the ROS node (so the rcl_interfaces parameter
//! services report them).
//!
//! [`PARAMS`] describes every parameter once (name, type, default, dynamic or read-only,
//! range, one line of doc); `mtdp_node --help` and the README's parameter table are made from
//! it, and tests hold the parsing, the declared values and the README to it.
//!
//! Values come from [`super::args`] (parameter files and `-p`); defaults that depend on the
//! checkpoint (`sampler`, `num_inference_steps`, `timestep_spacing`, `n_action_steps`) are
//! resolved by [`NodeParams::resolve`] once the checkpoint's [`PolicyConfig`] is known. The
//! dynamic parameters change while the node runs ([`Live::set`], from `ros2 param set`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use ros2_client::ParameterValue;

use super::args::RawValue;
use super::limits::{ActionLimits, LimitMode};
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
    /// Configure and activate at start (the lifecycle's transitions otherwise).
    pub autostart: bool,
    /// Under sim time, the inference time chained chunks assume (`None`: measured).
    pub sim_inference_time_s: Option<f64>,
    /// `action_min`, `action_max`, `max_action_delta`, `action_limit_mode`.
    pub limits: ActionLimits,
}

/// The type of a parameter's value (as declared on the node).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Int,
    Double,
    String,
    StringArray,
    DoubleArray,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "bool",
            Self::Int => "int",
            Self::Double => "double",
            Self::String => "string",
            Self::StringArray => "string[]",
            Self::DoubleArray => "double[]",
        }
    }
}

/// One parameter of the node.
#[derive(Clone, Copy, Debug)]
pub struct ParamDoc {
    pub name: &'static str,
    pub kind: Kind,
    /// The default, as text (`required`, or what an empty value means).
    pub default: &'static str,
    /// Changes while the node runs (`ros2 param set`), from the next chunk on; the others are
    /// read-only.
    pub dynamic: bool,
    /// Allowed values, as text.
    pub range: &'static str,
    pub doc: &'static str,
}

const fn param(
    name: &'static str,
    kind: Kind,
    default: &'static str,
    dynamic: bool,
    range: &'static str,
    doc: &'static str,
) -> ParamDoc {
    ParamDoc {
        name,
        kind,
        default,
        dynamic,
        range,
        doc,
    }
}

use Kind::{Bool, Double, DoubleArray, Int, String as Str, StringArray};

/// Every parameter of the node.
pub const PARAMS: &[ParamDoc] = &[
    param(
        "checkpoint",
        Str,
        "required",
        false,
        "a file",
        "the policy: `.safetensors` of `mtdp train` / `mtdp import`",
    ),
    param(
        "sampler",
        Str,
        "the checkpoint's",
        true,
        "ddpm, ddim, dpmpp",
        "the reverse-diffusion sampler",
    ),
    param(
        "num_inference_steps",
        Int,
        "the checkpoint's",
        true,
        "1 ..= num_train_timesteps",
        "sampler steps per chunk",
    ),
    param(
        "timestep_spacing",
        Str,
        "the checkpoint's",
        true,
        "leading, trailing, linspace",
        "how the sampler's timesteps are spread",
    ),
    param(
        "seed",
        Int,
        "0",
        false,
        ">= 0",
        "noise seed of chunk k is seed + k",
    ),
    param(
        "control_rate_hz",
        Double,
        "10.0",
        true,
        "> 0",
        "control steps per second (the spacing of a chunk's points)",
    ),
    param(
        "n_action_steps",
        Int,
        "the checkpoint's",
        true,
        "1 ..= horizon - action_start",
        "actions executed per chunk (Ta)",
    ),
    param(
        "image_topics",
        StringArray,
        "[]",
        false,
        "one per camera of the checkpoint",
        "camera topics (sensor_msgs/Image), in the checkpoint's camera order",
    ),
    param(
        "proprio_topic",
        Str,
        "joint_states",
        false,
        "a topic",
        "the low-dim observation topic (relative names resolve under the node's namespace)",
    ),
    param(
        "proprio_type",
        Str,
        "joint_state",
        false,
        "joint_state, float32_multi_array",
        "its message type",
    ),
    param(
        "proprio_joint_names",
        StringArray,
        "[] (positions in order)",
        false,
        "one per low-dim value",
        "JointState names making up the low-dim observation",
    ),
    param(
        "action_topic",
        Str,
        "~/action_chunk",
        false,
        "a topic",
        "where chunks go (trajectory_msgs/JointTrajectory)",
    ),
    param(
        "action_frame_id",
        Str,
        "\"\"",
        false,
        "",
        "frame_id of the chunk header",
    ),
    param(
        "action_joint_names",
        StringArray,
        "required",
        false,
        "one per action dimension",
        "joint names of the chunk",
    ),
    param(
        "action_min",
        DoubleArray,
        "[] (none)",
        true,
        "one value, or one per action dimension",
        "lower bound of each published action value",
    ),
    param(
        "action_max",
        DoubleArray,
        "[] (none)",
        true,
        "one value, or one per action dimension",
        "upper bound of each published action value",
    ),
    param(
        "max_action_delta",
        DoubleArray,
        "[] (none)",
        true,
        "> 0; one, or one per dimension",
        "largest change per control step (also from the previous chunk's last action)",
    ),
    param(
        "action_limit_mode",
        Str,
        "clamp",
        true,
        "clamp, reject",
        "clamp offending values, or drop the chunk (counted in /diagnostics)",
    ),
    param(
        "obs_max_age_s",
        Double,
        "0.5",
        false,
        "> 0",
        "no chunk from observations older than this (sim time under use_sim_time)",
    ),
    param(
        "stamp_tolerance_s",
        Double,
        "0.5 / control_rate_hz",
        false,
        "> 0",
        "camera and proprio stamps of one step differ by at most this",
    ),
    param(
        "image_qos_reliability",
        Str,
        "best_effort",
        false,
        "best_effort, reliable",
        "camera subscriptions (sensor data)",
    ),
    param(
        "image_qos_depth",
        Int,
        "2",
        false,
        ">= 1",
        "camera subscriptions: keep last",
    ),
    param(
        "proprio_qos_reliability",
        Str,
        "best_effort",
        false,
        "best_effort, reliable",
        "proprio subscription (sensor data)",
    ),
    param(
        "proprio_qos_depth",
        Int,
        "10",
        false,
        ">= 1",
        "proprio subscription: keep last",
    ),
    param(
        "action_qos_reliability",
        Str,
        "reliable",
        false,
        "best_effort, reliable",
        "chunk publisher",
    ),
    param(
        "action_qos_depth",
        Int,
        "10",
        false,
        ">= 1",
        "chunk publisher: keep last",
    ),
    param(
        "diagnostics_period_s",
        Double,
        "1.0",
        false,
        "> 0",
        "period of /diagnostics",
    ),
    param(
        "reset_service_mapping",
        Str,
        "both",
        false,
        "both, enhanced, cyclone",
        "request layouts the node's services answer: ~/reset, lifecycle, parameters (rmw_fastrtps = enhanced, rmw_cyclonedds = cyclone)",
    ),
    param(
        "weights",
        Str,
        "f32",
        false,
        "f32, bf16, f16, int8",
        "weight storage of the batch-1 fast path",
    ),
    param(
        "threads",
        Int,
        "the cores, up to 4",
        false,
        ">= 1",
        "threads of the fast path",
    ),
    param(
        "keep_reference_network",
        Bool,
        "false",
        false,
        "",
        "keep the candle copy of the network beside the fast one",
    ),
    param(
        "autostart",
        Bool,
        "true",
        false,
        "",
        "configure and activate at start (false: wait for lifecycle transitions)",
    ),
    param(
        "use_sim_time",
        Bool,
        "false",
        false,
        "",
        "read every time from /clock (rosgraph_msgs/Clock)",
    ),
    param(
        "sim_inference_time_s",
        Double,
        "-1 (measured)",
        false,
        ">= 0, or < 0: measured",
        "under use_sim_time: the inference time chained chunks are scheduled with (0: each chunk sees its first action's step; load-independent evaluations)",
    ),
];

/// The descriptor of `name`.
pub fn doc(name: &str) -> Option<&'static ParamDoc> {
    PARAMS.iter().find(|p| p.name == name)
}

/// The parameter table (Markdown), as in the README.
pub fn markdown_table() -> String {
    let mut out = String::from(
        "| parameter | type | default | dynamic | range | meaning |\n|---|---|---|---|---|---|\n",
    );
    for p in PARAMS {
        out += &format!(
            "| `{}` | {} | {} | {} | {} | {} |\n",
            p.name,
            p.kind.name(),
            p.default,
            if p.dynamic { "yes" } else { "read-only" },
            p.range,
            p.doc
        );
    }
    out
}

/// The parameter list of `mtdp_node --help`.
pub fn help_text() -> String {
    let w = PARAMS.iter().map(|p| p.name.len()).max().unwrap_or(0);
    PARAMS
        .iter()
        .map(|p| {
            format!(
                "  {:w$}  {:8}  {}{} (default {}; {})\n",
                p.name,
                p.kind.name(),
                if p.dynamic { "[dynamic] " } else { "" },
                p.doc,
                p.default,
                p.range
            )
        })
        .collect()
}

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
    /// A list of numbers (a single number is a list of one).
    fn floats(&self, name: &str) -> Result<Option<Vec<f64>>, ParamError> {
        let num = |v: &RawValue| match v {
            RawValue::Double(d) => Some(*d),
            RawValue::Int(i) => Some(*i as f64),
            _ => None,
        };
        match self.0.get(name) {
            None => Ok(None),
            Some(RawValue::Array(items)) => items
                .iter()
                .map(|i| {
                    num(i).ok_or_else(|| {
                        perr(
                            name,
                            format!("expected an array of numbers, got element {i:?}"),
                        )
                    })
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Some),
            Some(v) => num(v)
                .map(|x| Some(vec![x]))
                .ok_or_else(|| perr(name, format!("expected an array of numbers, got {v:?}"))),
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
        let autostart = r.boolean("autostart")?.unwrap_or(true);
        let sim_inference_time_s = match r.float("sim_inference_time_s")? {
            Some(v) if !v.is_finite() => {
                return Err(perr(
                    "sim_inference_time_s",
                    format!("must be a number (< 0: measured), got {v}"),
                ))
            }
            Some(v) if v >= 0.0 => Some(v),
            _ => None,
        };
        let limits = ActionLimits {
            min: r.floats("action_min")?.unwrap_or_default(),
            max: r.floats("action_max")?.unwrap_or_default(),
            max_delta: r.floats("max_action_delta")?.unwrap_or_default(),
            mode: r
                .string("action_limit_mode")?
                .map(|s| s.parse::<LimitMode>())
                .transpose()
                .map_err(|e| perr("action_limit_mode", e))?
                .unwrap_or(LimitMode::Clamp),
        };
        limits
            .check(action_joint_names.len())
            .map_err(|(n, m)| perr(n, m))?;
        Ok(Self {
            weights,
            threads,
            keep_reference_network,
            use_sim_time,
            autostart,
            sim_inference_time_s,
            limits,
            reset_service_mapping,
            checkpoint,
            sampler,
            num_inference_steps,
            timestep_spacing,
            seed: r.uint("seed")?.unwrap_or(0),
            control_rate_hz,
            n_action_steps,
            image_topics,
            proprio_topic: topic("proprio_topic", "joint_states")?,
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
        let bounds = Bounds::of(cfg);
        let ta = *self.n_action_steps.get_or_insert(cfg.n_action_steps);
        bounds
            .check_action_steps(ta)
            .map_err(|m| perr("n_action_steps", m))?;
        let mut spec = cfg.sampler.clone();
        spec.kind = *self.sampler.get_or_insert(spec.kind);
        spec.num_inference_steps = *self
            .num_inference_steps
            .get_or_insert(spec.num_inference_steps);
        spec.timestep_spacing = *self.timestep_spacing.get_or_insert(spec.timestep_spacing);
        bounds
            .check_inference_steps(spec.num_inference_steps)
            .map_err(|m| perr("num_inference_steps", m))?;
        Ok(spec)
    }

    /// The dynamic parameters' values (after [`Self::resolve`], whose sampler is `sampler`).
    pub fn live(&self, sampler: SamplerSpec) -> Live {
        Live {
            sampler,
            n_action_steps: self.n_action_steps.unwrap_or(1),
            control_rate_hz: self.control_rate_hz,
            limits: self.limits.clone(),
        }
    }

    /// The values declared on the node (after [`Self::resolve`]).
    pub fn declared(&self) -> Vec<(&'static str, ParameterValue)> {
        use ParameterValue as P;
        let kind = |k: Option<SamplerKind>| k.map_or("", SamplerKind::name);
        let spacing = |s: Option<TimestepSpacing>| s.map_or("", TimestepSpacing::name);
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
            ("autostart", P::Boolean(self.autostart)),
            (
                "sim_inference_time_s",
                P::Double(self.sim_inference_time_s.unwrap_or(-1.0)),
            ),
            ("action_min", P::DoubleArray(self.limits.min.clone())),
            ("action_max", P::DoubleArray(self.limits.max.clone())),
            (
                "max_action_delta",
                P::DoubleArray(self.limits.max_delta.clone()),
            ),
            (
                "action_limit_mode",
                P::String(self.limits.mode.name().into()),
            ),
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

/// What the checkpoint allows the dynamic parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bounds {
    /// horizon - action_start.
    pub max_action_steps: usize,
    pub num_train_timesteps: usize,
    pub action_dim: usize,
}

impl Bounds {
    pub fn of(cfg: &PolicyConfig) -> Self {
        Self {
            max_action_steps: cfg.horizon.saturating_sub(cfg.action_start()),
            num_train_timesteps: cfg.schedule.num_train_timesteps,
            action_dim: cfg.action_dim,
        }
    }

    fn check_action_steps(&self, ta: usize) -> Result<(), String> {
        if ta == 0 {
            return Err("must be at least 1".into());
        }
        if ta > self.max_action_steps {
            return Err(format!(
                "{ta} exceeds horizon - action_start = {} of the checkpoint",
                self.max_action_steps
            ));
        }
        Ok(())
    }

    fn check_inference_steps(&self, n: usize) -> Result<(), String> {
        if n == 0 || n > self.num_train_timesteps {
            return Err(format!(
                "{n}: expected 1 ..= {} (the checkpoint's num_train_timesteps)",
                self.num_train_timesteps
            ));
        }
        Ok(())
    }
}

/// The dynamic parameters: read by the inference thread at every chunk, changed by
/// [`Live::set`] (the node's parameter services).
#[derive(Clone, Debug, PartialEq)]
pub struct Live {
    pub sampler: SamplerSpec,
    pub n_action_steps: usize,
    pub control_rate_hz: f64,
    pub limits: ActionLimits,
}

impl Live {
    /// The control period in nanoseconds.
    pub fn period_ns(&self) -> i64 {
        (1e9 / self.control_rate_hz) as i64
    }

    /// Sets dynamic parameter `name` to `value` after checking it; a read-only or unknown
    /// parameter, a value of the wrong type or out of range leaves everything as it was and
    /// the error says why.
    pub fn set(&mut self, name: &str, value: &ParameterValue, b: &Bounds) -> Result<(), String> {
        use ParameterValue as P;
        let Some(d) = doc(name) else {
            return Err(format!("`{name}` is not a parameter of this node"));
        };
        if !d.dynamic {
            return Err(format!(
                "`{name}` is read-only: it is set when the node starts (restart it with -p {name}:=...)"
            ));
        }
        let kind_err = || format!("`{name}` takes a {}, got {value:?}", d.kind.name());
        let mut next = self.clone();
        match (name, value) {
            ("sampler", P::String(s)) => {
                next.sampler.kind = s.parse().map_err(|e| format!("{e}"))?
            }
            ("timestep_spacing", P::String(s)) => {
                next.sampler.timestep_spacing = s.parse().map_err(|e| format!("{e}"))?
            }
            ("num_inference_steps", P::Integer(n)) => {
                let n = usize::try_from(*n).map_err(|_| format!("{n}: must be at least 1"))?;
                b.check_inference_steps(n)?;
                next.sampler.num_inference_steps = n;
            }
            ("n_action_steps", P::Integer(n)) => {
                let n = usize::try_from(*n).map_err(|_| format!("{n}: must be at least 1"))?;
                b.check_action_steps(n)?;
                next.n_action_steps = n;
            }
            ("control_rate_hz", P::Double(hz)) => {
                if !(hz.is_finite() && *hz > 0.0) {
                    return Err(format!("{hz}: must be a positive number"));
                }
                next.control_rate_hz = *hz;
            }
            ("action_min", P::DoubleArray(v)) => next.limits.min = v.clone(),
            ("action_max", P::DoubleArray(v)) => next.limits.max = v.clone(),
            ("max_action_delta", P::DoubleArray(v)) => next.limits.max_delta = v.clone(),
            ("action_limit_mode", P::String(s)) => next.limits.mode = s.parse()?,
            _ => return Err(kind_err()),
        }
        next.limits
            .check(b.action_dim)
            .map_err(|(n, m)| format!("{n} {m}"))?;
        *self = next;
        Ok(())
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
    fn every_parameter_has_one_descriptor_and_is_declared_with_its_type() {
        let mut seen = std::collections::BTreeSet::new();
        assert!(PARAMS.iter().all(|p| seen.insert(p.name)), "a name twice");
        let base = raw(&[
            ("checkpoint", RawValue::String("c.safetensors".into())),
            ("action_joint_names", names(&["x", "y"])),
        ]);
        let declared = NodeParams::from_raw(&base).unwrap().declared();
        let got: std::collections::BTreeSet<&str> = declared.iter().map(|d| d.0).collect();
        assert_eq!(got, seen, "declared parameters differ from the descriptors");
        for (name, v) in &declared {
            let kind = doc(name).unwrap().kind;
            let ok = matches!(
                (kind, v),
                (Kind::Bool, ParameterValue::Boolean(_))
                    | (Kind::Int, ParameterValue::Integer(_))
                    | (Kind::Double, ParameterValue::Double(_))
                    | (Kind::String, ParameterValue::String(_))
                    | (Kind::StringArray, ParameterValue::StringArray(_))
                    | (Kind::DoubleArray, ParameterValue::DoubleArray(_))
            );
            assert!(ok, "`{name}` is declared as {v:?}, described as {kind:?}");
        }
        // a value of another type is refused, naming the parameter
        for p in PARAMS {
            let wrong = match p.kind {
                Kind::String => RawValue::Bool(true),
                _ => RawValue::String("x".into()),
            };
            let mut m = base.clone();
            m.insert(p.name.into(), wrong);
            match NodeParams::from_raw(&m) {
                Err(e) => assert_eq!(e.name, p.name),
                Ok(_) => panic!("`{}` accepted a value of another type", p.name),
            }
        }
    }

    #[test]
    fn the_readme_table_is_the_descriptors() {
        let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
            .expect("README.md");
        let (begin, end) = ("<!-- params:begin -->\n", "<!-- params:end -->");
        let a = readme
            .find(begin)
            .expect("README has the params:begin marker")
            + begin.len();
        let b = readme.find(end).expect("README has the params:end marker");
        assert_eq!(
            &readme[a..b],
            markdown_table(),
            "README's parameter table is out of date: paste `mtdp_node --params-table`"
        );
    }

    #[test]
    fn live_changes_are_checked_and_read_only_ones_refused() {
        use ParameterValue as P;
        let b = Bounds {
            max_action_steps: 8,
            num_train_timesteps: 100,
            action_dim: 2,
        };
        let mut l = Live {
            sampler: SamplerSpec::default(),
            n_action_steps: 8,
            control_rate_hz: 10.0,
            limits: ActionLimits::default(),
        };
        l.set("sampler", &P::String("ddim".into()), &b).unwrap();
        l.set("num_inference_steps", &P::Integer(10), &b).unwrap();
        l.set("n_action_steps", &P::Integer(4), &b).unwrap();
        l.set("control_rate_hz", &P::Double(20.0), &b).unwrap();
        l.set("action_max", &P::DoubleArray(vec![1.0, 2.0]), &b)
            .unwrap();
        l.set("action_limit_mode", &P::String("reject".into()), &b)
            .unwrap();
        assert_eq!(l.sampler.kind, SamplerKind::Ddim);
        assert_eq!((l.n_action_steps, l.period_ns()), (4, 50_000_000));
        let before = l.clone();
        for (name, v, why) in [
            ("n_action_steps", P::Integer(9), "exceeds"),
            ("n_action_steps", P::Integer(0), "at least 1"),
            (
                "num_inference_steps",
                P::Integer(101),
                "num_train_timesteps",
            ),
            ("control_rate_hz", P::Double(-1.0), "positive"),
            ("sampler", P::String("euler".into()), "euler"),
            (
                "action_min",
                P::DoubleArray(vec![5.0]),
                "exceeds action_max",
            ),
            (
                "max_action_delta",
                P::DoubleArray(vec![1.0, 1.0, 1.0]),
                "one per",
            ),
            ("n_action_steps", P::Double(4.0), "takes a int"),
            (
                "checkpoint",
                P::String("other.safetensors".into()),
                "read-only",
            ),
            ("nope", P::Integer(1), "not a parameter"),
        ] {
            let e = l.set(name, &v, &b).unwrap_err();
            assert!(e.contains(why), "{name} = {v:?}: {e}");
            assert_eq!(l, before, "{name}: a refused value changed something");
        }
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
        assert_eq!(p.proprio_topic, "joint_states");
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
