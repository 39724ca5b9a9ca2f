"""The ``avo`` command.

Sub-commands are contributed by the packages through the ``avo.commands`` entry-point
group (see pyproject.toml): each provider is ``register(subparsers)`` and adds its own
parsers with ``set_defaults(func=...)``. ``avo_core`` therefore never imports the ROS
packages, and ``avo --help`` lists exactly the commands that are installed.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from importlib.metadata import entry_points
from typing import Any, NoReturn

from avo_core import __version__

# The methods of avo_core.eval.experiment's registry (METHODS), named here so that `avo --help`
# lists them without importing torch (tests/core/test_cli_help.py checks the two agree).
METHOD_NAMES = ("avo", "diffusion_to", "diffusion_to_contact", "hybrid", "single_vf", "to")


def shipped(section: str, *keys: str) -> Any:
    """A value of a shipped config file (no --params), for help texts: ``shipped("solver", "budgets")``."""
    from avo_core.config import shipped_defaults

    value = shipped_defaults(section)
    for key in keys:
        value = value[key]
    return value


def add_params(p: argparse.ArgumentParser, what: str = "") -> None:
    """``--params FILE``, the same flag and words in every command."""
    p.add_argument(
        "--params",
        metavar="FILE",
        default=None,
        help="YAML parameter file overriding any subset of the shipped config (avo_core/config/*.yaml)"
        + (f"; {what}" if what else ""),
    )


def add_method(p: argparse.ArgumentParser, default: str = "to") -> None:
    """``--method`` with the registry's names and the paper's display names in its help."""
    from avo_core.eval.paper import method_label

    names = ", ".join(f"{n} ({method_label(n)})" for n in METHOD_NAMES)
    p.add_argument(
        "--method", default=default, metavar="METHOD", help=f"planning method: {names}; default {default}"
    )


def add_budget(p: argparse.ArgumentParser) -> None:
    """``--budget`` defaulting to ``commands.budget`` (resolved with the --params file), the
    shipped budgets listed."""
    names = ", ".join(shipped("solver", "budgets"))
    p.add_argument(
        "--budget",
        default=None,
        metavar="BUDGET",
        help=f"iteration budget of solver.budgets: {names}; default commands.budget "
        f"({shipped('commands', 'budget')})",
    )


def fail(command: str, message: str, code: int = 2) -> int:
    """Say ``avo COMMAND: message`` on stderr and return ``code`` (2: a usage error), for a
    command's ``return fail(...)``."""
    print(f"avo {command}: {message}", file=sys.stderr)
    return code


def fail_naming_flag(command: str, exc: Exception, flags: dict[str, str]) -> int:
    """``fail`` with exc's message, after the flag of the setting it names (``exc.field``, a key
    of flags: setting -> flag) when it names one."""
    flag = flags.get(getattr(exc, "field", None) or "", "")
    return fail(command, f"{flag + ': ' if flag else ''}{exc}")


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


def join_network(args: argparse.Namespace) -> str | None:
    """Give this process (and the processes it starts) the project's DDS network where the
    environment names none (``ros.network``, of ``--params`` when the command has one): every
    command then talks to the graph an ``avo launch`` in another shell started. None, or why not."""
    from avo_core.config import ConfigError, load_config
    from avo_core.network import NetworkError, apply_network_defaults

    try:
        cfg = load_config(getattr(args, "params", None))
    except ConfigError:
        cfg = load_config()  # the command itself reports what is wrong with the file
    try:
        apply_network_defaults(cfg, os.environ)
    except NetworkError as exc:
        return f"{exc} (see README, Security)"
    return None


def _sigterm(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None, owns_process: bool = False) -> int:
    """Run one command. Ctrl-C or SIGTERM that reaches a command which does not handle it
    itself (the ROS tools, the launcher and the long commands do) ends it with exit 130 and one
    line, never a traceback. ``owns_process``: this command is all the process does (:func:`run`),
    so a command may end it (the ROS tools do, when their clean-up hangs)."""
    previous = None
    try:
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            previous = signal.signal(signal.SIGTERM, _sigterm)
    except ValueError:  # not the main thread (a test calling main): leave signals alone
        previous = None
    command = "avo"
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            print("\navo: name a COMMAND (avo COMMAND --help for its options)", file=sys.stderr)
            return 2
        command = f"avo {args.command}"
        args.owns_process = owns_process
        problem = join_network(args)
        if problem is not None:
            return fail(args.command, problem)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"\n{command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def run() -> NoReturn:
    """The ``avo`` script and ``python -m avo_core.cli``: one command, in a process of its own."""
    sys.exit(main(owns_process=True))


if __name__ == "__main__":
    run()
