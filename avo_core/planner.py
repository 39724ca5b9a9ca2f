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

What the offline runner and the ROS planner node share lives here and only here: the sub-task
seed rule (:func:`subtask_seeds`), the planner of sub-task k of a method
(:func:`subtask_planner`), the budget lookup, zeta (the start yaw, :attr:`SubtaskPlanner.zeta`)
and the command a step executes, the pregrasp's press included (:meth:`SubtaskPlanner.command`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from avo_core.grasp import press_offsets
from avo_core.robots import allegro
from avo_core.solver.csvto import CSVTO, SolveResult, budget_iterations, make_generators, shift_particles
from avo_core.solver.problem import ExtraCost, Initializer
from avo_core.task import ContactTrajectoryProblem, KnotLayout, TaskSpec, full_joints, make_problem

if TYPE_CHECKING:
    from avo_core.methods import Method

# (problem, knot offset of the problem's first knot within the sub-task) -> extra cost term.
ExtraCostFactory = Callable[[ContactTrajectoryProblem, int], ExtraCost]


def subtask_seeds(seeds: Sequence[int], k: int) -> list[int]:
    """The solver seeds of sub-task k for trials ``seeds``: seed * 1000 + k (trial ``seed``
    offline and ``ros.planner.seed`` in the graph plan alike)."""
    return [int(s) * 1000 + k for s in seeds]


@dataclass
class PlanStep:
    """One planning step of B trials.

    q_target:   (B, 16) joint targets to send (planned joints q + dq of the first knot, ring held)
    best:       (B, T, nv) best particle of each trial (knot 0 is the action being executed)
    result:     the solver's result (particles, penalties, history, timing)
    iterations: CSVTO iterations run (fewer than the budget's when the solve was stopped early)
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
    # How the action came about: "solved" from the measured state, "prepared" (solved beforehand
    # from the predicted state and sent as it was) or "corrected" (re-solved from the measured
    # state, warm-started from the prepared particles); prepare_s: the prepared solve's seconds
    # (spent while the previous action executed, not in plan_s); stopped_early: the solve ended
    # before its budget's iterations (an anytime solve stopped at its deadline).
    source: str = "solved"
    prepare_s: float = 0.0
    stopped_early: bool = False
    # The extra cost terms of the solve that made this step (their last_cost, error, ...).
    extra_costs: Sequence[ExtraCost] = ()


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
        # The pregrasp (every finger regrasping) executes only its plan's final configuration.
        self.pregrasp = not any(self.sub.mode.bits)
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

    @property
    def zeta(self) -> Tensor:
        """(B,) the goal's reference yaw: the yaw the sub-task started from."""
        if self._zeta is None:
            raise RuntimeError("call begin(state) first")
        return self._zeta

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
        return self._commit(self._solve(state))

    def prepare(self, predicted: Tensor, stop: Callable[[], bool] | None = None) -> PlanStep:
        """The next step solved from predicted states (B, 15), not yet taken (:meth:`take`).

        The same solve as :meth:`plan` would make from ``predicted`` (warm start, resampling,
        budget), stopped early when ``stop()`` turns true (then with fewer iterations). The
        planner's particles and step are left as they are until the step is taken."""
        return self._solve(predicted, stop=stop)

    def take(self, prepared: PlanStep, measured: Tensor, correction_iterations: int | None) -> PlanStep:
        """Execute a prepared step from the measured states (B, 15).

        correction_iterations None: the prepared plan as it is (the action is its first knot's dq
        applied to the measured joints); else re-solve from ``measured`` with that many
        iterations, warm-started from the prepared particles. At a sub-task's first step the
        goal's reference yaw (zeta) becomes the measured one."""
        if prepared.step != self.step_index:
            raise RuntimeError(
                f"prepared step {prepared.step} is not the planner's next step {self.step_index}"
            )
        t0 = time.perf_counter()
        state = measured.to(self.device, self.dtype)
        if self.step_index == 0:
            self._zeta = state[:, 14].clone()
        if correction_iterations is None:
            return self._commit(
                replace(
                    prepared,
                    q_target=self.action(state, prepared.best),
                    plan_s=time.perf_counter() - t0,
                    source="prepared",
                    prepare_s=prepared.plan_s,
                )
            )
        step = self._solve(state, iterations=correction_iterations, x0=prepared.result.particles)
        return self._commit(replace(step, source="corrected", prepare_s=prepared.plan_s))

    def predicted_state(self, step: PlanStep, pregrasp: bool | None = None) -> Tensor:
        """Planner states (B, 15) the plan of ``step`` predicts once its action has executed: the
        state of its first knot, or of its last for the pregrasp (which executes only that)."""
        pregrasp = self.pregrasp if pregrasp is None else pregrasp
        return step.best[:, -1 if pregrasp else 0, self.layout.state].clone()

    def command(self, step: PlanStep, measured: Tensor) -> Tensor:
        """Joint targets (B, 16) to execute for ``step`` solved from ``measured`` (B, 15): its first
        knot's, or for the pregrasp the plan's final configuration pressed onto the screwdriver
        with ``runner.pregrasp`` (press_force along each finger's contact normal), clamped."""
        if not self.pregrasp:
            return step.q_target
        q = self.final_configuration(step.best)
        press = self.cfg["runner"]["pregrasp"]
        euler = measured.to(self.device, self.dtype)[:, 12:15]
        return self.clamp(
            q + press_offsets(self.cfg, q, euler, press["fingers"], float(press["press_force"]))
        )

    def _solve(
        self,
        state: Tensor,
        stop: Callable[[], bool] | None = None,
        iterations: int | None = None,
        x0: Tensor | None = None,
    ) -> PlanStep:
        """Solve the planner's next step from planner states (B, 15); iterations and x0 given:
        a correction solve (no resampling, no initialiser); else the budget's."""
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
        first = self._particles is None and x0 is None
        if iterations is None:
            iterations = self.first_iterations if first else self.online_iterations
            resample = not first
            if not first:
                x0 = shift_particles(self._particles)  # type: ignore[arg-type]
        else:
            resample = False
        result = self.solver.solve(
            problem,
            iterations,
            x0=x0,
            generators=self._generators,
            extra_costs=extra,
            initializer=self.initializer if first else None,
            resample=resample,
            num_particles=self.num_particles,
            stop=stop,
        )
        ran = int(result.history["cost_mean"].shape[0]) - 1
        q_target = self.action(state, result.best)
        return PlanStep(
            q_target=q_target,
            best=result.best,
            result=result,
            iterations=ran,
            plan_s=time.perf_counter() - t0,
            step=self.step_index,
            extra_cost_s=build_extra_s + result.timing["extra"] if extra else 0.0,
            stopped_early=ran < iterations,
            extra_costs=tuple(extra),
        )

    def _commit(self, step: PlanStep) -> PlanStep:
        """Take ``step`` as executed: its particles warm-start the next solve."""
        self._particles = step.result.particles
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


