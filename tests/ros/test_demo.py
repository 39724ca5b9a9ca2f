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

pytestmark = pytest.mark.ros

TINY = """\
solver:
  num_particles: 2
  budgets:
    low:
      pregrasp: {first: 1, online: 0}
      regrasp: {first: 1, online: 1}
      turn: {first: 1, online: 1}
ros:
  planner: {action_duration_s: 0.3}
  sequencer: {abort_on_drop: false, invalid_grace_s: 5.0}
"""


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
