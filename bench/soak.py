"""Soak: N consecutive tasks through one launched sim graph; memory, descriptors, threads per node.

    OMP_NUM_THREADS=1 .venv/bin/python bench/soak.py --tasks 100 --params bench/soak_params.yaml \
        --json bench/soak_2cores.json

Each task: /sim/reset (the same seed), /avo/task/start, wait for FINISHED or ABORTED. After each
task every node process of the graph is sampled from /proc: resident memory (VmRSS), open file
descriptors and threads. The summary per node: first, last and max of each, the growth
last - first, and whether a node was restarted (its pid changed). At the end the graph is stopped
with SIGINT and every pid the launcher ever started is checked: none may be left running.
The sim runs at real time (sim.node.real_time_factor 1, the nodes on /clock).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import time
from pathlib import Path
from typing import Any

from avo_core.config import load_config
from avo_core.network import apply_network_defaults
from avo_ros.faults import FaultRig, _alive


def sample(pid: int) -> dict[str, int] | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {
        "rss_kb": int(fields["VmRSS"].split()[0]),
        "fds": fds,
        "threads": int(fields["Threads"].strip()),
    }


def node_pids(rig: FaultRig) -> dict[str, int]:
    out = {}
    for _, line in list(rig.lines.items):
        if line.startswith("[launcher] started ") and "(pid " in line:
            module = line.split()[2]
            out[module] = int(line.rsplit("pid ", 1)[1].rstrip(")"))
    return out


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def report(
    args: Any,
    samples: list[dict[str, Any]],
    outcomes: list[str],
    ever: set[int],
    t0: float,
    code: int | None,
    left: list[int],
) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for module in samples[0]["nodes"] if samples else []:
        series = [s["nodes"][module] for s in samples if module in s["nodes"]]
        summary[module] = {
            key: {
                "first": series[0][key],
                "last": series[-1][key],
                "max": max(v[key] for v in series),
                "growth": series[-1][key] - series[0][key],
            }
            for key in ("rss_kb", "fds", "threads")
        } | {"restarted": len({v["pid"] for v in series}) > 1}
    return {
        "tasks": args.tasks,
        "tasks_done": len(outcomes),
        "finished": sum(o == "finished" for o in outcomes),
        "aborted": [o for o in outcomes if o != "finished"],
        "wall_s": time.monotonic() - t0,
        "launcher_exit": code,
        "leftover_pids": left,
        "load_average_end": os.getloadavg()[0],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "params": str(args.params),
        "per_node": summary,
        "samples": samples,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", type=int, default=100)
    parser.add_argument("--params", default=None, help="parameter file of the graph")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)  # a stop asked for: the summary, then the graph down
    cfg = load_config(args.params)
    # A ROS domain of its own unless ROS_DOMAIN_ID is set (another graph on the shipped domain, such
    # as a second sim whose /clock is behind, breaks the soak's graph); this process's observer and
    # the launched graph share it.
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 200))
    print(apply_network_defaults(cfg, os.environ), flush=True)
    params = Path(args.params) if args.params else None
    if params is None:
        import tempfile

        params = Path(tempfile.mkdtemp(prefix="avo_soak_")) / "none.yaml"
        params.write_text("{}\n")
    t0 = time.monotonic()
    rig = FaultRig(cfg, params)
    samples: list[dict[str, Any]] = []
    outcomes: list[str] = []
    ever: set[int] = set()
    try:
        try:
            for k in range(args.tasks):
                rig.ready()
                start = rig.start_task(float(cfg["ros"]["faults"]["row_timeout_s"]))
                _, end = rig.spin_until(
                    lambda s=start: rig.end_of_task(s),
                    float(cfg["ros"]["faults"]["row_timeout_s"]),
                    "task end",
                )
                outcomes.append(
                    "finished" if end.event == rig.TaskEvent.FINISHED else f"aborted: {end.detail}"
                )
                pids = node_pids(rig)
                ever.update(pids.values())
                row = {"task": k, "t_s": time.monotonic() - t0, "nodes": {}}
                for module, pid in pids.items():
                    s = sample(pid)
                    if s is not None:
                        row["nodes"][module] = {"pid": pid, **s}
                samples.append(row)
                print(
                    f"task {k + 1}/{args.tasks}: {outcomes[-1]}; "
                    + ", ".join(
                        f"{m.split('.')[-1]} {v['rss_kb'] / 1024:.0f} MB" for m, v in row["nodes"].items()
                    ),
                    flush=True,
                )
        except KeyboardInterrupt:
            print(f"interrupted after {len(outcomes)} tasks", flush=True)
    finally:
        code = rig.close()
    time.sleep(1.0)
    left = sorted(p for p in ever if _alive(p))
    result = report(args, samples, outcomes, ever, t0, code, left)
    text = json.dumps(result, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=1))
    return 0 if not left and code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
