#!/usr/bin/env python3
"""Restarts (issue 14): the control loop recovers from a restart of either side, and no action
chunk computed before a restart is executed after it.

    python benches/restarts.py --restart node|bridge --signal term|kill|both --n 100 [--node BIN] [--out DIR]

`--restart node`: one bridge runs PushT in real time (`--trace`: a JSON line per control step,
with the header stamp and frame_id of the chunk each executed action came from) while the node
(`--node`, default `$MTDP_NODE_BIN` or target/release/mtdp_node) is killed N times (SIGTERM or
SIGKILL; `both` alternates) and restarted at once, each incarnation k publishing its chunks
with `action_frame_id:=n<k>`. Recovery time: from the restart (the new node spawned) to the
first executed action of a chunk stamped after it (a chunk of the new node). Violation: once a
chunk of the new node has been executed, an executed action from a chunk stamped before the
restart (or from another node).

`--restart bridge`: the node runs throughout; N times the running bridge (a short episode) is
killed mid-episode and the next one started at once. Recovery time: bridge spawned -> its first
executed action. Violation: an executed action from a chunk stamped before that bridge started
(computed from the previous bridge's observations).

Each kill waits for chunks to be executed first, then a random 0..1 s more (kills land at
every phase of the chunk schedule). Prints one line per signal and one for all:
`<kind> restarts=<n> signal=<...> recovered=<n> recovery_s median=<x> max=<y> violations=<n>`,
writes every time to `--out` (default runs/restarts/), and exits 1 when a restart did not
recover within RECOVERY_BOUND_S or any violation was seen.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

REPO = Path(__file__).resolve().parents[1]
DEFAULT_NODE = Path(os.environ.get("MTDP_NODE_BIN", REPO / "target" / "release" / "mtdp_node"))
PARAMS = "config/pusht_lowdim_mtdp_i.yaml"
NUM_INFERENCE_STEPS = 10

# A restart must have the loop executing chunks of the new process within this many seconds of
# spawning it. What it has to cover: node start-up (checkpoint load, a few hundred ms for the
# debug build) or bridge start-up (Python imports, PushT env, ~1 s), DDS discovery on loopback
# (well under 1 s), the bridge's reset call (at most reset_timeout_s = 2 s), To = 2
# observation steps (0.2 s) and one inference; 10 s leaves headroom on a loaded 2-core host.
RECOVERY_BOUND_S = 10.0
# a killed process that has not exited after this long is SIGKILLed (and counted unclean)
EXIT_TIMEOUT_S = 10.0
# extra random wait after chunks are executed, before each kill
MAX_DWELL_S = 1.0
# the bridge of --restart bridge: one short episode per process (killed mid-episode)
BRIDGE_STEPS = 60
SIGNALS = {"term": signal.SIGTERM, "kill": signal.SIGKILL}


def bridge_python() -> str:
    venv = REPO / ".venv" / "bin" / "python"
    return os.environ.get("MTDP_PYTHON") or (str(venv) if venv.exists() else sys.executable)


def unique_domain(offset: int = 0) -> int:
    """A ROS domain id of this run (2..99: below the ranges the other tests and demo.sh use)."""
    return 2 + (os.getpid() * 11 + offset * 37 + time.time_ns() // 1_000_000_000) % 98


def signal_plan(which: str, n: int) -> list[str]:
    names = ["term", "kill"] if which == "both" else [which]
    return [names[i % len(names)] for i in range(n)]


class Proc:
    """A child in a process group of its own, its output to a log file."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log_path: Path) -> None:
        self.name = name
        self.log_path = log_path
        self._log: IO[bytes] = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        self._log.write(f"---- {name}: {' '.join(cmd)}\n".encode())
        self._log.flush()
        self.spawn_ns = time.time_ns()
        self.p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                  start_new_session=True)

    def alive(self) -> bool:
        return self.p.poll() is None

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def kill(self, sig: int) -> tuple[int | None, float, bool]:
        """Send `sig` to the group; (exit status, seconds to exit, whether SIGKILL had to follow
        after EXIT_TIMEOUT_S)."""
        t0 = time.monotonic()
        self._signal(sig)
        escalated = False
        try:
            self.p.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            escalated = True
            self._signal(signal.SIGKILL)
            self.p.wait(timeout=EXIT_TIMEOUT_S)
        self._signal(signal.SIGKILL)  # anything left in the group
        return self.p.returncode, time.monotonic() - t0, escalated

    def stop(self) -> None:
        if self.alive():
            self._signal(signal.SIGKILL)
            try:
                self.p.wait(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass
        self._log.close()

    def log_tail(self, n: int = 2000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""


class TraceTail:
    """The complete lines appended to a `run --trace` file since the last poll."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._pos = 0
        self._buf = b""

    def poll(self) -> list[dict[str, Any]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._pos)
                data = f.read()
                self._pos = f.tell()
        except FileNotFoundError:
            return []
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        return [json.loads(x) for x in lines if x.strip()]


@dataclass
class Restart:
    index: int
    signal: str
    kill_ns: int = 0
    exit_status: int | None = None
    exit_s: float = 0.0
    escalated: bool = False
    ended_before_kill: bool = False
    spawn_ns: int = 0
    tag: str = ""
    recovery_s: float | None = None
    recovered: bool = False
    first_chunk_stamp_ns: int | None = None
    # points of chunks from before the restart executed after it, before the first new chunk
    # (the rest of the last old chunk running out: expected, not a violation)
    old_points_before_recovery: int = 0
    # of those, points of an old chunk stamped after the spawn (a chained chunk is stamped on its
    # boundary, up to the inference lead ahead of its publication): told apart by frame_id
    old_stamped_after_spawn: int = 0
    held_before_recovery: int = 0
    violations: int = 0
    violation_lines: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class KindResult:
    kind: str
    signal: str
    domain: int
    node: str
    bound_s: float = RECOVERY_BOUND_S
    restarts: list[Restart] = field(default_factory=list)
    setup_s: float | None = None
    wall_s: float = 0.0
    error: str | None = None
    # what the bridges logged about chunks they did not execute (their `--trace` has no line for them)
    bridge_log: dict[str, int] = field(default_factory=dict)

    def ok(self) -> bool:
        return self.error is None and all(r.recovered and r.violations == 0 for r in self.restarts)

    def summary_lines(self) -> list[str]:
        groups = [(self.signal, self.restarts)]
        if self.signal == "both":
            groups += [(s, [r for r in self.restarts if r.signal == s]) for s in ("term", "kill")]
        return [f"{self.kind} {summary_line(s, rs)}" for s, rs in groups]

    def details_line(self) -> str:
        rs = self.restarts
        statuses: dict[str, list[int | None]] = {}
        for r in rs:
            statuses.setdefault(r.signal, [])
            if r.exit_status not in statuses[r.signal]:
                statuses[r.signal].append(r.exit_status)
        exit_max = max((r.exit_s for r in rs), default=0.0)
        return (f"{self.kind} details: exit_statuses={statuses} exit_s_max={exit_max:.3f} "
                f"escalated={sum(r.escalated for r in rs)} ended_before_kill={sum(r.ended_before_kill for r in rs)} "
                f"held_before_recovery={sum(r.held_before_recovery for r in rs)} "
                f"old_points_before_recovery={sum(r.old_points_before_recovery for r in rs)} "
                f"old_stamped_after_spawn={sum(r.old_stamped_after_spawn for r in rs)} bridge_log={self.bridge_log} "
                f"setup_s={self.setup_s if self.setup_s is None else round(self.setup_s, 3)} wall_s={self.wall_s:.1f}")


BRIDGE_LOG_PATTERNS = {
    "stale_ignored": "ignored action chunk stamped before this episode",
    "old_ignored": "ignored action chunk with stamp",
    "rejected": "rejected action chunk",
    "reset_no_reply": "no reply within",
}


def count_bridge_log(path: Path) -> dict[str, int]:
    text = path.read_text(errors="replace") if path.exists() else ""
    return {k: text.count(v) for k, v in BRIDGE_LOG_PATTERNS.items()}


def summary_line(sig: str, restarts: list[Restart]) -> str:
    times = [r.recovery_s for r in restarts if r.recovered and r.recovery_s is not None]
    med = f"{statistics.median(times):.3f}" if times else "nan"
    mx = f"{max(times):.3f}" if times else "nan"
    return (f"restarts={len(restarts)} signal={sig} recovered={len(times)} recovery_s median={med} max={mx} "
            f"violations={sum(r.violations for r in restarts)}")


def _ros_env(domain: int) -> dict[str, str]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_LOCALHOST_ONLY="1")
    env.pop("CYCLONEDDS_URI", None)  # the bridge's loopback-only discovery
    return env


def _node_cmd(node: Path, tag: str) -> list[str]:
    return [str(node), "--ros-args", "--params-file", PARAMS, "-p", f"num_inference_steps:={NUM_INFERENCE_STEPS}",
            "-p", f"action_frame_id:={tag}"]


def _bridge_cmd(trace: Path, out: Path, episodes: int, max_steps: int) -> list[str]:
    return [bridge_python(), "-m", "sim_bridge_py", "run", "--task", "pusht", "--episodes", str(episodes),
            "--max-steps", str(max_steps), "--trace", str(trace), "--out", str(out),
            "--wait-for-node", str(RECOVERY_BOUND_S)]


def _executed(line: dict[str, Any]) -> bool:
    return not line["held"] and line["chunk_stamp_ns"] is not None


def _log(verbose: bool, msg: str) -> None:
    if verbose:
        print(msg, file=sys.stderr, flush=True)


# ---- node restarts -----------------------------------------------------------------------------


class _NodeJudge:
    """Assigns each trace line to the restart in force at its wall time and judges it."""

    def __init__(self) -> None:
        self.restarts: list[Restart] = []
        self.initial_tag = ""

    def feed(self, line: dict[str, Any]) -> None:
        r = next((x for x in reversed(self.restarts) if x.spawn_ns <= line["wall_ns"]), None)
        if r is None or (not _executed(line) and r.recovered):
            return
        if not r.recovered:
            if not _executed(line):
                r.held_before_recovery += 1
            elif line["chunk_frame_id"] == r.tag:
                r.recovered = True
                r.recovery_s = (line["wall_ns"] - r.spawn_ns) * 1e-9
                r.first_chunk_stamp_ns = line["chunk_stamp_ns"]
                if line["chunk_stamp_ns"] <= r.spawn_ns:  # cannot happen: the clock is the wall clock
                    self._violate(r, line)
            else:
                r.old_points_before_recovery += 1
                r.old_stamped_after_spawn += int(line["chunk_stamp_ns"] > r.spawn_ns)
            return
        if line["chunk_stamp_ns"] < r.spawn_ns or line["chunk_frame_id"] != r.tag:
            self._violate(r, line)

    @staticmethod
    def _violate(r: Restart, line: dict[str, Any]) -> None:
        r.violations += 1
        if len(r.violation_lines) < 5:
            r.violation_lines.append(line)


def run_node_restarts(n: int, which: str = "both", node: Path = DEFAULT_NODE, out: Path = REPO / "runs" / "restarts",
                      seed: int = 0, verbose: bool = False) -> KindResult:
    """`n` node restarts under one running bridge."""
    out.mkdir(parents=True, exist_ok=True)
    domain = unique_domain(1)
    env = _ros_env(domain)
    res = KindResult(kind="node", signal=which, domain=domain, node=str(node))
    for name in ("node_restarts_node.log", "node_restarts_bridge.log"):
        (out / name).unlink(missing_ok=True)
    rng = random.Random(seed)
    trace_path = out / "node_restarts_trace.jsonl"
    trace = TraceTail(trace_path)
    judge = _NodeJudge()
    t_start = time.monotonic()
    node_proc = Proc("node0", _node_cmd(node, "n0"), env, out / "node_restarts_node.log")
    nodes = [node_proc]
    # a long run in real time (episodes end on success; each starts with the reset call)
    bridge = Proc("bridge", _bridge_cmd(trace_path, out / "node_restarts_bridge_out", 1_000_000, 100_000), env,
                  out / "node_restarts_bridge.log")

    def pump(until: float, stop_when: Any = None) -> bool:
        """Feed trace lines to the judge until `stop_when(line)` or monotonic `until`."""
        while True:
            for line in trace.poll():
                judge.feed(line)
                if stop_when is not None and stop_when(line):
                    return True
            if time.monotonic() >= until:
                return False
            if not bridge.alive():
                raise RuntimeError(f"the bridge exited ({bridge.p.returncode}): {bridge.log_tail()}")
            time.sleep(0.02)

    def new_chunk_of(tag: str) -> Any:
        return lambda line: _executed(line) and line["chunk_frame_id"] == tag

    try:
        if not pump(time.monotonic() + 3 * RECOVERY_BOUND_S, new_chunk_of("n0")):
            raise RuntimeError(f"no chunk of the first node executed: {bridge.log_tail()} {node_proc.log_tail()}")
        res.setup_s = time.monotonic() - t_start
        for i, sig in enumerate(signal_plan(which, n), start=1):
            pump(time.monotonic() + rng.uniform(0.0, MAX_DWELL_S))
            r = Restart(index=i, signal=sig, tag=f"n{i}")
            r.kill_ns = time.time_ns()
            r.exit_status, r.exit_s, r.escalated = node_proc.kill(SIGNALS[sig])
            node_proc.stop()
            node_proc = Proc(f"node{i}", _node_cmd(node, r.tag), env, out / "node_restarts_node.log")
            r.spawn_ns = node_proc.spawn_ns
            judge.restarts.append(r)
            res.restarts.append(r)
            nodes.append(node_proc)
            deadline = time.monotonic() + RECOVERY_BOUND_S
            if not pump(deadline, new_chunk_of(r.tag)):
                r.recovered = False
                # give it one more bound before the next restart, so that one kills a working node
                pump(time.monotonic() + RECOVERY_BOUND_S, new_chunk_of(r.tag))
            elif r.recovery_s is not None and r.recovery_s > RECOVERY_BOUND_S:
                r.recovered = False
            _log(verbose, f"node restart {i} ({sig}): recovery {r.recovery_s} s, exit {r.exit_status} "
                          f"in {r.exit_s:.3f} s, violations {r.violations}")
        # keep judging the last incarnation for a while
        pump(time.monotonic() + 1.0)
        r_term, _, _ = bridge.kill(signal.SIGTERM)
        for line in trace.poll():
            judge.feed(line)
        if r_term != 128 + signal.SIGTERM:
            res.error = f"the bridge did not exit cleanly on SIGTERM (status {r_term}): {bridge.log_tail()}"
    except RuntimeError as e:
        res.error = str(e)
    finally:
        bridge.stop()
        for p in nodes:
            p.stop()
        res.wall_s = time.monotonic() - t_start
        res.bridge_log = count_bridge_log(out / "node_restarts_bridge.log")
    return res


# ---- bridge restarts ---------------------------------------------------------------------------


def run_bridge_restarts(n: int, which: str = "both", node: Path = DEFAULT_NODE,
                        out: Path = REPO / "runs" / "restarts", seed: int = 0, verbose: bool = False) -> KindResult:
    """`n` bridge restarts (each killed mid-episode) under one running node."""
    out.mkdir(parents=True, exist_ok=True)
    domain = unique_domain(2)
    env = _ros_env(domain)
    res = KindResult(kind="bridge", signal=which, domain=domain, node=str(node))
    for name in ("bridge_restarts_node.log", "bridge_restarts_bridge.log"):
        (out / name).unlink(missing_ok=True)
    rng = random.Random(seed)
    t_start = time.monotonic()
    node_proc = Proc("node", _node_cmd(node, "n0"), env, out / "bridge_restarts_node.log")
    bridges: list[Proc] = []

    def start_bridge(i: int) -> tuple[Proc, TraceTail]:
        trace_path = out / "bridge_restarts_traces" / f"bridge{i:03d}.jsonl"
        trace_path.parent.mkdir(parents=True, exist_ok=True)
        trace_path.unlink(missing_ok=True)
        b = Proc(f"bridge{i}", _bridge_cmd(trace_path, out / "bridge_restarts_out", 1, BRIDGE_STEPS), env,
                 out / "bridge_restarts_bridge.log")
        bridges.append(b)
        return b, TraceTail(trace_path)

    def judge(r: Restart | None, b: Proc, lines: list[dict[str, Any]]) -> bool:
        """Judge `lines` of bridge `b` (restart `r`); True once it has executed a chunk."""
        got = False
        for line in lines:
            if not _executed(line):
                if r is not None and not r.recovered:
                    r.held_before_recovery += 1
                continue
            got = True
            if r is None:
                continue
            if not r.recovered:
                r.recovered = True
                r.recovery_s = (line["wall_ns"] - b.spawn_ns) * 1e-9
                r.first_chunk_stamp_ns = line["chunk_stamp_ns"]
            if line["chunk_stamp_ns"] < b.spawn_ns or line["chunk_frame_id"] != "n0":
                r.violations += 1
                if len(r.violation_lines) < 5:
                    r.violation_lines.append(line)
        return got

    def pump(r: Restart | None, b: Proc, tail: TraceTail, until: float, stop_on_chunk: bool) -> bool:
        while True:
            if judge(r, b, tail.poll()) and stop_on_chunk:
                return True
            if time.monotonic() >= until or not b.alive():
                judge(r, b, tail.poll())
                return False
            if not node_proc.alive():
                raise RuntimeError(f"the node exited ({node_proc.p.returncode}): {node_proc.log_tail()}")
            time.sleep(0.02)

    try:
        # warm-up bridge (not counted): the node is discovered and running
        b, tail = start_bridge(0)
        if not pump(None, b, tail, time.monotonic() + 3 * RECOVERY_BOUND_S, True):
            raise RuntimeError(f"the first bridge executed no chunk: {b.log_tail()} {node_proc.log_tail()}")
        res.setup_s = time.monotonic() - t_start
        for i, sig in enumerate(signal_plan(which, n), start=1):
            pump(None, b, tail, time.monotonic() + rng.uniform(0.0, MAX_DWELL_S), False)
            r = Restart(index=i, signal=sig)
            res.restarts.append(r)
            r.ended_before_kill = not b.alive()
            r.kill_ns = time.time_ns()
            r.exit_status, r.exit_s, r.escalated = b.kill(SIGNALS[sig])
            b.stop()
            b, tail = start_bridge(i)
            r.spawn_ns = b.spawn_ns
            r.tag = f"bridge{i}"
            pump(r, b, tail, time.monotonic() + RECOVERY_BOUND_S, True)
            if r.recovery_s is None or r.recovery_s > RECOVERY_BOUND_S:
                r.recovered = False
            _log(verbose, f"bridge restart {i} ({sig}): recovery {r.recovery_s} s, previous exit {r.exit_status} "
                          f"in {r.exit_s:.3f} s, violations {r.violations}")
        b.kill(signal.SIGTERM)
    except RuntimeError as e:
        res.error = str(e)
    finally:
        for p in bridges:
            p.stop()
        node_proc.stop()
        res.wall_s = time.monotonic() - t_start
        res.bridge_log = count_bridge_log(out / "bridge_restarts_bridge.log")
    return res


def write_result(res: KindResult, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"restarts_{res.kind}_{res.signal}.json"
    times = [r.recovery_s for r in res.restarts if r.recovered and r.recovery_s is not None]
    payload = {"summary": res.summary_lines(), "ok": res.ok(), "recovery_s": times, **asdict(res)}
    path.write_text(json.dumps(payload, indent=2))
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--restart", choices=["node", "bridge"], required=True, help="which side is restarted")
    ap.add_argument("--signal", choices=["term", "kill", "both"], default="both", help="both: alternate")
    ap.add_argument("--n", type=int, default=100, help="number of restarts")
    ap.add_argument("--node", type=Path, default=DEFAULT_NODE, help="the mtdp_node binary")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "restarts")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random waits before kills")
    ap.add_argument("-v", "--verbose", action="store_true", help="a line per restart on stderr")
    args = ap.parse_args(argv)
    if not args.node.exists():
        print(f"{args.node} is missing (build it, or pass --node / set MTDP_NODE_BIN)", file=sys.stderr)
        return 2
    run = run_node_restarts if args.restart == "node" else run_bridge_restarts
    res = run(args.n, args.signal, node=args.node, out=args.out, seed=args.seed, verbose=args.verbose)
    path = write_result(res, args.out)
    for line in res.summary_lines():
        print(line)
    print(res.details_line())
    if res.error:
        print(f"error: {res.error}", file=sys.stderr)
    late = [r.index for r in res.restarts if not r.recovered]
    if late:
        print(f"not recovered within {RECOVERY_BOUND_S} s: restarts {late}", file=sys.stderr)
    print(f"wrote {path} ({res.wall_s:.1f} s)")
    return 0 if res.ok() else 1


if __name__ == "__main__":
    sys.exit(main())
