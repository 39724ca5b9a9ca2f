"""Every method through the ROS graph: `avo demo`'s task per method and tuning seed, as a table.

    ROS_DOMAIN_ID=166 OMP_NUM_THREADS=1 .venv/bin/python bench/demo_methods.py \
        --seeds 2000 2001 2002 --json bench/demo_methods_2cores.json --readme README.md

For each ``--methods`` entry (default: the whole registry) and each ``--seeds`` entry (tuning
seeds: 2000 and up) it launches the sim graph with what ``avo demo --method M --budget B --seed
S`` would launch, runs the one task through the nodes, and records what the graph published
(:class:`avo_ros.demo.GraphTrial`): finished or aborted, the angle difference to the goal, the yaw
turned, drop, the planner's solve time per action and the wall time per action. One graph at a
time. ``--readme`` writes the per-method table between its demo_methods markers; ``--from`` a
saved ``--json`` run renders only that. A run stopped by Ctrl-C or SIGTERM keeps the tasks done.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

README_MARKERS = ("<!-- demo_methods:begin -->", "<!-- demo_methods:end -->")
FIRST_TUNING_SEED = 2000


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_one(params: str | None, method: str, budget: str | None, seed: int) -> dict[str, Any]:
    """One demo task of ``method`` on world and planner ``seed``: the GraphTrial as a dict."""
    from avo_ros.demo import DemoError, demo_config, run_graph_trial

    with tempfile.TemporaryDirectory(prefix="avo_demo_methods_") as tmp:
        path, cfg, used = demo_config(params, Path(tmp), method, budget, seed)
        t0 = time.perf_counter()
        try:
            trial, code = run_graph_trial(cfg, path)
        except DemoError as exc:
            return {"method": method, "budget": used, "seed": seed, "error": str(exc).splitlines()[0]}
    out = dataclasses.asdict(trial)
    out.update(
        method=method,
        budget=used,
        seed=seed,
        launcher_exit=code,
        run_wall_s=time.perf_counter() - t0,
        load_average_1min=os.getloadavg()[0],
    )
    return out


def summarize(runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per method: tasks, finished, dropped, errors, median angle difference (deg), solve and wall
    time per action (s, over all actions of its tasks)."""
    out: dict[str, dict[str, Any]] = {}
    for method in dict.fromkeys(r["method"] for r in runs):
        mine = [r for r in runs if r["method"] == method]
        ran = [r for r in mine if "error" not in r]
        solve = [s for r in ran for s in r["solve_s"]]
        actions = sum(r["actions"] for r in ran)
        angles = [math.degrees(r["angle_rad"]) for r in ran]
        out[method] = {
            "budget": mine[0]["budget"],
            "tasks": len(mine),
            "errors": len(mine) - len(ran),
            "finished": sum(bool(r["finished"]) for r in ran),
            "dropped": sum(bool(r["dropped"]) for r in ran),
            "angle_deg_median": float(np.median(angles)) if ran else None,
            "angle_deg": [round(a, 1) for a in angles],
            "solve_s_mean": float(np.mean(solve)) if solve else None,
            "solve_s_max": float(np.max(solve)) if solve else None,
            "wall_s_per_action": sum(r["wall_s"] for r in ran) / actions if actions else None,
        }
    return out


