"""robosuite tasks configured like robomimic's datasets (Panda, OSC_POSE delta control, 20 Hz).

Images are flipped to the usual way up (robosuite renders with OpenGL's bottom-left origin).
State published: for each arm `robotK_eef_pos_{x,y,z}`, `robotK_eef_quat_{x,y,z,w}`,
`robotK_gripper_qpos_{0,1}` (robomimic's keys, flattened), optionally followed by `object_<i>`.
Actions: for each arm `robotK_eef_dpos_{x,y,z}`, `robotK_eef_drot_{x,y,z}`, `robotK_gripper`, in [-1, 1].
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..arrays import AnyArray, FloatArray, ImageArray
from .base import Observation, SimEnv, StepResult

log = logging.getLogger(__name__)

# The simulator side of each task; cameras, image size and episode length come from the task's
# configuration (`config.TASK_DEFAULTS`).
TASKS: dict[str, dict[str, Any]] = {
    "lift": {"env_name": "Lift", "robots": ["Panda"]},
    "can": {"env_name": "PickPlaceCan", "robots": ["Panda"]},
    "square": {"env_name": "NutAssemblySquare", "robots": ["Panda"]},
    "tool_hang": {"env_name": "ToolHang", "robots": ["Panda"]},
    "transport": {"env_name": "TwoArmTransport", "robots": ["Panda", "Panda"], "env_configuration": "opposed"},
}
# robomimic's datasets: 20 Hz OSC_POSE control
CONTROL_FREQ = 20

PROPRIO_KEYS = ("eef_pos", "eef_quat", "gripper_qpos")
_SUFFIX = {"eef_pos": ["x", "y", "z"], "eef_quat": ["x", "y", "z", "w"], "gripper_qpos": ["0", "1"]}


def _make_robosuite(spec: dict[str, Any], cameras: list[str], size: int, seed: int | None) -> Any:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import robosuite as suite
    from robosuite.controllers import load_composite_controller_config

    kwargs: dict[str, Any] = dict(
        robots=spec["robots"] if len(spec["robots"]) > 1 else spec["robots"][0],
        controller_configs=load_composite_controller_config(robot="Panda"),
        has_renderer=False,
        has_offscreen_renderer=bool(cameras),
        use_camera_obs=bool(cameras),
        use_object_obs=True,
        camera_names=cameras or "agentview",
        camera_heights=size,
        camera_widths=size,
        reward_shaping=False,
        control_freq=CONTROL_FREQ,
        ignore_done=True,
        hard_reset=False,
        seed=seed,
    )
    if "env_configuration" in spec:
        kwargs["env_configuration"] = spec["env_configuration"]
    return suite.make(spec["env_name"], **kwargs), kwargs


class RobosuiteSim(SimEnv):
    control_rate_hz = float(CONTROL_FREQ)

    def __init__(
        self,
        task: str,
        *,
        max_steps: int,
        cameras: Sequence[str],
        image_size: int,
        images: bool = True,
        object_state: bool = False,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown robosuite task {task!r}; known: {sorted(TASKS)}")
        spec = TASKS[task]
        self.task = task
        self.spec = spec
        self.max_steps = int(max_steps)
        self.camera_names = list(cameras) if images else []
        self.image_size = int(image_size)
        self.object_state = object_state
        self.n_arms = len(spec["robots"])
        self.env, kwargs = _make_robosuite(spec, self.camera_names, self.image_size, seed=0)
        self.env_kwargs = {k: v for k, v in kwargs.items() if k not in ("seed",)}
        self.state_names = []
        for r in range(self.n_arms):
            for key in PROPRIO_KEYS:
                self.state_names += [f"robot{r}_{key}_{s}" for s in _SUFFIX[key]]
        self.action_names = []
        for r in range(self.n_arms):
            self.action_names += [f"robot{r}_eef_dpos_{c}" for c in "xyz"]
            self.action_names += [f"robot{r}_eef_drot_{c}" for c in "xyz"]
            self.action_names += [f"robot{r}_gripper"]
        self.action_low = -np.ones(len(self.action_names))
        self.action_high = np.ones(len(self.action_names))
        self._last_gripper = -np.ones(self.n_arms)
        self._raw: dict[str, AnyArray] = {}
        self._obs_dim_object: int | None = None

    def _convert(self, raw: dict[str, Any]) -> Observation:
        images = {c: np.ascontiguousarray(raw[f"{c}_image"][::-1]) for c in self.camera_names}
        parts = [np.asarray(raw[f"robot{r}_{k}"], dtype=np.float64) for r in range(self.n_arms) for k in PROPRIO_KEYS]
        state = np.concatenate(parts)
        obj = np.asarray(raw.get("object-state", np.zeros(0)), dtype=np.float64)
        if self.object_state:
            if self._obs_dim_object is None:
                self._obs_dim_object = obj.size
                self.state_names = self.state_names + [f"object_{i}" for i in range(obj.size)]
            state = np.concatenate([state, obj])
        rawd: dict[str, AnyArray] = {}
        for r in range(self.n_arms):
            for k in PROPRIO_KEYS + ("joint_pos", "joint_vel", "gripper_qvel", "eef_vel_lin", "eef_vel_ang"):
                key = f"robot{r}_{k}"
                if key in raw:
                    rawd[key] = np.asarray(raw[key])
        rawd["object"] = obj
        for c in self.camera_names:
            rawd[f"{c}_image"] = images[c]
        self._raw = raw
        return Observation(images=images, state=state, raw=rawd)

    def reseed(self, seed: int) -> None:
        # The placement samplers hold a reference to env.rng: reseed that generator in place.
        self.env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state

    def reset(self, seed: int) -> Observation:
        self.reseed(seed)
        raw = self.env.reset()
        self._last_gripper = -np.ones(self.n_arms)
        return self._convert(raw)

    def step(self, action: FloatArray) -> StepResult:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._last_gripper = a[6::7].copy()
        raw, reward, _, _ = self.env.step(a)
        success = bool(self.env._check_success())
        return StepResult(obs=self._convert(raw), reward=float(reward), success=success, info={})

    def hold_action(self) -> FloatArray:
        a = np.zeros(len(self.action_names))
        a[6::7] = self._last_gripper
        return a

    def render_frame(self) -> ImageArray:
        if self.camera_names:
            raw = self._raw
            frames = [np.ascontiguousarray(raw[f"{c}_image"][::-1]) for c in self.camera_names]
            h = max(f.shape[0] for f in frames)
            frames = [f if f.shape[0] == h else np.repeat(np.repeat(f, h // f.shape[0], 0), h // f.shape[1], 1)
                      for f in frames]
            return np.concatenate(frames, axis=1)
        return np.zeros((64, 64, 3), np.uint8)

    # privileged accessors for experts
    def sim_state(self) -> FloatArray:
        return np.array(self.env.sim.get_state().flatten())

    def check_success(self) -> bool:
        return bool(self.env._check_success())

    def close(self) -> None:
        try:
            self.env.close()
        except Exception:  # noqa: BLE001 - renderer teardown can fail on EGL
            pass
