"""The trajectory diffusion baselines: sampling, checkpoints (and their refusal), training, the
contact cost's gradient, and the three methods planning one step.

Models here are tiny and made in the test (a fixed normalisation, random or few-epoch weights);
they stand for trained checkpoints only to show the plumbing. Start states: the task's
perturbed start distribution (no simulator).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from avo_core.config import load_config
from avo_core.data.dataset import FORMAT, VERSION, read_manifest, shard_name, write_manifest, write_shard
from avo_core.data.plans import encode_plans, plan_meta
from avo_core.diffusion.data import DiffusionTrajectories, load_trajectories
from avo_core.diffusion.model import (
    DenoiserShape,
    DiffusionCheckpointError,
    TrajectoryDiffusion,
    TrajectorySpec,
    load_checkpoint,
    save_checkpoint,
)
from avo_core.diffusion.planning import ContactCost, DiffusionInitializer
from avo_core.diffusion.train import train_diffusion
from avo_core.robots.allegro import PLANNED_JOINTS
from avo_core.task import make_problem, task_from_config
from avo_core.task.problem import perturbed_start_states

HORIZON = 4
SCHEDULE = {"num_train_timesteps": 32, "beta_schedule": "squaredcos_cap_v2"}
DATA = Path(__file__).resolve().parents[2] / "data" / "screwdriver_10k"


def _model(mode: str, horizon: int = HORIZON, zeta_dim: int = 0, seed: int = 0) -> TrajectoryDiffusion:
    torch.manual_seed(seed)
    m = TrajectoryDiffusion(
        TrajectorySpec(mode, horizon, zeta_dim=zeta_dim), DenoiserShape(16, 1, 8), SCHEDULE
    )
    with torch.no_grad():
        m.x_std.fill_(1e-3)  # knots within milliradians of the start
    return m


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("diffusion")
    paths = {
        m: save_checkpoint(_model(m, zeta_dim=z), tmp / f"{m}.pt", {})
        for m, z in (("regrasp", 0), ("turn", 1))
    }
    sequence = load_config()["task"]["sequence"]
    for sub in sequence:
        sub["horizon"] = min(sub["horizon"], HORIZON)
    budget = {
        "pregrasp": {"first": 1, "online": 0},
        "regrasp": {"first": 2, "online": 1},
        "turn": {"first": 2, "online": 1},
    }
    cfg = load_config(
        overrides={
            "task": {"sequence": sequence},
            "solver": {"num_particles": 3, "budgets": {"low": budget}},
            "diffusion": {
                "schedule": {"num_train_timesteps": 32, "sampling_steps": 4},
                "modes": {m: {"checkpoint": str(p)} for m, p in paths.items()},
            },
        }
    )
    task = task_from_config(cfg)
    state = perturbed_start_states(cfg, 2, seed=5).to(torch.float64)
    return cfg, task, state, paths


def test_samples_have_the_planner_shapes_and_follow_the_condition():
    m = _model("turn", zeta_dim=1)
    start = torch.tensor([[0.1] * 15, [0.3] * 15])
    noise = torch.randn(2, 5, HORIZON * 27, generator=torch.Generator().manual_seed(0))
    states, dq = m.sample(start, torch.tensor([[0.1], [0.3]]), noise, steps=4)
    assert states.shape == (2, 5, HORIZON, 15) and dq.shape == (2, 5, HORIZON, 12)
    again, _ = m.sample(start, torch.tensor([[0.1], [0.3]]), noise, steps=4)
    assert torch.equal(states, again)  # DDIM with eta 0: deterministic given the noise
    # States are generated relative to the start: with a tiny spread they sit at the start (+ x_mean).
    assert (states - start[:, None, None]).abs().max() < 0.05
    # The condition reaches the denoiser: same noise, another start -> other relative knots.
    other, _ = m.sample(start.flip(0), torch.tensor([[0.3], [0.1]]), noise, steps=4)
    assert ((other - start.flip(0)[:, None, None]) - (states - start[:, None, None])).abs().max() > 1e-6
    with pytest.raises(ValueError, match="zeta"):
        m.sample(start, None, noise, steps=4)


def test_clipped_sampling_keeps_every_sample_within_the_range_and_spacing_reaches_the_scheduler():
    from avo_core.diffusion.planning import DiffusionInitializer

    m = _model("turn", zeta_dim=1)
    start = torch.tensor([[0.1] * 15, [0.3] * 15])
    zeta = torch.tensor([[0.1], [0.3]])
    noise = 30.0 * torch.randn(2, 5, HORIZON * 27, generator=torch.Generator().manual_seed(0))
    free, free_dq = m.sample(start, zeta, noise, steps=8)
    states, dq = m.sample(start, zeta, noise, steps=8, clip=0.5)
    starts = start.repeat_interleave(5, 0)
    z = m.encode(starts, states.flatten(0, 1), dq.flatten(0, 1))
    assert z.abs().max() <= 0.5 + 1e-4  # the last step returns its clipped clean sample
    assert m.encode(starts, free.flatten(0, 1), free_dq.flatten(0, 1)).abs().max() > 0.5
    trailing, _ = m.sample(start, zeta, noise, steps=8, clip=0.5, spacing="trailing")
    assert not torch.allclose(trailing, states)
    assert m.sample_scheduler(8, None, "trailing").timesteps[0] == 31  # 32 training steps: from the last
    with pytest.raises(ValueError, match="timestep_spacing must be one of leading, trailing, linspace"):
        DiffusionInitializer(m, 8, 2.0, "backwards")
    with pytest.raises(ValueError, match="clip_sample_range must be > 0 or null"):
        DiffusionInitializer(m, 8, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"expected_horizon": 12}, ["horizon 4", "expects 12"]),
        ({"expected_state_dim": 18}, ["state dimension 15", "expects 18"]),
        ({"expected_mode": "turn"}, ["mode 'regrasp'", "expects 'turn'"]),
        ({"expected_zeta_dim": 1}, ["zeta dimension 0", "expects 1"]),
    ],
)
def test_a_checkpoint_of_another_horizon_size_or_mode_is_refused_naming_both(tmp_path, kwargs, words):
    path = save_checkpoint(_model("regrasp"), tmp_path / "regrasp.pt", {"held_out_loss": 0.5})
    loaded = load_checkpoint(path, expected_mode="regrasp", expected_horizon=HORIZON, expected_state_dim=15)
    assert loaded.record["held_out_loss"] == 0.5
    with pytest.raises(DiffusionCheckpointError) as err:
        load_checkpoint(path, **kwargs)
    for w in words:
        assert w in str(err.value)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DiffusionCheckpointError, match="not a readable"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(DiffusionCheckpointError, match="avo train-diffusion"):
        load_checkpoint(tmp_path / "missing.pt")


def test_methods_refuse_a_configured_checkpoint_of_another_horizon(setup):
    from avo_core.eval.experiment import build_method

    cfg, task, _, paths = setup
    cfg = load_config(
        overrides={
            "task": {"sequence": cfg["task"]["sequence"]},
            "diffusion": {
                "modes": {
                    "regrasp": {"checkpoint": str(paths["regrasp"])},
                    "turn": {"checkpoint": str(paths["turn"])},
                }
            },
        }
    )
    cfg["task"]["sequence"][1]["horizon"] = 6
    with pytest.raises(DiffusionCheckpointError, match="horizon 4.*expects 6"):
        build_method("diffusion_to", cfg, task_from_config(cfg))


def test_training_lowers_the_held_out_loss_and_the_checkpoint_round_trips(tmp_path):
    cfg = load_config(overrides={"diffusion": {"model": {"hidden": 32, "layers": 2, "time_embedding": 8}}})
    cfg["diffusion"]["schedule"]["num_train_timesteps"] = 32
    rng = np.random.default_rng(0)
    n = 60
    start = rng.normal(0, 0.1, (n, 15))
    ramp = np.linspace(0.1, 0.4, HORIZON)[None, :, None]
    states = start[:, None] + ramp * np.sign(start[:, None, :1])  # direction follows the condition
    data = DiffusionTrajectories(
        "regrasp", start, states, np.diff(np.concatenate([start[:, None, :12], states[..., :12]], 1), axis=1),
        np.zeros(n), np.arange(n), np.arange(100, 100 + n), np.zeros(n), np.ones(n, bool), False,
    )  # fmt: skip
    result = train_diffusion(cfg, data, "regrasp", epochs=15, seed=0)
    assert result.val_loss[result.best_epoch] < result.val_loss[0]
    assert result.train_trials + result.val_trials == n
    path = save_checkpoint(result.model, tmp_path / "r.pt", {"held_out_loss": result.best_val_loss})
    loaded = load_checkpoint(path, expected_horizon=HORIZON)
    noise = torch.randn(1, 2, HORIZON * 27, generator=torch.Generator().manual_seed(1))
    c = torch.as_tensor(start[:1], dtype=torch.float32)
    assert torch.allclose(result.model.sample(c, None, noise, 4)[0], loaded.sample(c, None, noise, 4)[0])


def _committed_shards(path, indices):
    """A dataset of some shards of the committed collection (git holds its first 221 in full)."""
    manifest = read_manifest(DATA)
    manifest["shards"] = [e for e in manifest["shards"] if e["index"] in indices]
    for e in manifest["shards"]:
        (path / e["file"]).symlink_to(DATA / e["file"])
    write_manifest(path, manifest)
    return path


def test_training_trajectories_are_the_successful_held_in_trials(tmp_path):
    cfg = load_config()
    data = load_trajectories(cfg, _committed_shards(tmp_path, {3}), "regrasp")  # seeds 48..63
    assert data.states.shape[1:] == (12, 15) and data.dq.shape[1:] == (12, 12)
    kept_seeds = data.seeds[data.kept]
    assert {48, 49} <= set(data.seeds.tolist()) and kept_seeds.min() >= 50  # value.train.holdout_seeds
    assert (data.rho[data.kept] <= cfg["diffusion"]["rho_successful"]).all()
    # the executed trajectory of every kept trial, then one more per planner step (the plans)
    assert data.augmented and set(data.trial.tolist()) == set(np.flatnonzero(data.kept).tolist())
    executed = int(data.kept.sum())
    assert len(data) > executed and (data.trial[:executed] == np.flatnonzero(data.kept)).all()
    # The first joint step moves the start joints to the first command's planned joints.
    assert np.abs(data.dq[:executed]).max() <= cfg["task"]["constraints"]["dq_bound"] + 1e-6


def _plans_dataset(path, states, targets, plans, compact, resolution=2.0**-12):
    """A one-shard dataset of the turn with its plans, compact (avo_core/data/plans.py) or in the
    float32 arrays shards had before it (<s>/planned, <s>/plan_knots)."""
    b, a1, _ = states.shape
    h = a1 - 1
    arrays = {
        "seeds": np.arange(100, 100 + b),
        "rho": np.array([0.2, 0.5, 3.0, 0.1])[:b],  # trial 2 failed: not a training trial
        "dropped": np.zeros(b, bool),
        "pregrasp_ok": np.ones(b, bool),
        "turn/states": states,
        "turn/targets": targets,
        "turn/zeta": np.linspace(0.1, 0.4, b),
    }
    meta = {"format": FORMAT, "version": VERSION, "index": 0, "seeds": arrays["seeds"].tolist()}
    meta["subtasks"] = [{"name": "turn", "horizon": h, "actions": h, "knot_dim": plans[0].shape[-1]}]
    if compact:
        arrays["turn/plan"] = encode_plans(states, plans, resolution)
        meta["plans"] = plan_meta(resolution)
    else:
        planned = np.stack(
            [np.concatenate([states[:, : k + 1], p[..., :15]], 1) for k, p in enumerate(plans)], 1
        )
        knots = np.full((b, h, h, plans[0].shape[-1]), np.nan, np.float32)
        for k, p in enumerate(plans):
            knots[:, k, : h - k] = p
        arrays.update({"turn/planned": planned, "turn/plan_knots": knots})
    path.mkdir()
    write_shard(path / shard_name(0), arrays, meta)
    write_manifest(path, {"format": FORMAT, "version": VERSION, "subtasks": ["turn"],
                          "shards": [{"index": 0, "file": shard_name(0)}]})  # fmt: skip
    return path


def test_the_compact_plans_give_the_float32_plans_training_samples(tmp_path):
    """The augmentation: at every step k the executed states 1..k and joint steps 0..k-1, then step
    k's plan; from the compact encoding within half its resolution of the float32 arrays'."""
    rng = np.random.default_rng(7)
    b, h, r = 4, 5, 2.0**-12
    states = rng.normal(size=(b, h + 1, 15))
    targets = rng.normal(size=(b, h, 16))
    plans = [  # knot states wandering from the step's state, joint steps, forces (39 columns: the turn)
        np.concatenate([states[:, k, None] + np.cumsum(rng.normal(0, 0.05, (b, h - k, 15)), 1),
                        rng.normal(0, 0.05, (b, h - k, 12)), rng.normal(size=(b, h - k, 12))], -1)
        for k in range(h)
    ]  # fmt: skip
    cfg = load_config()
    old = load_trajectories(cfg, _plans_dataset(tmp_path / "f32", states, targets, plans, False), "turn")
    new = load_trajectories(
        cfg, _plans_dataset(tmp_path / "compact", states, targets, plans, True, r), "turn"
    )
    kept = np.array([0, 1, 3])
    assert old.augmented and new.augmented and len(old) == len(new) == 3 * (1 + h)
    for name in ("start", "zeta", "trial"):
        np.testing.assert_array_equal(getattr(new, name), getattr(old, name), err_msg=name)
    np.testing.assert_array_equal(old.trial, np.tile(kept, 1 + h))
    dq = targets[:, :, list(PLANNED_JOINTS)] - states[:, :-1, :12]
    for k in range(h):
        rows = slice(3 * (1 + k), 3 * (2 + k))
        np.testing.assert_array_equal(old.start[rows], states[kept, 0])
        np.testing.assert_array_equal(old.states[rows, :k], states[kept, 1 : k + 1])
        np.testing.assert_array_equal(old.states[rows, k:], plans[k][kept, :, :15])
        np.testing.assert_array_equal(old.dq[rows, :k], dq[kept, :k])
        np.testing.assert_allclose(old.dq[rows, k:], plans[k][kept, :, 15:27], rtol=1e-6)  # float32 knots
        np.testing.assert_array_equal(new.states[rows, :k], states[kept, 1 : k + 1])  # executed: exact
        np.testing.assert_array_equal(new.dq[rows, :k], dq[kept, :k])
    assert np.abs(new.states - old.states).max() <= r / 2 * (1 + 1e-9)
    assert np.abs(new.dq - old.dq).max() <= r / 2 + 1e-6  # + the float32 knots' rounding
    # A step whose plan was not representable gives no sample; the others stay.
    plans[2][1, 0, 0] = np.nan
    gap = load_trajectories(cfg, _plans_dataset(tmp_path / "gap", states, targets, plans, True, r), "turn")
    assert len(gap) == len(new) - 1 and np.isfinite(gap.states).all() and np.isfinite(gap.dq).all()


def test_contact_cost_gradient_matches_finite_differences(setup):
    cfg, task, state, _ = setup
    problem = make_problem(task, "regrasp", state, cfg)
    init = DiffusionInitializer(_model("regrasp"), 4)
    gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
    x = init(problem, 3, gens)
    assert x.shape == (2, 3, HORIZON, problem.knot_dim)
    assert init.last_tips is not None and init.last_tips.shape == (2, 3, 2, 3)  # middle, thumb regrasp
    cost = ContactCost(problem, init, 1000.0)
    x = x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=x.dtype)
    c, g = cost(x)
    assert c.shape == (2, 3) and (c > 0).all()
    eps = 1e-6
    lay = problem.layout
    for col in [0, 5, 11, 12, 13, 14]:  # joints and the three object angles of the last knot
        d = torch.zeros_like(x)
        d[:, :, -1, col] = eps
        fd = (cost(x + d)[0] - cost(x - d)[0]) / (2 * eps)
        assert torch.allclose(fd, g[:, :, -1, col], rtol=1e-4, atol=1e-6), col
    assert g[:, :, :-1].abs().max() == 0 and g[..., lay.dq].abs().max() == 0


@pytest.mark.parametrize("name", ["diffusion_to", "diffusion_to_contact", "hybrid"])
def test_diffusion_methods_build_and_plan_one_step(setup, name):
    from avo_core.eval.experiment import build_method
    from avo_core.planner import SubtaskPlanner

    cfg, task, state, _ = setup  # hybrid's J_V: the shipped value ensembles (horizon-independent)
    method = build_method(name, cfg, task)
    assert set(method.initializers) == {"regrasp", "turn"}
    assert ("regrasp" in method.extra_costs) == (name != "diffusion_to")
    planner = SubtaskPlanner(
        cfg, task, "regrasp", budget="low", seeds=[7, 8],
        extra_costs=method.extra_costs.get("regrasp", ()), initializer=method.initializers["regrasp"],
    )  # fmt: skip
    planner.begin(state)
    step = planner.plan(state)
    assert step.best.shape == (2, HORIZON, planner.layout.dim) and torch.isfinite(step.best).all()
    assert step.q_target.shape == (2, 16)
    step2 = planner.plan(state)  # the warm-started step reuses the samples' contact targets
    assert step2.best.shape[1] == HORIZON - 1
