"""Data collection (docs/FORMULATION.md section 7): T.O. trials of the whole task, written as shards.

    summary = collect(cfg, "data/screwdriver_10k", trials=10000, seed=0, batch=16,
                      make_env=lambda cfg, b: BatchedScrewdriverEnv(cfg, b))

Each shard is one batch of worlds run through :func:`avo_core.eval.runner.run_batch` with
the T.O. method (J_V = 0) and the ``value.collect.budget`` iteration budget; the format is in
:mod:`avo_core.data.dataset`. A start that the simulator rejects is re-drawn by the
simulator itself (``sim.reset``); a trial whose pregrasp did not leave a stable grasp is
kept but flagged (``pregrasp_ok``), and training skips it.

Resuming: run the same collection again. Shards already complete (they load, CRCs check,
and they hold the expected seeds and configuration) are skipped; a damaged one is redone.
The directory's ``manifest.json`` records the configuration, its hash, the git commit, the
code version and the complete shards, each with its file's SHA-256 (so a copy that holds only
some shards, as git does, is checked with ``avo data-check`` and completed by the same call).
A second run with another configuration, seed, batch or budget in the same directory is refused;
``trials`` may grow between runs.

Parallelism: in-process by default (one shard at a time). With ``ray`` set, every missing
shard is a Ray task (``ray=True`` or ``""``: a local Ray instance on this machine's cores;
``ray="ADDRESS"`` (or ``"auto"``): an existing cluster, whose nodes need this package
installed). Workers return the shard's arrays and the driver writes them, so workers need no
shared file system. Each shard runs with ``value.collect.torch_threads`` torch threads in
either mode, so the same seeds give the same shards in-process and under Ray.

The simulator is passed in (``make_env``, a picklable module-level function for Ray), so
this module never imports pybullet.
"""

from __future__ import annotations

import datetime
import functools
import importlib.metadata
import math
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avo_core.data.dataset import (
    FORMAT,
    MANIFEST,
    VERSION,
    DatasetError,
    file_sha256,
    read_manifest,
    read_shard,
    rho_labels,
    shard_name,
    write_manifest,
    write_shard,
)
from avo_core.data.plans import encode_plans, plan_key, plan_meta
from avo_core.eval.runner import BatchedEnvironment, BatchOutcome, Method, run_batch
from avo_core.objects.rotations_np import tilt_from_euler
from avo_core.robots.names import FINGER_INDEX
from avo_core.task import TaskSpec, task_from_config
from avo_core.task.spec import TaskSpecError

EnvFactory = Callable[[Mapping[str, Any], int], AbstractContextManager[BatchedEnvironment]]
# (actions just executed, summed over the shard's worlds) -> None
ProgressFn = Callable[[int], None]


class CollectError(ValueError):
    """Bad collection settings, raised before any work; ``field`` names the setting."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def code_version() -> str:
    try:
        return importlib.metadata.version("avo")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@functools.lru_cache(maxsize=1)
def process_git_state() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout when this process first asked: the code it has imported,
    even if the checkout moves on during a long collection."""
    from avo_core.eval.experiment import git_state

    return git_state()


def shard_seeds(trials: int, seed: int, batch: int) -> list[list[int]]:
    """Seeds of each shard: trial k has seed ``seed + k``; shard i holds trials i*batch .. ."""
    if int(trials) < 1:
        raise CollectError(f"the number of trials must be >= 1, got {trials}", "trials")
    if int(seed) < 0:
        raise CollectError(f"the seed must be >= 0, got {seed}", "seed")
    if int(batch) < 1:
        raise CollectError(f"the batch size must be >= 1, got {batch}", "batch")
    seeds = [int(seed) + k for k in range(int(trials))]
    return [seeds[i : i + int(batch)] for i in range(0, len(seeds), int(batch))]


# Sections that decide what a trial does; the rest (ROS, hardware, value-function training and
# weights) may change between the runs of one collection.
TRIAL_SECTIONS = ("runner", "scene", "sim", "solver", "task")
# value.collect settings that change neither the trials nor the labels.
OUTPUT_SETTINGS = ("execution", "store_plans", "plan_resolution")
# Solver settings that choose how the same step is computed, not the step: the linear algebra
# (dense or structured: equal to rounding, tests/core/test_structured.py), its threads and a
# debug check, and the problem's evaluation (torch or compiled: equal to rounding,
# tests/core/test_compiled_constraints.py). A collection may be resumed or extended with them changed.
COMPUTE_SETTINGS = ("linalg", "linalg_threads", "check_sparsity", "evaluation")


