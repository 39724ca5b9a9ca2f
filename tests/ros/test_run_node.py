"""``run_node`` stops a node whose context is shut down even when nothing wakes its executor."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

QUIET_NODE = """
import threading
import time

from rclpy.node import Node

from avo_rclpy import run_node


class Quiet(Node):
    # No timer, no subscription, no service: nothing ever wakes its executor (the CAN driver with
    # no commands coming, the value server with no queries).
    def __init__(self, context):
        super().__init__("quiet", context=context)
        threading.Thread(target=self._stop_quietly, args=(context,), daemon=True).start()

    def _stop_quietly(self, context):
        time.sleep(0.5)
        print("shutting the context down", flush=True)
        with context.handle:
            # What rclpy's Ctrl-C handler does once it has woken the executor: the context only.
            context.handle.shutdown()


if __name__ == "__main__":
    raise SystemExit(run_node(lambda cfg, args, ctx: Quiet(ctx), None, "quiet_node"))
"""


def test_a_node_nothing_wakes_still_stops_when_its_context_is_shut_down(tmp_path: Path) -> None:
    script = tmp_path / "quiet_node.py"
    script.write_text(QUIET_NODE)
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"the node still spun 10 s after its context was shut down; its output:\n{out}")
    assert "shutting the context down" in out, out
    assert proc.returncode == 0, out


def test_a_spin_timeout_that_is_not_positive_is_refused(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("ros:\n  node:\n    spin_timeout_s: 0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "avo_ros.value_server", "--params", str(params)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert f"{params}: 'ros.node.spin_timeout_s' must be a number > 0" in proc.stderr, proc.stderr


def _start(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "avo_ros.start", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # as the launcher starts its nodes
    )


def test_a_ctrl_c_while_a_node_still_imports_stops_it_cleanly() -> None:
    # The value server imports torch for seconds: the SIGINT lands during its imports (the
    # launcher's start-up, a user's early Ctrl-C). Without avo_ros.start: a KeyboardInterrupt
    # traceback and exit code -2.
    proc = _start(["avo_ros.value_server"])
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "SIGINT while starting up: stopped" in out and "Traceback" not in out, out


def test_a_started_node_stops_on_sigint_with_exit_code_0() -> None:
    proc = _start(["avo_ros.value_server"])
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:  # up: its handlers are run_node's now
        lines.append(line)
        if "ready" in line:
            break
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, "".join(lines) + out
    assert "Traceback" not in out, out


def test_start_without_a_module_says_how_to_use_it() -> None:
    proc = subprocess.run([sys.executable, "-m", "avo_ros.start"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "usage: python -m avo_ros.start MODULE" in proc.stderr


FAILING_SHUTDOWN_NODE = """
import threading
import time

from rclpy.node import Node
from std_msgs.msg import String

import avo_rclpy.node as avo_node
from avo_rclpy import exit_process, run_node

real_make_executor = avo_node.make_executor


class Unfinished:
    # rclpy's EventsExecutor whose shutdown stops with an exception before it clears the callbacks
    # (as it does when it cannot clear one): destroyed after the node, it would abort the process
    def __init__(self, cfg, context):
        self.executor = real_make_executor(cfg, context)

    def __getattr__(self, name):
        return getattr(self.executor, name)

    def shutdown(self, timeout_sec=None):
        raise RuntimeError("Failed to clear the on new message callback for subscription")


avo_node.make_executor = Unfinished


class Listener(Node):
    def __init__(self, context):
        super().__init__("listener", context=context)
        self.create_subscription(String, "/run_node_test/chatter", lambda m: None, 1)
        threading.Thread(target=self._stop, args=(context,), daemon=True).start()

    def _stop(self, context):
        time.sleep(1.0)
        with context.handle:
            context.handle.shutdown()


if __name__ == "__main__":
    exit_process(run_node(lambda cfg, args, ctx: Listener(ctx), None, "listener_node"))
"""


def test_an_executor_whose_shutdown_fails_is_kept_and_the_node_still_exits_0(tmp_path: Path) -> None:
    script = tmp_path / "listener_node.py"
    script.write_text(FAILING_SHUTDOWN_NODE)
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=30)
    out = res.stdout + res.stderr
    assert "callbacks remaining" not in out and res.returncode == 0, (res.returncode, out)
    assert "listener_node: the executor's shutdown failed (Failed to clear the on new message" in out, out


# A GraphNode whose own clean-up takes 1.5 s (longer than ros.node.teardown_timeout_s, 1 s), then
# rclpy's destroy_node hangs holding the GIL, as Fast DDS's spin in a participant's destruction does
# (avo_rclpy/watchdog.py). It stops itself as the quiet node does.
HUNG_CLEAN_UP_NODE = """
import ctypes
import threading
import time

import rclpy.node

from avo_rclpy import GraphNode, run_node


def stuck_in_rclpy_destroy_node(self):
    ctypes.PyDLL(None).sleep(60)


rclpy.node.Node.destroy_node = stuck_in_rclpy_destroy_node


class SlowToClose(GraphNode):
    def __init__(self, context):
        super().__init__("slow_to_close", context=context)
        threading.Thread(target=self._stop_quietly, args=(context,), daemon=True).start()

    def _stop_quietly(self, context):
        time.sleep(0.5)
        with context.handle:
            context.handle.shutdown()

    def destroy_node(self):
        time.sleep(1.5)  # its own resources: not cut short
        print("own clean-up done", flush=True)
        super().destroy_node()


if __name__ == "__main__":
    raise SystemExit(run_node(lambda cfg, args, ctx: SlowToClose(ctx), None, "slow_node"))
"""


def test_a_graph_node_whose_rclpy_clean_up_hangs_exits_0_after_its_own_clean_up(tmp_path: Path) -> None:
    script = tmp_path / "hung_clean_up_node.py"
    script.write_text(HUNG_CLEAN_UP_NODE)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    assert "own clean-up done" in proc.stdout, (proc.stdout, proc.stderr)
    assert "stuck_in_rclpy_destroy_node" in proc.stderr, proc.stderr  # where it hung
    assert 2.5 <= took < 30.0, took  # 0.5 s up, 1.5 s of its own, then 1 s of rclpy's


def test_every_node_the_launcher_starts_is_a_graph_node() -> None:
    """So that each one's rclpy clean-up has the watchdog (GraphNode)."""
    import importlib
    import inspect

    from rclpy.node import Node

    from avo_core.config import load_config
    from avo_rclpy import GraphNode

    modules = sorted(load_config()["ros"]["launcher"]["on_exit"])
    assert len(modules) >= 8, modules
    for name in modules:
        module = importlib.import_module(name)
        nodes = [
            c
            for _, c in inspect.getmembers(module, inspect.isclass)
            if c.__module__ == name and issubclass(c, Node)
        ]
        assert nodes, f"{name} defines no Node"
        for c in nodes:
            assert issubclass(c, GraphNode), f"{name}.{c.__name__} is a plain rclpy Node"
