"""Sub-commands of ``avo`` provided by sim_bridge: ``avo render``, ``avo evaluate``, ``avo trial``."""

from __future__ import annotations

import argparse
import sys

from avo_core.cli import int_range
from avo_core.config import ConfigError, load_config
from sim_bridge import collect_cli, experiment_cli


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
    print(
        f"avo render: wrote {out} ({len(obs) - 1} actions, {last.t:.2f} s simulated); "
        f"final euler {last.object_euler.round(3).tolist()}, max tilt {last.max_tilt:.3f} rad, "
        f"dropped {last.dropped}"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this package's sub-commands to the ``avo`` parser."""
    p = sub.add_parser(
        "render",
        help="render a simulated rollout (reset with a seed, then actions or a hold) to a GIF/MP4",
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
    p.add_argument("--params", metavar="FILE", help="YAML parameter file overriding the defaults")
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
