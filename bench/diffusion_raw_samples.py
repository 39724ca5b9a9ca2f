"""Raw diffusion samples against the T.O. initialisation, before any CSVTO iteration (issue #22).

    OMP_NUM_THREADS=1 .venv/bin/python bench/diffusion_raw_samples.py [--states 100] [--out FILE.json]

For each sub-task of ``diffusion.modes`` (the configured checkpoints), on ``--states`` held-out
start states of the dataset (the sub-task's measured start in trials that trained neither the
model nor the value functions: the model's held-out trials and the unsuccessful ones, seeds
outside value.train.holdout_seeds, lowest seeds first), draws the N = solver.num_particles
initial particles both ways, each state's generator seeded by its trial's seed:

- ``to``: the problem's default particles (``ContactTrajectoryProblem.initial_particles``);
- ``diffusion``: the diffusion initialiser (knot states and joint steps from the model, forces
  from the default particles, clamped to the bounds: what Diffusion+T.O. hands the solver).

Per particle: the constraint violation ``sum |eq| + sum max(ineq, 0)`` (the solver's ranking
term) and its largest row, the final-state error ``|o_T - o*|`` (Euler angles of the last knot
against the goal, rad), and the distance of the last knot's object angles from the end of
the trial's executed T.O. trajectory. Reported: mean and median over states x particles, and
the violation per constraint family (mean of |row| summed per family). Writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avo_core.config import load_config
from avo_core.data.dataset import complete_shards, read_shard
from avo_core.diffusion.planning import load_initializers
from avo_core.solver.csvto import make_generators
from avo_core.task import make_problem, task_from_config

ROOT = Path(__file__).resolve().parents[1]


def held_out_starts(
    cfg: dict[str, Any], data_dir: Path, mode: str, train_seeds: set[int], count: int
) -> dict[str, np.ndarray]:
    """Start states (K, 15), final executed states (K, 15) and seeds (K,) of held-out trials."""
    hold = cfg["value"]["train"]["holdout_seeds"]
    lo, hi = int(hold["first"]), int(hold["first"]) + int(hold["count"])
    starts, finals, seeds = [], [], []
    for f in complete_shards(data_dir):
        sh = read_shard(f, keys=[f"{mode}/states"])
        st = sh.arrays[f"{mode}/states"]
        for i, s in enumerate(sh.arrays["seeds"]):
            if lo <= int(s) < hi or int(s) in train_seeds:
                continue
            starts.append(st[i, 0])
            finals.append(st[i, -1])
            seeds.append(int(s))
        if len(seeds) >= count:
            break
    return {
        "start": np.stack(starts[:count]),
        "final": np.stack(finals[:count]),
        "seeds": np.asarray(seeds[:count]),
    }


def summarise(problem: Any, x: torch.Tensor, final_exec: torch.Tensor) -> dict[str, Any]:
    ev = problem.evaluate(x, jacobians=False)
    eq, ineq = ev.eq.abs(), ev.ineq.clamp_min(0)
    viol = eq.flatten(2).sum(-1) + ineq.flatten(2).sum(-1)  # (B, N)
    worst = torch.cat([eq.flatten(2), ineq.flatten(2)], -1).amax(-1)
    o_t = x[:, :, -1, 12:15]
    goal_err = (o_t - problem.goal[:, None]).norm(dim=-1)
    exec_err = (o_t - final_exec[:, None, 12:15]).norm(dim=-1)
    fam: dict[str, float] = {}
    for rows, names in ((eq, problem.eq_names), (ineq, problem.ineq_names)):
        for j, name in enumerate(names):
            fam[name] = fam.get(name, 0.0) + float(rows[..., j].sum(-1).mean())

    def stats(v: torch.Tensor) -> dict[str, float]:
        return {"mean": float(v.mean()), "median": float(v.median())}

    return {
        "violation": stats(viol),
        "violation_max_row": stats(worst),
        "final_goal_error_rad": stats(goal_err),
        "final_vs_executed_rad": stats(exec_err),
        "violation_by_family": dict(sorted(fam.items(), key=lambda kv: -kv[1])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=100)
    ap.add_argument("--data", default=str(ROOT / "data" / "screwdriver_10k"))
    ap.add_argument("--params", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--modes", nargs="*", default=None, help="sub-tasks of diffusion.modes (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.params)
    if args.modes:
        cfg["diffusion"]["modes"] = {m: cfg["diffusion"]["modes"][m] for m in args.modes}
    task = task_from_config(cfg)
    inits = load_initializers(cfg, task)
    n = int(cfg["solver"]["num_particles"])
    out: dict[str, Any] = {
        "command": "bench/diffusion_raw_samples.py "
        + " ".join(f"--{k} {v}" for k, v in vars(args).items() if v and k != "data"),
        "load_before": os.getloadavg()[0],
        "particles": n,
        "sampling_steps": int(cfg["diffusion"]["schedule"]["sampling_steps"]),
        "modes": {},
    }
    for mode, init in inits.items():
        rec = init.model.record
        val = set(int(s) for s in rec.get("val_seeds", []))
        from avo_core.diffusion.data import load_trajectories

        data = load_trajectories(cfg, Path(args.data), mode)
        train = set(int(s) for s in data.seeds[data.kept]) - val
        held = held_out_starts(cfg, Path(args.data), mode, train, args.states)
        start = torch.as_tensor(held["start"], dtype=torch.float64)
        problem = make_problem(task, mode, start, cfg)
        seeds = [int(s) for s in held["seeds"]]
        x_to = problem.initial_particles(n, make_generators(seeds, problem.device))
        t0 = time.perf_counter()
        x_df = init(problem, n, make_generators(seeds, problem.device))
        sample_s = time.perf_counter() - t0
        final = torch.as_tensor(held["final"], dtype=torch.float64)
        out["modes"][mode] = {
            "states": len(seeds),
            "held_out_seeds": [seeds[0], seeds[-1]],
            "of_which_model_held_out": int(sum(s in val for s in seeds)),
            "checkpoint_held_out_loss": rec.get("held_out_loss"),
            "to": summarise(problem, x_to, final),
            "diffusion": summarise(problem, x_df, final),
            "diffusion_sampling_s_for_all_states": sample_s,
        }
    out["load_after"] = os.getloadavg()[0]
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
