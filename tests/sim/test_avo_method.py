"""The value-guided methods: J_V enters the planner's cost, single VF is a configuration.

The ensembles here are made in the test (random weights, a plausible normalisation); they
stand for trained checkpoints only to show that the planner follows J_V. Start states come
from the simulator's reset.
"""

from __future__ import annotations

import pytest
import torch

from avo_core.config import load_config
from avo_core.methods import STATE_COLUMNS, avo_method, select_members, single_vf_method
from avo_core.planner import SubtaskPlanner
from avo_core.task import planner_state, task_from_config
from avo_core.value import CheckpointError, ValueEnsemble, save_checkpoint, trajectory_value_cost
from sim_bridge.collect_cli import make_env

ITERS = 2
HORIZON = 4


def _ensemble(mode: str, zeta_dim: int, hidden: int, seed: int) -> ValueEnsemble:
    gen = torch.Generator().manual_seed(seed)
    ens = ValueEnsemble(16, hidden, 15, zeta_dim, mode, generator=gen)
    d = ens.input_dim
    mean = torch.zeros(d)
    std = torch.full((d,), 0.2)  # joints and angles vary by ~0.2 rad in the data
    std[15] = 4.0  # knot index
    ens.set_normalisation(mean, std, 1.0, 0.8)
    return ens


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("avo")
    paths = {}
    for mode, zeta_dim, hidden, seed in (("turn", 1, 32, 1), ("regrasp", 0, 24, 2)):
        paths[mode] = save_checkpoint(_ensemble(mode, zeta_dim, hidden, seed), tmp / f"{mode}.pt")
    budget = {"pregrasp": {"first": 1, "online": 0}, "regrasp": {"first": ITERS, "online": 1}}
    budget["turn"] = {"first": ITERS, "online": 1}
    sequence = load_config()["task"]["sequence"]
    for sub in sequence:
        sub["horizon"] = min(sub["horizon"], HORIZON)  # a short plan keeps the test fast
    overrides = {
        "task": {"sequence": sequence},
        "solver": {"num_particles": 2, "budgets": {"low": budget}},
        "value": {
            "modes": {
                "turn": {"checkpoint": str(paths["turn"]), "alpha": 300.0},
                "regrasp": {"checkpoint": str(paths["regrasp"])},
            }
        },
    }
    cfg = load_config(overrides=overrides)
    task = task_from_config(cfg)
    with make_env(cfg, 2) as env:
        obs = env.reset([3, 4])
    state = planner_state(torch.as_tensor(obs.q), torch.as_tensor(obs.object_euler))
    return cfg, task, state, paths


def _overrides(cfg):
    return {k: cfg[k] for k in ("task", "solver")}


def _plan(cfg, task, state, method):
    planner = SubtaskPlanner(
        cfg, task, "turn", budget="low", seeds=[7, 8], extra_costs=method.extra_costs.get("turn", ())
    )
    planner.begin(state)
    return planner.plan(state)


def test_value_cost_steers_the_plan_deterministically(setup):
    from avo_core.eval.experiment import build_method

    cfg, task, state, _ = setup
    avo = avo_method(cfg, task)
    assert set(avo.extra_costs) == {"turn", "regrasp"}
    to_step = _plan(cfg, task, state, build_method("to", cfg, task))
    avo_step = _plan(cfg, task, state, avo)
    again = _plan(cfg, task, state, avo_method(cfg, task))
    assert torch.equal(avo_step.best, again.best)  # deterministic
    assert (avo_step.best - to_step.best).abs().max() > 1e-3  # J_V changed the plan
    # Control: with alpha = beta = 0 the same method plans exactly as T.O.
    off = {m: {"alpha": 0.0, "beta": 0.0} for m in ("turn", "regrasp")}
    cfg_off = load_config(overrides={**_overrides(cfg), "value": {"modes": off}})
    cfg_off["value"]["modes"]["turn"]["checkpoint"] = cfg["value"]["modes"]["turn"]["checkpoint"]
    cfg_off["value"]["modes"]["regrasp"]["checkpoint"] = cfg["value"]["modes"]["regrasp"]["checkpoint"]
    assert torch.equal(_plan(cfg_off, task, state, avo_method(cfg_off, task)).best, to_step.best)
    # ... towards a lower J_V (alpha mu + beta sigma^2, the weights it plans with) than the T.O. plan's.
    factory = avo.extra_costs["turn"][0]
    from avo_core.task import make_problem

    problem = make_problem(task, "turn", state, cfg)
    cost = factory(problem, 0)
    zeta = state[:, 14:15]
    j_avo, _, _ = trajectory_value_cost(
        cost.evaluator,
        avo_step.best[:, None, :, :15],
        torch.arange(float(HORIZON)),
        zeta[:, None, None],
        cost.alpha,
        cost.beta,
        False,
    )
    j_to, _, _ = trajectory_value_cost(
        cost.evaluator,
        to_step.best[:, None, :, :15],
        torch.arange(float(HORIZON)),
        zeta[:, None, None],
        cost.alpha,
        cost.beta,
        False,
    )
    assert (j_avo < j_to).all(), (j_avo, j_to)


