"""Pipelined planning (avo_core.planner.Pipeline): the prepared step, the correction solve, the
deadline policies, and the task runner with pipelining on and off.

Small problems (horizon 3, two particles, one or two iterations) keep each test to about a second;
the world is a stand-in that lands every joint target exactly and turns the screwdriver a little
per action (the runner needs only its observations), so no simulator is needed.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest
import torch

from avo_core.config import load_config
from avo_core.eval.runner import run_batch
from avo_core.grasp import press_offsets
from avo_core.planner import Pipeline, PipelineSettings, SubtaskPlanner
from avo_core.solver.csvto import CSVTO, make_generators, shift_particles
from avo_core.task import full_joints, make_problem, planner_state, task_from_config
from avo_core.task.problem import perturbed_start_states

HORIZON = 3


def _base() -> dict[str, Any]:
    sequence = load_config()["task"]["sequence"]
    for sub in sequence:
        sub["horizon"] = min(sub["horizon"], HORIZON)
    budget = {
        "pregrasp": {"first": 2, "online": 0},
        "regrasp": {"first": 2, "online": 1},
        "turn": {"first": 4, "online": 2},
    }
    return load_config(
        overrides={
            "task": {"sequence": sequence},
            "solver": {"num_particles": 2, "budgets": {"low": budget}},
            "runner": {"planner": {"pipeline": True, "correction_iterations": 1}},
        }
    )


CFG = _base()


def _cfg(**planner: Any) -> dict[str, Any]:
    """CFG with runner.planner keys replaced."""
    cfg = copy.deepcopy(CFG)
    cfg["runner"]["planner"].update(planner)
    return cfg


TASK = task_from_config(CFG)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _planner(cfg: dict[str, Any] = CFG) -> tuple[SubtaskPlanner, torch.Tensor]:
    state = perturbed_start_states(cfg, 1, seed=3)
    planner = SubtaskPlanner(cfg, TASK, "turn", budget="low", seeds=[5])
    planner.begin(state)
    return planner, state


class _CountingSolver:
    """Wraps a CSVTO and records every solve's iteration budget and warm start."""

    def __init__(self, solver: CSVTO) -> None:
        self.solver = solver
        self.calls: list[tuple[int, torch.Tensor | None]] = []

    def solve(self, problem: Any, iterations: int, **kw: Any) -> Any:
        self.calls.append((iterations, kw.get("x0")))
        return self.solver.solve(problem, iterations, **kw)


def test_a_measured_state_equal_to_the_prediction_sends_the_prepared_action_unsolved() -> None:
    planner, state = _planner()
    pipe = Pipeline(PipelineSettings.from_config(CFG))
    first = pipe.plan(planner, state)
    assert first.source == "solved" and pipe.stats.solved == 1
    predicted = planner.predicted_state(first)
    assert torch.equal(predicted, first.best[:, 0, :15])  # the plan's first knot: the end of action 0
    ready = pipe.prepare(planner, predicted)
    assert planner.step_index == 1 and not ready.missed  # prepared, not yet taken
    counting = _CountingSolver(planner.solver)
    planner.solver = counting  # type: ignore[assignment]
    step = pipe.plan(planner, predicted.clone(), ready)
    assert counting.calls == []  # no solve at the switch
    assert step.source == "prepared" and step.prepare_s > 0 and step.step == 1
    assert torch.equal(step.best, ready.step.best)
    assert torch.equal(step.q_target, planner.action(predicted, ready.step.best))
    assert planner.step_index == 2
    assert pipe.stats.as_dict() == {"prepared": 1, "corrected": 0, "solved": 1, "deadline_misses": 0}
    # the next solve warm-starts from the prepared particles with the executed knot dropped
    nxt = pipe.prepare(planner, planner.predicted_state(step))
    assert counting.calls[0][0] == 2 and torch.equal(
        counting.calls[0][1], shift_particles(step.result.particles)
    )
    assert nxt.step.best.shape[1] == HORIZON - 2


def test_a_state_far_from_the_prediction_triggers_the_correction_solve() -> None:
    planner, state = _planner()
    pipe = Pipeline(PipelineSettings.from_config(CFG))
    predicted = planner.predicted_state(pipe.plan(planner, state))
    ready = pipe.prepare(planner, predicted)
    measured = predicted.clone()
    measured[:, 14] += 2 * pipe.settings.object_tolerance  # the screwdriver turned further than planned
    assert not pipe.within_tolerance(ready.predicted, measured)
    counting = _CountingSolver(planner.solver)
    planner.solver = counting  # type: ignore[assignment]
    step = pipe.plan(planner, measured, ready)
    assert step.source == "corrected" and step.iterations == pipe.settings.correction_iterations == 1
    assert len(counting.calls) == 1 and torch.equal(counting.calls[0][1], ready.step.result.particles)
    assert torch.equal(step.q_target, planner.action(measured, step.best))
    assert pipe.stats.corrected == 1 and pipe.stats.prepared == 0
    # a joint beyond its tolerance (the object within) is far too
    joints = predicted.clone()
    joints[:, 3] -= 1.5 * pipe.settings.joint_tolerance
    assert not pipe.within_tolerance(predicted, joints)
    assert pipe.within_tolerance(predicted, predicted + 0.5 * pipe.settings.object_tolerance)


