"""``avo protocol``: the paper's table as one protocol, from a plan file (issue 22).

    avo protocol results/protocol.yaml --out results/table            # tune, final, report
    avo protocol results/protocol.yaml --out results/table --stage tune
    avo protocol results/protocol.yaml --out results/table --workers 2  # one process per core

A plan (YAML; the shipped one is ``results/protocol.yaml``) names the table's rows, each a
method and a budget with its own grid of settings, and the tuning seeds they share::

    tuning: {seed: 10000, trials: 32, batch: null}  # seeds 10000..10031 for every cell
    final: {batch: 1}                               # one trial at a time (what one hand waits for)
    rows:
      - {method: to, budget: high, grid: {task.costs.goal_final: [10, 30], task.costs.dq: [10, 3]}}
      - method: avo
        budget: high
        grid: {value.modes.turn.alpha: [100, 300], value.modes.turn.beta: [1000, 3000]}

Equal tuning effort is part of the plan's validity: every row's grid has the same number of
cells and every cell runs the same tuning seeds, so a plan in which one method is searched
harder than another is refused, naming the rows and their sizes. The stages, each resumable
(finished trials are kept; rerunning the same command finishes the rest):

- ``tune``: each row's grid on the tuning seeds (``avo grid-search``'s cells into
  ``OUT/tuning/<method>_<budget>/``, its ``grid.json``), then the row's best cell (fewest drops,
  then the lowest median angle difference) written as a parameter file
  ``OUT/tuned/<method>_<budget>.yaml``: the ``--params`` file's settings with the cell's values;
- ``final``: each row's tuned parameter file once on the final seeds
  (``runner.protocol.final_seeds``) into ``OUT/final/<method>_<budget>/``; the ledger
  ``OUT/final/final_runs.jsonl`` records the run. A row whose tuned file changed after its final
  run is refused (the evaluation directory holds another configuration): a changed configuration
  is tuned again and run into a new ``--out``;
- ``report``: ``avo report`` over the final directories, into ``OUT/table.md`` and
  ``OUT/angles.png`` (and a README's results section with ``--readme``).

With ``--workers N`` the tuning cells, then the final rows, run on N spawned processes, each
taking the next evaluation when it is free; every evaluation has its own directory, so the
results are those of one process (tested), and the tables and tuned files are then made in plan
order from the finished evaluations, as a resume makes them.

``OUT/protocol.json`` records the plan, each row's grid table, winner and tuning trials, and
what each stage did, so the tuning effort behind every row of the table is on record.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from avo_core.cli import METHOD_NAMES, add_params, fail
from avo_core.config import ConfigError, load_config

STAGES = ("tune", "final", "report")
RECORD = "protocol.json"


class ProtocolError(ValueError):
    """A plan file that cannot be run as written, or a stage run out of order."""


@dataclass(frozen=True)
class Row:
    """One row of the table: a method under a budget, with the grid its settings are tuned on."""

    method: str
    budget: str
    grid: dict[str, list[float]]

    @property
    def name(self) -> str:
        return f"{self.method}_{self.budget}"

    @property
    def cells(self) -> int:
        return math.prod(len(v) for v in self.grid.values())


@dataclass(frozen=True)
class Plan:
    path: Path
    tuning_seeds: list[int]
    tuning_batch: int | None
    final_batch: int | None
    rows: list[Row]

    def row(self, name: str) -> Row:
        for r in self.rows:
            if r.name == name:
                return r
        raise ProtocolError(f"{self.path}: no row '{name}' (rows: {', '.join(r.name for r in self.rows)})")


def _mapping(node: Any, where: str, keys: set[str], required: set[str]) -> dict[str, Any]:
    if not isinstance(node, dict):
        raise ProtocolError(f"{where}: expected a mapping, got {type(node).__name__}")
    unknown = sorted(set(node) - keys)
    if unknown:
        raise ProtocolError(f"{where}: unknown key '{unknown[0]}' (known: {', '.join(sorted(keys))})")
    missing = sorted(required - set(node))
    if missing:
        raise ProtocolError(f"{where}: missing '{missing[0]}'")
    return node


def _count(node: Any, where: str, allow_null: bool = False) -> int | None:
    if node is None and allow_null:
        return None
    if isinstance(node, bool) or not isinstance(node, int) or node < 1:
        raise ProtocolError(
            f"{where}: expected a whole number >= 1{' or null' if allow_null else ''}, got {node!r}"
        )
    return int(node)


# Settings a grid may not sweep: they change the comparison itself (the final seeds a row runs, the
# iterations it may spend), not a method's own weights.
FIXED_SETTINGS = ("runner.protocol.", "solver.budgets.")


def _check_keys(where: str, method: str, axes: Mapping[str, Any]) -> None:
    """A grid sweeps only settings its method reads: value.* for the value-guided methods,
    diffusion.* for the diffusion ones, and never FIXED_SETTINGS."""
    from avo_core.methods import DIFFUSION_METHODS, USES_VALUE

    for key in axes:
        fixed = next((p for p in FIXED_SETTINGS if key.startswith(p)), None)
        if fixed is not None:
            raise ProtocolError(
                f"{where}: grid.{key}: the protocol fixes {fixed}* for every row (the final seeds and the "
                "budgets are the comparison, not a method's weights); sweep the method's own settings"
            )
        section = key.split(".")[0]
        reads = {"value": method in USES_VALUE, "diffusion": method in DIFFUSION_METHODS}
        if not reads.get(section, True):
            raise ProtocolError(
                f"{where}: grid.{key}: method '{method}' does not read the {section} section, so its cells "
                "would all be one configuration; sweep a setting the method reads"
            )


def load_plan(path: str | Path, cfg: Mapping[str, Any], params: str | None = None) -> Plan:
    """Read and check a plan against the configuration ``cfg`` (loaded from ``params``; methods,
    budgets, the settings its grids sweep, every cell against the settings' schema, the tuning
    seeds) and for equal tuning effort, before anything runs."""
    import itertools

    from sim_bridge.collect_cli import parse_axes

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ProtocolError(
            f"{path}: plan file not found (the shipped one is results/protocol.yaml)"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"{path}: cannot read it ({exc})") from None
    except yaml.YAMLError as exc:
        raise ProtocolError(f"{path}: not valid YAML: {exc}") from None
    doc = _mapping(doc, str(path), {"tuning", "final", "rows"}, {"tuning", "rows"})
    tuning = _mapping(doc["tuning"], f"{path}: tuning", {"seed", "trials", "batch"}, {"seed", "trials"})
    final = _mapping(doc.get("final") or {}, f"{path}: final", {"batch"}, set())
    seed = tuning["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ProtocolError(f"{path}: tuning.seed: expected a whole number >= 0, got {seed!r}")
    trials = _count(tuning["trials"], f"{path}: tuning.trials")
    assert trials is not None
    low = int(cfg["runner"]["protocol"]["tuning_seed_min"])
    if seed < low:
        raise ProtocolError(
            f"{path}: tuning.seed {seed}: tuning runs only on tuning seeds >= {low} "
            f"(runner.protocol.tuning_seed_min), never the final evaluation's; "
            f"set tuning.seed to {low} or above"
        )
    seeds = list(range(seed, seed + trials))
    if not isinstance(doc["rows"], list) or not doc["rows"]:
        raise ProtocolError(f"{path}: rows: expected a list of rows (method, budget, grid)")
    rows: list[Row] = []
    for i, node in enumerate(doc["rows"]):
        where = f"{path}: rows[{i}]"
        node = _mapping(node, where, {"method", "budget", "grid"}, {"method", "budget", "grid"})
        method, budget = node["method"], node["budget"]
        if method not in METHOD_NAMES:
            raise ProtocolError(f"{where}: unknown method {method!r} (methods: {', '.join(METHOD_NAMES)})")
        if budget not in cfg["solver"]["budgets"]:
            raise ProtocolError(
                f"{where}: unknown budget {budget!r} (solver.budgets: {', '.join(cfg['solver']['budgets'])})"
            )
        grid = node["grid"]
        if not isinstance(grid, dict) or not grid:
            raise ProtocolError(f"{where}: grid: expected a mapping of dotted settings to lists of values")
        sets = []
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise ProtocolError(
                    f"{where}: grid.{key}: expected a non-empty list of numbers, got {values!r}"
                )
            sets.append(f"{key}={','.join(str(v) for v in values)}")
        try:
            axes = parse_axes(copy.deepcopy(dict(cfg)), sets, None, None, None)
        except ValueError as exc:
            said = re.sub(r"--set (\S+): ", r"grid.\1: ", str(exc)).replace("--set: ", "")
            raise ProtocolError(f"{where}: {said if said.startswith('grid.') else 'grid: ' + said}") from None
        _check_keys(where, str(method), axes)
        for combo in itertools.product(*axes.values()):
            values = dict(zip(axes, combo, strict=True))
            try:
                load_config(params, overrides=_nested(values))
            except ConfigError as exc:
                raise ProtocolError(
                    f"{where}: the grid's cell {values} is not a valid configuration: {exc}"
                ) from None
        row = Row(str(method), str(budget), axes)
        if any(r.name == row.name for r in rows):
            raise ProtocolError(f"{where}: a second row for method {method!r} at budget {budget!r}")
        rows.append(row)
    sizes = {r.name: r.cells for r in rows}
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{n} {c}" for n, c in sizes.items())
        raise ProtocolError(
            f"{path}: the rows' grids differ in size ({listed} cells), so the methods would be tuned with "
            "unequal effort; give every row a grid of the same number of cells"
        )
    return Plan(
        path,
        seeds,
        _count(tuning.get("batch"), f"{path}: tuning.batch", allow_null=True),
        _count(final.get("batch"), f"{path}: final.batch", allow_null=True),
        rows,
    )


# ---------------------------------------------------------------------- records
def _read_record(out: Path) -> dict[str, Any]:
    path = out / RECORD
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ProtocolError(
            f"{path}: unreadable protocol record ({exc}); move it away to start afresh"
        ) from None
    return data if isinstance(data, dict) else {}


def _write_record(out: Path, record: Mapping[str, Any]) -> None:
    from avo_core.data.dataset import write_json_atomic

    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / RECORD, record)


def _nested(values: Mapping[str, float]) -> dict[str, Any]:
    """{"task.costs.dq": 3.0} -> {"task": {"costs": {"dq": 3.0}}}."""
    tree: dict[str, Any] = {}
    for key, value in values.items():
        *path, last = key.split(".")
        node = tree
        for part in path:
            node = node.setdefault(part, {})
        node[last] = value
    return tree


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


def tuned_params_text(
    base_params: str | None, best: Mapping[str, Any], row: Row, seeds: Sequence[int]
) -> str:
    """The parameter file of a row's best cell: the base ``--params`` settings with the cell's values."""
    base: dict[str, Any] = {}
    if base_params:
        loaded = yaml.safe_load(Path(base_params).read_text(encoding="utf-8"))
        base = loaded if isinstance(loaded, dict) else {}
    merged = _merge(copy.deepcopy(base), _nested(best["values"]))
    header = (
        f"# avo protocol: the best of the {row.cells} cells of tuning/{row.name}/grid.json "
        f"({row.method}, {row.budget} budget, seeds {seeds[0]}..{seeds[-1]}): drop rate "
        f"{best['drop_rate']:.3f}, median angle difference {best['median_angle_deg']:.2f} deg.\n"
        f"# Base settings: {base_params or 'the shipped configuration'}.\n"
    )
    return header + yaml.safe_dump(merged, sort_keys=True)


# ---------------------------------------------------------------------- stages
Progress = Callable[[int, str, int], None]


@dataclass(frozen=True)
class Job:
    """One evaluation of a stage, into its own directory: a tuning cell or a row's final run."""

    cfg: dict[str, Any]
    method: str
    budget: str
    seeds: list[int]
    out_dir: Path
    batch: int | None


