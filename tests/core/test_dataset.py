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
    check_dataset,
    complete_shards,
    file_sha256,
    load_subtask,
    read_shard,
    rho_labels,
    shard_name,
    write_manifest,
    write_shard,
)
from avo_core.data.plans import PLAN_COLUMNS, decode_plans, encode_plans, plan_meta, plan_rows, read_plans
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


def _partial_dataset(tmp_path):
    """Three shards listed with their checksums, as `avo collect` writes them."""
    entries = []
    for i in range(3):
        seeds = [3 * i, 3 * i + 1, 3 * i + 2]
        arrays = {"seeds": np.array(seeds), "rho": np.zeros(3)}
        path = write_shard(tmp_path / shard_name(i), arrays, _meta(seeds))
        entries.append(
            {"index": i, "file": path.name, "sha256": file_sha256(path), "trials": 3}
            | {"first_seed": seeds[0], "last_seed": seeds[-1]}
        )
    manifest = {"format": FORMAT, "version": VERSION, "trials": 12, "seed": 0, "batch": 3}
    write_manifest(tmp_path, manifest | {"config_hash": "abc", "shards": entries})
    return entries


def test_a_partial_copy_is_checked_by_checksum_and_names_the_command_that_completes_it(tmp_path):
    _partial_dataset(tmp_path)
    found = check_dataset(tmp_path)
    assert found.ok and found.verified == [shard_name(i) for i in range(3)] and found.trials_listed == 9
    assert len(complete_shards(tmp_path)) == 3
    # git holds only some shards: the rest are absent, and reading the dataset says how to make them.
    (tmp_path / shard_name(2)).unlink()
    found = check_dataset(tmp_path)
    assert not found.ok and found.absent == [shard_name(2)] and len(found.verified) == 2
    command = "avo collect --trials 12 --seed 0 --batch 3"
    with pytest.raises(DatasetError, match=rf"1 of the 3 shards .* {command}"):
        complete_shards(tmp_path)
    # A shard replaced by another file of the same seeds is caught by its checksum, not read as data.
    write_shard(tmp_path / shard_name(1), {"seeds": np.array([3, 4, 5]), "rho": np.ones(3)}, _meta([3, 4, 5]))
    assert list(check_dataset(tmp_path).damaged) == [shard_name(1)]
    # An entry with no checksum (made before they were recorded) is still CRC- and seed-checked.
    m = json.loads((tmp_path / "manifest.json").read_text())
    for e in m["shards"]:
        e.pop("sha256")
    m["shards"][0]["last_seed"] = 7  # lists seeds the file does not hold
    write_manifest(tmp_path, m)
    found = check_dataset(tmp_path)
    assert found.unrecorded == [shard_name(1)] and list(found.damaged) == [shard_name(0)]
    assert "holds seeds" in found.damaged[shard_name(0)]


def test_rho_is_the_capped_squared_distance():
    final = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 0.5], [0.0, 0.0, 9.0]])
    goal = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(rho_labels(final, goal, 5.0), [1.0, 0.01 + 0.04 + 0.25, 5.0])
    with pytest.raises(ValueError, match="rho_max must be > 0"):
        rho_labels(final, goal, 0.0)
    with pytest.raises(ValueError, match="must both be"):
        rho_labels(final[:, :2], goal, 5.0)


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
    # The plans of the receding-horizon sub-tasks (avo_core/data/plans.py), 78 packed knots each.
    assert arrays["regrasp/plan"].shape == arrays["turn/plan"].shape == (b, 78, 27)
    assert arrays["turn/plan"].dtype == np.int16 and "pregrasp/plan" not in arrays
    np.testing.assert_array_equal(arrays["turn/zeta"], [0.5, 1.0, 2.0])
    # Without store_plans the shard keeps the executed trajectories and labels only, with the same hash.
    lean = shard_arrays(outcome, rec, load_config(None, {"value": {"collect": {"store_plans": False}}}), task)
    assert set(arrays) - set(lean) == {"regrasp/plan", "turn/plan"}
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
    # What the shards keep is not part of it either: the plans, their resolution, or a
    # configuration from before plan_resolution existed (so such a dataset resumes).
    kept = copy.deepcopy(cfg)
    kept["value"]["collect"].update(
        store_plans=not cfg["value"]["collect"]["store_plans"], plan_resolution=1e-3
    )
    assert config_hash(collection_config(kept)) == config_hash(part)
    del kept["value"]["collect"]["plan_resolution"]
    assert config_hash(collection_config(kept)) == config_hash(part)


