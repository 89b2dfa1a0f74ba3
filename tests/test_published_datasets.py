"""The shipped training configs on the datasets as the libraries publish them (issue 13, part 6).

Writes, with zarr v2 / h5py / numpy (the writers of `mtdp_node/tests/py/make_published_datasets.py`):
a PushT replay zarr in diffusion_policy's published layout (`data/img` FLOAT32 holding 0..255,
as `pusht_cchi_v7_replay.zarr`) and the same data with uint8 frames, at 96x96 and 64x64; and
robomimic's released HDF5 layout (`obs/<camera>_image` uint8, `obs/object`, `mask/*` as
fixed-length `|S8` and as variable-length strings, `env_args` JSON). Then runs the configs of
`config/train/` unchanged but for `--dataset`, `--max-steps` and `--out` through `mtdp train`
and checks that the float32 and uint8 copies give bit-identical training states (every tensor
of `latest.state.safetensors` and `latest.safetensors`), and that frames scaled to [0, 1], out
of [0, 255] or NaN are refused with exit status 1 and the key named.

The binary is `$MTDP_BIN` (default the release build, `target/release/mtdp`; `make test-python`
passes the dev build). `$MTDP_PUBLISHED_STEPS` (default 2) sets `--max-steps`.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
MTDP = Path(os.environ.get("MTDP_BIN", REPO / "target" / "release" / "mtdp"))
STEPS = int(os.environ.get("MTDP_PUBLISHED_STEPS", "2"))
CONFIGS = REPO / "config" / "train"
# five episodes (one held out by val_ratio 0.02), enough windows for a batch of 64
EPISODES = (24, 20, 26, 22, 18)
LIFT_DEMOS = (14, 12, 16, 13, 15, 12)


def _writers() -> ModuleType:
    path = REPO / "mtdp_node" / "tests" / "py" / "make_published_datasets.py"
    spec = importlib.util.spec_from_file_location("make_published_datasets", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


writers = _writers()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("published")
    for size in (96, 64):
        arrays, ends = writers.pusht_arrays(EPISODES, size, seed=size)
        img = arrays["img"]
        assert img.dtype == np.float32 and img.max() > 1
        variants: dict[str, Any] = {
            "f32": img,
            "u8": img.astype(np.uint8),
            "unit": img / np.float32(255),
        }
        over = img.copy()
        over[30, 5, 6, 2] = 300.0
        variants["over"] = over
        nan = img.copy()
        nan[7, 0, 1, 0] = np.nan
        variants["nan"] = nan
        for name, frames in variants.items():
            writers.write_replay_zarr(
                str(d / f"pusht_{size}_{name}.zarr"), {**arrays, "img": frames}, ends, img_chunk=32
            )
    for kind in ("fixed", "vlen", "vlen_ascii"):
        writers.write_robomimic(str(d / f"lift_{kind}.hdf5"), LIFT_DEMOS, 64, masks=kind)
    writers.write_robomimic(
        str(d / "lift_unit.hdf5"), LIFT_DEMOS, 64, frames=lambda a: a.astype(np.float32) / 255
    )
    return d


def _train(config: str, dataset: Path, out: Path) -> subprocess.CompletedProcess[str]:
    if not MTDP.exists():
        pytest.fail(f"{MTDP} is missing: run `make setup` (or set MTDP_BIN)")
    cmd = [str(MTDP), "train", "--config", str(CONFIGS / config), "--dataset", str(dataset),
           "--max-steps", str(STEPS), "--out", str(out), "--quiet"]
    return subprocess.run(cmd, check=False, cwd=REPO, capture_output=True, text=True, timeout=1800)


def _trained(config: str, dataset: Path, out: Path) -> Path:
    r = _train(config, dataset, out)
    assert r.returncode == 0, f"{config} on {dataset.name}:\n{r.stdout}\n{r.stderr}"
    return out


def _tensors(path: Path) -> dict[str, tuple[str, tuple[int, ...], bytes]]:
    """Every tensor of a safetensors file: dtype, shape and raw bytes."""
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    body = raw[8 + n :]
    out: dict[str, tuple[str, tuple[int, ...], bytes]] = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = (t["dtype"], tuple(t["shape"]), body[a:b])
    return out


def _losses(run: Path) -> list[tuple[str, str, str]]:
    with open(run / "train_log.csv", newline="") as f:
        return [(r["step"], r["loss"], r["grad_norm"]) for r in csv.DictReader(f)]


def _assert_same_training(a: Path, b: Path) -> None:
    for name in ("latest.state.safetensors", "latest.safetensors"):
        ta, tb = _tensors(a / name), _tensors(b / name)
        assert ta, f"{a / name} holds no tensors"
        assert ta.keys() == tb.keys(), name
        differ = [k for k in ta if ta[k] != tb[k]]
        assert not differ, f"{name}: {len(differ)} tensors differ, e.g. {differ[:5]}"
    la = _losses(a)
    assert len(la) >= 1 and la == _losses(b)


@pytest.mark.parametrize(
    ("config", "size"),
    [
        # the 96x96 paper-size configs read frames the same way (their refusals are below);
        # training them here would take ~100 s each
        ("pusht_image_small_mtdp.yaml", 64),
        ("pusht_image_small_dp_transformer.yaml", 64),
    ],
)
def test_float32_and_uint8_pusht_frames_train_identically(
    config: str, size: int, data: Path, tmp_path: Path
) -> None:
    f32 = _trained(config, data / f"pusht_{size}_f32.zarr", tmp_path / "f32")
    u8 = _trained(config, data / f"pusht_{size}_u8.zarr", tmp_path / "u8")
    _assert_same_training(f32, u8)


# The lowdim configs read the same arrays (`keypoint`, `state`, `action`: layout pusht_lowdim)
# whatever their model. The DP-UNet / MUDP ones (reference engine) are left out: in the dev
# build candle 0.11's conv_transpose1d (the backward of their conv1d) panics on an integer
# underflow that the release build wraps around to the right length.
LOWDIM_CONFIGS = ["pusht_lowdim_mtdp.yaml", "pusht_lowdim_dp_transformer.yaml", "pusht_lowdim_dp_dit.yaml"]


@pytest.mark.parametrize("config", LOWDIM_CONFIGS)
def test_lowdim_configs_run_on_the_published_pusht_zarr(
    config: str, data: Path, tmp_path: Path
) -> None:
    run = _trained(config, data / "pusht_96_f32.zarr", tmp_path / "run")
    assert _tensors(run / "latest.safetensors")


def test_lift_config_runs_on_robomimic_layouts_with_both_mask_kinds(
    data: Path, tmp_path: Path
) -> None:
    config = "robosuite_lift_image_mtdp.yaml"
    fixed = _trained(config, data / "lift_fixed.hdf5", tmp_path / "fixed")
    for kind in ("vlen", "vlen_ascii"):
        # the masks do not enter training (the split is val_ratio's): the same states
        _assert_same_training(fixed, _trained(config, data / f"lift_{kind}.hdf5", tmp_path / kind))


@pytest.mark.parametrize(
    ("dataset", "config", "want"),
    [
        ("pusht_64_unit.zarr", "pusht_image_small_mtdp.yaml", ["data/img", "[0, 1]", "255"]),
        ("pusht_96_unit.zarr", "pusht_image_mtdp.yaml", ["data/img", "[0, 1]", "255"]),
        ("pusht_64_over.zarr", "pusht_image_small_mtdp.yaml",
         ["data/img", "300", "[30, 5, 6, 2]", "outside [0, 255]"]),
        ("pusht_96_nan.zarr", "pusht_image_dp_transformer.yaml",
         ["data/img", "NaN", "[7, 0, 1, 0]"]),
        ("lift_unit.hdf5", "robosuite_lift_image_mtdp.yaml",
         ["data/demo_0/obs/agentview_image", "[0, 1]", "255"]),
    ],
)
def test_bad_float_frames_are_refused_naming_the_key(
    dataset: str, config: str, want: list[str], data: Path, tmp_path: Path
) -> None:
    r = _train(config, data / dataset, tmp_path / "run")
    assert r.returncode != 0, r.stdout
    for w in want:
        assert w in r.stderr, f"stderr lacks {w!r}:\n{r.stderr}"
    assert "panicked" not in r.stderr, r.stderr
    assert not (tmp_path / "run" / "latest.safetensors").exists()
