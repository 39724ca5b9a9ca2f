"""``avo report``: statistics, the paper-format table, box plots and the README section."""

from __future__ import annotations

import json

import imageio.v2 as imageio
import numpy as np
import pytest

from avo_core.cli import main
from avo_core.eval.paper import RESULTS, paper_result
from avo_core.eval.report import (
    DROP_GAPS_M,
    README_BEGIN,
    README_END,
    ReportError,
    angle_comparisons,
    bootstrap_interval,
    claim_verdict,
    drop_claims,
    dropped_at,
    load_evaluation,
    markdown_table,
    paired_change_interval,
    provenance,
    read_trials,
    threshold_table,
    trial_statistics,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _trials(method, budget, n, seed0, rng, drops, angle_mean, plan_mean):
    """n trial lines like ``avo evaluate`` writes: ``drops`` of them dropped (large angle)."""
    out = []
    dropped = np.zeros(n, dtype=bool)
    dropped[rng.choice(n, size=drops, replace=False)] = True
    for k in range(n):
        angle = float(rng.uniform(120, 175)) if dropped[k] else float(abs(rng.normal(angle_mean, 12.0)))
        yaw = float(rng.uniform(0, 20)) if dropped[k] else float(90.0 - angle * rng.uniform(0.7, 1.0))
        out.append(
            {
                "seed": seed0 + k,
                "method": method,
                "budget": budget,
                "angle_deg": angle,
                "yaw_turned_deg": yaw,
                "dropped": bool(dropped[k]),
                "max_tilt_rad": 0.6 if dropped[k] else 0.05,
                "final_fingertip_distance_m": [0.001, 0.002, 0.01, 0.0015],
                "plan_s": [float(v) for v in rng.normal(plan_mean, 0.05, size=25).clip(0.01)],
                "subtasks": [{"name": "turn", "start_yaw": 1.0, "end_euler": [0.0, 0.0, 0.2]}],
            }
        )
    return out


def _write_eval(directory, trials, batch=10, summary_extra=None):
    directory.mkdir(parents=True)
    with open(directory / "trials.jsonl", "w", encoding="utf-8") as fh:
        for t in trials:
            fh.write(json.dumps(t) + "\n")
    summary = {
        "method": trials[0]["method"],
        "budget": trials[0]["budget"],
        "seeds": [t["seed"] for t in trials],
        "complete": True,
        "trials_requested": len(trials),
        "batch": batch,
        "config_hash": "0123456789ab",
        "git_commit": "f" * 40,
        "git_dirty": False,
    }
    summary.update(summary_extra or {})
    (directory / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    return directory


@pytest.fixture
def evals(tmp_path):
    rng = np.random.default_rng(7)
    specs = {
        "to_high": ("to", "high", 50, 3, 38.0, 0.62),
        "to_low": ("to", "low", 50, 5, 47.0, 0.31),
        "avo_high": ("avo", "high", 50, 2, 24.0, 0.70),
    }
    out = {}
    for name, (method, budget, n, drops, angle, plan) in specs.items():
        trials = _trials(method, budget, n, 0, rng, drops, angle, plan)
        out[name] = (_write_eval(tmp_path / name, trials), trials)
    return out


def test_statistics_are_the_protocols_numbers(evals):
    d, trials = evals["to_high"]
    s = trial_statistics(trials)
    angles = [t["angle_deg"] for t in trials]
    assert s["trials"] == 50
    assert s["drop_rate"] == pytest.approx(3 / 50)
    assert s["median_angle_deg"] == pytest.approx(float(np.median(angles)))
    assert s["median_yaw_turned_deg"] == pytest.approx(
        float(np.median([t["yaw_turned_deg"] for t in trials]))
    )
    assert s["mean_plan_s_per_action"] == pytest.approx(float(np.mean([t["plan_s"] for t in trials])))
    assert load_evaluation(d).stats == s


def test_table_has_ours_and_the_papers_numbers_in_order(evals):
    table = markdown_table([load_evaluation(d) for d, _ in evals.values()])
    lines = table.splitlines()
    assert lines[0].startswith(
        "| Method | Budget | Trials | Drop rate [95 % CI] | Drop rate (paper) | Median angle difference"
    )
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    # Budgets high then low; within a budget AVO before T.O. (the paper's order). These trials
    # carry no link-penetration record: rows from the simulator before every link collided.
    assert [(r[0], r[1]) for r in rows] == [
        ("AVO (old sim)", "high"),
        ("T.O. (old sim)", "high"),
        ("T.O. (old sim)", "low"),
    ]
    by = {(r[0].removesuffix(" (old sim)"), r[1]): r for r in rows}
    for label, key in (("T.O.", "to_high"), ("T.O.", "to_low"), ("AVO", "avo_high")):
        _, trials = evals[key]
        s = trial_statistics(trials)
        row = by[(label, key.split("_")[1])]
        assert row[2] == "50"
        lo, hi = bootstrap_interval([float(t["dropped"]) for t in trials], np.mean)
        assert row[3] == f"{100 * s['drop_rate']:.1f} % [{100 * lo:.0f}, {100 * hi:.0f}]"
        lo, hi = bootstrap_interval([t["angle_deg"] for t in trials])
        assert lo < s["median_angle_deg"] < hi
        assert row[5] == f"{s['median_angle_deg']:.1f} [{lo:.1f}, {hi:.1f}]"
        assert row[6] == f"{s['median_yaw_turned_deg']:.1f}"
        assert row[7] == "—"  # no link record
        assert row[8] == f"{s['mean_plan_s_per_action']:.2f} (batch 10)"  # amortised, labelled so
    assert by[("T.O.", "high")][4] == "4.0 %" and by[("T.O.", "high")][9] == "4.74"
    assert by[("T.O.", "low")][4] == "8.0 %" and by[("T.O.", "low")][9] == "2.38"
    assert by[("AVO", "high")][4] == "4.0 %" and by[("AVO", "high")][9] == "5.07"


def test_bootstrap_interval_is_reproducible_and_narrows_with_more_trials():
    rng = np.random.default_rng(1)
    few, many = rng.normal(40.0, 10.0, 20), rng.normal(40.0, 10.0, 500)
    assert bootstrap_interval(few) == bootstrap_interval(few)
    lo_f, hi_f = bootstrap_interval(few)
    lo_m, hi_m = bootstrap_interval(many)
    assert lo_f < np.median(few) < hi_f and lo_m < np.median(many) < hi_m
    assert hi_m - lo_m < hi_f - lo_f
    assert bootstrap_interval([0.0] * 49 + [1.0], np.mean)[0] == 0.0  # one drop in 50: [0, 6 %]


def test_link_record_latency_and_the_drop_threshold_table(tmp_path):
    rng = np.random.default_rng(5)
    trials = _trials("to", "high", 10, 2000, rng, 1, 40.0, 0.5)
    for k, t in enumerate(trials):
        t["max_link_penetration_mm"] = 0.1 * k
        t["max_link_penetration_link"] = "link_7" if k else ""
        # ends 0.5, 1.5, 2.5, ... mm off the surface (middle tip), no tilt unless dropped
        t["final_fingertip_distance_m"] = [0.0, 0.0005 + 0.001 * k, 0.05, 0.0]
    e = load_evaluation(_write_eval(tmp_path / "to_high", trials, batch=1))
    row = [c.strip() for c in markdown_table([e]).splitlines()[2].strip("|").split("|")]
    assert row[0] == "T.O." and row[7] == "0.90"  # the deepest over the trials, mm
    assert row[8] == f"{e.stats['mean_plan_s_per_action']:.2f}"  # --batch 1: the latency, unlabelled
    tilted = sum(t["max_tilt_rad"] > 0.5 for t in trials)
    expected = [sum((t["max_tilt_rad"] > 0.5) or (t["final_fingertip_distance_m"][1] > g) for t in trials)
                for g in DROP_GAPS_M]  # fmt: skip
    assert expected[0] > expected[-1] >= tilted  # a stricter gap counts more drops
    cells = [c.strip() for c in threshold_table([e], 0.5).splitlines()[2].strip("|").split("|")][2:]
    assert cells == [f"{100 * n / 10:.1f} % ({n})" for n in expected]
    assert [dropped_at(t, 0.005, 0.5) for t in trials][:3] == [False, False, False]


def test_provenance_counts_the_configurations_run_on_the_final_seeds(evals, tmp_path):
    e = load_evaluation(evals["to_high"][0])
    assert "not recorded" in provenance([e])[0]
    ledger = tmp_path / "final_runs.jsonl"
    runs = [("to", "high", "aaa"), ("to", "high", "bbb"), ("to", "high", "aaa"), ("to", "low", "ccc")]
    ledger.write_text(
        "".join(json.dumps({"method": m, "budget": b, "config_hash": h}) + "\n" for m, b, h in runs)
    )
    assert "; 2 configurations of this method and budget run on the final seeds" in provenance([e])[0]
    low = load_evaluation(evals["to_low"][0])
    assert "; 1 configuration of this method and budget run on the final seeds" in provenance([low])[0]


def test_avo_is_compared_with_to_and_the_best_high_budget_baseline(evals, tmp_path):
    rng = np.random.default_rng(3)
    avo_low = _write_eval(tmp_path / "avo_low", _trials("avo", "low", 50, 0, rng, 1, 33.0, 0.35))
    # the ablation is better than T.O. here, yet it is no baseline
    svf = _write_eval(tmp_path / "svf_high", _trials("single_vf", "high", 50, 0, rng, 4, 20.0, 0.7))
    loaded = {k: load_evaluation(d) for k, (d, _) in evals.items()}
    loaded |= {"avo_low": load_evaluation(avo_low), "svf_high": load_evaluation(svf)}
    lines = angle_comparisons(list(loaded.values()))

    def expected(ours, theirs):
        a, b = (loaded[k].stats["median_angle_deg"] for k in (ours, theirs))
        per_seed = {t["seed"]: t["angle_deg"] for t in loaded[theirs].trials}
        lower = sum(t["angle_deg"] < per_seed[t["seed"]] for t in loaded[ours].trials)
        change = 100 * (1 - a / b)
        how = f"{change:.1f} % lower" if change >= 0 else f"{-change:.1f} % higher"
        lo, hi = paired_change_interval({t["seed"]: t["angle_deg"] for t in loaded[ours].trials}, per_seed)
        assert lo <= change <= hi
        ci = f"(reduction, 95 % CI over paired seeds: [{lo:.1f}, {hi:.1f}] %)"
        return f"{a:.1f} vs {b:.1f} deg, {how} {ci}; lower on {lower} of the 50 seeds"

    # T.O. high is both AVO high's same-budget baseline and the best high-budget one: one line
    assert len(lines) == 4, lines
    assert lines[0].startswith("- AVO (high) vs T.O. (high), the best high-budget baseline evaluated here: ")
    assert expected("avo_high", "to_high") in lines[0] and "Paper: 42.86 % closer" in lines[0]
    assert lines[1].startswith("- AVO (high) vs Single VF (high): ") and "Paper" not in lines[1]
    assert expected("avo_high", "svf_high") in lines[1] and "% higher" in lines[1]
    assert lines[2].startswith("- AVO (low) vs T.O. (low): ") and expected("avo_low", "to_low") in lines[2]
    assert "Paper: 22.58 %" in lines[2]
    assert lines[3].startswith("- AVO (low) vs T.O. (high), the best high-budget baseline evaluated here: ")
    assert expected("avo_low", "to_high") in lines[3] and "Paper: 14.29 %" in lines[3]
    assert "Paper: 42.86 % closer to the goal than the next best method, Diffusion+T.O. (high): " in lines[0]
    # no AVO row, nothing to compare
    assert angle_comparisons([loaded["to_high"], loaded["to_low"]]) == []


def test_a_claimed_reduction_is_judged_by_its_paired_interval():
    theirs = {k: 10.0 + k for k in range(40)}
    half = {k: 0.5 * v for k, v in theirs.items()}
    lo, hi = paired_change_interval(half, theirs)
    assert lo == pytest.approx(50.0) and hi == pytest.approx(50.0)  # every resample halves the median
    assert claim_verdict(42.86, lo, hi) == (
        "reproduced in direction (lower at 95 %), "
        "but not in size (the paper's 42.86 % is outside the interval)"
    )
    assert claim_verdict(50.0, 40.0, 60.0).endswith("and in size (the paper's figure is inside the interval)")
    rng = np.random.default_rng(0)
    noisy = {k: v * float(rng.uniform(0.8, 1.25)) for k, v in theirs.items()}
    lo, hi = paired_change_interval(noisy, theirs)
    assert (
        lo < 0 < hi and claim_verdict(22.58, lo, hi) == "not established here: the interval holds no change"
    )
    assert claim_verdict(10.0, -30.0, -5.0) == "not reproduced: higher here at 95 %"
    # only the seeds both ran are paired
    assert paired_change_interval({1: 5.0}, {2: 5.0}) != paired_change_interval({1: 5.0}, {1: 5.0})


def test_drop_rates_are_set_against_the_papers_with_their_intervals(tmp_path):
    rng = np.random.default_rng(2)
    trials = _trials("single_vf", "high", 50, 0, rng, 1, 30.0, 0.5)
    for k, t in enumerate(trials):
        t["max_link_penetration_mm"] = 0.0
        t["dropped"] = k < 2  # 4 %
    e = load_evaluation(_write_eval(tmp_path / "svf", trials))
    (line,) = drop_claims([e])
    assert line.startswith("- Single VF (high): paper 46.0 %, here 4.0 % [") and line.endswith(
        "differs (outside)."
    )
    for t in trials:
        t["dropped"] = t["seed"] < 20  # 40 %
    e = load_evaluation(_write_eval(tmp_path / "svf2", trials))
    assert drop_claims([e])[0].endswith("consistent (the paper's rate is inside the interval).")


def test_paper_data_matches_formulation():
    assert paper_result("single_vf", "high").drop_rate == pytest.approx(0.46)
    assert paper_result("to", "low").plan_s_per_action == pytest.approx(2.38)
    assert paper_result("hybrid", "low") is None
    sim = [r for r in RESULTS if r.setting == "simulation"]
    assert len(sim) == 8 and all(r.trials == 50 for r in sim)


def test_report_command_writes_markdown_plot_and_readme(evals, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    readme = tmp_path / "README.md"
    before, after = "# avo\n\n## Results\n\n", "\n\n## Licence\n\nMIT\n"
    readme.write_text(f"{before}{README_BEGIN}\nnone yet\n{README_END}{after}", encoding="utf-8")
    gif = evals["to_high"][0] / "trial_0.gif"
    imageio.mimsave(gif, [np.zeros((8, 8, 3), np.uint8)] * 2, duration=100)
    plot, md = tmp_path / "fig" / "angles.png", tmp_path / "results.md"
    dirs = [str(d) for d, _ in evals.values()]
    argv = ["report", *dirs, "--out", str(md), "--plot", str(plot), "--readme", str(readme)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| T.O. (old sim) | high | 50 |" in printed

    data = plot.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    img = imageio.imread(plot)
    assert img.ndim == 3 and img.shape[1] > img.shape[0] > 200  # two panels side by side
    assert img[..., :3].std() > 10  # not a blank image

    text = readme.read_text(encoding="utf-8")
    assert text.startswith(before + README_BEGIN) and text.endswith(README_END + after)
    assert "none yet" not in text and "| AVO (old sim) | high | 50 |" in text
    assert "(fig/angles.png)" in text  # linked relative to the README
    assert "(to_high/trial_0.gif)" in text and "seed 0" in text
    assert str(tmp_path) not in text  # paths shown relative to the working directory
    assert "Generated by `avo report to_high to_low avo_high --out results.md --plot fig/angles.png" in text
    assert "(fig/angles.png)" in md.read_text(encoding="utf-8")
    # Regenerating gives the same README (nothing accumulates between the markers).
    assert main(argv) == 0
    assert readme.read_text(encoding="utf-8") == text


def test_readme_without_markers_is_refused_untouched(evals, tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("# avo\n\n## Results\n", encoding="utf-8")
    md, plot = tmp_path / "results.md", tmp_path / "angles.png"
    md.write_text("an earlier table\n", encoding="utf-8")
    argv = ["report", str(evals["to_low"][0]), "--readme", str(readme), "--out", str(md), "--plot", str(plot)]
    assert main(argv) == 2
    assert README_BEGIN in capsys.readouterr().err
    assert readme.read_text(encoding="utf-8") == "# avo\n\n## Results\n"
    # refused before anything else was written
    assert md.read_text(encoding="utf-8") == "an earlier table\n" and not plot.exists()


def test_bad_inputs_are_refused(evals, tmp_path, capsys):
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "nowhere does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "no trials.jsonl" in capsys.readouterr().err
    d = evals["to_low"][0]
    assert main(["report", str(d), str(d)]) == 2
    assert "two evaluations of method 'to' with budget 'low'" in capsys.readouterr().err
    assert main(["report", str(d), "--plot", str(tmp_path / "p.jpg")]) == 2
    assert ".png" in capsys.readouterr().err
    with open(d / "trials.jsonl", "a", encoding="utf-8") as fh:
        fh.write("{not json}\n")
    with pytest.raises(ReportError, match=r"trials.jsonl:51: not valid JSON"):
        load_evaluation(d)


@pytest.mark.parametrize(
    ("field", "value", "said"),
    [
        ("angle_deg", "abc", "'angle_deg' must be a number, got 'abc'"),
        ("seed", "x", "'seed' must be an integer >= 0"),
        ("dropped", 0, "'dropped' must be true or false"),
        ("plan_s", [0.1, "slow"], "'plan_s' must be a list of seconds per action"),
    ],
)
def test_trials_with_fields_of_the_wrong_type_are_named(evals, field, value, said):
    d = evals["to_low"][0]
    lines = (d / "trials.jsonl").read_text(encoding="utf-8").splitlines()
    first = json.loads(lines[0])
    first[field] = value
    (d / "trials.jsonl").write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n", encoding="utf-8")
    with pytest.raises(ReportError, match=r"trials.jsonl:1: ") as info:
        load_evaluation(d)
    assert said in str(info.value)


def test_a_summary_with_bad_seeds_or_bytes_is_named(evals):
    d = evals["to_low"][0]
    summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
    (d / "summary.json").write_text(json.dumps({**summary, "seeds": ["x"]}), encoding="utf-8")
    with pytest.raises(ReportError, match="'seeds' must be a list of integers"):
        load_evaluation(d)
    (d / "summary.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(ReportError, match="summary.json: not UTF-8 text"):
        load_evaluation(d)


def test_cut_off_last_line_is_ignored_and_summary_selects_seeds(tmp_path):
    rng = np.random.default_rng(3)
    trials = _trials("to", "high", 6, 10, rng, 1, 30.0, 0.5)
    d = _write_eval(tmp_path / "e", trials[:5], summary_extra={"seeds": [10, 11, 12]})
    with open(d / "trials.jsonl", "a", encoding="utf-8") as fh:
        fh.write(json.dumps(trials[5])[:40])  # an interrupted write
    read, valid = read_trials(d / "trials.jsonl")
    assert [t["seed"] for t in read] == [10, 11, 12, 13, 14]
    assert valid == len((d / "trials.jsonl").read_bytes()) - 40
    e = load_evaluation(d)
    assert [t["seed"] for t in e.trials] == [10, 11, 12]
    assert e.stats["median_angle_deg"] == pytest.approx(
        float(np.median([t["angle_deg"] for t in trials[:3]]))
    )


def test_rows_from_the_old_simulator_are_never_compared_with_new_ones(evals, tmp_path):
    rng = np.random.default_rng(9)
    new_to = _trials("to", "high", 50, 0, rng, 2, 40.0, 0.6)
    for t in new_to:
        t["max_link_penetration_mm"], t["max_link_penetration_link"] = 0.2, "link_7"
    new = load_evaluation(_write_eval(tmp_path / "new_to_high", new_to))
    old_avo = load_evaluation(evals["avo_high"][0])  # no link record: the old simulator
    assert angle_comparisons([old_avo, new]) == []
    assert len(angle_comparisons([old_avo, load_evaluation(evals["to_high"][0])])) == 1


def test_report_params_set_the_drop_tables_tilt(evals, tmp_path, capsys):
    params = tmp_path / "p.yaml"
    params.write_text("sim:\n  drop:\n    max_tilt: 0.04\n", encoding="utf-8")  # every trial tilts 0.05+
    d = str(evals["to_low"][0])
    assert main(["report", d, "--params", str(params)]) == 0
    out = capsys.readouterr().out
    assert "a tilt past 0.04 rad counts" in out and "100.0 % (50) | 100.0 % (50)" in out
    assert any(
        line.startswith("Generated by `avo report") and "--params" in line for line in out.splitlines()
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim:\n  drop:\n    max_tilt: tall\n", encoding="utf-8")
    assert main(["report", d, "--params", str(bad)]) == 2
    assert "--params" in capsys.readouterr().err
