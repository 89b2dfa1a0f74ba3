"""Writes the small datasets that mtdp_node/tests/dataset.rs reads with the Rust readers.

Usage: python make_datasets.py OUT_DIR

Uses the packages users make these files with: zarr v2 (`zarr<3`, as diffusion_policy's
ReplayBuffer), h5py (as robomimic), numpy. Every value follows a formula the Rust test recomputes:

- pusht.zarr: episodes of 5, 3, 7 steps (N = 15), diffusion_policy's PushT layout
    data/img      (N, 96, 96, 3) uint8   (7i + 3h + 5w + 11c) % 256   blosc lz4, chunks of 4 steps
    data/state    (N, 5) float32         i + k / 10                   blosc zstd bitshuffle
    data/keypoint (N, 9, 2) float32      100 i + 2 p + c + 0.25       zstd, chunks of 6
    data/action   (N, 2) float32         10 i + j + 0.5               gzip, chunks of 4
    data/velocity (N, 2) float64         -i - j / 4                   uncompressed
    meta/episode_ends int64 [5, 8, 15]
- bad_*.zarr: the same with one defect each (ragged / unsorted ends, NaN action, short state).
- robomimic.hdf5: demo_0 .. demo_10 (created in shuffled order), demo k has T = 2 + k % 3 steps
    actions                 (T, 7) float64   1000 k + 10 t + j
    obs/robot0_eef_pos      (T, 3) float64   k + t / 10 + j / 100
    obs/robot0_gripper_qpos (T, 2) float32   -k - t / 2 - j
    obs/agentview_image     (T, 84, 84, 3) uint8  (13k + 7t + h + 2w + 3c) % 256, gzip chunks
    data.attrs["env_args"] JSON; mask/train (demo_0..demo_8) and mask/valid (demo_9, demo_10)
- bad robomimic files: NaN action in demo_3, demo_4 eef_pos one step short.
- numpy_rng.json: numpy's PCG64 raw outputs and diffusion_policy's get_val_mask /
  downsample_mask results (as index lists) for a few seeds.
"""

import json
import os
import shutil
import sys

import h5py
import numcodecs
import numpy as np
import zarr

assert int(zarr.__version__.split(".")[0]) < 3, "needs zarr<3 (diffusion_policy's zarr v2)"

EPISODE_LENGTHS = [5, 3, 7]


def pusht_arrays(n):
    i = np.arange(n)
    h = np.arange(96)
    c = np.arange(3)
    img = (7 * i[:, None, None, None] + 3 * h[None, :, None, None]
           + 5 * h[None, None, :, None] + 11 * c[None, None, None, :]) % 256
    state = i[:, None] + np.arange(5)[None, :] / 10
    p = np.arange(9)[None, :, None]
    keypoint = 100 * i[:, None, None] + 2 * p + np.arange(2)[None, None, :] + 0.25
    action = 10 * i[:, None] + np.arange(2)[None, :] + 0.5
    velocity = -i[:, None] - np.arange(2)[None, :] / 4
    return {
        "img": img.astype(np.uint8),
        "state": state.astype(np.float32),
        "keypoint": keypoint.astype(np.float32),
        "action": action.astype(np.float32),
        "velocity": velocity.astype(np.float64),
    }


def write_zarr(path, arrays, episode_ends):
    root = zarr.open_group(zarr.DirectoryStore(path), mode="w")
    data = root.require_group("data")
    meta = root.require_group("meta")
    blosc_lz4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
    blosc_zstd = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)
    codecs = {
        "img": (blosc_lz4, 4),
        "state": (blosc_zstd, 4),
        "keypoint": (numcodecs.Zstd(level=3), 6),
        "action": (numcodecs.GZip(level=5), 4),
        "velocity": (None, 100),
    }
    for k, v in arrays.items():
        comp, chunk = codecs[k]
        data.array(k, v, chunks=(chunk,) + v.shape[1:], compressor=comp)
    meta.array("episode_ends", np.asarray(episode_ends, dtype=np.int64), compressor=None)


