"""``avo bench`` figures of the task model: constraints + Jacobians of the turn problem.

B = 32 problems x N = 8 particles x T = 12 knots, turn mode (all fingers in contact), start
states around the nominal grasp. Reports the median wall time of one ``evaluate`` call
(cost, gradient, every constraint and its Jacobian blocks) per problem and in total, and
the process CPU time of the same calls (all threads summed): on a shared machine the wall
time includes waiting for the CPU, the CPU time does not.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import torch

from avo_core.config import load_config
from avo_core.task.problem import make_problem, planner_state
from avo_core.task.spec import task_from_config

B, N, T = 32, 8, 12


def _time_evaluate(dtype: torch.dtype, device: str, repeats: int = 10) -> tuple[float, float]:
    """Median wall ms and median process-CPU ms of one evaluate call."""
    cfg = load_config()
    task = task_from_config(cfg)
    gen = torch.Generator().manual_seed(0)
    nominal = torch.tensor(cfg["scene"]["hand"]["nominal_grasp"], dtype=torch.float64)
    q = nominal + 0.05 * torch.randn(B, 16, generator=gen, dtype=torch.float64)
    euler = torch.cat([0.02 * torch.randn(B, 2, generator=gen, dtype=torch.float64), torch.rand(B, 1)], -1)
    start = planner_state(q, euler).to(device=device, dtype=dtype)
    problem = make_problem(task, "turn", start, cfg, horizon=T)
    x = problem.initial_particles(N, [torch.Generator(device=device).manual_seed(b) for b in range(B)])
    for _ in range(3):
        problem.evaluate(x)
    wall, cpu = [], []
    for _ in range(repeats):
        if x.is_cuda:
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        problem.evaluate(x)
        if x.is_cuda:
            torch.cuda.synchronize()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall) * 1e3, statistics.median(cpu) * 1e3


def constraints(args: argparse.Namespace) -> dict[str, Any]:
    device = getattr(args, "device", "cpu") or "cpu"
    ms32, cpu32 = _time_evaluate(torch.float32, device)
    ms64, cpu64 = _time_evaluate(torch.float64, device)
    return {
        "constraints_ms_per_problem": round(ms32 / B, 3),
        "constraints_ms_total": round(ms32, 2),
        "constraints_cpu_ms_per_problem": round(cpu32 / B, 3),
        "constraints_ms_per_problem_float64": round(ms64 / B, 3),
        "constraints_ms_total_float64": round(ms64, 2),
        "constraints_cpu_ms_per_problem_float64": round(cpu64 / B, 3),
    }


BENCHMARKS = {"constraints": constraints}
