"""Where a CSVTO iteration's time goes, ``solver.linalg: dense`` against ``structured``.

    .venv/bin/python bench/csvto_structured.py [--batch 1 32] [--iterations 10] [--repeats 2] [--json FILE]

The turn problem of ``avo bench``'s ``csvto`` figure (B problems x N = 8 particles, T = 12,
the planner's float64 problem and linear algebra), solved on one thread. Each part of an iteration is
timed in thread CPU time (``time.thread_time``), not wall time: on a machine shared with
other jobs the CPU time of the solve's own thread is what the code costs, the wall time is
mostly waiting for a core. Parts: evaluate (the problem and the checks), jacobian (the
knot-major copy of the dense blocks; structured: the compact Jacobian, with no copy, and the
dropping of held columns), factor (all of forming and factorising A, with its parts gram, the
Cholesky knot loop: dense, the block Cholesky of A; structured, the compiled factorisation of
K = I + J^T D^-1 J, its blocks included), solve (the applications of A^{-1}, structured: of K^{-1},
with the products with dC that the compiled kernels do inside the solve), jvp / vjp (the products
with dC done on their own), and total. Prints JSON:
ms per problem-iteration, best of the repeats, for each batch size and path, and the
dense / structured ratio of the totals.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import torch

from avo_core.bench import print_report
from avo_core.config import load_config
from avo_core.solver import banded, structured
from avo_core.solver.bench import PROBLEM_DTYPE, N, T, _turn_problem
from avo_core.solver.csvto import CSVTO, make_generators
from avo_core.task.spec import task_from_config

_PARTS = (
    (CSVTO, "_evaluate", "evaluate"),
    (CSVTO, "_jacobian", "jacobian"),
    (CSVTO, "_factor", "factor"),
    (banded.KnotJacobian, "gram", "gram"),
    (banded, "_factor_once", "cholesky_loop"),
    (structured, "_factor_numba", "cholesky_loop"),
    (banded.BlockCholesky, "solve", "solve"),
    (structured.StructuredFactor, "ksolve", "solve"),
    (structured.StructuredFactor, "_ksolve", "solve"),
    (banded.KnotJacobian, "jvp", "jvp"),
    (banded.KnotJacobian, "vjp", "vjp"),
    (structured.StructuredFactor, "_jvp", "jvp"),
    (structured.StructuredFactor, "_vjp", "vjp"),
)


def _instrument(acc: dict[str, float]) -> None:
    """Wrap the parts so that each call adds its thread CPU time to acc[part] (outermost call only)."""
    depth: dict[str, int] = {}

    def wrap(fn: Callable[..., Any], key: str) -> Callable[..., Any]:
        def timed(*a: Any, **k: Any) -> Any:
            depth[key] = depth.get(key, 0) + 1
            t0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                depth[key] -= 1
                if depth[key] == 0:
                    acc[key] = acc.get(key, 0.0) + time.thread_time() - t0

        return timed

    for owner, name, key in _PARTS:
        setattr(owner, name, wrap(getattr(owner, name), key))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 32], help="problems B (N = 8 each)")
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", metavar="FILE", help="also write the report to FILE")
    args = parser.parse_args()
    if min(args.batch) < 1 or args.iterations < 1 or args.repeats < 1:
        parser.error("--batch, --iterations and --repeats must be >= 1")
    torch.set_num_threads(1)
    cfg = load_config()
    task = task_from_config(cfg)
    acc: dict[str, float] = {}
    _instrument(acc)
    report: dict[str, Any] = {"particles": N, "horizon": T, "iterations": args.iterations, "threads": 1}
    for B in args.batch:
        problem = _turn_problem(cfg, task, B, "cpu", PROBLEM_DTYPE)
        solvers = {k: CSVTO(dict(cfg["solver"], linalg=k)) for k in ("dense", "structured")}
        for s in solvers.values():
            s.solve(problem, 2, generators=make_generators(range(B)))
        best: dict[str, dict[str, float]] = {}
        for _ in range(args.repeats):
            for name, s in solvers.items():  # alternating, so that both see the same machine
                acc.clear()
                t0 = time.thread_time()
                s.solve(problem, args.iterations, generators=make_generators(range(B)))
                acc["total"] = time.thread_time() - t0
                row = {k: round(v * 1e3 / args.iterations / B, 3) for k, v in sorted(acc.items())}
                if name not in best or row["total"] < best[name]["total"]:
                    best[name] = row
        rows = problem.num_eq + problem.num_ineq
        report[f"B{B}"] = {
            "rows_per_knot": rows,
            "columns_per_knot": problem.knot_dim,
            **best,
            "speedup_total": round(best["dense"]["total"] / best["structured"]["total"], 3),
        }
        print(json.dumps({f"B{B}": report[f"B{B}"]}), flush=True)
    print_report(report, args.json)


if __name__ == "__main__":
    main()
