"""The node and the bridge in a network namespace of their own whose loopback drops 20 % of the
incoming UDP datagrams (`scripts/lossy.sh`: `unshare -n` + an nftables input rule): PushT
episodes keep running for longer than the DDS leases (three of 12 s: with the bridge's former
10 s Cyclone lease the association broke after ~20 s and never came back), chunks still arrive
and are executed, held steps are counted, and no chunk stamped before its episode is executed. Needs root and nft (`.ci/run` installs
nftables; CI runs as root). The 50-seed comparison with a clean run is the benchmark
`scripts/lossy.sh --loss 20 -- scripts/demo.sh --episodes 20` (docs/robustness.md).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NODE = Path(os.environ.get("MTDP_NODE_BIN", REPO / "target" / "release" / "mtdp_node"))
STEPS = 120


def test_pusht_episode_through_a_lossy_network(tmp_path: Path) -> None:
    if os.geteuid() != 0 or shutil.which("nft") is None or shutil.which("unshare") is None:
        pytest.skip("needs root, unshare and nft (apt-get install nftables)")
    if not NODE.exists():
        pytest.fail(f"{NODE} is missing: run `make setup` (or set MTDP_NODE_BIN)")
    out = tmp_path / "lossy"
    res = subprocess.run(
        ["bash", "scripts/lossy.sh", "--loss", "20", "--", "bash", "scripts/demo.sh", "--node", str(NODE),
         "--params", "config/pusht_lowdim_mtdp_i.yaml", "--episodes", "3", "--max-steps", str(STEPS),
         "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300, check=False,
    )
    log = res.stdout + res.stderr
    assert res.returncode == 0, log
    m = re.search(r"lossy: dropped (\d+) of (\d+) incoming UDP datagrams", log)
    assert m is not None, log
    dropped, seen = int(m.group(1)), int(m.group(2))
    assert seen > 500 and 0.12 < dropped / seen < 0.28, (dropped, seen)
    episodes = json.loads((out / "pusht_node_results.json").read_text())["episodes"]
    assert len(episodes) == 3
    for ep in episodes:
        extra = ep["extra"]
        assert ep["steps"] == STEPS or ep["success"], ep
        assert extra["rejected"] == 0, ep
        # chunks still arrive (reliable: retransmitted) and drive most of the episode
        assert extra["executed_points"] >= ep["steps"] // 2, ep
        assert ep["held_steps"] + extra["executed_points"] == ep["steps"], ep
