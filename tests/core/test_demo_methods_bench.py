"""bench/demo_methods.py: its summary, README table and refusals (the graph runs are its own job)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("demo_methods", ROOT / "bench" / "demo_methods.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(method: str, seed: int, angle_deg: float, finished: bool, solve: list[float], wall: float):
    return {
        "method": method,
        "budget": "low",
        "seed": seed,
        "finished": finished,
        "detail": "turn done" if finished else "screwdriver dropped",
        "dropped": not finished,
        "actions": len(solve),
        "solve_s": solve,
        "wall_s": wall,
        "angle_rad": math.radians(angle_deg),
        "load_average_1min": 2.0,
    }


def test_the_summary_and_table_count_every_task_of_a_method():
    dm = _module()
    runs = [
        _run("to", 2000, 60.0, True, [1.0, 3.0], 5.0),
        _run("to", 2001, 20.0, False, [2.0], 3.0),
        _run("hybrid", 2000, 45.0, True, [0.5, 0.5, 2.0], 6.0),
        {"method": "hybrid", "budget": "low", "seed": 2001, "error": "no valid state"},
    ]
    result = dm._result(runs, [2000, 2001], partial=False)
    to, hybrid = result["summary"]["to"], result["summary"]["hybrid"]
    assert (to["tasks"], to["finished"], to["dropped"], to["errors"]) == (2, 1, 1, 0)
    assert to["angle_deg_median"] == pytest.approx(40.0) and to["angle_deg"] == [60.0, 20.0]
    assert to["solve_s_mean"] == pytest.approx(2.0) and to["solve_s_max"] == pytest.approx(3.0)
    assert to["wall_s_per_action"] == pytest.approx(8.0 / 3)
    assert (hybrid["tasks"], hybrid["errors"], hybrid["finished"]) == (2, 1, 1)
    table = dm.readme_table(result, ["--seeds", "2000", "2001"])
    assert "`bench/demo_methods.py --seeds 2000 2001`" in table
    assert "| T.O. | low | 2 | 1 | 1 | 60.0, 20.0 | 40.0 | 2.00 / 3.00 | 2.67 |" in table
    assert "| Hybrid | low | 2 (1 could not run) | 1 | 0 | 45.0 | 45.0 | 1.00 / 2.00 | 2.00 |" in table


def test_a_saved_run_is_rendered_into_the_readme_markers(tmp_path):
    dm = _module()
    saved = tmp_path / "runs.json"
    saved.write_text(json.dumps(dm._result([_run("avo", 2000, 30.0, True, [1.0], 2.0)], [2000], False)))
    readme = tmp_path / "README.md"
    readme.write_text("before\n<!-- demo_methods:begin -->\nold\n<!-- demo_methods:end -->\nafter\n")
    assert dm.main(["--from", str(saved), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and "| AVO | low | 1 | 1 | 0 | 30.0 | 30.0 |" in text
    assert text.startswith("before\n") and text.endswith("after\n")


def test_final_seeds_and_a_readme_without_markers_are_refused(tmp_path, capsys):
    dm = _module()
    with pytest.raises(SystemExit):
        dm.main(["--seeds", "2000", "7"])
    assert "[7] are final seeds" in capsys.readouterr().err
    readme = tmp_path / "README.md"
    readme.write_text("no markers here\n")
    with pytest.raises(SystemExit):
        dm.main(["--readme", str(readme)])
    assert "demo_methods:begin" in capsys.readouterr().err


def test_from_needs_a_readme_and_a_readable_run(tmp_path, capsys):
    dm = _module()
    with pytest.raises(SystemExit):
        dm.main(["--from", str(tmp_path / "runs.json")])
    assert "give --readme README.md" in capsys.readouterr().err
    readme = tmp_path / "README.md"
    readme.write_text("<!-- demo_methods:begin -->\n<!-- demo_methods:end -->\n")
    broken = tmp_path / "broken.json"
    broken.write_text("[1, 2")
    with pytest.raises(SystemExit):
        dm.main(["--from", str(broken), "--readme", str(readme)])
    assert f"--from {broken}: cannot read a saved run" in capsys.readouterr().err
    broken.write_text("[1, 2]")
    with pytest.raises(SystemExit):
        dm.main(["--from", str(broken), "--readme", str(readme)])
    assert "not a saved run (a JSON object), got list" in capsys.readouterr().err