def collection_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The part of the configuration the dataset's config hash covers: the sections that decide
    a trial, value.rho_max and value.collect without the settings of how shards are run and
    what they keep (``OUTPUT_SETTINGS``) and of how the solver computes its step
    (``COMPUTE_SETTINGS``), which may change on resume."""
    missing = [s for s in (*TRIAL_SECTIONS, "value") if s not in cfg]
    if missing:
        raise CollectError(f"the configuration lacks section(s) {', '.join(missing)}", "params")
    collect = {k: v for k, v in cfg["value"]["collect"].items() if k not in OUTPUT_SETTINGS}
    solver = {k: v for k, v in cfg["solver"].items() if k not in COMPUTE_SETTINGS}
    return {
        **{s: cfg[s] for s in TRIAL_SECTIONS},
        "solver": solver,
        "value": {"rho_max": cfg["value"]["rho_max"], "collect": collect},
    }


def _differing_keys(then: Any, now: Any, prefix: str = "") -> list[str]:
    """Dotted paths where two settings trees differ ("(only then)" / "(only now)" for a key one lacks)."""
    if not (isinstance(then, Mapping) and isinstance(now, Mapping)):
        return [] if then == now else [prefix.rstrip(".") or "(the whole configuration)"]
    out: list[str] = []
    for key in sorted(set(then) | set(now), key=str):
        if key not in now or key not in then:
            out.append(f"{prefix}{key} ({'only then' if key not in now else 'only now'})")
        else:
            out += _differing_keys(then[key], now[key], f"{prefix}{key}.")
    return out


def check_dataset_config(
    cfg: Mapping[str, Any], manifest: Mapping[str, Any], data_dir: str | Path, allow_mismatch: bool = False
) -> dict[str, Any]:
    """Refuse a dataset collected under other trial settings than ``cfg``'s, naming both config
    hashes and where they differ, unless ``allow_mismatch``; return what a training record keeps.

    The hash is :func:`collection_config`'s, the one ``avo collect`` writes into the manifest; a
    model trained on trials another configuration decided learns that configuration's outcomes."""
    from avo_core.eval.experiment import config_hash

    now = collection_config(cfg)
    ours, theirs = config_hash(now), manifest.get("config_hash")
    if theirs != ours and not allow_mismatch:
        then = manifest.get("config")
        if isinstance(then, Mapping):
            try:
                then = collection_config(then)
            except CollectError:
                pass  # an older layout: compare what it holds
            keys = _differing_keys(then, now)
            where = f"; they differ in {', '.join(keys[:6])}" + (
                f" and {len(keys) - 6} more" if len(keys) > 6 else ""
            )
        else:
            where = "; its manifest holds no 'config' to compare"
        raise DatasetError(
            f"{data_dir}: collected with config {theirs}, but these settings hash to {ours}{where}. "
            "Train with the parameter file it was collected with, collect again with `avo collect`, "
            "or pass --allow-config-mismatch to train on it anyway (the record keeps both hashes)"
        )
    return {"dataset_config_hash": theirs, "config_hash": ours, "config_mismatch_allowed": theirs != ours}


def actions_per_trial(task: TaskSpec) -> int:
    return sum(1 if not any(sub.mode.bits) else int(sub.horizon) for sub in task.sequence)


class _RecordingEnv:
    """Passes reset/step through and keeps, after each, the fingertip distances (B, 4) and tilt (B,)."""

    def __init__(self, env: BatchedEnvironment) -> None:
        self.env = env
        self.tip_distance: list[np.ndarray] = []
        self.tilt: list[np.ndarray] = []

    @property
    def num_worlds(self) -> int:
        return self.env.num_worlds

    def _keep(self, obs: Any) -> Any:
        e = np.asarray(obs.object_euler, dtype=np.float64)
        self.tip_distance.append(np.asarray(obs.fingertip_distance, dtype=np.float64).copy())
        self.tilt.append(tilt_from_euler(e))
        return obs

    def reset(self, seeds: Sequence[int]) -> Any:
        self.tip_distance.clear()
        self.tilt.clear()
        return self._keep(self.env.reset(seeds))

    def step(self, q_targets: np.ndarray) -> Any:
        return self._keep(self.env.step(q_targets))


