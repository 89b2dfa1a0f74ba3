"""The evaluation loop shared by `run` (policy node over DDS), `--policy zero` and `expert-eval`."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from . import termination
from .arrays import FloatArray, ImageArray
from .chunk import ChunkExecutor
from .config import TaskConfig
from .envs.base import Observation, SimEnv
from .transport.base import ImageData, JointStateData, Transport

log = logging.getLogger("sim_bridge")


class Policy(Protocol):
    name: str

    def begin_episode(self, env: SimEnv, seed: int, episode: int) -> None: ...

    def act(self, env: SimEnv, obs: Observation, stamp_ns: int) -> FloatArray | None:
        """The action for this control step, or None to hold still."""
        ...

    def end_episode(self) -> dict[str, Any]: ...


class ZeroPolicy:
    """Zero-motion baseline: always hold still."""

    name = "zero"

    def begin_episode(self, env: SimEnv, seed: int, episode: int) -> None:
        pass

    def act(self, env: SimEnv, obs: Observation, stamp_ns: int) -> FloatArray | None:
        return None

    def end_episode(self) -> dict[str, Any]:
        return {}


class Clock:
    """Wall time (`time.time_ns`) or simulated time (control steps, monotone across episodes)."""

    def __init__(self, sim_time: bool, period_ns: int, start_ns: int = 1_000_000_000) -> None:
        self.sim_time = sim_time
        self.period_ns = period_ns
        self._sim_ns = start_ns

    def now_ns(self) -> int:
        return self._sim_ns if self.sim_time else time.time_ns()

    def advance(self) -> None:
        self._sim_ns += self.period_ns


class NodePolicy:
    """Publishes cameras + state, executes action chunks received from the policy node."""

    name = "node"

    def __init__(
        self,
        transport: Transport,
        cfg: TaskConfig,
        env: SimEnv,
        clock: Clock,
        lockstep_timeout_s: float = 0.0,
        reset_service: bool = True,
        lockstep_from_step: int = 0,
    ) -> None:
        """`lockstep_timeout_s` > 0: from step `lockstep_from_step` of each episode on (the
        policy's n_obs_steps - 1: the first step the node can compute a chunk at), wait up to
        that long (wall time) for a chunk covering the step before stepping."""
        self.transport = transport
        self.cfg = cfg
        self.clock = clock
        self.lockstep_timeout_s = lockstep_timeout_s
        self.lockstep_from_step = lockstep_from_step
        self.step = 0
        self.lockstep_timeouts = 0
        pub_qos = cfg.qos.publish
        topics = cfg.ros_topics
        self.image_pubs = {c: transport.publisher(cfg.image_topic(c), "image", pub_qos) for c in env.camera_names}
        self.state_pub = transport.publisher(topics.state, "joint_state", pub_qos)
        self.clock_pub = transport.publisher(topics.clock, "clock", pub_qos) if clock.sim_time else None
        self.chunk_sub = transport.subscription(topics.action_chunk, "trajectory", cfg.qos.action_chunk)
        self.reset_client = transport.trigger_client(topics.reset_service) if reset_service else None
        self.executor = ChunkExecutor(env.action_names, env.validate_action, period_ns=clock.period_ns, logger=log)
        self.reset_results: list[str] = []
        self.min_stamp_ns = 0
        self.stale_chunks = 0

    def call_reset(self) -> str:
        if self.reset_client is None:
            return "disabled"
        timeout = self.cfg.reset_timeout_s
        res = self.reset_client.call(timeout)
        if res is None:
            log.warning("reset service %s: no reply within %.1fs (node not running?)",
                        self.cfg.ros_topics.reset_service, timeout)
            return "no_reply"
        if not res.success:
            log.warning("reset service answered success=false: %s", res.message)
            return "failed"
        log.info("reset service: %s", res.message or "ok")
        return "ok"

    def begin_episode(self, env: SimEnv, seed: int, episode: int) -> None:
        self.reset_results.append(self.call_reset())
        self.chunk_sub.take()  # drop chunks computed for the previous episode
        self.executor.reset()
        # chunks still in flight from the previous episode are stamped before this one started
        self.min_stamp_ns = self.clock.now_ns() - self.clock.period_ns
        self.stale_chunks = 0
        self.step = 0
        self.lockstep_timeouts = 0
        self._stats0 = asdict(self.executor.stats)

    def publish(self, env: SimEnv, obs: Observation, stamp_ns: int) -> None:
        for cam, pub in self.image_pubs.items():
            pub.publish(ImageData(stamp_ns=stamp_ns, frame_id=cam, image=obs.images[cam]))
        self.state_pub.publish(
            JointStateData(stamp_ns=stamp_ns, names=env.state_names, position=np.asarray(obs.state, np.float64))
        )
        # the clock last: a node woken by the new time finds this step's observations in
        if self.clock_pub is not None:
            self.clock_pub.publish(stamp_ns)

    def _drain(self) -> None:
        for msg in self.chunk_sub.take():
            if msg.stamp_ns < self.min_stamp_ns:
                self.stale_chunks += 1
                log.info("ignored action chunk stamped before this episode (%d < %d)", msg.stamp_ns,
                         self.min_stamp_ns)
                continue
            self.executor.submit(msg)

    def act(self, env: SimEnv, obs: Observation, stamp_ns: int) -> FloatArray | None:
        self.publish(env, obs, stamp_ns)
        self._drain()
        wait = self.lockstep_timeout_s > 0 and self.step >= self.lockstep_from_step
        self.step += 1
        if wait and not self.executor.has_action_at(stamp_ns):
            deadline = time.monotonic() + self.lockstep_timeout_s
            while not self.executor.has_action_at(stamp_ns):
                if time.monotonic() >= deadline:
                    self.lockstep_timeouts += 1
                    break
                time.sleep(0.0005)
                self._drain()
        return self.executor.action_at(stamp_ns)

    def executed_chunk(self) -> tuple[int, str] | None:
        """(header stamp ns, frame_id) of the chunk the last `act` action came from; None: held."""
        return self.executor.last_executed

    def end_episode(self) -> dict[str, Any]:
        s = asdict(self.executor.stats)
        d = {k: s[k] - self._stats0[k] for k in s if isinstance(s[k], int)}
        d["reset"] = self.reset_results[-1] if self.reset_results else ""
        d["stale_chunks"] = self.stale_chunks
        if self.lockstep_timeout_s > 0:
            d["lockstep_timeouts"] = self.lockstep_timeouts
        return d


class StepTrace:
    """`run --trace FILE`: one JSON line per control step, flushed at once (a killed bridge leaves
    every step it ran): `wall_ns` (`time.time_ns()` once the step's action is chosen), `stamp_ns`
    (the step's stamp), `episode`, `step` (index in the episode), `held` (no action: hold still),
    `chunk_stamp_ns` / `chunk_frame_id` (header of the chunk the executed action came from, or
    null), `action` (the action executed, null when held)."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f: IO[str] | None = open(path, "w")  # noqa: SIM115 - closed by close()

    def record(self, stamp_ns: int, episode: int, step: int, action: FloatArray | None,
               chunk: tuple[int, str] | None) -> None:
        if self._f is None:
            return
        line = {"wall_ns": time.time_ns(), "stamp_ns": stamp_ns, "episode": episode, "step": step,
                "held": action is None, "chunk_stamp_ns": chunk[0] if chunk else None,
                "chunk_frame_id": chunk[1] if chunk else None,
                "action": None if action is None else [float(v) for v in action]}
        self._f.write(json.dumps(line) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    steps: int
    success: bool
    max_reward: float
    max_coverage: float | None
    wall_s: float
    held_steps: int
    extra: dict[str, Any] = field(default_factory=dict)


def run_episode(
    env: SimEnv,
    policy: Policy,
    seed: int,
    episode: int,
    max_steps: int,
    clock: Clock | None = None,
    pace: float = 0.0,
    frames: list[ImageArray] | None = None,
    recorder: Any = None,
    trace: StepTrace | None = None,
) -> EpisodeResult:
    """One episode; `pace` = real-time factor for sleeping between steps (0: as fast as possible);
    `trace`: a line per step (the executed chunk from the policy's `executed_chunk()`, if any)."""
    period_s = 1.0 / env.control_rate_hz
    clock = clock or Clock(sim_time=True, period_ns=int(round(period_s * 1e9)))
    t_start = time.monotonic()
    obs = env.reset(seed)
    policy.begin_episode(env, seed, episode)
    if recorder is not None:
        recorder.begin(env, seed)
    max_reward, max_cov, success, held = 0.0, None, False, 0
    cov0 = getattr(env, "last_coverage", None)
    if cov0 is not None:
        max_cov = float(cov0)
    if frames is not None:
        frames.append(env.render_frame())
    next_tick = time.monotonic()
    steps = 0
    for _ in range(max_steps):
        termination.check()
        stamp = clock.now_ns()
        action = policy.act(env, obs, stamp)
        if trace is not None:
            source = getattr(policy, "executed_chunk", None)
            chunk = source() if source is not None and action is not None else None
            trace.record(stamp, episode, steps, action, chunk)
        if action is None:
            action = env.hold_action()
            held += 1
        if recorder is not None:
            recorder.record(env, obs, action)
        res = env.step(action)
        steps += 1
        obs = res.obs
        max_reward = max(max_reward, res.reward)
        if "coverage" in res.info:
            max_cov = max(max_cov or 0.0, res.info["coverage"])
        if frames is not None:
            frames.append(env.render_frame())
        clock.advance()
        if res.success:
            success = True
            break
        if pace > 0:
            next_tick += period_s / pace
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()
    extra = policy.end_episode()
    if recorder is not None:
        recorder.end(success)
    return EpisodeResult(
        episode=episode,
        seed=seed,
        steps=steps,
        success=success,
        max_reward=float(max_reward),
        max_coverage=max_cov,
        wall_s=time.monotonic() - t_start,
        held_steps=held,
        extra=extra,
    )


def summarize(results: list[EpisodeResult]) -> dict[str, Any]:
    n = len(results)
    out: dict[str, Any] = {
        "n_episodes": n,
        "success_rate": float(np.mean([r.success for r in results])) if n else 0.0,
        "mean_max_reward": float(np.mean([r.max_reward for r in results])) if n else 0.0,
        "mean_steps": float(np.mean([r.steps for r in results])) if n else 0.0,
        "mean_wall_s": float(np.mean([r.wall_s for r in results])) if n else 0.0,
    }
    covs = [r.max_coverage for r in results if r.max_coverage is not None]
    if covs:
        out["mean_max_coverage"] = float(np.mean(covs))
    return out


def format_table(task: str, policy: str, results: list[EpisodeResult]) -> str:
    lines = [f"task={task} policy={policy}", f"{'ep':>4} {'seed':>7} {'steps':>5} {'succ':>4} {'max_rew':>7} "
             f"{'max_cov':>7} {'held':>5} {'wall_s':>7}"]
    for r in results:
        cov = f"{r.max_coverage:7.3f}" if r.max_coverage is not None else f"{'-':>7}"
        lines.append(f"{r.episode:>4} {r.seed:>7} {r.steps:>5} {int(r.success):>4} {r.max_reward:7.3f} {cov} "
                     f"{r.held_steps:>5} {r.wall_s:7.2f}")
    s = summarize(results)
    cov = f" mean_max_coverage={s['mean_max_coverage']:.3f}" if "mean_max_coverage" in s else ""
    lines.append(f"success_rate={s['success_rate']:.3f} ({sum(r.success for r in results)}/{len(results)}) "
                 f"mean_max_reward={s['mean_max_reward']:.3f}{cov} mean_wall_s={s['mean_wall_s']:.2f}")
    return "\n".join(lines)


def write_results(path: Path, task: str, policy: str, results: list[EpisodeResult], meta: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"task": task, "policy": policy, "summary": summarize(results), "meta": meta,
               "episodes": [asdict(r) for r in results]}
    path.write_text(json.dumps(payload, indent=2))


def write_video(path: Path, frames: list[ImageArray], fps: float) -> Path:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames).astype(np.uint8)
    if path.suffix == ".mp4":
        try:
            # imageio's stubs ask for a list of frames; it takes a (T, H, W, 3) array as well
            imageio.mimsave(str(path), stack, fps=fps, macro_block_size=1)  # type: ignore[call-overload]
            return path
        except Exception as e:  # noqa: BLE001 - no ffmpeg backend: fall back to GIF
            log.warning("mp4 writing failed (%s); writing a GIF instead", e)
            path = path.with_suffix(".gif")
    imageio.mimsave(str(path), stack, duration=1.0 / fps, loop=0)  # type: ignore[call-overload]  # as above
    return path