def _smooth_plans(rng, states, horizon, scale=0.05):
    """Plans like the planner's: each step's knots wander from the state it planned from."""
    b = states.shape[0]
    plans = []
    for k in range(states.shape[1] - 1):
        n = horizon - k
        dq = rng.normal(scale=scale, size=(b, n, 12))
        x = states[:, k, None] + np.cumsum(rng.normal(scale=scale, size=(b, n, 15)), axis=1)
        x[..., :12] += np.cumsum(dq, axis=1)
        forces = rng.normal(scale=3.0, size=(b, n, 12))  # not stored
        plans.append(np.concatenate([x, dq, forces], axis=-1))
    return plans


def test_plan_encoding_round_trips_within_half_the_resolution():
    rng = np.random.default_rng(5)
    b, h, r = 4, 6, 2.0**-12
    states = rng.normal(size=(b, h + 1, 15)) * 2.0
    states[..., 14] += 7.0  # an unwrapped yaw several turns out: the fixed point error does not grow with it
    plans = _smooth_plans(rng, states, h)
    plans[2][1, 3, 20] = np.nan  # a diverged plan
    plans[4][2, 0, 3] = states[2, 4, 3] + 9.0  # a 9 rad jump: beyond int16 at this resolution
    packed = encode_plans(states, plans, r)
    assert packed.dtype == np.int16 and packed.shape == (b, plan_rows(h, h), PLAN_COLUMNS) == (b, 21, 27)
    out = decode_plans(states, packed, h, r)
    assert out.shape == (b, h, h, 27)
    for k, plan in enumerate(plans):
        n = h - k
        assert np.isnan(out[:, k, n:]).all()
        bad = np.zeros(b, bool)
        bad[1 if k == 2 else 2 if k == 4 else []] = True
        assert np.isnan(out[bad, k, :n]).all() and not np.isnan(out[~bad, k, :n]).any()
        err = np.abs(out[~bad, k, :n] - plan[~bad, :, :27])
        assert err.max() <= r / 2 * (1 + 1e-9)
    # Rounding, not truncation: the error is spread over (-r/2, r/2], not one-sided.
    good = out[0, 0, :h] - plans[0][0, :, :27]
    assert good.min() < -r / 4 and good.max() > r / 4
    # The same counts for float32 plans (as the solver may make them) up to float32's rounding.
    again = decode_plans(states, encode_plans(states, [p.astype(np.float32) for p in plans], r), h, r)
    np.testing.assert_allclose(again, out, atol=r * 1.01, equal_nan=True)
    with pytest.raises(ValueError, match="positive number"):
        encode_plans(states, plans, 0.0)
    with pytest.raises(ValueError, match=r"step 1's plan is \(4, 6, 39\)"):
        encode_plans(states[:, :3], [plans[0], plans[0]], r)
    with pytest.raises(ValueError, match=r"packed plans are \(4, 20, 27\); expected \(B=4, 21, 27\)"):
        decode_plans(states, packed[:, 1:], h, r)
    with pytest.raises(ValueError, match="6 executed steps do not fit a horizon of 5"):
        decode_plans(states, packed, h - 1, r)