def shard_arrays(
    outcome: BatchOutcome, recorder: _RecordingEnv, cfg: Mapping[str, Any], task: TaskSpec
) -> dict[str, np.ndarray]:
    """The arrays of one shard (format in :mod:`avo_core.data.dataset`) from a finished batch."""
    vcfg = cfg["value"]
    check = vcfg["collect"]["pregrasp_check"]
    tips = np.stack(recorder.tip_distance, axis=1)  # (B, 1 + actions, 4)
    tilt = np.stack(recorder.tilt, axis=1)  # (B, 1 + actions)
    fingers = [FINGER_INDEX[f] for f in task.fingers]
    arrays: dict[str, np.ndarray] = {
        "seeds": np.asarray(outcome.seeds, dtype=np.int64),
        "final_euler": np.asarray(outcome.final_euler, dtype=np.float64),
        "goal_euler": np.asarray(outcome.goal_euler, dtype=np.float64),
        "rho": rho_labels(outcome.final_euler, outcome.goal_euler, float(vcfg["rho_max"])),
        "angle": np.asarray(outcome.angle, dtype=np.float64),
        "yaw_turned": np.asarray(outcome.yaw_turned, dtype=np.float64),
        "dropped": np.asarray(outcome.dropped, dtype=bool),
        "max_tilt": np.asarray(outcome.max_tilt, dtype=np.float64),
        "final_tip_distance": np.asarray(outcome.final_tip_distance, dtype=np.float64),
        "tip_distance": tips,
        "tilt": tilt,
    }
    # The pregrasp is every leading sub-task with all fingers regrasping (one action each).
    after = 0
    for sub in task.sequence:
        if any(sub.mode.bits):
            break
        after += 1
    arrays["pregrasp_ok"] = (tips[:, after][:, fingers] <= float(check["max_tip_distance"])).all(-1) & (
        tilt[:, : after + 1].max(-1) <= float(check["max_tilt"])
    )
    for sub, rec in zip(task.sequence, outcome.records, strict=True):
        s = sub.name
        arrays[f"{s}/states"] = rec.states.astype(np.float64)
        arrays[f"{s}/targets"] = rec.targets.astype(np.float64)
        if vcfg["collect"]["store_plans"] and len(rec.plans) > 1:  # avo_core/data/plans.py
            resolution = float(vcfg["collect"]["plan_resolution"])
            arrays[plan_key(s)] = encode_plans(rec.states, rec.plans, resolution)
        arrays[f"{s}/zeta"] = np.asarray(rec.zeta, dtype=np.float64)
        arrays[f"{s}/violation"] = np.asarray(rec.violation, dtype=np.float64)
        arrays[f"{s}/iterations"] = np.asarray(rec.iterations, dtype=np.int64)
        arrays[f"{s}/plan_s"] = np.asarray(rec.plan_s, dtype=np.float64)
    return arrays


def _subtask_meta(task: TaskSpec, outcome: BatchOutcome) -> list[dict[str, Any]]:
    return [
        {
            "name": sub.name,
            "mode": list(sub.mode.bits),
            "horizon": int(sub.horizon),
            "actions": len(rec.plans),
            "knot_dim": int(rec.plans[0].shape[-1]),
        }
        for sub, rec in zip(task.sequence, outcome.records, strict=True)
    ]


