//! Shared helpers of the `ros_*` integration tests: a loopback DDS peer that publishes
//! observations, collects chunks and diagnostics, and calls services.

#![allow(dead_code)]

use std::sync::Arc;
use std::time::{Duration, Instant};

use parking_lot::Mutex;
use ros2_client::qos::{History, WhenFull};
use ros2_client::rcl_interfaces::{
    GetParametersRequest, GetParametersResponse, SetParametersRequest, SetParametersResponse,
};
use ros2_client::ParameterValue;
use ros2_client::{
    Context, Message, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile,
    ServiceMapping, ServiceTypeName,
};
use serde::{de::DeserializeOwned, Serialize};

use msg_bridge::msg::builtin_interfaces::Time;
use msg_bridge::msg::diagnostic_msgs::DiagnosticArray;
use msg_bridge::msg::sensor_msgs::{Image, JointState};
use msg_bridge::msg::std_msgs::Header;
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use msg_bridge::msg::RosType;
use mtdp::diffusion::{SamplerKind, SamplerSpec, TimestepSpacing};
use mtdp::ros::args::{parse_args, RawValue};
use mtdp::ros::node::{make_context, start, Loader, ObsLayout, RunningNode};
use mtdp::ros::params::Bounds;
use mtdp::ros::params::NodeParams;
use mtdp::ros::worker::{ChunkPredictor, ChunkRequest, ObsWindow};
use std::collections::BTreeMap;

/// A domain id for test number `idx` of this process (0..=232, away from 0).
pub fn domain_for(idx: u32) -> u16 {
    (1 + (std::process::id().wrapping_mul(7).wrapping_add(idx * 37)) % 230) as u16
}

pub fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as i64
}

pub fn best_effort(depth: usize) -> QosProfile {
    QosProfile::subscription_default().history(History::KeepLast { depth })
}

pub fn reliable(depth: usize) -> QosProfile {
    QosProfile::subscription_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .history(History::KeepLast { depth })
}

/// The test's own ROS node on the loopback domain.
pub struct Peer {
    pub node: Node,
    pub ctx: Context,
}

/// A received message with its arrival time.
pub type Log<T> = Arc<Mutex<Vec<(Instant, T)>>>;

impl Peer {
    pub fn new(domain: u16) -> Self {
        let ctx = mtdp::ros::node::make_context(domain, true).expect("peer context");
        let node = ctx
            .new_node(NodeName::new("/", "test_peer").unwrap(), NodeOptions::new())
            .expect("peer node");
        Self { node, ctx }
    }

    pub fn publisher<T: RosType + Serialize>(
        &mut self,
        topic: &str,
        q: QosProfile,
    ) -> Publisher<T> {
        let t = self
            .node
            .create_topic(
                &Name::parse(topic).unwrap(),
                MessageTypeName::new(T::PACKAGE, T::NAME),
                &q,
            )
            .unwrap();
        self.node.create_publisher::<T>(&t, Some(q)).unwrap()
    }

