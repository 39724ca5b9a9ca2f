"""The diffusion denoiser: our MLP against diffusers' UNet1DModel, on the CPU (one thread).

    OMP_NUM_THREADS=1 .venv/bin/python bench/diffusion_denoiser.py [--repeats 30] [--out FILE.json]

Both predict the noise of a (H = 12) x (D = 27) trajectory conditioned on a C = 16 vector
(the turn's start state and zeta). The MLP is the configured one (diffusion.model); the U-Net
is diffusers' temporal 1-D U-Net of the trajectory-planning configuration (Janner et al.'s
Diffuser, which Kumar et al. adapt), channels (32, 64), the condition broadcast over the knots
as extra input channels. Reported: parameters, float32 bytes, median seconds of one training
step (batch 64, forward + backward + Adam) and of one sampling call of the denoiser on the N = 8
particles of one trial (what each DDIM step costs the planner), and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from avo_core.config import load_config
from avo_core.diffusion.model import model_from_config

H, D, C = 12, 27, 16


class UNetDenoiser(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        from diffusers import UNet1DModel

        self.net = UNet1DModel(
            sample_size=H,
            in_channels=D + C,
            out_channels=D,
            extra_in_channels=0,
            block_out_channels=(32, 64),
            down_block_types=("DownResnetBlock1D", "DownResnetBlock1D"),
            up_block_types=("UpResnetBlock1D",),
            mid_block_type="MidResTemporalBlock1D",
            out_block_type="OutConv1DBlock",
            time_embedding_type="positional",
            use_timestep_embedding=True,
            flip_sin_to_cos=False,
            freq_shift=1,
            act_fn="mish",
            norm_num_groups=8,
            layers_per_block=1,
            downsample_each_block=False,
        )

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        z = x.reshape(-1, H, D)
        c = cond[:, None, :].expand(-1, H, -1)
        inp = torch.cat([z, c], -1).transpose(1, 2)  # (K, D + C, H)
        return self.net(inp, k).sample.transpose(1, 2).reshape(x.shape)


def timed(fn: Any, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def measure(net: nn.Module, repeats: int) -> dict[str, Any]:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, H * D, generator=gen)
    c = torch.randn(64, C, generator=gen)
    k = torch.randint(0, 256, (64,), generator=gen)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def train_step() -> None:
        loss = ((net(x, k, c) - x) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    def sample_call() -> None:
        with torch.no_grad():
            net(x[:8], k[:8], c[:8])

    params = sum(p.numel() for p in net.parameters())
    return {
        "parameters": params,
        "float32_bytes": 4 * params,
        "train_step_s": timed(train_step, repeats),
        "denoiser_call_8_particles_s": timed(sample_call, repeats),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config()
    mlp = model_from_config(cfg, "turn", H).denoiser
    out = {
        "load_before": os.getloadavg()[0],
        "mlp": {"config": cfg["diffusion"]["model"], **measure(mlp, args.repeats)},
        "unet1d": {"block_out_channels": [32, 64], **measure(UNetDenoiser(), args.repeats)},
        "load_after": os.getloadavg()[0],
        "torch_threads": 1,
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
