"""``avo train``: fit a value-function ensemble to a collected dataset (no simulator needed);
``avo learning-curve``: how its validation error falls with the number of training trials;
``avo data-check DIR``: every shard its manifest lists present and matching its checksum;
``avo data-extract DIR``: the value extracts of its shards (``avo_core.data.dataset``).

``avo train --data DIR --mode turn --out runs/turn.pt --seed 0`` writes the checkpoint,
``runs/turn.curve.png`` (learning curves) and ``runs/turn.json`` (losses, dataset, command).
``avo learning-curve --data DIR --mode regrasp --out runs/regrasp_curve.json`` writes the JSON
and a PNG beside it (``avo_core.value.curve``). Imports here stay light so ``avo --help`` does
not load torch.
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
    "sizes": "--sizes",
    "val_trials": "--val-trials",
}


def _train(args: argparse.Namespace) -> int:
    from avo_core.cli import fail, fail_naming_flag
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
        return fail_naming_flag("train", exc, _FLAGS)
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
        f"the ensemble mean's validation R^2 {result.extra['val_r2_ensemble_mean']:.3f}; "
        f"torch threads {cfg['value']['train']['torch_threads']} (value.train.torch_threads)"
    )
    print(f"avo train: wrote {args.out}, {png}, {record}")
    return 0


def _curve(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from avo_core.cli import fail, fail_naming_flag
    from avo_core.config import ConfigError, load_config
    from avo_core.data.collect import check_dataset_config
    from avo_core.data.dataset import DatasetError, load_subtask, read_manifest
    from avo_core.value.curve import learning_curve, plot_curve
    from avo_core.value.train import TrainingError

    out = Path(args.out)
    if out.suffix != ".json":
        return fail(
            "learning-curve", f"--out must name a .json file (the PNG goes beside it), got {args.out}"
        )
    if args.members is not None and args.members < 1:
        return fail("learning-curve", f"--members must be >= 1, got {args.members}")
    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        return fail("learning-curve", f"--params: {exc}")
    if args.mode not in cfg["value"]["modes"]:
        return fail(
            "learning-curve",
            f"--mode: unknown mode '{args.mode}'; configured: {', '.join(cfg['value']['modes'])}",
        )
    try:
        manifest = read_manifest(args.data)
        hashes = check_dataset_config(cfg, manifest, args.data, args.allow_config_mismatch)
        traj = load_subtask(args.data, args.mode, rho_max=float(cfg["value"]["rho_max"]))
        record = learning_curve(
            cfg,
            args.mode,
            traj,
            args.sizes,
            args.val_trials,
            epochs=args.epochs,
            seed=args.seed,
            num_members=args.members,
            progress=not args.no_progress,
        )
    except TrainingError as exc:
        return fail_naming_flag("learning-curve", exc, _FLAGS)
    except (DatasetError, ValueError, OSError) as exc:
        return fail("learning-curve", str(exc))
    except KeyboardInterrupt:
        print("\navo learning-curve: interrupted; nothing written", file=sys.stderr)
        return 130
    record = {"dataset": str(args.data), **hashes, **record}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    png = plot_curve(record, out.with_suffix(".png"))
    for p in record["points"]:
        print(
            f"avo learning-curve: {args.mode}: {p['trials']} trials ({p['train_samples']} states): "
            f"validation R^2 {p['r2']:.3f} (95 % {p['r2_interval'][0]:.3f} .. {p['r2_interval'][1]:.3f}), "
            f"MSE {p['mse']:.4g} (Var(rho) {record['val_rho_variance']:.4g}); "
            f"by knot t = 0 .. {len(p['knot_r2']) - 1}: {' '.join(f'{r:.2f}' for r in p['knot_r2'])}"
        )
    print(f"avo learning-curve: wrote {out}, {png}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from avo_core.cli import fail
    from avo_core.data.dataset import VALUES_DIR, DatasetError, check_dataset, resume_command

    try:
        found = check_dataset(args.data)
    except DatasetError as exc:
        return fail("data-check", str(exc))
    m = found.manifest
    listed = len(m.get("shards", []))
    print(
        f"{args.data}: {found.trials_listed} trials in {listed} shards listed (of {m.get('trials')} asked, "
        f"config hash {m.get('config_hash')}); {len(found.verified)} verified by checksum, "
        f"{len(found.unrecorded)} readable with no checksum recorded, {len(found.absent)} absent, "
        f"{len(found.damaged)} damaged"
    )
    for name, why in found.damaged.items():
        print(f"  damaged {name}: {why}")
    if found.extracted:
        print(
            f"{len(found.extracted)} of the {len(found.absent)} absent shards are here as value extracts "
            f"({VALUES_DIR}/, checked by checksum): avo train and avo learning-curve read the whole dataset; "
            "avo train-diffusion reads only whole shards"
        )
    if found.absent or found.damaged:
        print(
            f"Make the absent and damaged shards again (the complete ones are skipped, a damaged one is "
            f"redone): {resume_command(m, args.data)}"
        )
    return 0 if found.ok else 1


def _extract(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from avo_core.cli import fail
    from avo_core.data.dataset import DatasetError, extract_values, read_manifest

    if args.first_shard < 0:
        return fail("data-extract", f"--first-shard must be >= 0, got {args.first_shard}")
    try:
        listed = [
            e for e in read_manifest(args.data).get("shards", []) if int(e["index"]) >= args.first_shard
        ]
        with tqdm(total=len(listed), desc="extract", unit="shard", disable=args.no_progress) as bar:
            result = extract_values(args.data, args.first_shard, progress=bar.update)
    except (DatasetError, OSError) as exc:
        return fail("data-extract", str(exc))
    print(
        f"avo data-extract: shards {args.first_shard} and up: {len(result.written)} value extract(s) "
        f"written, {len(result.kept)} up to date, {len(result.missing)} shard(s) absent with none; "
        f"wrote {result.index}"
    )
    if result.missing:
        print(
            f"  absent without an extract: {', '.join(result.missing[:5])}"
            + (", ..." if len(result.missing) > 5 else "")
        )
    return 1 if result.missing else 0


def _size(text: str) -> int | None:
    """A training size of ``--sizes``: a whole number, or 'all' (None)."""
    if text == "all":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number of trials or 'all', got {text!r}"
        ) from None


def _dataset_args(parser: argparse.ArgumentParser, out_help: str, seed_help: str, mismatch_help: str) -> None:
    """The arguments ``avo train`` and ``avo learning-curve`` share: the dataset, the mode, the output,
    the ensemble's sizes and training settings."""
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset directory (avo collect --out)")
    parser.add_argument("--mode", required=True, help="sub-task mode of value.modes (regrasp, turn)")
    parser.add_argument("--out", required=True, metavar="FILE", help=out_help)
    parser.add_argument("--epochs", type=int, default=None, help="epochs (default value.train.epochs)")
    parser.add_argument("--seed", type=int, default=0, help=seed_help)
    parser.add_argument(
        "--members", type=int, default=None, help="ensemble size M (default value.num_members)"
    )
    parser.add_argument("--params", metavar="FILE", help="YAML parameter file overriding the defaults")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--allow-config-mismatch", action="store_true", help=mismatch_help)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo train``, ``avo learning-curve``, ``avo data-check`` and ``avo data-extract``."""
    d = sub.add_parser(
        "data-check",
        help="check a dataset against its manifest: every listed shard present, its SHA-256 and CRCs good",
        description="A dataset may be held in part (git holds the shards that fit; the manifest lists every "
        "shard with its checksum). Prints what is verified, absent or damaged and the avo collect call "
        "that makes the rest; exits 1 unless every listed shard is here and good.",
    )
    d.add_argument("data", metavar="DIR", help="dataset directory (avo collect --out)")
    d.set_defaults(func=_check)
    x = sub.add_parser(
        "data-extract",
        help="write the value extracts of a dataset's shards (what avo train reads, a seventh of a shard)",
        description="For every shard the manifest lists, from --first-shard on, that is here in full: "
        "DIR/values/values_IIIII.npz with the labels, filters and every sub-task's states (float32) and "
        "zeta, and DIR/values/index.json with each extract's SHA-256 and its shard's. Git holds these "
        "for the shards it does not hold in full, so avo train and avo learning-curve read the whole "
        "dataset on any clone. Extracts already made from the same shard file are kept. Exits 1 when a "
        "listed shard is absent and has no extract. Format: avo_core/data/dataset.py.",
    )
    x.add_argument("data", metavar="DIR", help="dataset directory (avo collect --out)")
    x.add_argument(
        "--first-shard", type=int, default=0, help="extract shards of this index and up (default 0: all)"
    )
    x.add_argument("--no-progress", action="store_true", help="no progress bar")
    x.set_defaults(func=_extract)
    c = sub.add_parser(
        "learning-curve",
        help="validation MSE and R^2 of a value-function mode against the number of training trials",
        description="One validation set drawn once (seeded) from the dataset's usable trials; training sets "
        "of the given sizes, the first trials of the rest in seed order; a fresh ensemble per size with the "
        "value settings. Writes FILE (.json) and the PNG beside it. Format: avo_core/value/curve.py.",
    )
    _dataset_args(
        c,
        out_help="the curve's JSON (.json); the PNG goes beside it",
        seed_help="seed of the validation draw, initialisation and batches",
        mismatch_help="use a dataset collected under other trial settings (its config hash differs)",
    )
    c.add_argument(
        "--sizes",
        type=_size,
        nargs="+",
        default=[1000, 2000, 5000, None],
        metavar="N",
        help="training trials per point, ascending; the last may be 'all' (every usable trial besides the "
        "validation set); default 1000 2000 5000 all",
    )
    c.add_argument("--val-trials", type=int, default=500, help="validation trials (default 500)")
    c.set_defaults(func=_curve)
    p = sub.add_parser(
        "train",
        help="train a value-function ensemble (one sub-task mode) on a dataset made by `avo collect`",
        description="Inputs: every executed state of the mode's sub-task with its knot index (and zeta for "
        "the turn); target: the trial's rho. Split train/validation by trajectory; each member keeps its "
        "best-validation epoch. Writes FILE, FILE's .curve.png and .json beside it.",
    )
    _dataset_args(
        p,
        out_help="checkpoint to write (.pt)",
        seed_help="seed of the split, initialisation and batches",
        mismatch_help="train on a dataset collected under other trial settings (its config hash differs; "
        "without this it is refused, naming both hashes)",
    )
    p.set_defaults(func=_train)
