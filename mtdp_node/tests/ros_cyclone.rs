//! Interoperability with a Python Cyclone DDS peer (the DDS implementation rmw_cyclonedds
//! uses): the peer (sim_bridge_py's `CycloneTransport`) publishes images and joint states at
//! 10 Hz, receives the chunks and calls `~/reset`; the node runs in-process with the stand-in
//! predictor of `ros_common`.
//!
//! Needs a Python with the `cyclonedds` wheel and `sim_bridge_py` importable, named by
//! `MTDP_CYCLONE_PYTHON` (e.g. `.venv/bin/python` at the repository root after
//! `sim_bridge_py/setup_venv.sh`), so it is ignored by default:
//! `MTDP_CYCLONE_PYTHON=... cargo test -p mtdp_node --test ros_cyclone -- --ignored`.

mod ros_common;

use std::process::Command;

use ros_common::*;

const PEER: &str = r#"
import json, time
import numpy as np
from sim_bridge_py.transport.cyclone import CycloneTransport
from sim_bridge_py.transport.base import ImageData, JointStateData, QosSpec

t = CycloneTransport(loopback=True)
img = t.publisher("/top/image_raw", "image", QosSpec(reliable=False, depth=2))
js = t.publisher("/joint_states", "joint_state", QosSpec(reliable=False, depth=10))
sub = t.subscription("/mtdp_node/action_chunk", "trajectory", QosSpec(reliable=True, depth=10))
chunks = []
for i in range(30):
    now = time.time_ns()
    img.publish(ImageData(now, "", np.full((8, 8, 3), 128, np.uint8)))
    js.publish(JointStateData(now, ["agent_x", "agent_y"], np.array([float(i), 0.5])))
    chunks += sub.take()
    time.sleep(0.1)
time.sleep(0.2)
chunks += sub.take()
reset = t.trigger_client("/mtdp_node/reset")
found = reset.wait_for_service(5.0)
r = reset.call(5.0) if found else None
print(json.dumps({
    "chunks": [{"stamp_ns": c.stamp_ns, "names": c.joint_names, "shape": list(c.positions.shape),
                "first": c.positions[0].tolist(), "t_ns": c.times_from_start_ns.tolist()} for c in chunks],
    "reset": None if r is None else r.success,
}))
t.close()
"#;

#[test]
#[ignore = "needs MTDP_CYCLONE_PYTHON (a Python with cyclonedds and sim_bridge_py)"]
fn ros_cyclone_python_peer() {
    let python = std::env::var("MTDP_CYCLONE_PYTHON").expect("MTDP_CYCLONE_PYTHON");
    let domain = domain_for(7);
    let _node = start_node(domain);
    let out = Command::new(&python)
        .args(["-c", PEER])
        .env("ROS_DOMAIN_ID", domain.to_string())
        .output()
        .expect("run the Python peer");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "peer failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(stdout.lines().last().unwrap_or("")).expect("peer JSON");
    let chunks = v["chunks"].as_array().unwrap();
    assert!(
        chunks.len() >= 4,
        "{} chunks reached the Python peer",
        chunks.len()
    );
    for c in chunks {
        assert_eq!(c["names"], serde_json::json!(["action_x", "action_y"]));
        assert_eq!(c["shape"], serde_json::json!([TA, 2]));
        assert!((c["first"][1].as_f64().unwrap() - 128.0 / 255.0).abs() < 1e-6);
        assert_eq!(
            c["t_ns"],
            serde_json::json!([0, 100_000_000, 200_000_000, 300_000_000])
        );
    }
    let stamps: Vec<i64> = chunks
        .iter()
        .map(|c| c["stamp_ns"].as_i64().unwrap())
        .collect();
    assert!(stamps.windows(2).all(|w| w[1] - w[0] >= 399_999_000));
    assert_eq!(v["reset"], serde_json::json!(true), "reset over Cyclone");
}