def run_shard(
    cfg: Mapping[str, Any],
    seeds: Sequence[int],
    make_env: EnvFactory,
    index: int = 0,
    config_hash: str = "",
    progress: ProgressFn | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run one batch of T.O. trials and return the shard's (arrays, metadata); writes nothing.

    The same function runs in-process and as a Ray task.
    """
    commit, dirty = process_git_state()  # before any work: the code this process has imported
    threads = int(cfg["value"]["collect"]["torch_threads"])
    previous = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    try:
        task = task_from_config(cfg)
        budget = str(cfg["value"]["collect"]["budget"])

        def on_step(name: str, step: int, _: Any) -> None:
            if progress is not None:
                progress(len(seeds))

        with make_env(cfg, len(seeds)) as env:
            recorder = _RecordingEnv(env)
            outcome = run_batch(recorder, cfg, task, list(seeds), Method("to"), budget, on_step=on_step)
        arrays = shard_arrays(outcome, recorder, cfg, task)
    finally:
        torch.set_num_threads(previous)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "index": int(index),
        "seeds": [int(s) for s in seeds],
        "config_hash": config_hash,
        "budget": budget,
        "rho_max": float(cfg["value"]["rho_max"]),
        "subtasks": _subtask_meta(task, outcome),
        **(
            {"plans": plan_meta(float(cfg["value"]["collect"]["plan_resolution"]))}
            if cfg["value"]["collect"]["store_plans"]
            else {}
        ),
        "wall_s": time.perf_counter() - t0,
        "worker": {
            "host": platform.node(),
            "pid": os.getpid(),
            "code_version": code_version(),
            "git_commit": commit,
            "git_dirty": dirty,
            "torch_threads": threads,
        },
    }
    return arrays, meta


def _ray_shard(
    cfg: Mapping[str, Any],
    seeds: list[int],
    make_env: EnvFactory,
    index: int,
    config_hash: str,
    reporter: Any = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A shard as a Ray task; ``reporter`` (an actor handle) hears of every executed action."""

    def report(actions: int) -> None:
        if reporter is not None:
            reporter.add.remote(index, actions)

    return run_shard(cfg, seeds, make_env, index=index, config_hash=config_hash, progress=report)


class _ActionCounter:
    """Ray actor: executed actions per shard index since the driver last asked."""

    def __init__(self) -> None:
        self.counts: dict[int, int] = {}

    def add(self, index: int, actions: int) -> None:
        self.counts[index] = self.counts.get(index, 0) + int(actions)

    def take(self) -> dict[int, int]:
        counts, self.counts = self.counts, {}
        return counts


@dataclass
class CollectionPlan:
    """A checked collection: what to run, what is already there, and the manifest to keep."""

    cfg: Mapping[str, Any]
    out: Path
    shards: list[list[int]]  # seeds per shard index
    missing: list[int]  # shard indices still to run
    redone: list[str]  # damaged shard files that will be rewritten
    manifest: dict[str, Any]
    actions_per_trial: int

    @property
    def trials_missing(self) -> int:
        return sum(len(self.shards[i]) for i in self.missing)


def prepare_collection(
    cfg: Mapping[str, Any], out_dir: str | Path, trials: int, seed: int = 0, batch: int | None = None
) -> CollectionPlan:
    """Check the settings and read what ``out_dir`` holds, before any trial runs."""
    from avo_core.eval.experiment import check_output_dir, config_hash

    if batch is None:
        try:
            batch = int(cfg["value"]["collect"]["batch"])
        except (TypeError, ValueError):
            raise CollectError(
                f"value.collect.batch must be an integer, got {cfg['value']['collect']['batch']!r}", "params"
            ) from None
    batch = int(batch)
    shards = shard_seeds(trials, seed, batch)
    budget = str(cfg["value"]["collect"]["budget"])
    if budget not in cfg["solver"]["budgets"]:
        raise CollectError(
            f"value.collect.budget '{budget}' is not a budget of solver.budgets "
            f"({', '.join(sorted(cfg['solver']['budgets']))})",
            "params",
        )
    try:
        task = task_from_config(cfg)  # a bad task section is refused before --out is made
    except TaskSpecError as exc:
        raise CollectError(str(exc), "params") from None
    try:
        out = check_output_dir(out_dir)
    except ValueError as exc:
        raise CollectError(str(exc), "out") from None
    digest = config_hash(collection_config(cfg))
    settings = {"seed": int(seed), "batch": batch, "budget": budget, "config_hash": digest}
    old: dict[str, Any] | None = None
    if (out / MANIFEST).exists():
        try:
            old = read_manifest(out)
        except DatasetError as exc:
            raise CollectError(f"{exc}; choose another --out", "out") from None
        theirs = {k: old.get(k) for k in settings}
        if theirs != settings:
            raise CollectError(
                f"{out / MANIFEST} was made with {theirs}; this run is {settings}. Resume with the same "
                "--seed, --batch and --params, or choose another --out",
                "out",
            )
        recorded = {int(s["index"]): s for s in old.get("shards", [])}
    elif any(out.glob("shard_*.npz")):
        raise CollectError(f"{out} holds shards but no {MANIFEST}; choose another --out", "out")
    else:
        recorded = {}
    for stale in out.glob(".shard_*.tmp-*"):  # left by a process killed while writing
        stale.unlink()
    missing: list[int] = []
    redone: list[str] = []
    kept: list[dict[str, Any]] = []
    for i, seeds in enumerate(shards):
        path = out / shard_name(i)
        if not path.exists():
            missing.append(i)
            continue
        try:
            sh = read_shard(path, keys=["seeds"], expect_seeds=seeds, expect_config_hash=digest)
        except DatasetError:
            redone.append(path.name)
            path.unlink()
            missing.append(i)
            continue
        entry = recorded.get(i)
        if entry is None or entry.get("sha256") != file_sha256(path):  # a shard made or replaced since
            entry = _shard_entry(i, seeds, sh.meta, path)
        kept.append(entry)
    commit, dirty = process_git_state()
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "description": "avo data collection: T.O. trials, per-sub-task trajectories and rho labels; "
        "format in avo_core/data/dataset.py",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **settings,
        "trials": int(trials),
        "subtasks": [s.name for s in task.sequence],
        "git_commit": commit,
        "git_dirty": dirty,
        "code_version": code_version(),
        "config": cfg,
        "shards": kept,
    }
    if old is not None:
        manifest["created"] = old.get("created", manifest["created"])
        manifest["trials"] = max(int(trials), int(old.get("trials", 0)))
    return CollectionPlan(cfg, out, shards, missing, redone, manifest, actions_per_trial(task))


