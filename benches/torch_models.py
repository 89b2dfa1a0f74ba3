"""PyTorch ports of OUR networks (MTDP in its 4 variants, DP-DiT, MUDP), for benchmarks only.

These networks have no public PyTorch reference, so the benchmark needs a torch version of
them to compare against. Each module here follows `docs/architecture.md` and the Rust files
`mtdp_node/src/model/{mtdp,dp_dit,mudp}.rs` + `mtdp_node/src/nn/modulation.rs` and uses the
same weight names, so a checkpoint written by `mtdp init` loads with `strict=True` (strip the
`model.` prefix). Inference only: dropout is left out.

`python benches/torch_models.py --parity --dp-src PATH` proves that the ports are the same
networks: it writes a checkpoint of each with `mtdp init`, fills every weight with random values
(so that the zero-initialised modulations do not hide anything), runs one forward in Rust (via
`mtdp predict`, with the checkpoint switched to `prediction_type: sample`, no clipping and one
DDIM step, so the predicted chunk IS the network output) and in torch, and prints the error.

MUDP reuses diffusion_policy's `ConditionalUnet1D` (imported from `--dp-src` at run time) and
swaps the second block of every down / up stage for a Modulated Attention block.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

VARIANTS = ("m_self_attention", "m_cross_attention", "dit_self_attention", "dit_cross_attention")


def sinusoidal(t: Tensor, dim: int) -> Tensor:
    """`[sin(t f_i), cos(t f_i)]`, `f_i = exp(-ln(10000) i / (dim/2 - 1))` (DP's time embedding)."""
    half = dim // 2
    scale = math.log(10000.0) / (max(half, 2) - 1)
    freqs = torch.exp(torch.arange(half, dtype=torch.float32, device=t.device) * -scale)
    arg = t.float()[:, None] * freqs[None, :]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


def position_code(length: int, channels: int) -> Tensor:
    """Fixed sinusoidal position code (1, T, C) of MUDP's blocks ("Attention is all you need")."""
    p = torch.arange(length, dtype=torch.float64)[:, None]
    i = torch.arange(channels)
    k = torch.div(i, 2, rounding_mode="floor").double()
    angle = p / torch.pow(10000.0, 2.0 * k / channels)[None, :]
    code = torch.where(i[None, :] % 2 == 0, angle.sin(), angle.cos())
    return code.float()[None]


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """`x * (1 + scale) + shift`, (B, N) broadcast over the tokens of x (B, L, N)."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


def causal_mask(t: int) -> Tensor:
    """Additive lower-triangular mask (T, T)."""
    return torch.full((t, t), float("-inf")).triu(1)


def memory_mask(t: int, s: int) -> Tensor:
    """DP's memory mask (T, S): action token t sees condition token s iff t >= s - 1."""
    rows = torch.arange(t)[:, None]
    cols = torch.arange(s)[None, :]
    return torch.where(rows + 1 >= cols, 0.0, float("-inf"))


def mod_norm(n: int) -> nn.LayerNorm:
    """LayerNorm without affine parameters, eps 1e-6 (DiT's), for modulated sublayers."""
    return nn.LayerNorm(n, eps=1e-6, elementwise_affine=False)


class ModulatedBlock(nn.Module):
    """One Modulated Attention block (`nn/modulation.rs`), in one of the four variants."""

    def __init__(self, variant: str, n: int, n_head: int, c_dim: int, hidden: int) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
        self.variant = variant
        has_sa = variant != "dit_cross_attention"
        has_ca = variant != "dit_self_attention"
        sa_mod = variant in ("m_self_attention", "dit_self_attention")
        ca_mod = not sa_mod
        self.self_attn = nn.MultiheadAttention(n, n_head, batch_first=True) if has_sa else None
        self.multihead_attn = nn.MultiheadAttention(n, n_head, batch_first=True) if has_ca else None
        self.norm1: nn.LayerNorm = nn.LayerNorm(n) if has_sa and not sa_mod else mod_norm(n)
        self.norm2: nn.LayerNorm = nn.LayerNorm(n) if has_ca and not ca_mod else mod_norm(n)
        self.norm3 = mod_norm(n)
        self.linear1 = nn.Linear(n, hidden)
        self.linear2 = nn.Linear(hidden, n)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(c_dim, 6 * n))

    @staticmethod
    def _attn(a: nn.MultiheadAttention | None, q: Tensor, kv: Tensor, mask: Tensor | None) -> Tensor:
        assert a is not None
        return a(q, kv, kv, attn_mask=mask, need_weights=False)[0]

    def forward(
        self,
        x: Tensor,
        memory: Tensor | None,
        c: Tensor,
        tgt_mask: Tensor | None = None,
        mem_mask: Tensor | None = None,
    ) -> Tensor:
        shift_a, scale_a, gate_a, shift_f, scale_f, gate_f = self.adaLN_modulation(c).chunk(6, dim=1)
        if self.variant in ("m_self_attention", "dit_self_attention"):
            h = modulate(self.norm1(x), shift_a, scale_a)
            x = x + gate_a[:, None] * self._attn(self.self_attn, h, h, tgt_mask)
            if self.multihead_attn is not None:
                assert memory is not None, "this variant needs the encoder output"
                x = x + self._attn(self.multihead_attn, self.norm2(x), memory, mem_mask)
        else:
            if self.self_attn is not None:
                h = self.norm1(x)
                x = x + self._attn(self.self_attn, h, h, tgt_mask)
            assert memory is not None, "this variant needs the encoder output"
            h = modulate(self.norm2(x), shift_a, scale_a)
            x = x + gate_a[:, None] * self._attn(self.multihead_attn, h, memory, mem_mask)
        h = modulate(self.norm3(x), shift_f, scale_f)
        h = self.linear2(F.gelu(self.linear1(h)))
        return x + gate_f[:, None] * h


