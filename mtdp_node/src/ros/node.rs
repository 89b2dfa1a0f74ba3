//! The DDS side of the node: participant, ROS node with its declared parameters, the
//! subscriptions (convert, check, push into the history; never block), the chunk publisher,
//! the `~/reset` service, `/diagnostics` and logging to stderr and `/rosout`.
//!
//! The math lives elsewhere: conversions in `msg_bridge`, the history in
//! [`super::obs_buffer`], the schedule and inference in [`super::worker`].

use std::collections::HashMap;
use std::net::Ipv4Addr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context as _};
use futures::executor::block_on;
use parking_lot::Mutex;
use ros2_client::log::LogLevel;
use ros2_client::qos::{History, WhenFull};
use ros2_client::{
    Context, MessageTypeName, Name, Node, NodeLoggingHandle, NodeName, NodeOptions, QosProfile,
    RosoutRaw, ServiceTypeName,
};
use rustdds::DomainParticipantBuilder;
use serde::de::DeserializeOwned;

use msg_bridge::convert::{
    chunk_to_trajectory, image_to_chw, lowdim_from_joint_state, lowdim_from_multiarray,
};
use msg_bridge::msg::builtin_interfaces::Time;
use msg_bridge::msg::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use msg_bridge::msg::lifecycle_msgs::{
    ChangeStateRequest, ChangeStateResponse, EmptyRequest, GetAvailableStatesResponse,
    GetAvailableTransitionsResponse, GetStateResponse, Transition, TransitionEvent,
};
use msg_bridge::msg::rosgraph_msgs::Clock;
use msg_bridge::msg::sensor_msgs::{Image, JointState};
use msg_bridge::msg::std_msgs::{Float32MultiArray, Header};
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use msg_bridge::msg::RosType;

use super::args::{resolve_name, RosArgs};
use super::clock::{system_now_ns, NodeClock};
use super::lifecycle::{self, Primary, Step};
use super::obs_buffer::{ObsBuffer, Sample};
use super::params::{Bounds, Live, NodeParams, ProprioType, Reliability, TopicQos};
use super::worker::{self, quantile, ChunkPredictor, Shared, WindowLayout};

/// What the node needs to know about the checkpoint's observation and action.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsLayout {
    /// (name, height, width) per camera, in the checkpoint's order.
    pub cameras: Vec<(String, usize, usize)>,
    pub low_dim: usize,
    pub n_obs_steps: usize,
    pub action_dim: usize,
    /// What the checkpoint allows the dynamic parameters.
    pub bounds: Bounds,
}

impl ObsLayout {
    pub fn from_config(cfg: &crate::config::PolicyConfig) -> Self {
        Self {
            cameras: cfg
                .obs
                .cameras
                .iter()
                .map(|c| (c.name.clone(), c.height, c.width))
                .collect(),
            low_dim: cfg.obs.low_dim_total(),
            n_obs_steps: cfg.n_obs_steps,
            action_dim: cfg.action_dim,
            bounds: Bounds::of(cfg),
        }
    }
}

/// The node's answer to `set_parameters` (`ros2 param set`): a dynamic parameter goes to the
/// [`Live`] values the next chunk reads, checked against the checkpoint; a read-only one is
/// refused unless unchanged. Both the check and the change run through [`Live::set`].
struct ParamGate {
    shared: Arc<Shared>,
    bounds: Bounds,
    /// The node's current values (the declared ones, then every accepted change).
    current: Mutex<HashMap<String, ros2_client::ParameterValue>>,
}

impl ParamGate {
    fn unchanged(&self, name: &str, value: &ros2_client::ParameterValue) -> bool {
        self.current.lock().get(name) == Some(value)
    }

    fn validate(&self, name: &str, value: &ros2_client::ParameterValue) -> Result<(), String> {
        if self.unchanged(name, value) {
            return Ok(());
        }
        let mut trial = self.shared.live.lock().clone();
        trial.set(name, value, &self.bounds)
    }

    fn apply(&self, name: &str, value: &ros2_client::ParameterValue) -> Result<(), String> {
        if self.unchanged(name, value) {
            return Ok(());
        }
        self.shared.live.lock().set(name, value, &self.bounds)?;
        self.current.lock().insert(name.to_string(), value.clone());
        tracing::info!("parameter `{name}` set to {value:?}: in effect from the next chunk");
        Ok(())
    }
}

