"""Training a value-function ensemble on a collected dataset (docs/FORMULATION.md section 6).

    result = train_from_dataset(cfg, "data/screwdriver_10k", "turn", "runs/turn.pt", seed=0)

A dataset whose manifest's config hash is not ``cfg``'s (another configuration decided its trials)
is refused, naming both hashes and where they differ, unless ``allow_config_mismatch=True``
(``avo train --allow-config-mismatch``); the 2,000 trials of the earlier simulator (in the history
as ``data/screwdriver``, 893cfa5) are such a dataset.

Samples are every (state, t) of every executed trajectory of the mode's sub-task (the knot
convention of :mod:`avo_core.data.dataset`), plus zeta for modes with ``zeta_dim`` 1; the
target of each is the trial's rho = min(|o_T - o_g|^2, value.rho_max) from the final state of
the whole task. Inputs and targets are z-scored with the training split's statistics
(``ValueEnsemble.fit_normalisation``), which travel in the checkpoint.

Trials whose seed lies in ``value.train.holdout_seeds`` (the evaluation's seeds) and, with
``require_pregrasp_ok``, trials whose pregrasp failed are left out first. The split is by
trajectory: a trial's trajectory is either wholly in the training set or wholly in the
validation set. All M members train at once on the same mini-batches (they
differ by initialisation, docs/FORMULATION.md section 6) with Adam on the z-scored MSE; Adam is
elementwise, so this is M independent trainings in one tensor pass. After every epoch each
member's validation loss is measured, and the checkpoint keeps each member's weights from
its best epoch. Deterministic under ``seed`` (CPU).

Next to the checkpoint ``FILE.pt`` go ``FILE.curve.png`` (learning curves) and
``FILE.json`` (losses per epoch and member, the dataset and the command).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from avo_core.data.dataset import SubtaskTrajectories, load_subtask, read_manifest
from avo_core.value.ensemble import ValueEnsemble, ensemble_from_config, save_checkpoint


class TrainingError(ValueError):
    """Bad training settings or data, raised before any epoch; ``field`` names the setting."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


@dataclass
class TrainResult:
    """train_loss (E,) mean over members; val_loss (E, M) per member, z-scored MSE; best_epoch (M,)."""

    ensemble: ValueEnsemble
    mode: str
    train_loss: np.ndarray
    val_loss: np.ndarray
    best_epoch: np.ndarray
    train_trajectories: int
    val_trajectories: int
    train_samples: int
    val_samples: int
    seed: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def best_val_loss(self) -> np.ndarray:
        """(M,) each member's lowest validation loss (the weights the checkpoint keeps)."""
        return self.val_loss[self.best_epoch, np.arange(self.val_loss.shape[1])]

    def summary(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "members": int(self.ensemble.num_members),
            "hidden": int(self.ensemble.hidden),
            "seed": self.seed,
            "epochs": int(len(self.train_loss)),
            "train_trajectories": self.train_trajectories,
            "val_trajectories": self.val_trajectories,
            "train_samples": self.train_samples,
            "val_samples": self.val_samples,
            "best_epoch": [int(e) for e in self.best_epoch],
            "best_val_loss": [float(v) for v in self.best_val_loss],
            "train_loss": [float(v) for v in self.train_loss],
            "val_loss": [[float(v) for v in row] for row in self.val_loss],
            **self.extra,
        }


