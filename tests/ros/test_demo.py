"""``avo demo``: a whole task through the launched sim graph, from the command line.

One CSVTO iteration per solve, two particles and 0.3 s actions keep the run short; such
plans tip the screwdriver over, so the sequencer's drop abort is off (the demo still
reports the drop from the tilt it observed). Bad arguments are refused before anything
is launched.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.params import tiny_graph

pytestmark = pytest.mark.ros

TINY = tiny_graph()


def _avo(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "avo_core.cli", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture
def params(tmp_path: Path) -> str:
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY, encoding="utf-8")
    return str(p)


@pytest.mark.slow
def test_demo_runs_a_task_through_the_graph_and_shuts_down(params) -> None:
    r = _avo("demo", "--params", params, "--seed", "1")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout
    assert "graph up, state valid; starting the task" in out
    assert re.search(r"result\s+finished", out), out
    angle = float(re.search(r"angle difference to the goal\s+([-\d.]+) deg", out).group(1))
    yaw = float(re.search(r"yaw turned\s+([-\d.]+) deg of 90", out).group(1))
    assert 0.0 <= angle <= 180.0 and math.isfinite(yaw)  # (a fallen screwdriver may spin past 360)
    assert re.search(r"dropped\s+(yes|no)", out)
    m = re.search(r"planning per action\s+([\d.]+) s mean, ([\d.]+) s max \((\d+) actions\)", out)
    assert m and int(m.group(3)) == 25 and 0 < float(m.group(1)) <= float(m.group(2))
    assert "pregrasp -> regrasp -> turn" in out
    assert "\navo demo: graph stopped\n" in out
    # the default method is AVO, and the last line says how to run the others
    assert out.startswith("avo demo: AVO, "), out[:200]
    last = out.rstrip().splitlines()[-1]
    assert last.startswith("avo demo: that was AVO at the ") and "--method to (T.O.)" in last, last
    # one progress line per executed action
    assert len(re.findall(r"^  (pregrasp|regrasp|turn) step \d+: solve", out, flags=re.M)) == 25


# Sub-tasks of 2 actions: 1 + 2 + 2 actions, a few seconds of planning.
SHORT = (
    TINY
    + """\
task:
  sequence:
    - {name: pregrasp, mode: [0, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: regrasp, mode: [1, 0, 0], horizon: 2, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: turn, mode: [1, 1, 1], horizon: 2, goal: {roll: 0.0, pitch: 0.0, yaw_offset: -1.5708}}
"""
)


@pytest.mark.slow
def test_demo_single_vf_takes_its_value_function_from_the_service(tmp_path: Path) -> None:
    p = tmp_path / "short.yaml"
    p.write_text(SHORT, encoding="utf-8")
    r = _avo("demo", "--params", str(p), "--method", "single_vf", "--verbose")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert r.stdout.startswith("avo demo: Single VF, "), r.stdout[:200]
    # the planner evaluates its one member on the value server (ros.planner.value_source: service)
    assert "value term over /avo/value/evaluate" in r.stderr, r.stderr[-3000:]
    m = re.search(r"planning per action\s+([\d.]+) s mean, ([\d.]+) s max \((\d+) actions\)", r.stdout)
    assert m and int(m.group(3)) == 5, r.stdout
    # (a row only when some solves ran without J_V: the first queries may find the server not yet
    # discovered)
    warned = re.search(r"value-function warnings\s+(\d+)", r.stdout)
    assert warned is None or int(warned.group(1)) < 4, r.stdout


def test_demo_refuses_bad_arguments_before_launching(params, tmp_path: Path, capsys) -> None:
    from avo_core.cli import main

    assert main(["demo", "--params", params, "--budget", "enormous"]) == 2
    cap = capsys.readouterr()
    assert "unknown budget 'enormous'" in cap.err and "launching" not in cap.out
    assert main(["demo", "--params", params, "--method", "nope"]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert main(["demo", "--params", params, "--seed", "-1"]) == 2
    assert "the seed must be >= 0" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("ros:\n  planner: {no_such_key: 1}\n", encoding="utf-8")
    assert main(["demo", "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    # the error names the user's file, not the merged temporary copy the nodes read
    assert "no_such_key" in err and str(bad) in err and "avo_demo_" not in err, err
    assert main(["demo", "--params", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "missing.yaml") in err and "file not found" in err, err
