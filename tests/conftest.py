"""Test-wide settings.

Every test process gets its own ROS domain and stays on localhost, so concurrent
runs (two developers, CI) never see each other's nodes. Subprocesses started by a
test (launched nodes) inherit these variables.

A shell starts a background job (`make test &`, `nohup .ci/run &`) with SIGINT ignored, and
processes inherit that; the tests that stop a child with Ctrl-C need it to be the default
again, which the Python handler installed here gives every child started after it.
"""

from __future__ import annotations

import os
import signal

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

os.environ["ROS_DOMAIN_ID"] = os.environ.get("AVO_TEST_DOMAIN_ID", str(1 + os.getpid() % 200))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("OMP_NUM_THREADS", "2")
