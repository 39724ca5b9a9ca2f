"""bench/dds_transport.py: round trips on the avo network (UDPv4 only) and on rmw's LOCALHOST mode,
each checked to have used the transport it names (its Fast DDS shared-memory mappings)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import dds_transport  # noqa: E402

pytestmark = [pytest.mark.ros]


def test_both_transports_answer_every_ping_and_use_the_transport_they_name(tmp_path: Path) -> None:
    out = tmp_path / "dds.json"
    args = ["--sizes", "100", "30000", "--pings", "5", "--warmup", "1", "--rounds", "1", "--json", str(out)]
    assert dds_transport.main(args) == 0
    res = json.loads(out.read_text())
    assert set(res["round_trip"]) == {"udp_only", "rmw_localhost_shared_memory"}
    for variant in res["round_trip"].values():
        assert set(variant) == {"100", "30000"}
        assert all(s["n"] == 5 and 0 < s["median_ms"] <= s["p90_ms"] <= s["p99_ms"] for s in variant.values())
    assert set(res["udp_over_shared_memory_median"]) == {"100", "30000"}
    assert {k: len(v) for k, v in res["echo_stop_s"].items()} == {
        "udp_only": 1,
        "rmw_localhost_shared_memory": 1,
    }


def test_an_echo_that_ignores_sigterm_is_killed_and_recorded_as_none() -> None:
    code = (
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "print(1, flush=True); time.sleep(60)"
    )
    stubborn = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert stubborn.stdout.readline().strip() == "1"  # its handler is in place
    assert dds_transport.stop_echo(stubborn, 0.5) is None
    assert stubborn.returncode == -signal.SIGKILL
    polite = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    stopped = dds_transport.stop_echo(polite, 5.0)
    assert stopped is not None and 0 <= stopped < 5.0 and polite.returncode == -signal.SIGTERM


def test_the_environment_resolved_as_avo_resolves_it_has_no_shared_memory() -> None:
    env = dds_transport.transport_env(shared_memory=False)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"].endswith("fastdds_localhost_udp.xml")
    env = dds_transport.transport_env(shared_memory=True)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and "FASTRTPS_DEFAULT_PROFILES_FILE" not in env
