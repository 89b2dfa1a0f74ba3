"""Topic-level end-to-end test: the Rust `mtdp_node` (`$MTDP_NODE_BIN`, default the release
build; the shipped PushT checkpoints) and the Python simulator bridge, as two processes talking
ROS 2 over real loopback DDS.

Two short PushT episodes per shipped PushT policy (keypoints; camera + agent_pos): the episode
loop must complete, the reset service must answer, and action chunks must arrive at the control
rate and be executed (none rejected). In lockstep (the node on `use_sim_time`, the bridge
publishing `/clock` and stepping only once the step's chunk is in), every step from the second
on executes a chunk's action.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
NODE = Path(os.environ.get("MTDP_NODE_BIN", REPO / "target" / "release" / "mtdp_node"))
# (node parameter file, simulator config of the bridge or None for config/sim/pusht.yaml)
POLICIES = {
    "lowdim": ("config/pusht_lowdim_mtdp_i.yaml", None),
    "image": ("config/pusht_image_mtdp_i.yaml", "config/sim/pusht_64.yaml"),
}
STEPS = 60
N_ACTION_STEPS = 8


def _domain_id() -> int:
    return 150 + (os.getpid() * 13) % 80


@contextmanager
def running_node(params: str, tmp_path: Path, *extra: str, ros_args: tuple[str, ...] = (),
                 domain: int | None = None) -> Iterator[dict[str, str]]:
    """The node on `params` (+ `-p` overrides `extra`, + `ros_args`) in a domain of its own
    (or `domain`); yields its environment."""
    if not NODE.exists():
        pytest.fail(f"{NODE} is missing: run `make setup` (or set MTDP_NODE_BIN)")
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain or _domain_id()), ROS_LOCALHOST_ONLY="1")
    log_path = tmp_path / f"node{abs(hash(ros_args))}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [str(NODE), "--ros-args", "--params-file", params, "-p", "num_inference_steps:=10",
             *[a for p in extra for a in ("-p", p)], *ros_args],
            cwd=REPO,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        time.sleep(1.0)
        assert proc.poll() is None, log_path.read_text()
        try:
            yield env
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(params=sorted(POLICIES))
def node(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[dict[str, str], list[str]]]:
    """A running node for one shipped policy: (environment of its DDS domain, the bridge's config args)."""
    params, sim_config = POLICIES[request.param]
    with running_node(params, tmp_path) as env:
        yield env, (["--config", sim_config] if sim_config else [])


def _run_bridge(env: dict[str, str], out: Path, *args: str) -> list[dict[str, Any]]:
    cmd = [
        sys.executable, "-m", "sim_bridge_py", "run", "--task", "pusht", "--episodes", "2",
        "--max-steps", str(STEPS), "--out", str(out), "--wait-for-node", "60", *args,
    ]
    res = subprocess.run(
        cmd, check=False, cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stdout + res.stderr
    episodes: list[dict[str, Any]] = json.loads((out / "pusht_node_results.json").read_text())["episodes"]
    assert len(episodes) == 2
    return episodes


def test_two_pusht_episodes_through_the_node(node: tuple[dict[str, str], list[str]], tmp_path: Path) -> None:
    env, sim_args = node
    for ep in _run_bridge(env, tmp_path / "run", *sim_args):
        extra = ep["extra"]
        assert ep["steps"] == STEPS or ep["success"], ep
        assert extra["reset"] == "ok", ep
        # the node publishes a chunk of Ta points before the previous runs out: at least one
        # chunk per Ta control steps (minus start-up), and every one of them valid
        assert extra["received"] >= STEPS // N_ACTION_STEPS - 2, ep
        assert extra["rejected"] == 0, ep
        assert extra["executed_points"] >= STEPS // 2, ep
        assert ep["held_steps"] <= STEPS // 2, ep


def test_lockstep_on_sim_time_executes_a_chunk_at_every_step(tmp_path: Path) -> None:
    with running_node(POLICIES["lowdim"][0], tmp_path, "use_sim_time:=true") as env:
        episodes = _run_bridge(env, tmp_path / "run", "--lockstep", "--lockstep-timeout", "20")
    for ep in episodes:
        extra = ep["extra"]
        assert extra["reset"] == "ok", ep
        # the node's chunks are stamped on the bridge's /clock (wall-time stamps would be
        # skipped or held), each one in time: no wait ran out, only step 0 (To = 2) is held
        assert extra["lockstep_timeouts"] == 0, ep
        assert ep["held_steps"] == 1, ep
        assert extra["rejected"] == 0 and extra["stale_chunks"] == 0, ep
        assert extra["executed_points"] == ep["steps"] - 1, ep


@contextmanager
def cpu_load(n: int) -> Iterator[None]:
    """`n` busy-looping processes for the duration."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def _executed_actions(trace: Path) -> list[tuple[int, int, list[float] | None]]:
    return [(d["episode"], d["step"], d["action"]) for d in map(json.loads, trace.read_text().splitlines())]


def test_lockstep_with_a_fixed_sim_inference_time_does_not_depend_on_load(tmp_path: Path) -> None:
    """`sim_inference_time_s:=0` (the evaluation protocol of scripts/eval_lib.sh): the same two
    lockstep episodes, once on a quiet machine and once beside two busy-looping processes, execute
    bit-identical actions at every step (chunks seeded per chunk, each from its first action's step).
    DDPM 100 makes inference slow enough that the load moves the measured schedule
    (`sim_inference_time_s:=-1`) across a control step: with it this test fails."""
    params = POLICIES["lowdim"][0]
    fixed = ("use_sim_time:=true", "sim_inference_time_s:=0", "sampler:=ddpm", "num_inference_steps:=100")
    runs = {}
    for name, load in (("quiet", 0), ("loaded", 2)):
        with running_node(params, tmp_path, *fixed) as env, cpu_load(load):
            trace = tmp_path / f"{name}.jsonl"
            episodes = _run_bridge(env, tmp_path / name, "--lockstep", "--lockstep-timeout", "20",
                                   "--trace", str(trace))
        assert all(ep["extra"]["lockstep_timeouts"] == 0 and ep["held_steps"] == 1 for ep in episodes), episodes
        runs[name] = _executed_actions(trace)
        assert len(runs[name]) == sum(ep["steps"] for ep in episodes)
    quiet, loaded = runs["quiet"], runs["loaded"]
    diff = [(q, lo) for q, lo in zip(quiet, loaded) if q != lo]
    assert len(quiet) == len(loaded) and not diff, diff[:3]


def test_two_robots_in_one_domain_under_namespaces(tmp_path: Path) -> None:
    """Two node + bridge pairs on one ROS_DOMAIN_ID, `/robot1` with Ta = 8 and `/robot2` with
    Ta = 2, run at the same time: each bridge gets only its own node's chunks."""
    domain = _domain_id() + 1
    params = POLICIES["lowdim"][0]
    with (
        running_node(params, tmp_path, "n_action_steps:=8", ros_args=("-r", "__ns:=/robot1"), domain=domain) as env,
        running_node(params, tmp_path, "n_action_steps:=2", ros_args=("-r", "__ns:=/robot2"), domain=domain),
    ):
        procs = {}
        for ns in ("robot1", "robot2"):
            out = tmp_path / ns
            cmd = [sys.executable, "-m", "sim_bridge_py", "run", "--task", "pusht", "--episodes", "1",
                   "--max-steps", str(STEPS), "--out", str(out), "--wait-for-node", "60", "--namespace", f"/{ns}"]
            procs[ns] = (out, subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                               stderr=subprocess.STDOUT, text=True))
        received = {}
        for ns, (out, proc) in procs.items():
            log, _ = proc.communicate(timeout=300)
            assert proc.returncode == 0, log
            (ep,) = json.loads((out / "pusht_node_results.json").read_text())["episodes"]
            extra = ep["extra"]
            assert extra["reset"] == "ok" and extra["rejected"] == 0, ep
            # four processes share the cores: start-up holds some steps
            assert extra["executed_points"] >= STEPS // 3, ep
            received[ns] = extra["received"]
    # one chunk per Ta steps: /robot1 about STEPS / 8, /robot2 about STEPS / 2; chunks of the
    # other robot would add about STEPS / 2 to /robot1's count
    assert received["robot1"] <= STEPS // 8 + 3, received
    assert received["robot2"] >= STEPS // 3, received
