"""Sub-commands of ``avo`` provided by avo_ros: launch, task, topic, bag, demo, view.

ROS is imported when a command runs, not when ``avo --help`` builds the parser.
"""

from __future__ import annotations

import argparse
import sys

from avo_core.cli import add_budget, add_method, add_params, int_range, positive_float, shipped


def _launch(args: argparse.Namespace) -> int:
    from avo_ros.launcher import launch

    return launch(args.target, args.params, args.emulate, args.allow_network)


def _guard(fn):  # noqa: ANN001, ANN202 - a small decorator for the tool commands
    def run(args: argparse.Namespace) -> int:
        name = f"avo {args.command} {getattr(args, f'{args.command}_command', '')}".rstrip()
        if not getattr(args, "owns_process", False):  # main() called by a test or a library
            return _run_guarded(fn, args, name)
        from avo_core.config import ConfigError
        from avo_ros.tools import owning_the_process, teardown_timeout

        try:
            timeout = teardown_timeout(args.params)
        except ConfigError as exc:
            print(f"{name}: --params: {exc}", file=sys.stderr)
            return 2
        return owning_the_process(lambda: _run_guarded(fn, args, name), timeout)

    return run


def _run_guarded(fn, args: argparse.Namespace, name: str) -> int:  # noqa: ANN001
    """fn(args), its errors as one line and an exit status."""
    from avo_core.config import ConfigError
    from avo_ros.tools import Interrupted, ToolError, UsageError

    try:
        return int(fn(args))
    except ConfigError as exc:
        print(f"{name}: --params: {exc}", file=sys.stderr)
        return 2
    except UsageError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    except ToolError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 1
    except Interrupted:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


def _config(args: argparse.Namespace) -> dict:
    from avo_core.config import load_config

    return load_config(args.params)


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


