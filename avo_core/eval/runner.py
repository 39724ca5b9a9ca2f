"""The task runner: pregrasp, then the contact sequence, for B trials at once.

Each sub-task is solved by :class:`avo_core.planner.SubtaskPlanner` with a shrinking horizon
and executed action by action in a batched environment, re-planning from the measured state
after every action. The environment is passed in (``sim_bridge.batched.BatchedScrewdriverEnv``
offline), so this module never imports the simulator.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import torch

from avo_core.eval.metrics import angle_difference, degrees
from avo_core.methods import Method
from avo_core.planner import Pipeline, PipelineSettings, PlanStep, Prepared, SubtaskPlanner, subtask_planner
from avo_core.robots.names import FINGER_INDEX
from avo_core.task import TaskSpec, planner_state
from avo_core.task.outcome import DropRule


class BatchedObservationLike(Protocol):
    q: np.ndarray  # (B, 16)
    object_euler: np.ndarray  # (B, 3), yaw unwrapped
    fingertip_distance: np.ndarray  # (B, 4)
    max_tilt: np.ndarray  # (B,)


class BatchedEnvironment(Protocol):
    """What the runner needs of a simulator: B worlds, one planner action per step."""

    @property
    def num_worlds(self) -> int: ...

    def reset(self, seeds: Sequence[int]) -> Any: ...

    def step(self, q_targets: np.ndarray) -> Any: ...


@dataclass
class SubtaskRecord:
    """Executed trajectory of one sub-task for B trials (what data collection stores)."""

    name: str
    states: np.ndarray  # (B, T + 1, 15) measured planner states, start first
    targets: np.ndarray  # (B, T, 16) joint targets sent
    plans: list[np.ndarray]  # per step: best plan (B, T - k, nv) when made
    plan_s: list[float]  # per step, wall-clock seconds of the batch's solve divided by B (per trial)
    iterations: list[int]
    violation: np.ndarray  # (B, T) constraint violation of the executed best particle per step
    zeta: np.ndarray  # (B,) start yaw of the sub-task


@dataclass
class BatchOutcome:
    seeds: list[int]
    records: list[SubtaskRecord]
    final_euler: np.ndarray  # (B, 3)
    goal_euler: np.ndarray  # (B, 3)
    angle: np.ndarray  # (B,) rad
    yaw_turned: np.ndarray  # (B,) rad, positive in the goal's direction
    dropped: np.ndarray  # (B,) bool
    max_tilt: np.ndarray  # (B,)
    final_tip_distance: np.ndarray  # (B, 4)
    plan_s_per_action: float  # mean planning seconds per action per trial (batch wall-clock / B)
    # Deepest contact of a non-tip link with the object or between links over the trial (m), and
    # where: the simulator's record (its observation's max_link_penetration*), None without one.
    max_link_penetration: np.ndarray | None = None  # (B,)
    max_link_penetration_link: list[str] | None = None
    # Actions sent prepared / corrected / solved and deadline misses (avo_core.planner.PipelineStats).
    pipeline: dict[str, int] = field(default_factory=dict)

    def trials(self, method: str, budget: str) -> list[dict[str, Any]]:
        """One JSON-ready dict per trial."""
        out = []
        for b, seed in enumerate(self.seeds):
            out.append(
                {
                    "seed": int(seed),
                    "method": method,
                    "budget": budget,
                    "angle_deg": degrees(self.angle[b]),
                    "yaw_turned_deg": degrees(self.yaw_turned[b]),
                    "dropped": bool(self.dropped[b]),
                    "max_tilt_rad": float(self.max_tilt[b]),
                    "final_fingertip_distance_m": [float(d) for d in self.final_tip_distance[b]],
                    **self._physics(b),
                    "plan_s": [s for r in self.records for s in r.plan_s],
                    "subtasks": [
                        {
                            "name": r.name,
                            "start_yaw": float(r.zeta[b]),
                            "end_euler": [float(v) for v in r.states[b, -1, 12:15]],
                            "max_violation": float(r.violation[b].max()) if r.violation.size else 0.0,
                            "iterations": r.iterations,
                        }
                        for r in self.records
                    ],
                }
            )
        return out

    def _physics(self, b: int) -> dict[str, Any]:
        """Trial b's link-penetration record (mm and link), when the world keeps one."""
        if self.max_link_penetration is None or self.max_link_penetration_link is None:
            return {}
        return {
            "max_link_penetration_mm": 1e3 * float(self.max_link_penetration[b]),
            "max_link_penetration_link": str(self.max_link_penetration_link[b]),
        }


def _state(obs: Any, dtype: torch.dtype) -> torch.Tensor:
    q = torch.as_tensor(np.asarray(obs.q), dtype=dtype)
    e = torch.as_tensor(np.asarray(obs.object_euler), dtype=dtype)
    return planner_state(q, e)


