"""``avo protocol``: a plan's rows tuned on tuning seeds, each best cell run once on the final
seeds, the report over them; and plans that would tune methods unequally, refused.

The planner is ``tests.params.tiny`` (one CSVTO iteration per solve, two particles, horizons cut
to 2 / 2 / 3, 0.25 s actions) and the final seeds are cut to one, so the whole protocol of two
rows of two cells runs in seconds through the real runner and pybullet worlds.
"""

from __future__ import annotations

import json

import pytest
import yaml

from avo_core.cli import main
from avo_core.config import load_config
from tests.params import tiny

TINY = tiny(
    budgets=("low", "high"),
    horizons=(2, 2, 3),
    extra={
        "sim": {"action_duration": 0.25},
        "runner": {"protocol": {"final_seeds": {"first": 0, "count": 1}}},
    },
)

PLAN = {
    "tuning": {"seed": 2000, "trials": 1, "batch": None},
    "final": {"batch": 1},
    "rows": [
        {"method": "to", "budget": "high", "grid": {"task.costs.dq": [10, 3]}},
        {"method": "to", "budget": "low", "grid": {"task.costs.goal_final": [10, 30]}},
    ],
}


def _write(path, doc):
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


@pytest.fixture
def params(tmp_path):
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY, encoding="utf-8")
    return p


def test_the_protocol_tunes_each_row_runs_its_best_cell_once_on_the_final_seeds_and_reports(
    tmp_path, params, capsys
):
    plan = _write(tmp_path / "plan.yaml", PLAN)
    out = tmp_path / "table"
    argv = ["protocol", str(plan), "--out", str(out), "--params", str(params)]
    # the final stage before the tune stage is refused, naming the command that tunes
    assert main([*argv, "--stage", "final"]) == 2
    assert f"--out {out} --stage tune" in capsys.readouterr().err
    assert main(argv) == 0
    said = capsys.readouterr().out
    record = json.loads((out / "protocol.json").read_text())
    for name, key in (("to_high", "task.costs.dq"), ("to_low", "task.costs.goal_final")):
        tuning = record["tuning"][name]
        grid = json.loads((out / "tuning" / name / "grid.json").read_text())
        assert tuning["cells"] == 2 and tuning["tuning_trials"] == 2 and len(grid["cells"]) == 2
        assert grid["seeds"] == [2000]  # tuning seeds only
        best = grid["cells"][0]
        assert tuning["best"]["values"] == best["values"]
        # the tuned parameter file is the base settings with the best cell's value, and loads
        tuned = load_config(out / "tuned" / f"{name}.yaml")
        section, leaf = key.split(".")[1:]
        assert tuned["task"][section][leaf] == best["values"][key]
        assert tuned["solver"]["num_particles"] == 2  # the base --params file's settings carried over
        final = json.loads((out / "final" / name / "summary.json").read_text())
        assert final["trials"] == 1 and final["seeds"] == [0] and final["complete"]
        assert record["final"][name]["config_hash"] == final["config_hash"]
        assert f"avo protocol: {name}: best of 2 cells x 1 seeds" in said
    ledger = [json.loads(line) for line in (out / "final" / "final_runs.jsonl").read_text().splitlines()]
    assert sorted(r["dir"] for r in ledger) == ["to_high", "to_low"]
    table = (out / "table.md").read_text()
    assert "| T.O. | high | 1 |" in table and "| T.O. | low | 1 |" in table
    assert (out / "angles.png").stat().st_size > 0
    # rerunning resumes: nothing is run again and the ledger records each configuration once
    capsys.readouterr()
    assert main(argv) == 0
    assert "100%" in capsys.readouterr().err  # the bar starts at what the directory already holds
    again = [json.loads(line) for line in (out / "final" / "final_runs.jsonl").read_text().splitlines()]
    assert again == ledger
    # a plan changed after tuning: its final stage is refused until its rows are tuned again
    rows = [PLAN["rows"][0], {"method": "to", "budget": "low", "grid": {"task.costs.goal_final": [10, 20]}}]
    changed = _write(tmp_path / "changed.yaml", {**PLAN, "rows": rows})
    assert main(["protocol", str(changed), *argv[2:], "--stage", "final"]) == 2
    assert "tuned on another grid or other seeds than" in capsys.readouterr().err
    # a tuned file that is not the configuration its final run used: the final seeds run once per
    # configuration, so the final stage, the report and a re-tune over it are all refused
    tuned_file = out / "tuned" / "to_high.yaml"
    tuned_file.write_text(tuned_file.read_text() + "sim:\n  action_duration: 0.3\n", encoding="utf-8")
    assert main([*argv, "--stage", "final"]) == 2
    assert "holds trials of method 'to', budget 'high', config" in capsys.readouterr().err
    assert main([*argv, "--stage", "report"]) == 2
    assert "the table reports the tuned configurations only" in capsys.readouterr().err
    assert main([*argv, "--stage", "tune"]) == 2
    assert "another configuration than the one its final run used" in capsys.readouterr().err


