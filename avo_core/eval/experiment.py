"""Evaluation experiments: N seeded trials of one method and budget, written to a directory.

    summary = evaluate(cfg, "to", "high", seeds=range(50), out_dir="runs/to_high",
                       make_env=lambda cfg, b: BatchedScrewdriverEnv(cfg, b), batch=10)

Trial ``k`` of ``avo evaluate --seed S`` uses seed ``S + k``; a seed fixes the start state,
so every method sees the same starts. The trials run in batches of worlds through
:func:`avo_core.eval.runner.run_batch`; after each batch its trials are appended to
``trials.jsonl`` (one JSON object per line) and its executed joint targets saved as
``actions/seed_<seed>.npy`` (T, 16), which ``avo render --seed S --actions FILE`` replays.
Seeds already in ``trials.jsonl`` are not run again, so an interrupted evaluation resumes
where it stopped. ``summary.json`` holds the protocol's numbers over the requested seeds.

Methods are a registry ``name -> builder(cfg, task) -> Method``; a method of the paper is
one more entry of :data:`METHODS`. The simulator is passed in (``make_env``), so this module
never imports pybullet.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avo_core.eval.report import SUMMARY_FILE, TRIALS_FILE, read_trials, trial_statistics
from avo_core.eval.runner import BatchedEnvironment, BatchOutcome, Method, run_batch
from avo_core.methods import DIFFUSION_METHODS, METHODS, method_names
from avo_core.methods import build_method as _build_method
from avo_core.planner import PlanStep
from avo_core.robots.urdf_gen import LinkShapes
from avo_core.task import TaskSpec

ACTIONS_DIR = "actions"

EnvFactory = Callable[[Mapping[str, Any], int], AbstractContextManager[BatchedEnvironment]]
# (trials in the batch, sub-task name, step within the sub-task) after each executed action.
ProgressCallback = Callable[[int, str, int], None]


class ExperimentError(ValueError):
    """Bad experiment settings, raised before any work; ``field`` names the setting
    (method, budget, trials, seed, batch, out) so a CLI can name its flag."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def budget_names(cfg: Mapping[str, Any]) -> list[str]:
    """The iteration budgets of the configuration (solver.budgets)."""
    return sorted(cfg["solver"]["budgets"])


def build_method(name: str, cfg: Mapping[str, Any], task: TaskSpec) -> Method:
    if name not in METHODS:
        raise ExperimentError(f"unknown method '{name}'; available: {', '.join(method_names())}", "method")
    return _build_method(name, cfg, task)


def actions_per_subtask(task: TaskSpec) -> list[int]:
    """Executed actions of each sub-task: 1 for a pregrasp (all fingers regrasping), T otherwise."""
    return [1 if not any(sub.mode.bits) else int(sub.horizon) for sub in task.sequence]


def actions_per_trial(task: TaskSpec) -> int:
    """Executed actions of one trial (:func:`actions_per_subtask` summed)."""
    return sum(actions_per_subtask(task))


def trial_seeds(seed: int, trials: int) -> list[int]:
    """Seeds S, S + 1, ..., S + N - 1 of an evaluation of N trials."""
    if int(trials) < 1:
        raise ExperimentError(f"the number of trials must be >= 1, got {trials}", "trials")
    if int(seed) < 0:
        raise ExperimentError(f"the seed must be >= 0, got {seed}", "seed")
    return [int(seed) + k for k in range(int(trials))]


# The sections that decide an evaluation's trials (the method's value section included); the ROS,
# hardware and command-line sections do not, and may change without making a run another one.
# The diffusion methods' trials also depend on the diffusion section (checkpoints, samples, the
# contact cost); the other methods never read it, so their hashes leave it out.
EVALUATION_SECTIONS = ("runner", "scene", "sim", "solver", "task", "value")
DIFFUSION_SECTION = "diffusion"


