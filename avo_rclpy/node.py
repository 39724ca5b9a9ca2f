"""``run_node``: parse ``--params FILE``, load the configuration, build the node, spin it.

Every node process of the graph is ``main(argv) = run_node(factory, argv, description)``. It
exits 0 on Ctrl-C or SIGTERM and 2, with the reason on stderr, on a bad configuration or a
node that cannot start; an unexpected exception propagates. ``kill -USR1 PID`` prints the
stack of every thread of a node to its stderr (a node that hangs, or will not stop, says where).
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from avo_core.config import ConfigError, load_config
from avo_core.network import NetworkError, apply_network_defaults
from avo_rclpy.watchdog import flush_and_arm, flush_standard_streams

NodeFactory = Callable[[dict[str, Any], argparse.Namespace, Context], Node]


class GraphNode(Node):
    """rclpy's Node, for the nodes of the graph: run by :func:`run_node`, the ROS part of its
    clean-up (rclpy's ``destroy_node``, in which Fast DDS destroys the process's participant with
    its last node) runs under an exit watchdog. Fast DDS can spin without end there, holding the
    GIL, when other participants leave at the same moment, as the whole graph does on Ctrl-C
    (avo_rclpy/watchdog.py); past ``ros.node.teardown_timeout_s`` the process then ends with its
    exit status instead of waiting for the launcher's SIGTERM and SIGKILL.

    A subclass releases its own resources first (the CAN driver's servo-off, its threads' joins)
    and calls ``super().destroy_node()`` last: that work is not timed. Constructed anywhere else
    (a test), a GraphNode is a plain Node."""

    # Set by run_node just before it destroys the node: (seconds, exit status, who).
    _clean_up_watchdog: tuple[float, int, str] | None = None

    def destroy_node(self) -> None:
        armed = self._clean_up_watchdog
        watchdog = flush_and_arm(*armed) if armed is not None else None
        try:
            super().destroy_node()
        finally:
            if watchdog is not None:
                watchdog.cancel()


def run_node(
    factory: NodeFactory,
    argv: Sequence[str] | None,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    *,
    startup_errors: tuple[type[BaseException], ...] = (ValueError, OSError),
    poll: bool = False,
) -> int:
    """Run ``factory(cfg, args, context)`` until Ctrl-C or SIGTERM.

    ``add_arguments`` adds flags beside ``--params``; ROS arguments (``--ros-args ...``) pass
    through untouched. An exception of ``startup_errors`` raised while the node is built (a bad
    setting, a missing device, an unreadable checkpoint) exits 2 with its message.

    Every node's executor is woken at least every ``ros.node.spin_timeout_s`` (a steady-clock
    timer) and then checks its context: rclpy's signal handler can wake the executor just
    before it shuts the context down, and a node that nothing else wakes would then sleep
    through its stop.

    ``poll``: our own signal handlers instead of rclpy's, which set a flag the loop checks (the
    sim bridge: it publishes from its own thread and has no ROS timers or subscriptions).
    """
    parser = argparse.ArgumentParser(prog=description, description=description)
    parser.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    if add_arguments is not None:
        add_arguments(parser)
    args, _ = parser.parse_known_args(argv)
    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        print(f"{description}: {exc}", file=sys.stderr)
        return 2
    try:  # a node started by hand joins the graph's network as the launcher's nodes do
        apply_network_defaults(cfg, os.environ)
    except NetworkError as exc:
        print(f"{description}: {exc}", file=sys.stderr)
        return 2
    wake = float(cfg["ros"]["node"]["spin_timeout_s"])
    teardown = float(cfg["ros"]["node"]["teardown_timeout_s"])
    if not wake > 0:
        print(f"{description}: ros.node.spin_timeout_s must be > 0 (seconds), got {wake}", file=sys.stderr)
        return 2
    if hasattr(signal, "SIGUSR1"):
        try:
            faulthandler.register(signal.SIGUSR1, all_threads=True)
        except (AttributeError, OSError, RuntimeError, ValueError):
            pass  # stderr is no file (captured, embedded): no stack dumps, the node runs as usual
    stop = threading.Event()
    previous: dict[int, Any] = {}  # handlers to restore on exit (poll mode)
    if poll:
        previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        handlers = SignalHandlerOptions.NO
    else:
        # rclpy's handlers shut the context down, then call the previous handler: make that one
        # only note the stop, so a Ctrl-C cannot raise KeyboardInterrupt in the middle of the
        # clean-up (and one that lands before rclpy.init is not lost).
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        # rclpy installs its SIGINT/SIGTERM handlers only for the default context unless asked:
        # without them SIGTERM kills the process with no clean-up (no servo-off on the hand).
        handlers = SignalHandlerOptions.ALL
    context = Context()
    rclpy.init(context=context, signal_handler_options=handlers)
    node: Node | None = None
    try:
        try:
            node = factory(cfg, args, context)
        except Exception as exc:
            if not context.ok() or stop.is_set():  # stopped while starting up: a clean exit
                return 0
            if isinstance(exc, startup_errors):
                print(f"{description}: cannot start: {exc}", file=sys.stderr)
                return 2
            raise
        try:
            executor = make_executor(cfg, context)
            executor.add_node(node)
        except Exception:
            if not context.ok() or stop.is_set():  # Ctrl-C / SIGTERM while the node was built
                return 0
            raise
        if stop.is_set() or not context.ok():
            shutdown_executor(executor, description)
            return 0
        node.get_logger().info("ready")  # (after the executor: a Ctrl-C on seeing it finds one)
        try:
            orphaned = _orphan_check(node, context, stop)
            if poll:
                while not stop.is_set() and context.ok() and not orphaned():
                    executor.spin_once(timeout_sec=wake)
            elif not isinstance(executor, SingleThreadedExecutor):
                # The EventsExecutor runs every callback for up to ros.node.spin_timeout_s, then
                # this loop looks at the stop and the launcher. (A steady-clock timer, as below,
                # never fires under it in a node on sim time, and then nothing else did either.)
                never = Future()
                while not stop.is_set() and context.ok() and not orphaned():
                    executor.spin_until_future_complete(never, timeout_sec=wake)
            else:
                # A steady-clock timer wakes the executor at least every ros.node.spin_timeout_s,
                # so that spin() looks at its context again even when nothing else arrives (and
                # sees a launcher that is gone).
                node.create_timer(wake, orphaned, clock=Clock(clock_type=ClockType.STEADY_TIME))
                executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            # A callback that was running when Ctrl-C / SIGTERM shut the context down fails on its
            # next publish ("context is invalid"): that is the shutdown, not a fault of the node.
            if context.ok() and not stop.is_set():
                raise
        finally:
            shutdown_executor(executor, description)
    finally:
        if isinstance(node, GraphNode):
            failing = sys.exc_info()[0] is not None  # an exception on its way out: Python's status 1
            node._clean_up_watchdog = (teardown, 1 if failing else 0, description)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        for s, h in previous.items():
            signal.signal(s, h)
    return 0


# Executors shut down by shutdown_executor: kept until the process ends (see there).
_KEPT_EXECUTORS: list[Any] = []


def shutdown_executor(executor: Any, description: str, timeout: float = 0.5) -> bool:
    """Shut ``executor`` down and keep it until the process ends; False, with a line on stderr,
    when the shutdown did not finish.

    rclpy's C++ EventsExecutor stops with an exception when it cannot clear an entity's rcl
    callback, or returns False when a spin is still running after ``timeout``, and then still holds
    that callback; destroyed so, it aborts the process ("Destroying callback manager with callbacks
    remaining", SIGABRT). Seen once in `make test` as the planner's exit code -6 after an otherwise
    clean stop. Such an executor is kept alive here instead: its callbacks stay valid, and the
    process ends through :func:`exit_process`, which runs no destructors."""
    # Kept in every case: an EventsExecutor whose shutdown returned True still aborted the process
    # as it was destroyed at run_node's return (the value server after SIGINT, about 1 run in 8 of
    # tests/ros/test_run_node.py on 2 cores). A node process ends through exit_process, which runs
    # no destructors, so a kept executor is never destroyed.
    _KEPT_EXECUTORS.append(executor)
    try:
        if executor.shutdown(timeout_sec=timeout) is not False:
            return True
        why = f"executor was still spinning {timeout:g} s into its shutdown"
    except Exception as exc:  # the executor's own failure; the node's clean-up still runs
        why = f"executor's shutdown failed ({exc})"
    print(f"{description}: the {why}; it is kept until exit", file=sys.stderr)
    return False


def make_executor(cfg: dict[str, Any], context: Context) -> Any:
    """The executor ``ros.node.executor`` names for ``context``: rclpy's C++ EventsExecutor
    (events) or its Python SingleThreadedExecutor (single_threaded). bench/executor_cost_2cores.json:
    a node taking 333 JointState messages a second under /clock used 0.57 cores with the Python
    one, 0.13 with the events one."""
    if cfg["ros"]["node"]["executor"] == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def _orphan_check(node: Node, context: Context, stop: threading.Event) -> Callable[[], bool]:
    """A check that stops the node once the launcher that started it is gone.

    The launcher passes its pid in ``AVO_LAUNCHER_PID``; a node whose parent is no longer that
    process (the launcher was killed: SIGKILL, OOM) would otherwise run on with nobody to stop it.
    It logs why, then shuts the context down as Ctrl-C does. Without the variable (a node started
    by hand) it never fires."""
    text = os.environ.get("AVO_LAUNCHER_PID", "")
    launcher = int(text) if text.isdigit() else None

    def orphaned() -> bool:
        if launcher is None or os.getppid() == launcher or stop.is_set():
            return False
        stop.set()
        node.get_logger().error(f"the launcher (pid {launcher}) is gone; stopping")
        rclpy.try_shutdown(context=context)
        return True

    return orphaned


def exit_process(code: int) -> NoReturn:
    """End a node process with ``code`` now, after :func:`run_node` has cleaned up (node
    destroyed, context shut down, the hand's servos off): ``if __name__ == "__main__":
    exit_process(main())``.

    Skips the interpreter's own finalisation, which is slow once torch is imported: measured on
    the 2-core machine, ``import torch`` alone adds 1.05 s between a script's last line and its
    exit, and the planner and the value server took 1.3-1.5 s to exit after run_node returned
    (the other nodes 0.25 s). On a loaded machine that ran past the launcher's SIGINT window
    (``ros.launcher.sigint_timeout_s``) and a value server was SIGKILLed. Python logging and the
    standard streams are flushed first; nothing of ours relies on atexit.
    """
    logging.shutdown()
    flush_standard_streams()
    os._exit(code)
