"""Datasets in the layouts the libraries publish them, for the readers' tests.

Usage: python make_published_datasets.py OUT_DIR   (the files of mtdp_node/tests/published_datasets.rs)

tests/test_published_datasets.py imports the writers (`write_replay_zarr`, `pusht_arrays`,
`write_robomimic`) and makes config-sized copies of its own.

- diffusion_policy's PushT replay zarr as published (`pusht_cchi_v7_replay.zarr`, zarr v2):
  `data/img` (N, S, S, 3) FLOAT32 holding the integers 0..255, `data/state` (N, 5),
  `data/keypoint` (N, 9, 2), `data/action` (N, 2), `data/n_contacts` (N, 1), all float32,
  Blosc lz4 chunks of `img_chunk` steps; `meta/episode_ends` int64.
- robomimic's released HDF5 (`image.hdf5`): `data/demo_N/{actions, rewards, dones, states}`,
  `obs/<camera>_image` uint8 (T, S, S, 3), `obs/object`, `obs/robot0_*`, `next_obs/...`,
  `data.attrs["env_args"]` JSON, `data.attrs["total"]`, the demo attribute `num_samples` and
  `model_file`, `mask/train` / `mask/valid` / `mask/20_percent` as byte-string demo names: fixed
  length (`|S8`: `np.array(names, dtype="S")`, what robomimic's split_train_val.py writes, for
  100 to 999 demos; null padded here for fewer) or variable
  length (ASCII or UTF-8).

The CLI writes (episodes of 5, 3, 7 steps, 16x16 frames, chunks of 4 steps):
- pusht_{f32,u8,f64}.zarr: the same frames stored as float32, uint8 and float64.
- pusht_halves_f32.zarr / pusht_halves_rint_u8.zarr: frames k + 0.5 (and k + 0.49, k + 0.51) and
  the same rounded by numpy's `rint` (half to even).
- pusht_{unit,over,neg,nan,inf,int16}.zarr: refused frames: scaled to [0, 1]; 256.0 at
  [9, 2, 3, 1]; -1.0 at [0, 15, 0, 2]; NaN at [14, 0, 7, 0]; +inf at [3, 3, 3, 0]; int16 frames.
- robomimic_{fixed,vlen,vlen_ascii}.hdf5: the released layout, masks as `|S` strings, as UTF-8
  and as ASCII variable-length strings; vlen_ascii also has `env_args` as one fixed-length byte
  string (over 1024 bytes) and agentview frames stored as float32 0..255.
- robomimic_unit.hdf5: agentview frames as float32 scaled to [0, 1].
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from typing import Any, Literal

import h5py
import numcodecs
import numpy as np
import numpy.typing as npt
import zarr

MaskKind = Literal["fixed", "vlen", "vlen_ascii"]
EPISODE_LENGTHS = (5, 3, 7)
SIZE = 16


def pusht_arrays(
    episode_lengths: Sequence[int], size: int, seed: int = 0
) -> tuple[dict[str, npt.NDArray[Any]], npt.NDArray[np.int64]]:
    """diffusion_policy's PushT arrays (everything float32, frames holding integers 0..255) and
    the cumulative episode ends."""
    ends = np.cumsum(np.asarray(episode_lengths, dtype=np.int64))
    n = int(ends[-1])
    rng = np.random.default_rng(seed)
    i = np.arange(n, dtype=np.int64)[:, None, None, None]
    h = np.arange(size, dtype=np.int64)[None, :, None, None]
    w = np.arange(size, dtype=np.int64)[None, None, :, None]
    c = np.arange(3, dtype=np.int64)[None, None, None, :]
    img = (7 * i + 3 * h + 5 * w + 11 * c + rng.integers(0, 256, (n, size, size, 3))) % 256
    arrays: dict[str, npt.NDArray[Any]] = {
        "img": img.astype(np.float32),
        "state": rng.uniform(0, 512, (n, 5)).astype(np.float32),
        "keypoint": rng.uniform(0, 512, (n, 9, 2)).astype(np.float32),
        "action": rng.uniform(0, 512, (n, 2)).astype(np.float32),
        "n_contacts": rng.integers(0, 3, (n, 1)).astype(np.float32),
    }
    return arrays, ends


def write_replay_zarr(
    path: str,
    arrays: dict[str, npt.NDArray[Any]],
    episode_ends: npt.NDArray[np.int64],
    img_chunk: int,
) -> None:
    """A replay buffer as diffusion_policy's `ReplayBuffer.save_to_store` leaves it (zarr v2)."""
    assert int(zarr.__version__.split(".")[0]) < 3, "needs zarr<3 (diffusion_policy's zarr v2)"
    shutil.rmtree(path, ignore_errors=True)
    root = zarr.open_group(zarr.DirectoryStore(path), mode="w")
    data = root.require_group("data")
    meta = root.require_group("meta")
    lz4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    for k, v in arrays.items():
        chunk = img_chunk if v.ndim == 4 else max(1, len(v))
        data.array(k, v, chunks=(chunk, *v.shape[1:]), compressor=lz4)
    meta.array("episode_ends", np.asarray(episode_ends, dtype=np.int64), compressor=None)


