"""``avo evaluate`` killed with SIGKILL mid-run, then resumed: the files equal an uninterrupted
run's (nothing lost, nothing duplicated, the lines written before the kill untouched). The same
for ``avo collect`` is in test_collect.py (it reuses that module's collected dataset).

A SIGKILL gives the process no chance to clean up: whatever it was writing when it died is torn
or left as a temporary file. Horizons of 2 / 1 / 2 knots and one CSVTO iteration per solve make a
trial well under a second. Timing fields (seconds of wall clock) differ between any two runs and are
left out of the comparison; every other byte of a trial line, and every array of a shard, must match.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from avo_core.cli import main
from tests.params import tiny

pytestmark = pytest.mark.slow

TINY = tiny(budgets=("collect", "low"), horizons=(2, 1, 2), extra={"sim": {"action_duration": 0.25}})
TIMING_KEYS = {"plan_s", "batch_wall_s", "wall_s"}  # wall-clock seconds: never equal between runs


@pytest.fixture
def params(tmp_path: Path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY, encoding="utf-8")
    return p


def kill_when(argv: list[str], ready, what: str, timeout: float = 240.0) -> None:
    """Run ``avo ARGV`` as a process and SIGKILL it once ``ready()`` holds (it must still run)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, f"it ended before {what}: {proc.communicate()[1]}"
            assert time.monotonic() < deadline, f"no {what} within {timeout} s"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL


def _untimed(line: str) -> str:
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k not in TIMING_KEYS}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value

    return json.dumps(strip(json.loads(line)), sort_keys=True)


def test_evaluate_killed_mid_batch_resumes_to_the_uninterrupted_lines(tmp_path: Path, params: Path) -> None:
    common = ["evaluate", "--method", "to", "--budget", "low", "--seed", "2000", "--trials", "2"]
    common += ["--batch", "1", "--params", str(params)]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main([*common, "--out", str(whole)]) == 0
    trials = cut / "trials.jsonl"
    # killed while the second trial runs: its first line is written, the second not yet
    kill_when(
        [*common, "--out", str(cut)],
        lambda: trials.exists() and trials.read_bytes().count(b"\n") >= 1,
        "first trial line",
    )
    before = trials.read_bytes()
    assert before.count(b"\n") < 2, "the kill came after the last trial: not mid-run"
    assert main([*common, "--out", str(cut)]) == 0
    after = trials.read_bytes()
    assert after.startswith(before)  # nothing rewritten
    a, b = whole.joinpath("trials.jsonl").read_text().splitlines(), after.decode().splitlines()
    assert [json.loads(x)["seed"] for x in b] == [2000, 2001]  # none lost, none twice
    assert [_untimed(x) for x in b] == [_untimed(x) for x in a]
    for line in a:
        actions = json.loads(line)["actions_file"]
        np.testing.assert_array_equal(np.load(whole / actions), np.load(cut / actions))
    summary = json.loads((cut / "summary.json").read_text())
    assert summary["complete"] is True and summary["trials"] == 2
