"""``avo learning-curve`` (avo_core.value.curve): one validation set, nested training sets in seed
order, and the ensemble mean's validation R^2 and MSE at each size."""

from __future__ import annotations

import json

import numpy as np
import pytest

from avo_core.cli import main
from avo_core.config import load_config
from avo_core.value.curve import learning_curve
from avo_core.value.train import TrainingError
from tests.core.test_train import _write_dataset, learnable

CFG = load_config(overrides={"value": {"train": {"lr": 1.0e-2}}})  # few epochs in a test


def test_more_trials_predict_better_on_the_same_validation_set():
    traj = learnable(150, seed=3)
    record = learning_curve(CFG, "turn", traj, [8, 100], val_trials=40, epochs=25, seed=1, num_members=4)
    small, large = record["points"]
    assert record["usable_trials"] == 147  # three pregrasps failed: not usable
    assert record["val_trials"] == 40 and len(record["val_seeds"]) == 40
    assert (small["trials"], large["trials"]) == (8, 100)
    assert large["train_samples"] == 100 * 6 and small["train_samples"] == 8 * 6
    # the target is a function of the states: the larger set learns it well, better than the small one
    assert large["r2"] > 0.5 and large["r2"] > small["r2"] + 0.5
    assert large["mse"] < small["mse"]
    # R^2 is 1 - MSE / Var(rho) on the validation states
    assert large["r2"] == pytest.approx(1.0 - large["mse"] / record["val_rho_variance"])
    assert len(large["member_r2"]) == 4 and len(large["best_epochs"]) == 4
    # by knot: one score per knot index, which together make the whole (equal samples per knot)
    assert len(large["knot_r2"]) == 6
    assert np.mean(large["knot_r2"]) == pytest.approx(large["r2"])
    # the bootstrap over validation trials brackets the score; fewer training trials, a lower one
    lo, hi = large["r2_interval"]
    assert lo < large["r2"] < hi and hi - lo < 0.5 and small["r2_interval"][1] < lo
    # the same seed gives the same curve
    again = learning_curve(CFG, "turn", traj, [8, 100], val_trials=40, epochs=25, seed=1, num_members=4)
    assert again["points"] == record["points"] and again["val_seeds"] == record["val_seeds"]


def test_sizes_beyond_the_data_and_bad_validation_sets_are_refused():
    traj = learnable(30)
    with pytest.raises(
        TrainingError, match=r"training size 50: the dataset has 17 usable trials of 'turn' besides the 10"
    ):
        learning_curve(CFG, "turn", traj, [5, 50], val_trials=10, epochs=1)
    with pytest.raises(TrainingError, match=r"27 validation trials: the dataset has 27 usable trials"):
        learning_curve(CFG, "turn", traj, [5], val_trials=27, epochs=1)
    with pytest.raises(TrainingError, match=r"training sizes must be positive and ascending, got \[10, 5\]"):
        learning_curve(CFG, "turn", traj, [10, 5], val_trials=5, epochs=1)
    with pytest.raises(
        TrainingError, match=r"'all' \(every trial besides the validation set\) can only be the last"
    ):
        learning_curve(CFG, "turn", traj, [None, 5], val_trials=5, epochs=1)
    with pytest.raises(TrainingError, match=r"training sizes \[5, 17\] and 'all' \(17 trials besides the"):
        learning_curve(CFG, "turn", traj, [5, 17, None], val_trials=10, epochs=1)


def test_avo_learning_curve_writes_the_json_and_the_plot(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    _write_dataset(data, learnable(60, seed=1))
    out = tmp_path / "curves" / "regrasp.json"
    argv = ["learning-curve", "--data", str(data), "--mode", "regrasp", "--out", str(out)]
    argv += ["--sizes", "10", "40", "--val-trials", "15", "--epochs", "2", "--members", "2", "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "regrasp: 40 trials (240 states): validation R^2" in printed
    record = json.loads(out.read_text())
    assert [p["trials"] for p in record["points"]] == [10, 40]
    assert record["config_hash"] and record["dataset"] == str(data)
    assert np.isfinite([p["r2"] for p in record["points"]]).all()
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    assert main([*argv[:5], "--out", str(tmp_path / "c.png")]) == 2
    assert "--out must name a .json file" in capsys.readouterr().err
    assert main([*argv[:7], "--sizes", "100", "--val-trials", "15", "--epochs", "1"]) == 2
    assert (
        "--sizes: training size 100: the dataset has 42 usable trials of 'regrasp'" in capsys.readouterr().err
    )
    # 'all': every usable trial besides the validation set is the last point
    everything = tmp_path / "all.json"
    args = ["--sizes", "10", "all", "--val-trials", "15", "--epochs", "1", "--members", "2", "--no-progress"]
    assert main([*argv[:5], "--out", str(everything), *args]) == 0
    assert [p["trials"] for p in json.loads(everything.read_text())["points"]] == [10, 42]
    with pytest.raises(SystemExit):
        main([*argv[:5], "--out", str(everything), "--sizes", "10", "most"])
    assert "expected a whole number of trials or 'all', got 'most'" in capsys.readouterr().err