    /// Collects every message of `topic` in the background.
    pub fn collect<T: RosType + DeserializeOwned + Send + 'static>(
        &mut self,
        topic: &str,
        q: QosProfile,
    ) -> Log<T> {
        let t = self
            .node
            .create_topic(
                &Name::parse(topic).unwrap(),
                MessageTypeName::new(T::PACKAGE, T::NAME),
                &q,
            )
            .unwrap();
        let sub = self.node.create_subscription::<T>(&t, Some(q)).unwrap();
        let log: Log<T> = Arc::default();
        let l2 = log.clone();
        std::thread::spawn(move || loop {
            if let Ok((m, _)) = futures::executor::block_on(sub.async_take()) {
                l2.lock().push((Instant::now(), m));
            }
        });
        log
    }

    /// Calls a service, resending until a response arrives (requests sent before discovery
    /// completes are lost).
    pub fn call<Req, Resp>(
        &mut self,
        service: &str,
        pkg: &str,
        ty: &str,
        req: Req,
        timeout: Duration,
    ) -> Option<Resp>
    where
        Req: Message + Clone + 'static,
        Resp: Message + 'static,
    {
        self.call_in(ServiceMapping::Enhanced, service, (pkg, ty), req, timeout)
    }

    /// [`Self::call`] in the request layout `mapping` (Enhanced: rmw_fastrtps', Cyclone:
    /// rmw_cyclonedds').
    pub fn call_in<Req, Resp>(
        &mut self,
        mapping: ServiceMapping,
        service: &str,
        (pkg, ty): (&str, &str),
        req: Req,
        timeout: Duration,
    ) -> Option<Resp>
    where
        Req: Message + Clone + 'static,
        Resp: Message + 'static,
    {
        let q = QosProfile::publisher_default().history(History::KeepLast { depth: 10 });
        let client = self
            .node
            .create_client::<Req, Resp>(
                mapping,
                &Name::parse(service).unwrap(),
                &ServiceTypeName::new(pkg, ty),
                q.clone(),
                q,
            )
            .unwrap();
        // the answer to any of the requests sent (a slow answer to the first one is as good:
        // a service that is not idempotent answers a resent request differently)
        let end = Instant::now() + timeout;
        let mut sent = Vec::new();
        while Instant::now() < end {
            sent.push(client.send_request(req.clone()).ok()?);
            let resend = Instant::now() + Duration::from_millis(500);
            while Instant::now() < resend {
                if let Ok(Some((rid, resp))) = client.receive_response() {
                    if sent.contains(&rid) {
                        return Some(resp);
                    }
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        None
    }

    /// The values of `names` from `node`'s `get_parameters` service (rcl_interfaces), in order.
    pub fn get_parameters(&mut self, node: &str, names: &[&str]) -> Vec<ParameterValue> {
        let resp: GetParametersResponse = self
            .call(
                &format!("{node}/get_parameters"),
                "rcl_interfaces",
                "GetParameters",
                GetParametersRequest {
                    names: names.iter().map(|s| s.to_string()).collect(),
                },
                Duration::from_secs(5),
            )
            .expect("get_parameters answered");
        resp.values.into_iter().map(ParameterValue::from).collect()
    }

    /// Sets `params` on `node` through its `set_parameters` service; (successful, reason) per
    /// parameter.
    pub fn set_parameters(
        &mut self,
        node: &str,
        params: &[(&str, ParameterValue)],
    ) -> Vec<(bool, String)> {
        let parameter = params
            .iter()
            .map(|(n, v)| ros2_client::parameters::raw::Parameter {
                name: n.to_string(),
                value: v.clone().into(),
            })
            .collect();
        let resp: SetParametersResponse = self
            .call(
                &format!("{node}/set_parameters"),
                "rcl_interfaces",
                "SetParameters",
                SetParametersRequest { parameter },
                Duration::from_secs(5),
            )
            .expect("set_parameters answered");
        resp.results
            .into_iter()
            .map(|r| (r.successful, r.reason))
            .collect()
    }
}

pub fn header(stamp_ns: i64) -> Header {
    Header {
        stamp: Time::from_nanos(stamp_ns),
        frame_id: String::new(),
    }
}

/// An rgb8 image of a uniform gray `v`.
pub fn image(stamp_ns: i64, w: u32, h: u32, v: u8) -> Image {
    Image {
        header: header(stamp_ns),
        height: h,
        width: w,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: w * 3,
        data: vec![v; (w * h * 3) as usize],
    }
}

pub fn joints(stamp_ns: i64, names: &[&str], pos: &[f64]) -> JointState {
    JointState {
        header: header(stamp_ns),
        name: names.iter().map(|s| s.to_string()).collect(),
        position: pos.to_vec(),
        ..Default::default()
    }
}

/// Chunks received after `t`.
pub fn chunks_after(log: &Log<JointTrajectory>, t: Instant) -> Vec<JointTrajectory> {
    log.lock()
        .iter()
        .filter(|(at, _)| *at >= t)
        .map(|(_, m)| m.clone())
        .collect()
}

pub fn last_diag(log: &Log<DiagnosticArray>) -> Option<DiagnosticArray> {
    log.lock().last().map(|(_, d)| d.clone())
}

pub const TA: usize = 4;

/// Stand-in predictor for the DDS loop tests. Each action row = [newest proprio x, newest image mean]: traceable to its observations.
pub struct Echo;
impl ChunkPredictor for Echo {
    fn predict(&mut self, obs: &ObsWindow, req: &ChunkRequest) -> anyhow::Result<Vec<f32>> {
        let x = obs.low_dim[obs.low_dim.len() - 2];
        let img = &obs.images[0];
        let plane = img.len() / 2; // To = 2
        let mean = img[plane..].iter().sum::<f32>() / plane as f32;
        std::thread::sleep(Duration::from_millis(5));
        Ok([x, mean].repeat(req.n_action_steps))
    }
}

pub fn start_node(domain: u16) -> RunningNode {
    start_node_with(domain, &[])
}

/// [`start_node`] with more parameters (`extra` replaces the defaults of the same name).
pub fn start_node_with(domain: u16, extra: &[(&str, RawValue)]) -> RunningNode {
    let ros = parse_args(
        ["--ros-args", "-r", "__node:=mtdp_node"]
            .iter()
            .map(|s| s.to_string()),
    )
    .unwrap();
    let s = |v: &str| RawValue::String(v.into());
    let arr = |v: &[&str]| RawValue::Array(v.iter().map(|x| s(x)).collect());
    let raw: BTreeMap<String, RawValue> = [
        ("checkpoint", s("unused.safetensors")),
        ("image_topics", arr(&["/top/image_raw"])),
        ("proprio_joint_names", arr(&["agent_x", "agent_y"])),
        ("action_joint_names", arr(&["action_x", "action_y"])),
        ("n_action_steps", RawValue::Int(TA as i64)),
        ("sampler", s("ddim")),
        ("num_inference_steps", RawValue::Int(10)),
        ("timestep_spacing", s("trailing")),
    ]
    .into_iter()
    .chain(extra.iter().cloned())
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let params = NodeParams::from_raw(&raw).unwrap();
    let live = params.live(SamplerSpec {
        kind: SamplerKind::Ddim,
        num_inference_steps: 10,
        timestep_spacing: TimestepSpacing::Trailing,
        eta: 0.0,
    });
    let ctx = make_context(domain, true).unwrap();
    let layout = ObsLayout {
        cameras: vec![("top".into(), 8, 8)],
        low_dim: 2,
        n_obs_steps: 2,
        action_dim: 2,
        // a checkpoint of horizon 8 whose executed steps start at To - 1 = 1
        bounds: Bounds {
            max_action_steps: 7,
            num_train_timesteps: 100,
            action_dim: 2,
        },
    };
    let loader: Loader = Box::new(|| Ok(Box::new(Echo) as Box<dyn ChunkPredictor>));
    let node = start(&ctx, &ros, &params, live, &layout, loader).unwrap();
    std::mem::forget(ctx); // keep the participant for the whole test process
    node
}

/// A `mtdp_node` binary process; killed on drop.
pub struct NodeProc(pub std::process::Child);

impl Drop for NodeProc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts the real `mtdp_node` binary with `--ros-args --params-file params` on `domain`
/// (loopback only; its stderr goes to the test's).
pub fn spawn_node_binary(domain: u16, params: &std::path::Path) -> NodeProc {
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_mtdp_node"))
        .args(["--ros-args", "--params-file"])
        .arg(params)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("ROS_LOCALHOST_ONLY", "1")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .expect("spawn mtdp_node");
    NodeProc(child)
}

/// A fresh scratch folder for this process (`tag` tells tests apart).
pub fn tmpdir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("mtdp_ros_{}_{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `mtdp init --model <model> --preset <preset>` into `dir`.
pub fn make_checkpoint(dir: &std::path::Path, model: &str, preset: &str) -> std::path::PathBuf {
    let p = dir.join(format!("{}_{preset}.safetensors", model.replace(':', "_")));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_mtdp"))
        .args([
            "init", "--model", model, "--preset", preset, "--seed", "0", "--output",
        ])
        .arg(&p)
        .output()
        .expect("run mtdp init");
    assert!(
        out.status.success(),
        "mtdp init failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    p
}

/// A node binary serving `params` on `domain`, and a peer there with the action chunks it
/// receives and a `/joint_states` publisher.
pub struct Served {
    pub peer: Peer,
    pub chunks: Log<JointTrajectory>,
    pub js: ros2_client::Publisher<JointState>,
    /// Last: fields drop in order, so the node is stopped after the peer is gone.
    pub _node: NodeProc,
}

pub fn serve(domain: u16, params: &std::path::Path) -> Served {
    let node = spawn_node_binary(domain, params);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let js = peer.publisher::<JointState>("/joint_states", best_effort(10));
    Served {
        peer,
        chunks,
        js,
        _node: node,
    }
}