@_guard
def _task(args: argparse.Namespace) -> int:
    from avo_ros import task

    settings = task.Settings.from_config(_config(args), args.timeout)
    if args.task_command == "start":
        return task.task_start(settings, args.follow)
    if args.task_command == "abort":
        return task.task_abort(settings)
    return task.task_status(settings)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo launch``, ``avo task``, ``avo topic``, ``avo bag`` and ``avo demo`` to the ``avo`` parser."""
    targets = ", ".join(shipped("ros", "launcher", "targets"))
    p = sub.add_parser(
        "launch",
        help="start the ROS node graph against the sim or the hardware; Ctrl-C stops every node",
        description="Start the node graph of a target as separate processes (the nodes of "
        f"ros.launcher.targets: {targets}), each line of their output prefixed with the node's name. "
        "The graph then waits for an operator: `avo task start` (in another shell with the same "
        "ROS_DOMAIN_ID) runs a task, `avo task status` shows where it is. Ctrl-C or SIGTERM stops "
        "every node (within 5 s); a node that exits by itself is restarted or stops the launch (exit 1), "
        "as ros.launcher.on_exit says. The nodes join ros.network's ROS domain (42) on localhost "
        "unless ROS_DOMAIN_ID / ROS_AUTOMATIC_DISCOVERY_RANGE are set.",
    )
    p.add_argument("target", choices=["sim", "hardware"], help="which graph: sim or hardware")
    add_params(p, "every node reads the same file")
    p.add_argument(
        "--emulate",
        action="store_true",
        help="hardware only: a dry run, the CAN driver and the Vicon adapter against emulators",
    )
    p.add_argument(
        "--allow-network",
        action="store_true",
        help="hardware: start even when DDS discovery reaches other machines (ROS_AUTOMATIC_DISCOVERY_RANGE "
        "SUBNET, ROS_STATIC_PEERS); without it the hardware graph refuses (no DDS security: any "
        "process there could command the hand; README, Security)",
    )
    p.set_defaults(func=_launch)

    def common(q: argparse.ArgumentParser) -> None:
        add_params(q, "its ros.tools section sets the waits")
        q.add_argument(
            "--timeout",
            type=positive_float,
            default=None,
            help="discovery wait, s (default ros.tools.discovery_timeout_s: "
            f"{shipped('ros', 'tools', 'discovery_timeout_s')})",
        )

    t = sub.add_parser(
        "task",
        help="start, abort or show the task of a launched graph (its sequencer's services)",
        description="Drive a graph started with `avo launch` without ros2cli: start calls "
        "/avo/task/start (std_srvs/Trigger) and prints the sequencer's answer, or its reason for "
        "refusing; abort calls /avo/task/abort; status prints the sequencer's phase, the contact mode, "
        "the state's validity, the last task events and the planner's last diagnostics.",
    )
    tsub = t.add_subparsers(dest="task_command", metavar="SUBCOMMAND", required=True)

    def task_common(q: argparse.ArgumentParser) -> None:
        add_params(q, "topic and service names (ros.topics, ros.services) and ros.tools")
        q.add_argument(
            "--timeout",
            type=positive_float,
            default=None,
            help="how long to wait for the sequencer's service, s (default ros.tools.task_service_timeout_s: "
            f"{shipped('ros', 'tools', 'task_service_timeout_s')})",
        )

    q = tsub.add_parser(
        "start",
        help="start a task (exit 1 with the sequencer's reason when it refuses)",
        description="Call the sequencer's start service. It refuses while a task runs, without a valid "
        "/avo/state, or when the task's contact sequence is invalid; the reason is printed (exit 1).",
    )
    q.add_argument(
        "--follow",
        action="store_true",
        help="then print the task's events and the planner's per-action diagnostics until it ends "
        "(exit 0 when FINISHED, 1 when ABORTED; Ctrl-C stops following, the task goes on)",
    )
    task_common(q)
    q = tsub.add_parser(
        "abort",
        help="abort the running task (the hand holds its last measured position)",
        description="Call the sequencer's abort service: the task ends ABORTED and the hand is commanded "
        "to hold its last measured joint positions.",
    )
    task_common(q)
    q = tsub.add_parser(
        "status",
        help="the sequencer's phase, contact mode, state validity, last events, planner diagnostics",
        description="Read what the sequencer and the planner publish (latched events, contact mode and "
        "diagnostics, the latest /avo/state) and print where the task is: IDLE, RUNNING, FINISHED or "
        "ABORTED with its reason.",
    )
    task_common(q)
    t.set_defaults(func=_task)

    t = sub.add_parser(
        "topic",
        help="list, echo and measure topics of the running graph",
        description="Look at the live graph without the ros2 CLI: list its topics, print a topic's "
        "messages as YAML, or measure its receive rate. Ctrl-C ends echo and hz (exit 0).",
    )
    tsub = t.add_subparsers(dest="topic_command", metavar="SUBCOMMAND", required=True)
    q = tsub.add_parser(
        "list",
        help="topics on the graph",
        description="Print the topics that have publishers or subscribers, once discovery has settled "
        "(ros.tools.list_settle_s without a change).",
    )
    q.add_argument("-t", "--show-types", action="store_true", help="also print each topic's type")
    common(q)
    q = tsub.add_parser(
        "echo",
        help="print a topic's messages as YAML",
        description="Subscribe with the QoS its publishers offer (so latched history arrives) and print "
        "each message as a YAML document, until Ctrl-C or -n messages.",
    )
    q.add_argument("topic", help="topic name, e.g. /avo/state")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--once", action="store_true", help="print one message and exit")
    g.add_argument("-n", "--count", type=int_range(1), default=None, help="print N messages and exit")
    q.add_argument(
        "--wait",
        type=positive_float,
        default=None,
        help="give up after this many seconds in all, discovery included (exit 1)",
    )
    common(q)
    q = tsub.add_parser(
        "hz",
        help="receive rate of a topic",
        description="Print the receive rate of a topic (mean rate, min/max/std of the periods) every "
        "--window seconds, until Ctrl-C or --duration.",
    )
    q.add_argument("topic", help="topic name, e.g. /avo/state")
    q.add_argument(
        "--window",
        type=positive_float,
        default=None,
        help=f"report period, s (default ros.tools.hz_window_s: {shipped('ros', 'tools', 'hz_window_s')})",
    )
    q.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    common(q)
    t.set_defaults(func=_topic)

    b = sub.add_parser(
        "bag",
        help="record topics to a rosbag2 (MCAP) directory, or describe one",
        description="Bags are rosbag2 directories (MCAP + metadata.yaml) that carry every message "
        "definition, so standard rosbag2 tooling and the rosbags library read them without avo_msgs.",
    )
    bsub = b.add_subparsers(dest="bag_command", metavar="SUBCOMMAND", required=True)
    q = bsub.add_parser(
        "record",
        help="record topics until Ctrl-C or --duration",
        description="Record the named topics (or --all, including topics that appear later) until "
        "Ctrl-C, SIGTERM or --duration; the bag is closed and its counts printed either way (exit 0).",
    )
    q.add_argument("-o", "--output", required=True, metavar="DIR", help="bag directory to create")
    q.add_argument("topics", nargs="*", help="topics to record (or --all)")
    q.add_argument("--all", action="store_true", help="record every topic, including ones that appear later")
    q.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    common(q)
    q = bsub.add_parser(
        "info",
        help="duration, times, topics, types and message counts of a bag",
        description="Print a bag's files, storage, duration, first and last receive time (local time "
        "and Unix seconds) and each topic's type and message count.",
    )
    q.add_argument("path", metavar="DIR", help="bag directory (avo bag record -o DIR)")
    b.set_defaults(func=_bag)

    register_demo(sub)
    register_faults(sub)
    register_view(sub)


@_guard
def _view(args: argparse.Namespace) -> int:
    from avo_ros import tools
    from avo_ros.view import view

    timeout = args.timeout if args.timeout is not None else tools.discovery_timeout(args.params)
    return view(_config(args), args.host, args.port, args.mcap, not args.no_server, args.duration, timeout)


def register_view(sub: argparse._SubParsersAction) -> None:
    """``avo view``: the running graph in 3D for Foxglove (websocket and MCAP)."""
    ros = shipped("ros")  # one read of ros.yaml for the defaults below
    v = sub.add_parser(
        "view",
        help="the running graph in 3D for Foxglove: hand, screwdriver, plans, contact forces (live, MCAP)",
        description="Run beside a launched graph (sim or hardware): draw the hand's links at the measured "
        "joints, the screwdriver at its measured pose, the best plan's fingertip paths and every "
        "particle's, the planned contact forces as arrows, the contact mode and the task events, and "
        "serve them with the foxglove-sdk on ws://HOST:PORT (in Foxglove: Open connection -> Foxglove "
        "WebSocket) and, with --mcap FILE, write the same channels into an MCAP file Foxglove opens. "
        "Ctrl-C or SIGTERM stops it (exit 0).",
    )
    v.add_argument(
        "--host",
        default=None,
        help=f"address to serve on (default ros.view.host: {ros['view']['host']})",
    )
    v.add_argument(
        "--port",
        type=int,
        default=None,
        help=f"websocket port (default ros.view.port: {ros['view']['port']}; 0 picks a free one)",
    )
    v.add_argument(
        "--mcap", default=None, metavar="FILE", help="also write the scene channels to this new MCAP file"
    )
    v.add_argument("--no-server", action="store_true", help="with --mcap: record only, serve no websocket")
    v.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="stop after this many seconds (exit 1 if no /avo/state arrived by then)",
    )
    add_params(v, "topic names (ros.topics), QoS depths and ros.view")
    v.add_argument(
        "--timeout",
        type=positive_float,
        default=None,
        help="after this many seconds, name the topics that have no publisher yet (default "
        f"ros.tools.discovery_timeout_s: {ros['tools']['discovery_timeout_s']})",
    )
    v.set_defaults(func=_view)


def _faults(args: argparse.Namespace) -> int:
    from avo_ros.faults import faults_command

    return faults_command(args)


def register_faults(sub: argparse._SubParsersAction) -> None:
    """``avo faults``: the fault matrix through the launched sim graph."""
    rows = ", ".join(r["name"] for r in shipped("ros", "faults", "rows"))
    f = sub.add_parser(
        "faults",
        help="inject each fault of the matrix into the launched sim graph mid-task; print the table",
        description="For each row of ros.faults.rows: start a task on `avo launch sim`, inject the fault "
        "(kill a node, silence mocap / joint_states / /clock on the sim bridge, starve the CPU, signal "
        "the launcher) after ros.faults.inject_after_steps actions, and record how it was detected, after "
        "how long, what the hand did and how the task ended. Exit 0 when every row ended as its "
        f"`expect` says, 1 otherwise. Rows: {rows}.",
    )
    add_params(f, "the launched nodes read it too")
    f.add_argument(
        "--graph",
        choices=("sim", "hardware"),
        default="sim",
        help="sim: ros.faults.rows through `avo launch sim`; hardware: ros.faults.hardware_rows through "
        "`avo launch hardware --emulate` (the README's second table)",
    )
    f.add_argument("--rows", default=None, metavar="NAME,...", help="only these rows, in this order")
    f.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON")
    f.add_argument(
        "--readme", default=None, metavar="README", help="rewrite the table between its faults markers"
    )
    f.add_argument(
        "--update",
        action="store_true",
        help="with --rows and --json FILE: rerun those rows and replace them in FILE, keeping its others",
    )
    f.add_argument("--verbose", action="store_true", help="stream the nodes' output to stderr")
    f.set_defaults(func=_faults)


def _demo_ros(args: argparse.Namespace) -> int:
    from avo_ros.demo import demo

    return demo(args)


def register_demo(sub: argparse._SubParsersAction) -> None:
    """``avo demo``: one task through the launched sim graph (``avo trial`` is the in-process one)."""
    d = sub.add_parser(
        "demo",
        help="launch the sim node graph, run one task through it, print the result, shut down",
        description="`avo launch sim`, then `avo task start` once the state is valid, follow the task "
        "to its end (one line per action), print the result (angle difference to the goal, yaw "
        "turned, drop, planning time per action) and stop the graph. Exit 0 when the task finished "
        "and the graph shut down cleanly. The default method is the project's own, AVO (value-guided "
        "CSVTO, its J_V from the value server).",
    )
    add_method(d, default="avo")
    add_budget(d)
    d.add_argument("--seed", type=int, default=0, help="start-state and planner seed (default 0)")
    add_params(d, "the launched nodes read it too")
    d.add_argument("--verbose", action="store_true", help="stream the nodes' output to stderr")
    d.set_defaults(func=_demo_ros)
