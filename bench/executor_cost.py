"""What one rclpy subscriber process costs per message: CPU per second of a node that takes a
JointState stream (as the state estimator takes the hand's 333 Hz), by node options.

    ROS_DOMAIN_ID=165 .venv/bin/python bench/executor_cost.py --json bench/executor_cost_2cores.json

A publisher process sends ``--rate`` JointState messages (16 joints) per second, and /clock at
``--clock-rate``; for each variant a fresh subscriber process counts them for ``--seconds`` and
reports its CPU time (user + system) per wall second and per message. Variants: rclpy's Python
SingleThreadedExecutor (python_*) or its C++ EventsExecutor (events_*), the node as rclpy makes
it, without the parameter and type-description services (each a service the Python executor's
wait set holds), with use_sim_time (the /clock subscription of every sim-graph node).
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

PUBLISHER = """
import sys, time, rclpy
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
rate, clock_rate = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = Node("executor_cost_pub", start_parameter_services=False)
js = node.create_publisher(JointState, "/executor_cost/joint_states", qos_profile_sensor_data)
clock = node.create_publisher(Clock, "/clock", 10)
msg = JointState()
msg.name = [f"joint_{i}.0" for i in range(16)]
msg.position = [0.0] * 16
msg.velocity = [0.0] * 16
t0 = time.monotonic()
k = c = 0
while True:
    now = time.monotonic() - t0
    if now >= k / rate:
        js.publish(msg)
        k += 1
    if now >= c / clock_rate:
        m = Clock()
        m.clock.sec, m.clock.nanosec = int(now), int((now % 1) * 1e9)
        clock.publish(m)
        c += 1
    time.sleep(max(0.0, min(k / rate, c / clock_rate) - (time.monotonic() - t0)))
"""

SUBSCRIBER = """
import json, os, sys, time, rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rclpy.task import Future
from sensor_msgs.msg import JointState
seconds, variant = float(sys.argv[1]), sys.argv[2]
rclpy.init()
kw = {}
if "no_services" in variant:
    kw = {"start_parameter_services": False,
          "parameter_overrides": [Parameter("start_type_description_service", value=False)]}
if "sim_time" in variant:
    kw.setdefault("parameter_overrides", []).append(Parameter("use_sim_time", value=True))
node = Node("executor_cost_sub", **kw)
count = [0]


def on_message(msg):
    count[0] += 1


node.create_subscription(JointState, "/executor_cost/joint_states", on_message, qos_profile_sensor_data)
ex = EventsExecutor() if variant.startswith("events") else SingleThreadedExecutor()
ex.add_node(node)
never = Future()
ex.spin_until_future_complete(never, timeout_sec=2.0)  # discovery
n0, c0, w0 = count[0], time.process_time(), time.monotonic()
ex.spin_until_future_complete(never, timeout_sec=seconds)
n, cpu, wall = count[0] - n0, time.process_time() - c0, time.monotonic() - w0
out = {"messages_per_s": n / wall, "cores": cpu / wall, "cpu_us_per_message": 1e6 * cpu / max(n, 1)}
print(json.dumps(out), flush=True)
os._exit(0)
"""

VARIANTS = (
    "python_defaults",
    "python_no_services",
    "python_sim_time",
    "python_no_services_sim_time",
    "events_defaults",
    "events_sim_time",
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=333.0, help="JointState messages per second")
    parser.add_argument("--clock-rate", type=float, default=100.0, help="/clock messages per second")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured seconds per variant")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(args.rate), str(args.clock_rate)])
    try:
        time.sleep(1.0)
        result: dict = {}
        for variant in VARIANTS:
            out = subprocess.run(
                [sys.executable, "-c", SUBSCRIBER, str(args.seconds), variant],
                capture_output=True,
                text=True,
                timeout=args.seconds + 60,
            )
            if out.returncode != 0:
                print(out.stderr, file=sys.stderr)
                return 1
            result[variant] = json.loads(out.stdout.strip().splitlines()[-1])
            print(variant, result[variant], flush=True)
    finally:
        pub.kill()
        pub.wait(timeout=10)
    doc = {
        "what": "bench/executor_cost.py: one rclpy subscriber's CPU by node options",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "rate_hz": args.rate,
        "clock_rate_hz": args.clock_rate,
        "load_average_1min": os.getloadavg()[0],
        "variants": result,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
