"""Timing of the planner's kinematic model: fingertip FK/Jacobians and fingertip-screwdriver contacts.

    .venv/bin/python bench/fk_speed.py [--batch 3072] [--threads 2] [--repeats 7]

Prints JSON: best-of-repeats milliseconds per call for ``batch`` hand configurations
(default 3,072 = B 32 x N 8 x T 12), for the closed-form path the planner uses, for
pytorch-kinematics' generic path on the same URDF, and for the world-frame sphere contacts
of the three planned fingertips with all derivatives. On a shared machine take the minimum
of several runs.
"""

from __future__ import annotations

import argparse
import json

import pytorch_kinematics as pk
import torch

from avo_core.bench import best_ms
from avo_core.config import load_config
from avo_core.objects.screwdriver import Screwdriver
from avo_core.robots import allegro


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=3072)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config()
    out: dict[str, float | int] = {"batch": args.batch, "threads": args.threads}
    for dtype in (torch.float32, torch.float64):
        tag = str(dtype).removeprefix("torch.")
        lo, hi = allegro.joint_limits(dtype)
        q = lo + (hi - lo) * torch.rand(args.batch, 16, dtype=dtype)
        out[f"fk_{tag}_ms"] = best_ms(lambda q=q: allegro.fingertip_positions(q), args.repeats)
        out[f"fk_jac_{tag}_ms"] = best_ms(lambda q=q: allegro.fingertip_jacobians(q), args.repeats)

        chain = allegro.build_chain().to(dtype=dtype)
        serial = [pk.SerialChain(chain, tip, allegro.ROOT_LINK, dtype=dtype) for tip in allegro.TIP_LINKS]
        cols = [list(allegro.FINGER_JOINTS[f]) for f in allegro.FINGERS]

        def generic(q: torch.Tensor = q, serial=serial, cols=cols) -> None:
            for s, c in zip(serial, cols, strict=True):
                s.jacobian(q[:, c], ret_eef_pose=True)

        out[f"pk_generic_fk_jac_{tag}_ms"] = best_ms(generic, args.repeats, inner=1)

        sd = Screwdriver(cfg, dtype=dtype)
        hand = allegro.HandModel(cfg, dtype=dtype)
        tips = hand.fingertip_positions(q)[:, [0, 1, 3]]  # (batch, 3, 3) index, middle, thumb
        euler = 0.1 * torch.randn(args.batch, 1, 3, dtype=dtype)
        out[f"contact_world_{tag}_ms"] = best_ms(
            lambda tips=tips, euler=euler, sd=sd: sd.sphere_contact_world(tips, euler, 0.012), args.repeats
        )
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}, indent=1))


if __name__ == "__main__":
    main()
