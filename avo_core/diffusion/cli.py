"""``avo train-diffusion``: fit a sub-task's trajectory diffusion model to a dataset (no simulator).

``avo train-diffusion --data data/screwdriver_10k --mode turn --out avo_core/models/diffusion_turn.pt``
writes the checkpoint and ``FILE.json`` (losses per epoch, held-out loss, split, data, command).
Imports stay light so ``avo --help`` does not load torch.
"""

from __future__ import annotations

import argparse
import shlex
import sys

_FLAGS = {"mode": "--mode", "epochs": "--epochs", "data": "--data", "out": "--out"}


def _train(args: argparse.Namespace) -> int:
    from avo_core.cli import fail, fail_naming_flag
    from avo_core.config import ConfigError, load_config
    from avo_core.data.dataset import DatasetError
    from avo_core.diffusion.train import DiffusionTrainingError, record_path, train_from_dataset

    if args.seed < 0:
        return fail("train-diffusion", f"--seed must be >= 0, got {args.seed}")
    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        return fail("train-diffusion", f"--params: {exc}")
    modes = cfg["diffusion"]["modes"]
    if args.mode not in modes:
        return fail("train-diffusion", f"--mode: unknown mode '{args.mode}'; configured: {', '.join(modes)}")
    parts = ["avo", "train-diffusion", "--data", args.data, "--mode", args.mode, "--out", args.out]
    parts += ["--seed", str(args.seed)]
    for flag, value in (("--epochs", args.epochs), ("--params", args.params)):
        if value is not None:
            parts += [flag, str(value)]
    if args.allow_config_mismatch:
        parts.append("--allow-config-mismatch")
    try:
        result = train_from_dataset(
            cfg,
            args.data,
            args.mode,
            args.out,
            epochs=args.epochs,
            seed=args.seed,
            progress=not args.no_progress,
            allow_config_mismatch=args.allow_config_mismatch,
            command=shlex.join(parts),
        )
    except DiffusionTrainingError as exc:
        return fail_naming_flag("train-diffusion", exc, _FLAGS)
    except (DatasetError, ValueError, OSError) as exc:
        return fail("train-diffusion", str(exc))
    except KeyboardInterrupt:
        print("\navo train-diffusion: interrupted; nothing written", file=sys.stderr)
        return 130
    print(
        f"avo train-diffusion: {args.mode}: {result.train_trials} training / {result.val_trials} held-out "
        f"trials ({result.train_samples} / {result.val_samples} trajectories), "
        f"{len(result.train_loss)} epochs "
        f"in {result.wall_s:.0f} s; held-out loss (epsilon MSE, z-scored) "
        f"{result.best_val_loss:.4f} at epoch "
        f"{result.best_epoch + 1}; torch threads {cfg['diffusion']['train']['torch_threads']} "
        f"(diffusion.train.torch_threads)"
    )
    print(f"avo train-diffusion: wrote {args.out}, {record_path(args.out)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo train-diffusion``."""
    p = sub.add_parser(
        "train-diffusion",
        help="train a sub-task's trajectory diffusion model (Diffusion+T.O., Hybrid) on a dataset",
        description="Trajectories: the executed knot states and joint steps of every successful trial "
        "(rho <= diffusion.rho_successful), conditioned on the sub-task's start state (and zeta). Split by "
        "trial; keeps the epoch with the lowest held-out loss. Writes FILE and FILE's .json beside it.",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="dataset directory (avo collect --out)")
    p.add_argument("--mode", required=True, help="sub-task of diffusion.modes (regrasp, turn)")
    p.add_argument("--out", required=True, metavar="FILE", help="checkpoint to write (.pt)")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default diffusion.train.epochs)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, initialisation, noise and batches")
    p.add_argument("--params", metavar="FILE", help="YAML parameter file overriding the defaults")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--allow-config-mismatch",
        action="store_true",
        help="train on a dataset collected under other trial settings (its config hash differs; "
        "without this it is refused, naming both hashes)",
    )
    p.set_defaults(func=_train)