def readme_table(result: dict[str, Any], argv: list[str]) -> str:
    from avo_core.eval.paper import method_label

    def num(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    seeds = ", ".join(map(str, result["seeds"]))
    measured = result.get("command")
    source = f"Measured by `{measured}`, rendered" if measured and argv and "--from" in argv else "Generated"
    lines = [
        f"{source} by `bench/demo_methods.py {' '.join(argv)}` ({result['machine']}; one graph at a "
        f"time, tuning seeds {seeds}, load average {result['load_average_1min_mean']:.1f}"
        f"{', partial: stopped early' if result['partial'] else ''}). Each row is `avo demo --method M "
        "--budget B --seed S` over the seeds: the task through every node, its result from what the graph "
        "published.",
        "",
        "| method | budget | tasks | finished | dropped | angle difference (deg), per seed | median | "
        "solve per action (s), mean / max | wall per action (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for method, s in result["summary"].items():
        errors = f" ({s['errors']} could not run)" if s["errors"] else ""
        lines.append(
            f"| {method_label(method)} | {s['budget']} | {s['tasks']}{errors} | {s['finished']} | "
            f"{s['dropped']} | {', '.join(f'{a:.1f}' for a in s['angle_deg'])} | "
            f"{num(s['angle_deg_median'], '.1f')} | {num(s['solve_s_mean'], '.2f')} / "
            f"{num(s['solve_s_max'], '.2f')} | {num(s['wall_s_per_action'], '.2f')} |"
        )
    return "\n".join(lines)


def _result(runs: list[dict[str, Any]], seeds: list[int], partial: bool, command: str = "") -> dict[str, Any]:
    loads = [r["load_average_1min"] for r in runs if "load_average_1min" in r]
    return {
        "what": "bench/demo_methods.py: avo demo's task per method and seed through the sim graph",
        "command": command,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "seeds": seeds,
        "partial": partial,
        "load_average_1min_mean": float(np.mean(loads)) if loads else 0.0,
        "summary": summarize(runs) if runs else {},
        "runs": runs,
    }


def main(argv: list[str] | None = None) -> int:
    from avo_core.methods import method_names

    names = method_names()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", nargs="+", default=names, choices=names, metavar="METHOD")
    parser.add_argument("--seeds", nargs="+", type=int, default=[FIRST_TUNING_SEED], help="tuning seeds")
    parser.add_argument("--budget", default=None, help="solver.budgets entry (default: avo demo's)")
    parser.add_argument("--params", default=None, help="a parameter file for every graph")
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--readme", default=None, help="write the table between its demo_methods markers")
    parser.add_argument("--from", dest="source", default=None, help="a saved --json run: only --readme")
    args = parser.parse_args(argv)
    shown = list(argv if argv is not None else sys.argv[1:])
    if any(s < FIRST_TUNING_SEED for s in args.seeds):
        parser.error(
            f"--seeds: {sorted(s for s in args.seeds if s < FIRST_TUNING_SEED)} are final seeds (0-49 run "
            f"once per configuration, by avo evaluate); demos run on tuning seeds >= {FIRST_TUNING_SEED}"
        )
    from avo_core.eval.report import saved_run_for_readme

    try:
        saved = saved_run_for_readme(args.readme, args.source, README_MARKERS, "demo methods table")
    except ValueError as exc:
        parser.error(str(exc))
    if saved is not None:
        result = saved
    else:
        from avo_core.config import ConfigError

        # A ROS domain of its own unless ROS_DOMAIN_ID is set: another graph on the shipped domain
        # would mix its states into this one's.
        os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 200))
        signal.signal(signal.SIGTERM, _interrupt)
        runs: list[dict[str, Any]] = []
        partial = False
        try:
            for method in args.methods:
                for seed in args.seeds:
                    try:
                        run = run_one(args.params, method, args.budget, seed)
                    except (ConfigError, ValueError) as exc:
                        parser.error(str(exc))
                    runs.append(run)
                    ended = run.get("error") or run["detail"] or ("finished" if run["finished"] else "")
                    print(f"{method} seed {seed}: {ended}", flush=True)
        except KeyboardInterrupt:
            partial = True
            print("stopped: the tasks done so far are kept", file=sys.stderr)
        result = _result(runs, list(args.seeds), partial, " ".join(["bench/demo_methods.py", *shown]))
        text = json.dumps(result, indent=1)
        print(json.dumps(result["summary"], indent=1))
        if args.json:
            Path(args.json).write_text(text + "\n", encoding="utf-8")
    if args.readme:
        from avo_core.eval.report import replace_marked_section

        replace_marked_section(
            args.readme, readme_table(result, shown), *README_MARKERS, "demo methods table"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
