"""``avo bench`` figures of the CSVTO solver.

- ``solver_synthetic``: the solver's own time per iteration (everything but the problem's
  ``evaluate``) on a random block-bidiagonal problem of the screwdriver turn problem's size
  (T = 12, nv = 40, 28 equality + 32 inequality rows per knot), N = 8 particles, for one
  problem and for B = 32 problems batched.
- ``csvto``: whole iterations (solver + screwdriver problem evaluation) on the turn problem
  of ``avo_core.task`` (in the planner's dtype, ``PROBLEM_DTYPE``), N = 8, T = 12: one problem
  (``csvto_iter_ms``) and 32 problems batched (``csvto_problem_iter_ms_batched``), each with
  the share of the solver's time spent forming and factorising dC dC^T
  (``csvto_factor_iter_ms``, ``csvto_factor_problem_iter_ms_batched``): the block Cholesky
  is batched over particles, but on the CPU torch runs one LAPACK factorisation per particle
  and knot, so it bounds what batching can reach (with 32 problems the particles are split
  over ``solver.linalg_threads`` threads, one LAPACK call stream per core;
  ``csvto_linalg_split_speedup_batched`` is the solver time without that split over the time
  with it, from alternating solves). ``csvto_structured_speedup`` (B = 1) and
  ``csvto_structured_speedup_batched`` (B = 32): per problem-iteration, ``solver.linalg: dense``
  over ``structured``, from alternating solves of the same problem in one run, with both
  medians (``csvto_dense_iter_ms``, ``csvto_structured_iter_ms`` and the ``_problem_iter_ms_batched``
  pair).

Each figure is the median over repeats of (wall time of a solve / iterations).
"""

from __future__ import annotations

import argparse
import statistics
from typing import Any

import torch

from avo_core.config import load_config
from avo_core.solver.csvto import CSVTO, make_generators
from avo_core.solver.synthetic import SyntheticProblem

N, T, ITERS, REPEATS = 8, 12, 10, 3


def _time_solves(
    solver: CSVTO, problem: Any, iterations: int = ITERS, repeats: int = REPEATS
) -> dict[str, float]:
    """Median per-iteration wall times (ms) of each key of SolveResult.timing (total, evaluate,
    solver, extra, factor)."""
    gens = lambda: make_generators(range(problem.batch_size), solver.device)  # noqa: E731
    solver.solve(problem, 2, generators=gens())  # warm-up
    runs = []
    for _ in range(repeats):
        if solver.device.type == "cuda":
            torch.cuda.synchronize()
        res = solver.solve(problem, iterations, generators=gens())
        if solver.device.type == "cuda":
            torch.cuda.synchronize()
        # One extra values-only evaluation is in the totals; spread over the iterations.
        runs.append({k: v * 1e3 / iterations for k, v in res.timing.items()})
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def solver_synthetic(args: argparse.Namespace) -> dict[str, float]:
    device = getattr(args, "device", "cpu") or "cpu"
    cfg = load_config()["solver"]
    solver = CSVTO(cfg, device=device)
    out: dict[str, float] = {}
    for B, suffix in ((1, ""), (32, "_batched")):
        prob = SyntheticProblem(
            batch_size=B, horizon=T, knot_dim=40, num_eq=28, num_ineq=32, device=device, dtype=torch.float32
        )
        t = _time_solves(solver, prob)
        if B == 1:
            out["solver_only_iter_ms"] = round(t["solver"], 2)
            out["synthetic_iter_ms"] = round(t["total"], 2)
        else:
            out["solver_only_problem_iter_ms_batched"] = round(t["solver"] / B, 3)
            out["solver_only_iter_ms_batched_total"] = round(t["solver"], 1)
            out["synthetic_problem_iter_ms" + suffix] = round(t["total"] / B, 3)
    return out


# The turn problem's dtype in the csvto figures: the planner's (``SubtaskPlanner``'s default, float64).
# Until issue 19's compiled evaluation these figures used float32, the cheaper dtype of the torch
# evaluation; the compiled rows are float64 inside, and a float32 problem only adds casts.
PROBLEM_DTYPE = torch.float64


def _turn_problem(cfg: Any, task: Any, batch: int, device: str, dtype: torch.dtype) -> Any:
    """The turn problem (T knots) from B random grasps near the nominal one, seeded."""
    from avo_core.task.problem import make_problem, perturbed_start_states

    start = perturbed_start_states(cfg, batch, seed=0).to(device=device, dtype=dtype)
    return make_problem(task, "turn", start, cfg, horizon=T, device=device, dtype=dtype)


