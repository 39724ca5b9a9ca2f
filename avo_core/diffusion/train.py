"""Training a trajectory diffusion model (``avo train-diffusion``).

    result = train_from_dataset(cfg, "data/screwdriver_10k", "turn", "runs/diffusion_turn.pt")

A dataset collected under other trial settings is refused as by ``avo train`` (pass
``allow_config_mismatch=True``, ``--allow-config-mismatch``, to train on it anyway).

Samples: :func:`avo_core.diffusion.data.load_trajectories` (the successful trials). The split
is by trial (``diffusion.train.val_fraction`` held out). Loss: the DDPM epsilon MSE on z-scored
trajectories, timesteps uniform over ``diffusion.schedule.num_train_timesteps`` (diffusers'
``DDPMScheduler.add_noise``), Adam. The held-out loss is the same MSE on the validation trials
with noise and timesteps drawn once from ``seed`` (so epochs and runs compare); the checkpoint
keeps the weights of the epoch with the lowest held-out loss. Deterministic under ``seed`` (CPU).
Next to ``FILE.pt`` goes ``FILE.json``: losses per epoch, the split, the data, the command.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from avo_core.diffusion.data import DiffusionTrajectories, load_trajectories
from avo_core.diffusion.model import (
    TrajectoryDiffusion,
    model_from_config,
    save_checkpoint,
    set_normalisation,
)


class DiffusionTrainingError(ValueError):
    """Bad training settings or too little data, raised before any epoch; ``field`` names the setting."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


@dataclass
class DiffusionTrainResult:
    model: TrajectoryDiffusion
    train_loss: np.ndarray  # (E,)
    val_loss: np.ndarray  # (E,)
    best_epoch: int
    train_trials: int
    val_trials: int
    train_samples: int
    val_samples: int
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def best_val_loss(self) -> float:
        return float(self.val_loss[self.best_epoch])


def record_path(out: str | Path) -> Path:
    return Path(out).with_suffix(".json")


def _tensors(
    model: TrajectoryDiffusion, data: DiffusionTrajectories, rows: np.ndarray
) -> tuple[Tensor, Tensor]:
    """Raw (unnormalised) flattened trajectories (K, H * D) and conditions (K, C) of sample rows."""
    spec = model.spec
    start = torch.as_tensor(data.start[rows], dtype=torch.float32)
    states = torch.as_tensor(data.states[rows], dtype=torch.float32)
    dq = torch.as_tensor(data.dq[rows], dtype=torch.float32)
    x = torch.cat([states - start[:, None], dq], dim=-1).reshape(len(rows), -1)
    cond = start
    if spec.zeta_dim:
        cond = torch.cat([start, torch.as_tensor(data.zeta[rows], dtype=torch.float32)[:, None]], dim=-1)
    return x, cond


