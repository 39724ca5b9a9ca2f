"""Do two versions of the code compute the same bits? Record, then compare.

    .venv/bin/python bench/bitwise.py record FILE      # at the old version (e.g. a git worktree)
    .venv/bin/python bench/bitwise.py compare FILE     # at the new one: exit status 1 on a difference

Records every field of the task problems' evaluations (pregrasp, regrasp, turn; float32 and
float64; with and without Jacobians; three batch and horizon shapes) and short CSVTO solves
(cold, then a resampled warm start, and one 10-problem batch whose linear algebra is split
over threads), all from fixed seeds; then T.O., AVO and Single VF planned over every
sub-task with :class:`avo_core.planner.SubtaskPlanner` (a first solve, an online solve, a
pipelined prepare and its correction), with a small budget so it stays fast. A change meant
to be only faster (fewer tensor operations, the same arithmetic) must compare equal
everywhere (``torch.equal``: every value the same, signed zeros aside); then the evaluations
in the README still hold without a rerun. Run both sides with the same torch threads (default 2):
reductions may round differently with another count.
"""

from __future__ import annotations

import argparse
import copy
import sys

import torch

from avo_core.config import load_config
from avo_core.eval.experiment import build_method
from avo_core.planner import Pipeline, PipelineSettings, SubtaskPlanner
from avo_core.solver.csvto import CSVTO, make_generators
from avo_core.task.problem import make_problem, perturbed_start_states
from avo_core.task.spec import task_from_config

SHAPES = ((1, 12), (3, 5), (2, 1))  # (B, T)


def _start(cfg: dict, batch: int, dtype: torch.dtype) -> torch.Tensor:
    return perturbed_start_states(cfg, batch, seed=1).to(dtype)


def record() -> dict[str, torch.Tensor]:
    cfg = load_config()
    task = task_from_config(cfg)
    out: dict[str, torch.Tensor] = {}
    for sub in ("pregrasp", "regrasp", "turn"):
        for dtype in (torch.float32, torch.float64):
            for batch, horizon in SHAPES:
                start = _start(cfg, batch, dtype)
                problem = make_problem(task, sub, start, cfg, horizon=horizon, dtype=dtype)
                x = problem.initial_particles(4, make_generators(range(batch)))
                noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=dtype)
                x = x + 0.01 * noise
                for jacobians in (True, False):
                    ev = problem.evaluate(x, jacobians=jacobians)
                    key = f"evaluate/{sub}/{dtype}/B{batch}/T{horizon}/jac={jacobians}"
                    for field, value in vars(ev).items():
                        if value is not None:
                            out[f"{key}/{field}"] = value.clone()
                if dtype == torch.float32 and horizon > 1:
                    solver = CSVTO(cfg["solver"])
                    cold = solver.solve(problem, 6, generators=make_generators(range(batch)))
                    warm = solver.solve(
                        problem, 4, x0=cold.particles, generators=make_generators(range(batch)), resample=True
                    )
                    key = f"solve/{sub}/B{batch}/T{horizon}"
                    out[f"{key}/particles"] = cold.particles
                    out[f"{key}/slacks"] = cold.slacks
                    out[f"{key}/warm_particles"] = warm.particles
    problem = make_problem(task, "turn", _start(cfg, 10, torch.float32), cfg, horizon=12, dtype=torch.float32)
    split = dict(cfg["solver"], linalg_threads={"count": 2, "min_particles": 1})
    out["solve/turn/B10/T12/split/particles"] = (
        CSVTO(split).solve(problem, 4, generators=make_generators(range(10))).particles
    )
    out.update(record_methods(cfg, task))
    return out


METHODS = ("to", "avo", "single_vf")


def record_methods(cfg: dict, task) -> dict[str, torch.Tensor]:  # type: ignore[no-untyped-def]
    """Every method planned over every sub-task (float64, as the runner): two trials, a cold
    solve, an online solve and a pipelined prepare + correction, with a 6/3 iteration budget."""
    cfg = copy.deepcopy(cfg)
    cfg["solver"]["budgets"]["bitwise"] = {s.name: {"first": 6, "online": 3} for s in task.sequence}
    out: dict[str, torch.Tensor] = {}
    pipe = Pipeline(PipelineSettings.from_config(cfg))
    for name in METHODS:
        method = build_method(name, cfg, task)
        for k, sub in enumerate(task.sequence):
            start = _start(cfg, 2, torch.float64)
            planner = SubtaskPlanner(
                cfg,
                task,
                sub.name,
                budget="bitwise",
                seeds=[s * 1000 + k for s in (0, 1)],
                extra_costs=method.extra_costs.get(sub.name, ()),
                initializer=method.initializers.get(sub.name),
            )
            planner.begin(start)
            key = f"method/{name}/{sub.name}"
            steps = [planner.plan(start)]
            if planner.horizon > 2:
                predicted = planner.predicted_state(steps[0])
                steps.append(planner.plan(predicted))
                ready = pipe.prepare(planner, planner.predicted_state(steps[1]))
                steps.append(planner.take(ready.step, ready.predicted + 1e-3, 2))
            for i, step in enumerate(steps):
                out[f"{key}/{i}/q_target"] = step.q_target.clone()
                out[f"{key}/{i}/particles"] = step.result.particles.clone()
                out[f"{key}/{i}/cost"] = step.result.cost.clone()
    return out


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=("record", "compare"))
    parser.add_argument("file", help="the recording (torch.save format)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    now = record()
    if args.action == "record":
        torch.save(now, args.file)
        print(f"recorded {len(now)} tensors to {args.file}")
        return
    try:
        then = torch.load(args.file)
    except FileNotFoundError:
        sys.exit(f"bitwise: no recording at {args.file}; make one with: bench/bitwise.py record {args.file}")
    missing = sorted(set(then) - set(now))
    new = sorted(set(now) - set(then))
    differ = [k for k in then if k in now and not _same(then[k], now[k])]
    for k in differ:
        a, b = then[k].double(), now[k].double()
        if a.shape == b.shape:
            print(f"differs: {k} (largest difference {(a - b).abs().max().item():.3g})")
        else:
            print(f"differs: {k} (shape {tuple(a.shape)} -> {tuple(b.shape)})")
    for k in missing:
        print(f"missing now: {k}")
    print(f"{len(then)} recorded tensors: {len(differ)} differ, {len(missing)} missing now, {len(new)} new")
    if differ or missing:
        sys.exit(1)


if __name__ == "__main__":
    main()