def subtask_planner(
    cfg: Mapping[str, Any],
    task: TaskSpec,
    method: Method,
    k: int,
    seeds: Sequence[int],
    budget: str,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float64,
) -> SubtaskPlanner:
    """The planner of sub-task ``k`` of ``task.sequence`` for trials ``seeds`` under ``method``
    (its extra costs and initialiser for the sub-task), seeded by :func:`subtask_seeds`."""
    sub = task.sequence[k]
    return SubtaskPlanner(
        cfg,
        task,
        sub.name,
        budget=budget,
        seeds=subtask_seeds(seeds, k),
        extra_costs=method.extra_costs.get(sub.name, ()),
        initializer=method.initializers.get(sub.name),
        device=device,
        dtype=dtype,
    )


DEADLINE_POLICIES = ("anytime", "hold")


@dataclass(frozen=True)
class PipelineSettings:
    """``runner.planner`` (runner.yaml): pipelined planning, its tolerances and deadline policy."""

    enabled: bool
    joint_tolerance: float
    object_tolerance: float
    correction_iterations: int
    deadline: str
    first_deadline: str  # the policy of a sub-task's first (warm-up) solve

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> PipelineSettings:
        p = cfg["runner"]["planner"]
        enabled = p["pipeline"]
        if not isinstance(enabled, bool):
            raise ValueError(f"runner.planner.pipeline must be true or false, got {enabled!r}")
        policies = {k: str(p[k]) for k in ("deadline", "first_solve_deadline")}
        for key, policy in policies.items():
            if policy not in DEADLINE_POLICIES:
                raise ValueError(
                    f"runner.planner.{key} must be one of {', '.join(DEADLINE_POLICIES)}, got '{policy}'"
                )
        tol = {k: float(p[k]) for k in ("tolerance_joint_rad", "tolerance_object_rad")}
        for key, value in tol.items():
            if not value >= 0:
                raise ValueError(f"runner.planner.{key} must be >= 0 (rad), got {value}")
        corr = p["correction_iterations"]
        if isinstance(corr, bool) or not float(corr).is_integer() or int(corr) < 0:
            raise ValueError(f"runner.planner.correction_iterations must be an integer >= 0, got {corr!r}")
        return cls(
            enabled=enabled,
            joint_tolerance=tol["tolerance_joint_rad"],
            object_tolerance=tol["tolerance_object_rad"],
            correction_iterations=int(corr),
            deadline=policies["deadline"],
            first_deadline=policies["first_solve_deadline"],
        )


