"""The diffusion sampler's settings against the data, on the models' held-out trials (issue #22).

    OMP_NUM_THREADS=1 .venv/bin/python bench/diffusion_sampler.py [--trials 40] [--samples 8] [--out F.json]

For each configured diffusion mode (its shipped checkpoint): the first ``--trials`` successful
trials of the model's held-out split (``val_seeds`` of its training record; never trained on),
each trial's executed trajectory against ``--samples`` DDIM samples from its start state, for
every combination of x0 clipping (``diffusion.schedule.clip_sample_range``: none, 2, 3, 4
standard deviations), timestep spacing (leading, trailing) and sampling steps (16, 32, 64).
The noise is drawn once, so the settings differ in the sampler alone. Per setting, medians over
trials x samples of:

- ``object_error_rad``: mean |o_t - o_t(executed)| over the knots and the three angles;
- ``max_object_step_rad`` (roll, pitch, yaw) and ``max_joint_step_rad``: the largest step between
  knots, against the same of the executed trajectories (``data``);
- ``max_dq_rad``: the largest joint step command; ``yaw_change_rad``: last knot's yaw minus the start's.

A sampler that converges gets closer to the data with more steps; one that diverges gets farther.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avo_core.config import load_config
from avo_core.diffusion.data import load_trajectories
from avo_core.diffusion.planning import load_initializers
from avo_core.task import task_from_config

ROOT = Path(__file__).resolve().parents[1]
CLIPS = (None, 2.0, 3.0, 4.0)
SPACINGS = ("leading", "trailing")
STEPS = (16, 32, 64)


def statistics(start: np.ndarray, states: np.ndarray, dq: np.ndarray, executed: np.ndarray) -> dict[str, Any]:
    """start (K, S), states (K, N, H, S), dq (K, N, H, A), executed (K, H, S) -> medians."""
    k, n = states.shape[:2]
    full = np.concatenate([np.broadcast_to(start[:, None, None], (k, n, 1, start.shape[-1])), states], 2)
    step = np.abs(np.diff(full, axis=2))
    err = np.abs(states[..., 12:15] - executed[:, None, :, 12:15]).mean((2, 3))
    return {
        "object_error_rad": round(float(np.median(err)), 4),
        "max_object_step_rad": np.median(step[..., 12:15].max(2), axis=(0, 1)).round(4).tolist(),
        "max_joint_step_rad": round(float(np.median(step[..., :12].max((2, 3)))), 4),
        "max_dq_rad": round(float(np.median(np.abs(dq).max((2, 3)))), 4),
        "yaw_change_rad": round(float(np.median(full[..., -1, 14] - full[..., 0, 14])), 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--data", default=str(ROOT / "data" / "screwdriver_10k"))
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config()
    task = task_from_config(cfg)
    out: dict[str, Any] = {
        "command": f"bench/diffusion_sampler.py --trials {args.trials} --samples {args.samples}",
        "load_before": os.getloadavg()[0],
        "configured": dict(cfg["diffusion"]["schedule"]),
        "modes": {},
    }
    for mode, init in load_initializers(cfg, task).items():
        model = init.model
        val = {int(s) for s in model.record.get("val_seeds", [])}
        data = load_trajectories(cfg, Path(args.data), mode)
        trials = [t for t in np.flatnonzero(data.kept) if int(data.seeds[t]) in val][: args.trials]
        rows = [int(np.flatnonzero(data.trial == t)[0]) for t in trials]  # each trial's executed one
        start = data.start[rows]
        executed = data.states[rows]
        zeta = torch.as_tensor(data.zeta[rows], dtype=torch.float32)[:, None] if model.spec.zeta_dim else None
        noise = torch.randn(
            len(rows), args.samples, model.x_mean.numel(), generator=torch.Generator().manual_seed(0)
        )
        cond = torch.as_tensor(start, dtype=torch.float32)
        settings = []
        for clip, spacing, steps in itertools.product(CLIPS, SPACINGS, STEPS):
            t0 = time.perf_counter()
            st, dq = model.sample(cond, zeta, noise, steps, clip, spacing)
            row = {"clip_sample_range": clip, "timestep_spacing": spacing, "sampling_steps": steps}
            row |= statistics(start, st.double().numpy(), dq.double().numpy(), executed)
            row["sampling_s"] = round(time.perf_counter() - t0, 3)
            settings.append(row)
            print(mode, json.dumps(row), flush=True)
        out["modes"][mode] = {
            "trials": len(rows),
            "samples": args.samples,
            "seeds": [int(data.seeds[t]) for t in trials],
            "data": statistics(start, executed[:, None], data.dq[rows][:, None], executed),
            "settings": sorted(settings, key=lambda r: r["object_error_rad"]),
        }
    out["load_after"] = os.getloadavg()[0]
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")
    else:
        print(text)


if __name__ == "__main__":
    main()
