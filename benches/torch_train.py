"""Training throughput of the PyTorch side (samples/s), for `benches/compare.sh --train`.

One training step as diffusion_policy's lowdim transformer workspace does it: random timesteps,
DDPM `add_noise`, epsilon MSE loss, backward, AdamW (the reference's `configure_optimizers`: lr
1e-4, betas 0.9 / 0.95, weight decay 1e-3 on Linear / attention weights), then an EMA update
(diffusion_policy's EMAModel, power 0.75). The batch is random tensors of the lowdim PushT shape
(horizon 16, obs 20 per step over To = 2, action 2), already in memory: data loading and
normalization are not timed. The network is diffusion_policy's TransformerForDiffusion
(`dp_transformer`, from `--dp-src`) or our MTDP port (`mtdp`, benches/torch_models.py).

Sizes: `ours` = config/train/pusht_lowdim_{mtdp,dp_transformer}.yaml (4 layers, n_emb 128,
batch 64, no dropout); `reference` = diffusion_policy's lowdim PushT transformer (8 layers,
n_emb 256, batch 256, p_drop_attn 0.01); `image` = config/train/pusht_image_{mtdp,
dp_transformer}.yaml, the paper's image config: two 96x96 frames per sample, random 84x84
crops, torchvision's ResNet-18 with every BatchNorm replaced by GroupNorm(C/16) and a
SpatialSoftmax(32) head to 64 features (robomimic's head), plus agent_pos (cond 66), horizon 10,
8 layers, n_emb 256, batch 64 (needs torchvision). The image encoder trains with the rest, as in
diffusion_policy. samples/s = batch / median step time over `--steps` steps after `--warmup`
steps. One JSON line per (model, size, threads).

  python benches/torch_train.py --dp-src /work/dp_src [--threads 1,2] [--sizes ours,reference,image]
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torch_models


@dataclass
class TrainSize:
    n_layer: int
    n_emb: int
    batch: int
    p_drop_attn: float
    image: bool = False
    horizon: int = 16
    cond: int = 20


SIZES = {
    "ours": TrainSize(n_layer=4, n_emb=128, batch=64, p_drop_attn=0.0),
    "reference": TrainSize(n_layer=8, n_emb=256, batch=256, p_drop_attn=0.01),
    "image": TrainSize(n_layer=8, n_emb=256, batch=64, p_drop_attn=0.3, image=True, horizon=10, cond=66),
}
TO, ACT = 2, 2
IMAGE, CROP, KEYPOINTS, FEATURES, AGENT_POS = 96, 84, 32, 64, 2


class SpatialSoftmax(torch.nn.Module):
    """robomimic's keypoint head: 1x1 conv to K maps, softmax over the map, expected (x, y)."""

    def __init__(self, channels: int, keypoints: int, out: int) -> None:
        super().__init__()
        self.nets = torch.nn.Conv2d(channels, keypoints, 1)
        self.out = torch.nn.Linear(2 * keypoints, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _b, _, h, w = x.shape
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        attn = F.softmax(self.nets(x).flatten(2), dim=-1)  # (B, K, h*w)
        kx = (attn * xs.reshape(1, 1, -1)).sum(-1)
        ky = (attn * ys.reshape(1, 1, -1)).sum(-1)
        return self.out(torch.stack([kx, ky], dim=-1).flatten(1))


def image_encoder() -> torch.nn.Module:
    """torchvision ResNet-18 (no pretrained weights), GroupNorm(C/16) for every BatchNorm, the
    trunk up to layer4, then the SpatialSoftmax head: (N, 3, 84, 84) -> (N, 64)."""
    import torchvision

    def gn(module: torch.nn.Module) -> torch.nn.Module:
        for name, child in module.named_children():
            if isinstance(child, torch.nn.BatchNorm2d):
                setattr(module, name, torch.nn.GroupNorm(child.num_features // 16, child.num_features))
            else:
                gn(child)
        return module

    r = gn(torchvision.models.resnet18(weights=None))
    trunk = torch.nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2, r.layer3, r.layer4)
    return torch.nn.Sequential(trunk, SpatialSoftmax(512, KEYPOINTS, FEATURES))


def random_crop(x: torch.Tensor) -> torch.Tensor:
    """One random CROP x CROP window per image, as diffusion_policy's CropRandomizer does."""
    n = x.shape[0]
    i = torch.randint(0, IMAGE - CROP + 1, (n,))
    j = torch.randint(0, IMAGE - CROP + 1, (n,))
    return torch.stack([x[k, :, i[k] : i[k] + CROP, j[k] : j[k] + CROP] for k in range(n)])


def build(model: str, s: TrainSize) -> torch.nn.Module:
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
    raise SystemExit(f"unknown model {model!r} (dp_transformer, mtdp)")


def bench(model: str, size_name: str, threads: int, steps: int, warmup: int) -> dict[str, Any]:
    from diffusers import DDPMScheduler
    from diffusion_policy.model.diffusion.ema_model import EMAModel

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    s = SIZES[size_name]
    net = build(model, s)
    # the image config: the encoder (trained with the rest) and the batch of camera frames it sees
    vision = (image_encoder(), torch.rand(s.batch * TO, 3, IMAGE, IMAGE)) if s.image else None
    both = torch.nn.ModuleList([net] + ([vision[0]] if vision is not None else []))
    both.train()
    if model == "dp_transformer":
        groups = net.configure_optimizers(learning_rate=1e-4, weight_decay=1e-3, betas=(0.9, 0.95)).param_groups
        if vision is not None:
            groups = groups + [{"params": list(vision[0].parameters()), "weight_decay": 1e-6}]
        opt = torch.optim.AdamW(groups, lr=1e-4, betas=(0.9, 0.95))
    else:
        opt = torch.optim.AdamW(both.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-3)
    ema = EMAModel(copy.deepcopy(both), power=0.75)
    sched = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    action = torch.randn(s.batch, s.horizon, ACT)
    obs = torch.randn(s.batch, TO, s.cond)
    agent_pos = torch.randn(s.batch, TO, AGENT_POS)
    times: list[float] = []
    for i in range(steps + warmup):
        t0 = time.perf_counter()
        if vision is not None:
            encoder, images = vision
            feats = encoder(random_crop(images) * 2.0 - 1.0).reshape(s.batch, TO, FEATURES)
            obs = torch.cat([feats, agent_pos], dim=-1)
        noise = torch.randn_like(action)
        ts = torch.randint(0, 100, (s.batch,))
        noisy = sched.add_noise(action, noise, ts)
        loss = F.mse_loss(net(noisy, ts, obs), noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.step(both)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    med = sorted(times)[len(times) // 2]
    return {
        "model": model,
        "size": size_name,
        "n_layer": s.n_layer,
        "n_emb": s.n_emb,
        "batch": s.batch,
        "threads": threads,
        "params": sum(p.numel() for p in both.parameters()),
        "step_s_median": med,
        "samples_per_s": s.batch / med,
        "steps": steps,
        "torch": torch.__version__,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dp-src", default=None, help="diffusion_policy source tree (default $DP_SRC)")
    ap.add_argument("--models", default="dp_transformer,mtdp")
    ap.add_argument("--sizes", default="ours,reference")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args()
    torch_models.import_dp(a.dp_src)
    for m in a.models.split(","):
        for size in a.sizes.split(","):
            for th in a.threads.split(","):
                print(json.dumps(bench(m, size, int(th), a.steps, a.warmup)), flush=True)


if __name__ == "__main__":
    main()