@dataclass
class PipelineStats:
    """What the pipeline did: actions sent as prepared, re-solved (corrected) or solved from the
    measured state (no prediction: the task's first solve, or pipelining off), and prepared
    solves not done at their deadline."""

    prepared: int = 0
    corrected: int = 0
    solved: int = 0
    deadline_misses: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "prepared": self.prepared,
            "corrected": self.corrected,
            "solved": self.solved,
            "deadline_misses": self.deadline_misses,
        }


@dataclass
class Prepared:
    """A step solved from a predicted state before that state was measured.

    planner: the sub-task planner the step belongs to (the next sub-task's, begun from the
    prediction, at a sub-task switch); predicted: (B, 15); missed: not done by its deadline;
    subtask_index: that sub-task's index in the task's sequence."""

    planner: SubtaskPlanner
    step: PlanStep
    predicted: Tensor
    missed: bool
    subtask_index: int = -1  # the index in the task's sequence of the sub-task it belongs to


class Pipeline:
    """Pipelined planning over a task, shared by the offline runner and the planner node.

        pipe = Pipeline(PipelineSettings.from_config(cfg))
        step = pipe.plan(planner, measured)           # the action to send now
        ...send step's action; while it executes:
        ready = pipe.prepare(planner, planner.predicted_state(step), deadline)
        ...measure; then for the next step:
        step = pipe.plan(planner, measured, ready)    # prepared, or corrected

    With ``enabled`` false (or no prepared step) :meth:`plan` is ``planner.plan(measured)``.
    ``deadline()`` turns true at the switch (the end of the executing action): with the
    ``anytime`` policy the prepared solve stops there and its best particle so far is used;
    with ``hold`` it runs to its end (the hand holding its last target meanwhile); a sub-task's
    first (warm-up) solve follows ``first_deadline``. Either way a prepared solve not done at
    the switch counts as a deadline miss.
    """

    def __init__(self, settings: PipelineSettings) -> None:
        self.settings = settings
        self.stats = PipelineStats()

    @property
    def enabled(self) -> bool:
        return self.settings.enabled

    def prepare(
        self, planner: SubtaskPlanner, predicted: Tensor, deadline: Callable[[], bool] | None = None
    ) -> Prepared:
        """Solve the planner's next step from ``predicted`` (B, 15) (begin the planner first for
        a new sub-task). ``deadline`` None: no deadline (the offline world waits)."""
        policy = self.settings.first_deadline if planner.step_index == 0 else self.settings.deadline
        anytime = policy == "anytime"
        step = planner.prepare(predicted, stop=deadline if anytime else None)
        missed = step.stopped_early or (deadline is not None and not anytime and deadline())
        if missed:
            self.stats.deadline_misses += 1
        return Prepared(planner, step, predicted.detach().clone(), bool(missed))

    def prepare_next(
        self,
        planner: SubtaskPlanner,
        step: PlanStep,
        index: int,
        count: int,
        make: Callable[[int], SubtaskPlanner],
        deadline: Callable[[], bool] | None = None,
    ) -> Prepared | None:
        """The step after ``step`` (of sub-task ``index`` of ``count``), solved from the state its
        plan predicts: the sub-task's next step, or after its last (and after the pregrasp's one)
        the first step of sub-task ``index + 1``, whose planner ``make(index + 1)`` is begun from
        the prediction; None after the task's last step."""
        predicted = planner.predicted_state(step)
        if not (planner.pregrasp or planner.done):
            following, at = planner, index
        elif index + 1 < count:
            following, at = make(index + 1), index + 1
            following.begin(predicted)
        else:
            return None
        return replace(self.prepare(following, predicted, deadline), subtask_index=at)

    def within_tolerance(self, predicted: Tensor, measured: Tensor) -> bool:
        """Every trial's measured state (B, 15) within the tolerances of the prediction."""
        err = (measured.to(predicted) - predicted).abs()
        return bool(
            (err[:, :12].amax() <= self.settings.joint_tolerance)
            and (err[:, 12:15].amax() <= self.settings.object_tolerance)
        )

    def plan(self, planner: SubtaskPlanner, measured: Tensor, ready: Prepared | None = None) -> PlanStep:
        """The step to execute from the measured states (B, 15)."""
        if ready is None or not self.enabled:
            self.stats.solved += 1
            return planner.plan(measured)
        if ready.planner is not planner:
            raise RuntimeError("the prepared step belongs to another sub-task's planner")
        if self.within_tolerance(ready.predicted, measured):
            self.stats.prepared += 1
            return planner.take(ready.step, measured, None)
        self.stats.corrected += 1
        return planner.take(ready.step, measured, self.settings.correction_iterations)

    @staticmethod
    def prediction_error(ready: Prepared, measured: Tensor) -> tuple[float, float]:
        """Largest |measured - predicted| over the joints and over the object angles (rad)."""
        err = (measured.to(ready.predicted) - ready.predicted).abs()
        return float(err[:, :12].amax()), float(err[:, 12:15].amax())