class FinalLayer(nn.Module):
    """DiT's final layer, the modulation part (`final_layer.adaLN_modulation.1`)."""

    def __init__(self, n: int, c_dim: int) -> None:
        super().__init__()
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(c_dim, 2 * n))
        self.norm = mod_norm(n)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return modulate(self.norm(x), shift, scale)


class _Layers(nn.Module):
    """Holds `layers.i` (so that names read `decoder.layers.i.*`)."""

    def __init__(self, layers: list[nn.Module]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)


@dataclass
class TransformerSize:
    """The transformer families' sizes (the `paper-image` preset by default)."""

    input_dim: int = 2
    horizon: int = 10
    n_obs_steps: int = 2
    cond_dim: int = 66
    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 256
    causal_attn: bool = True
    n_cond_layers: int = 0


class Mtdp(nn.Module):
    """MTDP (`model/mtdp.rs`): DP-Transformer's condition path, Modulated Attention decoder."""

    def __init__(self, s: TransformerSize, variant: str = "m_self_attention") -> None:
        super().__init__()
        n = s.n_emb
        t_cond = 1 + s.n_obs_steps
        self.n_emb = n
        self.input_emb = nn.Linear(s.input_dim, n)
        self.pos_emb = nn.Parameter(torch.zeros(1, s.horizon, n))
        self.cond_obs_emb = nn.Linear(s.cond_dim, n)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, t_cond, n))
        self.encoder: nn.Module
        if s.n_cond_layers > 0:
            layer = nn.TransformerEncoderLayer(
                n, s.n_head, 4 * n, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
            )
            self.encoder = nn.TransformerEncoder(layer, s.n_cond_layers, enable_nested_tensor=False)
        else:
            self.encoder = nn.Sequential(nn.Linear(n, 4 * n), nn.Mish(), nn.Linear(4 * n, n))
        self.cond_proj = nn.Linear(t_cond * n, n)
        self.decoder = _Layers([ModulatedBlock(variant, n, s.n_head, n, 4 * n) for _ in range(s.n_layer)])
        self.final_layer = FinalLayer(n, n)
        self.head = nn.Linear(n, s.input_dim)
        self.mask: Tensor | None
        self.memory_mask: Tensor | None
        self.register_buffer("mask", causal_mask(s.horizon) if s.causal_attn else None, persistent=False)
        self.register_buffer("memory_mask", memory_mask(s.horizon, t_cond) if s.causal_attn else None, persistent=False)

    def forward(self, sample: Tensor, timestep: Tensor, cond: Tensor) -> Tensor:
        b = sample.shape[0]
        t = timestep.reshape(-1).float().expand(b)
        tokens = torch.cat([sinusoidal(t, self.n_emb)[:, None], self.cond_obs_emb(cond)], dim=1)
        memory = self.encoder(tokens + self.cond_pos_emb[:, : tokens.shape[1]])
        c = self.cond_proj(memory.reshape(b, -1))
        x = self.input_emb(sample) + self.pos_emb[:, : sample.shape[1]]
        for blk in self.decoder.layers:
            x = blk(x, memory, c, self.mask, self.memory_mask)
        return self.head(self.final_layer(x, c))