def test_shard_plans_are_refused_naming_the_shard_and_the_array(tmp_path):
    rng = np.random.default_rng(6)
    b, h, r = 2, 4, 2.0**-12
    states = rng.normal(size=(b, h + 1, 15))
    good = {
        "seeds": np.array([1, 2]),
        "turn/states": states,
        "turn/plan": encode_plans(states, _smooth_plans(rng, states, h), r),
    }
    meta = {
        **_meta([1, 2]),
        "subtasks": [{"name": "turn", "horizon": h, "actions": h}],
        "plans": plan_meta(r),
    }

    def read(name, arrays=good, meta=meta):
        path = write_shard(tmp_path / name, arrays, meta)
        return read_plans(read_shard(path), "turn")

    assert read("ok.npz").shape == (b, h, h, 27)
    none = {k: v for k, v in good.items() if k != "turn/plan"}
    assert read("none.npz", none, {k: v for k, v in meta.items() if k != "plans"}) is None
    cases = [
        ("missing.npz", none, meta, "its metadata says plans were stored, but it has no 'turn/plan'"),
        (
            "short.npz",
            {**good, "turn/plan": good["turn/plan"][:, :-1]},
            meta,
            r"'turn/plan': the packed plans are \(2, 9, 27\)",
        ),
        (
            "float.npz",
            {**good, "turn/plan": good["turn/plan"].astype(np.float32)},
            meta,
            "'turn/plan' is float32; expected int16",
        ),
        (
            "nometa.npz",
            good,
            {k: v for k, v in meta.items() if k != "plans"},
            "has 'turn/plan' but its metadata has no 'plans'",
        ),
        (
            "v2.npz",
            good,
            {**meta, "plans": {**plan_meta(r), "version": 2}},
            "plan encoding 'fixed-point-int16' version 2; this code reads",
        ),
        ("res.npz", good, {**meta, "plans": {**plan_meta(r), "resolution": "fine"}}, "resolution is 'fine'"),
        ("nohorizon.npz", good, {**meta, "subtasks": []}, "no horizon for sub-task 'turn'"),
    ]
    for name, arrays, m, words in cases:
        with pytest.raises(DatasetError, match=words) as err:
            read(name, arrays, m)
        assert f"{name}: " in str(err.value) and "rerun the same `avo collect`" in str(err.value)
    # The older pair: both or neither.
    legacy = {k: v for k, v in good.items() if k != "turn/plan"}
    with pytest.raises(DatasetError, match=r"half.npz: has 'turn/plan_knots' but not 'turn/planned'"):
        read("half.npz", {**legacy, "turn/plan_knots": np.zeros((b, h, h, 39), np.float32)})
    with pytest.raises(DatasetError, match=r"legacy.npz: 'turn/plan_knots' is \(2, 4, 3, 39\); expected"):
        read(
            "legacy.npz",
            {
                **legacy,
                "turn/planned": np.zeros((b, h, h + 1, 15)),
                "turn/plan_knots": np.zeros((b, h, 3, 39), np.float32),
            },
        )


def _value_dataset(path, shards=3, b=4, seed=7):
    """A dataset of `shards` shards of b trials with what `avo collect` stores for the value data (and
    a targets array the extracts leave out), listed with checksums."""
    rng = np.random.default_rng(seed)
    entries = []
    for i in range(shards):
        seeds = list(range(b * i + 100, b * i + 100 + b))
        arrays = {
            "seeds": np.array(seeds),
            "final_euler": rng.normal(size=(b, 3)),
            "goal_euler": rng.normal(size=(b, 3)),
            "dropped": rng.random(b) < 0.2,
            "pregrasp_ok": rng.random(b) < 0.9,
            "regrasp/states": rng.normal(size=(b, 5, 15)),
            "regrasp/zeta": rng.normal(size=b),
            "regrasp/targets": rng.normal(size=(b, 4, 16)),
            "turn/states": rng.normal(size=(b, 5, 15)),
            "turn/zeta": rng.normal(size=b),
        }
        arrays["rho"] = rho_labels(arrays["final_euler"], arrays["goal_euler"], 5.0)
        meta = _meta(seeds) | {"index": i, "subtasks": [{"name": "regrasp"}, {"name": "turn"}]}
        f = write_shard(path / shard_name(i), arrays, meta)
        entries.append(
            {"index": i, "file": f.name, "sha256": file_sha256(f), "trials": b}
            | {"first_seed": seeds[0], "last_seed": seeds[-1]}
        )
    manifest = {"format": FORMAT, "version": VERSION, "trials": 100, "seed": 100, "batch": b}
    write_manifest(path, manifest | {"config_hash": "abc", "shards": entries})
    return entries


