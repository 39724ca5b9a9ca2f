"""Data collection throughput under two values of a solver setting, back to back.

    .venv/bin/python bench/collect_rate.py [--setting linalg|evaluation] [--trials 112]
        [--seed 2000] [--ray] [--json FILE]

Settings: ``solver.linalg`` dense against structured (``bench/collect_rate_2cores.json``) and
``solver.evaluation`` torch against compiled (``bench/collect_rate_evaluation_2cores.json``).
Runs ``avo collect`` of the same trials (seeds S .. S + N - 1, shipped settings otherwise) once
with each value, one after the other on the same machine, each into its own temporary dataset
directory, and times each command from start to exit (Ray's start-up included with ``--ray``).
Prints JSON: per value the wall seconds, trials per hour, the dataset's config hash (the same
for both: ``COMPUTE_SETTINGS`` of ``avo_core.data.collect`` are not part of it) and each shard's
own wall time; and ``speedup`` = the first value's seconds / the second's. The trials are not kept.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from avo_core.bench import print_report

# The settings this compares and their two values, the reference first.
SETTINGS = {"linalg": ("dense", "structured"), "evaluation": ("torch", "compiled")}


def _run(setting: str, value: str, trials: int, seed: int, ray: bool, workdir: Path) -> dict[str, Any]:
    params = workdir / f"{value}.yaml"
    params.write_text(yaml.safe_dump({"solver": {setting: value}}), encoding="utf-8")
    out = workdir / value
    avo = Path(sys.executable).with_name("avo")
    cmd = [str(avo), "collect", "--trials", str(trials), "--seed", str(seed), "--out", str(out)]
    cmd += ["--params", str(params), "--no-progress"] + (["--ray"] if ray else [])
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"collect_rate: {' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    done = int(manifest["trials_done"])
    return {
        "seconds": round(wall, 1),
        "trials": done,
        "trials_per_hour": round(done * 3600.0 / wall, 1),
        "shard_wall_s": [s["wall_s"] for s in manifest["shards"]],
        "config_hash": manifest["config_hash"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="linalg", help="solver.<setting>")
    parser.add_argument("--trials", type=int, default=112, help="trials per setting (default 112: 7 shards)")
    parser.add_argument("--seed", type=int, default=2000, help="first seed (default 2000, a tuning seed)")
    parser.add_argument("--ray", action="store_true", help="collect with --ray (one shard per core)")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    if args.trials < 1:
        parser.error("--trials must be >= 1")
    values = SETTINGS[args.setting]
    report: dict[str, Any] = {
        "setting": f"solver.{args.setting}",
        "values": list(values),
        "trials": args.trials,
        "seed": args.seed,
        "ray": args.ray,
        "cores": os.cpu_count(),
    }
    with tempfile.TemporaryDirectory(prefix="avo-collect-rate-") as tmp:
        for value in values:
            report[value] = _run(args.setting, value, args.trials, args.seed, args.ray, Path(tmp))
            print(json.dumps({value: report[value]}), flush=True)
    ref, new = (report[v] for v in values)
    report["speedup"] = round(ref["seconds"] / new["seconds"], 3)
    report["same_config_hash"] = ref["config_hash"] == new["config_hash"]
    print_report(report, args.json)


if __name__ == "__main__":
    main()