class DpDit(nn.Module):
    """DP-DiT (`model/dp_dit.rs`): c = t_embedder(t) + cond_emb(flatten(obs)); DiT blocks."""

    def __init__(self, s: TransformerSize) -> None:
        super().__init__()
        n = s.n_emb
        self.n_emb = n
        self.input_emb = nn.Linear(s.input_dim, n)
        self.pos_emb = nn.Parameter(torch.zeros(1, s.horizon, n))
        self.t_embedder = nn.Module()
        self.t_embedder.mlp = nn.Sequential(nn.Linear(n, n), nn.SiLU(), nn.Linear(n, n))
        self.cond_emb = nn.Linear(s.n_obs_steps * s.cond_dim, n)
        self.blocks = nn.ModuleList(
            [ModulatedBlock("dit_self_attention", n, s.n_head, n, 4 * n) for _ in range(s.n_layer)]
        )
        self.final_layer = FinalLayer(n, n)
        self.head = nn.Linear(n, s.input_dim)

    def forward(self, sample: Tensor, timestep: Tensor, cond: Tensor) -> Tensor:
        b = sample.shape[0]
        t = timestep.reshape(-1).float().expand(b)
        c = self.t_embedder.mlp(sinusoidal(t, self.n_emb)) + self.cond_emb(cond.reshape(b, -1))
        x = self.input_emb(sample) + self.pos_emb[:, : sample.shape[1]]
        for blk in self.blocks:
            x = blk(x, None, c)
        return self.head(self.final_layer(x, c))


class MudpBlock(ModulatedBlock):
    """MUDP's stage block (`model/mudp.rs`): an `m_self_attention` block over the horizon axis.

    Called as a UNet residual block, `(x (B, C, T), global (B, step_dim + To * Dc))`: the
    observation tokens are recovered from the global feature, which is `[step_emb, flat obs]`.
    """

    def __init__(self, c: int, cond_dim: int, step_dim: int, n_obs: int, obs_dim: int, n_head: int, ratio: int) -> None:
        super().__init__("m_self_attention", c, n_head, cond_dim, ratio * c)
        self.cond_time_emb = nn.Linear(step_dim, c)
        self.cond_obs_emb = nn.Linear(max(obs_dim, 1), c)
        self.step_dim, self.n_obs, self.obs_dim = step_dim, n_obs, obs_dim
        self._pe: Tensor | None = None

    def forward(self, x: Tensor, cond: Tensor, *_: Any) -> Tensor:  # type: ignore[override]
        b, c, t = x.shape
        if self._pe is None or self._pe.shape[1] != t:
            self._pe = position_code(t, c).to(x.device)
        pe = self._pe
        tokens = x.transpose(1, 2) + pe
        time_tok = self.cond_time_emb(cond[:, : self.step_dim])[:, None]
        obs = cond[:, self.step_dim :].reshape(b, self.n_obs, self.obs_dim)
        memory = torch.cat([time_tok, self.cond_obs_emb(obs)], dim=1)
        y = super().forward(tokens, memory, cond) - pe
        return y.transpose(1, 2)


def import_dp(dp_src: str | None) -> None:
    """Puts diffusion_policy's source tree (`--dp-src` or $DP_SRC) on sys.path."""
    path = dp_src or os.environ.get("DP_SRC")
    if not path:
        raise SystemExit("the diffusion_policy source is needed: pass --dp-src PATH or set DP_SRC")
    if not (Path(path) / "diffusion_policy" / "model").is_dir():
        raise SystemExit(f"{path}: not a diffusion_policy source tree (no diffusion_policy/model)")
    if path not in sys.path:
        sys.path.insert(0, path)


@dataclass
class UnetSize:
    """The UNet families' sizes (the `paper-image` preset by default)."""

    input_dim: int = 2
    horizon: int = 16
    n_obs_steps: int = 2
    cond_dim: int = 66
    step_dim: int = 128
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel: int = 5
    groups: int = 8
    n_head: int = 4
    mlp_ratio: int = 4


def dp_unet(u: UnetSize) -> nn.Module:
    """diffusion_policy's ConditionalUnet1D at this size (needs `import_dp` first)."""
    from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D

    return ConditionalUnet1D(
        input_dim=u.input_dim,
        local_cond_dim=None,
        global_cond_dim=u.n_obs_steps * u.cond_dim,
        diffusion_step_embed_dim=u.step_dim,
        down_dims=list(u.down_dims),
        kernel_size=u.kernel,
        n_groups=u.groups,
        cond_predict_scale=True,
    )


def mudp(u: UnetSize) -> nn.Module:
    """MUDP: DP's ConditionalUnet1D with `down_modules.i.1` / `up_modules.i.1` replaced."""
    net = dp_unet(u)
    cond_dim = u.step_dim + u.n_obs_steps * u.cond_dim
    for stages in (net.down_modules, net.up_modules):
        for stage in stages:
            ch = stage[1].out_channels
            stage[1] = MudpBlock(ch, cond_dim, u.step_dim, u.n_obs_steps, u.cond_dim, u.n_head, u.mlp_ratio)
    return net


