"""Training throughput of the PyTorch side (samples/s), for `benches/compare.sh --train`.

One training step as diffusion_policy's workspaces do it: random timesteps, DDPM `add_noise`,
epsilon MSE loss, backward, AdamW, then an EMA update (diffusion_policy's EMAModel, power 0.75).
The batch is random tensors of the PushT shapes, already in memory: data loading and
normalization are not timed. samples/s = batch / median step time over `--steps` steps after
`--warmup` steps. One JSON line per (model, size, threads, precision).

Models: `dp_transformer` (diffusion_policy's TransformerForDiffusion, from `--dp-src`), `mtdp`
(our MTDP port, benches/torch_models.py), `dp_unet` (diffusion_policy's ConditionalUnet1D) and
`mudp` (our MUDP port: that UNet with the second block of every down / up stage replaced by a
Modulated Attention block).

Sizes (each row's our-side config is named in benches/README.md):
- `ours`: config/train/pusht_lowdim_{mtdp,dp_transformer}.yaml, lowdim PushT (obs 20 per step,
  To 2, horizon 16, action 2), 4 layers, n_emb 128, batch 64, no dropout;
- `reference`: diffusion_policy's lowdim PushT transformer, 8 layers, n_emb 256, batch 256,
  p_drop_attn 0.01;
- `image_small`: config/train/pusht_image_small_{mtdp,dp_transformer}.yaml: two 64x64 frames
  per sample, random 58x58 crops, a ResNet-18 GN trunk at width 16 (stages 16/32/64/128) +
  SpatialSoftmax(32) -> 64, plus agent_pos (cond 66), horizon 10, 4 layers, n_emb 128,
  p_drop_attn 0.1, batch 32;
- `image`: config/train/pusht_image_{mtdp,dp_transformer}.yaml, the paper's image config: two
  96x96 frames, random 84x84 crops, ResNet-18 GN at full width (64/128/256/512) +
  SpatialSoftmax(32) -> 64, plus agent_pos, horizon 10, 8 layers, n_emb 256, p_drop_attn 0.3,
  batch 64;
- `unet` (dp_unet and mudp only): config/train/pusht_lowdim_{dp_unet,mudp}.yaml, lowdim PushT
  at a CPU size: down_dims 128/256/512, kernel 5, 8 groups, FiLM scale + bias, step embedding
  128, obs as global condition (To 2 x 20), horizon 16, batch 256; MUDP's blocks 4 heads, FFN
  4x. Optimizer as diffusion_policy's UNet workspaces: AdamW lr 1e-4, betas 0.95 / 0.999,
  weight decay 1e-6.

The transformers use the reference's `configure_optimizers` (AdamW lr 1e-4, betas 0.9 / 0.95,
weight decay 1e-3 on Linear / attention weights; MTDP the same decay on every parameter); the
image encoder (weight decay 1e-6) trains with the rest, as in diffusion_policy. The ResNet is
torchvision's ResNet-18 structure with every BatchNorm a GroupNorm(C/16) and `width` channels
in the stem (torchvision's is 64), built here so that the narrow trunk exists too.

Precisions: `f32`, and `bf16` = forward and loss under `torch.autocast("cpu",
dtype=torch.bfloat16)` (oneDNN runs the matrix products and convolutions in bfloat16; on a CPU
with AMX on its AMX tiles), backward from there, f32 master weights, AdamW and EMA in f32 (the
standard mixed-precision recipe; no loss scaling is needed with bfloat16).

  python benches/torch_train.py --dp-src /work/dp_src [--models dp_transformer,mtdp]
      [--sizes ours,reference] [--threads 1,2] [--precision f32,bf16] [--steps 20] [--warmup 3]

Model / size pairs that do not exist (a transformer at `unet`, a UNet at a transformer size)
are skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torch_models

TRANSFORMERS = ("dp_transformer", "mtdp")
UNETS = ("dp_unet", "mudp")
PRECISIONS = ("f32", "bf16")
TO, ACT, AGENT_POS = 2, 2, 2


@dataclass(frozen=True)
class Vision:
    """The image path of a size: frames per camera, crop, trunk width, keypoints, features."""

    image: int
    crop: int
    width: int
    keypoints: int = 32
    features: int = 64


@dataclass(frozen=True)
class TrainSize:
    batch: int
    horizon: int = 16
    cond: int = 20
    # transformers
    n_layer: int = 4
    n_emb: int = 128
    p_drop_attn: float = 0.0
    vision: Vision | None = None
    # UNets
    down_dims: tuple[int, ...] = ()
    kernel: int = 5
    groups: int = 8
    step_dim: int = 128

    @property
    def unet(self) -> bool:
        return bool(self.down_dims)


SIZES = {
    "ours": TrainSize(batch=64, n_layer=4, n_emb=128),
    "reference": TrainSize(batch=256, n_layer=8, n_emb=256, p_drop_attn=0.01),
    "image_small": TrainSize(
        batch=32, horizon=10, cond=66, n_layer=4, n_emb=128, p_drop_attn=0.1, vision=Vision(64, 58, 16)
    ),
    "image": TrainSize(
        batch=64, horizon=10, cond=66, n_layer=8, n_emb=256, p_drop_attn=0.3, vision=Vision(96, 84, 64)
    ),
    "unet": TrainSize(batch=256, horizon=16, cond=20, down_dims=(128, 256, 512), kernel=5, groups=8, step_dim=128),
}


class SpatialSoftmax(nn.Module):
    """robomimic's keypoint head: 1x1 conv to K maps, softmax over the map, expected (x, y)."""

    def __init__(self, channels: int, keypoints: int, out: int) -> None:
        super().__init__()
        self.nets = nn.Conv2d(channels, keypoints, 1)
        self.out = nn.Linear(2 * keypoints, out)

    def forward(self, x: Tensor) -> Tensor:
        _b, _, h, w = x.shape
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        attn = F.softmax(self.nets(x).flatten(2).float(), dim=-1)  # (B, K, h*w)
        kx = (attn * xs.reshape(1, 1, -1)).sum(-1)
        ky = (attn * ys.reshape(1, 1, -1)).sum(-1)
        return self.out(torch.stack([kx, ky], dim=-1).flatten(1))


def gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(c // 16, c)


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock with GroupNorm(C/16) norms."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = gn(cout)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), gn(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


def image_encoder(v: Vision) -> nn.Module:
    """ResNet-18 GN trunk at `v.width` (stages w, 2w, 4w, 8w; torchvision's layout and names:
    width 64 is torchvision's resnet18 with `replace_bn_with_gn`) up to layer4, then the
    SpatialSoftmax head: (N, 3, crop, crop) -> (N, features)."""
    w = v.width
    layers: list[nn.Module] = [nn.Conv2d(3, w, 7, 2, 3, bias=False), gn(w), nn.ReLU(), nn.MaxPool2d(3, 2, 1)]
    cin = w
    for i, cout in enumerate((w, 2 * w, 4 * w, 8 * w)):
        stride = 1 if i == 0 else 2
        layers.append(nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)))
        cin = cout
    return nn.Sequential(nn.Sequential(*layers), SpatialSoftmax(8 * w, v.keypoints, v.features))


def random_crop(x: Tensor, v: Vision) -> Tensor:
    """One random crop x crop window per image, as diffusion_policy's CropRandomizer does."""
    n = x.shape[0]
    i = torch.randint(0, v.image - v.crop + 1, (n,))
    j = torch.randint(0, v.image - v.crop + 1, (n,))
    return torch.stack([x[k, :, i[k] : i[k] + v.crop, j[k] : j[k] + v.crop] for k in range(n)])


def build(model: str, s: TrainSize) -> nn.Module:
    if model == "dp_transformer":
        from diffusion_policy.model.diffusion.transformer_for_diffusion import (
            TransformerForDiffusion,
        )

        return TransformerForDiffusion(
            input_dim=ACT,
            output_dim=ACT,
            horizon=s.horizon,
            n_obs_steps=TO,
            cond_dim=s.cond,
            n_layer=s.n_layer,
            n_head=4,
            n_emb=s.n_emb,
            p_drop_emb=0.0,
            p_drop_attn=s.p_drop_attn,
            causal_attn=True,
            time_as_cond=True,
            obs_as_cond=True,
            n_cond_layers=0,
        )
    if model == "mtdp":
        size = torch_models.TransformerSize(
            input_dim=ACT, horizon=s.horizon, n_obs_steps=TO, cond_dim=s.cond, n_layer=s.n_layer, n_emb=s.n_emb
        )
        return torch_models.Mtdp(size, "m_self_attention")
    if model in UNETS:
        u = torch_models.UnetSize(
            input_dim=ACT,
            horizon=s.horizon,
            n_obs_steps=TO,
            cond_dim=s.cond,
            step_dim=s.step_dim,
            down_dims=s.down_dims,
            kernel=s.kernel,
            groups=s.groups,
        )
        return torch_models.dp_unet(u) if model == "dp_unet" else torch_models.mudp(u)
    raise SystemExit(f"unknown model {model!r} ({', '.join(TRANSFORMERS + UNETS)})")


def fits(model: str, s: TrainSize) -> bool:
    """Whether `model` exists at size `s` (UNets only at the UNet size and vice versa)."""
    return (model in UNETS) == s.unet


