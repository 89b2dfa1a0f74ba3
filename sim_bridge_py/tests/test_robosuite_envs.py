"""Every robosuite task builds, resets, renders (upright) and steps."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge_py.config import load_config, make_env
from sim_bridge_py.envs.robosuite_env import RobosuiteSim

EXPECTED = {
    "lift": (["agentview", "robot0_eye_in_hand"], 84, 1),
    "can": (["agentview", "robot0_eye_in_hand"], 84, 1),
    "square": (["agentview", "robot0_eye_in_hand"], 84, 1),
    "tool_hang": (["sideview", "robot0_eye_in_hand"], 240, 1),
    "transport": (["shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"], 84, 2),
}


@pytest.mark.robosuite
@pytest.mark.parametrize("task", list(EXPECTED))
def test_task_builds_resets_renders_steps(task: str):
    cams, size, arms = EXPECTED[task]
    env = make_env(load_config(task))
    assert isinstance(env, RobosuiteSim)
    try:
        obs = env.reset(100000)
        assert env.camera_names == cams
        for c in cams:
            img = obs.images[c]
            assert img.shape == (size, size, 3) and img.dtype == np.uint8
            assert img.std() > 1.0  # something was rendered
        assert env.action_dim == 7 * arms and len(env.state_names) == 9 * arms
        assert obs.state.shape == (9 * arms,)
        assert env.state_names[3:7] == ["robot0_eef_quat_x", "robot0_eef_quat_y", "robot0_eef_quat_z",
                                        "robot0_eef_quat_w"]
        raw_top = env._raw[f"{cams[0]}_image"]
        assert np.array_equal(obs.images[cams[0]], raw_top[::-1])  # flipped the usual way up
        for _ in range(2):
            res = env.step(env.hold_action())
        assert res.obs.state.shape == (9 * arms,)
        assert env.max_steps == (700 if task in ("tool_hang", "transport") else 400)
    finally:
        env.close()


@pytest.mark.robosuite
def test_images_are_upright():
    """robomimic's look: agentview has the robot at the top and the white table below; the wrist camera has the
    fingers at the bottom of the image."""
    env = make_env(load_config("lift"))
    try:
        obs = env.reset(100000)
        agent = obs.images["agentview"].astype(np.float64)
        assert agent[-20:].mean() > agent[:20].mean() + 50
        wrist = obs.images["robot0_eye_in_hand"].astype(np.float64)
        assert wrist[:20].mean() > wrist[-15:].mean() + 50
    finally:
        env.close()


@pytest.mark.robosuite
def test_seeded_reset_is_reproducible():
    env = make_env(load_config("lift"), images=False)
    try:
        s1 = env.reset(100001).raw["object"].copy()
        env.reset(100002)
        s2 = env.reset(100001).raw["object"]
        assert np.allclose(s1, s2)
    finally:
        env.close()
