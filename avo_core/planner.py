"""Receding-horizon planning of one sub-task: the one object the runner and the ROS planner share.

    planner = SubtaskPlanner(cfg, task, "turn", budget="high", seeds=[0, 1])
    planner.begin(state)                  # state (B, 15): 12 planned joints + object XYZ Euler
    while not planner.done:
        step = planner.plan(state)        # step.q_target (B, 16) -> the hand
        state = ...measure...

The first solve of a sub-task runs the budget's "first" (warm-up) iterations from the
problem's default particles (or a custom initialiser); every later solve rebuilds the
problem from the measured state with the horizon shrunk by one, warm-starts from the
previous particles with the executed knot dropped, resamples them by penalty, and runs the
"online" iterations. Methods differ only in the extra cost terms (value function, contact
cost) and the initialiser passed in, never in a copy of this loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from avo_core.robots import allegro
from avo_core.solver.csvto import CSVTO, SolveResult, budget_iterations, make_generators, shift_particles
from avo_core.solver.problem import ExtraCost, Initializer
from avo_core.task import ContactTrajectoryProblem, KnotLayout, TaskSpec, full_joints, make_problem

# (problem, knot offset of the problem's first knot within the sub-task) -> extra cost term.
ExtraCostFactory = Callable[[ContactTrajectoryProblem, int], ExtraCost]


@dataclass
class PlanStep:
    """One planning step of B trials.

    q_target:   (B, 16) joint targets to send (planned joints q + dq of the first knot, ring held)
    best:       (B, T, nv) best particle of each trial (knot 0 is the action being executed)
    result:     the solver's result (particles, penalties, history, timing)
    iterations: CSVTO iterations run
    plan_s:     wall-clock seconds of this step (problem build + solve)
    step:       0-based step within the sub-task
    extra_cost_s: the part of plan_s spent on the method's extra cost terms (building them for
                this step's problem and evaluating them in the solve); 0 for T.O.
    """

    q_target: Tensor
    best: Tensor
    result: SolveResult
    iterations: int
    plan_s: float
    step: int
    extra_cost_s: float = 0.0


class SubtaskPlanner:
    """CSVTO with a shrinking horizon over one sub-task, for B trials at once."""

    def __init__(
        self,
        cfg: Mapping[str, Any],
        task: TaskSpec,
        subtask: str,
        budget: str = "high",
        seeds: Sequence[int] | None = None,
        extra_costs: Sequence[ExtraCostFactory] = (),
        initializer: Initializer | None = None,
        num_particles: int | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        self.cfg = cfg
        self.task = task
        self.sub = task.subtask(subtask)
        self.layout = KnotLayout.of(self.sub.mode)
        self.budget = budget
        self.seeds = list(seeds) if seeds is not None else None
        self.extra_cost_factories = list(extra_costs)
        self.initializer = initializer
        self.num_particles = num_particles
        self.device = torch.device(device)
        self.dtype = dtype
        self.solver = CSVTO(cfg["solver"], device=self.device, dtype=dtype)
        # Fail now, not at the first step, when the budget names no such sub-task.
        self.first_iterations = budget_iterations(cfg["solver"], budget, subtask, online=False)
        self.online_iterations = budget_iterations(cfg["solver"], budget, subtask, online=True)
        lower, upper = allegro.joint_limits(dtype=dtype, device=self.device)
        margin = float(task.constraints.joint_limit_margin)
        self._q_lo, self._q_hi = lower + margin, upper - margin
        self._ring = torch.as_tensor(cfg["scene"]["hand"]["ring_hold"], dtype=dtype, device=self.device)
        self._particles: Tensor | None = None
        self._zeta: Tensor | None = None
        self._generators: list[torch.Generator] | None = None
        self.step_index = 0

    @property
    def horizon(self) -> int:
        """Knots of the sub-task (T)."""
        return int(self.sub.horizon)

    @property
    def remaining(self) -> int:
        """Knots still to execute."""
        return self.horizon - self.step_index

    @property
    def done(self) -> bool:
        return self.step_index >= self.horizon

    def begin(self, state: Tensor, zeta: Tensor | None = None) -> None:
        """Start the sub-task from measured planner states (B, 15); zeta (B,) = start yaw by default."""
        if state.ndim != 2 or state.shape[-1] != 15:
            raise ValueError(f"state must have shape (B, 15), got {tuple(state.shape)}")
        state = state.to(self.device, self.dtype)
        batch = state.shape[0]
        seeds = self.seeds if self.seeds is not None else list(range(batch))
        if len(seeds) != batch:
            raise ValueError(f"got {len(seeds)} seeds for {batch} trials")
        self._generators = make_generators([int(s) for s in seeds], self.device)
        self._zeta = state[:, 14].clone() if zeta is None else zeta.to(self.device, self.dtype)
        self._particles = None
        self.step_index = 0

    def plan(self, state: Tensor) -> PlanStep:
        """Plan from measured planner states (B, 15) and return the first action."""
        if self._zeta is None or self._generators is None:
            raise RuntimeError("call begin(state) before plan(state)")
        if self.done:
            raise RuntimeError(f"sub-task '{self.sub.name}' already executed its {self.horizon} knots")
        t0 = time.perf_counter()
        state = state.to(self.device, self.dtype)
        problem = make_problem(
            self.task,
            self.sub.name,
            state,
            self.cfg,
            horizon=self.remaining,
            zeta=self._zeta,
            device=self.device,
            dtype=self.dtype,
        )
        t_extra = time.perf_counter()
        extra = [factory(problem, self.step_index) for factory in self.extra_cost_factories]
        build_extra_s = time.perf_counter() - t_extra
        first = self._particles is None
        iterations = self.first_iterations if first else self.online_iterations
        x0 = None if first else shift_particles(self._particles)  # type: ignore[arg-type]
        result = self.solver.solve(
            problem,
            iterations,
            x0=x0,
            generators=self._generators,
            extra_costs=extra,
            initializer=self.initializer if first else None,
            resample=not first,
            num_particles=self.num_particles,
        )
        self._particles = result.particles
        q_target = self.action(state, result.best)
        step = PlanStep(
            q_target=q_target,
            best=result.best,
            result=result,
            iterations=iterations,
            plan_s=time.perf_counter() - t0,
            step=self.step_index,
            extra_cost_s=build_extra_s + result.timing["extra"] if extra else 0.0,
        )
        self.step_index += 1
        return step

    def action(self, state: Tensor, best: Tensor) -> Tensor:
        """Joint targets (B, 16) of the first knot: q + dq for the planned joints, ring held."""
        q_planned = state[:, :12] + best[:, 0, self.layout.dq]
        return self.clamp(full_joints(q_planned, self._ring))

    def final_configuration(self, best: Tensor) -> Tensor:
        """Joint configuration (B, 16) of the last knot of a plan (the pregrasp executes only this)."""
        return full_joints(best[:, -1, self.layout.q], self._ring)

    def clamp(self, q: Tensor) -> Tensor:
        """Joint targets (B, 16) clamped inside the joint limits less the task's margin."""
        return torch.minimum(torch.maximum(q, self._q_lo), self._q_hi)
