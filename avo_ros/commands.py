"""Sub-commands of ``avo`` provided by avo_ros: launch, topic, bag, demo.

ROS is imported when a command runs, not when ``avo --help`` builds the parser.
"""

from __future__ import annotations

import argparse
import sys

from avo_core.cli import int_range, positive_float


def _launch(args: argparse.Namespace) -> int:
    from avo_ros.launcher import launch

    return launch(args.target, args.params, args.emulate)


def _guard(fn):  # noqa: ANN001, ANN202 - a small decorator for the tool commands
    def run(args: argparse.Namespace) -> int:
        from avo_core.config import ConfigError
        from avo_ros.tools import ToolError, UsageError

        try:
            return fn(args)
        except ConfigError as exc:
            print(f"avo {args.command}: --params: {exc}", file=sys.stderr)
            return 2
        except UsageError as exc:
            print(f"avo {args.command}: {exc}", file=sys.stderr)
            return 2
        except ToolError as exc:
            print(f"avo {args.command}: {exc}", file=sys.stderr)
            return 1

    return run


@_guard
def _topic(args: argparse.Namespace) -> int:
    from avo_ros import tools

    timeout = args.timeout if args.timeout is not None else tools.discovery_timeout(args.params)
    if args.topic_command == "list":
        return tools.topic_list(args.show_types, timeout, tools.list_settle(args.params))
    if args.topic_command == "echo":
        count = 1 if args.once else args.count
        return tools.topic_echo(args.topic, count, timeout, args.wait)
    window = args.window if args.window is not None else tools.hz_window(args.params)
    return tools.topic_hz(args.topic, window, args.duration, timeout)


@_guard
def _bag(args: argparse.Namespace) -> int:
    from avo_ros import bag, tools

    if args.bag_command == "info":
        return bag.info(args.path)
    timeout = args.timeout if args.timeout is not None else tools.discovery_timeout(args.params)
    return bag.record(args.output, args.topics, args.all, args.duration, timeout)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo launch``, ``avo topic``, ``avo bag`` and ``avo demo`` to the ``avo`` parser."""
    p = sub.add_parser("launch", help="start the ROS node graph against the sim or the hardware")
    p.add_argument("target", choices=["sim", "hardware"], help="which graph (ros.launcher.targets)")
    p.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    p.add_argument(
        "--emulate",
        action="store_true",
        help="hardware only: a dry run, the CAN driver and the Vicon adapter against emulators",
    )
    p.set_defaults(func=_launch)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--params", default=None, help="YAML parameter file (ros.tools settings)")
        q.add_argument("--timeout", type=positive_float, default=None, help="discovery wait, s (ros.tools)")

    t = sub.add_parser("topic", help="list, echo and measure topics of the running graph")
    tsub = t.add_subparsers(dest="topic_command", metavar="SUBCOMMAND", required=True)
    q = tsub.add_parser("list", help="topics on the graph")
    q.add_argument("-t", "--show-types", action="store_true", help="also print each topic's type")
    common(q)
    q = tsub.add_parser("echo", help="print a topic's messages as YAML")
    q.add_argument("topic")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--once", action="store_true", help="print one message and exit")
    g.add_argument("-n", "--count", type=int_range(1), default=None, help="print N messages and exit")
    q.add_argument(
        "--wait", type=positive_float, default=None, help="give up after this many seconds (exit 1)"
    )
    common(q)
    q = tsub.add_parser("hz", help="receive rate of a topic")
    q.add_argument("topic")
    q.add_argument(
        "--window", type=positive_float, default=None, help="report period, s (ros.tools.hz_window_s)"
    )
    q.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    common(q)
    t.set_defaults(func=_topic)

    b = sub.add_parser("bag", help="record topics to a rosbag2 (MCAP) directory, or describe one")
    bsub = b.add_subparsers(dest="bag_command", metavar="SUBCOMMAND", required=True)
    q = bsub.add_parser("record", help="record topics until Ctrl-C or --duration")
    q.add_argument("-o", "--output", required=True, help="bag directory to create")
    q.add_argument("topics", nargs="*", help="topics to record (or --all)")
    q.add_argument("--all", action="store_true", help="record every topic, including ones that appear later")
    q.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    common(q)
    q = bsub.add_parser("info", help="duration, topics, types and message counts of a bag")
    q.add_argument("path")
    b.set_defaults(func=_bag)

    register_demo(sub)


def _demo_ros(args: argparse.Namespace) -> int:
    from avo_ros.demo import demo

    return demo(args)


def register_demo(sub: argparse._SubParsersAction) -> None:
    """``avo demo``: one task through the launched sim graph (``avo trial`` is the in-process one)."""
    d = sub.add_parser(
        "demo",
        help="launch the sim node graph, run one task through it, print the result, shut down",
    )
    d.add_argument("--method", default="to", help="planning method (avo_core.eval.experiment registry)")
    d.add_argument("--budget", default="low", help="iteration budget of solver.budgets (default low)")
    d.add_argument("--seed", type=int, default=0, help="start-state and planner seed (default 0)")
    d.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    d.add_argument("--verbose", action="store_true", help="stream the nodes' output to stderr")
    d.set_defaults(func=_demo_ros)
