"""``avo report``: the paper's results table and box plots from evaluation directories.

An evaluation directory (written by ``avo evaluate``) holds ``trials.jsonl``, one JSON object
per trial, and ``summary.json``. The report recomputes every statistic from the trials (the
summary names the seeds that belong to the evaluation and its provenance), prints a markdown
table in the paper's format with the paper's numbers beside ours
(:mod:`avo_core.eval.paper`), draws box plots of the angle difference per method, one panel
per budget, and can rewrite the marked results section of a README in place, so published
results are always generated, never typed.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avo_core.eval.paper import (
    BASELINES,
    BUDGET_ORDER,
    METHOD_LABELS,
    angle_claim,
    method_label,
    paper_result,
)

TRIALS_FILE = "trials.jsonl"
SUMMARY_FILE = "summary.json"
README_BEGIN = "<!-- results:begin -->"
README_END = "<!-- results:end -->"

# Keys every trial line must have for the statistics.
_TRIAL_KEYS = ("seed", "angle_deg", "yaw_turned_deg", "dropped", "plan_s")


class ReportError(ValueError):
    """An evaluation directory or a report target is missing or malformed."""


def read_trials(path: str | Path) -> tuple[list[dict[str, Any]], int]:
    """The trials of a ``trials.jsonl`` file and the byte length of its complete lines.

    An unterminated last line (a write cut off by an interrupt) is left out; a complete line
    that is not a JSON object with the trial keys is an error naming the file and line.
    """
    path = Path(path)
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1  # complete lines only
    trials: list[dict[str, Any]] = []
    for number, raw in enumerate(data[:end].splitlines(), start=1):
        if not raw.strip():
            continue
        try:
            trial = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ReportError(f"{path}:{number}: not valid JSON ({exc})") from None
        except UnicodeDecodeError:
            raise ReportError(f"{path}:{number}: not UTF-8 text") from None
        if not isinstance(trial, dict):
            raise ReportError(f"{path}:{number}: expected a JSON object per line")
        missing = [k for k in _TRIAL_KEYS if k not in trial]
        if missing:
            raise ReportError(f"{path}:{number}: trial lacks {', '.join(missing)}")
        bad = _bad_trial_field(trial)
        if bad:
            raise ReportError(f"{path}:{number}: {bad}")
        trials.append(trial)
    return trials, end


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bad_trial_field(trial: Mapping[str, Any]) -> str | None:
    """What is wrong with a trial's protocol fields (their JSON types), or None."""
    if not (isinstance(trial["seed"], int) and not isinstance(trial["seed"], bool) and trial["seed"] >= 0):
        return f"'seed' must be an integer >= 0, got {trial['seed']!r}"
    for key in ("angle_deg", "yaw_turned_deg"):
        if not _is_number(trial[key]):
            return f"'{key}' must be a number, got {trial[key]!r}"
    if not isinstance(trial["dropped"], bool):
        return f"'dropped' must be true or false, got {trial['dropped']!r}"
    plan = trial["plan_s"]
    if not (isinstance(plan, list) and all(_is_number(v) for v in plan)):
        return f"'plan_s' must be a list of seconds per action, got {plan!r}"
    return None


def trial_statistics(trials: Sequence[Mapping[str, Any]]) -> dict[str, float | int]:
    """The evaluation protocol's numbers over trials (docs/FORMULATION.md section 9).

    median_angle_deg, median_yaw_turned_deg: medians over trials; drop_rate: fraction dropped;
    mean_plan_s_per_action: mean over every executed action of every trial.
    """
    if not trials:
        raise ReportError("no trials to summarise")
    angle = np.array([float(t["angle_deg"]) for t in trials])
    yaw = np.array([float(t["yaw_turned_deg"]) for t in trials])
    dropped = np.array([bool(t["dropped"]) for t in trials])
    plan = np.concatenate([np.asarray(t["plan_s"], dtype=float).reshape(-1) for t in trials])
    return {
        "trials": len(trials),
        "median_angle_deg": float(np.median(angle)),
        "drop_rate": float(dropped.mean()),
        "mean_plan_s_per_action": float(plan.mean()) if plan.size else math.nan,
        "median_yaw_turned_deg": float(np.median(yaw)),
    }