def _shard_entry(index: int, seeds: Sequence[int], meta: Mapping[str, Any], path: Path) -> dict[str, Any]:
    return {
        "index": int(index),
        "file": shard_name(index),
        "sha256": file_sha256(path),
        "trials": len(seeds),
        "first_seed": int(seeds[0]),
        "last_seed": int(seeds[-1]),
        "wall_s": float(meta.get("wall_s", 0.0)),
        "worker": meta.get("worker", {}),
    }


@dataclass
class CollectSummary:
    out: Path
    trials: int  # trials requested
    trials_done: int  # trials in complete shards now
    trials_run: int  # trials run by this call
    shards_run: list[int] = field(default_factory=list)
    failed: dict[int, str] = field(default_factory=dict)  # shard index -> error
    redone: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def trials_per_hour(self) -> float:
        return 3600.0 * self.trials_run / self.wall_s if self.wall_s > 0 and self.trials_run else math.nan

    @property
    def complete(self) -> bool:
        return self.trials_done >= self.trials and not self.failed


class _Driver:
    """Writes finished shards and keeps the manifest current."""

    def __init__(self, plan: CollectionPlan) -> None:
        self.plan = plan
        self.warned = False
        self.summary = CollectSummary(
            plan.out,
            trials=sum(len(s) for s in plan.shards),
            trials_done=sum(e["trials"] for e in plan.manifest["shards"]),
            trials_run=0,
            redone=list(plan.redone),
        )
        write_manifest(plan.out, self._manifest())

    def _manifest(self) -> dict[str, Any]:
        m = self.plan.manifest
        m["shards"] = sorted(m["shards"], key=lambda e: e["index"])
        m["trials_done"] = sum(e["trials"] for e in m["shards"])
        m["complete"] = m["trials_done"] >= m["trials"]
        m["updated"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        return m

    def finished(self, index: int, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        seeds = self.plan.shards[index]
        if [int(s) for s in arrays["seeds"]] != seeds:
            raise RuntimeError(
                f"shard {index} came back with seeds {arrays['seeds'][:4]}..., expected {seeds[:4]}..."
            )
        path = write_shard(self.plan.out / shard_name(index), arrays, meta)
        theirs = meta.get("worker", {}).get("git_commit")
        if theirs != self.plan.manifest["git_commit"] and not self.warned:
            self.warned = True
            print(
                f"avo collect: warning: shard {index} was made by code at commit {theirs} on "
                f"{meta.get('worker', {}).get('host')}, this checkout is at "
                f"{self.plan.manifest['git_commit']} (the manifest's shard entries record each "
                "worker's commit)",
                file=sys.stderr,
            )
        self.plan.manifest["shards"].append(_shard_entry(index, seeds, meta, path))
        write_manifest(self.plan.out, self._manifest())
        self.summary.trials_done += len(seeds)
        self.summary.trials_run += len(seeds)
        self.summary.shards_run.append(index)

    def failed(self, index: int, error: BaseException) -> None:
        self.summary.failed[index] = f"{type(error).__name__}: {error}"
        limit = int(self.plan.cfg["value"]["collect"]["execution"]["max_failed_shards"])
        if len(self.summary.failed) > limit:
            raise RuntimeError(
                f"{len(self.summary.failed)} shards failed (more than "
                f"value.collect.execution.max_failed_shards = {limit}); "
                f"last: shard {index}: {self.summary.failed[index]}"
            ) from error


def _bar(plan: CollectionPlan, show: bool) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=plan.trials_missing * plan.actions_per_trial,
        desc="collect",
        unit="action",
        dynamic_ncols=True,
        mininterval=1.0,
        disable=not show,
    )


def run_collection(
    plan: CollectionPlan, make_env: EnvFactory, ray: bool | str | None = None, progress: bool = True
) -> CollectSummary:
    """Run the plan's missing shards in-process (``ray`` None/False) or as Ray tasks."""
    driver = _Driver(plan)
    t0 = time.perf_counter()
    try:
        with _bar(plan, progress) as bar:

            def tick(done_trials: int) -> None:
                bar.update(done_trials)
                bar.set_postfix_str(
                    f"{driver.summary.trials_done}/{driver.summary.trials} trials", refresh=False
                )

            if ray is None or ray is False:
                for index in plan.missing:
                    try:
                        arrays, meta = run_shard(
                            plan.cfg, plan.shards[index], make_env, index, plan.manifest["config_hash"], tick
                        )
                    except (RuntimeError, ValueError, OSError) as exc:
                        driver.failed(index, exc)
                        continue
                    driver.finished(index, arrays, meta)
                    tick(0)
            else:
                _run_ray(plan, make_env, driver, "" if ray is True else str(ray), bar)
    finally:
        driver.summary.wall_s = time.perf_counter() - t0
    return driver.summary


def _run_ray(plan: CollectionPlan, make_env: EnvFactory, driver: _Driver, address: str, bar: Any) -> None:
    try:
        import ray
    except ImportError:
        raise CollectError(
            "--ray needs the ray package: pip install 'avo[ray]' (or pip install ray)", "ray"
        ) from None
    started = False
    if not ray.is_initialized():
        # ray.init replaces the process's SIGTERM handler with one that exits at once (status
        # 15, no message); the caller's (the CLI turns SIGTERM into an interrupt, which keeps the
        # complete shards and says so) is put back.
        main = threading.current_thread() is threading.main_thread()
        handler = signal.getsignal(signal.SIGTERM) if main else None
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False)
        started = True
        if handler is not None and signal.getsignal(signal.SIGTERM) is not handler:
            signal.signal(signal.SIGTERM, handler)
    try:
        ccfg = plan.cfg["value"]["collect"]["execution"]
        task = ray.remote(num_cpus=float(ccfg["ray_num_cpus"]), max_retries=int(ccfg["ray_max_retries"]))(
            _ray_shard
        )
        cfg_ref: Any = ray.put(dict(plan.cfg))
        counter: Any = ray.remote(num_cpus=0)(_ActionCounter).remote()
        pending = {
            task.remote(cfg_ref, plan.shards[i], make_env, i, plan.manifest["config_hash"], counter): i
            for i in plan.missing
        }
        shown = dict.fromkeys(plan.missing, 0)  # actions of each shard already on the bar

        def show(index: int, actions: int) -> None:
            bar.update(actions)
            shown[index] += actions

        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
                for index, actions in ray.get(counter.take.remote()).items():
                    show(index, actions)
                for ref in ready:
                    index = pending.pop(ref)
                    try:
                        arrays, meta = ray.get(ref)
                    except (ray.exceptions.RayError, RuntimeError, ValueError, OSError) as exc:
                        show(index, -shown[index])
                        driver.failed(index, exc)
                        continue
                    driver.finished(index, arrays, meta)
                    show(index, len(plan.shards[index]) * plan.actions_per_trial - shown[index])
                    bar.set_postfix_str(
                        f"{driver.summary.trials_done}/{driver.summary.trials} trials", refresh=False
                    )
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    finally:
        if started:
            ray.shutdown()


def collect(
    cfg: Mapping[str, Any],
    out_dir: str | Path,
    trials: int,
    seed: int,
    batch: int | None,
    make_env: EnvFactory,
    ray: bool | str | None = None,
    progress: bool = True,
) -> CollectSummary:
    """prepare_collection + run_collection: collect ``trials`` T.O. trials into ``out_dir``, resuming."""
    plan = prepare_collection(cfg, out_dir, trials, seed, batch)
    return run_collection(plan, make_env, ray=ray, progress=progress)