def test_factory_context_is_the_planner_step_and_start_yaw(setup):
    from avo_core.task import make_problem

    cfg, task, state, _ = setup
    factory = avo_method(cfg, task).extra_costs["turn"][0]
    zeta = state[:, 14] + 0.3  # a sub-task that started elsewhere: zeta is not the current yaw
    problem = make_problem(task, "turn", state, cfg, horizon=3, zeta=zeta)
    cost = factory(problem, 3)
    assert cost.knot_start == 3 and cost.columns.tolist() == list(STATE_COLUMNS)
    assert torch.allclose(cost.zeta[:, 0], zeta)
    assert cost.alpha == 300.0 and cost.beta == cfg["value"]["modes"]["turn"]["beta"]
    x = torch.zeros(2, 3, 3, problem.knot_dim, dtype=torch.float64)
    x[..., :15] = state[:, None, None, :]
    value, grad = cost(x)
    assert value.shape == (2, 3) and grad.shape == x.shape and grad[..., 15:].abs().max() == 0


def test_single_vf_is_member_zero_without_variance(setup):
    cfg, task, state, _ = setup
    method = single_vf_method(cfg, task)
    avo = avo_method(cfg, task)
    from avo_core.task import make_problem

    problem = make_problem(task, "turn", state, cfg)
    single = method.extra_costs["turn"][0](problem, 0)
    full = avo.extra_costs["turn"][0](problem, 0)
    assert single.evaluator.num_members == 1 and single.beta == 0.0
    s = state[:, None, :].expand(2, 5, 15)
    z = state[:, None, 14:15].expand(2, 5, 1)
    assert torch.allclose(
        single.evaluator(s, torch.arange(5.0), z)[0], full.evaluator(s, torch.arange(5.0), z)[0]
    )
    assert single.evaluator.evaluate(s, 0, z).variance.abs().max() == 0
    with pytest.raises(ValueError, match="cannot select"):
        select_members(full.evaluator, [16])


def test_missing_or_mismatched_checkpoint_fails_when_the_method_is_built(setup):
    cfg, task, _, paths = setup
    missing = load_config(
        overrides={
            "value": {
                "modes": {
                    "turn": {"checkpoint": str(paths["turn"]) + ".gone"},
                    "regrasp": {"checkpoint": str(paths["regrasp"])},
                }
            }
        }
    )
    with pytest.raises(CheckpointError, match=r"turn\.pt\.gone: value checkpoint not found"):
        avo_method(missing, task)
    swapped = load_config(
        overrides={
            "value": {
                "modes": {"turn": {"checkpoint": str(paths["regrasp"])}, "regrasp": {"checkpoint": None}}
            }
        }
    )
    with pytest.raises(ValueError, match="value.modes.regrasp.checkpoint is null"):
        avo_method(swapped, task)
    swapped["value"]["modes"]["regrasp"]["checkpoint"] = str(paths["regrasp"])
    with pytest.raises(CheckpointError, match="zeta size 0, the configuration expects 1"):
        single_vf_method(swapped, task)
