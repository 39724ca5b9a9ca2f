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


def fail(command: str, message: str, code: int = 2) -> int:
    """Say ``avo COMMAND: message`` on stderr and return ``code`` (2: a usage error), for a
    command's ``return fail(...)``."""
    print(f"avo {command}: {message}", file=sys.stderr)
    return code


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (argparse names the flag when it is not)."""
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = _number(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def int_range(lo: int, hi: int | None = None):  # noqa: ANN201 - an argparse type factory
    """argparse type: an integer in [lo, hi] (hi None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            span = f">= {lo}" if hi is None else f"from {lo} to {hi}"
            raise argparse.ArgumentTypeError(f"must be {span}, got {value}")
        return value

    return parse


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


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
        parser.print_help(sys.stderr)
        print("\navo: name a COMMAND (avo COMMAND --help for its options)", file=sys.stderr)
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
