"""``avo collect`` (T.O. trials into a value-function dataset) and ``avo grid-search`` (alpha, beta).

``avo collect --trials 10000 --out data/screwdriver_10k --ray`` runs trials 0..9999 as shards of
``--batch`` worlds (:mod:`avo_core.data.collect`), one Ray task per shard on this machine's
cores (``--ray ADDRESS``: an existing cluster; no ``--ray``: in-process, one shard at a time).
Rerunning the same command after an interrupt runs only the missing shards.

``avo grid-search --mode turn --alphas 1,3.3,10 --betas 0,5.4,50 --trials 5 --out runs/grid``
evaluates method ``avo`` with each (alpha, beta) of one mode (the other mode keeps its
configured weights), and ``--set KEY=V1,V2`` sweeps any numeric setting (T.O.'s cost weights),
on the same tuning seeds through ``avo_core.eval.experiment.evaluate``, one resumable
evaluation directory per cell, and writes ``grid.json`` with the table. Seeds below
``runner.protocol.tuning_seed_min`` (the final evaluation's) are refused.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from pathlib import Path
from typing import Any

from avo_core.cli import add_budget, add_method, add_params, fail
from avo_core.config import ConfigError, load_config
from sim_bridge.experiment_cli import sigterm_as_interrupt


def make_env(cfg: Any, num_worlds: int) -> Any:
    """The simulator for one shard (module level, so Ray can ship it by reference)."""
    from sim_bridge.batched import BatchedScrewdriverEnv

    return BatchedScrewdriverEnv(cfg, num_worlds)


_COLLECT_FLAGS = {"trials": "--trials", "seed": "--seed", "batch": "--batch", "out": "--out", "ray": "--ray"}


def _collect(args: argparse.Namespace) -> int:
    from avo_core.data.collect import CollectError, prepare_collection, run_collection

    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        return fail("collect", f"--params: {exc}")
    try:
        plan = prepare_collection(cfg, args.out, args.trials, args.seed, args.batch)
    except CollectError as exc:
        flag = _COLLECT_FLAGS.get(exc.field or "", "--params" if exc.field == "params" else "")
        return fail("collect", f"{flag}: {exc}" if flag else str(exc))
    if args.ray is not None:
        try:
            import ray  # noqa: F401
        except ImportError:
            return fail("collect", "--ray: the ray package is not installed: pip install 'avo[ray]'")
    where = (
        "in-process"
        if args.ray is None
        else (f"on the Ray cluster at {args.ray}" if args.ray else "on local Ray")
    )
    total = len(plan.shards)
    have = total - len(plan.missing)
    print(
        f"avo collect: seeds {args.seed}..{args.seed + args.trials - 1}, shards of "
        f"{len(plan.shards[0])}: {have} of {total} shards already in {plan.out}, running "
        f"{len(plan.missing)} ({plan.trials_missing} trials) {where}, torch threads "
        f"{plan.cfg['value']['collect']['torch_threads']} per shard (value.collect.torch_threads)"
        + (f"; redoing damaged {', '.join(plan.redone)}" if plan.redone else ""),
        flush=True,
    )
    try:
        with sigterm_as_interrupt():
            summary = run_collection(
                plan, make_env, ray=None if args.ray is None else args.ray, progress=not args.no_progress
            )
    except KeyboardInterrupt:
        print(
            f"\navo collect: interrupted; the complete shards are kept in {plan.out} (manifest.json). "
            "Run the same command again to collect the rest.",
            file=sys.stderr,
        )
        return 130
    except (CollectError, RuntimeError, ValueError, OSError) as exc:
        return fail("collect", f"stopped: {exc} (complete shards are kept in {plan.out})")
    rate = summary.trials_per_hour
    print(
        f"avo collect: {summary.trials_done} of {summary.trials} trials in {plan.out}; this run: "
        f"{summary.trials_run} trials in {summary.wall_s:.0f} s"
        + (f" ({rate:.1f} trials per hour)" if summary.trials_run else "")
    )
    if summary.failed:
        for index, error in sorted(summary.failed.items()):
            print(f"avo collect: shard {index} failed: {error}", file=sys.stderr)
        return fail("collect", "some shards failed; run the same command again to retry them", 1)
    return 0


def _floats(text: str, flag: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise ValueError(f"{flag}: expected one or more finite numbers >= 0, got {text!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"{flag}: a value is given twice in {text!r}; each cell is evaluated once")
    return values


def cell_name(values: dict[str, float]) -> str:
    """A cell's directory: ``alpha_A_beta_B`` for a value mode's weights, else ``<key>_<v>`` per
    swept key (its last dotted part), joined by ``__``."""
    keys = list(values)
    if len(keys) == 2 and keys[0].endswith(".alpha") and keys[1].endswith(".beta"):
        return f"alpha_{values[keys[0]]:g}_beta_{values[keys[1]]:g}"
    return "__".join(f"{k.rsplit('.', 1)[-1]}_{v:g}" for k, v in values.items())


def _numeric(value: Any) -> bool:
    """A number, or a string YAML 1.1 reads for one (1.0e6)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


