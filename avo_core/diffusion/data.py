"""Diffusion training trajectories from a dataset of ``avo collect`` (format: avo_core/data/dataset.py).

One trajectory per trial and sub-task: the executed knot states ``<s>/states[:, 1:]`` (H, 15)
and the executed joint steps dq_t = planned(target_t) - q_t (H, 12), conditioned on the start
state ``<s>/states[:, 0]`` and zeta. The paper's augmentation (at every step, the executed
prefix plus the planned remainder) needs the plans, which a dataset has only when collected
with ``value.collect.store_plans``; when present (``<s>/planned``), each step's trajectory is
added as one more sample (its joint steps from the stored plan's knots).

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
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("states", "targets", "zeta", "rho", "dropped", "ok", "seeds")
    }
    planned: list[np.ndarray] = []
    knots: list[np.ndarray] = []
    for f in files:
        sh = read_shard(f, keys=keys)
        parts["states"].append(sh.arrays[f"{subtask}/states"])
        parts["targets"].append(sh.arrays[f"{subtask}/targets"])
        parts["zeta"].append(sh.arrays[f"{subtask}/zeta"])
        parts["rho"].append(sh.arrays["rho"])
        parts["dropped"].append(sh.arrays["dropped"])
        parts["ok"].append(sh.arrays["pregrasp_ok"])
        parts["seeds"].append(sh.arrays["seeds"])
        if f"{subtask}/planned" in _array_names(f):
            full = read_shard(f, keys=[f"{subtask}/planned", f"{subtask}/plan_knots"])
            planned.append(full.arrays[f"{subtask}/planned"])
            knots.append(full.arrays[f"{subtask}/plan_knots"])
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    states = cat["states"].astype(np.float64)  # (n, H + 1, S)
    if states.shape[1] < 3:
        raise DatasetError(
            f"{data_dir}: sub-task '{subtask}' executes {states.shape[1] - 1} action(s) per trial; "
            f"the diffusion "
            f"model needs a receding-horizon sub-task (regrasp, turn)"
        )
    dcfg = cfg["diffusion"]
    hold = cfg["value"]["train"]["holdout_seeds"]
    first, count = int(hold["first"]), int(hold["count"])
    seeds = cat["seeds"]
    kept = (
        (cat["rho"] <= float(dcfg["rho_successful"]))
        & ~cat["dropped"].astype(bool)
        & cat["ok"].astype(bool)
        & ~((seeds >= first) & (seeds < first + count))
    )
    rows = np.flatnonzero(kept)
    q_targets = cat["targets"][:, :, list(PLANNED_JOINTS)].astype(np.float64)
    dq = q_targets - states[:, :-1, :12]
    start = [states[rows, 0]]
    st = [states[rows, 1:]]
    dqs = [dq[rows]]
    zeta = [cat["zeta"][rows]]
    trial = [rows]
    augmented = len(planned) == len(files) and bool(planned)
    if augmented:
        pl = np.concatenate(planned)[rows]  # (n, A, H + 1, S): executed prefix + planned remainder
        pk = np.concatenate(knots)[rows]  # (n, A, H, nv): step k's plan in its first H - k rows
        horizon = pl.shape[2] - 1
        for k in range(pl.shape[1]):
            step_dq = dq[rows].copy()
            step_dq[:, k:] = pk[:, k, : horizon - k, 15:27]
            start.append(pl[:, k, 0])
            st.append(pl[:, k, 1:])
            dqs.append(step_dq)
            zeta.append(cat["zeta"][rows])
            trial.append(rows)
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


def _array_names(path: Path) -> set[str]:
    with np.load(path, allow_pickle=False) as npz:
        return set(npz.files)
