"""Value-ensemble training (avo_core.value.train) and ``avo train`` on datasets in the real format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from avo_core.cli import main
from avo_core.config import load_config
from avo_core.data.collect import collection_config
from avo_core.data.dataset import (
    FORMAT,
    VERSION,
    SubtaskTrajectories,
    shard_name,
    write_manifest,
    write_shard,
)
from avo_core.eval.experiment import config_hash
from avo_core.value import load_checkpoint
from avo_core.value.train import split_by_trajectory, train_ensemble

EPOCHS = 20


def learnable(n: int, actions: int = 6, seed: int = 0) -> SubtaskTrajectories:
    """Trajectories wandering around a centre c; rho = min(|c_roll,pitch,yaw|^2, 5) is a function of the
    states (the same for every state of a trajectory, as a task cost label is)."""
    rng = np.random.default_rng(seed)
    centre = rng.normal(size=(n, 1, 15)) * 0.05
    centre[..., 12:15] *= 12.0
    states = centre + 0.02 * rng.normal(size=(n, actions + 1, 15))
    rho = np.minimum((centre[:, 0, 12:15] ** 2).sum(-1), 5.0)
    ok = np.ones(n, bool)
    ok[:3] = False  # three trials whose pregrasp failed: never trained on
    return SubtaskTrajectories("turn", states, rng.uniform(0, 6, n), rho, np.arange(100, 100 + n), ~ok, ok)


def test_split_is_by_trajectory_and_seeded():
    a_tr, a_va = split_by_trajectory(50, 0.2, torch.Generator().manual_seed(3))
    b_tr, b_va = split_by_trajectory(50, 0.2, torch.Generator().manual_seed(3))
    assert torch.equal(a_tr, b_tr) and torch.equal(a_va, b_va)
    assert len(a_va) == 10 and not set(a_tr.tolist()) & set(a_va.tolist())
    assert sorted(a_tr.tolist() + a_va.tolist()) == list(range(50))
    c_tr, _ = split_by_trajectory(50, 0.2, torch.Generator().manual_seed(4))
    assert not torch.equal(a_tr, c_tr)
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        split_by_trajectory(1, 0.2, torch.Generator())


def test_evaluation_seeds_are_held_out_of_training():
    # Seeds 100..159, of which 110..129 are "evaluation seeds": never in the training or validation set.
    cfg = load_config(overrides={"value": {"train": {"holdout_seeds": {"first": 110, "count": 20}}}})
    res = train_ensemble(cfg, "turn", learnable(60), epochs=1, seed=0, num_members=2)
    assert res.extra["held_out_trials"] == 20 and res.extra["held_out_seeds"] == [110, 130]
    assert res.train_trajectories + res.val_trajectories == 60 - 3 - 20
    assert not set(res.extra["val_seeds"]) & set(range(110, 130))
    off = load_config(overrides={"value": {"train": {"holdout_seeds": {"first": 0, "count": 0}}}})
    assert (
        train_ensemble(off, "turn", learnable(60), epochs=1, seed=0, num_members=2).extra["held_out_trials"]
        == 0
    )


def test_training_learns_a_learnable_target_and_is_deterministic():
    cfg = load_config(overrides={"value": {"train": {"lr": 1.0e-2}}})  # few epochs in a test
    traj = learnable(200)
    res = train_ensemble(cfg, "turn", traj, epochs=EPOCHS, seed=7)
    m = cfg["value"]["num_members"]
    assert res.val_loss.shape == (EPOCHS, m) and res.train_loss.shape == (EPOCHS,)
    assert res.train_trajectories + res.val_trajectories == 197  # the 3 failed pregrasps are left out
    # No trajectory (trial seed) in both sets: the validation seeds are not among the training samples'.
    val_seeds = set(res.extra["val_seeds"])
    assert val_seeds and val_seeds.isdisjoint({100, 101, 102})
    assert res.train_samples == res.train_trajectories * 6
    # Every member learns: its best validation loss is well below its first epoch's and below
    # the z-scored variance of the targets (1, what predicting the mean scores).
    best = res.best_val_loss
    assert (best < 0.6 * res.val_loss[0]).all(), (best, res.val_loss[0])
    assert float(np.median(best)) < 0.35
    assert res.train_loss[-1] < 0.5 * res.train_loss[0]
    # The members differ (initialisation) but answer alike where the data is.
    ens = res.ensemble
    with torch.no_grad():
        st = ens.evaluate(torch.as_tensor(traj.states[5:10, 3], dtype=torch.float32), 2, torch.ones(5, 1))
    assert (st.variance > 0).all()
    # The record's R^2 is what the planner's mu explains of the validation trajectories' rho,
    # here recomputed through evaluate() in rad^2 from the validation seeds alone.
    val = np.isin(traj.seeds, sorted(val_seeds))
    knots = np.tile(np.arange(6), (int(val.sum()), 1))
    with torch.no_grad():
        mu = (
            ens.evaluate(
                torch.as_tensor(
                    traj.states[val, 1:], dtype=torch.float32
                ),  # the samples: states 1..A at t 0..A-1
                torch.as_tensor(knots),
                torch.as_tensor(np.repeat(traj.zeta[val, None, None], 6, 1), dtype=torch.float32),
            )
            .mean.double()
            .numpy()
        )
    rho = np.repeat(traj.rho[val, None], 6, 1)
    expected = 1.0 - ((mu - rho) ** 2).mean() / rho.var()
    assert res.extra["val_r2_ensemble_mean"] == pytest.approx(expected, abs=2e-3)
    assert res.extra["val_r2_ensemble_mean"] > 0.5  # a learnable target is learned
    # Deterministic under the seed; another seed gives other weights.
    again = train_ensemble(cfg, "turn", traj, epochs=EPOCHS, seed=7)
    for k, v in ens.state_dict().items():
        assert torch.equal(v, again.ensemble.state_dict()[k]), k
    other = train_ensemble(cfg, "turn", traj, epochs=2, seed=8)
    assert not torch.equal(other.ensemble.w1, ens.w1)


def _write_dataset(path, traj: SubtaskTrajectories, per_shard: int = 20, config=None) -> None:
    """A dataset directory in the collection's format holding ``traj`` as the turn (and regrasp),
    collected (says its manifest) under ``config``'s trial settings, the shipped ones by default."""
    trial = collection_config(config or load_config())
    shards = []
    for i, start in enumerate(range(0, len(traj), per_shard)):
        sl = slice(start, start + per_shard)
        b = len(traj.seeds[sl])
        final = np.zeros((b, 3))
        final[:, 2] = np.sqrt(traj.rho[sl])
        arrays = {
            "seeds": traj.seeds[sl],
            "rho": traj.rho[sl],
            "final_euler": final,
            "goal_euler": np.zeros((b, 3)),
            "dropped": traj.dropped[sl],
            "pregrasp_ok": traj.pregrasp_ok[sl],
            "turn/states": traj.states[sl],
            "turn/zeta": traj.zeta[sl],
            "regrasp/states": traj.states[sl],
            "regrasp/zeta": traj.zeta[sl],
        }
        meta = {"format": FORMAT, "version": VERSION, "index": i, "seeds": [int(s) for s in traj.seeds[sl]]}
        write_shard(path / shard_name(i), arrays, meta)
        shards.append({"index": i, "file": shard_name(i), "trials": b})
    write_manifest(
        path,
        {
            "format": FORMAT,
            "version": VERSION,
            "subtasks": ["pregrasp", "regrasp", "turn"],
            "config_hash": config_hash(trial),
            "config": trial,
            "seed": 100,
            "shards": shards,
        },
    )