def _get(cfg: Any, key: str) -> Any:
    node = cfg
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ValueError(f"--set: '{key}' is not a setting of the configuration (no '{part}')")
        node = node[part]
    return node


def _set(cfg: dict[str, Any], key: str, value: float) -> None:
    *path, last = key.split(".")
    node = cfg
    for part in path:
        node = node[part]
    node[last] = value


def parse_axes(cfg: dict[str, Any], sets: list[str], mode: str | None, alphas: str | None, betas: str | None):
    """The grid's axes, dotted config key -> values: ``--alphas``/``--betas`` of ``--mode`` first,
    then each ``--set KEY=V1,V2``; every key must be a numeric setting of ``cfg``."""
    axes: dict[str, list[float]] = {}
    if alphas is not None or betas is not None:
        if mode is None:
            raise ValueError("--mode: --alphas and --betas vary the weights of one value mode; name it")
        if mode not in cfg["value"]["modes"]:
            raise ValueError(f"--mode: unknown mode '{mode}'; configured: {', '.join(cfg['value']['modes'])}")
        if alphas is None or betas is None:
            raise ValueError("--alphas and --betas go together (one value each keeps a weight fixed)")
        axes[f"value.modes.{mode}.alpha"] = _floats(alphas, "--alphas")
        axes[f"value.modes.{mode}.beta"] = _floats(betas, "--betas")
    for item in sets:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set: expected KEY=V1,V2,... (a dotted config key), got {item!r}")
        current = _get(cfg, key)
        if not _numeric(current):
            raise ValueError(f"--set: '{key}' is not a number (it is {current!r}); only numbers are swept")
        if key in axes:
            raise ValueError(f"--set: '{key}' is swept twice")
        axes[key] = _floats(text, f"--set {key}")
    if not axes:
        raise ValueError("nothing to sweep: give --mode with --alphas and --betas, or --set KEY=V1,V2")
    return axes


def check_tuning_seeds(cfg: dict[str, Any], seeds: list[int]) -> None:
    """Tuning runs only on tuning seeds (runner.protocol.tuning_seed_min and up): the final
    evaluation's seeds are never used to choose a setting."""
    low = int(cfg["runner"]["protocol"]["tuning_seed_min"])
    if min(seeds) < low:
        raise ValueError(
            f"--seed: tuning runs only on tuning seeds >= {low} (runner.protocol.tuning_seed_min); "
            f"seeds {min(seeds)}..{max(seeds)} include the final evaluation's. Use --seed {low} or above"
        )


def grid_cells(
    cfg: dict[str, Any], axes: dict[str, list[float]]
) -> list[tuple[str, dict[str, float], dict[str, Any]]]:
    """Every combination of the ``axes`` values, in grid order: (its directory name, the values,
    ``cfg`` with them set)."""
    import itertools

    keys = list(axes)
    cells = []
    for combo in itertools.product(*(axes[k] for k in keys)):
        values = dict(zip(keys, (float(v) for v in combo), strict=True))
        cell = copy.deepcopy(cfg)
        for key, value in values.items():
            _set(cell, key, value)
        cells.append((cell_name(values), values, cell))
    return cells


