"""The dataset format (avo_core.data.dataset) and the shard contents made from a finished batch."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from avo_core.config import load_config
from avo_core.data.collect import _RecordingEnv, collection_config, shard_arrays, shard_seeds
from avo_core.data.dataset import (
    FORMAT,
    VERSION,
    DatasetError,
    SubtaskTrajectories,
    load_subtask,
    planned_trajectories,
    read_shard,
    rho_labels,
    shard_name,
    write_manifest,
    write_shard,
)
from avo_core.eval.experiment import config_hash
from avo_core.eval.runner import BatchOutcome, SubtaskRecord
from avo_core.task import task_from_config


def _meta(seeds, config_hash="abc"):
    return {
        "format": FORMAT,
        "version": VERSION,
        "index": 0,
        "seeds": list(seeds),
        "config_hash": config_hash,
    }


def test_shard_round_trip_and_checks(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {
        "seeds": np.array([4, 5, 6]),
        "rho": rng.random(3),
        "turn/states": rng.normal(size=(3, 13, 15)),
        "turn/plan_knots": np.full((3, 12, 12, 39), np.nan, dtype=np.float32),
        "dropped": np.array([True, False, True]),
    }
    path = write_shard(tmp_path / shard_name(0), arrays, _meta([4, 5, 6]))
    assert path.name == "shard_00000.npz"
    assert [p.name for p in tmp_path.iterdir()] == ["shard_00000.npz"]  # no temporary left behind
    sh = read_shard(path, expect_seeds=[4, 5, 6], expect_config_hash="abc")
    assert set(sh.arrays) == set(arrays)
    for k, v in arrays.items():
        assert sh.arrays[k].dtype == v.dtype
        np.testing.assert_array_equal(sh.arrays[k], v)
    assert sh.meta["seeds"] == [4, 5, 6] and sh.seeds == [4, 5, 6]
    only = read_shard(path, keys=["rho"])
    assert set(only.arrays) == {"rho", "seeds"}
    with pytest.raises(DatasetError, match="holds seeds"):
        read_shard(path, expect_seeds=[4, 5, 7])
    with pytest.raises(DatasetError, match="made with config abc, expected xyz"):
        read_shard(path, expect_config_hash="xyz")
    with pytest.raises(DatasetError, match="missing arrays"):
        read_shard(path, keys=["regrasp/states"])
    with pytest.raises(DatasetError, match="no 'regrasp/states'; sub-tasks in this shard: turn"):
        sh.subtask("regrasp", "states")


def test_torn_or_foreign_shard_is_never_taken_for_data(tmp_path):
    arrays = {"seeds": np.arange(2), "x": np.random.default_rng(1).normal(size=(2, 4000))}
    path = write_shard(tmp_path / shard_name(3), arrays, _meta([0, 1]))
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 30):
        torn = tmp_path / f"torn_{cut}.npz"
        torn.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="damaged or not a shard"):
            read_shard(torn)
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF  # inside the compressed array: CRC or inflate fails
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(DatasetError):
        read_shard(bad)
    other = tmp_path / "other.npz"
    np.savez(other, meta=np.array(json.dumps({"format": "something", "version": 1})), seeds=np.arange(2))
    with pytest.raises(DatasetError, match="format 'something'"):
        read_shard(other)
    with pytest.raises(DatasetError, match="not found"):
        read_shard(tmp_path / "absent.npz")


def test_rho_is_the_capped_squared_distance():
    final = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 0.5], [0.0, 0.0, 9.0]])
    goal = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(rho_labels(final, goal, 5.0), [1.0, 0.01 + 0.04 + 0.25, 5.0])
    with pytest.raises(ValueError, match="rho_max must be > 0"):
        rho_labels(final, goal, 0.0)
    with pytest.raises(ValueError, match="must both be"):
        rho_labels(final[:, :2], goal, 5.0)


def test_planned_trajectories_are_executed_prefix_then_planned_suffix():
    rng = np.random.default_rng(2)
    b, h, nv = 2, 3, 20
    states = rng.normal(size=(b, h + 1, 15))
    plans = [rng.normal(size=(b, h - k, nv)) for k in range(h)]
    out = planned_trajectories(states, plans, h)
    assert out.shape == (b, h, h + 1, 15)
    for k in range(h):
        np.testing.assert_array_equal(out[:, k, : k + 1], states[:, : k + 1])
        np.testing.assert_array_equal(out[:, k, k + 1 :], plans[k][:, :, :15])
    with pytest.raises(ValueError, match="step 1 has 3 planned knots"):
        planned_trajectories(states, [plans[0], plans[0]], h)


def _record(name, b, actions, horizon, nv, rng, zeta):
    states = rng.normal(size=(b, actions + 1, 15))
    plans = [rng.normal(size=(b, horizon - k if actions > 1 else horizon, nv)) for k in range(actions)]
    return SubtaskRecord(
        name=name,
        states=states,
        targets=rng.normal(size=(b, actions, 16)),
        plans=plans,
        plan_s=[0.1] * actions,
        iterations=[3] * actions,
        violation=rng.random((b, actions)),
        zeta=zeta,
    )


def test_shard_labels_every_subtask_with_the_whole_tasks_final_state(tmp_path):
    """rho comes from the end of the turn, so the regrasp's states carry the turn's cost."""
    cfg = load_config(None, {"value": {"collect": {"store_plans": True}}})
    task = task_from_config(cfg)
    rng = np.random.default_rng(3)
    b = 3
    recs = [
        _record("pregrasp", b, 1, 4, 27, rng, rng.normal(size=b)),
        _record("regrasp", b, 12, 12, 33, rng, rng.normal(size=b)),
        _record("turn", b, 12, 12, 39, rng, np.array([0.5, 1.0, 2.0])),
    ]
    final = np.array([[0.0, 0.0, 0.5 - 1.2], [0.05, 0.0, 1.0 - 1.57], [0.9, 0.9, 3.5]])
    goal = np.stack([np.zeros(b), np.zeros(b), recs[2].zeta - np.pi / 2], -1)
    outcome = BatchOutcome(
        seeds=[10, 11, 12],
        records=recs,
        final_euler=final,
        goal_euler=goal,
        angle=np.zeros(b),
        yaw_turned=np.zeros(b),
        dropped=np.array([False, False, True]),
        max_tilt=np.zeros(b),
        final_tip_distance=np.zeros((b, 4)),
        plan_s_per_action=0.1,
    )
    rec = _RecordingEnv(env=None)  # type: ignore[arg-type]
    tips = np.zeros((b, 26, 4))
    tips[1, 1, 0] = 0.02  # trial 11: the index tip is 2 cm off after the pregrasp
    rec.tip_distance = list(tips.transpose(1, 0, 2))
    rec.tilt = [np.zeros(b)] * 26
    arrays = shard_arrays(outcome, rec, cfg, task)
    expected_rho = np.minimum(((final - goal) ** 2).sum(-1), 5.0)
    np.testing.assert_allclose(arrays["rho"], expected_rho)
    assert expected_rho[2] == 5.0 and expected_rho[0] < 1.0  # capped / not capped
    np.testing.assert_array_equal(arrays["pregrasp_ok"], [True, False, True])
    assert arrays["regrasp/planned"].shape == (b, 12, 13, 15)
    assert arrays["pregrasp/planned"].shape == (b, 1, 5, 15)
    assert arrays["turn/plan_knots"].shape == (b, 12, 12, 39)
    assert np.isnan(arrays["turn/plan_knots"][:, 5, 7:]).all()
    assert not np.isnan(arrays["turn/plan_knots"][:, 5, :7]).any()
    np.testing.assert_array_equal(arrays["turn/zeta"], [0.5, 1.0, 2.0])
    # The shipped setting keeps the executed trajectories and labels only, with the same hash.
    lean = shard_arrays(outcome, rec, load_config(), task)
    assert not any(k.endswith(("/planned", "/plan_knots")) for k in lean)
    assert set(arrays) - set(lean) == {
        f"{s}/{k}" for s in ("pregrasp", "regrasp", "turn") for k in ("planned", "plan_knots")
    }
    for k, v in lean.items():
        np.testing.assert_array_equal(v, arrays[k])
    assert config_hash(collection_config(load_config())) == config_hash(collection_config(cfg))

    write_shard(tmp_path / shard_name(0), arrays, _meta([10, 11, 12]))
    write_manifest(
        tmp_path, {"format": FORMAT, "version": VERSION, "shards": [{"index": 0, "file": shard_name(0)}]}
    )
    regrasp = load_subtask(tmp_path, "regrasp")
    np.testing.assert_allclose(regrasp.rho, expected_rho)
    np.testing.assert_array_equal(regrasp.states, recs[1].states)
    # A smaller rho_max at training time relabels from the stored final and goal orientations.
    np.testing.assert_allclose(
        load_subtask(tmp_path, "regrasp", rho_max=0.5).rho, np.minimum(expected_rho, 0.5)
    )


def test_samples_follow_the_knot_convention():
    rng = np.random.default_rng(4)
    traj = SubtaskTrajectories(
        "turn",
        rng.normal(size=(2, 4, 15)),
        np.array([0.3, 0.7]),
        np.array([1.0, 2.0]),
        np.array([5, 6]),
        np.zeros(2, bool),
        np.ones(2, bool),
    )
    states, knots, zeta, targets, idx = traj.samples(1)
    assert states.shape == (6, 15) and zeta.shape == (6, 1)
    np.testing.assert_array_equal(states[:3], traj.states[0, 1:])  # the start state is not a sample
    np.testing.assert_array_equal(knots, [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(zeta[:, 0], [0.3] * 3 + [0.7] * 3)
    np.testing.assert_array_equal(targets, [1.0] * 3 + [2.0] * 3)
    np.testing.assert_array_equal(idx, [0, 0, 0, 1, 1, 1])
    assert traj.samples(0)[2].shape == (6, 0)


def test_shard_seeds_and_config_hash_scope():
    assert shard_seeds(5, 10, 2) == [[10, 11], [12, 13], [14]]
    with pytest.raises(ValueError, match="batch size must be >= 1"):
        shard_seeds(5, 0, 0)
    cfg = load_config()
    part = collection_config(cfg)
    assert "ros" not in part and "execution" not in part["value"]["collect"]
    assert set(part["value"]) == {"rho_max", "collect"}
    # how the solver computes its step is not part of it; what the step is, is
    other = copy.deepcopy(cfg)
    linalg = "dense" if cfg["solver"]["linalg"] == "structured" else "structured"
    other["solver"].update(
        linalg=linalg, check_sparsity=True, linalg_threads={"count": 1, "min_particles": 8}
    )
    assert config_hash(collection_config(other)) == config_hash(part)
    other["solver"]["regularisation"] = 1e-5
    assert config_hash(collection_config(other)) != config_hash(part)