def train_diffusion(
    cfg: Mapping[str, Any],
    data: DiffusionTrajectories,
    mode: str,
    epochs: int | None = None,
    seed: int = 0,
    progress: bool = False,
) -> DiffusionTrainResult:
    """Fit the diffusion model of ``mode`` (sizes from ``cfg["diffusion"]``) to ``data``."""
    dcfg = cfg["diffusion"]
    tcfg = dcfg["train"]
    epochs = int(tcfg["epochs"]) if epochs is None else int(epochs)
    if epochs < 1:
        raise DiffusionTrainingError(f"the number of epochs must be >= 1, got {epochs}", "epochs")
    horizon = int(data.states.shape[1])
    gen = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))  # the denoiser's initialisation
    model = model_from_config(cfg, mode, horizon)
    trials = np.unique(data.trial)
    n_val = int(round(float(tcfg["val_fraction"]) * len(trials)))
    if len(trials) < 2 or n_val < 1 or n_val >= len(trials):
        raise DiffusionTrainingError(
            f"{len(trials)} successful trial(s) of '{data.subtask}' cannot be split with val_fraction "
            f"{tcfg['val_fraction']}; collect more trials or lower diffusion.rho_successful's strictness",
            "data",
        )
    perm = torch.randperm(len(trials), generator=gen).numpy()
    val_trials, train_trials = np.sort(trials[perm[:n_val]]), np.sort(trials[perm[n_val:]])
    x_tr, c_tr = _tensors(model, data, data.rows_of_trials(train_trials))
    x_va, c_va = _tensors(model, data, data.rows_of_trials(val_trials))
    set_normalisation(model, x_tr, c_tr, float(dcfg["std_floor"]))
    z_tr = (x_tr - model.x_mean) / model.x_std
    z_va = (x_va - model.x_mean) / model.x_std
    cn_tr = (c_tr - model.c_mean) / model.c_std
    cn_va = (c_va - model.c_mean) / model.c_std

    sched = model.train_scheduler()
    steps = int(model.schedule["num_train_timesteps"])
    val_gen = torch.Generator().manual_seed(int(seed) + 1)
    val_noise = torch.randn(z_va.shape, generator=val_gen)
    val_k = torch.randint(0, steps, (z_va.shape[0],), generator=val_gen)
    val_in = sched.add_noise(z_va, val_noise, val_k)

    opt = torch.optim.AdamW(
        model.denoiser.parameters(), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"])
    )
    bs = int(tcfg["batch_size"])
    n = z_tr.shape[0]
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    best_loss, best_epoch = math.inf, 0
    train_curve: list[float] = []
    val_curve: list[float] = []

    from tqdm import tqdm

    threads = int(tcfg["torch_threads"])
    previous = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    try:
        bar = tqdm(
            range(epochs), desc=f"diffusion {mode}", unit="epoch", disable=not progress, dynamic_ncols=True
        )
        for epoch in bar:
            model.train()
            order = torch.randperm(n, generator=gen)
            running = 0.0
            for i in range(0, n, bs):
                idx = order[i : i + bs]
                noise = torch.randn(idx.numel(), z_tr.shape[1], generator=gen)
                k = torch.randint(0, steps, (idx.numel(),), generator=gen)
                eps = model.denoiser(sched.add_noise(z_tr[idx], noise, k), k, cn_tr[idx])
                loss = ((eps - noise) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                running += float(loss.detach()) * idx.numel()
            model.eval()
            with torch.no_grad():
                val = float(((model.denoiser(val_in, val_k, cn_va) - val_noise) ** 2).mean())
            train_curve.append(running / n)
            val_curve.append(val)
            if val < best_loss:
                best_loss, best_epoch = val, epoch
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            bar.set_postfix_str(f"train {train_curve[-1]:.4f} held-out {val:.4f}", refresh=False)
    finally:
        torch.set_num_threads(previous)
    wall = time.perf_counter() - t0
    model.load_state_dict(best_state)
    model.eval()
    return DiffusionTrainResult(
        model=model,
        train_loss=np.asarray(train_curve),
        val_loss=np.asarray(val_curve),
        best_epoch=best_epoch,
        train_trials=len(train_trials),
        val_trials=len(val_trials),
        train_samples=int(z_tr.shape[0]),
        val_samples=int(z_va.shape[0]),
        wall_s=wall,
        extra={
            "val_seeds": [int(s) for s in data.seeds[val_trials]],
            "torch_threads": threads,
        },
    )


def check_output(out: str | Path) -> Path:
    """Refuse a checkpoint path training could not write, before any data is read; make its folder."""
    p = Path(out)
    if p.suffix != ".pt":
        raise DiffusionTrainingError(
            f"{p}: a checkpoint is a .pt file; name it e.g. {p.with_suffix('.pt')}", "out"
        )
    for path in (p, record_path(p)):
        if path.is_dir():
            raise DiffusionTrainingError(f"{path} is a directory; choose another checkpoint name", "out")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DiffusionTrainingError(f"{p}: cannot make its folder {p.parent} ({exc})", "out") from None
    return record_path(p)


def train_from_dataset(
    cfg: Mapping[str, Any],
    data_dir: str | Path,
    mode: str,
    out: str | Path,
    epochs: int | None = None,
    seed: int = 0,
    progress: bool = False,
    command: str = "",
    allow_config_mismatch: bool = False,
) -> DiffusionTrainResult:
    """Load ``mode``'s successful trajectories, train, write ``out`` and its ``.json`` record.

    A dataset collected under other trial settings is refused
    (:func:`avo_core.data.collect.check_dataset_config`) unless ``allow_config_mismatch``."""
    from avo_core.data.collect import check_dataset_config
    from avo_core.data.dataset import read_manifest

    if mode not in cfg["diffusion"]["modes"]:
        raise DiffusionTrainingError(
            f"unknown mode '{mode}'; configured: {', '.join(cfg['diffusion']['modes'])}", "mode"
        )
    rec_path = check_output(out)
    manifest = read_manifest(data_dir)
    hashes = check_dataset_config(cfg, manifest, data_dir, allow_config_mismatch)
    data = load_trajectories(cfg, data_dir, mode)
    result = train_diffusion(cfg, data, mode, epochs=epochs, seed=seed, progress=progress)
    record = {
        "mode": mode,
        "command": command,
        "seed": int(seed),
        "data": {
            "dir": str(data_dir),
            "config_hash": hashes["dataset_config_hash"],
            "training_config_hash": hashes["config_hash"],
            "config_mismatch_allowed": hashes["config_mismatch_allowed"],
            "trials": int(len(data.seeds)),
            "kept_trials": int(data.kept.sum()),
            "rho_successful": float(cfg["diffusion"]["rho_successful"]),
            "augmented_with_plans": bool(data.augmented),
        },
        "train_trials": result.train_trials,
        "val_trials": result.val_trials,
        "train_samples": result.train_samples,
        "val_samples": result.val_samples,
        "epochs": len(result.train_loss),
        "best_epoch": result.best_epoch,
        "held_out_loss": result.best_val_loss,
        "train_loss_at_best": float(result.train_loss[result.best_epoch]),
        "wall_s": result.wall_s,
        "architecture": result.model.architecture(),
        "val_seeds": result.extra["val_seeds"],
    }
    result.model.record = record
    save_checkpoint(result.model, out, record)
    curves = {**record, "train_loss": result.train_loss.tolist(), "val_loss": result.val_loss.tolist()}
    rec_path.write_text(json.dumps(curves, indent=1) + "\n", encoding="utf-8")
    return result
