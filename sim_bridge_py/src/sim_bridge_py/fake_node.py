"""A stand-in for the policy node (tests, diagnostics): `python -m sim_bridge_py.fake_node ...`.

It subscribes to the bridge's cameras and state, serves `/mtdp_node/reset`, publishes scripted action
chunks and writes a JSON report of what it saw.  Script (JSON list): each entry
`{"after_steps": k, "joint_names": [...], "points": [[...], ...], "period_s": 0.1}` is published, stamped
with the stamp of the k-th received state message (first point due then).  Mode `track` instead answers
every state message with a chunk that moves a PushT agent towards `--target`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from .transport import QosSpec, TrajectoryData, TriggerResult, make_transport


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cameras", default="top", help="comma list of camera names (topics /<cam>/image_raw)")
    ap.add_argument("--state-topic", default="/joint_states")
    ap.add_argument("--chunk-topic", default="/mtdp_node/action_chunk")
    ap.add_argument("--reset-service", default="/mtdp_node/reset")
    ap.add_argument("--script", default=None, help="JSON file with the chunks to send")
    ap.add_argument("--track", default=None, help="x,y: answer each state with a chunk towards this target")
    ap.add_argument("--period", type=float, default=0.1)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--stop-after-states", type=int, default=0)
    ap.add_argument("--report", default=None)
    ap.add_argument("--transport", default="cyclone")
    args = ap.parse_args(argv)

    tr = make_transport(args.transport)
    cams = [c for c in args.cameras.split(",") if c]
    img_subs = {c: tr.subscription(f"/{c}/image_raw", "image", QosSpec(reliable=True, depth=50)) for c in cams}
    state_sub = tr.subscription(args.state_topic, "joint_state", QosSpec(reliable=True, depth=50))
    chunk_pub = tr.publisher(args.chunk_topic, "trajectory", QosSpec(reliable=True, depth=10))
    resets = {"n": 0}

    def on_reset() -> TriggerResult:
        resets["n"] += 1
        return TriggerResult(True, f"reset #{resets['n']}")

    server = tr.trigger_server(args.reset_service, on_reset)
    script: list[dict[str, Any]] = json.loads(Path(args.script).read_text()) if args.script else []
    target = np.array([float(x) for x in args.track.split(",")]) if args.track else None
    period_ns = int(round(args.period * 1e9))

    report: dict[str, Any] = {"images": {c: [] for c in cams}, "states": [], "sent": [], "resets": 0}
    t_end = time.monotonic() + args.duration
    n_states = 0
    print("fake_node ready", flush=True)
    while time.monotonic() < t_end:
        server.spin_once(0.0)
        for cam, sub in img_subs.items():
            for im in sub.take():
                report["images"][cam].append(
                    {"stamp_ns": im.stamp_ns, "shape": list(im.image.shape), "encoding": im.encoding,
                     "frame_id": im.frame_id, "mean": float(np.mean(im.image))})
        for m in state_sub.take():
            report["states"].append({"stamp_ns": m.stamp_ns, "names": m.names, "position": m.position.tolist()})
            for entry in script:
                if not entry.get("_sent") and n_states >= int(entry.get("after_steps", 0)):
                    pts = np.asarray(entry["points"], dtype=np.float64)
                    per = int(round(float(entry.get("period_s", args.period)) * 1e9))
                    chunk_pub.publish(TrajectoryData(
                        stamp_ns=m.stamp_ns, joint_names=list(entry["joint_names"]), positions=pts,
                        times_from_start_ns=np.arange(len(pts), dtype=np.int64) * per,
                        ragged=bool(entry.get("ragged", False))))
                    entry["_sent"] = True
                    report["sent"].append({"at_state": n_states, "stamp_ns": m.stamp_ns, "points": pts.tolist()})
            if target is not None and "agent_x" in m.names:
                agent = np.array([m.position[m.names.index("agent_x")], m.position[m.names.index("agent_y")]])
                steps = np.arange(1, 9)[:, None] / 8.0
                pts = agent + (target - agent) * steps
                chunk_pub.publish(TrajectoryData(m.stamp_ns, ["action_x", "action_y"], pts,
                                                 np.arange(8, dtype=np.int64) * period_ns))
            n_states += 1
        if args.stop_after_states and n_states >= args.stop_after_states:
            break
        time.sleep(0.002)
    report["resets"] = resets["n"]
    if args.report:
        Path(args.report).write_text(json.dumps(report))
    print(f"fake_node done: {n_states} states, {resets['n']} resets", flush=True)
    tr.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
