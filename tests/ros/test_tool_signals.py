"""Every command-line tool stops cleanly on Ctrl-C (SIGINT) and SIGTERM: exit 0 or 130, no traceback.

Each tool runs as its own process (``python -m avo_core.cli ...``) against the ``publisher``
fixture's topics. The signal is sent once the tool's node is on the graph (seen from the
publisher's node), so it lands while the tool waits, spins or records, not while Python is
still importing. Before the fix, ``topic echo`` and ``topic hz`` ended with rclpy's
ExternalShutdownException traceback and exit 1 (issue #25).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

# (tool name on the graph, arguments, the exit code a stop by signal gives). Waits are long, so
# that only the signal can end them within the test.
TOOLS = {
    "topic echo": ("avo_topic_echo", ["topic", "echo", "/avo/state"], 0),
    "topic echo -n": ("avo_topic_echo", ["topic", "echo", "/avo/state", "-n", "1000000"], 130),
    "topic hz": ("avo_topic_hz", ["topic", "hz", "/avo/state", "--window", "0.5"], 0),
    "topic list": ("avo_topic_list", ["topic", "list", "--timeout", "60", "--params", "{slow_list}"], 130),
    "bag record": ("avo_bag_record", ["bag", "record", "-o", "{bag}", "/avo/state", "/avo/events"], 0),
    "task start": ("avo_task_start", ["task", "start", "--timeout", "60"], 130),
    "task start --follow": ("avo_task_start", ["task", "start", "--follow", "--timeout", "60"], 130),
    "task status": ("avo_task_status", ["task", "status", "--timeout", "60"], 130),
    "task abort": ("avo_task_abort", ["task", "abort", "--timeout", "60"], 130),
}


def _start(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # PYTHONFAULTHANDLER: a tool that hangs after its signal is sent SIGABRT, and prints where
        # each of its threads was. The hang seen so (CI, 25 Dec 2026: destroy_node) was Fast DDS
        # spinning in the participant's destruction while the other tools' participants left;
        # 1 run in 43 here. The tools now end at ros.tools.teardown_timeout_s with their status
        # (avo_rclpy/watchdog.py, tests/ros/test_tool_teardown.py).
        env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"},
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_every_tool_stops_cleanly_on_a_signal(sig: int, publisher, tmp_path: Path) -> None:
    """All tools at once (one process each, to keep the suite fast), each signalled once its
    node is on the graph; every failure is reported with the tool's name."""
    slow_list = tmp_path / "slow_list.yaml"
    slow_list.write_text("ros:\n  tools: {list_settle_s: 60.0}\n", encoding="utf-8")
    procs: dict[str, subprocess.Popen] = {}
    results: dict[str, tuple[int, str, str]] = {}
    try:
        for i, (tool, (_, argv, _)) in enumerate(TOOLS.items()):
            argv = [a.format(bag=tmp_path / f"bag{i}", slow_list=slow_list) for a in argv]
            procs[tool] = _start(argv)
        # one node name per tool process: the names repeat (task start twice, echo twice), so
        # count them
        deadline = time.monotonic() + 90
        wanted = [TOOLS[t][0] for t in TOOLS]
        # and subscribed (a recorder stopped before it subscribed has no events to show)
        subscribed = {
            "/avo/state": ["avo_topic_echo", "avo_topic_echo", "avo_topic_hz", "avo_bag_record"],
            "/avo/events": ["avo_bag_record"],
        }

        def readers(topic: str) -> list[str]:
            return [i.node_name for i in publisher.node.get_subscriptions_info_by_topic(topic)]

        while True:
            names = publisher.node.get_node_names()
            if all(names.count(n) >= wanted.count(n) for n in set(wanted)) and all(
                readers(topic).count(n) >= nodes.count(n)
                for topic, nodes in subscribed.items()
                for n in nodes
            ):
                break
            died = [t for t, p in procs.items() if p.poll() is not None]
            assert not died, {t: procs[t].communicate() for t in died}
            assert time.monotonic() < deadline, f"not all tools on the graph: {sorted(names)}"
            time.sleep(0.1)
        time.sleep(1.0)  # into their wait / spin loops
        for tool, p in procs.items():
            assert p.poll() is None, (tool, p.communicate())
            p.send_signal(sig)
        for tool, p in procs.items():
            try:
                out, err = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGABRT)
                out, err = p.communicate(timeout=10)
                err = "still running 30 s after the signal; where its threads were:\n" + err
            results[tool] = (p.returncode, out, err)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    failures = []
    for i, (tool, (code, out, err)) in enumerate(results.items()):
        expected = TOOLS[tool][2]
        problems = []
        if "Traceback" in err or "ExternalShutdownException" in err:
            problems.append("a traceback")
        if code != expected:
            problems.append(f"exit {code}, not {expected}")
        if expected == 130 and "interrupted" not in err:
            problems.append("no 'interrupted' line")
        if tool == "bag record":  # closed, readable, its counts printed
            from avo_ros.bag import bag_summary

            if "stopped by a signal" not in out:
                problems.append("no summary")
            else:
                topics = bag_summary(tmp_path / f"bag{i}")["topics"]  # closed: its metadata is written
                if set(topics) != {"/avo/state", "/avo/events"} or topics["/avo/state"]["count"] < 1:
                    problems.append(f"the bag holds {topics}")
        if tool == "topic echo" and "---" not in out:
            problems.append("printed no message before the signal")
        if tool == "topic list" and "/avo/state" not in out:
            problems.append("did not print the topics seen so far")
        if problems:
            failures.append(f"{tool}: {', '.join(problems)}\nstdout: {out[-800:]}\nstderr: {err[-4000:]}")
    assert not failures, "\n\n".join(failures)
