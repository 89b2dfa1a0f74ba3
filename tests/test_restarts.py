"""Restarts (issue 14), the short version of `benches/restarts.py`: three restarts of the node
under a running bridge and three of the bridge under a running node, for SIGTERM and for
SIGKILL. Each restart must have the loop executing chunks of the new process within
RECOVERY_BOUND_S, and no chunk computed before a restart may be executed after it. The node
is `$MTDP_NODE_BIN` (default the release build)."""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
NODE = Path(os.environ.get("MTDP_NODE_BIN", REPO / "target" / "release" / "mtdp_node"))
N = 3


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("restarts_bench", REPO / "benches" / "restarts.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


bench = _bench()


@pytest.mark.parametrize("sig", ["term", "kill"])
@pytest.mark.parametrize("kind", ["node", "bridge"])
def test_the_loop_recovers_from_restarts(kind: str, sig: str, tmp_path: Path) -> None:
    if not NODE.exists():
        pytest.fail(f"{NODE} is missing: run `make setup` (or set MTDP_NODE_BIN)")
    run = bench.run_node_restarts if kind == "node" else bench.run_bridge_restarts
    res = run(N, sig, node=NODE, out=tmp_path, seed=1)
    bench.write_result(res, tmp_path)
    info = "\n".join([*res.summary_lines(), res.details_line()])
    assert res.error is None, info
    assert len(res.restarts) == N, info
    for r in res.restarts:
        assert r.recovered and r.recovery_s is not None and r.recovery_s <= bench.RECOVERY_BOUND_S, (r, info)
        assert r.violations == 0, (r, info)
        assert not r.escalated, (r, info)
        if kind == "bridge" and sig == "term" and not r.ended_before_kill:
            # SIGTERM: the bridge unwinds (trace flushed, transport closed) and says so
            assert r.exit_status == 128 + signal.SIGTERM, (r, info)
    assert res.ok(), info


def _line(wall: int, chunk: int | None, frame: str | None) -> dict[str, Any]:
    return {"wall_ns": wall, "stamp_ns": wall, "episode": 0, "step": 0, "held": chunk is None,
            "chunk_stamp_ns": chunk, "chunk_frame_id": frame}


def test_the_node_restart_judge_counts_stale_chunks() -> None:
    """The bookkeeping on a made-up trace: the old chunk running out before the new one is in is
    fine; an old chunk (stamped before the restart, or of another node) executed once a new
    one has been is a violation."""
    judge = bench._NodeJudge()
    r = bench.Restart(index=1, signal="kill", spawn_ns=1_000, tag="n1")
    judge.restarts.append(r)
    for line in [
        _line(900, 500, "n0"),  # before the restart: not judged
        _line(1_100, 500, "n0"),  # the old chunk running out
        _line(1_200, 1_150, "n0"),  # an old chunk stamped after the spawn (boundary stamp)
        _line(1_300, None, None),  # held
        _line(1_400, 1_350, "n1"),  # the new node's first chunk: recovered
        _line(1_500, 1_350, "n1"),
        _line(1_600, 500, "n0"),  # stale: violation
        _line(1_700, 1_450, ""),  # another node's chunk: violation
    ]:
        judge.feed(line)
    assert r.recovered and r.recovery_s == pytest.approx(400e-9)
    assert (r.old_points_before_recovery, r.old_stamped_after_spawn, r.held_before_recovery) == (2, 1, 1)
    assert r.violations == 2