def tune_jobs(cfg: dict[str, Any], plan: Plan, out: Path) -> list[Job]:
    """Every cell of every row's grid, in plan order (the directories ``grid_search`` uses)."""
    from sim_bridge.collect_cli import grid_cells

    return [
        Job(
            cell,
            row.method,
            row.budget,
            plan.tuning_seeds,
            out / "tuning" / row.name / cell_dir,
            plan.tuning_batch,
        )
        for row in plan.rows
        for cell_dir, _, cell in grid_cells(cfg, row.grid)
    ]


def final_jobs(plan: Plan, out: Path) -> list[Job]:
    """Each row's tuned settings on the final seeds, in plan order."""
    from avo_core.eval.experiment import final_seed_range

    jobs = []
    for row in plan.rows:
        cfg = load_config(tuned_path(out, row))
        seeds = list(final_seed_range(cfg))
        jobs.append(Job(cfg, row.method, row.budget, seeds, out / "final" / row.name, plan.final_batch))
    return jobs


def _worker(todo: Any, events: Any) -> None:
    """A worker process: evaluates the jobs it takes from ``todo`` until the sentinel None, and
    reports progress, each job's end or its failure on ``events``. Ctrl-C is the parent's to act
    on (it stops the workers with SIGTERM, which keeps their finished trials as Ctrl-C would)."""
    import signal

    from avo_core.eval.experiment import evaluate
    from avo_core.runtime import apply_torch_threads
    from sim_bridge.collect_cli import make_env
    from sim_bridge.experiment_cli import sigterm_as_interrupt

    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def progress(trials: int, subtask: str, step: int) -> None:
        events.put(("progress", trials, subtask, step))

    with sigterm_as_interrupt():
        try:
            while (item := todo.get()) is not None:
                index, job = item
                apply_torch_threads(job.cfg)
                try:
                    evaluate(
                        job.cfg, job.method, job.budget, job.seeds, job.out_dir, make_env, job.batch, progress
                    )
                except Exception as exc:  # reported to the parent, which stops the run and names it
                    events.put(("failed", index, f"{type(exc).__name__}: {exc}"))
                    return
                events.put(("done", index))
        except KeyboardInterrupt:
            return


