"""`avo launch hardware --emulate`, started as a new user starts it, N times in a row.

    OMP_NUM_THREADS=1 .venv/bin/python bench/launch_emulate_repeat.py --runs 10 \
        --json bench/launch_emulate_2cores.json

Each run: the shipped configuration (no parameter file unless ``--params``), the whole hardware
graph against the emulators; the run passes when every node of the graph is up (its first INFO
line), the fused state is valid, the driver's loop runs at 333 Hz +- 5 % (from the cycle count in
its diagnostics over ``--measure`` seconds), the driver logged no fault and its servos are on,
and Ctrl-C (SIGINT to the launcher) brings every node down within 5 s, each with exit code 0 (a
node the launcher had to kill fails the run). Prints a line per run and a JSON summary. The
launches run in a ROS domain of their own (``ROS_DOMAIN_ID``, unless set) with localhost discovery.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


def _values(msg) -> dict[str, str] | None:
    for st in msg.status:
        if st.name == "allegro_can":
            return {kv.key: kv.value for kv in st.values}
    return None


def one_run(params: str | None, measure: float, up_timeout: float) -> dict:
    import rclpy
    from avo_msgs.msg import TaskState
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from avo_core.config import load_config
    from avo_rclpy import latched_qos, qos

    cfg = load_config(params)
    cmd = [sys.executable, "-m", "avo_core.cli", "launch", "hardware", "--emulate"]
    cmd += ["--params", params] if params else []
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(ln.rstrip() for ln in proc.stdout), daemon=True)
    reader.start()
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("launch_probe", context=ctx)
    states: list = []
    diags: list[tuple[float, dict[str, str]]] = []
    node.create_subscription(TaskState, cfg["ros"]["topics"]["state"], states.append, qos(1, True))

    def on_diag(msg: DiagnosticArray) -> None:
        v = _values(msg)
        if v is not None:
            diags.append((msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, v))

    node.create_subscription(
        DiagnosticArray, cfg["hardware"]["driver"]["diagnostics_topic"], on_diag, latched_qos(1)
    )
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    run: dict = {"valid_after_s": None, "rate_hz": None, "faults": [], "ok": False}
    try:
        end = t0 + up_timeout
        nodes = ["hardware_bridge.allegro_can", "hardware_bridge.vicon_adapter"]
        nodes += list(cfg["ros"]["launcher"]["targets"]["hardware"]["nodes"])

        def up() -> bool:
            have = list(lines)
            return all(any(ln.startswith(f"[{m}] [INFO]") for ln in have) for m in nodes)

        while time.monotonic() < end and not (up() and states and states[-1].valid) and proc.poll() is None:
            ex.spin_once(timeout_sec=0.1)
        if up() and states and states[-1].valid:
            run["valid_after_s"] = time.monotonic() - t0
            n = len(diags)
            while len(diags) == n and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.1)
            first = diags[-1]
            t_end = time.monotonic() + measure
            while time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.1)
            last = diags[-1]
            run["window"] = [[first[0], first[1]["cycles"]], [last[0], last[1]["cycles"]]]
            if last[0] > first[0]:
                run["rate_hz"] = (int(last[1]["cycles"]) - int(first[1]["cycles"])) / (last[0] - first[0])
            run["servos"] = last[1]["servos"]
            run["late_cycles"] = int(last[1]["late_cycles"])
            run["cycle_gap_max_ms"] = float(last[1]["cycle_gap.max_ms"])
            run["emulator_stalls_in_window"] = int(last[1]["emulator.position_stalls"]) - int(
                first[1]["emulator.position_stalls"]
            )
            run["state_valid_at_end"] = bool(states[-1].valid)
        else:
            run["invalid_reason"] = states[-1].invalid_reason if states else "no /avo/state"
        t_stop = time.monotonic()
        proc.send_signal(signal.SIGINT)
        try:
            run["rc"] = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            run["rc"] = proc.wait()
        run["stop_s"] = time.monotonic() - t_stop
        reader.join(2)
        drv = [ln for ln in lines if ln.startswith("[hardware_bridge.allegro_can]")]
        run["faults"] = [
            ln for ln in drv if "[fault]" in ln or "servos off:" in ln and "driver stopped" not in ln
        ]
        stopped = [ln for ln in lines if ln.startswith("[launcher] stopped: ")]
        run["stopped_line"] = stopped[0] if stopped else ""
        # every node's own exit code (a node killed after ignoring SIGINT and SIGTERM shows -9)
        run["node_codes"] = {m: int(c) for m, c in re.findall(r"([\w.]+) \((-?\d+)\)", run["stopped_line"])}
        rate = run["rate_hz"]
        run["ok"] = bool(
            run["valid_after_s"] is not None
            and rate is not None
            and abs(rate - 333.3) <= 0.05 * 333.3
            and run.get("servos") == "on"
            and not run["faults"]
            and run["rc"] == 0
            and run["stop_s"] < 5.0
            and len(run["node_codes"]) == len(nodes)
            and not any(run["node_codes"].values())
        )
        if not run["ok"]:
            run["tail"] = lines[-30:]
            run["stacks"] = [
                ln for ln in lines if "File " in ln or "Thread 0x" in ln or "Current thread" in ln
            ]
    finally:
        if proc.poll() is None:
            proc.kill()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--measure", type=float, default=5.0, help="seconds the loop rate is measured over")
    ap.add_argument("--up-timeout", type=float, default=120.0, help="seconds to wait for a valid state")
    ap.add_argument("--params", default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    # A ROS domain of its own, discovery on this host only: another graph on the machine (a test, a
    # colleague's launch) must not feed this one or be measured instead of it.
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 200))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    try:
        git = ["git", "rev-parse", "HEAD"]
        commit = subprocess.run(git, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        )
        commit += "+dirty" if dirty.stdout.strip() else ""
    except OSError:
        commit = "unknown"
    runs = []
    for k in range(args.runs):
        load = os.getloadavg()[0]
        r = one_run(args.params, args.measure, args.up_timeout)
        r["load_average_1min_at_start"] = load
        runs.append(r)
        print(
            f"run {k + 1}: {'ok' if r['ok'] else 'FAILED'} valid after {r['valid_after_s']} s, "
            f"rate {r['rate_hz']} Hz, servos {r.get('servos')}, faults {len(r['faults'])}, "
            f"rc {r['rc']}, stop {r['stop_s']:.2f} s, load {load:.2f}"
            + "".join(f", {m} exit {c}" for m, c in r.get("node_codes", {}).items() if c),
            flush=True,
        )
    out = {
        "what": "bench/launch_emulate_repeat.py: avo launch hardware --emulate, shipped config",
        "commit": commit,
        "cpus": os.cpu_count(),
        "runs": len(runs),
        "ok": sum(r["ok"] for r in runs),
        "results": runs,
    }
    text = _without_local_paths(json.dumps(out, indent=1))
    print(f"{out['ok']} of {out['runs']} runs ok")
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0 if out["ok"] == out["runs"] else 1


def _without_local_paths(text: str) -> str:
    """The report with this checkout's and this Python's paths (in stack lines) made relative."""
    repo = str(Path(__file__).resolve().parent.parent) + "/"
    prefix = str(Path(json.__file__).resolve().parent.parent) + "/"
    return text.replace(repo, "").replace(prefix, "<python-lib>/")


if __name__ == "__main__":
    sys.exit(main())