def _strings(f: h5py.File, name: str, values: list[str], kind: MaskKind) -> None:
    if kind == "fixed":
        # null-padded to at least 8 bytes, as `np.array(names, dtype="S")` stores 100+ demos
        width = max(8, *(len(v) for v in values))
        f.create_dataset(name, data=np.array(values, dtype=f"S{width}"))
    elif kind == "vlen":
        f.create_dataset(name, data=values, dtype=h5py.string_dtype("utf-8"))
    else:
        f.create_dataset(name, data=[v.encode() for v in values], dtype=h5py.string_dtype("ascii"))


def env_args_json() -> str:
    """An `env_args` as robomimic serializes a robosuite env (long: over 1024 characters)."""
    controller = {
        "type": "OSC_POSE", "input_max": 1, "input_min": -1,
        "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
        "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
        "kp": 150, "damping": 1, "impedance_mode": "fixed", "kp_limits": [0, 300],
        "damping_limits": [0, 10], "position_limits": None, "orientation_limits": None,
        "uncouple_pos_ori": True, "control_delta": True, "interpolation": None,
        "ramp_ratio": 0.2,
    }
    kwargs = {
        "has_renderer": False, "has_offscreen_renderer": True, "ignore_done": True,
        "use_object_obs": True, "use_camera_obs": True, "control_freq": 20,
        "controller_configs": controller, "robots": ["Panda"],
        "camera_depths": False, "camera_heights": 84, "camera_widths": 84,
        "camera_names": ["agentview", "robot0_eye_in_hand"], "reward_shaping": False,
        "render_gpu_device_id": 0, "lite_physics": False,
    }
    return json.dumps({"env_name": "Lift", "env_version": "1.4.1", "type": 1,
                       "env_kwargs": kwargs}, indent=4)