@dataclass
class Evaluation:
    """One evaluation directory: its method, budget, trials (the summary's seeds) and summary."""

    path: Path
    method: str
    budget: str
    trials: list[dict[str, Any]]
    summary: dict[str, Any]

    @property
    def stats(self) -> dict[str, float | int]:
        return trial_statistics(self.trials)

    @property
    def complete(self) -> bool:
        return bool(self.summary.get("complete", True))

    def gifs(self) -> list[Path]:
        return sorted(self.path.glob("trial_*.gif"))


def load_evaluation(directory: str | Path) -> Evaluation:
    """Read an evaluation directory; with a ``summary.json`` only the trials of its seeds count."""
    directory = Path(directory)
    trials_path = directory / TRIALS_FILE
    if not directory.exists():
        raise ReportError(f"{directory} does not exist; give 'avo evaluate --out' directories")
    if not trials_path.is_file():
        raise ReportError(f"{directory}: no {TRIALS_FILE}; is this an 'avo evaluate --out' directory?")
    trials, _ = read_trials(trials_path)
    summary: dict[str, Any] = {}
    summary_path = directory / SUMMARY_FILE
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ReportError(f"{summary_path}: not valid JSON ({exc})") from None
        except UnicodeDecodeError:
            raise ReportError(f"{summary_path}: not UTF-8 text") from None
        if not isinstance(summary, dict):
            raise ReportError(f"{summary_path}: expected a JSON object")
        seeds = summary.get("seeds", [])
        if not (
            isinstance(seeds, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
        ):
            raise ReportError(f"{summary_path}: 'seeds' must be a list of integers, got {seeds!r}"[:300])
    if "seeds" in summary:
        by_seed = {int(t["seed"]): t for t in trials}
        lacking = [s for s in summary["seeds"] if int(s) not in by_seed and summary.get("complete", True)]
        if lacking:
            raise ReportError(f"{directory}: {SUMMARY_FILE} names seeds with no trial: {lacking[:10]}")
        trials = [by_seed[int(s)] for s in summary["seeds"] if int(s) in by_seed]
    if not trials:
        raise ReportError(f"{trials_path}: no finished trials")
    method = summary.get("method") or _only(trials, "method", trials_path)
    budget = summary.get("budget") or _only(trials, "budget", trials_path)
    return Evaluation(directory, str(method), str(budget), trials, summary)


def _only(trials: Sequence[Mapping[str, Any]], key: str, path: Path) -> str:
    values = {str(t.get(key)) for t in trials}
    if len(values) != 1 or "None" in values:
        raise ReportError(f"{path}: trials disagree on (or lack) '{key}': {sorted(values)}")
    return values.pop()


def _budget_rank(budget: str) -> tuple[int, str]:
    return (BUDGET_ORDER.index(budget) if budget in BUDGET_ORDER else len(BUDGET_ORDER), budget)


def _method_rank(method: str) -> tuple[int, str]:
    order = list(METHOD_LABELS)
    return (order.index(method) if method in order else len(order), method)


def ordered(evaluations: Sequence[Evaluation]) -> list[Evaluation]:
    """Budgets in the paper's order (high, low, others), methods in the paper's order within a budget.

    Two evaluations of the same method and budget are refused: the table would be ambiguous.
    """
    seen: dict[tuple[str, str], Path] = {}
    for e in evaluations:
        key = (e.method, e.budget)
        if key in seen:
            raise ReportError(
                f"two evaluations of method '{e.method}' with budget '{e.budget}': {seen[key]} and {e.path}; "
                "pass one of them"
            )
        seen[key] = e.path
    return sorted(evaluations, key=lambda e: (_budget_rank(e.budget), _method_rank(e.method)))


def _pct(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{100.0 * x:.1f} %"


def _num(x: float | None, digits: int) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


# Bootstrap of the report's intervals: resamples and the generator's seed (fixed, so a report
# is reproducible from its trials).
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
# End-of-task gaps (m) of the drop-threshold table: a grasp tip farther than this from the
# surface at the end counts as a drop (the protocol's own threshold is sim.drop.max_fingertip_distance).
DROP_GAPS_M: tuple[float, ...] = (0.001, 0.002, 0.003, 0.005)
# The grasp fingers' entries of a trial's final_fingertip_distance_m (index, middle, ring, thumb).
_GRASP_TIPS = (0, 1, 3)


def bootstrap_interval(
    values: Sequence[float] | Sequence[tuple[float, float]], statistic: Any = np.median, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic`` over ``values`` (BOOTSTRAP_RESAMPLES, fixed
    seed); rows of 2-D ``values`` (paired observations) are resampled together."""
    x = np.asarray(values, dtype=float)
    if len(x) == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    draws = statistic(x[rng.integers(0, len(x), (BOOTSTRAP_RESAMPLES, len(x)))], axis=1)
    tail = 50.0 * (1.0 - level)
    lo, hi = np.nanpercentile(draws, [tail, 100.0 - tail])
    return float(lo), float(hi)


def dropped_at(trial: Mapping[str, Any], gap: float, tilt_limit: float) -> bool:
    """Whether a trial counts as dropped with end gap ``gap`` (m): it tilted past ``tilt_limit``
    (rad) at some point, or a grasp tip ended farther than ``gap`` from the surface."""
    tips = trial.get("final_fingertip_distance_m")
    if not (isinstance(tips, list) and len(tips) == 4 and all(_is_number(v) for v in tips)):
        raise ReportError(f"trial {trial.get('seed')}: no final_fingertip_distance_m (4 numbers)")
    tilt = trial.get("max_tilt_rad")
    if not isinstance(tilt, (int, float)) or isinstance(tilt, bool):
        raise ReportError(f"trial {trial.get('seed')}: no max_tilt_rad")
    return bool(float(tilt) > tilt_limit or max(float(tips[i]) for i in _GRASP_TIPS) > gap)


def link_penetration_mm(e: Evaluation) -> float | None:
    """The deepest non-tip link penetration over the evaluation's trials (mm), or None for trials
    from the simulator before every link collided (they have no such record)."""
    depths = [t.get("max_link_penetration_mm") for t in e.trials]
    if any(not _is_number(d) for d in depths):
        return None
    return max(float(d) for d in depths)  # type: ignore[arg-type]


def _planning(e: Evaluation, s: Mapping[str, Any]) -> str:
    batch = e.summary.get("batch")
    value = _num(float(s["mean_plan_s_per_action"]), 2)
    return value if batch == 1 else f"{value} (batch {batch if batch is not None else '?'})"


def _interval(lo: float, hi: float, digits: int, pct: bool = False) -> str:
    if pct:
        return f"[{100.0 * lo:.0f}, {100.0 * hi:.0f}]"
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown_table(evaluations: Sequence[Evaluation]) -> str:
    """The results table in the paper's format, the paper's simulation numbers beside ours.

    Drop rate and median angle difference carry 95 % bootstrap intervals; planning seconds are
    the single-trial latency for evaluations run with ``--batch 1``, else labelled with the batch
    they are amortised over; rows from the simulator before every link collided are marked.
    """
    header = (
        "| Method | Budget | Trials | Drop rate [95 % CI] | Drop rate (paper) "
        "| Median angle difference, deg [95 % CI] | Median yaw turned (deg) "
        "| Deepest link penetration (mm) | Planning s / action, one trial | Planning s / action (paper) |"
    )
    lines = [header, "|" + "---|" * 10]
    for e in ordered(evaluations):
        s = e.stats
        paper = paper_result(e.method, e.budget)
        trials = (
            f"{s['trials']}" if e.complete else f"{s['trials']} of {e.summary.get('trials_requested', '?')}"
        )
        drops = [float(bool(t["dropped"])) for t in e.trials]
        angles = [float(t["angle_deg"]) for t in e.trials]
        depth = link_penetration_mm(e)
        label = method_label(e.method) + ("" if depth is not None else " (old sim)")
        lines.append(
            f"| {label} | {e.budget} | {trials} "
            f"| {_pct(float(s['drop_rate']))} {_interval(*bootstrap_interval(drops, np.mean), 0, pct=True)} "
            f"| {_pct(paper.drop_rate if paper else None)} "
            f"| {_num(float(s['median_angle_deg']), 1)} {_interval(*bootstrap_interval(angles), 1)} "
            f"| {_num(float(s['median_yaw_turned_deg']), 1)} | {_num(depth, 2)} | {_planning(e, s)} "
            f"| {_num(paper.plan_s_per_action if paper else None, 2)} |"
        )
    return "\n".join(lines)


def threshold_table(evaluations: Sequence[Evaluation], tilt_limit: float) -> str:
    """Drop rate per method and budget when the end gap that counts as lost contact is 1, 2, 3
    or 5 mm (a tilt past ``tilt_limit`` rad counts at every gap)."""
    header = "| Method | Budget | " + " | ".join(f"end gap {1e3 * g:g} mm" for g in DROP_GAPS_M) + " |"
    lines = [header, "|" + "---|" * (2 + len(DROP_GAPS_M))]
    for e in ordered(evaluations):
        cells = []
        for gap in DROP_GAPS_M:
            n = sum(dropped_at(t, gap, tilt_limit) for t in e.trials)
            cells.append(f"{_pct(n / len(e.trials))} ({n})")
        label = method_label(e.method) + ("" if link_penetration_mm(e) is not None else " (old sim)")
        lines.append(f"| {label} | {e.budget} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _angles(e: Evaluation) -> dict[int, float]:
    return {int(t["seed"]): float(t["angle_deg"]) for t in e.trials}


def drop_claims(evaluations: Sequence[Evaluation]) -> list[str]:
    """Each row with a drop rate in the paper: ours with its 95 % interval, and whether the
    paper's rate is inside it (rows of the old simulator left out)."""
    lines = []
    for e in ordered(evaluations):
        paper = paper_result(e.method, e.budget)
        if paper is None or link_penetration_mm(e) is None:
            continue
        drops = [float(bool(t["dropped"])) for t in e.trials]
        lo, hi = bootstrap_interval(drops, np.mean)
        inside = lo <= paper.drop_rate <= hi
        lines.append(
            f"- {method_label(e.method)} ({e.budget}): paper {_pct(paper.drop_rate)}, here "
            f"{_pct(float(e.stats['drop_rate']))} {_interval(lo, hi, 0, pct=True)}: "
            + ("consistent (the paper's rate is inside the interval)" if inside else "differs (outside)")
            + "."
        )
    return lines


def _lower_on(a: Evaluation, b: Evaluation) -> tuple[int, int]:
    """(seeds on which a's angle difference is below b's, seeds the two share)."""
    ang_a, ang_b = _angles(a), _angles(b)
    common = set(ang_a) & set(ang_b)
    return sum(ang_a[k] < ang_b[k] for k in common), len(common)


def paired_change_interval(
    ours: Mapping[int, float], theirs: Mapping[int, float], level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval (%) of 100 (1 - median(ours) / median(theirs)) over the seeds
    both ran, resampled together (the same start state in both), BOOTSTRAP_RESAMPLES, fixed seed."""
    pairs = [(ours[k], theirs[k]) for k in sorted(set(ours) & set(theirs))]

    def reduction(draws: np.ndarray, axis: int) -> np.ndarray:  # draws (R, n, 2)
        mb = np.median(draws[..., 1], axis=axis)
        return 100.0 * (1.0 - np.median(draws[..., 0], axis=axis) / np.where(mb > 0, mb, np.nan))

    return bootstrap_interval(pairs, reduction, level)


def claim_verdict(percent: float, lo: float, hi: float) -> str:
    """Whether a claimed reduction of ``percent`` % holds here, given our interval [lo, hi] %."""
    if lo > 0.0:
        size = (
            "and in size (the paper's figure is inside the interval)"
            if lo <= percent <= hi
            else f"but not in size (the paper's {percent:g} % is outside the interval)"
        )
        return f"reproduced in direction (lower at 95 %), {size}"
    if hi < 0.0:
        return "not reproduced: higher here at 95 %"
    return "not established here: the interval holds no change"


def angle_comparisons(evaluations: Sequence[Evaluation]) -> list[str]:
    """Each AVO row's median angle difference against T.O. at its budget, the best high-budget
    baseline (the lowest median among the paper's baselines at the high budget) and the Single VF
    ablation at its budget, with the seeds on which it was lower and the paper's claim for the
    same comparison."""
    evals = ordered(evaluations)
    lines = []
    for e in (e for e in evals if e.method == "avo"):
        # the baselines from the same simulator as e (old-simulator rows compare among themselves)
        old = link_penetration_mm(e) is None
        high_baselines = [
            r
            for r in evals
            if r.budget == "high" and r.method in BASELINES and (link_penetration_mm(r) is None) == old
        ]
        best_high = min(high_baselines, key=lambda r: float(r.stats["median_angle_deg"]), default=None)
        refs: dict[Path, tuple[Evaluation, list[str]]] = {}
        same_to = next((r for r in evals if r.method == "to" and r.budget == e.budget), None)
        ablation = next((r for r in evals if r.method == "single_vf" and r.budget == e.budget), None)
        for kind, ref in (
            ("same_budget_to", same_to),
            ("best_high_baseline", best_high),
            ("ablation", ablation),
        ):
            if ref is not None:
                refs.setdefault(ref.path, (ref, []))[1].append(kind)
        for ref, kinds in refs.values():
            if (link_penetration_mm(e) is None) != (link_penetration_mm(ref) is None):
                continue  # one from the old simulator: not comparable
            ours, theirs = float(e.stats["median_angle_deg"]), float(ref.stats["median_angle_deg"])
            lower, common = _lower_on(e, ref)
            what = f"{method_label(ref.method)} ({ref.budget})" + (
                ", the best high-budget baseline evaluated here" if "best_high_baseline" in kinds else ""
            )
            change = 100.0 * (1.0 - ours / theirs)
            lo, hi = paired_change_interval(_angles(e), _angles(ref))
            claims = [
                f"{c.text}: {claim_verdict(c.percent, lo, hi)}"
                for c in (angle_claim(e.method, e.budget, k) for k in kinds)
                if c
            ]
            lines.append(
                f"- {method_label(e.method)} ({e.budget}) vs {what}: median angle difference "
                f"{ours:.1f} vs {theirs:.1f} deg, "
                + (f"{change:.1f} % lower" if change >= 0 else f"{-change:.1f} % higher")
                + f" (reduction, 95 % CI over paired seeds: [{lo:.1f}, {hi:.1f}] %)"
                + f"; lower on {lower} of the {common} seeds both ran."
                + (f" Paper: {'; '.join(claims)}." if claims else "")
            )
    return lines


FINAL_RUNS_FILE = "final_runs.jsonl"  # written by avo_core.eval.experiment.record_final_run


def final_configurations(e: Evaluation) -> int | None:
    """How many configurations of e's method and budget ``final_runs.jsonl`` (beside e's directory)
    records as run on the final seeds; None where the ledger has none (or there is no ledger)."""
    ledger = e.path.parent / FINAL_RUNS_FILE
    if not ledger.is_file():
        return None
    hashes = set()
    for line in ledger.read_text(encoding="utf-8").splitlines():
        try:
            run = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(run, dict) and (run.get("method"), run.get("budget")) == (e.method, e.budget):
            hashes.add(run.get("config_hash"))
    return len(hashes) or None  # none recorded: a run from before the ledger


def provenance(evaluations: Sequence[Evaluation]) -> list[str]:
    """One line per evaluation: directory, seeds, batch, commit, configuration hash, and how many
    configurations of its method and budget were run on the final seeds."""
    out = []
    for e in ordered(evaluations):
        s = e.summary
        seeds = [int(t["seed"]) for t in e.trials]
        span = (
            f"{min(seeds)}..{max(seeds)}" if seeds == list(range(min(seeds), max(seeds) + 1)) else str(seeds)
        )
        commit = str(s.get("git_commit") or "unknown")[:10] + (
            " (modified tree)" if s.get("git_dirty") else ""
        )
        out.append(
            f"- {method_label(e.method)}, {e.budget}: `{e.path.name}`, seeds {span}, "
            f"batch {s.get('batch', '?')}, commit {commit}, config {s.get('config_hash', 'unknown')}"
            + _final_runs_text(e)
            + ("" if e.complete else " — **incomplete**")
        )
    return out


def _final_runs_text(e: Evaluation) -> str:
    n = final_configurations(e)
    if n is None:
        return "; runs on the final seeds not recorded (made before the protocol's ledger)"
    return f"; {n} configuration{'s' if n != 1 else ''} of this method and budget run on the final seeds"


def box_plot(evaluations: Sequence[Evaluation], path: str | Path) -> Path:
    """Box plots (PNG) of the angle difference per method, one panel per budget, medians labelled.

    Each trial is also drawn as a point (dropped trials as red crosses).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ReportError(f"--plot {path}: the plot is written as PNG; give a .png file name")
    evals = ordered(evaluations)
    budgets = sorted({e.budget for e in evals}, key=_budget_rank)
    panel_width = max(3.2, 1.3 * max(sum(e.budget == b for e in evals) for b in budgets) + 1.2)
    fig = Figure(figsize=(panel_width * len(budgets), 4.2), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(budgets), sharey=True, squeeze=False)[0]
    rng = np.random.default_rng(0)  # jitter of the points only
    for ax, budget, letter in zip(axes, budgets, "abcdefghij", strict=False):
        group = [e for e in evals if e.budget == budget]
        data = [np.array([float(t["angle_deg"]) for t in e.trials]) for e in group]
        ax.boxplot(data, widths=0.55, showfliers=False, medianprops={"color": "tab:orange", "linewidth": 2})
        for i, (e, angles) in enumerate(zip(group, data, strict=True), start=1):
            dropped = np.array([bool(t["dropped"]) for t in e.trials])
            x = i + rng.uniform(-0.12, 0.12, size=len(angles))
            ax.scatter(x[~dropped], angles[~dropped], s=10, color="tab:blue", alpha=0.6, zorder=3)
            ax.scatter(x[dropped], angles[dropped], s=18, color="tab:red", marker="x", zorder=3)
            median = float(np.median(angles))
            ax.annotate(
                f"{median:.1f}",
                (i + 0.3, median),
                va="center",
                fontsize=9,
                color="tab:orange",
                fontweight="bold",
            )
        ax.set_xticks(
            range(1, len(group) + 1),
            [
                method_label(e.method) + ("" if link_penetration_mm(e) is not None else "\n(old sim)")
                for e in group
            ],
        )
        ax.set_title(f"({letter}) {budget.capitalize()} budget")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("angle difference to the goal (deg)")
    if any(bool(t["dropped"]) for e in evals for t in e.trials):
        axes[-1].scatter([], [], color="tab:red", marker="x", label="dropped")
        axes[-1].legend(loc="upper right", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def _link(target: Path, base: Path) -> str:
    return Path(os.path.relpath(target.resolve(), base.resolve())).as_posix()


def render_markdown(
    evaluations: Sequence[Evaluation],
    base: str | Path,
    plot: str | Path | None = None,
    command: str = "",
    tilt_limit: float | None = None,
) -> str:
    """The results section: table, provenance, the plot and the trial GIFs, linked relative to ``base``.

    ``tilt_limit`` (rad): the drop table's tilt (default: the shipped sim.drop.max_tilt)."""
    base = Path(base)
    parts = [markdown_table(evaluations), ""]
    parts.append(
        "Paper: simulation, 50 trials per row (docs/FORMULATION.md section 9); its planning times are "
        "from a GPU workstation. Ours are CPU seconds per action on 2 cores: with `--batch 1` what one "
        "hand waits for, otherwise the batch's wall-clock time over its size (the batch named). "
        "Intervals: 95 % "
        f"percentile bootstrap over the trials ({BOOTSTRAP_RESAMPLES:,} resamples). Deepest link "
        "penetration: the deepest contact of a non-tip hand link with the screwdriver or another link in "
        "any trial; '(old sim)' marks rows from the simulator in which only the fingertips collided "
        "(no such record). The paper gives median angle differences only in a figure."
    )
    from avo_core.config import load_config

    tilt = float(load_config()["sim"]["drop"]["max_tilt"]) if tilt_limit is None else float(tilt_limit)
    parts += [
        "",
        f"Drop rate by the end gap that counts as lost contact (a tilt past {tilt:g} rad counts at "
        "every gap; the protocol's is 5 mm):",
        "",
        threshold_table(evaluations, tilt),
    ]
    comparisons = angle_comparisons(evaluations)
    if comparisons:
        parts += ["", "AVO's median angle difference against the baselines and the ablation:", *comparisons]
    drops = drop_claims(evaluations)
    if drops:
        parts += ["", "Drop rates against the paper's (simulation, 50 trials a row):", *drops]
    if command:
        parts += ["", f"Generated by `{command}` from:"]
    else:
        parts += ["", "Generated by `avo report` from:"]
    parts += provenance(evaluations)
    if plot is not None:
        parts += ["", f"![Angle difference to the goal per method and budget]({_link(Path(plot), base)})"]
    for e in ordered(evaluations):
        by_seed = {int(t["seed"]): t for t in e.trials}
        for gif in e.gifs():
            seed_text = gif.stem.removeprefix("trial_")
            trial = by_seed.get(int(seed_text)) if seed_text.isdigit() else None
            what = (
                f", yaw turned {float(trial['yaw_turned_deg']):.1f} deg, "
                f"{'dropped' if trial['dropped'] else 'not dropped'}"
                if trial
                else ""
            )
            old = "" if link_penetration_mm(e) is not None else " (old sim)"
            parts.append(
                f"- [{method_label(e.method)}{old} {e.budget}, seed {seed_text}{what}]({_link(gif, base)})"
            )
    return "\n".join(parts) + "\n"


def _marked_text(path: Path, begin_marker: str, end_marker: str, what: str) -> tuple[str, int, int]:
    """path's text and the span between its markers; ReportError if it has not exactly one pair."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"--readme {path}: cannot read it ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ReportError(f"--readme {path}: not a UTF-8 text file") from None
    begin, end = text.find(begin_marker), text.find(end_marker)
    if begin < 0 or end < 0 or end < begin or text.count(begin_marker) != 1 or text.count(end_marker) != 1:
        raise ReportError(
            f"--readme {path}: needs exactly one '{begin_marker}' followed by one '{end_marker}' line "
            f"around the generated {what}; add them where the {what} belong"
        )
    return text, begin + len(begin_marker), end


def check_marked_section(
    path: str | Path, begin_marker: str = README_BEGIN, end_marker: str = README_END, what: str = "results"
) -> None:
    """Raise the error :func:`replace_marked_section` would, without writing: for a command to
    refuse a README before it does (or writes) anything else."""
    _marked_text(Path(path), begin_marker, end_marker, what)


def saved_run_for_readme(
    readme: str | None, source: str | None, markers: tuple[str, str], what: str
) -> dict[str, Any] | None:
    """The ``--readme`` / ``--from`` pair of a bench script: the README checked for its markers
    before anything runs, and the saved ``--json`` run that ``--from`` names (None without it).
    Raises ValueError naming what is wrong, for the script's ``parser.error``."""
    if readme:
        check_marked_section(readme, *markers, what)
    if not source:
        return None
    if not readme:
        raise ValueError("--from renders a saved run into --readme; give --readme README.md")
    try:
        saved = json.loads(Path(source).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"--from {source}: cannot read a saved run ({exc})") from None
    if not isinstance(saved, dict):
        raise ValueError(f"--from {source}: not a saved run (a JSON object), got {type(saved).__name__}")
    return saved


def replace_marked_section(
    path: str | Path,
    content: str,
    begin_marker: str = README_BEGIN,
    end_marker: str = README_END,
    what: str = "results",
) -> None:
    """Replace the text between the ``begin_marker`` and ``end_marker`` lines of ``path`` with
    ``content`` (by default the results markers); ``what`` names the section in errors."""
    path = Path(path)
    text, start, end = _marked_text(path, begin_marker, end_marker, what)
    new = text[:start] + "\n" + content.rstrip("\n") + "\n" + text[end:]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new, encoding="utf-8")
    os.replace(tmp, path)


def shown_path(path: str | Path) -> str:
    """``path`` relative to the working directory when inside it (no machine paths in a README)."""
    try:
        return Path(path).resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(path)


def report_command(
    dirs: Sequence[str | Path],
    out: str | Path | None = None,
    plot: str | Path | None = None,
    readme: str | Path | None = None,
    params: str | Path | None = None,
) -> str:
    """The ``avo report`` command line that makes this report, credited under its table (paths as
    :func:`shown_path` shows them)."""
    command = " ".join(["avo report", *(shown_path(d) for d in dirs)])
    for flag, value in (("--out", out), ("--plot", plot), ("--readme", readme)):
        if value:
            command += f" {flag} {shown_path(value)}"
    if params:
        command += f" --params {shown_path(params)}"
    return command


def write_report(
    evaluations: Sequence[Evaluation],
    command: str,
    tilt_limit: float,
    plot: Path | None = None,
    out: str | Path | None = None,
    readme: str | Path | None = None,
) -> None:
    """Write the report to ``out`` (a markdown file, its folder created) and into the marked
    results section of ``readme``, each with links relative to its own folder. Raises
    :class:`ReportError` (``readme`` without its markers) or OSError."""
    if out:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = render_markdown(evaluations, path.parent, plot, command, tilt_limit)
        path.write_text(text, encoding="utf-8")
    if readme:
        path = Path(readme)
        replace_marked_section(path, render_markdown(evaluations, path.parent, plot, command, tilt_limit))