def run_jobs(jobs: Sequence[Job], workers: int, progress: Progress | None = None) -> None:
    """Run ``jobs`` on ``workers`` processes (spawned, each taking the next job when it is free).

    Each job is an ``evaluate`` into its own directory, so they share nothing but the final runs'
    ledger (one appended line each). A failed job stops the others and raises ProtocolError naming
    its directory; KeyboardInterrupt (or SIGTERM under ``sigterm_as_interrupt``) stops the workers,
    whose finished trials are kept, and is raised again."""
    import multiprocessing as mp
    import queue

    if not jobs:
        return
    ctx = mp.get_context("spawn")
    todo, events = ctx.Queue(), ctx.Queue()
    count = min(workers, len(jobs))
    procs = [ctx.Process(target=_worker, args=(todo, events), daemon=True) for _ in range(count)]
    for item in enumerate(jobs):
        todo.put(item)
    for _ in procs:
        todo.put(None)
    for p in procs:
        p.start()
    done = 0
    try:
        while done < len(jobs):
            try:
                event = events.get(timeout=1.0)
            except queue.Empty:
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise ProtocolError(
                        f"a protocol worker died (exit code {dead[0].exitcode}) with {len(jobs) - done} of "
                        f"{len(jobs)} evaluations unfinished; finished trials are kept: run the same command "
                        "again to finish"
                    ) from None
                if all(p.exitcode is not None for p in procs):
                    raise ProtocolError(
                        f"the protocol workers ended with {len(jobs) - done} evaluations unfinished"
                    ) from None
                continue
            if event[0] == "progress":
                if progress is not None:
                    progress(event[1], event[2], event[3])
            elif event[0] == "done":
                done += 1
            else:
                raise ProtocolError(f"{jobs[event[1]].out_dir}: {event[2]}")
    finally:
        for p in procs:
            if p.exitcode is None:
                p.terminate()
        for p in procs:
            p.join(timeout=30.0)
            if p.exitcode is None:
                p.kill()
                p.join()


