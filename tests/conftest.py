"""Test-wide settings.

Every test process gets its own ROS domain and stays on localhost, so concurrent
runs (two developers, CI) never see each other's nodes. Subprocesses started by a
test (launched nodes) inherit these variables.

A shell starts a background job (`make test &`, `nohup .ci/run &`) with SIGINT ignored, and
processes inherit that; the tests that stop a child with Ctrl-C need it to be the default
again, which the Python handler installed here gives every child started after it.
"""

from __future__ import annotations

import hashlib
import os
import signal

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _test_domain() -> int:
    """1..200: from the process id, or under pytest-xdist from the run's id plus the worker's index,
    so the workers of one run never share a domain (two pids could)."""
    worker, run = os.environ.get("PYTEST_XDIST_WORKER", ""), os.environ.get("PYTEST_XDIST_TESTRUNUID", "")
    if worker.startswith("gw") and worker[2:].isdigit() and run:
        base = int(hashlib.sha256(run.encode()).hexdigest(), 16) % 100
        return 1 + (2 * base + int(worker[2:])) % 200
    return 1 + os.getpid() % 200


os.environ["ROS_DOMAIN_ID"] = os.environ.get("AVO_TEST_DOMAIN_ID", str(_test_domain()))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
# Under pytest-xdist (`make test` runs two worker processes on the two cores) each worker's torch
# gets one thread: OpenMP threads of several workers on two cores spin-wait on each other (with
# three workers of two threads each, a 29 s finite-difference test took 516 s).
os.environ.setdefault("OMP_NUM_THREADS", "1" if os.environ.get("PYTEST_XDIST_WORKER") else "2")


def pytest_collection_modifyitems(config, items):
    """Scheduling units for pytest-xdist's ``--dist loadgroup`` (what `make test` runs).

    The tests that launch nodes (tests/ros, tests/hardware) are one unit, so they run one after
    another on one worker, as they did before the suite ran in parallel: two graphs at once on two
    cores would starve each other's timers. Every other test module is a unit of its own, so a
    module's fixtures (a collected dataset, a trained checkpoint) are built once.
    """
    import pytest

    for item in items:
        module = item.nodeid.split("::")[0]
        graph = module.startswith(("tests/ros/", "tests/hardware/"))
        item.add_marker(pytest.mark.xdist_group("graph" if graph else module))
