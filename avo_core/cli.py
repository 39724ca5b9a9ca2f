"""The ``avo`` command.

Sub-commands are contributed by the packages through the ``avo.commands`` entry-point
group (see pyproject.toml): each provider is ``register(subparsers)`` and adds its own
parsers with ``set_defaults(func=...)``. ``avo_core`` therefore never imports the ROS
packages, and ``avo --help`` lists exactly the commands that are installed.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from avo_core import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avo",
        description="CSVTO + value-function (AVO) planning for an Allegro hand turning a screwdriver.",
    )
    parser.add_argument("--version", action="version", version=f"avo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    providers = sorted(entry_points(group="avo.commands"), key=lambda ep: ep.name)
    for ep in providers:
        try:
            register = ep.load()
        except ImportError as exc:  # e.g. rclpy missing: say which commands are gone and why
            print(f"avo: commands of '{ep.name}' unavailable: {exc}", file=sys.stderr)
            continue
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