@pytest.mark.parametrize("policy", ["anytime", "hold"])
def test_a_deadline_miss_follows_the_policy(policy: str) -> None:
    cfg = _cfg(deadline=policy)
    planner, state = _planner(cfg)
    pipe = Pipeline(PipelineSettings.from_config(cfg))
    predicted = planner.predicted_state(pipe.plan(planner, state))
    checks = []

    def deadline() -> bool:  # the switch comes during the solve: after its first iteration
        checks.append(1)
        return len(checks) > 1 or policy == "hold"  # (a held solve is asked only at its end)

    ready = pipe.prepare(planner, predicted, deadline)
    assert ready.missed and pipe.stats.deadline_misses == 1
    if policy == "anytime":  # stopped at the switch: its best particle after one of two iterations
        assert ready.step.stopped_early and ready.step.iterations == 1
        assert ready.step.result.history["cost_mean"].shape[0] == 2
    else:  # held: the solve ran its whole budget
        assert not ready.step.stopped_early and ready.step.iterations == 2
    step = pipe.plan(planner, predicted, ready)
    assert step.source == "prepared" and torch.equal(step.best, ready.step.best)
    # a solve done before its deadline is no miss
    on_time = pipe.prepare(planner, planner.predicted_state(step), lambda: False)
    assert not on_time.missed and pipe.stats.deadline_misses == 1
    # a sub-task's first (warm-up) solve follows first_solve_deadline: held by default
    assert cfg["runner"]["planner"]["first_solve_deadline"] == "hold"
    following = SubtaskPlanner(cfg, TASK, "turn", budget="low", seeds=[6])
    following.begin(predicted)
    first = pipe.prepare(following, predicted, lambda: True)
    assert first.missed and not first.step.stopped_early and first.step.iterations == 4


def test_bad_pipeline_settings_are_named() -> None:
    for key, value, said in (
        ("deadline", "later", "runner.planner.deadline must be one of anytime, hold"),
        ("first_solve_deadline", "soon", "runner.planner.first_solve_deadline must be one of"),
        ("tolerance_joint_rad", -1.0, "runner.planner.tolerance_joint_rad must be >= 0"),
        ("correction_iterations", 2.5, "runner.planner.correction_iterations must be an integer"),
    ):
        with pytest.raises(ValueError, match=said):
            PipelineSettings.from_config(_cfg(**{key: value}))


# ------------------------------------------------------------------------- the runner


@dataclass
class _Obs:
    q: np.ndarray
    object_euler: np.ndarray
    fingertip_distance: np.ndarray
    max_tilt: np.ndarray


