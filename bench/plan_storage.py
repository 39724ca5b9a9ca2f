"""Bytes per trial of the stored plans (``value.collect.store_plans``), compact against float32.

    OMP_NUM_THREADS=1 .venv/bin/python bench/plan_storage.py [--trials 16] [--seed 3100] [--json FILE]

Runs one shard of T.O. trials in-process as ``avo collect`` does (shipped settings, seeds S ..
S + N - 1, one batch), keeps the planner's best plans as made, and writes the shard's arrays
three ways into memory with the shard writer's compression (``np.savez_compressed``):

- ``float32``: the layout before avo_core/data/plans.py: per sub-task ``<s>/planned`` (B, A, H + 1,
  15) float64 and ``<s>/plan_knots`` (B, A, H, nv) float32, the pregrasp's included;
- ``compact``: what ``avo collect`` writes now (``<s>/plan``, int16 at value.collect.plan_resolution);
- ``none``: no plans.

Reports bytes per trial of each, of each plan array, of the compact plans at other resolutions
(2^-10 .. 2^-14 rad), the projection to 10,000 trials, and the round-trip error of the compact
plans against the plans as made (float64) and as the float32 layout kept them, per column group
(joints, object angles, joint steps; rad). Prints JSON (``--json`` also writes it).
"""

from __future__ import annotations

import argparse
import io
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from avo_core.bench import print_report
from avo_core.config import load_config
from avo_core.data.collect import _RecordingEnv, shard_arrays
from avo_core.data.plans import decode_plans, encode_plans, plan_key
from avo_core.eval.runner import Method, run_batch
from avo_core.task import task_from_config
from sim_bridge.collect_cli import make_env

GROUPS = {"joints": slice(0, 12), "object": slice(12, 15), "dq": slice(15, 27)}


def _bytes(arrays: dict[str, np.ndarray]) -> int:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return len(buf.getvalue())


def _per_array(arrays: dict[str, np.ndarray], b: int) -> dict[str, float]:
    import zipfile

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    with zipfile.ZipFile(buf) as z:
        return {i.filename[:-4]: round(i.compress_size / b, 1) for i in z.infolist()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--trials", type=int, default=16, help="trials, one shard (default 16: value.collect.batch)"
    )
    parser.add_argument(
        "--seed", type=int, default=3100, help="first seed (default 3100, outside every other use)"
    )
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    cfg = load_config()
    task = task_from_config(cfg)
    seeds = list(range(args.seed, args.seed + args.trials))
    b = len(seeds)
    t0 = time.perf_counter()
    with make_env(cfg, b) as env:
        rec = _RecordingEnv(env)
        outcome = run_batch(rec, cfg, task, seeds, Method("to"), str(cfg["value"]["collect"]["budget"]))
    run_s = time.perf_counter() - t0
    compact = shard_arrays(outcome, rec, cfg, task)
    none = {k: v for k, v in compact.items() if not k.endswith("/plan")}
    float32 = dict(none)
    resolution = float(cfg["value"]["collect"]["plan_resolution"])
    errors: dict[str, Any] = {}
    sweep: dict[str, float] = {}
    for sub, r in zip(task.sequence, outcome.records, strict=True):
        h, a = int(sub.horizon), len(r.plans)
        planned = np.empty((b, a, h + 1, 15))
        knots = np.full((b, a, h, r.plans[0].shape[-1]), np.nan, dtype=np.float32)
        for k, plan in enumerate(r.plans):
            planned[:, k, : k + 1] = r.states[:, : k + 1]
            planned[:, k, k + 1 :] = plan[..., :15]
            knots[:, k, : plan.shape[1]] = plan
        float32[f"{sub.name}/planned"], float32[f"{sub.name}/plan_knots"] = planned, knots
        if a < 2:
            continue
        made = np.full((b, a, h, 27), np.nan)
        kept32 = np.full((b, a, h, 27), np.nan)
        for k, plan in enumerate(r.plans):
            made[:, k, : h - k] = plan[..., :27]
            kept32[:, k, : h - k] = knots[:, k, : h - k, :27]
        decoded = decode_plans(r.states, compact[plan_key(sub.name)], h, resolution)
        errors[sub.name] = {
            f"{g}_max_rad_vs_{ref}": float(np.nanmax(np.abs(decoded[..., cols] - x[..., cols])))
            for ref, x in (("float64", made), ("float32", kept32))
            for g, cols in GROUPS.items()
        }
        errors[sub.name]["float32_layout_max_rad_vs_float64"] = float(np.nanmax(np.abs(kept32 - made)))
        errors[sub.name]["invalid_plans"] = int(np.isnan(decoded[:, :, 0, 0]).sum())
        for e in (10, 11, 12, 13, 14):
            packed = encode_plans(r.states, r.plans, 2.0**-e)
            sweep[f"2^-{e}"] = sweep.get(f"2^-{e}", 0.0) + _bytes({"p": packed}) / b
    per = {
        name: _bytes(arrs) / b for name, arrs in (("float32", float32), ("compact", compact), ("none", none))
    }
    report = {
        "trials": b,
        "seeds": [seeds[0], seeds[-1]],
        "plan_resolution_rad": resolution,
        "run_s": round(run_s, 1),
        "load_before": os.getloadavg()[0],
        "shard_bytes_per_trial": {k: round(v) for k, v in per.items()},
        "plan_bytes_per_trial": {
            "float32": round(per["float32"] - per["none"]),
            "compact": round(per["compact"] - per["none"]),
        },
        "projected_10000_trials_MB": {k: round(v * 10000 / 1e6, 1) for k, v in per.items()},
        "compact_plan_bytes_per_trial_by_resolution": {k: round(v) for k, v in sweep.items()},
        "plan_arrays_bytes_per_trial": {
            k: v
            for k, v in {**_per_array(float32, b), **_per_array(compact, b)}.items()
            if k.endswith(("/plan", "/planned", "/plan_knots"))
        },
        "round_trip_error": errors,
    }
    print_report(report, args.json)


if __name__ == "__main__":
    main()
