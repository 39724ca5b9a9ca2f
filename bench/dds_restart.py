"""How long a restarted node's first message takes to reach a node that outlived it, on the avo
network (avo_core/config/fastdds_localhost_udp.xml) and on the same profile with Fast DDS's
default participant announcement period (3 s).

    ROS_DOMAIN_ID=174 .venv/bin/python bench/dds_restart.py --json bench/dds_restart_2cores.json

What the fault rows do to the state estimator, in miniature: a long-lived "source" publishes
``/dds_restart/in`` at 100 Hz (the sim bridge's joint states) and a long-lived "sink" listens on
``/dds_restart/out`` (the sequencer). A "relay" (the estimator) answers every input with its own
tag on the output; each trial SIGKILLs the previous relay, waits ``--gap`` s, starts a new one,
and times from the relay's "ready" line (its node built, as a node's own ready log) to the sink's
first message with the new tag. ``--trials`` per variant and round, ``--rounds`` rounds in
alternating order. Figures: median, p90 and max of ready-to-first (s), how many arrived later
than ``--timeout`` (counted, not waited for), and start-to-ready (the process's imports).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avo_core.network import LOCALHOST_UDP_PROFILE, PROFILE_VAR, RANGE_VAR  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from dds_transport import percentile, write_figures  # noqa: E402  (its sibling bench)

NS = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"

SOURCE = """
import rclpy
from rclpy.node import Node
from std_msgs.msg import String
rclpy.init()
node = Node("dds_restart_source", start_parameter_services=False)
pub = node.create_publisher(String, "/dds_restart/in", 10)
node.create_timer(0.01, lambda: pub.publish(String(data="in")))
rclpy.spin(node)
"""

SINK = """
import time
import rclpy
from rclpy.node import Node
from std_msgs.msg import String
rclpy.init()
node = Node("dds_restart_sink", start_parameter_services=False)
seen = set()
def first(m):
    if m.data not in seen:
        seen.add(m.data)
        print(m.data, time.time(), flush=True)
node.create_subscription(String, "/dds_restart/out", first, 10)
print("ready", flush=True)
rclpy.spin(node)
"""

RELAY = """
import sys, time
import rclpy
from rclpy.node import Node
from std_msgs.msg import String
tag = String(data=sys.argv[1])
rclpy.init()
node = Node("dds_restart_relay", start_parameter_services=False)
pub = node.create_publisher(String, "/dds_restart/out", 10)
node.create_subscription(String, "/dds_restart/in", lambda m: pub.publish(tag), 10)
print("ready", time.time(), flush=True)
rclpy.spin(node)
"""


def default_period_profile(out: Path) -> Path:
    """The shipped profile without its discovery_config: Fast DDS's 3 s announcement period."""
    ET.register_namespace("", NS)
    tree = ET.parse(LOCALHOST_UDP_PROFILE)
    for builtin in tree.getroot().iter(f"{{{NS}}}builtin"):
        for d in builtin.findall(f"{{{NS}}}discovery_config"):
            builtin.remove(d)
    tree.write(out, encoding="UTF-8", xml_declaration=True)
    return out