/// A ROS context on `domain`, loopback only if asked.
pub fn make_context(domain: u16, localhost_only: bool) -> anyhow::Result<Context> {
    let mut b = DomainParticipantBuilder::new(domain);
    if localhost_only {
        b = b.with_only_networks([Ipv4Addr::LOCALHOST]);
    }
    let dp = b.build().context("cannot create the DDS participant")?;
    Context::from_domain_participant(dp).context("cannot create the ROS context")
}

fn qos(q: TopicQos) -> QosProfile {
    let p = QosProfile::subscription_default().history(History::KeepLast { depth: q.depth });
    match q.reliability {
        Reliability::BestEffort => p.reliability_best_effort(),
        Reliability::Reliable => p.reliability_reliable(WhenFull::DEFAULT),
    }
}

fn type_name<T: RosType>() -> MessageTypeName {
    MessageTypeName::new(T::PACKAGE, T::NAME)
}

/// Logs to stderr (tracing) and `/rosout`, at most once per second per key (suppressed
/// repeats are counted and reported with the next message).
#[derive(Clone)]
pub struct RateLimitedLog {
    handle: Arc<NodeLoggingHandle>,
    name: String,
    last: Arc<Mutex<HashMap<String, (Instant, u64)>>>,
}

impl RateLimitedLog {
    pub fn log(&self, level: LogLevel, key: &str, msg: &str) {
        {
            let mut last = self.last.lock();
            let now = Instant::now();
            match last.get_mut(key) {
                Some((t, n)) if now.duration_since(*t) < Duration::from_secs(1) => {
                    *n += 1;
                    return;
                }
                Some((t, n)) => {
                    let msg = if *n > 0 {
                        format!("{msg} ({n} similar messages suppressed)")
                    } else {
                        msg.to_string()
                    };
                    *t = now;
                    *n = 0;
                    return self.emit(level, &msg);
                }
                None => {
                    last.insert(key.to_string(), (now, 0));
                }
            }
        }
        self.emit(level, msg)
    }

    /// Logs an event of the node's own (its start, a lifecycle transition) every time: these
    /// are not the floods from outside that the rate limit is for.
    pub fn event(&self, level: LogLevel, msg: &str) {
        self.emit(level, msg)
    }

    fn emit(&self, level: LogLevel, msg: &str) {
        // rosout_raw publishes on /rosout and also logs through tracing (stderr)
        let stamp = ros2_client::builtin_interfaces::Time::now();
        self.handle
            .rosout_raw(stamp, level, &self.name, msg, file!(), "mtdp_node", line!());
    }
}

/// Per-source rejection counters and the last reason (with its wall time).
#[derive(Default)]
struct Rejects {
    counts: Vec<AtomicU64>,
    last: Mutex<Vec<Option<(i64, String)>>>,
}

impl Rejects {
    fn new(n: usize) -> Self {
        Self {
            counts: (0..n).map(|_| AtomicU64::new(0)).collect(),
            last: Mutex::new(vec![None; n]),
        }
    }
    fn add(&self, i: usize, why: String) {
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.last.lock()[i] = Some((system_now_ns(), why));
    }
}

fn stamp_ns(h: &Header) -> i64 {
    Time::as_nanos(&h.stamp)
}

/// A running node; dropping it does not stop it, call [`RunningNode::shutdown`].
pub struct RunningNode {
    pub shared: Arc<Shared>,
    pub clock: Arc<NodeClock>,
    pub fqn: String,
    managed: Arc<Managed>,
    node: Arc<Mutex<Node>>,
}

impl RunningNode {
    pub fn shutdown(&self) {
        self.shared.shutdown.store(true, Ordering::Relaxed);
        self.node.lock().stop_spinner();
    }

    /// The lifecycle state.
    pub fn state(&self) -> Primary {
        *self.managed.state.lock()
    }
}

/// Loads the policy (the lifecycle's configure); called again after each cleanup.
pub type Loader = Box<dyn FnMut() -> anyhow::Result<Box<dyn ChunkPredictor>> + Send>;

/// The lifecycle of the node: the state, the work of each transition, the event publisher.
struct Managed {
    state: Mutex<Primary>,
    shared: Arc<Shared>,
    clock: Arc<NodeClock>,
    loader: Mutex<Loader>,
    events: ros2_client::Publisher<TransitionEvent>,
    log: RateLimitedLog,
}

impl Managed {
    /// `autostart`: configure, then activate.
    fn autostart(&self) -> anyhow::Result<()> {
        for id in [
            Transition::TRANSITION_CONFIGURE,
            Transition::TRANSITION_ACTIVATE,
        ] {
            let t = Transition {
                id,
                label: String::new(),
            };
            self.change(&t).map_err(|e| anyhow!("autostart: {e}"))?;
        }
        Ok(())
    }

