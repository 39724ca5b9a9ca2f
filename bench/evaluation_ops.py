"""Tensor operations per evaluation of the task's trajectory problems: a count, not a timing.

    .venv/bin/python bench/evaluation_ops.py [--batch 1] [--particles 8] [--horizon 12] [--top 8]

Prints JSON per sub-task (pregrasp, regrasp, turn): the torch operations one
``ContactTrajectoryProblem.evaluate`` dispatches (with Jacobians, float32), all of them and
those that are not views, and the avo_core functions that dispatch the most. At one problem
(B = 1) each operation's fixed cost, not its arithmetic, is what an evaluation costs on the
CPU, so this count follows the time; unlike the time it is exactly repeatable, however busy
the machine is, which makes it the figure to compare two versions of the code by.
"""

from __future__ import annotations

import argparse
import collections
import json
import traceback
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from avo_core.config import load_config
from avo_core.task.problem import make_problem, perturbed_start_states
from avo_core.task.spec import task_from_config

# Operations that make a view of their input: metadata only, a fraction of a real one's cost.
VIEWS = {
    "aten.alias",
    "aten.as_strided",
    "aten.detach",
    "aten.diagonal",
    "aten.expand",
    "aten.permute",
    "aten.select",
    "aten.slice",
    "aten.split",
    "aten.squeeze",
    "aten.t",
    "aten.transpose",
    "aten.unbind",
    "aten.unflatten",
    "aten.unsqueeze",
    "aten.view",
    "aten._unsafe_view",
}


class _Counter(TorchDispatchMode):
    """Counts every dispatched operation, and the non-view ones by the innermost avo_core function."""

    def __init__(self) -> None:
        super().__init__()
        self.total = 0
        self.non_view = 0
        self.by_function: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.total += 1
        if str(func.overloadpacket) not in VIEWS:
            self.non_view += 1
            frames = [f for f in traceback.extract_stack() if "avo_core" in f.filename]
            if frames:
                f = frames[-1]
                self.by_function[f"{f.filename.split('avo_core')[-1].lstrip('/')}:{f.name}"] += 1
        return func(*args, **(kwargs or {}))


def count(subtask: str, batch: int, particles: int, horizon: int, top: int) -> dict[str, Any]:
    cfg = load_config()
    task = task_from_config(cfg)
    start = perturbed_start_states(cfg, batch, seed=0).to(torch.float32)
    problem = make_problem(task, subtask, start, cfg, horizon=horizon, dtype=torch.float32)
    x = problem.initial_particles(particles, [torch.Generator().manual_seed(b) for b in range(batch)])
    problem.evaluate(x)  # first call: caches (kinematic tables, constants) are filled
    with _Counter() as c:
        problem.evaluate(x)
    return {
        "ops": c.total,
        "ops_non_view": c.non_view,
        "by_function": dict(c.by_function.most_common(top)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1, help="problems B (default 1)")
    parser.add_argument("--particles", type=int, default=8, help="particles N (default 8)")
    parser.add_argument("--horizon", type=int, default=12, help="knots T (default 12)")
    parser.add_argument("--top", type=int, default=8, help="functions listed per sub-task (default 8)")
    args = parser.parse_args()
    for name, value in (("batch", args.batch), ("particles", args.particles), ("horizon", args.horizon)):
        if value < 1:
            parser.error(f"--{name} must be >= 1, got {value}")
    out = {
        sub: count(sub, args.batch, args.particles, args.horizon, args.top)
        for sub in ("pregrasp", "regrasp", "turn")
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