def build(model: str, dp_src: str | None = None) -> tuple[nn.Module, int]:
    """One of our families at the paper-image size: (module, horizon). `model` = family[:variant]."""
    family, _, variant = model.partition(":")
    if family == "mtdp":
        s = TransformerSize()
        return Mtdp(s, variant or "m_self_attention"), s.horizon
    if family == "dp_dit":
        s = TransformerSize()
        return DpDit(s), s.horizon
    if family == "mudp":
        import_dp(dp_src)
        u = UnetSize()
        return mudp(u), u.horizon
    raise ValueError(f"no torch port of {model!r} (ports: mtdp[:variant], dp_dit, mudp)")


def forward(model: str, net: nn.Module, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor:
    """Calls a port (or DP's UNet, which takes the flat global condition) uniformly."""
    if model.startswith(("mudp", "dp_unet")):
        return net(sample, t, global_cond=cond.reshape(cond.shape[0], -1))
    return net(sample, t, cond)


def load_checkpoint(net: nn.Module, path: Path) -> None:
    """Loads `model.*` of one of our safetensors checkpoints into `net`, strictly."""
    from safetensors.torch import load_file

    tensors = load_file(str(path))
    sd = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    net.load_state_dict(sd, strict=True)


def _parity_one(model: str, mtdp_bin: str, dp_src: str | None, tmp: Path, seed: int) -> dict[str, Any]:
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    ck = tmp / "init.safetensors"
    subprocess.run(
        [mtdp_bin, "init", "--model", model, "--preset", "paper-image", "--seed", str(seed), "-o", str(ck)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    with safe_open(str(ck), "pt") as f:
        meta = dict(f.metadata() or {})
    tensors = load_file(str(ck))
    gen = torch.Generator().manual_seed(seed)
    for k, v in tensors.items():
        if k.startswith("model."):
            # Random weights everywhere (the zero-initialised modulations would make every block the
            # identity and hide errors); small enough that activations stay in a sane range.
            std = 0.5 / math.sqrt(v.shape[-1]) if v.dim() >= 2 else 0.1
            tensors[k] = (torch.randn(v.shape, generator=gen) * std).to(v.dtype).contiguous()
    cfg = json.loads(meta["mtdp.config"])
    cfg["schedule"]["prediction_type"] = "sample"
    cfg["schedule"]["clip_sample"] = False
    meta["mtdp.config"] = json.dumps(cfg)
    ck2 = tmp / "rand.safetensors"
    save_file(tensors, str(ck2), metadata=meta)

    net, horizon = build(model, dp_src)
    load_checkpoint(net, ck2)
    net.eval()
    obs = torch.randn(1, 2, 66, generator=gen)
    noise = torch.randn(1, horizon, 2, generator=gen)
    inp = tmp / "in.safetensors"
    save_file({"obs": obs.contiguous(), "init_noise": noise.contiguous()}, str(inp))
    out: dict[str, Any] = {"model": model}
    # One DDIM step with `prediction_type: sample` and alpha_bar_prev = 1 returns the network's
    # output itself: leading spacing evaluates t = 0, trailing t = 99.
    for spacing, t in (("leading", 0), ("trailing", 99)):
        res = tmp / "out.safetensors"
        subprocess.run(
            [
                mtdp_bin,
                "predict",
                str(ck2),
                "--input",
                str(inp),
                "--output",
                str(res),
                "--sampler",
                "ddim",
                "--steps",
                "1",
                "--spacing",
                spacing,
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        ours = load_file(str(res))["action_pred"]
        with torch.no_grad():
            ref = forward(model, net, noise, torch.tensor([float(t)]), obs)
        err = (ours - ref).abs().max().item()
        out[f"max_abs_err_t{t}"] = err
        out[f"max_abs_out_t{t}"] = ref.abs().max().item()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parity", action="store_true", help="check every port against the Rust forward")
    ap.add_argument("--mtdp-bin", default="target/release/mtdp")
    ap.add_argument("--dp-src", default=None, help="diffusion_policy source tree (or $DP_SRC); MUDP needs it")
    ap.add_argument(
        "--models",
        default=",".join([f"mtdp:{v}" for v in VARIANTS] + ["dp_dit", "mudp"]),
        help="comma-separated family[:variant] list",
    )
    ap.add_argument("--tol", type=float, default=1e-4, help="largest accepted error, relative to max |output|")
    a = ap.parse_args()
    if not a.parity:
        ap.print_help()
        return
    torch.set_num_threads(2)
    ok = True
    with tempfile.TemporaryDirectory() as d:
        for i, m in enumerate(a.models.split(",")):
            r = _parity_one(m, a.mtdp_bin, a.dp_src, Path(d), seed=i + 1)
            rel = max(r["max_abs_err_t0"] / r["max_abs_out_t0"], r["max_abs_err_t99"] / r["max_abs_out_t99"])
            r["pass"] = rel <= a.tol
            ok &= bool(r["pass"])
            print(json.dumps(r), flush=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
