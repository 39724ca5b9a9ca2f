"""``avo train``: fit a value-function ensemble to a collected dataset (no simulator needed).

``avo train --data DIR --mode turn --out runs/turn.pt --seed 0`` writes the checkpoint,
``runs/turn.curve.png`` (learning curves) and ``runs/turn.json`` (losses, dataset, command).
Imports here stay light so ``avo --help`` does not load torch.
"""

from __future__ import annotations

import argparse
import shlex
import sys

_FLAGS = {
    "mode": "--mode",
    "epochs": "--epochs",
    "data": "--data",
    "params": "--params",
    "members": "--members",
    "out": "--out",
}


def _train(args: argparse.Namespace) -> int:
    from avo_core.cli import fail
    from avo_core.config import ConfigError, load_config
    from avo_core.data.dataset import DatasetError
    from avo_core.value.train import TrainingError, companion_paths, train_from_dataset

    for flag, value, least in (
        ("--seed", args.seed, 0),
        ("--members", args.members, 1),
    ):
        if value is not None and value < least:
            return fail("train", f"{flag} must be >= {least}, got {value}")
    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        return fail("train", f"--params: {exc}")
    if args.mode not in cfg["value"]["modes"]:
        return fail(
            "train", f"--mode: unknown mode '{args.mode}'; configured: {', '.join(cfg['value']['modes'])}"
        )
    parts = [
        "avo",
        "train",
        "--data",
        args.data,
        "--mode",
        args.mode,
        "--out",
        args.out,
        "--seed",
        str(args.seed),
    ]
    for flag, value in (("--epochs", args.epochs), ("--members", args.members), ("--params", args.params)):
        if value is not None:
            parts += [flag, str(value)]
    if args.allow_config_mismatch:
        parts.append("--allow-config-mismatch")
    command = shlex.join(parts)
    try:
        result = train_from_dataset(
            cfg,
            args.data,
            args.mode,
            args.out,
            epochs=args.epochs,
            seed=args.seed,
            num_members=args.members,
            progress=not args.no_progress,
            allow_config_mismatch=args.allow_config_mismatch,
            command=command,
        )
    except TrainingError as exc:
        flag = _FLAGS.get(exc.field or "", "")
        return fail("train", f"{flag + ': ' if flag else ''}{exc}")
    except (DatasetError, ValueError, OSError) as exc:
        return fail("train", str(exc))
    except KeyboardInterrupt:
        print("\navo train: interrupted; nothing written", file=sys.stderr)
        return 130
    png, record = companion_paths(args.out)
    best = result.best_val_loss
    print(
        f"avo train: {args.mode}: M = {result.ensemble.num_members}, {result.train_trajectories} training / "
        f"{result.val_trajectories} validation trajectories ({result.train_samples} / {result.val_samples} "
        f"states), {len(result.train_loss)} epochs; validation MSE (z-scored) per member: "
        f"min {best.min():.4f}, median {float(sorted(best)[len(best) // 2]):.4f}, max {best.max():.4f}; "
        f"torch threads {cfg['value']['train']['torch_threads']} (value.train.torch_threads)"
    )
    print(f"avo train: wrote {args.out}, {png}, {record}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo train``."""
    p = sub.add_parser(
        "train",
        help="train a value-function ensemble (one sub-task mode) on a dataset made by `avo collect`",
        description="Inputs: every executed state of the mode's sub-task with its knot index (and zeta for "
        "the turn); target: the trial's rho. Split train/validation by trajectory; each member keeps its "
        "best-validation epoch. Writes FILE, FILE's .curve.png and .json beside it.",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="dataset directory (avo collect --out)")
    p.add_argument("--mode", required=True, help="sub-task mode of value.modes (regrasp, turn)")
    p.add_argument("--out", required=True, metavar="FILE", help="checkpoint to write (.pt)")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default value.train.epochs)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, initialisation and batches")
    p.add_argument("--members", type=int, default=None, help="ensemble size M (default value.num_members)")
    p.add_argument("--params", metavar="FILE", help="YAML parameter file overriding the defaults")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--allow-config-mismatch",
        action="store_true",
        help="train on a dataset collected under other trial settings (its config hash differs; "
        "without this it is refused, naming both hashes)",
    )
    p.set_defaults(func=_train)