def grid_search(
    cfg: dict[str, Any],
    axes: dict[str, list[float]],
    seeds: list[int],
    budget: str,
    out_dir: str | Path,
    method: str = "avo",
    batch: int | None = None,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Evaluate ``method`` for every combination of the ``axes`` values on the same seeds; one row
    per cell, best first (lowest drop rate, then lowest median angle difference). Writes DIR/grid.json."""
    from avo_core.eval.experiment import evaluate

    check_tuning_seeds(cfg, seeds)
    out = Path(out_dir)
    rows = []
    for name, values, cell in grid_cells(cfg, axes):
        summary = evaluate(cell, method, budget, seeds, out / name, make_env, batch=batch, progress=progress)
        row: dict[str, Any] = {"values": values, "dir": name}
        for key, value in values.items():
            if key.startswith("value.modes.") and key.endswith((".alpha", ".beta")):
                row[key.rsplit(".", 1)[-1]] = value
        for k in ("trials", "drop_rate", "median_angle_deg", "mean_plan_s_per_action"):
            row[k] = summary.get(k)
        rows.append(row)
    rows.sort(key=lambda r: (r["drop_rate"], r["median_angle_deg"]))
    out.mkdir(parents=True, exist_ok=True)
    record = {"axes": axes, "method": method, "budget": budget, "seeds": seeds, "cells": rows}
    (out / "grid.json").write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    return rows


def _grid_search(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from avo_core.eval.experiment import ExperimentError, actions_per_trial, check_settings, trial_seeds
    from avo_core.eval.paper import method_label
    from avo_core.runtime import apply_torch_threads, default_budget, threads_note
    from avo_core.task import task_from_config

    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        return fail("grid-search", f"--params: {exc}")
    try:
        threads = apply_torch_threads(cfg)
        budget = args.budget or default_budget(cfg)
        axes = parse_axes(cfg, args.set or [], args.mode, args.alphas, args.betas)
        seeds = trial_seeds(args.seed, args.trials)
        check_tuning_seeds(cfg, seeds)
        check_settings(cfg, args.method, budget, seeds, args.batch)  # before the progress bar
        per_trial = actions_per_trial(task_from_config(cfg))
    except ExperimentError as exc:
        return fail("grid-search", f"--{exc.field}: {exc}" if exc.field else str(exc))
    except ValueError as exc:
        return fail("grid-search", str(exc))
    cells = math.prod(len(v) for v in axes.values())
    total = cells * len(seeds) * per_trial
    try:
        with (
            sigterm_as_interrupt(),
            tqdm(
                total=total, desc=f"grid {args.method}", unit="action", dynamic_ncols=True, mininterval=1.0
            ) as bar,
        ):
            rows = grid_search(
                cfg,
                axes,
                seeds,
                budget,
                args.out,
                method=args.method,
                batch=args.batch,
                progress=lambda trials, sub, step: bar.update(trials),
            )
    except KeyboardInterrupt:
        print(
            f"\navo grid-search: interrupted; finished trials are kept under {args.out}; run the same "
            "command again to finish",
            file=sys.stderr,
        )
        return 130
    except ExperimentError as exc:
        return fail("grid-search", f"--{exc.field}: {exc}" if exc.field else str(exc))
    except (ValueError, RuntimeError, OSError) as exc:
        return fail("grid-search", str(exc))
    print(
        f"avo grid-search: {method_label(args.method)}, {budget} budget, {len(seeds)} seed(s) per cell, "
        f"{threads_note(threads)}"
    )
    width = max(len(k) for k in axes)
    for r in rows:
        cells_text = ", ".join(f"{k.rsplit('.', 1)[-1]} {v:g}" for k, v in r["values"].items())
        print(
            f"  {cells_text:<{width}}  drops {100 * r['drop_rate']:>3.0f}%  "
            f"median angle {r['median_angle_deg']:>5.1f} deg  {r['mean_plan_s_per_action']:.2f} s/action"
        )
    best = rows[0]
    print(
        "avo grid-search: best "
        + ", ".join(f"{k} {v:g}" for k, v in best["values"].items())
        + f"; wrote {Path(args.out) / 'grid.json'}"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo collect`` and ``avo grid-search``."""
    p = sub.add_parser(
        "collect",
        help="run T.O. trials (pregrasp, regrasp, turn) and write a sharded value-function dataset",
        description="Trial k uses seed S + k; one shard per batch of B worlds. Rerunning the same command "
        "after an interrupt skips the complete shards and redoes damaged ones. "
        "Format: avo_core/data/dataset.py.",
    )
    p.add_argument("--trials", type=int, required=True, help="number of trials N")
    p.add_argument(
        "--out", required=True, metavar="DIR", help="dataset directory (created; resumed if it exists)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first trial (default 0)")
    p.add_argument("--batch", type=int, default=None, help="trials per shard (default value.collect.batch)")
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run the shards as Ray tasks: on a local Ray instance without ADDRESS, else on the cluster at "
        "ADDRESS ('auto': the one RAY_ADDRESS names); needs pip install 'avo[ray]'",
    )
    add_params(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_collect)

    g = sub.add_parser(
        "grid-search",
        help="tune a method's settings over a grid, on tuning seeds only",
        description="Each cell is an `avo evaluate` of the same seeds into DIR/<cell> (resumable); "
        "DIR/grid.json holds the table, best first (drop rate, then median angle difference). The axes: "
        "--alphas and --betas of a value --mode (alpha_A_beta_B cells), and/or --set KEY=V1,V2 for any "
        "numeric setting (e.g. --set task.costs.goal_final=10,30 for T.O.). Seeds must be tuning seeds "
        "(runner.protocol.tuning_seed_min and up).",
    )
    g.add_argument("--mode", help="the value mode whose alpha and beta vary (regrasp, turn)")
    g.add_argument("--alphas", help="comma-separated alpha values (with --mode)")
    g.add_argument("--betas", help="comma-separated beta values (with --mode)")
    g.add_argument(
        "--set",
        action="append",
        metavar="KEY=V1,V2",
        help="sweep a numeric config setting (dotted key) over these values; repeatable",
    )
    g.add_argument("--trials", type=int, default=5, help="seeds per cell (default 5)")
    g.add_argument("--seed", type=int, default=2000, help="first seed, a tuning seed (default 2000)")
    add_budget(g)
    add_method(g, default="avo")
    g.add_argument("--batch", type=int, default=None, help="worlds per batch (default: all seeds of a cell)")
    g.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_params(g)
    g.set_defaults(func=_grid_search)
