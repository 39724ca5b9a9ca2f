"""A tool's ROS clean-up that hangs holding the GIL (Fast DDS spinning in a participant's
destruction: avo_rclpy/watchdog.py) cannot keep the process alive: the command exits with its own
status, its output complete, after ros.tools.teardown_timeout_s.

The hang is real here, not a Python wait: ``destroy_node`` is replaced by a C call that sleeps
holding the GIL (ctypes.PyDLL keeps the GIL across the call), as Fast DDS's spin does. The old
clean-up (a thread joined with a timeout) never returned from such a hang; in CI on 25 Dec 2026
``avo task start`` was still in destroy_node 30 s after its SIGTERM.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from avo_ros import tools

pytestmark = pytest.mark.ros

# `python -c _HANG ARGS...` runs the avo command line ARGS as the `avo` script does, with rclpy's
# destroy_node holding the GIL for 60 s.
_HANG = textwrap.dedent(
    """
    import ctypes, sys
    from rclpy.node import Node

    def stuck_in_destroy_node(self):
        ctypes.PyDLL(None).sleep(60)

    Node.destroy_node = stuck_in_destroy_node
    from avo_core.cli import run
    sys.argv = ["avo", *sys.argv[1:]]
    run()
    """
)


def _params(tmp_path: Path, timeout_s: float) -> Path:
    p = tmp_path / "teardown.yaml"
    p.write_text(f"ros:\n  tools: {{teardown_timeout_s: {timeout_s}}}\n", encoding="utf-8")
    return p


def _held_gil_child(body: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(body)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_python_timer_cannot_end_a_process_whose_gil_is_held() -> None:
    """Why the watchdog is a C-library timer: a threading.Timer set for 0.3 s fires only when the
    GIL comes back, after the 2 s C call."""
    t0 = time.monotonic()
    p = _held_gil_child(
        """
        import ctypes, os, threading
        threading.Timer(0.3, os._exit, (42,)).start()
        ctypes.PyDLL(None).sleep(2)
        os._exit(7)
        """
    )
    p.communicate(timeout=30)
    took = time.monotonic() - t0
    assert p.returncode in (7, 42) and took >= 2.0, (p.returncode, took)


def test_the_watchdog_ends_a_process_whose_gil_is_held_with_the_status_given() -> None:
    t0 = time.monotonic()
    p = _held_gil_child(
        """
        import ctypes
        from avo_rclpy.watchdog import ExitWatchdog
        print("before", flush=True)
        with ExitWatchdog(0.6, 42):
            ctypes.PyDLL(None).sleep(30)
        print("after")
        """
    )
    out, err = p.communicate(timeout=30)
    took = time.monotonic() - t0
    assert p.returncode == 42, (out, err)
    assert out == "before\n"
    assert took < 10.0, took
    assert "Timeout" in err and "<module>" in err, err  # where it was stuck, printed just before


def test_a_disarmed_watchdog_leaves_the_process_alone() -> None:
    p = _held_gil_child(
        """
        import sys, time
        from avo_rclpy.watchdog import ExitWatchdog
        with ExitWatchdog(0.5, 42):
            time.sleep(0.1)
        time.sleep(1.0)  # past its deadline
        print("still here")
        sys.exit(3)
        """
    )
    out, err = p.communicate(timeout=30)
    assert (p.returncode, out, err) == (3, "still here\n", "")


def test_the_watchdog_refuses_a_deadline_within_its_stack_dump() -> None:
    from avo_rclpy.watchdog import ExitWatchdog

    with pytest.raises(ValueError, match="seconds must be > 0.2"):
        ExitWatchdog(0.1, 0)


def test_a_stopped_tool_whose_clean_up_hangs_exits_130_after_its_timeout(graph, tmp_path: Path) -> None:
    """`avo task start` (no sequencer: it waits for the service) gets SIGINT once its node is on the
    graph; its clean-up then hangs holding the GIL. It exits 130 with its 'interrupted' line, about
    ros.tools.teardown_timeout_s (1 s here) later, and stderr shows where it was stuck."""
    observer = graph.node("teardown_observer")
    p = subprocess.Popen(
        [sys.executable, "-c", _HANG, "task", "start", "--timeout", "60"]
        + ["--params", str(_params(tmp_path, 1.0))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert graph.spin_until(lambda: "avo_task_start" in observer.get_node_names(), timeout=60.0), (
            p.poll(),
            observer.get_node_names(),
        )
        time.sleep(0.3)  # into its wait for the service
        p.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        out, err = p.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, (out, err)
    assert "avo task start: interrupted" in err
    assert "stuck_in_destroy_node" in err, err  # the stacks: the clean-up was where it hung
    assert "Traceback" not in err
    assert 0.8 <= took < 10.0, took


def test_a_command_whose_clean_up_hangs_keeps_its_exit_status_and_output(tmp_path: Path) -> None:
    """`avo topic echo` of a topic nobody publishes: exit 1 and its message, even though the
    clean-up hangs."""
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-c", _HANG, "topic", "echo", "/avo/nobody", "--timeout", "0.3"]
        + ["--params", str(_params(tmp_path, 1.0))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    took = time.monotonic() - t0
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert "avo topic echo: " in p.stderr and "/avo/nobody" in p.stderr, p.stderr
    assert "stuck_in_destroy_node" in p.stderr
    assert took < 30.0, took


def test_a_tool_in_process_cleans_up_when_its_block_ends() -> None:
    with tools.tool("avo_teardown_in_process") as t:
        context = t.node.context
        assert context.ok()
    assert not context.ok()


def test_a_tool_of_a_command_that_owns_its_process_cleans_up_after_the_command() -> None:
    """Inside owning_the_process the node lives until the command has its status, then goes."""
    seen: dict[str, bool] = {}

    def command() -> int:
        with tools.tool("avo_teardown_owned") as t:
            seen["context"] = t.node.context
        seen["ok after the block"] = seen["context"].ok()
        return 97  # never 0: were the watchdog to fire here, it would end pytest with this status

    assert tools.owning_the_process(command, timeout_s=30.0) == 97
    assert seen["ok after the block"]
    assert not seen["context"].ok()
    assert tools._deferred is None


def test_a_teardown_timeout_below_half_a_second_is_refused(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "avo_core.cli", "topic", "list", "--params", str(_params(tmp_path, 0.1))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "teardown_timeout_s" in p.stderr, p.stderr
