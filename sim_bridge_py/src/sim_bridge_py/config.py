"""Per-task configuration: built-in defaults, overridden by `config/sim/<task>.yaml`."""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .envs.base import SimEnv

TASK_NAMES = ["pusht", "lift", "can", "square", "tool_hang", "transport"]

_COMMON: dict[str, Any] = {
    # ROS names: relative ones resolve under the namespace, `~` under the policy node
    "topics": {
        "image": "{camera}/image_raw",
        "state": "joint_states",
        "action_chunk": "~/action_chunk",
        "reset_service": "~/reset",
        "clock": "/clock",
    },
    "qos": {
        # A reliable writer matches reliable and best-effort readers alike.
        "publish": {"reliable": True, "depth": 5},
        # A best-effort reader matches reliable and best-effort writers alike.
        "action_chunk": {"reliable": False, "depth": 10},
    },
    "eval": {"n_episodes": 50, "start_seed": 100000},
    "collect": {"start_seed": 0},
    "reset_timeout_s": 2.0,
}

DEFAULTS: dict[str, dict[str, Any]] = {
    "pusht": {"control_rate_hz": 10.0, "max_steps": 300, "env": {"render_size": 96, "camera": "top"}},
    "lift": {"control_rate_hz": 20.0, "max_steps": 400, "env": {}},
    "can": {"control_rate_hz": 20.0, "max_steps": 400, "env": {}},
    "square": {"control_rate_hz": 20.0, "max_steps": 400, "env": {}},
    "tool_hang": {"control_rate_hz": 20.0, "max_steps": 700, "env": {}},
    "transport": {"control_rate_hz": 20.0, "max_steps": 700, "env": {}},
}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def config_dir() -> Path | None:
    env = os.environ.get("SIM_BRIDGE_CONFIG_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for parent in here.parents:
        cand = parent / "config" / "sim"
        if cand.is_dir():
            return cand
    return None


def resolve_name(name: str, namespace: str = "/", node: str = "mtdp_node") -> str:
    """A ROS name made absolute: `/x` stays, `~/x` is `<namespace>/<node>/x`, `x` is `<namespace>/x`."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    if name.startswith("/"):
        return name
    if name == "~" or name.startswith("~/"):
        return f"{ns}/{node}{name[1:]}"
    return f"{ns}/{name}"


@dataclass
class TaskConfig:
    task: str
    data: dict[str, Any]
    # where the bridge and its policy node live (`run --namespace`, `--node-name`)
    namespace: str = "/"
    node_name: str = "mtdp_node"

    @property
    def control_rate_hz(self) -> float:
        return float(self.data["control_rate_hz"])

    @property
    def max_steps(self) -> int:
        return int(self.data["max_steps"])

    def resolve(self, name: str) -> str:
        return resolve_name(name, self.namespace, self.node_name)

    @property
    def topics(self) -> dict[str, str]:
        """Topic and service names, absolute (the image entry keeps its `{camera}` field)."""
        return {k: self.resolve(str(v)) for k, v in self.data["topics"].items()}

    def image_topic(self, camera: str) -> str:
        per_camera = self.data.get("camera_topics", {}) or {}
        if camera in per_camera:
            return self.resolve(str(per_camera[camera]))
        return self.resolve(str(self.data["topics"]["image"]).format(camera=camera))


def load_config(task: str, path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                namespace: str = "/", node_name: str = "mtdp_node") -> TaskConfig:
    if task not in DEFAULTS:
        raise ValueError(f"unknown task {task!r}; known: {TASK_NAMES}")
    data = _merge(_COMMON, DEFAULTS[task])
    file: Path | None = Path(path) if path else None
    if file is None:
        d = config_dir()
        if d is not None and (d / f"{task}.yaml").is_file():
            file = d / f"{task}.yaml"
    if file is not None:
        with open(file) as f:
            loaded = yaml.safe_load(f) or {}
        if loaded.get("task", task) != task:
            raise ValueError(f"{file} is for task {loaded.get('task')!r}, not {task!r}")
        data = _merge(data, {k: v for k, v in loaded.items() if k != "task"})
    if overrides:
        data = _merge(data, overrides)
    return TaskConfig(task=task, data=data, namespace=namespace, node_name=node_name)


def make_env(cfg: TaskConfig, images: bool = True) -> SimEnv:
    env_kwargs = dict(cfg.data.get("env", {}) or {})
    if cfg.task == "pusht":
        from .envs.pusht import PushTSim

        return PushTSim(max_steps=cfg.max_steps, images=images, **env_kwargs)
    from .envs.robosuite_env import RobosuiteSim

    return RobosuiteSim(cfg.task, max_steps=cfg.max_steps, images=images, **env_kwargs)
