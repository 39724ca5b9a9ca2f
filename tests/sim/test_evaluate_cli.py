"""``avo evaluate`` and ``avo trial`` through the real runner and the real pybullet worlds.

The budgets are cut to one CSVTO iteration per solve and two particles so a trial takes
seconds; the horizons (25 actions per trial) and everything else are the shipped ones.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import imageio.v2 as imageio
import numpy as np
import pytest

from avo_core.cli import main
from avo_core.eval.report import trial_statistics
from tests.params import tiny

TINY = tiny(extra={"sim": {"render": {"width": 64, "height": 48, "fps": 4}}})
ACTIONS_PER_TRIAL = 1 + 12 + 12  # pregrasp final configuration, regrasp and turn horizons
SUMMARY_KEYS = {
    "method",
    "budget",
    "trials",
    "median_angle_deg",
    "drop_rate",
    "mean_plan_s_per_action",
    "median_yaw_turned_deg",
    "config_hash",
    "git_commit",
    "wall_s",
    "seeds",
}


@pytest.fixture
def params(tmp_path):
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY, encoding="utf-8")
    return str(p)


def _lines(path):
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (
            ["--method", "diffusion"],
            "--method: unknown method 'diffusion'; available: avo, diffusion_to, diffusion_to_contact, "
            "hybrid, single_vf, to",
        ),
        (["--budget", "medium"], "--budget: unknown budget 'medium'; available: collect, high, low"),
        (["--trials", "0"], "--trials: the number of trials must be >= 1, got 0"),
        (["--seed", "-1"], "--seed: the seed must be >= 0"),
        (["--batch", "0"], "--batch: the batch size must be >= 1"),
    ],
)
def test_bad_settings_are_refused_before_any_work(tmp_path, params, capsys, argv, expected):
    out = tmp_path / "ev"
    base = ["evaluate", "--method", "to", "--budget", "low", "--trials", "2", "--out", str(out)]
    assert main([*base, "--params", params, *argv]) == 2
    assert expected in capsys.readouterr().err
    assert not out.exists()  # refused before the directory was even created


def test_a_bad_task_section_or_a_file_as_out_is_refused_before_out_is_made(tmp_path, capsys):
    bad_task = tmp_path / "task.yaml"
    bad_task.write_text("task:\n  fingers: [index, pinky, thumb]\n", encoding="utf-8")
    out = tmp_path / "ev"
    base = ["evaluate", "--method", "to", "--budget", "low", "--trials", "1"]
    assert main([*base, "--out", str(out), "--params", str(bad_task)]) == 2
    assert "pinky" in capsys.readouterr().err
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main([*base, "--out", str(afile)]) == 2
    assert f"--out: {afile} is a file; the output is a directory" in capsys.readouterr().err


def test_unwritable_output_and_bad_params_are_refused(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    base = ["evaluate", "--budget", "low", "--trials", "1"]
    assert main([*base, "--out", str(blocker / "ev")]) == 2
    assert "--out: output directory" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("solver:\n  num_particels: 2\n")
    assert main([*base, "--out", str(tmp_path / "ev"), "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--params" in err and "num_particels" in err


def test_an_interrupt_after_the_write_still_counts_the_batch(tmp_path, params, capsys, monkeypatch):
    """Ctrl-C that lands once a batch's lines are on disk but before they are counted (in the
    fsync, say) reports and summarises what the file holds, not what was counted in memory."""
    from avo_core.eval import experiment

    append = experiment._append_lines

    def append_then_interrupt(*args, **kwargs):
        append(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(experiment, "_append_lines", append_then_interrupt)
    out = tmp_path / "ev"
    argv = ["evaluate", "--method", "to", "--budget", "low", "--seed", "7", "--trials", "2"]
    assert main([*argv, "--batch", "1", "--out", str(out), "--params", params]) == 130
    assert "1 of 2 trials are saved" in capsys.readouterr().err
    assert [t["seed"] for t in _lines(out / "trials.jsonl")] == [7]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["trials"] == 1


def test_evaluate_interrupt_resume_render_and_demo(tmp_path, params, capsys):
    out = tmp_path / "ev"
    argv = ["evaluate", "--method", "to", "--budget", "low", "--seed", "3", "--out", str(out)]
    argv += ["--params", params]
    trials_file = out / "trials.jsonl"

    # 1. Three trials in batches of two; Ctrl-C once the first batch is written keeps its trials.
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", *argv, "--trials", "3", "--batch", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        deadline = time.monotonic() + 240
        while not (trials_file.exists() and trials_file.read_bytes().endswith(b"\n")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the first batch did not finish"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "2 of 3 trials are saved" in err
    first_bytes = trials_file.read_bytes()
    assert [t["seed"] for t in _lines(trials_file)] == [3, 4]
    partial = json.loads((out / "summary.json").read_text())
    assert partial["complete"] is False and partial["trials"] == 2 and partial["seeds"] == [3, 4, 5]

    # 2. The same command resumes: only seed 5 runs, appended; the first lines are untouched.
    capsys.readouterr()
    assert main([*argv, "--trials", "3", "--batch", "2", "--render-first"]) == 0
    captured = capsys.readouterr()
    assert "2 of 3 trials already in" in captured.out
    assert f"{ACTIONS_PER_TRIAL}/{ACTIONS_PER_TRIAL}" in captured.err  # the bar counted one trial's actions
    assert "warning" not in captured.err  # the lone GIF replay reproduced the batched trial
    assert trials_file.read_bytes().startswith(first_bytes)
    trials = _lines(trials_file)
    assert [t["seed"] for t in trials] == [3, 4, 5]
    assert [t["batch_size"] for t in trials] == [2, 2, 1]
    for t in trials:
        assert t["method"] == "to" and t["budget"] == "low"
        assert isinstance(t["dropped"], bool) and 0.0 <= t["angle_deg"] <= 180.0
        assert len(t["plan_s"]) == ACTIONS_PER_TRIAL and all(s > 0 for s in t["plan_s"])
        assert [s["name"] for s in t["subtasks"]] == ["pregrasp", "regrasp", "turn"]
        assert [len(s["iterations"]) for s in t["subtasks"]] == [1, 12, 12]
        actions = np.load(out / t["actions_file"])
        assert actions.shape == (ACTIONS_PER_TRIAL, 16) and np.isfinite(actions).all()
    assert len({t["config_hash"] for t in trials}) == 1

    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["complete"] is True and summary["seeds"] == [3, 4, 5] and summary["trials"] == 3
    for key, value in trial_statistics(trials).items():
        assert summary[key] == pytest.approx(value), key

    frames = imageio.mimread(out / "trial_3.gif")
    assert len(frames) > 1 and frames[0].shape[:2] == (48, 64)

    # 3. Nothing left to run: the summary is rewritten from the file, no trial added.
    assert main([*argv, "--trials", "3"]) == 0
    assert "3 of 3 trials already in" in capsys.readouterr().out
    assert len(_lines(trials_file)) == 3

    # 4. Another configuration may not be mixed into the same directory.
    assert main(["evaluate", "--budget", "low", "--seed", "3", "--trials", "4", "--out", str(out)]) == 2
    assert "--out:" in capsys.readouterr().err

    # 5. The demo runs seed 4 alone in one world and gets the result it had in a batch of two.
    assert main(["trial", "--budget", "low", "--seed", "4", "--params", params]) == 0
    text = capsys.readouterr().out
    assert f"{trials[1]['angle_deg']:.1f} deg" in text
    assert "yaw turned" in text and ("dropped" in text)
    assert f"({ACTIONS_PER_TRIAL} actions)" in text