def run_tune(
    cfg: dict[str, Any],
    plan: Plan,
    out: Path,
    base_params: str | None,
    progress: Progress | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Every row's grid on the tuning seeds, then its best cell as ``OUT/tuned/<row>.yaml``.

    With ``workers`` > 1 the cells run on that many processes first; the rows' tables and tuned
    files are then made in plan order from the finished cells, as a resume would."""
    from sim_bridge.collect_cli import grid_search

    if workers > 1:
        run_jobs(tune_jobs(cfg, plan, out), workers, progress)
    record = _read_record(out)
    tuned = out / "tuned"
    tuned.mkdir(parents=True, exist_ok=True)
    rows_record = record.setdefault("tuning", {})
    for row in plan.rows:
        t0 = time.perf_counter()
        cells = grid_search(
            cfg,
            row.grid,
            plan.tuning_seeds,
            row.budget,
            out / "tuning" / row.name,
            method=row.method,
            batch=plan.tuning_batch,
            progress=progress,
        )
        best = cells[0]
        text = tuned_params_text(base_params, best, row, plan.tuning_seeds)
        path = tuned / f"{row.name}.yaml"
        ran_final = (out / "final" / row.name / "trials.jsonl").is_file()
        if (
            ran_final
            and path.is_file()
            and yaml.safe_load(path.read_text(encoding="utf-8")) != yaml.safe_load(text)
        ):
            raise ProtocolError(
                f"{path}: tuning now gives {row.name} another configuration than the one its final run used "
                f"({out / 'final' / row.name}); the final seeds run once per configuration, so run the "
                "changed plan into a new --out"
            )
        path.write_text(text, encoding="utf-8")
        rows_record[row.name] = {
            "method": row.method,
            "budget": row.budget,
            "grid": row.grid,
            "cells": row.cells,
            "seeds": [plan.tuning_seeds[0], plan.tuning_seeds[-1]],
            "tuning_trials": row.cells * len(plan.tuning_seeds),
            "best": best,
            "table": cells,
            "wall_s_this_run": round(time.perf_counter() - t0, 1),
        }
        record["plan"] = str(plan.path)
        record["base_params"] = base_params
        _write_record(out, record)
    return record


def tuned_path(out: Path, row: Row) -> Path:
    return out / "tuned" / f"{row.name}.yaml"


def check_tuned(plan: Plan, out: Path) -> None:
    """Every row has its tuned parameter file (the tune stage ran to the end) before a final run."""
    missing = [r.name for r in plan.rows if not tuned_path(out, r).is_file()]
    if missing:
        raise ProtocolError(
            f"{out}: no tuned settings for {', '.join(missing)} "
            f"(no {tuned_path(out, plan.row(missing[0]))}); "
            f"run the tune stage first: avo protocol {plan.path} --out {out} --stage tune"
        )


def check_final_ready(plan: Plan, out: Path) -> None:
    """Every row was tuned, on the plan's grid and seeds, before any final seed runs."""
    check_tuned(plan, out)
    record = _read_record(out)
    seeds_range = [plan.tuning_seeds[0], plan.tuning_seeds[-1]]
    for row in plan.rows:
        tuned = record.get("tuning", {}).get(row.name, {})
        if tuned.get("grid") != row.grid or tuned.get("seeds") != seeds_range:
            raise ProtocolError(
                f"{tuned_path(out, row)}: tuned on another grid or other seeds than {plan.path} gives "
                f"{row.name}; tune it again: avo protocol {plan.path} --out {out} --stage tune"
            )


def run_final(
    plan: Plan, out: Path, make_env: Any, progress: Progress | None = None, workers: int = 1
) -> dict[str, Any]:
    """Each row's tuned settings once on the final seeds, into ``OUT/final/<row>/`` (with
    ``workers`` > 1, the rows on that many processes first, then recorded in plan order)."""
    from avo_core.eval.experiment import evaluate

    check_final_ready(plan, out)
    jobs = final_jobs(plan, out)
    if workers > 1:
        run_jobs(jobs, workers, progress)
    record = _read_record(out)
    finals = record.setdefault("final", {})
    for row, job in zip(plan.rows, jobs, strict=True):
        seeds = job.seeds
        summary = evaluate(
            job.cfg, row.method, row.budget, seeds, job.out_dir, make_env, batch=job.batch, progress=progress
        )
        finals[row.name] = {
            "dir": f"final/{row.name}",
            "params": f"tuned/{row.name}.yaml",
            "seeds": [seeds[0], seeds[-1]],
            "batch": plan.final_batch,
            "trials": summary.get("trials"),
            "drop_rate": summary.get("drop_rate"),
            "median_angle_deg": summary.get("median_angle_deg"),
            "config_hash": summary.get("config_hash"),
        }
        _write_record(out, record)
    return record


def final_dirs(plan: Plan, out: Path) -> list[Path]:
    """The rows' final evaluations, each checked to have run its tuned parameter file."""
    from avo_core.eval.experiment import config_hash, evaluation_config

    dirs = [out / "final" / r.name for r in plan.rows]
    missing = [d for d in dirs if not (d / "summary.json").is_file()]
    if missing:
        raise ProtocolError(
            f"{missing[0]}: no final evaluation yet ({len(missing)} of {len(dirs)} rows); "
            "run the final stage: "
            f"avo protocol {plan.path} --out {out} --stage final"
        )
    for row, d in zip(plan.rows, dirs, strict=True):
        ran = json.loads((d / "summary.json").read_text(encoding="utf-8")).get("config_hash")
        tuned = config_hash(evaluation_config(load_config(tuned_path(out, row)), row.method))
        if ran != tuned:
            raise ProtocolError(
                f"{d}: ran config {ran}, but {tuned_path(out, row)} is config {tuned}; the table reports "
                "the tuned configurations only (a changed one runs into a new --out)"
            )
    return dirs


def report_argv(plan: Plan, out: Path, readme: str | None, params: str | None) -> list[str]:
    """The ``avo report`` call of the report stage (its table names this call as its source)."""
    argv = ["report", *(str(d) for d in final_dirs(plan, out))]
    argv += ["--out", str(out / "table.md"), "--plot", str(out / "angles.png")]
    if readme:
        argv += ["--readme", readme]
    if params:
        argv += ["--params", params]
    return argv


# ---------------------------------------------------------------------- command
def _trials_in(plan: Plan, stages: Sequence[str], cfg: Mapping[str, Any]) -> int:
    from avo_core.eval.experiment import final_seed_range

    n = 0
    if "tune" in stages:
        n += sum(r.cells for r in plan.rows) * len(plan.tuning_seeds)
    if "final" in stages:
        n += len(plan.rows) * len(final_seed_range(cfg))
    return n


def _trials_done(plan: Plan, stages: Sequence[str], cfg: dict[str, Any], out: Path) -> int:
    """The trials of ``stages`` that ``out`` already holds (what a resume will not run again)."""
    from avo_core.eval.experiment import final_seed_range
    from avo_core.eval.report import TRIALS_FILE, ReportError, read_trials
    from sim_bridge.collect_cli import grid_cells

    def held(directory: Path, seeds: Sequence[int]) -> int:
        path = directory / TRIALS_FILE
        if not path.is_file():
            return 0
        try:
            trials, _ = read_trials(path)
        except (ReportError, OSError):
            return 0  # the evaluation itself will say what is wrong with it
        return len({int(t["seed"]) for t in trials} & set(seeds))

    n = 0
    if "tune" in stages:
        for row in plan.rows:
            for name, _, _ in grid_cells(cfg, row.grid):
                n += held(out / "tuning" / row.name / name, plan.tuning_seeds)
    if "final" in stages:
        seeds = list(final_seed_range(cfg))
        n += sum(held(out / "final" / row.name, seeds) for row in plan.rows)
    return n


def _protocol(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from avo_core.cli import main as avo_main
    from avo_core.eval.experiment import ExperimentError, actions_per_trial
    from avo_core.runtime import apply_torch_threads
    from avo_core.task import task_from_config
    from sim_bridge.collect_cli import make_env
    from sim_bridge.experiment_cli import sigterm_as_interrupt

    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        return fail("protocol", f"--params: {exc}")
    stages = list(STAGES) if args.stage == "all" else [args.stage]
    out = Path(args.out)
    try:
        plan = load_plan(args.plan, cfg, args.params)
        if "final" in stages and "tune" not in stages:
            check_tuned(plan, out)
        if stages == ["report"]:
            final_dirs(plan, out)
    except ProtocolError as exc:
        return fail("protocol", str(exc))
    apply_torch_threads(cfg)
    per_trial = actions_per_trial(task_from_config(cfg))
    total = _trials_in(plan, stages, cfg) * per_trial
    try:
        with sigterm_as_interrupt():
            if total:
                done = _trials_done(plan, stages, cfg, out) * per_trial
                with tqdm(
                    total=total,
                    initial=min(done, total),
                    desc="protocol",
                    unit="action",
                    dynamic_ncols=True,
                    mininterval=1.0,
                ) as bar:

                    def progress(trials: int, subtask: str, step: int) -> None:
                        bar.update(trials)

                    if "tune" in stages:
                        bar.set_description("protocol tune")
                        run_tune(cfg, plan, out, args.params, progress, args.workers)
                    if "final" in stages:
                        bar.set_description("protocol final")
                        run_final(plan, out, make_env, progress, args.workers)
    except KeyboardInterrupt:
        print(
            f"\navo protocol: interrupted; finished trials are kept under {out}; run the same command again "
            "to finish",
            file=sys.stderr,
        )
        return 130
    except (ProtocolError, ExperimentError, ValueError, RuntimeError, OSError) as exc:
        return fail("protocol", str(exc))
    record = _read_record(out)
    names = {r.name for r in plan.rows}
    for name, row in record.get("tuning", {}).items():
        if name not in names:
            continue
        values = ", ".join(f"{k.rsplit('.', 1)[-1]} {v:g}" for k, v in row["best"]["values"].items())
        print(
            f"avo protocol: {name}: best of {row['cells']} cells x {len(plan.tuning_seeds)} seeds: {values}"
        )
    if "report" in stages:
        try:
            argv = report_argv(plan, out, args.readme, args.params)
        except ProtocolError as exc:
            return fail("protocol", str(exc))
        return avo_main(argv)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo protocol``."""
    p = sub.add_parser(
        "protocol",
        help="the table's protocol from a plan file: each row tuned on tuning seeds, run once on the "
        "final seeds, reported",
        description="Stages: tune (every row's grid on the plan's tuning seeds, the best cell written as "
        "OUT/tuned/<method>_<budget>.yaml), final (each tuned row once on runner.protocol.final_seeds into "
        "OUT/final/), report (avo report over them into OUT/table.md). Every row's grid must have the "
        "same number of cells (equal tuning effort). Resumable: rerun the same command after an interrupt.",
    )
    p.add_argument("plan", metavar="PLAN.yaml", help="the plan (the shipped one: results/protocol.yaml)")
    p.add_argument("--out", required=True, metavar="DIR", help="protocol directory (created; resumed)")
    p.add_argument(
        "--stage", choices=("all", *STAGES), default="all", help="run one stage (default all, in order)"
    )
    p.add_argument(
        "--readme", metavar="README.md", help="the report stage also rewrites this README's results section"
    )
    p.add_argument(
        "--workers",
        type=_workers,
        default=1,
        metavar="N",
        help="processes the tuning cells and the final rows run on (default 1: in this process); "
        "use one per core, with commands.torch_threads 1",
    )
    add_params(p, "the base settings every row's grid varies")
    p.set_defaults(func=_protocol)


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of processes >= 1, got '{text}'")
    return n