def _trials(path):
    return sorted(
        (t["seed"], t["angle_deg"], t["dropped"])
        for t in map(json.loads, (path / "trials.jsonl").read_text().splitlines())
    )


def test_workers_run_the_cells_and_the_final_rows_in_processes_with_the_in_process_results(
    tmp_path, params, capsys
):
    import shutil

    plan = _write(tmp_path / "plan.yaml", PLAN)
    one, two = tmp_path / "one", tmp_path / "two"
    base = ["protocol", str(plan), "--params", str(params)]
    assert main([*base, "--out", str(one), "--stage", "tune"]) == 0
    assert main([*base, "--out", str(one), "--stage", "final"]) == 0
    assert main([*base, "--out", str(two), "--workers", "2"]) == 0
    for name, cells in (("to_high", ("dq_10", "dq_3")), ("to_low", ("goal_final_10", "goal_final_30"))):
        assert (two / "tuned" / f"{name}.yaml").read_text() == (one / "tuned" / f"{name}.yaml").read_text()
        for cell in cells:
            assert _trials(two / "tuning" / name / cell) == _trials(one / "tuning" / name / cell)
        assert _trials(two / "final" / name) == _trials(one / "final" / name)
    ledger = [json.loads(line) for line in (two / "final" / "final_runs.jsonl").read_text().splitlines()]
    assert sorted(r["dir"] for r in ledger) == ["to_high", "to_low"]  # one line per row, none lost
    assert "| T.O. | high | 1 |" in (two / "table.md").read_text()
    capsys.readouterr()
    # a worker's failure stops the stage and names the evaluation: a cell directory holding another
    # configuration's trials (here a T.O. low-budget cell's) is refused by the worker that takes it
    three = tmp_path / "three"
    shutil.copytree(one / "tuning" / "to_low" / "goal_final_10", three / "tuning" / "to_high" / "dq_10")
    assert main([*base, "--out", str(three), "--workers", "2", "--stage", "tune"]) == 2
    err = capsys.readouterr().err
    assert str(three / "tuning" / "to_high" / "dq_10") in err and "holds trials of method 'to'" in err
    assert not (three / "tuned").exists() or not list((three / "tuned").iterdir())


