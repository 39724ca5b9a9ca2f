"""Closed-loop trials under two values of a solver setting that should not change the result:
the same drops and angles?

    .venv/bin/python bench/solver_equivalence.py [--setting linalg|evaluation]
        [--method to] [--budget high] [--trials 10] [--seed 2000] [--out DIR] [--json FILE]

Settings compared so far:
- ``solver.linalg: dense`` against ``structured`` (the default; OUT bench/linalg_equivalence):
  the same step to rounding, relative 1e-8 (tests/core/test_structured.py);
- ``solver.evaluation: torch`` against ``compiled`` (OUT bench/evaluation_equivalence): the
  same rows to 1e-10 (tests/core/test_compiled_constraints.py).

Runs ``avo evaluate`` of the same seeds once per value (into OUT/<value>; an existing directory
is resumed, so a finished pair is only compared) and compares them seed by seed. In closed loop
the rounding differences grow through the contacts, so trials may part ways. Prints JSON: per
seed both angle differences to the goal and drop flags, the median and largest |difference| of
the angles, the drops of each, the median angle of each and the mean planning time per action of
each (the two evaluations run one after the other, each on one torch thread).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

from avo_core.bench import print_report

# The settings this compares, their two values (reference first) and where their runs go.
SETTINGS = {
    "linalg": (("dense", "structured"), Path("bench/linalg_equivalence")),
    "evaluation": (("torch", "compiled"), Path("bench/evaluation_equivalence")),
}


def _evaluate(value: str, args: argparse.Namespace) -> dict[int, dict[str, Any]]:
    out = args.out / value
    out.mkdir(parents=True, exist_ok=True)
    params = out / "params.yaml"
    params.write_text(yaml.safe_dump({"solver": {args.setting: value}}), encoding="utf-8")
    avo = Path(sys.executable).with_name("avo")
    cmd = [str(avo), "evaluate", "--method", args.method, "--budget", args.budget]
    cmd += ["--trials", str(args.trials), "--seed", str(args.seed)]
    cmd += ["--params", str(params), "--out", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if subprocess.run(cmd, env=env).returncode != 0:
        raise SystemExit(f"solver_equivalence: {' '.join(cmd)} failed")
    rows = [json.loads(line) for line in (out / "trials.jsonl").read_text(encoding="utf-8").splitlines()]
    return {int(r["seed"]): r for r in rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="to")
    parser.add_argument("--budget", default="high")
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=2000, help="first seed (default 2000, a tuning seed)")
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="linalg", help="solver.<setting>")
    parser.add_argument("--out", type=Path, help="default: the setting's directory under bench/")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    if args.trials < 1:
        parser.error("--trials must be >= 1")
    values, default_out = SETTINGS[args.setting]
    args.out = args.out or default_out
    runs = {k: _evaluate(k, args) for k in values}
    seeds = [s for s in range(args.seed, args.seed + args.trials) if all(s in r for r in runs.values())]
    if not seeds:
        raise SystemExit("solver_equivalence: no seed finished under both values")
    ref, new = (runs[k] for k in values)
    diffs = [abs(new[s]["angle_deg"] - ref[s]["angle_deg"]) for s in seeds]
    report: dict[str, Any] = {
        "setting": f"solver.{args.setting}",
        "values": list(values),
        "method": args.method,
        "budget": args.budget,
        "seeds": [seeds[0], seeds[-1]] if seeds else [],
        "per_seed": {
            s: {
                "angle_deg": [round(runs[k][s]["angle_deg"], 3) for k in values],
                "dropped": [bool(runs[k][s]["dropped"]) for k in values],
            }
            for s in seeds
        },
        "angle_abs_diff_deg_median": round(statistics.median(diffs), 4),
        "angle_abs_diff_deg_max": round(max(diffs), 4),
        "same_drops": all(ref[s]["dropped"] == new[s]["dropped"] for s in seeds),
    }
    for k in values:
        r = runs[k]
        report[k] = {
            "drops": sum(bool(r[s]["dropped"]) for s in seeds),
            "median_angle_deg": round(statistics.median(r[s]["angle_deg"] for s in seeds), 3),
            "mean_plan_s_per_action": round(statistics.mean(x for s in seeds for x in r[s]["plan_s"]), 4),
        }
    report["median_angle_difference_deg"] = round(
        report[values[1]]["median_angle_deg"] - report[values[0]]["median_angle_deg"], 3
    )
    print_report(report, args.json)


if __name__ == "__main__":
    main()