def test_value_extracts_stand_in_for_the_shards_git_does_not_hold_and_train_the_same_ensemble(tmp_path):
    import torch

    from avo_core.cli import main
    from avo_core.data.dataset import VALUES_DIR, extract_values, read_values_index
    from avo_core.value.train import train_ensemble

    full, part = tmp_path / "full", tmp_path / "part"
    full.mkdir()
    _value_dataset(full)
    result = extract_values(full, first_shard=1)
    assert result.written == ["values_00001.npz", "values_00002.npz"] and not result.missing
    index = read_values_index(full)
    assert sorted(index) == [1, 2] and index[1]["source_sha256"] == file_sha256(full / shard_name(1))
    extract = read_shard(full / VALUES_DIR / "values_00001.npz", kind=("avo-dataset-values", 1))
    assert extract.arrays["turn/states"].dtype == np.float32 and "regrasp/targets" not in extract.arrays
    assert extract_values(full, first_shard=1).kept == result.written  # nothing to redo
    # A copy as git holds it: shard 0 in full, shards 1 and 2 as extracts only.
    part.mkdir()
    for name in ("manifest.json", shard_name(0)):
        (part / name).write_bytes((full / name).read_bytes())
    (part / VALUES_DIR).mkdir()
    for f in (full / VALUES_DIR).iterdir():
        (part / VALUES_DIR / f.name).write_bytes(f.read_bytes())
    found = check_dataset(part)
    assert found.absent == [shard_name(1), shard_name(2)] and found.extracted == found.absent
    with pytest.raises(DatasetError, match="2 of the 3 shards"):
        complete_shards(part)  # the diffusion model's reader needs whole shards
    a, b = load_subtask(full, "turn"), load_subtask(part, "turn")
    np.testing.assert_array_equal(a.rho, b.rho)
    np.testing.assert_array_equal(a.seeds, b.seeds)
    np.testing.assert_array_equal(a.states.astype(np.float32), b.states.astype(np.float32))
    assert not np.array_equal(a.states, b.states)  # the extracts' states are float32
    # ... which the value functions read in float32 anyway: the same ensemble, bit for bit.
    cfg = load_config()
    ea = train_ensemble(cfg, "turn", a, epochs=2, seed=0, num_members=2).ensemble
    eb = train_ensemble(cfg, "turn", b, epochs=2, seed=0, num_members=2).ensemble
    for (ka, va), (kb, vb) in zip(ea.state_dict().items(), eb.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    # An extract of another file than the listed shard (a shard remade since) is not used.
    m = json.loads((part / "manifest.json").read_text())
    m["shards"][2]["sha256"] = "0" * 64
    write_manifest(part, m)
    assert check_dataset(part).extracted == [shard_name(1)]
    with pytest.raises(DatasetError, match=r"1 of the 3 shards .* not here, in full or as a value extract"):
        load_subtask(part, "turn")
    assert main(["data-extract", str(part), "--no-progress"]) == 1  # shard 2: absent, its extract stale
    # An extract of another shard under this one's name is refused by its seeds, not read as data.
    write_manifest(part, json.loads((full / "manifest.json").read_text()))
    swapped = part / VALUES_DIR / "values_00002.npz"
    kept = swapped.read_bytes()
    swapped.write_bytes((part / VALUES_DIR / "values_00001.npz").read_bytes())
    with pytest.raises(DatasetError, match="values_00002.npz: holds seeds"):
        load_subtask(part, "turn")
    swapped.write_bytes(kept)
    # A damaged extract is caught by its checksum.
    damaged = part / VALUES_DIR / "values_00001.npz"
    damaged.write_bytes(damaged.read_bytes()[:-40])
    assert check_dataset(part).extracted == [shard_name(2)]
    # A copy that holds every shard never needs the index: a damaged one does not stop training.
    (full / VALUES_DIR / "index.json").write_text("{not json", encoding="utf-8")
    np.testing.assert_array_equal(load_subtask(full, "turn").rho, a.rho)
    with pytest.raises(DatasetError, match="unreadable index of value extracts"):
        check_dataset(full)
