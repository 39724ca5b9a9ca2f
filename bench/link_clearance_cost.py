"""What the link-clearance rows cost: the turn problem with ``task.constraints.link_clearance`` on and off.

    .venv/bin/python bench/link_clearance_cost.py [--batch 1 32] [--threads 2] [--rounds 5] [--json FILE]

On the turn problem of ``avo bench``'s ``csvto`` figure (B problems x N = 8 particles, T = 12,
float32), times one evaluation with Jacobians and one CSVTO iteration (a solve of
``avo_core.solver.bench.ITERS`` iterations, per iteration) with the clearance rows on and with
them off, alternating the two ``--rounds`` times so both see the same phases of a shared
machine. Prints JSON: the rows per knot of each, the best milliseconds of each over the rounds
(per problem), and ``*_ratio`` = on / off, the figure to read on a busy machine.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path
from typing import Any

import torch

from avo_core.bench import best_ms, print_report
from avo_core.config import load_config
from avo_core.solver.bench import ITERS, N, T, _turn_problem
from avo_core.solver.csvto import CSVTO, make_generators
from avo_core.task.spec import task_from_config


def _setup(cfg: dict[str, Any], batch: int) -> tuple[Any, torch.Tensor]:
    problem = _turn_problem(cfg, task_from_config(cfg), batch, "cpu", torch.float32)
    return problem, problem.initial_particles(N, make_generators(range(batch)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 32], help="problems B (default 1 32)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--rounds", type=int, default=5, help="alternations of on and off (default 5)")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    if min(args.batch) < 1 or args.threads < 1 or args.rounds < 1:
        parser.error("--batch, --threads and --rounds must be >= 1")
    torch.set_num_threads(args.threads)
    on = load_config()
    if not on["task"]["constraints"]["link_clearance"]["enabled"]:
        parser.error(
            "task.constraints.link_clearance.enabled is false in the configuration; nothing to compare"
        )
    off = copy.deepcopy(on)
    off["task"]["constraints"]["link_clearance"]["enabled"] = False
    solver = CSVTO(on["solver"])
    report: dict[str, Any] = {"threads": args.threads, "rounds": args.rounds, "particles": N, "horizon": T}
    for batch in args.batch:
        cases = {name: _setup(cfg, batch) for name, cfg in (("on", on), ("off", off))}
        best: dict[str, dict[str, float]] = {name: {"evaluate": 1e9, "iteration": 1e9} for name in cases}
        for _ in range(args.rounds):
            for name, (problem, x) in cases.items():
                ev = best_ms(lambda p=problem, x=x: p.evaluate(x, jacobians=True), 1, inner=3)

                def solve(p: Any = problem, b: int = batch) -> None:
                    solver.solve(p, ITERS, generators=make_generators(range(b)))

                it = best_ms(solve, 1, inner=1) / ITERS
                best[name]["evaluate"] = min(best[name]["evaluate"], ev)
                best[name]["iteration"] = min(best[name]["iteration"], it)
        problem_on, problem_off = cases["on"][0], cases["off"][0]
        report[f"B{batch}"] = {
            "ineq_rows_per_knot": {"on": problem_on.num_ineq, "off": problem_off.num_ineq},
            "evaluate_ms_per_problem": {k: round(v["evaluate"] / batch, 3) for k, v in best.items()},
            "iteration_ms_per_problem": {k: round(v["iteration"] / batch, 3) for k, v in best.items()},
            "evaluate_ratio": round(best["on"]["evaluate"] / best["off"]["evaluate"], 3),
            "iteration_ratio": round(best["on"]["iteration"] / best["off"]["iteration"], 3),
        }
    print_report(report, args.json)


if __name__ == "__main__":
    main()
