"""CSVTO on the screwdriver problem of avo_core.task: the warm-up solve of each sub-task of the
shipped sequence (pregrasp, regrasp, turn), from the default initialisation, with the high
budget's first-step iterations."""

from __future__ import annotations

import math

import pytest
import torch

from avo_core.config import load_config
from avo_core.solver.csvto import CSVTO, budget_iterations, make_generators
from avo_core.task.problem import make_problem, planner_state
from avo_core.task.spec import task_from_config

CFG = load_config()
TASK = task_from_config(CFG)
B = 2


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _starts(b: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    nominal = torch.tensor(CFG["scene"]["hand"]["nominal_grasp"], dtype=torch.float64)
    q = nominal + 0.05 * torch.randn(b, 16, generator=gen, dtype=torch.float64)
    tilt = 0.02 * torch.randn(b, 2, generator=gen, dtype=torch.float64)
    yaw = 2 * math.pi * torch.rand(b, 1, generator=gen, dtype=torch.float64)
    return planner_state(q, torch.cat([tilt, yaw], -1))


@pytest.mark.slow
@pytest.mark.parametrize("subtask", ["pregrasp", "regrasp", "turn"])
def test_warmup_cuts_constraint_violation_100x(subtask: str) -> None:
    problem = make_problem(TASK, subtask, _starts(B), CFG)
    iterations = budget_iterations(CFG["solver"], "high", subtask, online=False)
    res = CSVTO(CFG["solver"]).solve(problem, iterations, generators=make_generators([10, 11]))
    mean = res.history["violation_mean"]  # (iterations + 1, B): mean over particles and rows
    assert torch.isfinite(res.particles).all()
    assert (mean[-1] * 100 <= mean[0]).all(), (subtask, (mean[0] / mean[-1]).tolist())
    # The executed (best) particle is far more feasible than the average start.
    best = res.violation.gather(1, res.best_index[:, None]).squeeze(1)  # sum over rows
    start_sum = mean[0] * (problem.num_eq + problem.num_ineq) * problem.horizon
    assert (best * 100 <= start_sum).all(), (subtask, (start_sum / best).tolist())