def split_by_trajectory(n: int, val_fraction: float, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Random (train, validation) trajectory indices: round(val_fraction * n) (at least 1) held out."""
    if n < 2:
        raise TrainingError(
            f"need at least 2 trajectories to split into training and validation, got {n}", "data"
        )
    if not 0.0 < val_fraction < 1.0:
        raise TrainingError(f"value.train.val_fraction must be in (0, 1), got {val_fraction}", "params")
    n_val = min(max(1, int(round(val_fraction * n))), n - 1)
    perm = torch.randperm(n, generator=generator)
    return perm[n_val:].sort().values, perm[:n_val].sort().values


def _samples(traj: SubtaskTrajectories, idx: Tensor, zeta_dim: int, dtype: torch.dtype) -> tuple[Tensor, ...]:
    states, knots, zeta, targets, _ = traj.select(idx.numpy()).samples(zeta_dim)
    return tuple(torch.as_tensor(a, dtype=dtype) for a in (states, knots, zeta, targets))


def _zscored_mse(ens: ValueEnsemble, u: Tensor, y: Tensor, chunk: int = 65536) -> Tensor:
    """Per-member MSE (M,) of z-scored predictions on raw inputs u (K, D) and z-scored targets y (K,)."""
    total = torch.zeros(ens.num_members, dtype=u.dtype)
    with torch.no_grad():
        for i in range(0, u.shape[0], chunk):
            pred, _ = ens.forward_normalised(u[i : i + chunk])
            total += ((pred - y[i : i + chunk]) ** 2).sum(-1)
    return total / max(u.shape[0], 1)


def train_ensemble(
    cfg: Mapping[str, Any],
    mode: str,
    traj: SubtaskTrajectories,
    epochs: int | None = None,
    seed: int = 0,
    num_members: int | None = None,
    progress: bool = False,
    dtype: torch.dtype = torch.float32,
) -> TrainResult:
    """Train the ensemble of ``mode`` (sizes from ``cfg["value"]``) on one sub-task's trajectories."""
    vcfg = cfg["value"]
    tcfg = vcfg["train"]
    if mode not in vcfg["modes"]:
        raise TrainingError(f"unknown mode '{mode}'; configured modes: {', '.join(vcfg['modes'])}", "mode")
    epochs = int(tcfg["epochs"]) if epochs is None else int(epochs)
    if epochs < 1:
        raise TrainingError(f"the number of epochs must be >= 1, got {epochs}", "epochs")
    traj, held_out = usable_trajectories(cfg, traj)
    first, count = int(tcfg["holdout_seeds"]["first"]), int(tcfg["holdout_seeds"]["count"])
    gen = torch.Generator().manual_seed(int(seed))
    train_idx, val_idx = split_by_trajectory(len(traj), float(tcfg["val_fraction"]), gen)

    threads = int(tcfg["torch_threads"])
    previous = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        result = _fit(cfg, mode, traj, epochs, seed, num_members, progress, dtype, gen, train_idx, val_idx)
    finally:
        torch.set_num_threads(previous)
    result.extra["held_out_seeds"] = [first, first + count]
    result.extra["held_out_trials"] = held_out
    return result


def usable_trajectories(cfg: Mapping[str, Any], traj: SubtaskTrajectories) -> tuple[SubtaskTrajectories, int]:
    """The trajectories training may use, and how many evaluation-seed trials were left out:
    not a seed of ``value.train.holdout_seeds`` and, with ``require_pregrasp_ok``, a stable grasp."""
    tcfg = cfg["value"]["train"]
    if bool(tcfg["require_pregrasp_ok"]):
        traj = traj.select(traj.pregrasp_ok)
    first, count = int(tcfg["holdout_seeds"]["first"]), int(tcfg["holdout_seeds"]["count"])
    held_out = (traj.seeds >= first) & (traj.seeds < first + count)
    return traj.select(~held_out), int(held_out.sum())


def _fit(
    cfg: Mapping[str, Any],
    mode: str,
    traj: SubtaskTrajectories,
    epochs: int,
    seed: int,
    num_members: int | None,
    progress: bool,
    dtype: torch.dtype,
    gen: torch.Generator,
    train_idx: Tensor,
    val_idx: Tensor,
) -> TrainResult:
    vcfg = cfg["value"]
    tcfg = vcfg["train"]
    zeta_dim = int(vcfg["modes"][mode]["zeta_dim"])
    s_tr, k_tr, z_tr, y_tr = _samples(traj, train_idx, zeta_dim, dtype)
    s_va, k_va, z_va, y_va = _samples(traj, val_idx, zeta_dim, dtype)
    ens = ensemble_from_config(cfg, mode, generator=gen, dtype=dtype)
    if num_members is not None:  # same sizes, another M
        ens = ValueEnsemble(
            int(num_members), ens.hidden, ens.state_dim, ens.zeta_dim, mode, generator=gen, dtype=dtype
        )
    zt = z_tr if zeta_dim else None
    ens.fit_normalisation(s_tr, k_tr, zt, y_tr, std_floor=float(vcfg["std_floor"]))
    u_tr = ens.assemble_inputs(s_tr, k_tr, zt)
    u_va = ens.assemble_inputs(s_va, k_va, z_va if zeta_dim else None)
    yn_tr = ens.normalise_targets(y_tr)
    yn_va = ens.normalise_targets(y_va)

    params = [ens.w1, ens.b1, ens.w2, ens.b2]
    opt = torch.optim.Adam(params, lr=float(tcfg["lr"]))
    bs = int(tcfg["batch_size"])
    m = ens.num_members
    best = [p.detach().clone() for p in params]
    best_loss = torch.full((m,), math.inf, dtype=dtype)
    best_epoch = torch.zeros(m, dtype=torch.long)
    train_curve, val_curve = [], []
    n = u_tr.shape[0]

    from tqdm import tqdm

    bar = tqdm(range(epochs), desc=f"train {mode}", unit="epoch", disable=not progress, dynamic_ncols=True)
    for epoch in bar:
        perm = torch.randperm(n, generator=gen)
        running = 0.0
        for i in range(0, n, bs):
            idx = perm[i : i + bs]
            pred, _ = ens.forward_normalised(u_tr[idx])  # (M, bs)
            # Sum over members of each member's mean loss: member gradients stay independent.
            loss = ((pred - yn_tr[idx]) ** 2).mean(-1).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += float(loss.detach()) * idx.numel()
        train_curve.append(running / n / m)
        val = _zscored_mse(ens, u_va, yn_va)
        val_curve.append(val.numpy().copy())
        better = val < best_loss
        if bool(better.any()):
            with torch.no_grad():
                for b, p in zip(best, params, strict=True):
                    b[better] = p.detach()[better]
            best_loss = torch.where(better, val, best_loss)
            best_epoch = torch.where(better, torch.full_like(best_epoch, epoch), best_epoch)
        bar.set_postfix_str(f"train {train_curve[-1]:.4f} val {float(val.mean()):.4f}", refresh=False)
    with torch.no_grad():
        for b, p in zip(best, params, strict=True):
            p.copy_(b)
    ens.eval()
    r2 = ensemble_mean_r2(ens, u_va, yn_va)
    return TrainResult(
        ensemble=ens,
        mode=mode,
        train_loss=np.asarray(train_curve),
        val_loss=np.stack(val_curve),
        best_epoch=best_epoch.numpy(),
        train_trajectories=int(train_idx.numel()),
        val_trajectories=int(val_idx.numel()),
        train_samples=int(u_tr.shape[0]),
        val_samples=int(u_va.shape[0]),
        seed=int(seed),
        extra={"val_seeds": [int(s) for s in traj.seeds[val_idx.numpy()]], "val_r2_ensemble_mean": r2},
    )


def ensemble_mean_r2(ens: ValueEnsemble, u: Tensor, y: Tensor, chunk: int = 65536) -> float:
    """R^2 = 1 - MSE / Var(y) of the members' mean prediction on raw inputs u (K, D) against the
    z-scored targets y (K,): what the planner's mu explains of the validation rho (z-scoring is
    affine, so this is the R^2 in rad^2 too)."""
    err = torch.zeros((), dtype=torch.float64)
    with torch.no_grad():
        for i in range(0, u.shape[0], chunk):
            pred, _ = ens.forward_normalised(u[i : i + chunk])
            err += ((pred.mean(0) - y[i : i + chunk]).double() ** 2).sum()
    var = float(y.double().var(unbiased=False))
    return float(1.0 - float(err) / max(u.shape[0], 1) / var) if var > 0 else math.nan


def plot_learning_curve(result: TrainResult, path: str | Path) -> Path:
    """Training loss (mean over members) and every member's validation loss per epoch, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    epochs = np.arange(1, len(result.train_loss) + 1)
    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=100)
    for j in range(result.val_loss.shape[1]):
        ax.plot(epochs, result.val_loss[:, j], color="tab:orange", alpha=0.35, lw=0.8)
    ax.plot(
        epochs, result.val_loss.mean(1), color="tab:orange", lw=2.0, label="validation (each member, mean)"
    )
    ax.plot(epochs, result.train_loss, color="tab:blue", lw=2.0, label="training (mean over members)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of z-scored rho")
    ax.set_title(
        f"value ensemble '{result.mode}': M = {result.ensemble.num_members}, "
        f"{result.train_trajectories} / {result.val_trajectories} trajectories"
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def companion_paths(out: str | Path) -> tuple[Path, Path]:
    """(learning-curve PNG, training record JSON) next to checkpoint ``out``."""
    out = Path(out)
    return out.with_suffix(".curve.png"), out.with_suffix(".json")


def check_output(out: str | Path) -> tuple[Path, Path]:
    """Refuse a checkpoint path that training could not write, before any data is read; make its
    folder. Returns ``companion_paths(out)``."""
    out = Path(out)
    if out.suffix != ".pt":
        raise TrainingError(
            f"{out}: a checkpoint is a .pt file (its learning curves and record go beside it as "
            f"{out.stem}.curve.png and {out.stem}.json); name it e.g. {out.with_suffix('.pt')}",
            "out",
        )
    png, record = companion_paths(out)
    for path in (out, png, record):
        if path.is_dir():
            raise TrainingError(f"{path} is a directory; choose another checkpoint name", "out")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise TrainingError(
            f"{out}: a part of its folder {out.parent} is a file, not a folder", "out"
        ) from None
    except OSError as exc:
        raise TrainingError(f"{out}: cannot make its folder {out.parent} ({exc.strerror})", "out") from None
    return png, record


def _partial(path: Path) -> Path:
    """Where ``path`` is written before it replaces the old one (same folder, same suffix; this
    process's id in the name, so that two runs with the same --out do not share it)."""
    return path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")


def train_from_dataset(
    cfg: Mapping[str, Any],
    data_dir: str | Path,
    mode: str,
    out: str | Path,
    epochs: int | None = None,
    seed: int = 0,
    num_members: int | None = None,
    progress: bool = False,
    command: str | None = None,
    allow_config_mismatch: bool = False,
) -> TrainResult:
    """Train ``mode``'s ensemble on the dataset in ``data_dir``; write the checkpoint, PNG and JSON.

    The three files are written aside and replace any earlier ones only once all three are
    complete (three renames in a row): a run that fails or is interrupted while training or
    writing leaves the old set as it was. A dataset collected under other trial settings is
    refused (:func:`avo_core.data.collect.check_dataset_config`) unless ``allow_config_mismatch``."""
    from avo_core.data.collect import check_dataset_config

    out = Path(out)
    png, record = check_output(out)
    manifest = read_manifest(data_dir)
    hashes = check_dataset_config(cfg, manifest, data_dir, allow_config_mismatch)
    if mode not in manifest.get("subtasks", []):
        raise TrainingError(
            f"{data_dir}: the dataset has sub-tasks {', '.join(manifest.get('subtasks', []))}, not '{mode}'",
            "mode",
        )
    traj = load_subtask(data_dir, mode, rho_max=float(cfg["value"]["rho_max"]))
    result = train_ensemble(
        cfg, mode, traj, epochs=epochs, seed=seed, num_members=num_members, progress=progress
    )
    metadata = {
        "dataset": str(data_dir),
        **hashes,
        "dataset_git_commit": manifest.get("git_commit"),
        "dataset_trials": int(len(traj)),
        "dataset_seed": manifest.get("seed"),
        "train_seed": int(seed),
        "epochs": int(len(result.train_loss)),
        "train_trajectories": result.train_trajectories,
        "val_trajectories": result.val_trajectories,
        "held_out_seeds": result.extra["held_out_seeds"],
        "held_out_trials": result.extra["held_out_trials"],
        "best_val_loss": [float(v) for v in result.best_val_loss],
        "rho_max": float(cfg["value"]["rho_max"]),
        "command": command or "",
    }
    parts = {out: _partial(out), png: _partial(png), record: _partial(record)}
    try:
        save_checkpoint(result.ensemble, parts[out], metadata)
        plot_learning_curve(result, parts[png])
        parts[record].write_text(
            json.dumps({**metadata, **result.summary()}, indent=1) + "\n", encoding="utf-8"
        )
        for final, partial in parts.items():
            os.replace(partial, final)
    finally:
        for partial in parts.values():
            partial.unlink(missing_ok=True)
    return result