class _World:
    """Joint targets land exactly; the screwdriver's yaw turns 0.01 rad per action."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.euler = np.zeros((n, 3))
        self.q = np.zeros((n, 16))

    @property
    def num_worlds(self) -> int:
        return self.n

    def _obs(self) -> _Obs:
        return _Obs(self.q.copy(), self.euler.copy(), np.zeros((self.n, 4)), np.zeros(self.n))

    def reset(self, seeds: Any) -> _Obs:
        s = perturbed_start_states(CFG, self.n, seed=int(seeds[0]))
        self.q = full_joints(s[:, :12], CFG["scene"]["hand"]["ring_hold"]).numpy()
        self.euler = s[:, 12:15].numpy().copy()
        return self._obs()

    def step(self, q_targets: np.ndarray) -> _Obs:
        self.q = np.asarray(q_targets, dtype=float).copy()
        self.euler[:, 2] -= 0.01
        return self._obs()


def _reference(cfg: dict[str, Any], seeds: list[int]) -> list[np.ndarray]:
    """The joint targets of the task planned the way the runner did before pipelining: for each
    sub-task a problem from every measured state, horizon shrinking, warm start shifted and
    resampled (the pregrasp: its final configuration pressed on)."""
    world = _World(len(seeds))
    obs = world.reset(seeds)
    state = planner_state(torch.as_tensor(obs.q), torch.as_tensor(obs.object_euler))
    ring = torch.as_tensor(cfg["scene"]["hand"]["ring_hold"], dtype=torch.float64)
    solver = CSVTO(cfg["solver"])
    out = []
    for k, sub in enumerate(TASK.sequence):
        gens = make_generators([s * 1000 + k for s in seeds])
        zeta = state[:, 14].clone()
        budget = cfg["solver"]["budgets"]["low"][sub.name]
        helper = SubtaskPlanner(cfg, TASK, sub.name, budget="low", seeds=seeds)  # for clamp only
        particles = None
        for t in range(sub.horizon):
            problem = make_problem(TASK, sub.name, state, cfg, horizon=sub.horizon - t, zeta=zeta)
            res = solver.solve(
                problem,
                budget["first"] if particles is None else budget["online"],
                x0=None if particles is None else shift_particles(particles),
                generators=gens,
                resample=particles is not None,
            )
            particles = res.particles
            if not any(sub.mode.bits):
                q = full_joints(res.best[:, -1, :12], ring)
                press = cfg["runner"]["pregrasp"]
                q = helper.clamp(
                    q + press_offsets(cfg, q, state[:, 12:15], press["fingers"], press["press_force"])
                )
            else:
                q = helper.clamp(full_joints(state[:, :12] + res.best[:, 0, 15:27], ring))
            obs = world.step(q.numpy())
            state = planner_state(torch.as_tensor(obs.q), torch.as_tensor(obs.object_euler))
            out.append(q.numpy())
            if not any(sub.mode.bits):
                break
    return out


def test_the_runner_with_pipelining_off_plans_bit_for_bit_as_before() -> None:
    cfg = _cfg(pipeline=False)
    seeds = [2, 9]
    outcome = run_batch(_World(2), cfg, TASK, seeds, budget="low")
    targets = [r.targets[:, t] for r in outcome.records for t in range(r.targets.shape[1])]
    reference = _reference(cfg, seeds)
    assert len(targets) == len(reference) == 1 + 2 * HORIZON
    for got, want in zip(targets, reference, strict=True):
        assert np.array_equal(got, want)
    assert outcome.pipeline == {
        "prepared": 0,
        "corrected": 0,
        "solved": 1 + 2 * HORIZON,
        "deadline_misses": 0,
    }


def test_the_runner_pipelines_through_the_subtask_switches() -> None:
    seeds = [4]
    on = run_batch(_World(1), CFG, TASK, seeds, budget="low")
    stats = on.pipeline
    # only the task's first solve had no prediction; every later action was prepared or corrected
    assert stats["solved"] == 1 and stats["prepared"] + stats["corrected"] == 2 * HORIZON
    assert stats["deadline_misses"] == 0  # offline: no clock, no deadline
    # a wide tolerance takes every prepared action; the regrasp's first comes from the pregrasp's
    # predicted end and the turn's first from the regrasp's
    wide = _cfg(tolerance_joint_rad=10.0, tolerance_object_rad=10.0)
    steps: list[tuple[str, int, str]] = []
    run_batch(
        _World(1), wide, TASK, seeds, budget="low", on_step=lambda s, k, p: steps.append((s, k, p.source))
    )
    assert steps[0] == ("pregrasp", 0, "solved")
    assert all(src == "prepared" for _, _, src in steps[1:]) and len(steps) == 1 + 2 * HORIZON
    assert [s for s, k, _ in steps if k == 0] == ["pregrasp", "regrasp", "turn"]
    off = replace(PipelineSettings.from_config(CFG), enabled=False)
    assert not Pipeline(off).enabled


def test_the_planning_step_rules_live_in_the_planner() -> None:
    """The seed rule, the pregrasp press and zeta: what the runner and the planner node execute."""
    from avo_core.methods import Method
    from avo_core.planner import subtask_planner, subtask_seeds

    assert subtask_seeds([0, 7], 2) == [2, 7002]
    state = perturbed_start_states(CFG, 1, seed=4)
    pregrasp = subtask_planner(CFG, TASK, Method("to"), 0, [7], "low")
    assert pregrasp.pregrasp and pregrasp.seeds == [7000]
    pregrasp.begin(state)
    step = pregrasp.plan(state)
    q = pregrasp.final_configuration(step.best)
    press = CFG["runner"]["pregrasp"]
    want = pregrasp.clamp(q + press_offsets(CFG, q, state[:, 12:15], press["fingers"], press["press_force"]))
    assert torch.equal(pregrasp.command(step, state), want) and not torch.equal(want, step.q_target)
    turn = subtask_planner(CFG, TASK, Method("to"), 2, [7], "low")
    assert not turn.pregrasp and turn.seeds == [7002]
    turn.begin(state)
    assert torch.equal(turn.zeta, state[:, 14])  # the goal's reference: the start yaw
    step = turn.plan(state)
    assert torch.equal(turn.command(step, state), step.q_target) and step.extra_costs == ()