def test_avo_train_writes_a_checkpoint_curve_and_record(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data, learnable(60, seed=1))
    out = tmp_path / "models" / "regrasp.pt"
    argv = [
        "train",
        "--data",
        str(data),
        "--mode",
        "regrasp",
        "--out",
        str(out),
        "--epochs",
        "3",
        "--seed",
        "2",
    ]
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "validation MSE (z-scored) per member" in printed
    ens = load_checkpoint(out, expected_state_dim=15, expected_zeta_dim=0, expected_mode="regrasp")
    assert ens.num_members == 16 and ens.hidden == 24  # value.yaml: M and the regrasp width
    png = out.with_suffix(".curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads(out.with_suffix(".json").read_text())
    assert len(record["val_loss"]) == 3 and len(record["val_loss"][0]) == 16
    assert record["dataset_trials"] == 60 and record["train_trajectories"] + record["val_trajectories"] == 57
    assert record["command"].startswith("avo train --data")
    payload = torch.load(out, weights_only=True)
    assert payload["metadata"]["train_seed"] == 2 and len(payload["metadata"]["best_val_loss"]) == 16

    assert main(["train", "--data", str(data), "--mode", "spin", "--out", str(out)]) == 2
    assert "--mode: unknown mode 'spin'" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nothing"), "--mode", "turn", "--out", str(out)]) == 2
    assert "no dataset manifest" in capsys.readouterr().err
    assert main([*argv[:-4], "--epochs", "0"]) == 2
    assert "--epochs: the number of epochs must be >= 1" in capsys.readouterr().err


def test_avo_train_refuses_an_output_it_could_not_write_before_reading_data(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data, learnable(30, seed=4))
    out = tmp_path / "turn.pt"
    out.write_bytes(b"an earlier checkpoint")
    out.with_suffix(".json").write_text("{}", encoding="utf-8")
    base = ["train", "--data", str(data), "--mode", "turn", "--epochs", "1", "--no-progress"]
    # turn.json would be both the checkpoint and its training record
    assert main([*base, "--out", str(tmp_path / "turn.json")]) == 2
    assert "--out: " in (err := capsys.readouterr().err) and "a checkpoint is a .pt file" in err
    afile = tmp_path / "afile"
    afile.write_text("not a folder", encoding="utf-8")
    assert main([*base, "--out", str(afile / "turn.pt")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    (tmp_path / "turn.curve.png").mkdir()
    assert main([*base, "--out", str(out)]) == 2
    assert "turn.curve.png is a directory" in capsys.readouterr().err
    assert main([*base, "--out", str(out), "--members", "0"]) == 2
    assert "--members must be >= 1, got 0" in capsys.readouterr().err
    # nothing was written or replaced
    files = ["afile", "data", "turn.curve.png", "turn.json", "turn.pt"]
    assert out.read_bytes() == b"an earlier checkpoint"
    assert out.with_suffix(".json").read_text(encoding="utf-8") == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == files
    # a good run replaces the whole set, and leaves no partial files behind
    (tmp_path / "turn.curve.png").rmdir()
    assert main([*base, "--out", str(out)]) == 0
    assert (
        load_checkpoint(out, expected_state_dim=15, expected_zeta_dim=1, expected_mode="turn").num_members > 0
    )
    assert json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))["epochs"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == files


def test_a_write_that_fails_partway_leaves_the_old_set(tmp_path, capsys, monkeypatch):
    import avo_core.value.train as train_mod

    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data, learnable(30, seed=5))
    out = tmp_path / "turn.pt"
    old = {out: b"old checkpoint", out.with_suffix(".json"): b"{}", out.with_suffix(".curve.png"): b"old png"}
    for path, content in old.items():
        path.write_bytes(content)

    def plot_fails(result, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(train_mod, "plot_learning_curve", plot_fails)
    argv = [
        "train",
        "--data",
        str(data),
        "--mode",
        "turn",
        "--epochs",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(argv) == 2  # after the checkpoint was written aside
    assert "No space left on device" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in old} == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "turn.curve.png", "turn.json", "turn.pt"]


def test_a_dataset_collected_under_other_settings_is_refused_naming_both_hashes(tmp_path, capsys):
    then = load_config(overrides={"task": {"constraints": {"max_object_step": 0.3}}})
    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data, learnable(30, seed=6), config=then)
    theirs, ours = config_hash(collection_config(then)), config_hash(collection_config(load_config()))
    assert theirs != ours
    out = tmp_path / "turn.pt"

    def argv(cmd: str) -> list[str]:
        return [
            cmd,
            "--data",
            str(data),
            "--mode",
            "turn",
            "--out",
            str(out),
            "--epochs",
            "1",
            "--no-progress",
        ]

    for cmd in ("train", "train-diffusion"):
        assert main(argv(cmd)) == 2
        err = capsys.readouterr().err
        assert f"collected with config {theirs}, but these settings hash to {ours}" in err, err
        assert "they differ in task.constraints.max_object_step" in err and "--allow-config-mismatch" in err
        assert not out.exists()
    # the parameter file it was collected with makes the hashes agree
    params = tmp_path / "then.yaml"
    params.write_text("task:\n  constraints:\n    max_object_step: 0.3\n", encoding="utf-8")
    base = argv("train")
    assert main([*base, "--params", str(params)]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    assert (record["dataset_config_hash"], record["config_hash"]) == (theirs, theirs)
    assert record["config_mismatch_allowed"] is False
    # or the explicit flag, which the record and its command keep
    assert main([*base, "--allow-config-mismatch"]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    assert (record["dataset_config_hash"], record["config_hash"]) == (theirs, ours)
    assert record["config_mismatch_allowed"] is True and record["command"].endswith("--allow-config-mismatch")


def test_a_manifest_without_its_settings_is_refused_saying_so(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data, learnable(30, seed=7))
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["config_hash"] = "0123456789ab"
    del manifest["config"]
    (data / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    argv = ["train", "--data", str(data), "--mode", "turn", "--out", str(tmp_path / "t.pt"), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "collected with config 0123456789ab" in err and "its manifest holds no 'config' to compare" in err


def test_the_committed_dataset_was_collected_under_todays_settings_as_the_readme_says() -> None:
    """data/screwdriver_10k trains today's ensembles: its manifest's config hash is the one today's
    trial-deciding settings give (a change to them makes this fail, as it would make `avo train`
    refuse the dataset), and the copy git holds reads in full through the value extracts."""
    from pathlib import Path

    from avo_core.data.collect import check_dataset_config
    from avo_core.data.dataset import check_dataset, read_manifest

    data = Path(__file__).resolve().parents[2] / "data" / "screwdriver_10k"
    manifest = read_manifest(data)
    assert manifest["config_hash"] == "0c268d57a070"  # README "Value functions", models/README.md
    kept = check_dataset_config(load_config(), manifest, data)
    assert not kept["config_mismatch_allowed"] and kept["dataset_config_hash"] == "0c268d57a070"
    found = check_dataset(data)
    assert not found.damaged and found.extracted == found.absent  # every shard git lacks, extracted