def run_batch(
    env: BatchedEnvironment,
    cfg: Mapping[str, Any],
    task: TaskSpec,
    seeds: Sequence[int],
    method: Method | None = None,
    budget: str = "high",
    device: str = "cpu",
    dtype: torch.dtype = torch.float64,
    on_step: Callable[[str, int, PlanStep], None] | None = None,
    pipeline: bool | None = None,
) -> BatchOutcome:
    """Run the whole task (every sub-task of ``task.sequence`` in order) for len(seeds) trials.

    Planning times are amortised: one batched solve for B trials counts as its wall-clock
    time divided by B for each trial. With B = 1 they are the latency a single hand sees.

    The first sub-task with all fingers regrasping (the pregrasp) executes only its final
    configuration; every other sub-task executes each planned action.

    pipeline: pipelined planning (:class:`avo_core.planner.Pipeline`; None: ``runner.planner.
    pipeline``): each next step is solved from the state the plan predicts, then taken as it is
    or corrected once the world has executed the action; ``plan_s`` is then the time from the
    measurement to the action (the prepared solve's is ``PlanStep.prepare_s``).
    """
    method = method or Method("to")
    seeds = [int(s) for s in seeds]
    if len(seeds) != env.num_worlds:
        raise ValueError(f"got {len(seeds)} seeds for {env.num_worlds} worlds")
    obs = env.reset(seeds)
    state = _state(obs, dtype)
    pipe = Pipeline(PipelineSettings.from_config(cfg))
    if pipeline is not None:
        pipe.settings = replace(pipe.settings, enabled=bool(pipeline))

    def planner_of(k: int) -> SubtaskPlanner:
        return subtask_planner(cfg, task, method, k, seeds, budget, device=device, dtype=dtype)

    records: list[SubtaskRecord] = []
    ready: Prepared | None = None  # the next step, solved from the predicted state
    for k, sub in enumerate(task.sequence):
        if ready is not None:
            planner = ready.planner  # begun from the state predicted at the end of sub-task k - 1
        else:
            planner = planner_of(k)
            planner.begin(state)
        zeta = state[:, 14].numpy().copy()
        pregrasp = planner.pregrasp
        states, targets, plans, plan_s, iters, viol = [state.numpy().copy()], [], [], [], [], []
        while True:
            step = pipe.plan(planner, state, ready)
            ready = None
            q_target = planner.command(step, state)
            if pipe.enabled:  # solved here before the world executes the action (no clock offline)
                ready = pipe.prepare_next(planner, step, k, len(task.sequence), planner_of)
            obs = env.step(q_target.numpy())
            state = _state(obs, dtype)
            states.append(state.numpy().copy())
            targets.append(q_target.numpy().copy())
            plans.append(step.best.numpy().copy())
            plan_s.append(step.plan_s / len(seeds))
            iters.append(step.iterations)
            viol.append(step.result.violation[torch.arange(len(seeds)), step.result.best_index].numpy())
            if on_step:
                on_step(sub.name, 0 if pregrasp else step.step, step)
            if pregrasp or planner.done:
                break
        records.append(
            SubtaskRecord(
                name=sub.name,
                states=np.stack(states, axis=1),
                targets=np.stack(targets, axis=1),
                plans=plans,
                plan_s=plan_s,
                iterations=iters,
                violation=np.stack(viol, axis=1),
                zeta=zeta,
            )
        )
    last = task.sequence[-1]
    final = torch.as_tensor(np.asarray(obs.object_euler), dtype=dtype)
    zeta_last = torch.as_tensor(records[-1].zeta, dtype=dtype)
    goal = torch.stack(
        [
            torch.full_like(zeta_last, last.goal.roll),
            torch.full_like(zeta_last, last.goal.pitch),
            zeta_last + last.goal.yaw_offset,
        ],
        dim=-1,
    )
    angle = angle_difference(final, goal).numpy()
    direction = math.copysign(1.0, last.goal.yaw_offset) if last.goal.yaw_offset else 1.0
    yaw_turned = direction * (final[:, 2] - zeta_last).numpy()
    fingers = [FINGER_INDEX[f] for f in task.fingers]
    tips = np.asarray(obs.fingertip_distance)
    max_tilt = np.asarray(obs.max_tilt, dtype=float)
    drop = DropRule.from_config(cfg).dropped(max_tilt, tips[:, fingers])
    actions = sum(len(r.plan_s) for r in records)
    total_plan = sum(sum(r.plan_s) for r in records)
    return BatchOutcome(
        seeds=seeds,
        records=records,
        final_euler=final.numpy(),
        goal_euler=goal.numpy(),
        angle=angle,
        yaw_turned=yaw_turned,
        dropped=drop,
        max_tilt=max_tilt,
        final_tip_distance=tips,
        plan_s_per_action=total_plan / max(actions, 1),
        pipeline=pipe.stats.as_dict(),
        **_link_record(obs),
    )


def _link_record(obs: Any) -> dict[str, Any]:
    """The observation's per-world link-penetration record, if the world keeps one."""
    try:
        depth, link = obs["max_link_penetration"], obs["max_link_penetration_link"]
    except (KeyError, TypeError):
        return {}
    return {
        "max_link_penetration": np.asarray(depth, dtype=float).reshape(-1),
        "max_link_penetration_link": [str(v) for v in np.asarray(link).reshape(-1)],
    }
