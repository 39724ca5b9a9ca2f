"""Sub-commands of ``avo`` provided by avo_ros: launch, topic, bag."""

from __future__ import annotations

import argparse


def _launch(args: argparse.Namespace) -> int:
    from avo_ros.launcher import launch

    return launch(args.target, args.params)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo launch``, ``avo topic`` and ``avo bag`` to the ``avo`` parser."""
    p = sub.add_parser("launch", help="start the ROS node graph against the sim or the hardware")
    p.add_argument("target", choices=["sim", "hardware"], help="which graph (ros.launcher.targets)")
    p.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    p.set_defaults(func=_launch)
