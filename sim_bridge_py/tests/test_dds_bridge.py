"""Bridge <-> a separate Cyclone DDS process (the fake policy node) on a private loopback domain."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim_bridge_py.bridge import Clock, NodePolicy, run_episode
from sim_bridge_py.config import load_config, make_env
from sim_bridge_py.transport.cyclone import CycloneTransport

P = 100_000_000


def _start_fake_node(args: list[str], report: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge_py.fake_node", "--report", str(report), *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ),
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "fake_node ready" in line, line
    return proc


def _wait_matched(policy: NodePolicy, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    pubs = [*policy.image_pubs.values(), policy.state_pub]
    while time.monotonic() < deadline:
        if all(p.matched_count() > 0 for p in pubs) and policy.chunk_sub.matched_count() > 0:
            return
        time.sleep(0.02)
    raise AssertionError("fake node endpoints not discovered")


def _finish(proc: subprocess.Popen, report: Path) -> dict:
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    return json.loads(report.read_text())


def test_pusht_images_state_reset_and_chunks(dds_domain: int, tmp_path: Path):
    A = [[100.0 + 10 * i, 100.0] for i in range(6)]
    C = [[200.0 + 10 * i, 200.0] for i in range(3)]
    script = [
        {"after_steps": 0, "joint_names": ["action_x", "action_y"], "points": A},
        {"after_steps": 3, "joint_names": ["action_x", "action_y"], "points": [[np.nan, 1.0], [1.0, 1.0]]},
        {"after_steps": 4, "joint_names": ["action_x", "action_y"], "points": [[1.0, 2.0, 3.0]]},
        {"after_steps": 7, "joint_names": ["action_x", "action_y"], "points": C},
    ]
    (tmp_path / "script.json").write_text(json.dumps(script))
    report = tmp_path / "report.json"
    proc = _start_fake_node(["--cameras", "top", "--script", str(tmp_path / "script.json"),
                             "--stop-after-states", "12", "--duration", "60"], report)
    try:
        cfg = load_config("pusht")
        env = make_env(cfg)
        transport = CycloneTransport()
        assert transport.domain_id == dds_domain
        clock = Clock(sim_time=True, period_ns=P)
        policy = NodePolicy(transport, cfg, env, clock, lockstep_timeout_s=0.5)
        _wait_matched(policy)
        executed: list[np.ndarray] = []
        holds: list[np.ndarray] = []
        orig_step = env.step

        def step(a: np.ndarray):  # noqa: ANN202
            executed.append(np.asarray(a).copy())
            holds.append(env.hold_action())
            return orig_step(a)

        env.step = step  # type: ignore[method-assign]
        res = run_episode(env, policy, seed=100000, episode=0, max_steps=12, clock=clock)
        rep = _finish(proc, report)
    finally:
        if proc.poll() is None:
            proc.kill()
    ex = np.array(executed)
    assert res.steps == 12
    assert np.allclose(ex[0:6], A), ex[:6]  # in order; the two bad chunks did not replace A
    assert np.allclose(ex[6], holds[6])  # no chunk for step 6: hold still at the agent position
    assert np.allclose(ex[7:10], C)
    assert np.allclose(ex[10], holds[10]) and np.allclose(ex[11], holds[11])
    assert policy.executor.stats.rejected == 2
    assert "NaN" in policy.executor.stats.last_reject_reason or "dimension" in policy.executor.stats.last_reject_reason
    assert res.extra["reset"] == "ok" and rep["resets"] == 1
    # what the separate process received
    imgs, states = rep["images"]["top"], rep["states"]
    assert len(states) == 12 and len(imgs) == 12
    assert all(i["shape"] == [96, 96, 3] and i["encoding"] == "rgb8" and i["frame_id"] == "top" for i in imgs)
    assert [i["stamp_ns"] for i in imgs] == [s["stamp_ns"] for s in states]
    stamps = [s["stamp_ns"] for s in states]
    assert stamps == [1_000_000_000 + k * P for k in range(12)]
    assert states[0]["names"] == env.state_names and len(states[0]["position"]) == 20


@pytest.mark.robosuite
def test_lift_cameras_over_dds(dds_domain: int, tmp_path: Path):
    report = tmp_path / "report.json"
    proc = _start_fake_node(["--cameras", "agentview,robot0_eye_in_hand", "--stop-after-states", "3",
                             "--duration", "120"], report)
    try:
        cfg = load_config("lift")
        env = make_env(cfg)
        transport = CycloneTransport()
        clock = Clock(sim_time=False, period_ns=50_000_000)
        policy = NodePolicy(transport, cfg, env, clock, reset_service=False)
        _wait_matched(policy, timeout=20)
        res = run_episode(env, policy, seed=100000, episode=0, max_steps=3, clock=clock)
        rep = _finish(proc, report)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert res.steps == 3 and res.held_steps == 3
    for cam in ("agentview", "robot0_eye_in_hand"):
        imgs = rep["images"][cam]
        assert len(imgs) == 3 and all(i["shape"] == [84, 84, 3] and i["encoding"] == "rgb8" for i in imgs)
    st = rep["states"]
    assert len(st) == 3 and st[0]["names"][:3] == ["robot0_eef_pos_x", "robot0_eef_pos_y", "robot0_eef_pos_z"]
    assert len(st[0]["position"]) == 9
    assert [i["stamp_ns"] for i in rep["images"]["agentview"]] == [s["stamp_ns"] for s in st]
    now = time.time_ns()
    assert all(abs(s["stamp_ns"] - now) < 300e9 for s in st)  # wall-clock stamps


def test_cli_run_with_tracking_node(dds_domain: int, tmp_path: Path):
    report = tmp_path / "report.json"
    proc = _start_fake_node(["--cameras", "top", "--track", "256,256", "--duration", "60",
                             "--stop-after-states", "15"], report)
    try:
        out = tmp_path / "out"
        run = subprocess.run(
            [sys.executable, "-m", "sim_bridge_py", "run", "--task", "pusht", "--episodes", "1", "--max-steps", "15",
             "--out", str(out), "--wait-for-node", "10"],
            capture_output=True, text=True, timeout=120, env=dict(os.environ),
        )
        assert run.returncode == 0, run.stderr[-3000:]
        rep = _finish(proc, report)
    finally:
        if proc.poll() is None:
            proc.kill()
    res = json.loads((out / "pusht_node_results.json").read_text())
    ep = res["episodes"][0]
    assert ep["steps"] == 15 and ep["extra"]["reset"] == "ok" and rep["resets"] == 1
    assert ep["extra"]["accepted"] >= 5 and ep["extra"]["rejected"] == 0
    assert ep["held_steps"] <= 3  # chunks arrive with a step of latency at most
    assert "success_rate" in run.stdout
    # the agent went towards the node's target
    first = np.array(rep["states"][0]["position"][18:])
    last = np.array(rep["states"][-1]["position"][18:])
    assert np.linalg.norm(last - 256) < np.linalg.norm(first - 256)


def test_bridge_survives_node_restart(dds_domain: int, tmp_path: Path):
    """Node 1 sends a chunk and exits; the bridge holds still; node 2 starts and its chunk is executed."""
    cfg = load_config("pusht")
    env = make_env(cfg)
    transport = CycloneTransport()
    clock = Clock(sim_time=True, period_ns=P)
    policy = NodePolicy(transport, cfg, env, clock, lockstep_timeout_s=0.3, reset_service=False)
    obs = env.reset(100001)
    policy.begin_episode(env, 100001, 0)
    executed = []
    for node, x in ((1, 111.0), (2, 222.0)):
        script = tmp_path / f"s{node}.json"
        script.write_text(json.dumps([{"after_steps": 0, "joint_names": ["action_x", "action_y"],
                                       "points": [[x, 100.0], [x, 110.0]]}]))
        report = tmp_path / f"r{node}.json"
        proc = _start_fake_node(["--script", str(script), "--stop-after-states", "1", "--duration", "30"], report)
        try:
            _wait_matched(policy)
            for _ in range(2):
                stamp = clock.now_ns()
                a = policy.act(env, obs, stamp)
                executed.append(None if a is None else a.tolist())
                obs = env.step(a if a is not None else env.hold_action()).obs
                clock.advance()
            _finish(proc, report)
        finally:
            if proc.poll() is None:
                proc.kill()
        # node gone: the bridge keeps publishing and holds still
        stamp = clock.now_ns()
        assert policy.act(env, obs, stamp) is None
        obs = env.step(env.hold_action()).obs
        clock.advance()
    assert executed == [[111.0, 100.0], [111.0, 110.0], [222.0, 100.0], [222.0, 110.0]]
