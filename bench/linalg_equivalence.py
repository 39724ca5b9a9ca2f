"""Closed-loop trials with ``solver.linalg: dense`` and ``structured``: the same drops and angles?

    .venv/bin/python bench/linalg_equivalence.py [--method to] [--budget high] [--trials 10]
        [--seed 2000] [--out bench/linalg_equivalence] [--json FILE]

Runs ``avo evaluate`` of the same seeds once per linear algebra (into OUT/dense and
OUT/structured; an existing directory is resumed, so a finished pair is only compared) and
compares them seed by seed. The two paths give the same solver step to rounding (relative 1e-8,
tests/core/test_structured.py); in closed loop the rounding differences grow through the
contacts, so trials may part ways. Prints JSON: per seed both angle differences to the goal and
drop flags, the median and largest |difference| of the angles, the drops of each, the median
angle of each and the mean planning time per action of each (the two evaluations run one after
the other, each on one torch thread).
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

SETTINGS = ("dense", "structured")


def _evaluate(linalg: str, args: argparse.Namespace) -> dict[int, dict[str, Any]]:
    out = args.out / linalg
    out.mkdir(parents=True, exist_ok=True)
    params = out / "params.yaml"
    params.write_text(yaml.safe_dump({"solver": {"linalg": linalg}}), encoding="utf-8")
    avo = Path(sys.executable).with_name("avo")
    cmd = [str(avo), "evaluate", "--method", args.method, "--budget", args.budget]
    cmd += ["--trials", str(args.trials), "--seed", str(args.seed)]
    cmd += ["--params", str(params), "--out", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if subprocess.run(cmd, env=env).returncode != 0:
        raise SystemExit(f"linalg_equivalence: {' '.join(cmd)} failed")
    rows = [json.loads(line) for line in (out / "trials.jsonl").read_text(encoding="utf-8").splitlines()]
    return {int(r["seed"]): r for r in rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="to")
    parser.add_argument("--budget", default="high")
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=2000, help="first seed (default 2000, a tuning seed)")
    parser.add_argument("--out", type=Path, default=Path("bench/linalg_equivalence"))
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    if args.trials < 1:
        parser.error("--trials must be >= 1")
    runs = {k: _evaluate(k, args) for k in SETTINGS}
    seeds = [s for s in range(args.seed, args.seed + args.trials) if all(s in r for r in runs.values())]
    dense, structured = runs["dense"], runs["structured"]
    diffs = [abs(structured[s]["angle_deg"] - dense[s]["angle_deg"]) for s in seeds]
    report: dict[str, Any] = {
        "method": args.method,
        "budget": args.budget,
        "seeds": [seeds[0], seeds[-1]] if seeds else [],
        "per_seed": {
            s: {
                "angle_deg": [round(runs[k][s]["angle_deg"], 3) for k in SETTINGS],
                "dropped": [bool(runs[k][s]["dropped"]) for k in SETTINGS],
            }
            for s in seeds
        },
        "angle_abs_diff_deg_median": round(statistics.median(diffs), 4),
        "angle_abs_diff_deg_max": round(max(diffs), 4),
        "same_drops": all(dense[s]["dropped"] == structured[s]["dropped"] for s in seeds),
    }
    for k in SETTINGS:
        r = runs[k]
        report[k] = {
            "drops": sum(bool(r[s]["dropped"]) for s in seeds),
            "median_angle_deg": round(statistics.median(r[s]["angle_deg"] for s in seeds), 3),
            "mean_plan_s_per_action": round(statistics.mean(x for s in seeds for x in r[s]["plan_s"]), 4),
        }
    report["median_angle_difference_deg"] = round(
        report["structured"]["median_angle_deg"] - report["dense"]["median_angle_deg"], 3
    )
    print_report(report, args.json)


if __name__ == "__main__":
    main()
