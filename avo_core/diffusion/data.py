"""Diffusion training trajectories from a dataset of ``avo collect`` (format: avo_core/data/dataset.py).

One trajectory per trial and sub-task: the executed knot states ``<s>/states[:, 1:]`` (H, 15)
and the executed joint steps dq_t = planned(target_t) - q_t (H, 12), conditioned on the start
state ``<s>/states[:, 0]`` and zeta. The paper's augmentation (at every step k, the executed
prefix plus the planned remainder) needs the plans, which a dataset has only when collected
with ``value.collect.store_plans`` (``<s>/plan``, avo_core/data/plans.py; older shards'
``<s>/planned`` and ``<s>/plan_knots`` are read too); when every shard has them, each step's
trajectory is one more sample: the executed states 1..k and joint steps 0..k-1, then step k's
plan (its H - k knot states and joint steps, within ``value.collect.plan_resolution`` / 2 of
the planner's). A step whose plan was stored as invalid (non-finite) gives no sample.

Trials kept: rho <= ``diffusion.rho_successful`` (the paper's 1.0), not dropped, pregrasp ok,
and seeds outside ``value.train.holdout_seeds`` (the evaluation's seeds).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avo_core.data.dataset import DatasetError, complete_shards, read_manifest, read_shard
from avo_core.data.plans import plan_arrays, read_plans
from avo_core.robots.allegro import PLANNED_JOINTS


@dataclass
class DiffusionTrajectories:
    """start (K, S), states (K, H, S), dq (K, H, A), zeta (K,), trial (K,) row of the trial in ``seeds``.

    seeds (n,), rho (n,), kept (n,) bool: every trial of the dataset and whether it passed the filter.
    """

    subtask: str
    start: np.ndarray
    states: np.ndarray
    dq: np.ndarray
    zeta: np.ndarray
    trial: np.ndarray
    seeds: np.ndarray
    rho: np.ndarray
    kept: np.ndarray
    augmented: bool

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def rows_of_trials(self, trials: np.ndarray) -> np.ndarray:
        """Indices of the samples of the given trial rows."""
        return np.flatnonzero(np.isin(self.trial, trials))


def load_trajectories(cfg: Mapping[str, Any], data_dir: str | Path, subtask: str) -> DiffusionTrajectories:
    """The kept trials' trajectories of ``subtask`` (see the module docstring)."""
    manifest = read_manifest(data_dir)
    if subtask not in manifest.get("subtasks", []):
        raise DatasetError(
            f"{data_dir}: the dataset has no sub-task '{subtask}' "
            f"(it has {', '.join(manifest.get('subtasks', []))})"
        )
    files = complete_shards(data_dir)
    if not files:
        raise DatasetError(f"{data_dir}: the dataset has no complete shard yet")
    keys = [f"{subtask}/states", f"{subtask}/targets", f"{subtask}/zeta", "rho", "dropped", "pregrasp_ok"]
    names = ("states", "targets", "zeta", "rho", "seeds", "kept")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in names}
    plans: list[np.ndarray] = []  # of the kept trials only
    for f in files:
        sh = read_shard(f, keys=keys, optional=plan_arrays(subtask))
        a = sh.arrays
        kept = _kept(cfg, a["rho"], a["dropped"], a["pregrasp_ok"], a["seeds"])
        for name in ("states", "targets", "zeta"):
            parts[name].append(a[f"{subtask}/{name}"])
        parts["rho"].append(a["rho"])
        parts["seeds"].append(a["seeds"])
        parts["kept"].append(kept)
        plan = read_plans(sh, subtask)  # (B, A, H, 27) or None
        if plan is not None:
            plans.append(plan[kept])
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    states = cat["states"].astype(np.float64)  # (n, H + 1, S)
    if states.shape[1] < 3:
        raise DatasetError(
            f"{data_dir}: sub-task '{subtask}' executes {states.shape[1] - 1} action(s) per trial; "
            f"the diffusion "
            f"model needs a receding-horizon sub-task (regrasp, turn)"
        )
    seeds, kept = cat["seeds"], cat["kept"]
    rows = np.flatnonzero(kept)
    q_targets = cat["targets"][:, :, list(PLANNED_JOINTS)].astype(np.float64)
    dq = q_targets - states[:, :-1, :12]
    start = [states[rows, 0]]
    st = [states[rows, 1:]]
    dqs = [dq[rows]]
    zeta = [cat["zeta"][rows]]
    trial = [rows]
    augmented = len(plans) == len(files) and bool(plans)
    if augmented:
        pk = np.concatenate(plans)  # (len(rows), A, H, 27): step k's plan in its first H - k rows
        horizon = pk.shape[2]
        for k in range(pk.shape[1]):
            plan = pk[:, k, : horizon - k]
            ok = np.isfinite(plan).all(axis=(1, 2))
            step_dq = dq[rows].copy()
            step_dq[:, k:] = plan[..., 15:]
            start.append(states[rows, 0][ok])
            st.append(np.concatenate([states[rows, 1 : k + 1], plan[..., :15]], axis=1)[ok])
            dqs.append(step_dq[ok])
            zeta.append(cat["zeta"][rows][ok])
            trial.append(rows[ok])
    return DiffusionTrajectories(
        subtask=subtask,
        start=np.concatenate(start),
        states=np.concatenate(st),
        dq=np.concatenate(dqs),
        zeta=np.concatenate(zeta).astype(np.float64),
        trial=np.concatenate(trial),
        seeds=seeds,
        rho=cat["rho"],
        kept=kept,
        augmented=augmented,
    )


def _kept(
    cfg: Mapping[str, Any], rho: np.ndarray, dropped: np.ndarray, pregrasp_ok: np.ndarray, seeds: np.ndarray
) -> np.ndarray:
    """The training filter of the module docstring, per trial: (n,) arrays -> (n,) bool."""
    hold = cfg["value"]["train"]["holdout_seeds"]
    first, count = int(hold["first"]), int(hold["count"])
    return np.asarray(
        (rho <= float(cfg["diffusion"]["rho_successful"]))
        & ~dropped.astype(bool)
        & pregrasp_ok.astype(bool)
        & ~((seeds >= first) & (seeds < first + count))
    )
