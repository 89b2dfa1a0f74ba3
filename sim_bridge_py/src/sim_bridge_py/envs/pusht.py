"""PushT (gym-pusht) with diffusion_policy's keypoint observation.

Observation published / recorded:
* camera `top`: the 96x96 RGB frame gym-pusht renders for its `pixels` observations;
* state (20 values, diffusion_policy's lowdim layout): the 9 block keypoints (x, y) followed by the agent
  position: `kp0_x, kp0_y, ..., kp8_x, kp8_y, agent_x, agent_y`.

The keypoints are defined like diffusion_policy's `PymunkKeypointManager.create_from_pusht_env`: the T is
drawn at pose (256, 300, 0) on a white 512x512 canvas, the drawn pixels are taken in the block's local
frame, 9 of them are picked by farthest point sampling (seeded rng, seed 0) and jittered by U(0, 1); at
run time they are mapped by the block pose (rotation about the body origin, then translation).
"""

from __future__ import annotations

import functools
import os
from typing import Any

import numpy as np

from ..arrays import FloatArray, ImageArray
from .base import Observation, SimEnv, StepResult

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

N_KEYPOINTS = 9
GOAL_POSE = np.array([256.0, 256.0, np.pi / 4])
SUCCESS_COVERAGE = 0.95


def _farthest_point_sampling(points: FloatArray, n_points: int, init_idx: int) -> FloatArray:
    chosen = [points[init_idx]]
    min_d = np.linalg.norm(points - chosen[0], axis=1)
    for _ in range(n_points - 1):
        idx = int(np.argmax(min_d))
        chosen.append(points[idx])
        min_d = np.minimum(min_d, np.linalg.norm(points - points[idx], axis=1))
    return np.array(chosen)


@functools.lru_cache(maxsize=1)
def block_local_keypoints(n_kps: int = N_KEYPOINTS, seed: int = 0) -> FloatArray:
    """(n_kps, 2) keypoints of the T in the block's local frame (see module docstring)."""
    import pygame
    import pymunk
    from gym_pusht.envs.pusht import PushTEnv
    from gym_pusht.envs.pymunk_override import DrawOptions

    rng = np.random.default_rng(seed=seed)
    space = pymunk.Space()
    body, _ = PushTEnv.add_tee(space, (256, 300), 0)
    screen = pygame.Surface((512, 512))
    screen.fill(pygame.Color("white"))
    space.debug_draw(DrawOptions(screen))
    img = np.uint8(pygame.surfarray.array3d(screen).transpose(1, 0, 2))
    mask = (img != np.array([255, 255, 255], dtype=np.uint8)).any(axis=-1)
    rows, cols = np.nonzero(mask)
    xy = np.stack([cols, rows], axis=-1).astype(np.float64)  # pixel (x, y) == pymunk coordinates
    # inverse of the pose transform at (256, 300, angle 0)
    local = xy - np.array([body.position.x, body.position.y])
    init_idx = rng.choice(len(local))
    kps = _farthest_point_sampling(local, n_kps, int(init_idx))
    kps = kps + rng.uniform(0, 1, size=kps.shape)
    return kps.astype(np.float64)


def keypoints_global(block_pose: FloatArray, local_kps: FloatArray | None = None) -> FloatArray:
    """Block keypoints (N, 2) in world coordinates for pose (x, y, angle)."""
    kps = block_local_keypoints() if local_kps is None else local_kps
    x, y, a = block_pose
    c, s = np.cos(a), np.sin(a)
    rot = np.array([[c, -s], [s, c]])
    world: FloatArray = kps @ rot.T + np.array([x, y])
    return world


class PushTSim(SimEnv):
    """gym-pusht `PushT-v0` (action = agent target in [0, 512]^2, 10 Hz, success = coverage > 0.95)."""

    task = "pusht"
    control_rate_hz = 10.0

    def __init__(self, *, max_steps: int, render_size: int, camera: str, images: bool = True) -> None:
        from gym_pusht.envs.pusht import PushTEnv

        self.max_steps = max_steps
        self.camera = camera
        self.image_size = render_size
        self.images = images
        self.camera_names = [camera] if images else []
        self.state_names = [f"kp{i}_{c}" for i in range(N_KEYPOINTS) for c in "xy"] + ["agent_x", "agent_y"]
        self.action_names = ["action_x", "action_y"]
        self.action_low = np.zeros(2)
        self.action_high = np.full(2, 512.0)
        self._env = PushTEnv(
            obs_type="state", render_mode="rgb_array", observation_width=render_size, observation_height=render_size
        )
        self._local_kps = block_local_keypoints()
        self.last_coverage = 0.0

    # -- privileged accessors (experts, datasets) --
    @property
    def gym_env(self) -> Any:  # gym-pusht is untyped
        return self._env

    def agent_pos(self) -> FloatArray:
        return np.array(self._env.agent.position, dtype=np.float64)

    def block_pose(self) -> FloatArray:
        b = self._env.block
        return np.array([b.position.x, b.position.y, b.angle], dtype=np.float64)

    def state5(self) -> FloatArray:
        """diffusion_policy's `state`: agent_x, agent_y, block_x, block_y, block_angle (mod 2 pi)."""
        p = self.block_pose()
        return np.array([*self.agent_pos(), p[0], p[1], p[2] % (2 * np.pi)], dtype=np.float64)

    def keypoints(self) -> FloatArray:
        return keypoints_global(self.block_pose(), self._local_kps)

    def coverage(self) -> float:
        return float(self._env._get_coverage())

    def _obs(self) -> Observation:
        kps = self.keypoints()
        agent = self.agent_pos()
        images = {self.camera: self._env._render(visualize=False)} if self.images else {}
        state = np.concatenate([kps.ravel(), agent])
        return Observation(
            images=images,
            state=state,
            raw={"keypoint": kps, "agent_pos": agent, "state": self.state5()},
        )

    def reset(self, seed: int) -> Observation:
        self._env.reset(seed=int(seed))
        self.last_coverage = self.coverage()
        return self._obs()

    def reset_to_state(self, state5: FloatArray) -> Observation:
        self._env.reset(options={"reset_to_state": np.asarray(state5, dtype=np.float64)})
        self.last_coverage = self.coverage()
        return self._obs()

    def step(self, action: FloatArray) -> StepResult:
        a = np.clip(np.asarray(action, dtype=np.float64), self.action_low, self.action_high)
        _, reward, terminated, _, info = self._env.step(a)
        self.last_coverage = float(info["coverage"])
        return StepResult(
            obs=self._obs(),
            reward=float(reward),
            success=bool(terminated),
            info={"coverage": self.last_coverage},
        )

    def hold_action(self) -> FloatArray:
        return self.agent_pos()

    def render_frame(self) -> ImageArray:
        env = self._env
        return np.asarray(env._get_img(env._draw(), width=256, height=256, render_action=True))

    def close(self) -> None:
        self._env.close()
