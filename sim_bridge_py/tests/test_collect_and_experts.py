"""Experts on a few test seeds; collected files open with zarr / h5py in the documented layouts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim_bridge_py.bridge import run_episode
from sim_bridge_py.collect import collect
from sim_bridge_py.config import load_config, make_env
from sim_bridge_py.experts import make_expert


def test_pusht_expert_solves_test_seeds():
    env = make_env(load_config("pusht"), images=False)
    expert = make_expert("pusht")
    results = [run_episode(env, expert, seed=s, episode=i, max_steps=300) for i, s in enumerate([100000, 100002])]
    assert all(r.success for r in results), [(r.seed, r.max_coverage) for r in results]
    assert all(r.max_coverage is not None and r.max_coverage > 0.95 for r in results)


@pytest.mark.robosuite
@pytest.mark.parametrize("task", ["lift", "can", "square", "tool_hang", "transport"])
def test_robosuite_expert_succeeds(task: str):
    cfg = load_config(task)
    env = make_env(cfg, images=False)
    try:
        r = run_episode(env, make_expert(task), seed=100000, episode=0, max_steps=cfg.max_steps)
    finally:
        env.close()
    assert r.success, (task, r.steps, r.extra)


def test_collect_pusht_zarr_layout(tmp_path: Path):
    import zarr

    out = tmp_path / "pusht.zarr"
    stats = collect(load_config("pusht"), n_episodes=2, out=out, start_seed=0)
    assert stats["kept"] == 2
    root = zarr.open_group(str(out), mode="r")
    data, meta = root["data"], root["meta"]
    ends = meta["episode_ends"][:]
    n = int(ends[-1])
    assert ends.dtype == np.int64 and len(ends) == 2 and ends[0] < ends[1]
    assert data["img"].shape == (n, 96, 96, 3) and data["img"].dtype == np.uint8
    assert data["state"].shape == (n, 5) and data["state"].dtype == np.float32
    assert data["keypoint"].shape == (n, 9, 2) and data["keypoint"].dtype == np.float32
    assert data["action"].shape == (n, 2) and data["action"].dtype == np.float32
    assert root.store is not None and (out / ".zgroup").exists()  # zarr v2 format
    st, act = data["state"][:], data["action"][:]
    assert np.all((act >= 0) & (act <= 512))
    assert np.all((st[:, 4] >= 0) & (st[:, 4] < 2 * np.pi + 1e-5))
    # the agent follows its targets: next agent position moves towards the action
    assert np.mean(np.linalg.norm(st[1:ends[0], :2] - act[: ends[0] - 1], axis=1)) < np.mean(
        np.linalg.norm(st[: ends[0] - 1, :2] - act[: ends[0] - 1], axis=1))


def test_collect_pusht_writes_the_configured_render_size(tmp_path: Path):
    import zarr

    out = tmp_path / "pusht64.zarr"
    stats = collect(load_config("pusht", overrides={"env": {"render_size": 64}}), n_episodes=1, out=out, start_seed=0)
    assert stats["kept"] == 1
    img = zarr.open_group(str(out), mode="r")["data"]["img"]
    assert img.shape[1:] == (64, 64, 3) and img.dtype == np.uint8
    # a rendered frame, not a blank buffer: the grey T, the blue agent and the green goal differ
    assert len(np.unique(img[0].reshape(-1, 3), axis=0)) > 3


def test_collect_interrupted_keeps_finished_episodes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Ctrl-C during the third episode: the two finished ones are written, the store is complete."""
    import zarr

    from sim_bridge_py import collect as collect_mod

    calls = {"n": 0}
    real = collect_mod.run_episode

    def interrupting(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(collect_mod, "run_episode", interrupting)
    out = tmp_path / "pusht.zarr"
    stats = collect(load_config("pusht"), n_episodes=5, out=out, start_seed=0)
    assert stats["interrupted"] is True and stats["attempts"] == 2
    root = zarr.open_group(str(out), mode="r")
    ends = root["meta"]["episode_ends"][:]
    assert len(ends) == stats["kept"] and stats["kept"] >= 1
    assert root["data"]["action"].shape[0] == int(ends[-1])


@pytest.mark.robosuite
def test_collect_lift_robomimic_hdf5_layout(tmp_path: Path):
    import h5py

    out = tmp_path / "lift.hdf5"
    stats = collect(load_config("lift"), n_episodes=2, out=out, start_seed=0)
    assert stats["kept"] == 2
    with h5py.File(out, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        assert env_args["env_kwargs"]["camera_names"] == ["agentview", "robot0_eye_in_hand"]
        total = 0
        for name in ("demo_0", "demo_1"):
            demo = data[name]
            n = int(demo.attrs["num_samples"])
            total += n
            obs = demo["obs"]
            assert obs["agentview_image"].shape == (n, 84, 84, 3) and obs["agentview_image"].dtype == np.uint8
            assert obs["robot0_eye_in_hand_image"].shape == (n, 84, 84, 3)
            assert obs["robot0_eef_pos"].shape == (n, 3) and obs["robot0_eef_quat"].shape == (n, 4)
            assert obs["robot0_gripper_qpos"].shape == (n, 2) and obs["object"].shape[0] == n
            assert demo["actions"].shape == (n, 7)
            assert np.all(np.abs(demo["actions"][:]) <= 1.0)
            assert demo["states"].shape[0] == n and demo["rewards"].shape == (n,) and demo["dones"][-1] == 1
        assert int(data.attrs["total"]) == total
        train = [x.decode() for x in f["mask/train"][:]]
        valid = [x.decode() for x in f["mask/valid"][:]]
        assert sorted(train + valid) == ["demo_0", "demo_1"] and len(valid) == 1


def test_cli_zero_policy_writes_results_and_video(tmp_path: Path):
    out = tmp_path / "zero"
    run = subprocess.run(
        [sys.executable, "-m", "sim_bridge_py", "run", "--task", "pusht", "--policy", "zero", "--episodes", "2",
         "--max-steps", "20", "--out", str(out), "--video", "0", "--video-format", "gif"],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    res = json.loads((out / "pusht_zero_results.json").read_text())
    assert res["summary"]["n_episodes"] == 2 and res["meta"]["start_seed"] == 100000
    ep = res["episodes"][0]
    assert ep["steps"] == 20 and ep["held_steps"] == 20 and not ep["success"]
    assert "max_coverage" in ep and "max_reward" in ep
    gifs = list(out.glob("*.gif"))
    assert len(gifs) == 1 and gifs[0].stat().st_size > 1000
    assert "success_rate=" in run.stdout


def test_cli_expert_eval(tmp_path: Path):
    run = subprocess.run(
        [sys.executable, "-m", "sim_bridge_py", "expert-eval", "--task", "pusht", "--episodes", "1",
         "--out", str(tmp_path)], capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    res = json.loads((tmp_path / "pusht_pusht_planner_results.json").read_text())
    assert res["summary"]["success_rate"] == 1.0
