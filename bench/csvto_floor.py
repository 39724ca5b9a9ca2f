"""What one CSVTO iteration on the turn problem cannot go below with dense knot blocks.

    .venv/bin/python bench/csvto_floor.py [--batch 32] [--threads 2] [--repeats 5]

The solver's linear algebra works on dense per-knot blocks: for every particle and knot the
Gram block A[t, t] = [cur | prev] [cur | prev]^T (m x m, m = 61 rows from 54 columns on the
turn problem) and its Cholesky factor. This script times only those two kernels, batched
exactly as the solver batches them (one product over all T x M blocks; T sequential batched
Cholesky calls, the particles split over ``solver.linalg_threads`` threads as in the solver),
plus the problem's own evaluation with Jacobians, on the real turn problem (B problems x
N = 8 particles, T = 12) of ``avo bench``'s ``csvto`` figure. Every other part of an
iteration (Schur updates, triangular solves, Jacobian products, the kernel) comes on top.

Prints JSON: best-of-repeats milliseconds per problem-iteration for each part, their sum
(``floor_ms``), the figure's target and ``floor_over_target``. A floor above the target
means the target needs a smaller or sparser per-knot system, not a faster dense pipeline.
On a shared machine take the minimum of several runs.
"""

from __future__ import annotations

import argparse
import json

import torch

from avo_core.bench import TARGETS, best_ms
from avo_core.config import load_config
from avo_core.solver.banded import _run_split
from avo_core.solver.bench import N, T, _turn_problem
from avo_core.solver.csvto import CSVTO, make_generators
from avo_core.task.spec import task_from_config

# The design's targets (avo_core.bench.TARGETS), ms per problem-iteration, by batch size.
_LIMITS = {t.figure: t.limit for t in TARGETS}
TARGET_MS = {1: _LIMITS["csvto_iter_ms"], 32: _LIMITS["csvto_problem_iter_ms_batched"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32, help="problems B (N = 8 particles each)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.batch < 1 or args.threads < 1 or args.repeats < 1:
        parser.error("--batch, --threads and --repeats must be >= 1")
    torch.set_num_threads(args.threads)
    cfg = load_config()
    solver = CSVTO(cfg["solver"])
    problem = _turn_problem(cfg, task_from_config(cfg), args.batch, "cpu", torch.float32)
    x = problem.initial_particles(N, make_generators(range(args.batch)))

    ev = problem.evaluate(x, jacobians=True)
    cols = list(problem.prev_columns)
    cur = torch.cat([ev.eq_jac_cur, ev.ineq_jac_cur], -2).permute(2, 0, 1, 3, 4)
    prev = torch.cat([ev.eq_jac_prev, ev.ineq_jac_prev], -2)[..., cols].permute(2, 0, 1, 3, 4)
    M = args.batch * N
    joint = torch.cat([cur, prev], -1).reshape(T, M, cur.shape[-2], -1).to(torch.float64)
    m = joint.shape[-2]
    gram = joint @ joint.transpose(-1, -2) + 1e-6 * torch.eye(m, dtype=torch.float64)
    prod = torch.empty_like(gram)  # the products go into kept buffers, as in the solver's Workspace
    out = torch.empty_like(gram).transpose(-1, -2)  # column-major, as the solver's factor
    info = torch.empty(M, dtype=torch.int32)
    workers = solver.linalg_workers(M)

    def cholesky() -> None:
        def part(s: slice) -> None:
            for t in range(T):
                torch.linalg.cholesky_ex(gram[t, s], out=(out[t, s], info[s]))

        _run_split(part, M, workers)

    def gram_product() -> None:
        torch.matmul(joint, joint.transpose(-1, -2), out=prod)

    per = float(args.batch)
    parts = {
        "evaluate_ms": best_ms(lambda: problem.evaluate(x, jacobians=True), args.repeats, inner=3) / per,
        "gram_ms": best_ms(gram_product, args.repeats, inner=3) / per,
        "cholesky_ms": best_ms(cholesky, args.repeats, inner=3) / per,
    }
    floor = sum(parts.values())
    target = TARGET_MS.get(args.batch)
    report: dict[str, object] = {
        "batch": args.batch,
        "particles": N,
        "horizon": T,
        "rows_per_knot": m,
        "columns_per_knot": joint.shape[-1],
        "threads": args.threads,
        "linalg_workers": workers,
        **{k: round(v, 3) for k, v in parts.items()},
        "floor_ms": round(floor, 3),
    }
    if target is not None:
        report["target_ms"] = target
        report["floor_over_target"] = round(floor / target, 2)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
