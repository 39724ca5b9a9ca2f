"""``avo collect`` through the real runner and pybullet worlds, resume, Ray, and collect -> train -> AVO.

Budgets are one CSVTO iteration per solve with two particles, horizons are cut to 2 / 2 / 3
knots and an action lasts 0.25 s, so a trial takes about a second; everything else is shipped.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from avo_core.cli import main
from avo_core.config import load_config
from avo_core.data.collect import collect, collection_config
from avo_core.data.dataset import (
    DatasetError,
    file_sha256,
    load_subtask,
    read_manifest,
    read_shard,
    rho_labels,
    write_manifest,
    write_shard,
)
from avo_core.data.plans import read_plans
from avo_core.eval.experiment import config_hash
from sim_bridge.collect_cli import make_env
from tests.params import tiny

TINY = tiny(budgets=("collect", "low"), horizons=(2, 2, 3), extra={"sim": {"action_duration": 0.25}})
TIMING = {"pregrasp/plan_s", "regrasp/plan_s", "turn/plan_s"}


@pytest.fixture(scope="module")
def params(tmp_path_factory):
    p = tmp_path_factory.mktemp("params") / "tiny.yaml"
    p.write_text(TINY, encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def collected(tmp_path_factory, params):
    """4 trials (seeds 20..23) in shards of 2, through the CLI, in-process."""
    out = tmp_path_factory.mktemp("data") / "ds"
    argv = [
        "collect",
        "--trials",
        "4",
        "--batch",
        "2",
        "--seed",
        "20",
        "--out",
        str(out),
        "--params",
        str(params),
    ]
    assert main([*argv, "--no-progress"]) == 0
    return out, argv


def _same_shards(a, b, names):
    for name in names:
        sa, sb = read_shard(a / name), read_shard(b / name)
        assert set(sa.arrays) == set(sb.arrays)
        for k in sa.arrays:
            if k not in TIMING:
                np.testing.assert_array_equal(sa.arrays[k], sb.arrays[k], err_msg=f"{name}: {k}")
        assert {k: v for k, v in sa.meta.items() if k not in ("wall_s", "worker")} == {
            k: v for k, v in sb.meta.items() if k not in ("wall_s", "worker")
        }


def test_collected_dataset_holds_whole_task_labels(collected, params):
    out, _ = collected
    cfg = load_config(params)
    manifest = read_manifest(out)
    assert manifest["complete"] and manifest["trials_done"] == 4
    assert [s["file"] for s in manifest["shards"]] == ["shard_00000.npz", "shard_00001.npz"]
    assert manifest["config_hash"] == config_hash(collection_config(cfg))
    assert manifest["config"]["task"]["sequence"][2]["horizon"] == 3
    assert manifest["git_commit"] and manifest["code_version"]
    sh = read_shard(out / "shard_00001.npz")
    assert sh.seeds == [22, 23]
    a = sh.arrays
    assert a["turn/states"].shape == (2, 4, 15)
    # value.collect.store_plans: the compact plans of the receding-horizon sub-tasks
    # (2 + 1 and 3 + 2 + 1 knots)
    assert (
        a["regrasp/plan"].shape == (2, 3, 27)
        and a["turn/plan"].shape == (2, 6, 27)
        and "pregrasp/plan" not in a
    )
    assert sh.meta["plans"]["resolution"] == cfg["value"]["collect"]["plan_resolution"]
    turn = read_plans(sh, "turn")
    np.testing.assert_allclose(
        turn[:, 0, 0, :15], a["turn/states"][:, 1], atol=0.2
    )  # plans start near the state
    # The task's final orientation is the last measured state of the turn; rho is measured from it
    # against the turn's goal (start yaw of the turn - pi/2).
    np.testing.assert_allclose(a["final_euler"], a["turn/states"][:, -1, 12:15])
    np.testing.assert_allclose(a["goal_euler"][:, 2], a["turn/zeta"] - np.pi / 2)
    np.testing.assert_allclose(a["rho"], rho_labels(a["final_euler"], a["goal_euler"], 5.0))
    np.testing.assert_allclose(
        a["turn/zeta"], a["regrasp/states"][:, -1, 14]
    )  # the turn starts where the regrasp ends
    regrasp = load_subtask(out, "regrasp")
    assert list(regrasp.seeds) == [20, 21, 22, 23]
    np.testing.assert_allclose(regrasp.rho[2:], a["rho"])  # regrasp states carry the whole task's cost


def test_resume_skips_complete_shards_and_redoes_a_torn_one(collected, tmp_path, capsys):
    out, argv = collected
    keep = out / "shard_00000.npz"
    torn = out / "shard_00001.npz"
    before = (keep.stat().st_mtime_ns, keep.read_bytes())
    original = read_shard(torn)
    torn.write_bytes(torn.read_bytes()[: torn.stat().st_size // 2])  # a cut copy
    (out / ".shard_00001.npz.tmp-999").write_bytes(b"left by a killed writer")
    capsys.readouterr()
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "1 of 2 shards already" in printed and "redoing damaged shard_00001.npz" in printed
    assert (keep.stat().st_mtime_ns, keep.read_bytes()) == before
    assert not list(out.glob(".shard_*"))
    redone = read_shard(torn)
    for k, v in original.arrays.items():  # the same seeds give the same trials
        if k not in TIMING:
            np.testing.assert_array_equal(redone.arrays[k], v, err_msg=k)
    assert main([*argv, "--no-progress"]) == 0
    assert "2 of 2 shards already" in capsys.readouterr().out
    # Another seed in the same directory is refused before any work.
    assert main([*argv[:5], "--seed", "21", *argv[7:], "--no-progress"]) == 2
    assert "--out" in capsys.readouterr().err


def test_a_partial_copy_is_checked_and_completed_by_the_same_collect(collected, tmp_path, capsys):
    """As git holds the big dataset: the manifest lists every shard with its SHA-256, some files are
    not here. `avo data-check` says so and names the call; that call makes only the absent ones."""
    import shutil

    out, argv = collected
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(out / "manifest.json", part)
    shutil.copy(out / "shard_00000.npz", part)
    entries = read_manifest(out)["shards"]
    assert [e["sha256"] for e in entries] == [file_sha256(out / e["file"]) for e in entries]
    capsys.readouterr()
    assert main(["data-check", str(part)]) == 1
    printed = capsys.readouterr().out
    assert "1 verified by checksum" in printed and "1 absent" in printed
    assert f"avo collect --trials 4 --seed 20 --batch 2 --out {part} --ray" in printed
    with pytest.raises(DatasetError, match="1 of the 2 shards"):
        load_subtask(part, "regrasp")
    i = argv.index("--out")
    kept = (part / "shard_00000.npz").read_bytes()
    assert main([*argv[:i], "--out", str(part), *argv[i + 2 :], "--no-progress"]) == 0
    assert "1 of 2 shards already" in capsys.readouterr().out
    assert (part / "shard_00000.npz").read_bytes() == kept
    _same_shards(out, part, ["shard_00001.npz"])
    assert main(["data-check", str(part)]) == 0
    assert "2 verified by checksum, 0 readable with no checksum recorded, 0 absent, 0 damaged" in (
        capsys.readouterr().out
    )


def test_a_dataset_collected_before_the_compact_plans_resumes(collected, tmp_path, capsys):
    """Shards and a manifest as made before value.collect.plan_resolution existed (store_plans false,
    no plans): the same configuration hash, so a longer run keeps them and adds shards with plans."""
    out, argv = collected
    before = tmp_path / "before"
    before.mkdir()
    for name in ("shard_00000.npz", "shard_00001.npz"):
        sh = read_shard(out / name)
        arrays = {k: v for k, v in sh.arrays.items() if not k.endswith("/plan")}
        write_shard(before / name, arrays, {k: v for k, v in sh.meta.items() if k != "plans"})
    manifest = read_manifest(out)
    manifest["config"]["value"]["collect"]["store_plans"] = False
    del manifest["config"]["value"]["collect"]["plan_resolution"]
    write_manifest(before, manifest)
    kept = (before / "shard_00000.npz").read_bytes()
    i = argv.index("--out")
    capsys.readouterr()
    assert (
        main([argv[0], "--trials", "6", *argv[3:i], "--out", str(before), *argv[i + 2 :], "--no-progress"])
        == 0
    )
    assert "2 of 3 shards already" in capsys.readouterr().out
    assert (before / "shard_00000.npz").read_bytes() == kept
    assert "turn/plan" in read_shard(before / "shard_00002.npz").arrays


def test_collect_killed_with_sigkill_mid_shard_resumes_to_the_uninterrupted_shards(collected, tmp_path):
    from tests.sim.test_resume_sigkill import kill_when

    whole, argv = collected
    cut = tmp_path / "cut"
    i = argv.index("--out")
    args = [*argv[:i], "--out", str(cut), *argv[i + 2 :], "--no-progress"]
    # SIGKILL while the second shard runs: no clean-up, whatever it was writing is left behind
    kill_when(args, lambda: (cut / "shard_00000.npz").exists(), "first shard")
    assert not (cut / "shard_00001.npz").exists(), "the kill came after the last shard: not mid-shard"
    first = (cut / "shard_00000.npz").read_bytes()
    assert main(args) == 0
    assert (cut / "shard_00000.npz").read_bytes() == first  # kept, not redone
    assert not list(cut.glob(".shard_*"))  # no temporary file of the killed writer left
    mw, mc = read_manifest(whole), read_manifest(cut)
    assert mc["complete"] and mc["trials_done"] == mw["trials_done"] == 4
    assert [s["file"] for s in mc["shards"]] == [s["file"] for s in mw["shards"]]
    _same_shards(whole, cut, ["shard_00000.npz", "shard_00001.npz"])  # every array but the timings


def test_ray_local_cluster_makes_the_same_shards(collected, params, tmp_path):
    ray = pytest.importorskip("ray")
    out, _ = collected
    cfg = load_config(params)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        summary = collect(cfg, tmp_path / "ray", 2, 20, 2, make_env, ray=True, progress=False)
    finally:
        ray.shutdown()
    assert summary.complete and summary.shards_run == [0] and summary.trials_run == 2
    workers = {s["worker"]["pid"] for s in read_manifest(tmp_path / "ray")["shards"]}
    assert os.getpid() not in workers  # the shards ran in Ray worker processes
    _same_shards(out, tmp_path / "ray", ["shard_00000.npz"])


def test_collect_then_train_then_evaluate_avo(collected, params, tmp_path, capsys):
    out, _ = collected
    models = tmp_path / "models"
    # hold out the seed this test evaluates on (40), as the shipped config holds out 0..49
    train_params = tmp_path / "train.yaml"
    train_params.write_text(
        params.read_text() + "value:\n  train:\n    holdout_seeds: {first: 40, count: 1}\n", encoding="utf-8"
    )
    for mode in ("regrasp", "turn"):
        argv = [
            "train",
            "--data",
            str(out),
            "--mode",
            mode,
            "--out",
            str(models / f"{mode}.pt"),
            "--epochs",
            "2",
        ]
        assert main([*argv, "--params", str(train_params), "--no-progress"]) == 0
    avo_params = tmp_path / "avo.yaml"
    avo_params.write_text(
        params.read_text()
        + "value:\n  modes:\n"
        + f"    regrasp: {{checkpoint: {models / 'regrasp.pt'}}}\n"
        + f"    turn: {{checkpoint: {models / 'turn.pt'}}}\n",
        encoding="utf-8",
    )
    common = ["--budget", "low", "--trials", "1", "--seed", "40", "--params", str(avo_params)]
    ev = tmp_path / "ev"
    assert main(["evaluate", "--method", "avo", *common, "--out", str(ev)]) == 0
    summary = json.loads((ev / "summary.json").read_text())
    assert summary["method"] == "avo" and summary["trials"] == 1 and summary["complete"]
    assert main(["evaluate", "--method", "single_vf", *common, "--out", str(tmp_path / "single")]) == 0
    grid = tmp_path / "grid"
    tuning = [c if c != "40" else "2040" for c in common]  # grid searches run on tuning seeds only
    argv = ["grid-search", "--mode", "turn", "--alphas", "0,30", "--betas", "0", *tuning, "--out", str(grid)]
    assert main(argv) == 0
    assert re.search(
        r"best value\.modes\.turn\.alpha (0|30), value\.modes\.turn\.beta 0;", capsys.readouterr().out
    )
    record = json.loads((grid / "grid.json").read_text())
    assert {(c["alpha"], c["beta"]) for c in record["cells"]} == {(0.0, 0.0), (30.0, 0.0)}
    for cell in record["cells"]:
        assert json.loads((grid / cell["dir"] / "summary.json").read_text())["trials"] == 1
    assert sorted(c["dir"] for c in record["cells"]) == ["alpha_0_beta_0", "alpha_30_beta_0"]
    # the evaluations above ran final seed 40: the ledger beside them records each configuration once
    ledger = [json.loads(line) for line in (tmp_path / "final_runs.jsonl").read_text().splitlines()]
    assert [(r["method"], r["dir"], r["final_seeds"]) for r in ledger] == [
        ("avo", "ev", [40, 40]),
        ("single_vf", "single", [40, 40]),
    ]
    assert not (grid / "final_runs.jsonl").exists()  # tuning runs are not final runs


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--trials", "0"], "--trials: the number of trials must be >= 1, got 0"),
        (["--seed", "-2"], "--seed: the seed must be >= 0, got -2"),
        (["--batch", "0"], "--batch: the batch size must be >= 1, got 0"),
    ],
)
def test_bad_collect_settings_are_refused_before_any_work(tmp_path, capsys, argv, expected):
    out = tmp_path / "ds"
    assert main(["collect", "--trials", "2", "--out", str(out), *argv]) == 2
    assert expected in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--trials", "0"], "--trials: the number of trials must be >= 1, got 0"),
        (["--seed", "-1"], "--seed: the seed must be >= 0, got -1"),
        (["--seed", "0"], "--seed: tuning runs only on tuning seeds >= 2000"),
        (["--seed", "1990", "--trials", "20"], "seeds 1990..2009 include the final evaluation's"),
        (["--set", "task.costs.nope=1"], "--set: 'task.costs.nope' is not a setting"),
        (["--set", "task.name=1,2"], "only numbers are swept"),
        (["--set", "task.costs.dq"], "--set: expected KEY=V1,V2"),
        (["--alphas", "100,100"], "--alphas: a value is given twice in '100,100'"),
        (["--betas", "nan"], "--betas: expected one or more finite numbers >= 0"),
        (["--mode", "spin"], "--mode: unknown mode 'spin'"),
        (["--budget", "medium"], "--budget: unknown budget 'medium'"),
        (["--method", "nope"], "--method: unknown method 'nope'"),
        (["--batch", "0"], "--batch: the batch size must be >= 1, got 0"),
    ],
)
def test_bad_grid_search_settings_are_refused_before_any_work(tmp_path, capsys, argv, expected):
    out = tmp_path / "grid"
    base = ["grid-search", "--mode", "turn", "--alphas", "100", "--betas", "0", "--trials", "1"]
    assert main([*base, "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert expected in err
    assert "grid avo" not in err  # no progress bar was started
    assert not out.exists()


def test_bad_task_or_batch_params_and_a_damaged_manifest_are_named(tmp_path, capsys):
    out = tmp_path / "ds"
    for text, said in (
        ("task:\n  fingers: [index, pinky, thumb]\n", "pinky"),
        ("value:\n  collect:\n    batch: abc\n", "'value.collect.batch' must be an integer >= 1"),
    ):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text, encoding="utf-8")
        assert main(["collect", "--trials", "2", "--out", str(out), "--params", str(bad)]) == 2
        err = capsys.readouterr().err
        assert said in err and "--params" in err and "Traceback" not in err
        assert not out.exists()  # refused before the directory was made
    (out / "manifest.json").mkdir(parents=True)
    assert main(["collect", "--trials", "2", "--out", str(out)]) == 2
    assert "the dataset manifest should be a JSON file, and this is not a file" in capsys.readouterr().err
    (out / "manifest.json").rmdir()
    (out / "manifest.json").write_bytes(b"\xff\xfe\x00")
    assert main(["collect", "--trials", "2", "--out", str(out)]) == 2
    assert "unreadable manifest (not UTF-8 JSON text)" in capsys.readouterr().err


def test_bad_params_and_unwritable_output_are_refused(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("value:\n  collect:\n    bacth: 3\n")
    assert main(["collect", "--trials", "2", "--out", str(tmp_path / "ds"), "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--params" in err and "bacth" in err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["collect", "--trials", "2", "--out", str(blocker / "ds")]) == 2
    assert "--out: output directory" in capsys.readouterr().err
