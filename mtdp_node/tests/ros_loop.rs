//! The node's DDS loop over real loopback DDS, in-process, with a stand-in predictor (the
//! chunk repeats the newest proprio vector and the image mean, so the test can tell which
//! observations a chunk came from). The real policy runs in `ros_node.rs`.
//!
//! Covers: chunk shape / finiteness / timing / continuity, parameters read back through the
//! rcl_interfaces services, live parameter changes (accepted and refused), the safety limits
//! (clamp and reject, counted in diagnostics), `~/reset`, and bad input (wrong encoding, wrong
//! size, NaN, out-of-order stamps, a topic that stops) with diagnostics and recovery.

mod ros_common;

use std::time::{Duration, Instant};

use mtdp::ros::args::RawValue;
use ros2_client::ParameterValue;

use msg_bridge::msg::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus};
use msg_bridge::msg::sensor_msgs::{Image, JointState};
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use msg_bridge::msg::trajectory_msgs::JointTrajectory;
use ros_common::*;

/// Publishes one observation step (image + joint state, same stamp).
struct Feeder {
    img: ros2_client::Publisher<Image>,
    js: ros2_client::Publisher<JointState>,
}

impl Feeder {
    fn new(peer: &mut Peer) -> Self {
        Self {
            img: peer.publisher("/top/image_raw", best_effort(2)),
            js: peer.publisher("/joint_states", best_effort(10)),
        }
    }
    fn step(&self, x: f64, gray: u8) {
        let t = now_ns();
        self.img.publish(image(t, 8, 8, gray)).unwrap();
        self.js
            .publish(joints(t, &["other", "agent_y", "agent_x"], &[9.0, 0.5, x]))
            .unwrap();
    }
    /// `n` steps at 10 Hz, x counting from `x0`.
    fn run(&self, x0: f64, n: usize, gray: u8) {
        for i in 0..n {
            self.step(x0 + i as f64, gray);
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

fn assert_chunk_shape(c: &JointTrajectory) {
    assert_eq!(c.joint_names, vec!["action_x", "action_y"]);
    assert_eq!(c.points.len(), TA);
    for (i, p) in c.points.iter().enumerate() {
        assert_eq!(p.positions.len(), 2);
        assert!(p.positions.iter().all(|v| v.is_finite()));
        assert!((p.time_from_start.as_secs_f64() - i as f64 * 0.1).abs() < 1e-9);
    }
}

#[test]
fn ros_loop_chunks_and_parameters() {
    let domain = domain_for(0);
    let _node = start_node(domain);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let feeder = Feeder::new(&mut peer);
    let t0 = Instant::now();
    feeder.run(0.0, 30, 128);
    let got = chunks_after(&chunks, t0);
    // 3 s of observations, chunks of 0.4 s: at least 5 once discovery settled
    assert!(got.len() >= 5, "{} chunks", got.len());
    for c in &got {
        assert_chunk_shape(c);
        assert!((c.points[0].positions[1] - 128.0 / 255.0).abs() < 1e-6);
    }
    // receding horizon: each chunk starts where the previous one ends (a late one, an
    // overrun on this shared machine, starts later, never earlier)
    let mut contiguous = 0;
    for w in got.windows(2) {
        let dt = w[1].header.stamp.as_secs_f64() - w[0].header.stamp.as_secs_f64();
        assert!(dt > 0.4 - 1e-6, "chunks overlap: stamps {dt} s apart");
        contiguous += usize::from((dt - 0.4).abs() < 1e-6);
        assert!(w[1].points[0].positions[0] > w[0].points[0].positions[0]);
    }
    assert!(
        contiguous * 4 >= (got.len() - 1) * 3,
        "{contiguous} of {} contiguous",
        got.len() - 1
    );
    // parameters through the rcl_interfaces services
    let names = [
        "control_rate_hz",
        "n_action_steps",
        "action_joint_names",
        "sampler",
        "obs_max_age_s",
    ];
    let vals = peer.get_parameters("/mtdp_node", &names);
    assert_eq!(
        vals,
        vec![
            ParameterValue::Double(10.0),
            ParameterValue::Integer(TA as i64),
            ParameterValue::StringArray(vec!["action_x".into(), "action_y".into()]),
            ParameterValue::String("ddim".into()),
            ParameterValue::Double(0.5),
        ]
    );
}

#[test]
fn ros_loop_reset_clears_history() {
    let domain = domain_for(1);
    let _node = start_node(domain);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let feeder = Feeder::new(&mut peer);
    feeder.run(0.0, 12, 100);
    assert!(!chunks.lock().is_empty(), "no chunk before the reset");
    // stop feeding, reset, then feed a new episode with x from 1000
    let resp: TriggerResponse = peer
        .call(
            "/mtdp_node/reset",
            "std_srvs",
            "Trigger",
            TriggerRequest::default(),
            Duration::from_secs(5),
        )
        .expect("reset answered");
    assert!(resp.success);
    let t_reset = Instant::now();
    feeder.run(1000.0, 15, 100);
    let after = chunks_after(&chunks, t_reset);
    assert!(!after.is_empty(), "no chunk after the reset");
    // the first chunk after the reset comes from the second fresh observation or later
    let x = after[0].points[0].positions[0];
    assert!(x >= 1001.0, "first chunk after reset used x = {x}");
}

#[test]
fn ros_loop_bad_input_is_rejected_and_reported() {
    let domain = domain_for(2);
    let _node = start_node(domain);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let diags = peer.collect::<DiagnosticArray>("/diagnostics", reliable(10));
    let feeder = Feeder::new(&mut peer);
    feeder.run(0.0, 10, 50);
    assert!(!chunks.lock().is_empty(), "no chunk from good input");

    // each kind of bad input for 1 s; proprio x = -1 marks the bad steps
    type BadStep<'a> = (&'a str, Box<dyn Fn(i64) + 'a>);
    let bad_steps: Vec<BadStep> = vec![
        (
            "wrong encoding",
            Box::new(|t| {
                let mut im = image(t, 8, 8, 50);
                im.encoding = "yuv422".into();
                feeder.img.publish(im).unwrap();
                feeder
                    .js
                    .publish(joints(t, &["agent_x", "agent_y"], &[-1.0, 0.0]))
                    .unwrap();
            }),
        ),
        (
            "wrong size",
            Box::new(|t| {
                let mut im = image(t, 8, 8, 50);
                im.data.truncate(100);
                feeder.img.publish(im).unwrap();
                feeder
                    .js
                    .publish(joints(t, &["agent_x", "agent_y"], &[-1.0, 0.0]))
                    .unwrap();
            }),
        ),
        (
            "NaN",
            Box::new(|t| {
                feeder.img.publish(image(t, 8, 8, 50)).unwrap();
                feeder
                    .js
                    .publish(joints(t, &["agent_x", "agent_y"], &[-1.0, f64::NAN]))
                    .unwrap();
            }),
        ),
        (
            "out-of-order stamps",
            Box::new(|t| {
                let old = t - 5_000_000_000;
                feeder.img.publish(image(old, 8, 8, 50)).unwrap();
                feeder
                    .js
                    .publish(joints(old, &["agent_x", "agent_y"], &[-1.0, 0.0]))
                    .unwrap();
            }),
        ),
        (
            "topic stops",
            Box::new(|t| {
                feeder
                    .js
                    .publish(joints(t, &["agent_x", "agent_y"], &[-1.0, 0.0]))
                    .unwrap();
            }),
        ),
    ];
    let mut x = 100.0;
    for (what, bad) in &bad_steps {
        let t_bad = Instant::now();
        for _ in 0..12 {
            bad(now_ns());
            std::thread::sleep(Duration::from_millis(100));
        }
        // no chunk from bad data; after obs_max_age_s (0.5 s) + one chunk, no chunk at all
        let during = chunks_after(&chunks, t_bad);
        assert!(
            during
                .iter()
                .all(|c| c.points.iter().all(|p| p.positions[0] >= 0.0)),
            "{what}: a chunk was computed from bad data"
        );
        let late: Vec<_> = chunks_after(&chunks, t_bad + Duration::from_millis(950));
        assert!(
            late.is_empty(),
            "{what}: {} chunks while the input was bad",
            late.len()
        );
        let d = last_diag(&diags).expect("diagnostics published");
        let st = &d.status[0];
        assert!(
            st.level >= DiagnosticStatus::WARN,
            "{what}: diagnostics level {} ({})",
            st.level,
            st.message
        );
        if *what == "topic stops" {
            // a silent topic is a warning, not an error: nothing was rejected
            assert_eq!(st.level, DiagnosticStatus::WARN, "{what}: {}", st.message);
            assert!(st.message.contains("no message"), "{what}: {}", st.message);
        } else {
            assert_eq!(st.level, DiagnosticStatus::ERROR, "{what}: {}", st.message);
            let rejected: u64 = st.value("rejected_total").unwrap().parse().unwrap();
            assert!(rejected > 0, "{what}: no rejection counted");
        }
        // good input again: chunks resume
        let t_good = Instant::now();
        feeder.run(x, 10, 50);
        x += 10.0;
        assert!(
            !chunks_after(&chunks, t_good).is_empty(),
            "{what}: no recovery"
        );
    }
}

/// `ros2 param set` on the dynamic parameters takes effect at the next chunk; bad values and
/// read-only parameters are refused with the reason and change nothing.
#[test]
fn ros_loop_live_parameters() {
    use ParameterValue as P;
    let domain = domain_for(3);
    let _node = start_node(domain);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let feeder = Feeder::new(&mut peer);
    feeder.run(0.0, 10, 80);
    assert!(
        chunks_after(&chunks, Instant::now() - Duration::from_secs(60))
            .iter()
            .all(|c| c.points.len() == TA)
    );
    let res = peer.set_parameters(
        "/mtdp_node",
        &[
            ("n_action_steps", P::Integer(2)),
            ("control_rate_hz", P::Double(20.0)),
            ("n_action_steps", P::Integer(50)),
            ("checkpoint", P::String("other.safetensors".into())),
            ("sampler", P::String("euler".into())),
        ],
    );
    assert!(res[0].0 && res[1].0, "{res:?}");
    assert!(!res[2].0 && res[2].1.contains("exceeds"), "{res:?}");
    assert!(!res[3].0 && res[3].1.contains("read-only"), "{res:?}");
    assert!(!res[4].0 && res[4].1.contains("euler"), "{res:?}");
    let t_set = Instant::now();
    feeder.run(100.0, 10, 80);
    // one chunk may have been started before the change
    let after: Vec<_> = chunks_after(&chunks, t_set).into_iter().skip(1).collect();
    assert!(after.len() >= 3, "{} chunks after the change", after.len());
    for c in &after {
        assert_eq!(c.points.len(), 2, "Ta not changed");
        let dt = c.points[1].time_from_start.as_secs_f64();
        assert!((dt - 0.05).abs() < 1e-9, "rate not changed: {dt}");
    }
    let vals = peer.get_parameters("/mtdp_node", &["n_action_steps", "sampler", "checkpoint"]);
    assert_eq!(
        vals,
        vec![
            P::Integer(2),
            P::String("ddim".into()),
            P::String("unused.safetensors".into())
        ]
    );
}

/// `action_max` clamps (counted in diagnostics); in reject mode a chunk outside the limits is
/// never published.
#[test]
fn ros_loop_safety_limits() {
    use ParameterValue as P;
    let domain = domain_for(4);
    // the proprio x lands in action_x; bound it at 5
    let _node = start_node_with(
        domain,
        &[(
            "action_max",
            RawValue::Array(vec![RawValue::Double(5.0), RawValue::Double(10.0)]),
        )],
    );
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let diags = peer.collect::<DiagnosticArray>("/diagnostics", reliable(10));
    let feeder = Feeder::new(&mut peer);
    let t0 = Instant::now();
    feeder.run(3.0, 15, 80);
    let got = chunks_after(&chunks, t0);
    assert!(got.len() >= 3, "{} chunks", got.len());
    assert!(got
        .iter()
        .all(|c| c.points.iter().all(|p| p.positions[0] <= 5.0)));
    assert!(
        got.iter().any(|c| c.points[0].positions[0] == 5.0),
        "nothing reached the bound"
    );
    std::thread::sleep(Duration::from_millis(1100));
    let d = last_diag(&diags).expect("diagnostics");
    let clamped: u64 = d.status[0]
        .value("limit_clamped_chunks")
        .unwrap()
        .parse()
        .unwrap();
    assert!(clamped > 0, "clamps not counted");
    // reject: x beyond the bound gives no chunk at all
    let res = peer.set_parameters(
        "/mtdp_node",
        &[("action_limit_mode", P::String("reject".into()))],
    );
    assert!(res[0].0, "{res:?}");
    let t1 = Instant::now();
    feeder.run(50.0, 12, 80);
    let late = chunks_after(&chunks, t1 + Duration::from_millis(500));
    assert!(
        late.is_empty(),
        "{} chunks outside the limits published",
        late.len()
    );
    std::thread::sleep(Duration::from_millis(1100));
    let d = last_diag(&diags).expect("diagnostics");
    let rejected: u64 = d.status[0]
        .value("limit_rejected_chunks")
        .unwrap()
        .parse()
        .unwrap();
    assert!(rejected > 0, "rejections not counted");
    // back within the limits: chunks again
    let t2 = Instant::now();
    feeder.run(-20.0, 10, 80);
    assert!(
        !chunks_after(&chunks, t2).is_empty(),
        "no chunk within the limits"
    );
}

/// The managed-node lifecycle over its services: with `autostart: false` the node starts
/// unconfigured and publishes nothing; configure loads the model, activate starts publishing,
/// deactivate stops it, cleanup frees the model; transitions not available in a state are
/// refused; every transition is announced on `~/transition_event`.
#[test]
fn ros_loop_lifecycle() {
    use msg_bridge::msg::lifecycle_msgs::*;
    let domain = domain_for(5);
    let node = start_node_with(domain, &[("autostart", RawValue::Bool(false))]);
    let mut peer = Peer::new(domain);
    let chunks = peer.collect::<JointTrajectory>("/mtdp_node/action_chunk", reliable(10));
    let events = peer.collect::<TransitionEvent>("/mtdp_node/transition_event", reliable(10));
    let feeder = Feeder::new(&mut peer);
    let srv = Duration::from_secs(5);
    let state = |peer: &mut Peer| -> u8 {
        let r: GetStateResponse = peer
            .call(
                "/mtdp_node/get_state",
                "lifecycle_msgs",
                "GetState",
                EmptyRequest::default(),
                srv,
            )
            .expect("get_state answered");
        r.current_state.id
    };
    // a transition reached `goal`: its answer said so, or (the answer to a request resent
    // after a lost reply says "not available" from the new state) the node is there now
    let change = |peer: &mut Peer, id: u8, label: &str, goal: u8| -> bool {
        let r: ChangeStateResponse = peer
            .call(
                "/mtdp_node/change_state",
                "lifecycle_msgs",
                "ChangeState",
                ChangeStateRequest {
                    transition: Transition {
                        id,
                        label: label.into(),
                    },
                },
                srv,
            )
            .expect("change_state answered");
        r.success || state(peer) == goal
    };
    let quiet = |feeder: &Feeder, x0: f64, what: &str| {
        let t = Instant::now();
        feeder.run(x0, 8, 60);
        let n = chunks_after(&chunks, t).len();
        assert_eq!(n, 0, "{what}: {n} chunks");
    };
    assert_eq!(state(&mut peer), State::PRIMARY_STATE_UNCONFIGURED);
    assert!(
        node.shared.predictor.lock().is_none(),
        "model loaded before configure"
    );
    quiet(&feeder, 0.0, "unconfigured");
    assert!(
        !change(
            &mut peer,
            Transition::TRANSITION_ACTIVATE,
            "",
            State::PRIMARY_STATE_ACTIVE
        ),
        "activate from unconfigured"
    );
    assert!(change(
        &mut peer,
        Transition::TRANSITION_CONFIGURE,
        "",
        State::PRIMARY_STATE_INACTIVE
    ));
    assert_eq!(state(&mut peer), State::PRIMARY_STATE_INACTIVE);
    assert!(
        node.shared.predictor.lock().is_some(),
        "configure loaded no model"
    );
    quiet(&feeder, 100.0, "inactive");
    let av: GetAvailableTransitionsResponse = peer
        .call(
            "/mtdp_node/get_available_transitions",
            "lifecycle_msgs",
            "GetAvailableTransitions",
            EmptyRequest::default(),
            srv,
        )
        .expect("get_available_transitions answered");
    let labels: Vec<String> = av
        .available_transitions
        .iter()
        .map(|t| t.transition.label.clone())
        .collect();
    assert_eq!(labels, vec!["cleanup", "activate", "shutdown"]);
    // by label, as `ros2 lifecycle set /mtdp_node activate` may send it
    assert!(change(
        &mut peer,
        0,
        "activate",
        State::PRIMARY_STATE_ACTIVE
    ));
    let t_active = Instant::now();
    feeder.run(200.0, 10, 60);
    let got = chunks_after(&chunks, t_active);
    assert!(got.len() >= 3, "{} chunks while active", got.len());
    // the history was cleared on activation: nothing from before it
    assert!(got.iter().all(|c| c.points[0].positions[0] >= 200.0));
    assert!(change(
        &mut peer,
        Transition::TRANSITION_DEACTIVATE,
        "",
        State::PRIMARY_STATE_INACTIVE
    ));
    std::thread::sleep(Duration::from_millis(300));
    quiet(&feeder, 300.0, "deactivated");
    assert!(change(
        &mut peer,
        Transition::TRANSITION_CLEANUP,
        "",
        State::PRIMARY_STATE_UNCONFIGURED
    ));
    assert_eq!(state(&mut peer), State::PRIMARY_STATE_UNCONFIGURED);
    assert!(
        node.shared.predictor.lock().is_none(),
        "cleanup kept the model"
    );
    std::thread::sleep(Duration::from_millis(300));
    let ev: Vec<(u8, u8, u8)> = events
        .lock()
        .iter()
        .map(|(_, e)| (e.transition.id, e.start_state.id, e.goal_state.id))
        .collect();
    assert_eq!(
        ev,
        vec![
            (1, 1, 2), // configure: unconfigured -> inactive
            (3, 2, 3), // activate
            (4, 3, 2), // deactivate
            (2, 2, 1), // cleanup
        ],
        "transition events"
    );
}

/// The parameter services answer in rmw_cyclonedds' request layout as well as in
/// rmw_fastrtps': one store (a change through one is seen through the other), the same
/// refusals, and `describe_parameters` gives each parameter's descriptor.
#[test]
fn ros_loop_parameter_services_in_both_layouts() {
    use ros2_client::parameters::raw;
    use ros2_client::rcl_interfaces::*;
    use ros2_client::ServiceMapping::Cyclone;
    let domain = domain_for(6);
    let _node = start_node(domain);
    let mut peer = Peer::new(domain);
    let srv = Duration::from_secs(5);
    let get = |peer: &mut Peer, names: &[&str]| -> Vec<ParameterValue> {
        let r: GetParametersResponse = peer
            .call_in(
                Cyclone,
                "/mtdp_node/get_parameters",
                ("rcl_interfaces", "GetParameters"),
                GetParametersRequest {
                    names: names.iter().map(|s| s.to_string()).collect(),
                },
                srv,
            )
            .expect("get_parameters (cyclone layout) answered");
        r.values.into_iter().map(ParameterValue::from).collect()
    };
    let names = ["n_action_steps", "sampler", "checkpoint"];
    assert_eq!(
        get(&mut peer, &names),
        peer.get_parameters("/mtdp_node", &names)
    );
    let set = |peer: &mut Peer, name: &str, v: ParameterValue| -> (bool, String) {
        let r: SetParametersResponse = peer
            .call_in(
                Cyclone,
                "/mtdp_node/set_parameters",
                ("rcl_interfaces", "SetParameters"),
                SetParametersRequest {
                    parameter: vec![raw::Parameter {
                        name: name.into(),
                        value: v.into(),
                    }],
                },
                srv,
            )
            .expect("set_parameters (cyclone layout) answered");
        (r.results[0].successful, r.results[0].reason.clone())
    };
    assert!(set(&mut peer, "n_action_steps", ParameterValue::Integer(3)).0);
    // seen through the other layout
    assert_eq!(
        peer.get_parameters("/mtdp_node", &["n_action_steps"]),
        vec![ParameterValue::Integer(3)]
    );
    let (ok, why) = set(&mut peer, "checkpoint", ParameterValue::String("x".into()));
    assert!(!ok && why.contains("read-only"), "{why}");
    let (ok, why) = set(&mut peer, "n_action_steps", ParameterValue::Integer(99));
    assert!(!ok && why.contains("exceeds"), "{why}");
    let r: DescribeParametersResponse = peer
        .call_in(
            Cyclone,
            "/mtdp_node/describe_parameters",
            ("rcl_interfaces", "DescribeParameters"),
            DescribeParametersRequest {
                names: vec!["sampler".into(), "checkpoint".into()],
            },
            srv,
        )
        .expect("describe_parameters (cyclone layout) answered");
    assert_eq!(r.values[0].r#type, raw::ParameterType::STRING);
    assert!(!r.values[0].read_only && r.values[0].description.contains("sampler"));
    assert!(r.values[1].read_only);
    let r: ListParametersResponse = peer
        .call_in(
            Cyclone,
            "/mtdp_node/list_parameters",
            ("rcl_interfaces", "ListParameters"),
            ListParametersRequest {
                prefixes: vec![],
                depth: 0,
            },
            srv,
        )
        .expect("list_parameters (cyclone layout) answered");
    for p in mtdp::ros::params::PARAMS {
        assert!(
            r.result.names.iter().any(|n| n == p.name),
            "{} not listed",
            p.name
        );
    }
}