def measure(profile: Path, trials: int, gap: float, timeout: float) -> list[dict]:
    """One source, one sink, ``trials`` relays each SIGKILLed before the next starts."""
    env = {k: v for k, v in os.environ.items() if k not in ("FASTDDS_BUILTIN_TRANSPORTS",)}
    env[RANGE_VAR], env[PROFILE_VAR] = "SYSTEM_DEFAULT", str(profile)
    py = sys.executable
    procs = [subprocess.Popen([py, "-c", SOURCE], env=env)]
    sink = subprocess.Popen([py, "-c", SINK], env=env, stdout=subprocess.PIPE, text=True)
    procs.append(sink)
    arrived: dict[str, float] = {}

    def read() -> None:
        for line in sink.stdout:
            tag, t = line.split()
            arrived[tag] = float(t)

    rows: list[dict] = []
    try:
        if sink.stdout.readline().strip() != "ready":
            raise SystemExit(f"the sink did not start (exit {sink.poll()})")
        threading.Thread(target=read, daemon=True).start()
        time.sleep(2.0)  # source and sink matched, as the long-lived nodes of a running graph
        relay = None
        for k in range(trials):
            if relay is not None:
                relay.kill()
                relay.wait()
                time.sleep(gap)
            tag, t0 = f"relay{k}", time.time()
            relay = subprocess.Popen([py, "-c", RELAY, tag], env=env, stdout=subprocess.PIPE, text=True)
            procs.append(relay)
            line = relay.stdout.readline().split()
            if not line or line[0] != "ready":
                raise SystemExit(f"relay {k} did not start (exit {relay.poll()})")
            ready = float(line[1])
            end = time.time() + timeout
            while tag not in arrived and time.time() < end:
                time.sleep(0.005)
            first = arrived.get(tag)
            rows.append(
                {
                    "start_to_ready_s": round(ready - t0, 4),
                    "ready_to_first_s": None if first is None else round(first - ready, 4),
                }
            )
            time.sleep(1.0)  # the relay runs a while before it is killed, as a node mid-task
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
    return rows


def summary(rows: list[dict], timeout: float) -> dict:
    got = [r["ready_to_first_s"] for r in rows if r["ready_to_first_s"] is not None]
    ready = [r["start_to_ready_s"] for r in rows]
    return {
        "ready_to_first_median_s": round(percentile(got, 0.5), 4) if got else None,
        "ready_to_first_p90_s": round(percentile(got, 0.9), 4) if got else None,
        "ready_to_first_max_s": round(max(got), 4) if got else None,
        f"later_than_{timeout:g}s": len(rows) - len(got),
        "start_to_ready_median_s": round(percentile(ready, 0.5), 4),
        "n": len(rows),
        "ready_to_first_s": sorted(got),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="relay restarts per variant and round")
    ap.add_argument("--rounds", type=int, default=1, help="rounds of both variants, in alternating order")
    ap.add_argument("--gap", type=float, default=0.3, help="seconds between a kill and the restart")
    ap.add_argument("--timeout", type=float, default=10.0, help="longest wait for a first message (s)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.rounds < 1 or args.gap < 0 or args.timeout <= 0:
        ap.error("--trials and --rounds must be >= 1, --gap >= 0 and --timeout > 0")
    os.environ.setdefault("ROS_DOMAIN_ID", "174")  # not the shipped 42, where a graph may run
    with tempfile.TemporaryDirectory() as tmp:
        variants = [
            ("avo_profile", LOCALHOST_UDP_PROFILE),
            ("fast_dds_default_period", default_period_profile(Path(tmp) / "default_period.xml")),
        ]
        raw: dict[str, list[dict]] = {name: [] for name, _ in variants}
        for k in range(args.rounds):  # alternate which goes first: the machine's state drifts
            for name, profile in variants if k % 2 == 0 else variants[::-1]:
                print(f"round {k + 1}/{args.rounds}, {name}: {args.trials} restarts ...", flush=True)
                raw[name].extend(measure(profile, args.trials, args.gap, args.timeout))
    results = {name: summary(rows, args.timeout) for name, rows in raw.items()}
    out = {
        "command": "bench/dds_restart.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "ros_domain_id": os.environ["ROS_DOMAIN_ID"],
        "load_average_1min": round(os.getloadavg()[0], 2),
        "ready_to_first": results,
    }
    print(f"{'variant':>24} {'median':>8} {'p90':>8} {'max':>8} {'late':>5} {'n':>4}")
    for name, r in results.items():
        late = r[f"later_than_{args.timeout:g}s"]
        print(
            f"{name:>24} {r['ready_to_first_median_s']!s:>8} {r['ready_to_first_p90_s']!s:>8} "
            f"{r['ready_to_first_max_s']!s:>8} {late:>5} {r['n']:>4}"
        )
    return write_figures(args.json, out)


if __name__ == "__main__":
    raise SystemExit(main())
