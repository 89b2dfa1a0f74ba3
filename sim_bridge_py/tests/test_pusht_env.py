from __future__ import annotations

import numpy as np

from sim_bridge_py.config import load_config, make_env
from sim_bridge_py.envs.pusht import PushTSim, block_local_keypoints


def test_pusht_builds_resets_renders_steps():
    env = make_env(load_config("pusht"))
    assert isinstance(env, PushTSim)
    obs = env.reset(100000)
    assert env.camera_names == ["top"]
    img = obs.images["top"]
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert len(env.state_names) == 20 and obs.state.shape == (20,)
    assert env.state_names[:2] == ["kp0_x", "kp0_y"] and env.state_names[-2:] == ["agent_x", "agent_y"]
    assert env.action_names == ["action_x", "action_y"]
    res = env.step(env.hold_action())
    assert 0.0 <= res.reward <= 1.0 and "coverage" in res.info
    frame = env.render_frame()
    assert frame.ndim == 3 and frame.shape[2] == 3
    # the agent moves towards the commanded target
    a0 = env.agent_pos()
    for _ in range(5):
        env.step(a0 + np.array([40.0, 0.0]))
    assert env.agent_pos()[0] > a0[0] + 20


def test_same_seed_same_episode():
    e1, e2 = make_env(load_config("pusht"), images=False), make_env(load_config("pusht"), images=False)
    assert np.allclose(e1.reset(100007).state, e2.reset(100007).state)
    assert not np.allclose(e1.reset(100008).state, e2.reset(100007).state)


def test_keypoints_follow_block_pose_like_diffusion_policy():
    env = make_env(load_config("pusht"), images=False)
    env.reset(100003)
    kps_local = block_local_keypoints()
    assert kps_local.shape == (9, 2)
    body = env.gym_env.block
    world = np.array([body.local_to_world(tuple(k)) for k in kps_local])
    assert np.allclose(world, env.keypoints(), atol=1e-9)
    obs = env._obs()
    assert np.allclose(obs.state[:18], env.keypoints().ravel())
    assert np.allclose(obs.state[18:], env.agent_pos())
    assert obs.raw["state"].shape == (5,)


def test_validate_action_bounds():
    env = make_env(load_config("pusht"), images=False)
    assert env.validate_action(np.array([10.0, 500.0])) is None
    assert "bounds" in env.validate_action(np.array([-5.0, 10.0]))
    assert "NaN" in env.validate_action(np.array([np.nan, 10.0]))
    assert "shape" in env.validate_action(np.array([1.0, 2.0, 3.0]))
