"""Inference benchmark of the PyTorch side, printing the same JSON lines as `mtdp bench --json`.

Measures, at batch 1 on the CPU with `--threads` threads, one network forward and one action
chunk (the whole denoising loop from Gaussian noise, as diffusion_policy's `conditional_sample`,
with the observation features already encoded: `mtdp bench` times the same, without the vision
encoder) for:

- `dp_transformer`, `dp_unet`: diffusion_policy's own TransformerForDiffusion and
  ConditionalUnet1D, imported at run time from its source tree (`--dp-src PATH` or $DP_SRC);
- `mtdp:<variant>`, `dp_dit`, `mudp`: our networks, for which no public reference exists, in the
  torch ports of `benches/torch_models.py` (parity with the Rust forward: `torch_models.py
  --parity`).

Sizes are those of our `paper-image` preset (`mtdp_node/src/presets.rs`); samplers are diffusers'
DDPMScheduler / DDIMScheduler / DPMSolverMultistepScheduler with diffusion_policy's settings
(100 train steps, squaredcos_cap_v2, clip_sample, epsilon). Each (model, sampler) runs in its own
process, as `mtdp bench` does, so that `peak_rss_mb` is that configuration's.

  python benches/torch_reference.py --dp-src /work/dp_src [--models dp_transformer,mtdp] \
      [--samplers ddpm:100,ddim:10] [--runs 20] [--unet-runs 3] [--threads 2]

Needs torch, diffusers, einops, safetensors (NOT project dependencies: a throwaway venv).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torch_models

ALL_MODELS = [
    "dp_transformer",
    *[f"mtdp:{v}" for v in torch_models.VARIANTS],
    "dp_dit",
    "dp_unet",
    "mudp",
]
ALL_SAMPLERS = "ddpm:100,ddim:10,ddim:16,ddim:60,dpmpp:10"
UNETS = ("dp_unet", "mudp")


def percentile(v: list[float], q: float) -> float:
    """The same rank rule as `mtdp bench` (nearest rank, index round((n - 1) q))."""
    if not v:
        return float("nan")
    s = sorted(v)
    return s[round((len(s) - 1) * q)]


def scheduler(kind: str) -> Any:
    """diffusers' scheduler with diffusion_policy's noise settings."""
    from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

    common: dict[str, Any] = {
        "num_train_timesteps": 100,
        "beta_start": 0.0001,
        "beta_end": 0.02,
        "beta_schedule": "squaredcos_cap_v2",
        "prediction_type": "epsilon",
    }
    if kind == "ddpm":
        return DDPMScheduler(**common, variance_type="fixed_small", clip_sample=True)
    if kind == "ddim":
        return DDIMScheduler(**common, clip_sample=True, set_alpha_to_one=True, steps_offset=0)
    if kind == "dpmpp":
        return DPMSolverMultistepScheduler(**common, algorithm_type="dpmsolver++", solver_order=2)
    raise SystemExit(f"unknown sampler {kind!r} (ddpm, ddim, dpmpp)")


def build(model: str, dp_src: str | None) -> tuple[nn.Module, int, str]:
    """(network, horizon, what it is) at the paper-image size."""
    if model in ("dp_transformer", "dp_unet"):
        torch_models.import_dp(dp_src)
    if model == "dp_transformer":
        from diffusion_policy.model.diffusion.transformer_for_diffusion import (
            TransformerForDiffusion,
        )

        s = torch_models.TransformerSize()
        net = TransformerForDiffusion(
            input_dim=s.input_dim,
            output_dim=s.input_dim,
            horizon=s.horizon,
            n_obs_steps=s.n_obs_steps,
            cond_dim=s.cond_dim,
            n_layer=s.n_layer,
            n_head=s.n_head,
            n_emb=s.n_emb,
            p_drop_emb=0.0,
            p_drop_attn=0.3,
            causal_attn=True,
            time_as_cond=True,
            obs_as_cond=True,
            n_cond_layers=0,
        )
        return net, s.horizon, "diffusion_policy reference"
    if model == "dp_unet":
        u = torch_models.UnetSize()
        return torch_models.dp_unet(u), u.horizon, "diffusion_policy reference"
    net, horizon = torch_models.build(model, dp_src)
    return net, horizon, "our torch port (benches/torch_models.py)"


def bench_one(a: argparse.Namespace) -> dict[str, Any]:
    """Times one (model, sampler) in this process."""
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net, horizon, what = build(a.model, a.dp_src)
    net.eval()
    runs = a.unet_runs if a.model in UNETS else a.runs
    kind, steps = a.sampler.split(":")
    sched = scheduler(kind)
    gen = torch.Generator().manual_seed(0)
    cond = torch.randn(1, 2, torch_models.TransformerSize().cond_dim, generator=gen)
    x = torch.randn(1, horizon, 2, generator=gen)
    t50 = torch.tensor(50)

    def fwd(sample: Tensor, t: Tensor) -> Tensor:
        return torch_models.forward(a.model, net, sample, t, cond)

    with torch.inference_mode():
        fw: list[float] = []
        for i in range(runs + a.warmup):
            s = time.perf_counter()
            fwd(x, t50).sum().item()
            if i >= a.warmup:
                fw.append((time.perf_counter() - s) * 1e3)
        chunk: list[float] = []
        for i in range(max(runs, 1) + min(a.warmup, 2)):
            s = time.perf_counter()
            traj = torch.randn(1, horizon, 2, generator=gen)
            sched.set_timesteps(int(steps))
            for t in sched.timesteps:
                out = fwd(traj, t)
                traj = sched.step(out, t, traj, generator=gen).prev_sample
            traj.sum().item()
            if i >= min(a.warmup, 2):
                chunk.append((time.perf_counter() - s) * 1e3)
    return {
        "model": a.model,
        "params": sum(p.numel() for p in net.parameters()),
        "sampler": kind,
        "steps": int(steps),
        "runs": runs,
        "threads": torch.get_num_threads(),
        "forward_ms_median": percentile(fw, 0.5),
        "forward_ms_p90": percentile(fw, 0.9),
        "chunk_ms_median": percentile(chunk, 0.5),
        "chunk_ms_p90": percentile(chunk, 0.9),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "impl": what,
        "torch": torch.__version__,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dp-src", default=None, help="diffusion_policy source tree (default $DP_SRC)")
    ap.add_argument("--models", default=",".join(ALL_MODELS), help="comma-separated family[:variant]")
    ap.add_argument("--samplers", default=ALL_SAMPLERS, help="comma-separated kind:steps")
    ap.add_argument("--runs", type=int, default=20, help="timed runs after warm-up (transformers)")
    ap.add_argument("--unet-runs", type=int, default=3, help="timed runs for dp_unet and mudp")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--model", help=argparse.SUPPRESS)
    ap.add_argument("--sampler", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.model:
        print(json.dumps(bench_one(a)), flush=True)
        return
    for m in a.models.split(","):
        for s in a.samplers.split(","):
            cmd = [sys.executable, __file__, "--model", m, "--sampler", s]
            for k in ("runs", "unet_runs", "warmup", "threads"):
                cmd += [f"--{k.replace('_', '-')}", str(getattr(a, k))]
            if a.dp_src:
                cmd += ["--dp-src", a.dp_src]
            r = subprocess.run(cmd, check=False)
            if r.returncode != 0:
                print(f"torch_reference: {m} {s} failed (exit {r.returncode})", file=sys.stderr)


if __name__ == "__main__":
    main()
