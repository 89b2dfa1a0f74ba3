"""Record expert demonstrations.

* PushT: diffusion_policy's replay-buffer zarr (v2): `data/img` (N, 96, 96, 3) uint8, `data/state` (N, 5)
  float32 [agent_x, agent_y, block_x, block_y, block_angle], `data/keypoint` (N, 9, 2) float32,
  `data/action` (N, 2) float32, `meta/episode_ends` (E,) int64 (cumulative).
* robosuite: robomimic HDF5: `data/demo_<i>/{obs/<key>, actions, rewards, dones, states}`, demo attr
  `num_samples`, `data.attrs["env_args"]` (JSON), `data.attrs["total"]`, `mask/train`, `mask/valid`.

Only successful episodes are kept.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from .arrays import AnyArray, FloatArray
from .bridge import run_episode
from .config import TaskConfig, make_env
from .envs.base import Observation, SimEnv

log = logging.getLogger("sim_bridge.collect")


class EpisodeBuffer:
    """Collects per-step arrays of one episode; `record` is called before each env.step."""

    def __init__(self) -> None:
        self.steps: list[dict[str, AnyArray]] = []
        self.rewards: list[float] = []
        self.seed = 0

    def begin(self, env: SimEnv, seed: int) -> None:
        self.steps = []
        self.seed = seed

    def record(self, env: SimEnv, obs: Observation, action: FloatArray) -> None:
        item: dict[str, AnyArray] = {"action": np.asarray(action, dtype=np.float64).copy()}
        for k, v in obs.raw.items():
            item["obs/" + k] = np.asarray(v).copy()
        for k, v in obs.images.items():
            item["img/" + k] = v
        sim_state = getattr(env, "sim_state", None)
        if callable(sim_state):
            item["sim_state"] = sim_state()
        self.steps.append(item)

    def end(self, success: bool) -> None:
        self.success = success

    def stacked(self, key: str) -> FloatArray:
        return np.stack([s[key] for s in self.steps])


class ZarrWriter:
    def __init__(self, path: Path, image_key: str = "top", image_size: int = 96) -> None:
        import zarr

        if path.exists():
            shutil.rmtree(path)
        self.root = zarr.open_group(str(path), mode="w")
        data = self.root.create_group("data")
        meta = self.root.create_group("meta")
        self.image_key = image_key
        self.image_shape = (image_size, image_size, 3)
        self.arrays = {
            "img": data.zeros("img", shape=(0, *self.image_shape), chunks=(128, *self.image_shape), dtype="uint8"),
            "state": data.zeros("state", shape=(0, 5), chunks=(1024, 5), dtype="float32"),
            "keypoint": data.zeros("keypoint", shape=(0, 9, 2), chunks=(1024, 9, 2), dtype="float32"),
            "action": data.zeros("action", shape=(0, 2), chunks=(1024, 2), dtype="float32"),
        }
        self.episode_ends = meta.zeros("episode_ends", shape=(0,), chunks=(1024,), dtype="int64")
        self.total = 0

    def add(self, buf: EpisodeBuffer) -> None:
        img = buf.stacked("img/" + self.image_key)
        if img.shape[1:] != self.image_shape:
            size = "x".join(map(str, self.image_shape))
            raise ValueError(f"PushT images must be {size} (the config's env.render_size), got {img.shape[1:]}")
        self.arrays["img"].append(img.astype(np.uint8))
        self.arrays["state"].append(buf.stacked("obs/state").astype(np.float32))
        self.arrays["keypoint"].append(buf.stacked("obs/keypoint").astype(np.float32))
        self.arrays["action"].append(buf.stacked("action").astype(np.float32))
        self.total += len(buf.steps)
        self.episode_ends.append(np.array([self.total], dtype=np.int64))

    def close(self, n_kept: int) -> None:
        self.root.attrs["n_episodes"] = n_kept


class Hdf5Writer:
    def __init__(self, path: Path, env: Any, task: str) -> None:
        import h5py

        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = h5py.File(str(path), "w")
        self.data = self.f.create_group("data")
        kwargs = dict(env.env_kwargs)
        kwargs["controller_configs"] = kwargs.get("controller_configs")
        env_args = {"env_name": env.spec["env_name"], "type": 1, "env_kwargs": kwargs, "task": task}
        self.data.attrs["env_args"] = json.dumps(env_args, default=str)
        self.total = 0
        self.n = 0
        self.env = env

    def add(self, buf: EpisodeBuffer) -> None:
        g = self.data.create_group(f"demo_{self.n}")
        obs = g.create_group("obs")
        keys = [k for k in buf.steps[0] if k.startswith("obs/")]
        for k in keys:
            arr = buf.stacked(k)
            name = k[4:]
            if arr.dtype == np.uint8:
                obs.create_dataset(name, data=arr, compression="gzip", compression_opts=4)
            else:
                obs.create_dataset(name, data=arr)
        g.create_dataset("actions", data=buf.stacked("action"))
        T = len(buf.steps)
        rewards = np.zeros(T)
        rewards[-1] = 1.0
        dones = np.zeros(T, dtype=np.int64)
        dones[-1] = 1
        g.create_dataset("rewards", data=rewards)
        g.create_dataset("dones", data=dones)
        if "sim_state" in buf.steps[0]:
            g.create_dataset("states", data=buf.stacked("sim_state"))
        g.attrs["num_samples"] = T
        g.attrs["seed"] = buf.seed
        self.total += T
        self.n += 1

    def close(self, n_kept: int) -> None:
        self.data.attrs["total"] = self.total
        names = [f"demo_{i}" for i in range(self.n)]
        n_valid = max(1, int(round(0.1 * self.n))) if self.n > 1 else 0
        valid = names[-n_valid:] if n_valid else []
        train = [n for n in names if n not in valid]
        mask = self.f.create_group("mask")
        mask.create_dataset("train", data=np.array(train, dtype="S"))
        mask.create_dataset("valid", data=np.array(valid, dtype="S"))
        self.f.close()


def collect(
    cfg: TaskConfig,
    n_episodes: int,
    out: Path,
    start_seed: int = 0,
    max_attempts: int | None = None,
    max_steps: int | None = None,
    images: bool = True,
) -> dict[str, Any]:
    from .experts import make_expert

    env = make_env(cfg, images=images or cfg.task == "pusht")
    expert = make_expert(cfg.task)
    writer: ZarrWriter | Hdf5Writer
    if cfg.task == "pusht":
        writer = ZarrWriter(out, image_key=env.camera_names[0], image_size=env.image_size)
    else:
        writer = Hdf5Writer(out, env, cfg.task)
    max_attempts = max_attempts or 3 * n_episodes + 10
    buf = EpisodeBuffer()
    kept, attempts, failed_seeds = 0, 0, []
    t0 = time.monotonic()
    seed = start_seed
    interrupted = False
    try:
        while kept < n_episodes and attempts < max_attempts:
            r = run_episode(env, expert, seed=seed, episode=attempts, max_steps=max_steps or cfg.max_steps,
                            recorder=buf)
            attempts += 1
            if r.success:
                writer.add(buf)
                kept += 1
            else:
                failed_seeds.append(seed)
            log.info("seed %d: success=%s steps=%d (kept %d/%d)", seed, r.success, r.steps, kept, n_episodes)
            seed += 1
    except KeyboardInterrupt:
        # Ctrl-C: the episode in progress is dropped, the ones already kept are written out
        interrupted = True
        log.warning("interrupted: closing %s with the %d episode(s) kept so far", out, kept)
    writer.close(kept)
    env.close()
    return {"task": cfg.task, "out": str(out), "kept": kept, "attempts": attempts, "failed_seeds": failed_seeds,
            "interrupted": interrupted, "wall_s": round(time.monotonic() - t0, 1)}
