"""What ``ros.network.shared_memory: false`` costs: round trips between two rclpy processes on
the avo network (UDPv4 only, avo_core/config/fastdds_localhost_udp.xml) and on rmw's own
LOCALHOST mode (Fast DDS's shared memory + UDPv4), for payloads of the graph's sizes.

    ROS_DOMAIN_ID=171 .venv/bin/python bench/dds_transport.py --json bench/dds_transport_2cores.json

For each transport an echo process answers every ``/dds_transport/ping`` (std_msgs/UInt8MultiArray,
reliable, depth 1) on ``/dds_transport/pong``; the measuring process sends one ping at a time and
waits for its answer, ``--pings`` times per payload after ``--warmup`` unrecorded ones, in
``--rounds`` rounds of both transports whose order alternates. Payloads
(bytes): a TaskState serializes to 628 B, a Plan with every particle (8 x 12 knots) to 16.1 kB.
Figures: median, p90 and p99 round trip (ms) per payload and transport, and the ratio of the UDP
median to the shared-memory one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ECHO = """
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import UInt8MultiArray
rclpy.init()
node = Node("dds_transport_echo", start_parameter_services=False)
qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
pong = node.create_publisher(UInt8MultiArray, "/dds_transport/pong", qos)
node.create_subscription(UInt8MultiArray, "/dds_transport/ping", pong.publish, qos)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""

PINGER = """
import json, sys, time
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import UInt8MultiArray
sizes, pings, warmup = json.loads(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
timeout = float(sys.argv[4])
rclpy.init()
node = Node("dds_transport_ping", start_parameter_services=False)
qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
ping = node.create_publisher(UInt8MultiArray, "/dds_transport/ping", qos)
got = []
on_pong = lambda m: got.append(m.layout.data_offset)
node.create_subscription(UInt8MultiArray, "/dds_transport/pong", on_pong, qos)
end = time.monotonic() + timeout
while (ping.get_subscription_count() == 0 or node.count_publishers("/dds_transport/pong") == 0):
    if time.monotonic() > end:
        raise SystemExit("no echo process on /dds_transport/ping within %g s" % timeout)
    rclpy.spin_once(node, timeout_sec=0.05)
out = {}
seq = 0
for size in sizes:
    msg = UInt8MultiArray()
    msg.data = bytes(size)
    rtt = []
    for i in range(warmup + pings):
        seq += 1
        msg.layout.data_offset = seq
        t0 = time.perf_counter()
        ping.publish(msg)
        while seq not in got:
            rclpy.spin_once(node, timeout_sec=timeout)
            if time.perf_counter() - t0 > timeout:
                raise SystemExit("ping %d (%d B) unanswered for %g s" % (seq, size, timeout))
        if i >= warmup:
            rtt.append(time.perf_counter() - t0)
        got.clear()
    out[str(size)] = rtt
with open("/proc/self/maps", encoding="utf-8") as f:  # the transport this process really used
    shm = sorted({ln.split()[-1] for ln in f if "/dev/shm/fastrtps_" in ln})
print(json.dumps({"rtt": out, "shared_memory": shm}))
"""