def write_robomimic(
    path: str,
    demo_lengths: Sequence[int],
    size: int,
    masks: MaskKind = "fixed",
    seed: int = 0,
    env_args_fixed: bool = False,
    frames: Callable[[npt.NDArray[np.uint8]], npt.NDArray[Any]] | None = None,
) -> None:
    """robomimic's released image dataset layout. `frames` maps the agentview frames of each demo
    (uint8) to what is stored (default: as they are)."""
    n = len(demo_lengths)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        order = list(range(n))
        np.random.default_rng(1).shuffle(order)  # created out of order, read by demo number
        total = 0
        per_demo = {k: np.random.default_rng(seed + 1 + k) for k in range(n)}
        for k in order:
            t_len = int(demo_lengths[k])
            r = per_demo[k]
            g = data.create_group(f"demo_{k}")
            g.attrs["num_samples"] = t_len
            g.attrs["model_file"] = "<mujoco model='base'>" + "<body/>" * 400 + "</mujoco>"
            g.create_dataset("actions", data=r.uniform(-1, 1, (t_len, 7)))
            g.create_dataset("rewards", data=np.zeros(t_len))
            dones = np.zeros(t_len, dtype=np.int64)
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
            g.create_dataset("states", data=r.normal(size=(t_len, 32)))
            for grp in ("obs", "next_obs"):
                o = g.create_group(grp)
                agent = r.integers(0, 256, (t_len, size, size, 3), dtype=np.uint8)
                o.create_dataset("agentview_image",
                                 data=agent if frames is None or grp == "next_obs" else frames(agent),
                                 chunks=(1, size, size, 3), compression="gzip")
                o.create_dataset("robot0_eye_in_hand_image",
                                 data=r.integers(0, 256, (t_len, size, size, 3), dtype=np.uint8))
                o.create_dataset("object", data=r.normal(size=(t_len, 10)))
                o.create_dataset("robot0_eef_pos", data=r.normal(size=(t_len, 3)))
                o.create_dataset("robot0_eef_quat", data=r.normal(size=(t_len, 4)))
                o.create_dataset("robot0_gripper_qpos", data=r.normal(size=(t_len, 2)))
                o.create_dataset("robot0_joint_pos", data=r.normal(size=(t_len, 7)))
            total += t_len
        data.attrs["total"] = total
        env = env_args_json()
        data.attrs["env_args"] = np.bytes_(env.encode()) if env_args_fixed else env
        names = [f"demo_{k}" for k in range(n)]
        n_valid = max(1, n // 10)
        _strings(f, "mask/train", names[: n - n_valid], masks)
        _strings(f, "mask/valid", names[n - n_valid :], masks)
        _strings(f, "mask/20_percent", names[: max(1, n // 5)], masks)


def _zarr_variant(out: str, name: str, img: npt.NDArray[Any]) -> None:
    arrays, ends = pusht_arrays(EPISODE_LENGTHS, SIZE)
    arrays["img"] = img
    write_replay_zarr(os.path.join(out, name), arrays, ends, img_chunk=4)


def main() -> None:
    out = sys.argv[1]
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    arrays, _ = pusht_arrays(EPISODE_LENGTHS, SIZE)
    img = arrays["img"]
    _zarr_variant(out, "pusht_f32.zarr", img)
    _zarr_variant(out, "pusht_u8.zarr", img.astype(np.uint8))
    _zarr_variant(out, "pusht_f64.zarr", img.astype(np.float64))
    base = np.minimum(img, 254)
    offs = np.array([0.5, 0.49, 0.51, 0.5], dtype=np.float32)
    halves = (base + offs[(np.arange(img.size) % 4)].reshape(img.shape)).astype(np.float32)
    _zarr_variant(out, "pusht_halves_f32.zarr", halves)
    _zarr_variant(out, "pusht_halves_rint_u8.zarr", np.rint(halves).astype(np.uint8))
    _zarr_variant(out, "pusht_unit.zarr", img / np.float32(255))
    for name, idx, v in [("over", (9, 2, 3, 1), 256.0), ("neg", (0, 15, 0, 2), -1.0),
                         ("nan", (14, 0, 7, 0), np.nan), ("inf", (3, 3, 3, 0), np.inf)]:
        bad = img.copy()
        bad[idx] = v
        _zarr_variant(out, f"pusht_{name}.zarr", bad)
    _zarr_variant(out, "pusht_int16.zarr", img.astype(np.int16))
    lengths = [2 + k % 3 for k in range(11)]
    for kind in ("fixed", "vlen"):
        write_robomimic(os.path.join(out, f"robomimic_{kind}.hdf5"), lengths, SIZE, masks=kind)
    write_robomimic(os.path.join(out, "robomimic_vlen_ascii.hdf5"), lengths, SIZE,
                    masks="vlen_ascii", env_args_fixed=True,
                    frames=lambda a: a.astype(np.float32))
    write_robomimic(os.path.join(out, "robomimic_unit.hdf5"), lengths, SIZE,
                    frames=lambda a: a.astype(np.float32) / 255)
    print(f"wrote published-layout datasets to {out}")


if __name__ == "__main__":
    main()