def test_a_worker_count_below_one_is_refused(tmp_path, params, capsys):
    plan = _write(tmp_path / "plan.yaml", PLAN)
    with pytest.raises(SystemExit):
        main(["protocol", str(plan), "--out", str(tmp_path / "t"), "--workers", "0"])
    assert "--workers: expected a whole number of processes >= 1, got '0'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (
            {
                "rows": [
                    *PLAN["rows"][:1],
                    {"method": "to", "budget": "low", "grid": {"task.costs.dq": [1, 2, 3]}},
                ]
            },
            "the rows' grids differ in size (to_high 2, to_low 3 cells), so the methods would be tuned with "
            "unequal effort",
        ),
        ({"tuning": {"seed": 10, "trials": 1}}, "tuning.seed 10: tuning runs only on tuning seeds >= 2000"),
        ({"tuning": {"seed": 2000, "trials": 0}}, "tuning.trials: expected a whole number >= 1, got 0"),
        (
            {"rows": [{"method": "nope", "budget": "high", "grid": {"task.costs.dq": [1]}}]},
            "unknown method 'nope'",
        ),
        (
            {"rows": [{"method": "to", "budget": "medium", "grid": {"task.costs.dq": [1]}}]},
            "unknown budget 'medium'",
        ),
        (
            {"rows": [{"method": "to", "budget": "high", "grid": {"task.costs.nope": [1]}}]},
            "'task.costs.nope' is not a setting",
        ),
        ({"rows": [PLAN["rows"][0], PLAN["rows"][0]]}, "a second row for method 'to' at budget 'high'"),
        ({"rows": [{"method": "to", "budget": "high"}]}, "rows[0]: missing 'grid'"),
        ({"extra": 1}, "unknown key 'extra'"),
        (
            {
                "rows": [
                    {"method": "to", "budget": "high", "grid": {"runner.protocol.final_seeds.count": [5, 6]}}
                ]
            },
            "the protocol fixes runner.protocol.* for every row",
        ),
        (
            {
                "rows": [
                    {"method": "to", "budget": "high", "grid": {"solver.budgets.high.turn.online": [5, 6]}}
                ]
            },
            "the protocol fixes solver.budgets.* for every row",
        ),
        (
            {"rows": [{"method": "to", "budget": "high", "grid": {"value.modes.turn.alpha": [1, 2]}}]},
            "method 'to' does not read the value section",
        ),
        (
            {
                "rows": [
                    {"method": "avo", "budget": "high", "grid": {"diffusion.contact_cost.weight": [1, 2]}}
                ]
            },
            "method 'avo' does not read the diffusion section",
        ),
        (
            {"rows": [{"method": "to", "budget": "high", "grid": {"solver.num_particles": [0, 2]}}]},
            "the grid's cell {'solver.num_particles': 0.0} is not a valid configuration",
        ),
        (
            {"rows": [{"method": "to", "budget": "high", "grid": {"task.costs.dq": ["x"]}}]},
            "rows[0]: grid.task.costs.dq: expected comma-separated numbers, got 'x'",
        ),
    ],
)
def test_a_plan_that_cannot_run_as_written_is_refused_before_any_work(
    tmp_path, params, capsys, change, expected
):
    plan = _write(tmp_path / "plan.yaml", {**PLAN, **change})
    out = tmp_path / "table"
    assert main(["protocol", str(plan), "--out", str(out), "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert expected in err and str(plan) in err
    assert not out.exists()


def test_the_shipped_plan_tunes_every_row_of_the_papers_table_with_equal_effort():
    from pathlib import Path

    from sim_bridge.protocol import load_plan

    plan = load_plan(Path(__file__).resolve().parents[2] / "results" / "protocol.yaml", load_config())
    rows = {(r.method, r.budget) for r in plan.rows}
    high = {"avo", "to", "diffusion_to", "diffusion_to_contact", "hybrid", "single_vf"}
    assert rows == {(m, "high") for m in high} | {("avo", "low"), ("to", "low")}
    assert len({r.cells for r in plan.rows}) == 1 and plan.tuning_seeds[0] >= 2000
    # tuned on starts outside the collection the models learn from, not only outside the final seeds
    from avo_core.data.dataset import read_manifest

    collected = read_manifest(Path(__file__).resolve().parents[2] / "data" / "screwdriver_10k")
    assert plan.tuning_seeds[0] >= collected["seed"] + collected["trials"]
