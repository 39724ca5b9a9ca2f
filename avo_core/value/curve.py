"""Learning curves of a value-function mode: validation MSE and R^2 against the training trials.

One validation set, drawn once (seeded) from the dataset's usable trials, scores every point:
the training set of size n is the first n of the other trials in seed order, so the sets grow
by adding trials and nothing else changes between points. Usable means what ``avo train`` uses:
not an evaluation seed (``value.train.holdout_seeds``) and, with
``value.train.require_pregrasp_ok``, a stable grasp after the pregrasp. Each point trains a
fresh ensemble with the ``value`` settings (``train._fit``: each member keeps its
best-validation epoch, on this same validation set) and is scored by its members' mean in rho
units, on every executed state of the validation trajectories (the training samples' form):

    MSE = mean (mean_m V_m - rho)^2,    R^2 = 1 - MSE / Var(rho)    (Var over those samples)

R^2 > 0 is a prediction better than the validation mean; the issue asks by how much.
``r2_interval`` is its 95 % percentile bootstrap interval over the validation trials (a trial's
states resampled together; ``avo_core.eval.report.bootstrap_interval``'s resamples and seed): how
much another draw of the validation set could move it.

``knot_r2`` splits the same score by knot index t (1 - MSE_t / Var(rho), the one variance): how
well the outcome is known from a state t actions into the sub-task. A regrasp curve that rises
with t toward the turn's t = 0 (the turn starts where the regrasp ends) says the early states do
not yet decide rho, which no network width changes; one far below it says the model misses it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avo_core.data.dataset import SubtaskTrajectories
from avo_core.eval.report import bootstrap_interval
from avo_core.value.train import TrainingError, _fit, _samples, usable_trajectories


@dataclass(frozen=True)
class CurvePoint:
    """One training-set size: its trials and samples, and the validation scores."""

    trials: int
    train_samples: int
    mse: float
    r2: float
    member_r2: tuple[float, ...]
    best_epochs: tuple[int, ...]
    knot_r2: tuple[float, ...]  # the ensemble mean's R^2 on the states of knot t = 0, 1, ...
    r2_interval: tuple[float, float]  # 95 % bootstrap over the validation trials


def _r2_interval(err: torch.Tensor, y: torch.Tensor, trials: int) -> tuple[float, float]:
    """Bootstrap interval of R^2 = 1 - MSE / Var(rho) over whole trials: err and y hold each trial's
    states in a row (the samples' trial-major order), ``trials`` of them."""
    e, y1, y2 = (v.reshape(trials, -1).sum(1).numpy() for v in (err, y, y * y))
    per_trial = y.numel() // trials

    def r2(draws: np.ndarray, axis: int) -> np.ndarray:
        idx = draws.astype(np.int64)
        n = idx.shape[axis] * per_trial
        mean = y1[idx].sum(axis) / n
        return 1.0 - (e[idx].sum(axis) / n) / (y2[idx].sum(axis) / n - mean**2)

    return bootstrap_interval(list(range(trials)), r2)


def learning_curve(
    cfg: Mapping[str, Any],
    mode: str,
    traj: SubtaskTrajectories,
    sizes: Sequence[int | None],
    val_trials: int,
    epochs: int | None = None,
    seed: int = 0,
    num_members: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """The curve of ``mode`` on ``traj`` (one sub-task's trajectories, ``load_subtask``).

    sizes: training trials per point, ascending; None (last): every usable trial besides the
    validation set. A size above what the dataset holds besides the validation set is refused,
    naming both. Returns a JSON-ready record with the points.
    """
    vcfg = cfg["value"]
    if mode not in vcfg["modes"]:
        raise TrainingError(f"unknown mode '{mode}'; configured modes: {', '.join(vcfg['modes'])}", "mode")
    if None in sizes[:-1]:
        raise TrainingError(
            "'all' (every trial besides the validation set) can only be the last size", "sizes"
        )
    fixed = [int(n) for n in sizes if n is not None]
    if not sizes or any(n < 1 for n in fixed) or fixed != sorted(set(fixed)):
        raise TrainingError(f"training sizes must be positive and ascending, got {list(sizes)}", "sizes")
    usable, held_out = usable_trajectories(cfg, traj)
    if val_trials < 1 or val_trials >= len(usable):
        raise TrainingError(
            f"{val_trials} validation trials: the dataset has {len(usable)} usable trials of '{mode}' "
            "(outside the evaluation's seeds); the validation set needs at least 1 and must leave "
            "some to train on",
            "val_trials",
        )
    gen = torch.Generator().manual_seed(int(seed))
    perm = torch.randperm(len(usable), generator=gen)
    val_idx = perm[:val_trials].sort().values
    rest = perm[val_trials:].numpy()
    rest = rest[np.argsort(usable.seeds[rest], kind="stable")]  # growing sets: in seed order
    sizes = [*fixed, rest.size] if sizes[-1] is None else fixed
    if sizes != sorted(set(sizes)):
        raise TrainingError(
            f"training sizes {fixed} and 'all' ({rest.size} trials besides the validation set) are not "
            "ascending; drop the sizes at or above it",
            "sizes",
        )
    if sizes[-1] > rest.size:
        raise TrainingError(
            f"training size {sizes[-1]}: the dataset has {rest.size} usable trials of '{mode}' besides the "
            f"{val_trials} of the validation set; collect more or give smaller sizes",
            "sizes",
        )
    zeta_dim = int(vcfg["modes"][mode]["zeta_dim"])
    s_va, k_va, z_va, y_va = _samples(usable, val_idx, zeta_dim, torch.float64)
    var = float(y_va.var(unbiased=False))
    points = []
    for n in sizes:
        train_idx = torch.as_tensor(np.sort(rest[:n]))
        point_gen = torch.Generator().manual_seed(int(seed))
        n_epochs = int(vcfg["train"]["epochs"]) if epochs is None else int(epochs)
        res = _fit(
            cfg,
            mode,
            usable,
            n_epochs,
            seed,
            num_members,
            progress,
            torch.float32,
            point_gen,
            train_idx,
            val_idx,
        )
        with torch.no_grad():
            pred = res.ensemble.forward(
                s_va.float(), k_va.float(), z_va.float() if zeta_dim else None
            ).double()
        err = (pred.mean(0) - y_va) ** 2
        mse = float(err.mean())
        member = ((pred - y_va) ** 2).mean(-1)
        knot = k_va.reshape(-1).long()
        knot_mse = [float(err[knot == t].mean()) for t in range(int(knot.max()) + 1)]
        points.append(
            CurvePoint(
                trials=n,
                train_samples=res.train_samples,
                mse=mse,
                r2=1.0 - mse / var if var > 0 else float("nan"),
                member_r2=tuple(float(1.0 - v / var) if var > 0 else float("nan") for v in member),
                best_epochs=tuple(int(e) for e in res.best_epoch),
                knot_r2=tuple(1.0 - v / var if var > 0 else float("nan") for v in knot_mse),
                r2_interval=_r2_interval(err, y_va, int(val_idx.numel())),
            )
        )
    return {
        "mode": mode,
        "seed": int(seed),
        "usable_trials": len(usable),
        "held_out_trials": held_out,
        "val_trials": int(val_trials),
        "val_samples": int(y_va.numel()),
        "val_rho_variance": var,
        "val_seeds": [int(s) for s in usable.seeds[val_idx.numpy()]],
        "points": [
            p.__dict__
            | {"member_r2": list(p.member_r2), "best_epochs": list(p.best_epochs), "knot_r2": list(p.knot_r2)}
            | {"r2_interval": list(p.r2_interval)}
            for p in points
        ],
    }


def plot_curve(record: Mapping[str, Any], path: str | Path) -> Path:
    """R^2 and MSE of the ensemble mean against the training trials (log axis), and R^2 by knot
    index at each size (where the record has it), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = record["points"]
    n = [p["trials"] for p in pts]
    by_knot = all("knot_r2" in p for p in pts)
    fig, axes = plt.subplots(1, 3 if by_knot else 2, figsize=(13.5 if by_knot else 9, 3.4))
    a, b = axes[0], axes[1]
    a.plot(n, [p["r2"] for p in pts], "o-", label="ensemble mean")
    if all("r2_interval" in p for p in pts):
        lo, hi = ([p["r2_interval"][i] for p in pts] for i in (0, 1))
        a.fill_between(n, lo, hi, alpha=0.2, label="95 % bootstrap (validation trials)")
    for m in range(len(pts[0]["member_r2"])):
        a.plot(n, [p["member_r2"][m] for p in pts], ".", color="0.6", label="members" if m == 0 else None)
    a.axhline(0.0, color="0.3", lw=0.8)
    a.set(xscale="log", xlabel="training trials", ylabel="validation R^2", title=f"{record['mode']}")
    a.legend(fontsize=8)
    b.plot(n, [p["mse"] for p in pts], "o-")
    b.axhline(record["val_rho_variance"], color="0.3", lw=0.8, ls="--", label="Var(rho): the mean's MSE")
    b.set(xscale="log", xlabel="training trials", ylabel="validation MSE (rho^2)")
    b.legend(fontsize=8)
    if by_knot:
        for p in pts:
            axes[2].plot(range(len(p["knot_r2"])), p["knot_r2"], "o-", ms=3, label=f"{p['trials']} trials")
        axes[2].axhline(0.0, color="0.3", lw=0.8)
        axes[2].set(
            xlabel="knot index t (actions into the sub-task)", ylabel="validation R^2", title="by knot"
        )
        axes[2].legend(fontsize=8)
    title = (
        f"{record['val_trials']} validation trials ({record['val_samples']} states), seed {record['seed']}"
    )
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
