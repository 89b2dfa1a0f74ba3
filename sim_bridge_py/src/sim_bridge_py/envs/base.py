"""The simulator interface the bridge, the experts and the evaluation share."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from ..arrays import AnyArray, FloatArray, ImageArray


@dataclass
class Observation:
    images: dict[str, ImageArray]  # camera name -> (H, W, 3) uint8, upright
    state: FloatArray  # low-dim vector, one value per `SimEnv.state_names` entry
    raw: dict[str, AnyArray] = field(default_factory=dict)  # extra arrays for datasets (per-key obs)


@dataclass
class StepResult:
    obs: Observation
    reward: float
    success: bool
    info: dict[str, float] = field(default_factory=dict)


class SimEnv(abc.ABC):
    task: str
    control_rate_hz: float  # the simulator's control rate (one `step` per period)
    max_steps: int
    camera_names: list[str]
    image_size: int  # every camera renders image_size x image_size rgb8
    state_names: list[str]
    action_names: list[str]
    action_low: FloatArray
    action_high: FloatArray

    @abc.abstractmethod
    def reset(self, seed: int) -> Observation: ...

    @abc.abstractmethod
    def step(self, action: FloatArray) -> StepResult: ...

    @abc.abstractmethod
    def hold_action(self) -> FloatArray:
        """The action that keeps the robot where it is now."""

    @abc.abstractmethod
    def render_frame(self) -> ImageArray:
        """An RGB frame for rollout videos."""

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    def validate_action(self, action: FloatArray) -> str | None:
        """Reason why `action` cannot be executed, or None."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            return f"action has shape {a.shape}, expected ({self.action_dim},)"
        if not np.all(np.isfinite(a)):
            return "action contains NaN or inf"
        tol = 1e-6 * np.maximum(1.0, np.abs(self.action_high - self.action_low))
        if np.any(a < self.action_low - tol) or np.any(a > self.action_high + tol):
            return (
                f"action {np.round(a, 4).tolist()} outside bounds "
                f"[{self.action_low.tolist()}, {self.action_high.tolist()}]"
            )
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        pass