    /// Runs transition `req` (by id, or by label when the id is 0); returns the new state.
    fn change(&self, req: &Transition) -> Result<Primary, String> {
        let mut state = self.state.lock();
        let from = *state;
        let (transition, step, goal) = lifecycle::resolve(from, req)?;
        let sh = &self.shared;
        let stop = || {
            sh.active.store(false, Ordering::Relaxed);
            sh.buffer.lock().reset();
            sh.wake.notify_all();
        };
        let result = match step {
            Step::Configure => match (self.loader.lock())() {
                Ok(p) => {
                    *sh.predictor.lock() = Some(p);
                    Ok(())
                }
                Err(e) => Err(format!("configure failed: {e:#}")),
            },
            Step::Activate => {
                sh.buffer.lock().reset();
                sh.active.store(true, Ordering::Relaxed);
                sh.wake.notify_all();
                Ok(())
            }
            Step::Deactivate => {
                stop();
                Ok(())
            }
            Step::Cleanup | Step::Shutdown => {
                stop();
                *sh.predictor.lock() = None; // frees the model
                Ok(())
            }
        };
        // a failed transition returns to where it started (rclcpp: on_* returned FAILURE)
        let end = if result.is_ok() { goal } else { from };
        *state = end;
        let event = TransitionEvent {
            timestamp: self.clock.now_ns().unwrap_or_else(system_now_ns).max(0) as u64,
            transition,
            start_state: from.msg(),
            goal_state: end.msg(),
        };
        if let Err(e) = self.events.publish(event) {
            tracing::warn!("transition_event: {e:?}");
        }
        match &result {
            Ok(()) => self.log.event(
                LogLevel::Info,
                &format!("lifecycle: {} -> {}", from.msg().label, end.msg().label),
            ),
            Err(e) => self.log.event(LogLevel::Error, e),
        }
        result.map(|()| end)
    }
}

/// Serves service `name` (`pkg/ty`) in each request layout of `mappings`, one thread per
/// layout; `handle` answers every request. With several layouts on one topic each server also
/// receives the others' requests; what it cannot decode it leaves (logged at debug level).
pub(crate) fn serve<Req, Resp, F>(
    node: &mut Node,
    name: &str,
    (pkg, ty): (&str, &str),
    mappings: &[ros2_client::ServiceMapping],
    handle: F,
) -> anyhow::Result<()>
where
    Req: ros2_client::Message + Clone + Send + 'static,
    Resp: ros2_client::Message + Send + 'static,
    F: Fn(Req) -> Resp + Send + Sync + 'static,
{
    let n = Name::parse(name).map_err(|e| anyhow!("service `{name}`: {e:?}"))?;
    let q = QosProfile::publisher_default().history(History::KeepLast { depth: 10 });
    let handle = Arc::new(handle);
    for &mapping in mappings {
        let server = node
            .create_server::<Req, Resp>(
                mapping,
                &n,
                &ServiceTypeName::new(pkg, ty),
                q.clone(),
                q.clone(),
            )
            .with_context(|| format!("service `{name}`"))?;
        let (h, label) = (handle.clone(), name.to_string());
        std::thread::Builder::new()
            .name(format!("srv {name}"))
            .spawn(move || loop {
                match block_on(server.async_receive_request()) {
                    Ok((id, req)) => {
                        if let Err(e) = server.send_response(id, h(req)) {
                            tracing::warn!("{label} response: {e:?}");
                        }
                    }
                    Err(e) => {
                        tracing::debug!("{label} request ({mapping:?} layout): {e:?}");
                        std::thread::sleep(Duration::from_millis(1));
                    }
                }
            })?;
    }
    Ok(())
}