def write_robomimic(path, n_demos=11, nan_demo=None, short_demo=None):
    order = list(range(n_demos))
    np.random.default_rng(0).shuffle(order)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for k in order:
            t_len = 2 + k % 3
            t = np.arange(t_len)
            g = data.create_group(f"demo_{k}")
            actions = 1000 * k + 10 * t[:, None] + np.arange(7)[None, :]
            actions = actions.astype(np.float64)
            if k == nan_demo:
                actions[1, 2] = np.nan
            g.create_dataset("actions", data=actions)
            g.create_dataset("rewards", data=np.zeros(t_len))
            eef = k + t[:, None] / 10 + np.arange(3)[None, :] / 100
            if k == short_demo:
                eef = eef[:-1]
            g.create_dataset("obs/robot0_eef_pos", data=eef.astype(np.float64))
            grip = -k - t[:, None] / 2 - np.arange(2)[None, :]
            g.create_dataset("obs/robot0_gripper_qpos", data=grip.astype(np.float32))
            hh = np.arange(84)
            img = (13 * k + 7 * t[:, None, None, None] + hh[None, :, None, None]
                   + 2 * hh[None, None, :, None] + 3 * np.arange(3)[None, None, None, :]) % 256
            g.create_dataset("obs/agentview_image", data=img.astype(np.uint8),
                             chunks=(1, 84, 84, 3), compression="gzip")
            g.attrs["num_samples"] = t_len
            total += t_len
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}})
        train = [f"demo_{k}" for k in range(n_demos - 2)]
        valid = [f"demo_{k}" for k in range(n_demos - 2, n_demos)]
        f.create_dataset("mask/train", data=np.array(train, dtype="S"))
        f.create_dataset("mask/valid", data=np.array(valid, dtype="S"))


def val_mask(n_episodes, val_ratio, seed):
    # diffusion_policy.common.sampler.get_val_mask
    mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0:
        return mask
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    mask[np.random.default_rng(seed=seed).choice(n_episodes, size=n_val, replace=False)] = True
    return mask


def downsample(mask, max_n, seed):
    # diffusion_policy.common.sampler.downsample_mask
    if max_n is None or np.sum(mask) <= max_n:
        return mask
    on = np.nonzero(mask)[0]
    pick = np.random.default_rng(seed=seed).choice(len(on), size=int(max_n), replace=False)
    out = np.zeros_like(mask)
    out[on[pick]] = True
    return out


def rng_cases():
    raw = {str(s): [int(x) for x in np.random.PCG64(s).random_raw(4)]
           for s in [0, 1, 42, 2**32 + 5]}
    val = []
    for n, r, s in [(10, 0.1, 42), (100, 0.02, 42), (7, 0.5, 0), (206, 0.02, 42),
                    (5, 0.3, 1), (2, 0.9, 1), (1, 0.5, 0), (20000, 0.1, 3), (50, 0.0, 1)]:
        val.append({"n": n, "ratio": r, "seed": s,
                    "val": np.nonzero(val_mask(n, r, s))[0].tolist()})
    down = []
    for n, r, max_n, s in [(100, 0.1, 50, 42), (206, 0.02, 90, 42), (20000, 0.1, 5000, 3),
                           (10, 0.1, 20, 0)]:
        train = downsample(~val_mask(n, r, s), max_n, s)
        down.append({"n": n, "ratio": r, "max_n": max_n, "seed": s,
                     "train": np.nonzero(train)[0].tolist()})
    return {"pcg64_raw": raw, "val_mask": val, "downsample": down}


def main():
    out = sys.argv[1]
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    ends = np.cumsum(EPISODE_LENGTHS)
    n = int(ends[-1])
    write_zarr(os.path.join(out, "pusht.zarr"), pusht_arrays(n), ends)
    write_zarr(os.path.join(out, "bad_ragged.zarr"), pusht_arrays(n), [5, 8, 14])
    write_zarr(os.path.join(out, "bad_unsorted.zarr"), pusht_arrays(n), [5, 3, 15])
    nan = pusht_arrays(n)
    nan["action"][9, 1] = np.nan
    write_zarr(os.path.join(out, "bad_nan.zarr"), nan, ends)
    short = pusht_arrays(n)
    short["state"] = short["state"][:-1]
    write_zarr(os.path.join(out, "bad_lengths.zarr"), short, ends)
    write_robomimic(os.path.join(out, "robomimic.hdf5"))
    write_robomimic(os.path.join(out, "robomimic_nan.hdf5"), nan_demo=3)
    write_robomimic(os.path.join(out, "robomimic_short.hdf5"), short_demo=4)
    with open(os.path.join(out, "numpy_rng.json"), "w") as f:
        json.dump(rng_cases(), f)
    print(f"wrote test datasets to {out}")


if __name__ == "__main__":
    main()
