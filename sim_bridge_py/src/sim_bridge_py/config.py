"""Per-task configuration of the bridge, as typed frozen dataclasses.

The defaults are written here and nowhere else: the ones every task shares as the dataclasses' field
defaults, the per-task ones (episode length, cameras and render size) in `TASK_DEFAULTS`.
`config/sim/<task>.yaml` (read when present and no `--config FILE` is given) and `--config FILE` hold only
what differs from them. A file is parsed once, strictly: an unknown key or a value of the wrong type is a
`ConfigError` naming the file and the key (`qos.publish.depth`).

The keys of a file mirror the fields below:

    task: lift                     # optional; must be the --task it is loaded for
    max_steps: 400
    env: {cameras: [agentview, robot0_eye_in_hand], image_size: 84, object_state: false}  # robosuite
    env: {render_size: 96, camera: top}                                                      # PushT
    topics: {image: "{camera}/image_raw", state: joint_states, action_chunk: "~/action_chunk",
             reset_service: "~/reset", clock: /clock, cameras: {<camera>: <topic>}}
    qos: {publish: {reliable: true, depth: 5}, action_chunk: {reliable: false, depth: 10}}
    reset_timeout_s: 2.0
    eval: {n_episodes: 50, start_seed: 100000}
    collect: {start_seed: 0}

`python -m sim_bridge_py show-config --task T [--config FILE]` prints the effective configuration.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias, TypeVar

import yaml

from .envs.base import SimEnv
from .transport.base import QosSpec

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

class ConfigError(ValueError):
    """A configuration file (or override) that cannot be used; the message names the file and the key."""


def _require(ok: bool, message: str) -> None:
    """For `__post_init__`: a ValueError that the parser reports with the file and the section."""
    if not ok:
        raise ValueError(message)


# ---- the sections -----------------------------------------------------------------------------


@dataclass(frozen=True)
class PushTEnvConfig:
    """gym-pusht: one camera rendering `render_size` x `render_size` rgb8."""

    render_size: int = 96
    camera: str = "top"

    def __post_init__(self) -> None:
        _require(self.render_size > 0, "render_size must be positive")
        _require(bool(self.camera), "camera must not be empty")


@dataclass(frozen=True)
class RobosuiteEnvConfig:
    """robosuite: the cameras (`image_size` square, rgb8) and whether the state ends with `object_<i>`."""

    cameras: tuple[str, ...]
    image_size: int
    object_state: bool = False

    def __post_init__(self) -> None:
        _require(self.image_size > 0, "image_size must be positive")
        _require(len(set(self.cameras)) == len(self.cameras), f"cameras {list(self.cameras)} repeat a name")


# the `env` section: its type is the task's (PushT or robosuite)
EnvConfig: TypeAlias = PushTEnvConfig | RobosuiteEnvConfig


@dataclass(frozen=True)
class TopicsConfig:
    """ROS names of the bridge's topics and of the node's reset service.

    Relative names resolve under the namespace, `~` under the policy node (see `RosNames`). `image` is a
    template with a `{camera}` field; `cameras` names the topic of single cameras instead.
    """

    image: str = "{camera}/image_raw"
    state: str = "joint_states"
    action_chunk: str = "~/action_chunk"
    reset_service: str = "~/reset"
    clock: str = "/clock"
    cameras: Mapping[str, str] = field(default_factory=lambda: types.MappingProxyType({}))

    def __post_init__(self) -> None:
        try:
            self.image.format(camera="c")
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(f"image {self.image!r} is not a template with only a {{camera}} field ({e})") from e
        for name in (self.image, self.state, self.action_chunk, self.reset_service, self.clock,
                     *self.cameras.values()):
            _require(bool(name.strip()), "topic names must not be empty")


@dataclass(frozen=True)
class QosConfig:
    # A reliable writer matches reliable and best-effort readers alike.
    publish: QosSpec = QosSpec(reliable=True, depth=5)
    # A best-effort reader matches reliable and best-effort writers alike.
    action_chunk: QosSpec = QosSpec(reliable=False, depth=10)


@dataclass(frozen=True)
class EvalConfig:
    """`run` / `expert-eval`: episodes and first seed when `--episodes` / `--seed` are not given."""

    n_episodes: int = 50
    start_seed: int = 100000

    def __post_init__(self) -> None:
        _require(self.n_episodes >= 0, "n_episodes must not be negative")


@dataclass(frozen=True)
class CollectConfig:
    """`collect`: first seed when `--seed` is not given."""

    start_seed: int = 0


@dataclass(frozen=True)
class RosNames:
    """Where the bridge and its policy node live (`run --namespace`, `--node-name`; not in the files)."""

    namespace: str = "/"
    node_name: str = "mtdp_node"

    def resolve(self, name: str) -> str:
        return resolve_name(name, self.namespace, self.node_name)


# fields of this metadata are not read from the files
_NOT_IN_FILES = {"file": False}


@dataclass(frozen=True)
class TaskConfig:
    """The configuration of one task: `TASK_DEFAULTS[task]` and the field defaults, then a file's keys."""

    task: str = field(metadata=_NOT_IN_FILES)
    max_steps: int
    env: EnvConfig
    topics: TopicsConfig = TopicsConfig()
    qos: QosConfig = QosConfig()
    reset_timeout_s: float = 2.0  # wait this long for the node's reset reply
    eval: EvalConfig = EvalConfig()
    collect: CollectConfig = CollectConfig()
    names: RosNames = field(default=RosNames(), metadata=_NOT_IN_FILES)

    def __post_init__(self) -> None:
        _require(self.max_steps > 0, "max_steps must be positive")
        _require(self.reset_timeout_s >= 0, "reset_timeout_s must not be negative")

    def resolve(self, name: str) -> str:
        return self.names.resolve(name)

    @property
    def ros_topics(self) -> TopicsConfig:
        """The topic and service names made absolute (`image` keeps its `{camera}` field)."""
        t = self.topics
        return TopicsConfig(
            image=self.resolve(t.image), state=self.resolve(t.state), action_chunk=self.resolve(t.action_chunk),
            reset_service=self.resolve(t.reset_service), clock=self.resolve(t.clock),
            cameras=types.MappingProxyType({c: self.resolve(n) for c, n in t.cameras.items()}),
        )

    def image_topic(self, camera: str) -> str:
        if camera in self.topics.cameras:
            return self.resolve(self.topics.cameras[camera])
        return self.resolve(self.topics.image.format(camera=camera))

    def to_dict(self) -> dict[str, Any]:
        """The configuration as a file would write it (`task` first; what `load_config` reads back)."""
        out: dict[str, Any] = {"task": self.task}
        out.update(_to_plain(self))
        return out