/// Subscribes to `topic` on a thread of its own: every message goes to `on_msg`, every sample
/// that does not decode as `T` (garbage bytes, another layout under the same type name) to
/// `on_bad` with the reason.
fn spawn_subscription<T, F>(
    node: &mut Node,
    topic: &str,
    q: TopicQos,
    mut on_msg: F,
    mut on_bad: impl FnMut(String) + Send + 'static,
) -> anyhow::Result<()>
where
    T: RosType + DeserializeOwned + 'static + Send,
    F: FnMut(T) + Send + 'static,
{
    let name = Name::parse(topic).map_err(|e| anyhow!("topic `{topic}`: {e:?}"))?;
    let t = node
        .create_topic(&name, type_name::<T>(), &qos(q))
        .with_context(|| format!("topic `{topic}`"))?;
    let sub = node
        .create_subscription::<T>(&t, Some(qos(q)))
        .with_context(|| format!("subscription `{topic}`"))?;
    std::thread::Builder::new()
        .name(format!("sub {topic}"))
        .spawn(move || loop {
            match block_on(sub.async_take()) {
                Ok((m, _info)) => on_msg(m),
                // one bad sample: the next one may be good, take it at once
                Err(ros2_client::ReadError::Deserialization { reason }) => {
                    on_bad(format!("undecodable {}: {reason}", T::NAME))
                }
                Err(e) => {
                    on_bad(format!("{e}"));
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        })?;
    Ok(())
}

/// Takes converted samples of the observation sources into the history, or counts and logs
/// why not; both the cameras and the proprio source go through it.
#[derive(Clone)]
struct Intake {
    shared: Arc<Shared>,
    clock: Arc<NodeClock>,
    rejects: Arc<Rejects>,
    log: RateLimitedLog,
}

impl Intake {
    /// Source `i`'s sample from `convert` (header stamp, values) into the history; `label`
    /// names the source in the log, which is rate-limited per `topic`. Nothing is taken (or converted) while the node is not
    /// active.
    fn take(
        &self,
        i: usize,
        topic: &str,
        label: &str,
        convert: impl FnOnce() -> Result<(i64, Vec<f32>), String>,
    ) {
        let sh = &self.shared;
        if !sh.active.load(Ordering::Relaxed) {
            return; // not active (lifecycle): observations are not taken
        }
        let res = convert().and_then(|(stamp, v)| {
            // under sim time before the first /clock: received "at" its own stamp
            let recv = self.clock.now_ns().unwrap_or(stamp);
            let sample = Sample {
                stamp_ns: stamp,
                recv_ns: recv,
                data: Arc::new(v),
            };
            sh.buffer.lock().push(i, sample).map_err(|e| e.to_string())
        });
        match res {
            Ok(()) => {
                sh.wake.notify_all();
            }
            Err(e) => {
                self.log
                    .log(LogLevel::Error, topic, &format!("rejected {label}: {e}"));
                self.rejects.add(i, e);
            }
        }
    }
}

/// The `on_bad` of a subscription to observation source `i`: counted with the source's
/// rejections (so `/diagnostics` reports them) and logged at most once per second.
fn count_bad(
    rj: &Arc<Rejects>,
    lg: &RateLimitedLog,
    i: usize,
    topic: &str,
) -> impl FnMut(String) + Send + 'static {
    let (rj, lg, topic) = (rj.clone(), lg.clone(), topic.to_string());
    move |why: String| {
        lg.log(
            LogLevel::Error,
            &topic,
            &format!("rejected a sample on {topic}: {why}"),
        );
        rj.add(i, why);
    }
}

/// Starts the node: DDS entities, subscription threads, the worker, diagnostics, the reset
/// service and the lifecycle services. Returns at once; with `params.autostart` the node is
/// configured (`loader` runs) and active, else unconfigured until `~/change_state`.
///
/// `live`: the dynamic parameters' starting values ([`NodeParams::live`]).
pub fn start(
    ctx: &Context,
    ros: &RosArgs,
    params: &NodeParams,
    live: Live,
    layout: &ObsLayout,
    loader: Loader,
) -> anyhow::Result<RunningNode> {
    let (name, ns) = ros.node_identity("mtdp_node");
    let n_cams = layout.cameras.len();
    let has_low = layout.low_dim > 0;
    let n_sources = n_cams + usize::from(has_low);
    let anchor = if has_low { n_cams } else { 0 };
    let shared = Shared::new(
        ObsBuffer::new(
            n_sources,
            anchor,
            layout.n_obs_steps,
            params.stamp_tolerance_s,
            params.obs_max_age_s,
        ),
        live,
    );
    let node_name =
        NodeName::new(&ns, &name).map_err(|e| anyhow!("node name `{ns}/{name}`: {e:?}"))?;
    let mut node = ctx
        .new_node(node_name, node_options(params, layout, &shared))
        .context("cannot create the node")?;
    let fqn = node.fully_qualified_name();
    let topic = |t: &str| ros.remap(&resolve_name(t, &ns, &name), &ns, &name);
    let log = RateLimitedLog {
        handle: Arc::new(node.logging_handle()),
        name: fqn.trim_start_matches('/').replace('/', "."),
        last: Arc::default(),
    };

    let rejects = Arc::new(Rejects::new(n_sources));
    let clock = Arc::new(if params.use_sim_time {
        NodeClock::simulated()
    } else {
        NodeClock::system()
    });
    if params.use_sim_time {
        subscribe_clock(&mut node, &topic("/clock"), &clock)?;
    }
    let intake = Intake {
        shared: shared.clone(),
        clock: clock.clone(),
        rejects: rejects.clone(),
        log: log.clone(),
    };
    let mut source_names = subscribe_cameras(&mut node, &topic, params, layout, &intake)?;
    if has_low {
        source_names.push(subscribe_proprio(
            &mut node, &topic, params, layout, anchor, &intake,
        )?);
    }

    let action_topic = topic(&params.action_topic);
    let action_pub = publisher::<JointTrajectory>(&mut node, &action_topic, params.action_qos)?;
    let diag_pub = publisher::<DiagnosticArray>(&mut node, &topic("/diagnostics"), RELIABLE_10)?;
    let maps = params.reset_service_mapping.mappings();
    serve_reset(&mut node, &topic("~/reset"), &maps, &shared, &log)?;

    spawn_worker(
        &shared,
        &clock,
        params,
        WindowLayout {
            n_cameras: n_cams,
            has_low_dim: has_low,
        },
        action_pub,
        log.clone(),
    )?;

    spawn_diagnostics(
        Diagnostics {
            shared: shared.clone(),
            clock: clock.clone(),
            rejects: rejects.clone(),
            sources: source_names,
            fqn: fqn.clone(),
            max_age: params.obs_max_age_s,
            period: Duration::from_secs_f64(params.diagnostics_period_s),
            prev_overruns: 0,
        },
        diag_pub,
    )?;

    let managed = Arc::new(Managed {
        state: Mutex::new(Primary::Unconfigured),
        shared: shared.clone(),
        clock: clock.clone(),
        loader: Mutex::new(loader),
        events: publisher(&mut node, &topic("~/transition_event"), RELIABLE_10)?,
        log: log.clone(),
    });
    serve_lifecycle(&mut node, &topic, &maps, &managed)?;

    // the parameter services in rmw_cyclonedds' layout too (ros2-client serves rmw_fastrtps')
    let cell: super::param_services::NodeCell = Arc::default();
    if maps.contains(&ros2_client::ServiceMapping::Cyclone) {
        super::param_services::serve(&mut node, &fqn, &cell)?;
    }
    spawn_spinner(&mut node)?;
    log.event(
        LogLevel::Info,
        &format!("{fqn} started: chunks on {action_topic}"),
    );
    if params.autostart {
        managed.autostart()?;
    }
    let node = Arc::new(Mutex::new(node));
    let _ = cell.set(node.clone());
    Ok(RunningNode {
        shared,
        clock,
        fqn,
        managed,
        node,
    })
}

/// Reliable, depth 10: `/diagnostics` and `~/transition_event`.
const RELIABLE_10: TopicQos = TopicQos {
    reliability: Reliability::Reliable,
    depth: 10,
};

/// The node's options: `/rosout`, the parameter services, and every parameter of `params`
/// declared with its starting value; a set request goes through a [`ParamGate`] (checked
/// against what the checkpoint allows, then applied to `shared`'s live values).
fn node_options(params: &NodeParams, layout: &ObsLayout, shared: &Arc<Shared>) -> NodeOptions {
    let declared = params.declared();
    let gate = Arc::new(ParamGate {
        shared: shared.clone(),
        bounds: layout.bounds,
        current: Mutex::new(
            declared
                .iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect(),
        ),
    });
    let (g1, g2) = (gate.clone(), gate);
    let mut opts = NodeOptions::new()
        .enable_rosout(true)
        .start_parameter_services(true)
        .parameter_validator(Box::new(move |n, v| g1.validate(n, v)))
        .parameter_set_action(Box::new(move |n, v| g2.apply(n, v)));
    for (k, v) in declared {
        opts = opts.declare_parameter(k, v);
    }
    opts
}

/// A publisher of `T` on `name` with `q`.
fn publisher<T: RosType + serde::Serialize>(
    node: &mut Node,
    name: &str,
    q: TopicQos,
) -> anyhow::Result<ros2_client::Publisher<T>> {
    let n = Name::parse(name).map_err(|e| anyhow!("topic `{name}`: {e:?}"))?;
    let t = node
        .create_topic(&n, type_name::<T>(), &qos(q))
        .with_context(|| format!("topic `{name}`"))?;
    node.create_publisher::<T>(&t, Some(qos(q)))
        .with_context(|| format!("publisher on `{name}`"))
}

/// Sim time: `/clock` sets `clock`.
fn subscribe_clock(node: &mut Node, name: &str, clock: &Arc<NodeClock>) -> anyhow::Result<()> {
    // rclcpp's ClockQoS: best effort (matches reliable and best-effort publishers), last 1
    let c = clock.clone();
    let q = TopicQos {
        reliability: Reliability::BestEffort,
        depth: 1,
    };
    spawn_subscription::<Clock, _>(
        node,
        name,
        q,
        move |m| c.set(Time::as_nanos(&m.clock)),
        |why| tracing::warn!("/clock: {why}"),
    )
}

/// `~/reset` (std_srvs/Trigger): clears the observation history, so the next chunk waits for a
/// full window of new observations (a new episode).
fn serve_reset(
    node: &mut Node,
    name: &str,
    maps: &[ros2_client::ServiceMapping],
    shared: &Arc<Shared>,
    log: &RateLimitedLog,
) -> anyhow::Result<()> {
    let (sh, lg) = (shared.clone(), log.clone());
    serve::<TriggerRequest, TriggerResponse, _>(
        node,
        name,
        ("std_srvs", "Trigger"),
        maps,
        move |_| {
            sh.buffer.lock().reset();
            sh.wake.notify_all();
            lg.log(
                LogLevel::Info,
                "reset",
                "reset: observation history cleared",
            );
            TriggerResponse {
                success: true,
                message: "observation history cleared".into(),
            }
        },
    )
}

/// The lifecycle services of a managed node: `~/change_state`, `~/get_state`,
/// `~/get_available_states`, `~/get_available_transitions`, `~/get_transition_graph`
/// (`~/transition_event` is `managed`'s publisher).
fn serve_lifecycle(
    node: &mut Node,
    topic: &dyn Fn(&str) -> String,
    maps: &[ros2_client::ServiceMapping],
    managed: &Arc<Managed>,
) -> anyhow::Result<()> {
    let m = managed.clone();
    serve::<ChangeStateRequest, ChangeStateResponse, _>(
        node,
        &topic("~/change_state"),
        ("lifecycle_msgs", "ChangeState"),
        maps,
        move |r| ChangeStateResponse {
            success: m.change(&r.transition).is_ok(),
        },
    )?;
    let m = managed.clone();
    serve::<EmptyRequest, GetStateResponse, _>(
        node,
        &topic("~/get_state"),
        ("lifecycle_msgs", "GetState"),
        maps,
        move |_| GetStateResponse {
            current_state: m.state.lock().msg(),
        },
    )?;
    serve::<EmptyRequest, GetAvailableStatesResponse, _>(
        node,
        &topic("~/get_available_states"),
        ("lifecycle_msgs", "GetAvailableStates"),
        maps,
        |_| GetAvailableStatesResponse {
            available_states: Primary::all_states(),
        },
    )?;
    let m = managed.clone();
    serve::<EmptyRequest, GetAvailableTransitionsResponse, _>(
        node,
        &topic("~/get_available_transitions"),
        ("lifecycle_msgs", "GetAvailableTransitions"),
        maps,
        move |_| GetAvailableTransitionsResponse {
            available_transitions: lifecycle::available(*m.state.lock()),
        },
    )?;
    serve::<EmptyRequest, GetAvailableTransitionsResponse, _>(
        node,
        &topic("~/get_transition_graph"),
        ("lifecycle_msgs", "GetAvailableTransitions"),
        maps,
        |_| GetAvailableTransitionsResponse {
            available_transitions: lifecycle::graph(),
        },
    )
}

/// The spinner thread (parameter services, discovery).
fn spawn_spinner(node: &mut Node) -> anyhow::Result<()> {
    let spinner = node.spinner().context("cannot start the spinner")?;
    std::thread::Builder::new()
        .name("spinner".into())
        .spawn(move || {
            if let Err(e) = block_on(spinner.spin()) {
                tracing::error!("spinner stopped: {e:?}");
            }
        })?;
    Ok(())
}

/// One subscription per camera (in the checkpoint's camera order); returns their topics.
fn subscribe_cameras(
    node: &mut Node,
    topic: &dyn Fn(&str) -> String,
    params: &NodeParams,
    layout: &ObsLayout,
    intake: &Intake,
) -> anyhow::Result<Vec<String>> {
    let mut names = Vec::new();
    for (i, ((cam, h, w), t)) in layout.cameras.iter().zip(&params.image_topics).enumerate() {
        let t = topic(t);
        names.push(t.clone());
        let intake = intake.clone();
        let ((h, w), label) = ((*h, *w), format!("image on {t} (camera `{cam}`)"));
        let tname = t.clone();
        let bad = count_bad(&intake.rejects, &intake.log, i, &t);
        spawn_subscription::<Image, _>(
            node,
            &t,
            params.image_qos,
            move |m| {
                intake.take(i, &tname, &label, || {
                    let img = image_to_chw(&m, h, w).map_err(|e| e.to_string())?;
                    Ok((stamp_ns(&m.header), img.data))
                })
            },
            bad,
        )?;
    }
    Ok(names)
}

/// The proprio subscription (source `anchor`), of `params.proprio_type`; returns its topic.
fn subscribe_proprio(
    node: &mut Node,
    topic: &dyn Fn(&str) -> String,
    params: &NodeParams,
    layout: &ObsLayout,
    anchor: usize,
    intake: &Intake,
) -> anyhow::Result<String> {
    let t = topic(&params.proprio_topic);
    let (dim, names) = (layout.low_dim, params.proprio_joint_names.clone());
    let bad = count_bad(&intake.rejects, &intake.log, anchor, &t);
    let clock = intake.clock.clone();
    let (intake, label, tname) = (intake.clone(), format!("proprio on {t}"), t.clone());
    let push =
        move |res: Result<(i64, Vec<f32>), String>| intake.take(anchor, &tname, &label, || res);
    match params.proprio_type {
        ProprioType::JointState => spawn_subscription::<JointState, _>(
            node,
            &t,
            params.proprio_qos,
            move |m| {
                push(
                    lowdim_from_joint_state(&m, &names, dim)
                        .map(|v| (stamp_ns(&m.header), v))
                        .map_err(|e| e.to_string()),
                )
            },
            bad,
        )?,
        ProprioType::Float32MultiArray => {
            // no header: the receive time is the stamp
            spawn_subscription::<Float32MultiArray, _>(
                node,
                &t,
                params.proprio_qos,
                move |m| {
                    push(
                        lowdim_from_multiarray(&m, dim)
                            .map_err(|e| e.to_string())
                            .and_then(|v| match clock.now_ns() {
                                Some(t) => Ok((t, v)),
                                None => Err("no /clock message yet (use_sim_time is true; \
                                             a Float32MultiArray has no stamp of its own)"
                                    .to_string()),
                            }),
                    )
                },
                bad,
            )?
        }
    }
    Ok(t)
}

/// The inference thread ([`worker::run`]), publishing its chunks on `action_pub`.
fn spawn_worker(
    shared: &Arc<Shared>,
    clock: &Arc<NodeClock>,
    params: &NodeParams,
    layout: WindowLayout,
    action_pub: ros2_client::Publisher<JointTrajectory>,
    log: RateLimitedLog,
) -> anyhow::Result<()> {
    let names = params.action_joint_names.clone();
    let frame = params.action_frame_id.clone();
    let (sh, ck, seed) = (shared.clone(), clock.clone(), params.seed);
    let schedule = worker::Schedule {
        sim_inference_s: params.sim_inference_time_s,
    };
    let publish = Box::new(move |c: &worker::Chunk| -> anyhow::Result<()> {
        let traj = chunk_to_trajectory(
            &c.actions,
            c.ta,
            &names,
            1e9 / c.period_ns as f64,
            Time::from_nanos(c.stamp_ns),
            &frame,
        )?;
        action_pub.publish(traj).map_err(|e| anyhow!("{e:?}"))
    });
    let on_error = Box::new(move |m: &str| log.log(LogLevel::Error, "worker", m));
    std::thread::Builder::new()
        .name("inference".into())
        .spawn(move || worker::run(sh, ck, layout, schedule, seed, publish, on_error))?;
    Ok(())
}

/// The thread that publishes `d`'s report every `d.period` until shutdown.
fn spawn_diagnostics(
    mut d: Diagnostics,
    diag_pub: ros2_client::Publisher<DiagnosticArray>,
) -> anyhow::Result<()> {
    std::thread::Builder::new()
        .name("diagnostics".into())
        .spawn(move || {
            while !d.shared.shutdown.load(Ordering::Relaxed) {
                std::thread::sleep(d.period);
                if let Err(e) = diag_pub.publish(d.report()) {
                    tracing::warn!("diagnostics: {e:?}");
                }
            }
        })?;
    Ok(())
}

/// What `/diagnostics` reports on, and the overrun count of the last report.
struct Diagnostics {
    shared: Arc<Shared>,
    clock: Arc<NodeClock>,
    rejects: Arc<Rejects>,
    /// Topic of each observation source.
    sources: Vec<String>,
    fqn: String,
    max_age: f64,
    period: Duration,
    prev_overruns: u64,
}

impl Diagnostics {
    fn report(&mut self) -> DiagnosticArray {
        let (sh, rj, sources, fqn) = (&self.shared, &self.rejects, &self.sources, &self.fqn);
        let (clock, max_age, period) = (&self.clock, self.max_age, self.period);
        let prev_overruns = &mut self.prev_overruns;
        let wall = system_now_ns();
        let now = clock.now_ns();
        let st = sh.stats.lock().clone();
        let recv = sh.buffer.lock().last_receive_ns();
        let mut values = Vec::new();
        let mut kv = |k: &str, v: String| {
            values.push(KeyValue {
                key: k.into(),
                value: v,
            })
        };
        let ms = |v: Option<f64>| {
            v.map(|x| format!("{:.2}", x * 1e3))
                .unwrap_or_else(|| "nan".into())
        };
        kv(
            "inference_latency_p50_ms",
            ms(quantile(&st.inference_s, 0.5)),
        );
        kv(
            "inference_latency_p99_ms",
            ms(quantile(&st.inference_s, 0.99)),
        );
        kv(
            "obs_to_chunk_latency_p50_ms",
            ms(quantile(&st.obs_to_chunk_s, 0.5)),
        );
        kv(
            "obs_to_chunk_latency_p99_ms",
            ms(quantile(&st.obs_to_chunk_s, 0.99)),
        );
        kv("chunks_published", st.chunks.to_string());
        kv("overruns", st.overruns.to_string());
        kv("starved", st.starved.to_string());
        kv(
            "predict_errors",
            (st.predict_errors + st.bad_outputs).to_string(),
        );
        kv("limit_clamped_chunks", st.limit_clamped_chunks.to_string());
        kv("limit_clamped_values", st.limit_clamped_values.to_string());
        kv(
            "limit_rejected_chunks",
            st.limit_rejected_chunks.to_string(),
        );
        let mut level = DiagnosticStatus::OK;
        let mut message = "running".to_string();
        let mut rejected_total = 0;
        let mut recent_errors = Vec::new();
        // a silent topic is a warning (the node waits), a rejected message an error
        let mut silent = Vec::new();
        let last = rj.last.lock().clone();
        for (i, s) in sources.iter().enumerate() {
            let n = rj.counts[i].load(Ordering::Relaxed);
            rejected_total += n;
            kv(&format!("rejected[{s}]"), n.to_string());
            let age = now.zip(recv[i]).map(|(n, r)| (n - r) as f64 * 1e-9);
            kv(
                &format!("obs_age_s[{s}]"),
                age.map(|a| format!("{a:.3}"))
                    .unwrap_or_else(|| "never".into()),
            );
            if let Some((t, why)) = &last[i] {
                kv(&format!("last_rejection[{s}]"), why.clone());
                if (wall - t) as f64 * 1e-9 <= period.as_secs_f64() * 1.5 {
                    recent_errors.push(format!("{s}: {why}"));
                }
            }
            if age.is_some_and(|a| a > max_age) {
                level = level.max(DiagnosticStatus::WARN);
                silent.push(format!("{s}: no message for {:.2} s", age.unwrap_or(0.0)));
            }
        }
        kv("rejected_total", rejected_total.to_string());
        if clock.is_simulated() {
            kv(
                "sim_time_s",
                now.map_or_else(|| "none".into(), |t| format!("{:.3}", t as f64 * 1e-9)),
            );
            if now.is_none() {
                level = level.max(DiagnosticStatus::WARN);
                message = "use_sim_time is true and no /clock message has arrived".into();
            }
        }
        if let Some(nr) = &st.not_ready {
            kv("waiting", nr.to_string());
            level = level.max(DiagnosticStatus::WARN);
            message = nr.to_string();
        }
        if st.overruns > *prev_overruns {
            level = level.max(DiagnosticStatus::WARN);
            message = format!(
                "{} overrun(s) in the last period",
                st.overruns - *prev_overruns
            );
        }
        *prev_overruns = st.overruns;
        if !silent.is_empty() {
            level = level.max(DiagnosticStatus::WARN);
            message = silent.join("; ");
        }
        if !recent_errors.is_empty() {
            level = DiagnosticStatus::ERROR;
            message = recent_errors.join("; ");
        }
        if let Some(e) = &st.last_error {
            kv("last_error", e.clone());
        }
        DiagnosticArray {
            header: Header {
                stamp: Time::from_nanos(now.unwrap_or(wall)),
                frame_id: String::new(),
            },
            status: vec![DiagnosticStatus {
                level,
                name: format!("{}: policy", fqn.trim_start_matches('/')),
                message,
                hardware_id: String::new(),
                values,
            }],
        }
    }
}
