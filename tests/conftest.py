"""Test-wide settings.

Every test process gets its own ROS domain and stays on localhost, so concurrent
runs (two developers, CI) never see each other's nodes. Subprocesses started by a
test (launched nodes) inherit these variables.
"""

from __future__ import annotations

import os

os.environ["ROS_DOMAIN_ID"] = os.environ.get("AVO_TEST_DOMAIN_ID", str(1 + os.getpid() % 200))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("OMP_NUM_THREADS", "2")