def optimizer(model: str, net: nn.Module, encoder: nn.Module | None) -> torch.optim.Optimizer:
    if model in UNETS:
        # diffusion_policy's UNet workspaces (train_diffusion_unet_*_workspace.yaml)
        return torch.optim.AdamW(net.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    enc: list[dict[str, Any]] = [] if encoder is None else [{"params": list(encoder.parameters()), "weight_decay": 1e-6}]
    if model == "dp_transformer":
        dp_net: Any = net  # TransformerForDiffusion: its own weight-decay groups
        groups = dp_net.configure_optimizers(learning_rate=1e-4, weight_decay=1e-3, betas=(0.9, 0.95)).param_groups
        return torch.optim.AdamW(list(groups) + enc, lr=1e-4, betas=(0.9, 0.95))
    return torch.optim.AdamW(
        [{"params": list(net.parameters()), "weight_decay": 1e-3}, *enc], lr=1e-4, betas=(0.9, 0.95)
    )


def autocast(precision: str) -> contextlib.AbstractContextManager[Any]:
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if precision == "f32":
        return contextlib.nullcontext()
    raise SystemExit(f"unknown precision {precision!r} ({', '.join(PRECISIONS)})")


@contextlib.contextmanager
def threads_set(n: int) -> Iterator[None]:
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def bench(model: str, size_name: str, threads: int, precision: str, steps: int, warmup: int) -> dict[str, Any]:
    from diffusers import DDPMScheduler
    from diffusion_policy.model.diffusion.ema_model import EMAModel

    s = SIZES[size_name]
    with threads_set(threads):
        torch.manual_seed(0)
        net = build(model, s)
        v = s.vision
        # the image configs: the encoder (trained with the rest) and the camera frames it sees
        encoder = image_encoder(v) if v is not None else None
        images = torch.rand(s.batch * TO, 3, v.image, v.image) if v is not None else None
        both = nn.ModuleList([net] + ([encoder] if encoder is not None else []))
        both.train()
        opt = optimizer(model, net, encoder)
        ema = EMAModel(copy.deepcopy(both), power=0.75)
        sched: Any = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
        action = torch.randn(s.batch, s.horizon, ACT)
        obs = torch.randn(s.batch, TO, s.cond)
        agent_pos = torch.randn(s.batch, TO, AGENT_POS)
        times: list[float] = []
        for i in range(steps + warmup):
            t0 = time.perf_counter()
            noise = torch.randn_like(action)
            ts = torch.randint(0, 100, (s.batch,))
            noisy = sched.add_noise(action, noise, ts)
            with autocast(precision):
                if encoder is not None and images is not None and v is not None:
                    feats = encoder(random_crop(images, v) * 2.0 - 1.0).reshape(s.batch, TO, v.features)
                    obs = torch.cat([feats, agent_pos.to(feats.dtype)], dim=-1)
                pred = torch_models.forward(model, net, noisy, ts, obs)
                loss = F.mse_loss(pred.float(), noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            ema.step(both)
            if i >= warmup:
                times.append(time.perf_counter() - t0)
            if not torch.isfinite(loss):
                raise SystemExit(f"{model} {size_name} {precision}: loss is {loss.item()}")
    med = sorted(times)[len(times) // 2]
    out: dict[str, Any] = {
        "model": model,
        "size": size_name,
        "threads": threads,
        "precision": precision,
        "batch": s.batch,
        "horizon": s.horizon,
        "params": sum(p.numel() for p in both.parameters()),
        "step_s_median": med,
        "samples_per_s": s.batch / med,
        "steps": steps,
        "loss_last": loss.item(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }
    if s.unet:
        out["down_dims"] = list(s.down_dims)
    else:
        out["n_layer"], out["n_emb"] = s.n_layer, s.n_emb
    if v is not None:
        out["image"], out["crop"], out["vision_width"] = v.image, v.crop, v.width
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dp-src", default=None, help="diffusion_policy source tree (default $DP_SRC)")
    ap.add_argument("--models", default="dp_transformer,mtdp", help=f"comma-separated: {','.join(TRANSFORMERS + UNETS)}")
    ap.add_argument("--sizes", default="ours,reference", help=f"comma-separated: {','.join(SIZES)}")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--precision", default="f32,bf16", help="comma-separated: f32 and/or bf16 (CPU autocast)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args()
    torch_models.import_dp(a.dp_src)
    for size in a.sizes.split(","):
        if size not in SIZES:
            raise SystemExit(f"unknown size {size!r} ({', '.join(SIZES)})")
    for p in a.precision.split(","):
        autocast(p)
    for m in a.models.split(","):
        for size in a.sizes.split(","):
            if not fits(m, SIZES[size]):
                continue
            for th in a.threads.split(","):
                for p in a.precision.split(","):
                    print(json.dumps(bench(m, size, int(th), p, a.steps, a.warmup)), flush=True)


if __name__ == "__main__":
    main()