def transport_env(shared_memory: bool) -> dict[str, str]:
    """This process's environment resolved as avo resolves it, with shared memory on or off."""
    from avo_core.config import load_config
    from avo_core.network import PROFILE_VAR, RANGE_VAR, TRANSPORTS_VAR, apply_network_defaults

    env = {k: v for k, v in os.environ.items() if k not in (PROFILE_VAR, TRANSPORTS_VAR, RANGE_VAR)}
    cfg = load_config(overrides={"ros": {"network": {"shared_memory": shared_memory}}})
    apply_network_defaults(cfg, env)
    return env


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def write_figures(path: Path | None, figures: dict) -> int:
    """Write the bench's figures to ``path`` (when given) and say so; the bench's exit code."""
    if path is not None:
        path.write_text(json.dumps(figures, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {path}")
    return 0


def stop_echo(echo: subprocess.Popen, grace: float) -> float | None:
    """SIGTERM, then SIGKILL after ``grace`` s: the seconds it took to exit, or None if killed.

    Once in CI (stop 32) the shared-memory echo outlived its SIGTERM by more than 10 s, after every
    ping had been answered; not seen in 33 shared-memory runs here (25 of them beside two busy
    loops). A stop that hangs is recorded, not
    fatal: the round trips are already measured, and the figure says which transport hung."""
    t0 = time.monotonic()
    echo.terminate()
    try:
        echo.wait(grace)
        return round(time.monotonic() - t0, 3)
    except subprocess.TimeoutExpired:
        echo.kill()
        echo.wait()
        print(f"the echo process did not stop within {grace:g} s of SIGTERM: killed it", flush=True)
        return None


def measure(
    shared_memory: bool, sizes: list[int], pings: int, warmup: int, timeout: float
) -> tuple[dict[str, list], float | None]:
    """Round trips (s) per payload, and the echo's stop time (s; None: it needed SIGKILL)."""
    env = transport_env(shared_memory)
    echo = subprocess.Popen([sys.executable, "-c", ECHO], env=env)
    try:
        res = subprocess.run(
            [sys.executable, "-c", PINGER, json.dumps(sizes), str(pings), str(warmup), str(timeout)],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout + len(sizes) * (pings + warmup) * timeout,
        )
    finally:
        stopped = stop_echo(echo, timeout)
    if res.returncode != 0:
        raise SystemExit(f"the pinger failed ({res.returncode}): {res.stderr.strip()[-400:]}")
    reply = json.loads(res.stdout.strip().splitlines()[-1])
    if bool(reply["shared_memory"]) != shared_memory:
        raise SystemExit(
            f"asked for shared memory {'on' if shared_memory else 'off'}, but the pinger mapped "
            f"{reply['shared_memory'] or 'no Fast DDS segment'}: the environment's Fast DDS settings win"
        )
    return reply["rtt"], stopped


def summary(rtts: dict[str, list]) -> dict[str, dict]:
    return {
        size: {
            "median_ms": round(1e3 * percentile(r, 0.5), 4),
            "p90_ms": round(1e3 * percentile(r, 0.9), 4),
            "p99_ms": round(1e3 * percentile(r, 0.99), 4),
            "n": len(r),
        }
        for size, r in rtts.items()
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[600, 4_000, 25_000, 250_000], help="payload bytes"
    )
    ap.add_argument("--pings", type=int, default=500, help="recorded round trips per payload and transport")
    ap.add_argument("--warmup", type=int, default=50, help="unrecorded round trips before them")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of both transports, in alternating order")
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for discovery or one answer")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)
    if min(args.sizes) < 1 or args.pings < 1 or args.warmup < 0 or args.rounds < 1:
        ap.error("--sizes must be >= 1 byte, --pings and --rounds >= 1, --warmup >= 0")
    os.environ.setdefault("ROS_DOMAIN_ID", "171")  # not the shipped 42, where a graph may run
    variants = [("udp_only", False), ("rmw_localhost_shared_memory", True)]
    raw: dict[str, dict[str, list]] = {name: {} for name, _ in variants}
    echo_stop_s: dict[str, list[float | None]] = {name: [] for name, _ in variants}
    for k in range(args.rounds):  # alternate which goes first: the machine's state drifts
        for name, shm in variants if k % 2 == 0 else variants[::-1]:
            print(
                f"round {k + 1}/{args.rounds}, {name}: {len(args.sizes)} payloads x {args.pings} ...",
                flush=True,
            )
            rtts, stopped = measure(shm, args.sizes, args.pings, args.warmup, args.timeout)
            for size, r in rtts.items():
                raw[name].setdefault(size, []).extend(r)
            echo_stop_s[name].append(stopped)
    results = {name: summary(r) for name, r in raw.items()}
    ratios = {
        size: round(
            results["udp_only"][size]["median_ms"]
            / results["rmw_localhost_shared_memory"][size]["median_ms"],
            3,
        )
        for size in results["udp_only"]
    }
    out = {
        "command": "bench/dds_transport.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "ros_domain_id": os.environ["ROS_DOMAIN_ID"],
        "pings_per_round": args.pings,
        "rounds": args.rounds,
        "round_trip": results,
        "udp_over_shared_memory_median": ratios,
        "echo_stop_s": echo_stop_s,  # SIGTERM to exit, per round; null: killed after --timeout
    }
    print(f"{'payload (B)':>12} {'UDP median':>11} {'p99':>8} {'SHM median':>11} {'p99':>8} {'UDP/SHM':>8}")
    for size, ratio in ratios.items():
        u, s = results["udp_only"][size], results["rmw_localhost_shared_memory"][size]
        print(
            f"{size:>12} {u['median_ms']:>9.3f}ms {u['p99_ms']:>6.3f}ms "
            f"{s['median_ms']:>9.3f}ms {s['p99_ms']:>6.3f}ms {ratio:>8.2f}"
        )
    return write_figures(args.json, out)


if __name__ == "__main__":
    raise SystemExit(main())
