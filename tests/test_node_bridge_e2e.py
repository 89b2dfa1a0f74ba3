"""Topic-level end-to-end test: the Rust `mtdp_node` (`$MTDP_NODE_BIN`, default the release
build; the shipped PushT checkpoints) and the Python simulator bridge, as two processes talking
ROS 2 over real loopback DDS.

Two short PushT episodes per shipped PushT policy (keypoints; camera + agent_pos): the episode
loop must complete, the reset service must answer, and action chunks must arrive at the control
rate and be executed (none rejected).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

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


@pytest.fixture(params=sorted(POLICIES))
def node(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[dict[str, str], list[str]]]:
    """A running node for one shipped policy: (environment of its DDS domain, the bridge's config args)."""
    params, sim_config = POLICIES[request.param]
    if not NODE.exists():
        pytest.fail(f"{NODE} is missing: run `make setup` (or set MTDP_NODE_BIN)")
    env = dict(os.environ, ROS_DOMAIN_ID=str(_domain_id()), ROS_LOCALHOST_ONLY="1")
    log_path = tmp_path / "node.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [str(NODE), "--ros-args", "--params-file", params, "-p", "num_inference_steps:=10"],
            cwd=REPO,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        time.sleep(1.0)
        assert proc.poll() is None, log_path.read_text()
        yield env, (["--config", sim_config] if sim_config else [])
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_two_pusht_episodes_through_the_node(node: tuple[dict[str, str], list[str]], tmp_path: Path) -> None:
    env, sim_args = node
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "sim_bridge_py", "run", "--task", "pusht", "--episodes", "2",
        "--max-steps", str(STEPS), "--out", str(out), "--wait-for-node", "60", *sim_args,
    ]
    res = subprocess.run(
        cmd, check=False, cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stdout + res.stderr
    results = json.loads((out / "pusht_node_results.json").read_text())
    episodes = results["episodes"]
    assert len(episodes) == 2
    for ep in episodes:
        extra = ep["extra"]
        assert ep["steps"] == STEPS or ep["success"], ep
        assert extra["reset"] == "ok", ep
        # the node publishes a chunk of Ta points before the previous runs out: at least one
        # chunk per Ta control steps (minus start-up), and every one of them valid
        assert extra["received"] >= STEPS // N_ACTION_STEPS - 2, ep
        assert extra["rejected"] == 0, ep
        assert extra["executed_points"] >= STEPS // 2, ep
        assert ep["held_steps"] <= STEPS // 2, ep
