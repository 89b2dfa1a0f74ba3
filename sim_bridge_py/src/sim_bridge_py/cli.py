"""Command line: `python -m sim_bridge_py {run,expert-eval,collect,show-config,call-reset,listen}`."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from . import termination
from .arrays import ImageArray
from .bridge import (
    Clock,
    NodePolicy,
    Policy,
    StepTrace,
    ZeroPolicy,
    format_table,
    run_episode,
    write_results,
    write_video,
)
from .config import TASK_NAMES, ConfigError, RosNames, TaskConfig, load_config, make_env
from .envs.base import SimEnv

log = logging.getLogger("sim_bridge")


def _parse_episode_list(text: str | None, n: int) -> set[int]:
    if text is None:
        return set()
    if text == "all":
        return set(range(n))
    return {int(x) for x in text.split(",") if x.strip()}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--config", help="task YAML (default: config/sim/<task>.yaml when present)")
    p.add_argument("--episodes", type=int, default=None, help="number of episodes (default: config eval.n_episodes)")
    p.add_argument("--seed", type=int, default=None, help="first seed (default: config eval.start_seed = 100000)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--out", default=None, help="output directory for results.json / videos")
    p.add_argument("--video", nargs="?", const="0", default=None,
                   help="write rollout videos of these episodes (comma list, 'all'; default with flag: 0)")
    p.add_argument("--video-format", choices=["gif", "mp4"], default="mp4")
    p.add_argument("-v", "--verbose", action="store_true")


@dataclass(frozen=True)
class EvalOptions:
    """The evaluation flags of `run` and `expert-eval` (their defaults are the parser's)."""

    episodes: int | None  # None: the config's eval.n_episodes
    seed: int | None  # None: the config's eval.start_seed
    max_steps: int | None  # None (or 0): the config's max_steps
    out: Path | None
    video: str | None  # episodes to record: comma list or 'all'
    video_format: str

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> EvalOptions:
        return cls(episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                   out=Path(args.out) if args.out else None, video=args.video, video_format=args.video_format)


@dataclass(frozen=True)
class RunOptions:
    """The flags of `run` beyond the evaluation ones."""

    policy: str  # node | zero
    transport: str  # auto | cyclone | rclpy
    sim_time: bool
    speed: float
    lockstep_timeout: float
    lockstep: bool
    obs_steps: int
    wait_for_node: float
    no_reset: bool
    trace: Path | None
    names: RosNames

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunOptions:
        return cls(policy=args.policy, transport=args.transport, sim_time=args.sim_time, speed=args.speed,
                   lockstep_timeout=args.lockstep_timeout, lockstep=args.lockstep, obs_steps=args.obs_steps,
                   wait_for_node=args.wait_for_node, no_reset=args.no_reset,
                   trace=Path(args.trace) if args.trace else None,
                   names=RosNames(namespace=args.namespace, node_name=args.node_name))


def _evaluate(opts: EvalOptions, cfg: TaskConfig, policy: Policy, env: SimEnv, clock: Clock | None,
              pace: float, meta: dict[str, Any], trace: StepTrace | None = None) -> int:
    n = opts.episodes if opts.episodes is not None else cfg.eval.n_episodes
    start = opts.seed if opts.seed is not None else cfg.eval.start_seed
    max_steps = opts.max_steps or cfg.max_steps
    video_eps = _parse_episode_list(opts.video, n)
    out = opts.out
    results = []
    for ep in range(n):
        frames: list[ImageArray] | None = [] if ep in video_eps else None
        r = run_episode(env, policy, seed=start + ep, episode=ep, max_steps=max_steps, clock=clock, pace=pace,
                        frames=frames, trace=trace)
        results.append(r)
        cov = f" max_cov={r.max_coverage:.3f}" if r.max_coverage is not None else ""
        log.info("episode %d seed %d: success=%s steps=%d max_reward=%.3f%s held=%d (%.1fs)", ep, r.seed,
                 r.success, r.steps, r.max_reward, cov, r.held_steps, r.wall_s)
        if frames and out is not None:
            path = write_video(out / f"{cfg.task}_{policy.name}_ep{ep:03d}_seed{r.seed}.{opts.video_format}",
                               frames, fps=env.control_rate_hz)
            log.info("wrote %s", path)
    print(format_table(cfg.task, policy.name, results))
    if out is not None:
        meta = dict(meta, max_steps=max_steps, start_seed=start, control_rate_hz=env.control_rate_hz)
        write_results(out / f"{cfg.task}_{policy.name}_results.json", cfg.task, policy.name, results, meta)
        log.info("wrote %s", out / f"{cfg.task}_{policy.name}_results.json")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    opts, run = EvalOptions.from_args(args), RunOptions.from_args(args)
    cfg = load_config(args.task, args.config, names=run.names)
    if run.policy == "zero":
        env = make_env(cfg, images=opts.video is not None or cfg.task == "pusht")
        zero_trace = StepTrace(run.trace) if run.trace else None
        try:
            return _evaluate(opts, cfg, ZeroPolicy(), env, None, pace=0.0, meta={"transport": None},
                             trace=zero_trace)
        finally:
            if zero_trace is not None:
                zero_trace.close()
    from .transport import make_transport

    env = make_env(cfg, images=True)
    transport = make_transport(run.transport)
    period_ns = int(round(1e9 / env.control_rate_hz))
    sim_time, pace, timeout = run.sim_time, run.speed, run.lockstep_timeout
    if run.lockstep:
        # simulated time on /clock, no pacing, and wait for the chunk of every step
        sim_time, pace, timeout = True, 0.0, timeout if timeout > 0 else 5.0
    clock = Clock(sim_time=sim_time, period_ns=period_ns)
    policy = NodePolicy(transport, cfg, env, clock, lockstep_timeout_s=timeout,
                        reset_service=not run.no_reset, lockstep_from_step=max(run.obs_steps - 1, 0))
    topics = cfg.ros_topics
    log.info("transport %s; publishing %s + %s, listening on %s", transport.name,
             [cfg.image_topic(c) for c in env.camera_names], topics.state, topics.action_chunk)
    if run.wait_for_node > 0:
        deadline = time.monotonic() + run.wait_for_node
        while time.monotonic() < deadline and policy.chunk_sub.matched_count() == 0:
            time.sleep(0.05)
        log.info("action chunk writers matched: %d", policy.chunk_sub.matched_count())
    trace = StepTrace(run.trace) if run.trace else None
    try:
        return _evaluate(opts, cfg, policy, env, clock, pace=pace,
                         meta={"transport": transport.name, "sim_time": sim_time, "lockstep": run.lockstep},
                         trace=trace)
    finally:
        if trace is not None:
            trace.close()
        transport.close()


def cmd_expert_eval(args: argparse.Namespace) -> int:
    from .experts import make_expert

    opts = EvalOptions.from_args(args)
    cfg = load_config(args.task, args.config)
    env = make_env(cfg, images=opts.video is not None)
    expert = make_expert(cfg.task)
    return _evaluate(opts, cfg, expert, env, None, pace=0.0, meta={"expert": expert.name})


def cmd_collect(args: argparse.Namespace) -> int:
    from .collect import collect

    cfg = load_config(args.task, args.config)
    start = args.seed if args.seed is not None else cfg.collect.start_seed
    stats = collect(cfg, n_episodes=args.episodes, out=Path(args.out), start_seed=start,
                    max_attempts=args.max_attempts, max_steps=args.max_steps, images=not args.no_images)
    print(json.dumps(stats, indent=2))
    return 0 if stats["kept"] >= args.episodes else 1


def cmd_show_config(args: argparse.Namespace) -> int:
    """Print the effective configuration of a task (defaults, then the file) as YAML."""
    cfg = load_config(args.task, args.config)
    print(yaml.safe_dump(cfg.to_dict(), sort_keys=False, default_flow_style=None), end="")
    return 0


def cmd_call_reset(args: argparse.Namespace) -> int:
    from .transport import make_transport

    tr = make_transport(args.transport)
    client = tr.trigger_client(args.service)
    ok = client.wait_for_service(args.timeout)
    print(f"service {args.service}: {'available' if ok else 'not available'}")
    res = client.call(args.timeout) if ok else None
    print(f"reply: {res}")
    tr.close()
    return 0 if res is not None else 1


def cmd_listen(args: argparse.Namespace) -> int:
    """Print what arrives on a topic (diagnostics)."""
    from .transport import make_transport
    from .transport.base import QosSpec

    tr = make_transport(args.transport)
    sub = tr.subscription(args.topic, args.kind, QosSpec(reliable=False, depth=10))
    deadline = time.monotonic() + args.duration
    n = 0
    while time.monotonic() < deadline:
        for m in sub.take():
            n += 1
            if args.kind == "image":
                print(f"image stamp={m.stamp_ns} frame={m.frame_id} {m.encoding} shape={m.image.shape}")
            elif args.kind == "joint_state":
                values = dict(zip(m.names, np.round(m.position, 3).tolist(), strict=False))
                print(f"joint_state stamp={m.stamp_ns} {values}")
            elif args.kind == "trajectory":
                print(f"trajectory stamp={m.stamp_ns} names={m.joint_names} points={m.positions.shape}")
            else:
                print(f"clock {m}")
        time.sleep(0.01)
    print(f"{n} messages")
    tr.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge_py", description=__doc__)
    sp = ap.add_subparsers(dest="cmd", required=True)

    p = sp.add_parser("run", help="bridge a simulator to the policy node and evaluate")
    _common(p)
    p.add_argument("--policy", choices=["node", "zero"], default="node",
                   help="node: actions from the policy node over DDS; zero: hold still, no DDS")
    p.add_argument("--transport", choices=["auto", "cyclone", "rclpy"], default="auto")
    p.add_argument("--sim-time", action="store_true", help="stamp with simulated time and publish /clock")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor (0: as fast as possible)")
    p.add_argument("--lockstep-timeout", type=float, default=0.0,
                   help="wait up to this many seconds per step for a chunk covering the step (0: never wait)")
    p.add_argument("--namespace", default="/",
                   help="ROS namespace of the bridge and its policy node (relative topic names resolve under it; "
                        "run the node with -r __ns:=<the same>)")
    p.add_argument("--node-name", default="mtdp_node", help="the policy node's name (its ~/action_chunk, ~/reset)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time (publish /clock; run the node with use_sim_time:=true), no pacing, and "
                        "step only once the chunk for the step is in (wait up to --lockstep-timeout, default 5 s): "
                        "an evaluation as fast as inference allows, on the schedule of real time")
    p.add_argument("--obs-steps", type=int, default=2,
                   help="the policy's n_obs_steps: lockstep waits from step n_obs_steps - 1 of an episode on")
    p.add_argument("--wait-for-node", type=float, default=0.0, help="wait up to N s for a chunk writer first")
    p.add_argument("--no-reset", action="store_true", help="do not call the node's reset service")
    p.add_argument("--trace", default=None, metavar="FILE",
                   help="JSON lines, one per control step: wall_ns, stamp_ns, episode, step, held, chunk_stamp_ns "
                        "and chunk_frame_id of the executed action's chunk (null when held), action (null when held)")
    p.set_defaults(func=cmd_run)

    p = sp.add_parser("expert-eval", help="success rate of the scripted expert (no DDS)")
    _common(p)
    p.set_defaults(func=cmd_expert_eval)

    p = sp.add_parser("collect", help="record successful expert demonstrations")
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--config")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes to keep")
    p.add_argument("--out", required=True, help="PushT: .zarr directory; robosuite: .hdf5 file")
    p.add_argument("--seed", type=int, default=None, help="first seed (default: config collect.start_seed = 0)")
    p.add_argument("--max-attempts", type=int, default=None, help="give up after this many episodes")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--no-images", action="store_true", help="robosuite: low-dim obs only (much faster)")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_collect)

    p = sp.add_parser("show-config", help="print the effective configuration of a task (YAML)")
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--config", help="task YAML (default: config/sim/<task>.yaml when present)")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_show_config)

    p = sp.add_parser("call-reset", help="call a std_srvs/Trigger service once (diagnostics)")
    p.add_argument("--service", default="/mtdp_node/reset")
    p.add_argument("--timeout", type=float, default=5.0)
    p.add_argument("--transport", choices=["auto", "cyclone", "rclpy"], default="auto")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_call_reset)

    p = sp.add_parser("listen", help="print messages arriving on a topic (diagnostics)")
    p.add_argument("--topic", required=True)
    p.add_argument("--kind", choices=["image", "joint_state", "trajectory", "clock"], required=True)
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--transport", choices=["auto", "cyclone", "rclpy"], default="auto")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_listen)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for noisy in ("robosuite", "OpenGL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    # SIGTERM: stop at once, unwinding (trace flushed, transport closed); exit status 128 + 15
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, termination.on_sigterm) if in_main else None
    try:
        status = int(args.func(args))
        # a SIGTERM whose raise a C callback dropped, after the last step's check
        termination.check()
        return status
    except (NotImplementedError, ConfigError) as e:
        log.error("%s", e)
        return 2
    except termination.Terminated as e:
        log.warning("terminated (%s): stopped cleanly", e)
        return termination.EXIT_STATUS
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)
            termination.clear()