_ROBOSUITE_CAMERAS = ("agentview", "robot0_eye_in_hand")

# The per-task defaults (the rest are the field defaults above).
TASK_DEFAULTS: dict[str, tuple[int, EnvConfig]] = {
    # task: (max_steps, env)
    "pusht": (300, PushTEnvConfig()),
    "lift": (400, RobosuiteEnvConfig(cameras=_ROBOSUITE_CAMERAS, image_size=84)),
    "can": (400, RobosuiteEnvConfig(cameras=_ROBOSUITE_CAMERAS, image_size=84)),
    "square": (400, RobosuiteEnvConfig(cameras=_ROBOSUITE_CAMERAS, image_size=84)),
    "tool_hang": (700, RobosuiteEnvConfig(cameras=("sideview", "robot0_eye_in_hand"), image_size=240)),
    "transport": (700, RobosuiteEnvConfig(
        cameras=("shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"), image_size=84)),
}
TASK_NAMES = list(TASK_DEFAULTS)


# ---- loading ----------------------------------------------------------------------------------


def default_config(task: str, names: RosNames | None = None) -> TaskConfig:
    if task not in TASK_DEFAULTS:
        raise ConfigError(f"unknown task {task!r}; known: {TASK_NAMES}")
    max_steps, env = TASK_DEFAULTS[task]
    return TaskConfig(task=task, max_steps=max_steps, env=env, names=names or RosNames())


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