def evaluation_config(cfg: Mapping[str, Any], method: str | None = None) -> dict[str, Any]:
    """The part of the configuration the config hash of an evaluation of ``method`` covers:
    EVALUATION_SECTIONS, plus the diffusion section for the diffusion methods."""
    sections = EVALUATION_SECTIONS + ((DIFFUSION_SECTION,) if method in DIFFUSION_METHODS else ())
    return {s: cfg[s] for s in sections if s in cfg}


def config_hash(cfg: Mapping[str, Any]) -> str:
    """First 12 hex digits of the SHA-256 of the configuration as canonical JSON."""
    text = json.dumps(cfg, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


# What a run executes: the packages' code, configuration and shipped models. Changes elsewhere
# (results being replaced, the README) do not make its record "modified".
RUN_SOURCES = (":/avo_core", ":/sim_bridge")


def git_state() -> tuple[str | None, bool | None]:
    """(commit, tracked files of RUN_SOURCES modified) of the checkout holding this package;
    (None, None) outside git."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "diff", "--quiet", "HEAD", "--", *RUN_SOURCES], cwd=here, capture_output=True, timeout=30
        )
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit or None, dirty.returncode == 1


def check_settings(
    cfg: Mapping[str, Any], method: str, budget: str, seeds: Sequence[int], batch: int | None
) -> int:
    """Refuse an unknown method or budget, no or repeated seeds, or a batch < 1 (ExperimentError
    naming the setting); returns the batch size (None: all seeds in one batch)."""
    if not seeds:
        raise ExperimentError("no seeds to evaluate", "trials")
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ExperimentError(f"seeds must be distinct and >= 0, got {list(seeds)[:10]}", "seed")
    if method not in METHODS:
        raise ExperimentError(f"unknown method '{method}'; available: {', '.join(method_names())}", "method")
    if budget not in cfg["solver"]["budgets"]:
        raise ExperimentError(
            f"unknown budget '{budget}'; available: {', '.join(budget_names(cfg))}", "budget"
        )
    size = len(seeds) if batch is None else int(batch)
    if size < 1:
        raise ExperimentError(f"the batch size must be >= 1, got {size}", "batch")
    return size


def check_output_dir(out_dir: str | Path) -> Path:
    """Create ``out_dir`` if needed and prove it writable, before any work starts."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExperimentError(f"{out} is a file; the output is a directory: choose another --out", "out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-check-"):
            pass
    except OSError as exc:
        raise ExperimentError(
            f"output directory {out} is not writable ({exc.strerror or exc})", "out"
        ) from None
    return out


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _append_lines(path: Path, valid_bytes: int, lines: Iterable[dict[str, Any]]) -> int:
    """Append JSON lines after the first ``valid_bytes`` bytes (dropping a cut-off last line); fsync."""
    with open(path, "ab") as fh:
        if fh.tell() > valid_bytes:
            fh.truncate(valid_bytes)
        for line in lines:
            fh.write((json.dumps(line) + "\n").encode("utf-8"))
        fh.flush()
        os.fsync(fh.fileno())
        return fh.tell()


def executed_actions(outcome: BatchOutcome, b: int) -> np.ndarray:
    """Joint targets (T, 16) sent to world ``b``, every sub-task in order."""
    return np.concatenate([r.targets[b] for r in outcome.records], axis=0)


def run_trials(
    env: BatchedEnvironment,
    cfg: Mapping[str, Any],
    task: TaskSpec,
    method: Method,
    budget: str,
    seeds: Sequence[int],
    progress: ProgressCallback | None = None,
) -> BatchOutcome:
    """One batch of trials (one world per seed) through the task runner."""
    batch = len(seeds)

    def on_step(name: str, step: int, _: PlanStep) -> None:
        if progress is not None:
            progress(batch, name, step)

    return run_batch(env, cfg, task, list(seeds), method=method, budget=budget, on_step=on_step)


@dataclass
class EvaluationPlan:
    """A checked evaluation: settings, the seeds still to run and what ``trials.jsonl`` already holds."""

    cfg: Mapping[str, Any]
    task: TaskSpec
    method: str
    built_method: Method
    budget: str
    seeds: list[int]
    batch: int
    out: Path
    missing: list[int]
    done: list[dict[str, Any]]
    valid_bytes: int
    config_hash: str
    git_commit: str | None
    git_dirty: bool | None

    @property
    def trials_path(self) -> Path:
        return self.out / TRIALS_FILE

    @property
    def total_actions(self) -> int:
        """Actions still to execute over all missing trials (the progress bar's total)."""
        return len(self.missing) * actions_per_trial(self.task)

    def actions_file(self, seed: int) -> Path:
        return self.out / ACTIONS_DIR / f"seed_{int(seed)}.npy"


def prepare_evaluation(
    cfg: Mapping[str, Any],
    method: str,
    budget: str,
    seeds: Sequence[int],
    out_dir: str | Path,
    batch: int | None = None,
    task: TaskSpec | None = None,
) -> EvaluationPlan:
    """Check every setting and read what ``out_dir`` holds, before any trial runs.

    Raises ExperimentError (its ``field`` names the setting) for an unknown method or budget,
    no or repeated seeds, a batch < 1, an unwritable directory, or a directory whose trials
    were made with another method, budget or configuration.
    """
    from avo_core.task import task_from_config

    seeds = [int(s) for s in seeds]
    batch = check_settings(cfg, method, budget, seeds, batch)
    task = task or task_from_config(cfg)  # a bad task section is refused before --out is made
    try:  # and so are hand links the simulator could not build
        LinkShapes.from_config(cfg["scene"]["hand"])
    except ValueError as exc:
        raise ExperimentError(f"{exc} (from --params or the defaults)", "params") from None
    built = build_method(method, cfg, task)
    out = check_output_dir(out_dir)
    digest = config_hash(evaluation_config(cfg, method))
    trials_path = out / TRIALS_FILE
    done, valid_bytes = read_trials(trials_path) if trials_path.exists() else ([], 0)
    for t in done:
        theirs = (t.get("method"), t.get("budget"), t.get("config_hash"))
        if theirs != (method, budget, digest):
            raise ExperimentError(
                f"{trials_path} holds trials of method '{theirs[0]}', budget '{theirs[1]}', config "
                f"{theirs[2]}; this run is '{method}', '{budget}', config {digest}. Resume with the same "
                "--method, --budget and --params, or choose another --out",
                "out",
            )
    done_seeds = {int(t["seed"]) for t in done}
    commit, dirty = git_state()
    return EvaluationPlan(
        cfg=cfg,
        task=task,
        method=method,
        built_method=built,
        budget=budget,
        seeds=seeds,
        batch=batch,
        out=out,
        missing=[s for s in seeds if s not in done_seeds],
        done=list(done),
        valid_bytes=valid_bytes,
        config_hash=digest,
        git_commit=commit,
        git_dirty=dirty,
    )


def summarize(plan: EvaluationPlan, wall_s: float) -> dict[str, Any]:
    """The summary over the plan's seeds of the trials finished so far."""
    by_seed = {int(t["seed"]): t for t in plan.done}
    finished = [by_seed[s] for s in plan.seeds if s in by_seed]
    summary: dict[str, Any] = {"method": plan.method, "budget": plan.budget}
    if finished:
        summary.update(trial_statistics(finished))
    else:
        summary["trials"] = 0
    summary.update(
        complete=len(finished) == len(plan.seeds),
        trials_requested=len(plan.seeds),
        seeds=plan.seeds,
        batch=plan.batch,
        config_hash=plan.config_hash,
        git_commit=plan.git_commit,
        git_dirty=plan.git_dirty,
        # Wall-clock seconds of the batches that made these trials (over every resume).
        trials_wall_s=float(sum(t.get("batch_wall_s", 0.0) / t.get("batch_size", 1) for t in finished)),
        wall_s=float(wall_s),
    )
    return summary


def run_evaluation(
    plan: EvaluationPlan, make_env: EnvFactory, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    """Run the plan's missing seeds in batches, appending each batch's trials as it finishes;
    write and return ``summary.json``. An exception (an interrupt) keeps the finished batches
    and writes the summary with ``complete: false``."""
    t_start = time.perf_counter()
    (plan.out / ACTIONS_DIR).mkdir(exist_ok=True)
    record_final_run(plan)
    try:
        for start in range(0, len(plan.missing), plan.batch):
            chunk = plan.missing[start : start + plan.batch]
            t0 = time.perf_counter()
            with make_env(plan.cfg, len(chunk)) as env:
                outcome = run_trials(
                    env, plan.cfg, plan.task, plan.built_method, plan.budget, chunk, progress
                )
            wall = time.perf_counter() - t0
            lines = outcome.trials(plan.method, plan.budget)
            for b, trial in enumerate(lines):
                path = plan.actions_file(trial["seed"])
                np.save(path, executed_actions(outcome, b), allow_pickle=False)
                trial.update(
                    config_hash=plan.config_hash,
                    git_commit=plan.git_commit,
                    batch_size=len(chunk),
                    batch_wall_s=wall,
                    actions_file=path.relative_to(plan.out).as_posix(),
                )
            plan.valid_bytes = _append_lines(plan.trials_path, plan.valid_bytes, lines)
            plan.done.extend(lines)
    finally:
        if plan.trials_path.exists():
            # The file is the record: an interrupt that lands after a batch's lines are written
            # (during the fsync, say) but before they are counted must not hide them.
            plan.done, plan.valid_bytes = read_trials(plan.trials_path)
        summary = summarize(plan, time.perf_counter() - t_start)
        _write_json_atomic(plan.out / SUMMARY_FILE, summary)
    return summary


FINAL_RUNS_FILE = "final_runs.jsonl"


def final_seed_range(cfg: Mapping[str, Any]) -> range:
    """The final evaluation's seeds (runner.protocol.final_seeds)."""
    fs = cfg["runner"]["protocol"]["final_seeds"]
    return range(int(fs["first"]), int(fs["first"]) + int(fs["count"]))


def record_final_run(plan: EvaluationPlan) -> Path | None:
    """Append this run to ``final_runs.jsonl`` beside its directory when it runs a final seed
    (once per directory and configuration); returns the ledger, or None for a tuning run."""
    final = final_seed_range(plan.cfg)
    touched = [s for s in plan.missing if s in final]
    if not touched:
        return None
    ledger = plan.out.parent / FINAL_RUNS_FILE
    entry = {
        "method": plan.method,
        "budget": plan.budget,
        "config_hash": plan.config_hash,
        "dir": plan.out.name,
        "git_commit": plan.git_commit,
        "final_seeds": [min(touched), max(touched)],
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    for line in ledger.read_text(encoding="utf-8").splitlines() if ledger.exists() else []:
        try:
            old = json.loads(line)
        except json.JSONDecodeError:
            continue
        same = isinstance(old, dict) and (old.get("dir"), old.get("config_hash")) == (
            entry["dir"],
            plan.config_hash,
        )
        if same:
            return ledger  # a resume of a recorded run
    with ledger.open("a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
    return ledger


def evaluate(
    cfg: Mapping[str, Any],
    method: str,
    budget: str,
    seeds: Sequence[int],
    out_dir: str | Path,
    make_env: EnvFactory,
    batch: int | None = None,
    progress: ProgressCallback | None = None,
) -> dict[str, Any]:
    """prepare_evaluation + run_evaluation: the whole evaluation, resuming what ``out_dir`` holds."""
    plan = prepare_evaluation(cfg, method, budget, seeds, out_dir, batch=batch)
    return run_evaluation(plan, make_env, progress)