def csvto(args: argparse.Namespace) -> dict[str, float]:
    from avo_core.task.spec import task_from_config

    device = getattr(args, "device", "cpu") or "cpu"
    cfg = load_config()
    task = task_from_config(cfg)
    solver = CSVTO(cfg["solver"], device=device)
    out: dict[str, float] = {}
    for B in (1, 32):
        problem = _turn_problem(cfg, task, B, device, PROBLEM_DTYPE)
        t = _time_solves(solver, problem)
        if B == 1:
            out["csvto_iter_ms"] = round(t["total"], 2)
            out["csvto_solver_only_iter_ms"] = round(t["solver"], 2)
            out["csvto_evaluate_iter_ms"] = round(t["evaluate"], 2)
            out["csvto_factor_iter_ms"] = round(t["factor"], 2)
        else:
            out["csvto_problem_iter_ms_batched"] = round(t["total"] / B, 3)
            out["csvto_solver_only_problem_iter_ms_batched"] = round(t["solver"] / B, 3)
            out["csvto_evaluate_problem_iter_ms_batched"] = round(t["evaluate"] / B, 3)
            out["csvto_factor_problem_iter_ms_batched"] = round(t["factor"] / B, 3)
            out["csvto_linalg_split_speedup_batched"] = _split_speedup(cfg["solver"], solver, problem)
        out.update(_structured_speedup(cfg["solver"], problem, "" if B == 1 else "_batched"))
    return out


def _structured_speedup(cfg: Any, problem: Any, suffix: str) -> dict[str, float]:
    """Whole iterations with ``solver.linalg: dense`` over ``structured`` on the same problem, the
    solves alternating so that the ratio holds however busy the machine is; with both medians
    (ms per problem-iteration)."""
    solvers = {k: CSVTO(dict(cfg, linalg=k), device=problem.device) for k in ("dense", "structured")}
    B = problem.batch_size
    times: dict[str, list[float]] = {k: [] for k in solvers}
    for s in solvers.values():  # warm-up
        s.solve(problem, 2, generators=make_generators(range(B), s.device))
    for _ in range(REPEATS):
        for name, s in solvers.items():
            res = s.solve(problem, ITERS, generators=make_generators(range(B), s.device))
            times[name].append(res.timing["total"] * 1e3 / ITERS / B)
    dense, structured = (statistics.median(times[k]) for k in ("dense", "structured"))
    per = "iter_ms" if B == 1 else "problem_iter_ms"
    return {
        f"csvto_dense_{per}{suffix}": round(dense, 3),
        f"csvto_structured_{per}{suffix}": round(structured, 3),
        f"csvto_structured_speedup{suffix}": round(dense / structured, 3),
    }


def _split_speedup(cfg: Any, solver: CSVTO, problem: Any) -> float:
    """Solver time (all but the problem's evaluate) with the linear algebra on one thread over
    the time with it split over ``linalg_threads``: the same solves, alternating, so that the
    ratio holds however busy the machine is."""
    threads = dict(cfg["linalg_threads"], count=1)
    one = CSVTO(dict(cfg, linalg_threads=threads), device=solver.device)
    one.solve(problem, 2, generators=make_generators(range(problem.batch_size), one.device))  # warm-up
    times: dict[str, list[float]] = {"one": [], "split": []}
    for _ in range(REPEATS):
        for name, s in (("one", one), ("split", solver)):
            res = s.solve(problem, ITERS, generators=make_generators(range(problem.batch_size), s.device))
            times[name].append(res.timing["solver"])
    return round(statistics.median(times["one"]) / statistics.median(times["split"]), 3)


def value_overhead(args: argparse.Namespace) -> dict[str, float]:
    """The value term's own cost: the same turn problem (B = 1, N = 8, T = 12) solved for 25
    iterations with and without J_V (an ensemble of the configured sizes), alternating.

    ``value_overhead_ratio_solve`` is the ratio of the median solve times. Unlike the trial
    figures of ``plan_avo`` it has no other difference between the two runs (their plans and
    states are not the same trajectories there), so it isolates the compute of the queries.
    """
    from avo_core.methods import value_cost_factory
    from avo_core.task.spec import task_from_config
    from avo_core.value.ensemble import ensemble_from_config

    device = getattr(args, "device", "cpu") or "cpu"
    cfg = load_config()
    task = task_from_config(cfg)
    solver = CSVTO(cfg["solver"], device=device, dtype=torch.float64)
    problem = _turn_problem(cfg, task, 1, device, torch.float64)
    mode = cfg["value"]["modes"]["turn"]
    extra = [
        value_cost_factory(ensemble_from_config(cfg, "turn", device=device), mode["alpha"], mode["beta"])(
            problem, 0
        )
    ]
    times: dict[str, list[float]] = {"to": [], "avo": []}
    for _ in range(6):
        for name, ex in (("to", []), ("avo", extra)):
            res = solver.solve(problem, 25, generators=make_generators([0], solver.device), extra_costs=ex)
            times[name].append(res.timing["total"])
    ratio = statistics.median(times["avo"]) / statistics.median(times["to"])
    return {"value_overhead_ratio_solve": round(ratio, 3)}


BENCHMARKS = {"solver_synthetic": solver_synthetic, "csvto": csvto, "value_overhead": value_overhead}