def default_config_file(task: str) -> Path | None:
    """`config/sim/<task>.yaml` when there is one."""
    d = config_dir()
    if d is not None and (d / f"{task}.yaml").is_file():
        return d / f"{task}.yaml"
    return None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The mapping of a YAML file (an empty file is an empty mapping)."""
    try:
        with open(path) as f:
            loaded = yaml.safe_load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from e
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise ConfigError(f"{path}: must be a mapping of keys to values, not {_describe(loaded)}")
    return loaded


def apply_config(cfg: TaskConfig, data: Mapping[str, Any], where: str) -> TaskConfig:
    """`cfg` with the keys of `data` (a file's mapping; `where` names it in errors) replacing its values.

    Sections are merged key by key (`qos: {publish: {depth: 3}}` keeps `publish.reliable`). A `task` key
    must name `cfg.task`.
    """
    if "task" in data:
        if data["task"] != cfg.task:
            raise ConfigError(f"{where}: is for task {data['task']!r}, not {cfg.task!r}")
        data = {k: v for k, v in data.items() if k != "task"}
    return _parse_into(cfg, data, where, "")


def load_config(task: str, path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                names: RosNames | None = None) -> TaskConfig:
    """The defaults of `task`, then the file `path` (default: `config/sim/<task>.yaml` when present),
    then `overrides` (same keys as a file)."""
    cfg = default_config(task, names)
    file = Path(path) if path else default_config_file(task)
    if file is not None:
        cfg = apply_config(cfg, read_config_file(file), str(file))
    if overrides:
        cfg = apply_config(cfg, overrides, "overrides")
    return cfg


def resolve_name(name: str, namespace: str = "/", node: str = "mtdp_node") -> str:
    """A ROS name made absolute: `/x` stays, `~/x` is `<namespace>/<node>/x`, `x` is `<namespace>/x`."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    if name.startswith("/"):
        return name
    if name == "~" or name.startswith("~/"):
        return f"{ns}/{node}{name[1:]}"
    return f"{ns}/{name}"


def make_env(cfg: TaskConfig, images: bool = True) -> SimEnv:
    env = cfg.env
    if isinstance(env, PushTEnvConfig):
        from .envs.pusht import PushTSim

        return PushTSim(max_steps=cfg.max_steps, render_size=env.render_size, camera=env.camera, images=images)
    from .envs.robosuite_env import RobosuiteSim

    return RobosuiteSim(cfg.task, max_steps=cfg.max_steps, images=images, cameras=list(env.cameras),
                        image_size=env.image_size, object_state=env.object_state)


# ---- strict parsing ---------------------------------------------------------------------------

D = TypeVar("D", bound="DataclassInstance")


def _describe(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return f"a list ({value!r})"
    return f"{type(value).__name__} {value!r}"


def _parse_into(base: D, data: object, where: str, key: str) -> D:
    """`base` (a dataclass instance) with the values of the mapping `data` (a section at `key`)."""
    section = key or "the top level"
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {section} must be a mapping, not {_describe(data)}")
    cls = type(base)
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.metadata.get("file", True)}
    changes: dict[str, Any] = {}
    for name, value in data.items():
        path = f"{key}.{name}" if key else str(name)
        if name not in known:
            raise ConfigError(f"{where}: unknown key {path!r} (known keys{' in ' + key if key else ''}: "
                              f"{', '.join(known)})")
        changes[name] = _parse_value(hints[name], getattr(base, name), value, where, path)
    try:
        return dataclasses.replace(base, **changes)
    except ValueError as e:
        raise ConfigError(f"{where}: {section}: {e}") from e


def _parse_value(tp: Any, current: object, value: object, where: str, path: str) -> object:
    def wrong(expected: str) -> ConfigError:
        return ConfigError(f"{where}: {path} must be {expected}, not {_describe(value)}")

    if dataclasses.is_dataclass(current) and not isinstance(current, type):
        # a section; of a union (env) the type the task's default has
        return _parse_into(current, value, where, path)
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise wrong("true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong("an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise wrong("a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise wrong("a string")
        return value
    if origin is tuple and typing.get_args(tp) == (str, Ellipsis):
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise wrong("a list of strings")
        return tuple(value)
    if origin is Mapping and typing.get_args(tp) == (str, str):
        if not isinstance(value, Mapping) or not all(isinstance(k, str) and isinstance(v, str)
                                                     for k, v in value.items()):
            raise wrong("a mapping of strings to strings")
        return types.MappingProxyType(dict(value))
    raise TypeError(f"config field {path} has a type the parser does not know: {tp!r}")


def _to_plain(obj: object) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.metadata.get("file", True)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: _to_plain(v) for k, v in obj.items()}
    return obj
