"""Sub-commands of ``avo`` provided by sim_bridge: ``avo render``, ``avo evaluate``, ``avo trial``,
``avo collect``, ``avo grid-search`` and ``avo protocol``."""

from __future__ import annotations

import argparse
import math
import sys

from avo_core.cli import add_params, int_range
from avo_core.config import ConfigError, load_config
from sim_bridge import collect_cli, experiment_cli, protocol


def _render(args: argparse.Namespace) -> int:
    from sim_bridge.env import InfeasibleStartError
    from sim_bridge.render import load_actions, render_rollout

    try:
        cfg = load_config(args.params)
        actions = load_actions(args.actions) if args.actions else None
        out, obs = render_rollout(
            cfg, args.out, seed=args.seed, actions=actions, width=args.width, height=args.height
        )
    except (ConfigError, ValueError, OSError, RuntimeError, InfeasibleStartError) as exc:
        print(f"avo render: {exc}", file=sys.stderr)
        return 2
    last = obs[-1]
    roll, pitch, yaw = (math.degrees(float(v)) for v in last.object_euler)
    print(
        f"avo render: wrote {out} ({len(obs) - 1} actions, {last.t:.2f} s simulated); final "
        f"roll {roll:.1f} deg, pitch {pitch:.1f} deg, yaw {yaw:.1f} deg, max tilt "
        f"{math.degrees(float(last.max_tilt)):.1f} deg, dropped {'yes' if last.dropped else 'no'}"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this package's sub-commands to the ``avo`` parser."""
    p = sub.add_parser(
        "render",
        help="render a simulated rollout (reset with a seed, then actions or a hold) to a GIF/MP4",
        description="Reset one pybullet world with --seed, then execute --actions (the joint targets "
        "`avo evaluate` saves as DIR/actions/seed_S.npy) or hold the reset grasp, and write the "
        "frames as a video; prints the final orientation and the largest tilt in degrees.",
    )
    p.add_argument(
        "--out", required=True, metavar="FILE", help="output video, .gif (or .mp4 with imageio-ffmpeg)"
    )
    p.add_argument("--seed", type=int, default=0, help="start-state seed (default 0)")
    p.add_argument(
        "--actions",
        metavar="FILE",
        help="joint targets (T, 16) as .npy or .json, one per action; default: hold the reset grasp",
    )
    add_params(p)
    p.add_argument(
        "--width",
        type=int_range(16, 4096),
        default=None,
        help="image width, pixels (default sim.render.width)",
    )
    p.add_argument(
        "--height",
        type=int_range(16, 4096),
        default=None,
        help="image height, pixels (default sim.render.height)",
    )
    p.set_defaults(func=_render)

    experiment_cli.register(sub)
    collect_cli.register(sub)
    protocol.register(sub)
