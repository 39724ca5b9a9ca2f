"""Pipelined planning in the launched sim graph: the same tasks with ``runner.planner.pipeline`` on and off.

    ROS_DOMAIN_ID=163 OMP_NUM_THREADS=1 .venv/bin/python bench/pipeline.py \
        --params bench/pipeline_params.yaml --json bench/pipeline_2cores.json

(a domain of its own: a graph on the same domain, another bench or test, would answer its calls)

Trials: world seeds 2000-2019 (``--first``, ``--trials``), method AVO (the value server in the
loop), the high budget, the shipped task (1 + 12 + 12 actions of sim.action_duration, 1 s) at real
time. The trials run in groups of ``--per-graph`` on one launched graph per group and setting
(``/sim/reset`` with the trial's seed before each task; the planner's seed is the group's first
seed), the two settings alternating which goes first from group to group, so that a change of
the machine's load falls on both. Per trial, from what the graph publishes: the wall-clock time
between consecutive joint commands (the planner's diagnostics, published right after each send)
against the action duration, the same in ROS time, the drop (a DROPPED event or a tilt above
sim.drop.max_tilt), the angle to the goal at the end (as ``avo demo``), the actions sent prepared,
corrected and solved, and the deadline misses. Summary per setting: medians and means with 95 %
bootstrap intervals (avo_core.eval.report.bootstrap_interval), side by side.

The JSON is rewritten after every trial (``partial: true`` until the end); ``--resume`` skips
the trials already in it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from avo_core.config import load_config

SETTINGS = {"on": True, "off": False}


def _params(base: dict[str, Any], pipeline: bool, seed: int, out: Path) -> Path:
    doc = json.loads(json.dumps(base))
    doc.setdefault("runner", {}).setdefault("planner", {})["pipeline"] = pipeline
    planner = doc.setdefault("ros", {}).setdefault("planner", {})
    planner.update({"method": "avo", "budget": "high", "seed": int(seed)})
    doc.setdefault("sim", {}).setdefault("node", {})["seed"] = int(seed)
    path = out / f"pipeline_{'on' if pipeline else 'off'}_{seed}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


def _stamp(header: Any) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _trial(
    cfg: dict[str, Any], rig: Any, tilt: dict[str, float], seed: int, timeout: float
) -> dict[str, Any]:
    import torch

    from avo_core.eval.metrics import angle_difference
    from avo_core.task import task_from_config

    rig.fcfg["seed"] = int(seed)  # the world's /sim/reset seed
    tilt["max"] = 0.0
    tilt.pop("first_yaw", None)
    diag_from = len(rig.diags)
    t0 = time.monotonic()
    start = rig.start_task(timeout)
    tilt["since"] = _stamp(rig.events[start][1].header)
    t_end, end = rig.spin_until(lambda: rig.end_of_task(start), timeout, "task end")
    rig._spin_for(0.3)  # the last diagnostics in flight
    events = [e for _, e in rig.events[start:]]
    diags = []
    for t, d in rig.diags[diag_from:]:
        values = {kv.key: kv.value for kv in d.status[0].values}
        if _stamp(d.header) >= tilt["since"]:
            diags.append((t, _stamp(d.header), values))
    task = task_from_config(cfg)
    last = task.sequence[-1]
    zeta = next(
        (
            float(v["subtask_start_yaw"])
            for _, _, v in diags
            if v.get("subtask") == last.name and "subtask_start_yaw" in v
        ),
        None,
    )
    final = np.asarray(rig.last_state.object_euler, dtype=float)
    if zeta is None:  # the turn never began (dropped earlier): measured against the start yaw (avo demo)
        zeta = tilt.get("first_yaw", math.nan)
    goal = np.array([last.goal.roll, last.goal.pitch, zeta + last.goal.yaw_offset])
    angle = float(angle_difference(torch.as_tensor(final), torch.as_tensor(goal)))
    wall = np.diff([t for t, _, _ in diags])
    ros = np.diff([s for _, s, _ in diags])
    counts = {
        k: int(diags[-1][2].get(k, 0)) if diags else 0
        for k in ("actions_prepared", "actions_corrected", "actions_solved", "deadline_misses")
    }
    dropped = any(e.event == rig.TaskEvent.DROPPED for e in events) or tilt["max"] > float(
        cfg["sim"]["drop"]["max_tilt"]
    )
    return {
        "seed": int(seed),
        "finished": end.event == rig.TaskEvent.FINISHED,
        "detail": str(end.detail),
        "actions": len(diags),
        "task_wall_s": float(t_end - rig.events[start][0]),
        "trial_wall_s": time.monotonic() - t0,
        "action_wall_s": [float(v) for v in wall],
        "action_ros_s": [float(v) for v in ros],
        "solve_time_s": [float(v.get("solve_time_s", "nan")) for _, _, v in diags],
        "prepare_time_s": [float(v.get("prepare_time_s", "nan")) for _, _, v in diags],
        "sources": [v.get("action_source", "?") for _, _, v in diags],
        "prediction_error_joint_rad": [
            float(v.get("prediction_error_joint_rad", "nan")) for _, _, v in diags
        ],
        "prediction_error_object_rad": [
            float(v.get("prediction_error_object_rad", "nan")) for _, _, v in diags
        ],
        **counts,
        "dropped": bool(dropped),
        "max_tilt_rad": float(tilt["max"]),
        "angle_deg": math.degrees(angle),
        "final_euler": [float(v) for v in final],
        "load_average_1min": os.getloadavg()[0],
    }


def _clean(x: Any) -> Any:
    """NaN (no value: an interval of nothing, an angle never measured) as JSON null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _angle(t: dict[str, Any]) -> float:
    v = t.get("angle_deg")
    return math.nan if v is None else float(v)


def _first_actions(cfg: dict[str, Any]) -> set[int]:
    """Indices of the actions that open a sub-task after the first (1 and 13 in the shipped task:
    1 pregrasp + 12 regrasp + 12 turn): the interval before each ends with a sub-task's first solve."""
    from avo_core.eval.experiment import actions_per_subtask
    from avo_core.task import task_from_config

    counts = actions_per_subtask(task_from_config(cfg))
    return {int(k) for k in np.cumsum(counts[:-1])}


def _split(trials: list[dict[str, Any]], firsts: set[int]) -> dict[str, Any]:
    """Wall time between consecutive actions within a sub-task (by how the later one was sent) and
    at the sub-task switches (interval i ends with action i + 1)."""
    from avo_core.eval.report import bootstrap_interval

    within, switch, by_source = [], [], {}
    per_trial = []
    for t in trials:
        mine = []
        for i, w in enumerate(t["action_wall_s"]):
            if i + 1 in firsts:
                switch.append(w)
                continue
            mine.append(w)
            by_source.setdefault(t["sources"][i + 1], []).append(w)
        within += mine
        if mine:
            per_trial.append(float(np.mean(mine)))
    return {
        "action_wall_s_within_subtask_mean": float(np.mean(per_trial)) if per_trial else math.nan,
        "action_wall_s_within_subtask_mean_95": bootstrap_interval(per_trial or [math.nan], np.mean),
        "action_wall_s_within_subtask_median": float(np.median(within)) if within else math.nan,
        "action_wall_s_subtask_switch_mean": float(np.mean(switch)) if switch else math.nan,
        "action_wall_s_within_subtask_by_source": {
            k: {"actions": len(v), "mean": float(np.mean(v)), "median": float(np.median(v))}
            for k, v in sorted(by_source.items())
        },
    }


def _summary(trials: list[dict[str, Any]], action_s: float, firsts: set[int] | None = None) -> dict[str, Any]:
    from avo_core.eval.report import bootstrap_interval

    if not trials:
        return {"trials": 0}
    per_trial_wall = [float(np.mean(t["action_wall_s"])) for t in trials if t["action_wall_s"]]
    steady = [v for t in trials for v in t["action_wall_s"]] or [math.nan]
    per_trial_wall = per_trial_wall or [math.nan]
    angles = [_angle(t) for t in trials if math.isfinite(_angle(t))] or [math.nan]
    drops = [float(t["dropped"]) for t in trials]
    sent = {k: sum(t[k] for t in trials) for k in ("actions_prepared", "actions_corrected", "actions_solved")}
    total = max(sum(sent.values()), 1)
    return {
        "trials": len(trials),
        "finished": sum(t["finished"] for t in trials),
        "drop_rate": float(np.mean(drops)),
        "drop_rate_95": bootstrap_interval(drops, np.mean),
        # (a trial dropped before the turn began, recorded before the start-yaw fallback, has none)
        "trials_with_angle": sum(math.isfinite(_angle(t)) for t in trials),
        "median_angle_deg": float(np.median(angles)),
        "median_angle_deg_95": bootstrap_interval(angles),
        "action_wall_s_mean": float(np.mean(per_trial_wall)),
        "action_wall_s_mean_95": bootstrap_interval(per_trial_wall, np.mean),
        "action_wall_over_duration": float(np.mean(per_trial_wall)) / action_s,
        "action_wall_s_median_all": float(np.median(steady)),
        "action_wall_s_p90_all": float(np.percentile(steady, 90)),
        "action_ros_s_mean": float(np.mean([v for t in trials for v in t["action_ros_s"]] or [math.nan])),
        "task_wall_s_mean": float(np.mean([t["task_wall_s"] for t in trials])),
        **sent,
        "fraction_prepared": sent["actions_prepared"] / total,
        "fraction_corrected": sent["actions_corrected"] / total,
        "fraction_solved": sent["actions_solved"] / total,
        "deadline_misses": sum(t["deadline_misses"] for t in trials),
        "load_average_1min_mean": float(np.mean([t["load_average_1min"] for t in trials])),
        **(_split(trials, firsts) if firsts is not None else {}),
    }


README_MARKERS = ("<!-- pipeline:begin -->", "<!-- pipeline:end -->")


def _iv(v: Any, fmt: str = "{:.2f}") -> str:
    return (
        "-"
        if v is None or not all(math.isfinite(x) for x in v)
        else "[" + ", ".join(fmt.format(x) for x in v) + "]"
    )


def readme_table(result: dict[str, Any], argv: list[str]) -> str:
    """Pipelining on and off side by side, with 95 % bootstrap intervals."""
    s = result["summary"]
    rows = [
        ("trials (finished)", lambda x: f"{x['trials']} ({x['finished']})"),
        ("drop rate [95 %]", lambda x: f"{x['drop_rate']:.2f} {_iv(x['drop_rate_95'])}"),
        (
            "median angle to the goal, deg [95 %]",
            lambda x: f"{x['median_angle_deg']:.1f} {_iv(x['median_angle_deg_95'], '{:.1f}')}",
        ),
        (
            "wall time per action, s: mean of trials [95 %]",
            lambda x: f"{x['action_wall_s_mean']:.2f} {_iv(x['action_wall_s_mean_95'])}",
        ),
        (
            "within a sub-task, s: mean of trials [95 %]",
            lambda x: (
                f"{x['action_wall_s_within_subtask_mean']:.2f} "
                f"{_iv(x['action_wall_s_within_subtask_mean_95'])}"
            ),
        ),
        ("at a sub-task switch, s: mean", lambda x: f"{x['action_wall_s_subtask_switch_mean']:.2f}"),
        (
            "within a sub-task by how the action was sent, s: mean (actions)",
            lambda x: ", ".join(
                f"{k} {v['mean']:.2f} ({v['actions']})"
                for k, v in x["action_wall_s_within_subtask_by_source"].items()
            ),
        ),
        (
            "actions sent prepared / corrected / solved",
            lambda x: (
                f"{x['fraction_prepared']:.2f} / {x['fraction_corrected']:.2f} / {x['fraction_solved']:.2f}"
            ),
        ),
        ("deadline misses", lambda x: str(x["deadline_misses"])),
        ("load average (1 min), mean", lambda x: f"{x['load_average_1min_mean']:.1f}"),
    ]
    lines = [
        f"Generated by `bench/pipeline.py {' '.join(argv)}` from `{result.get('json', 'its --json')}` "
        f"({result['machine']}; seeds {result['seeds'][0]}-{result['seeds'][-1]}, AVO, high budget, "
        f"action {result['action_duration_s']:g} s):",
        "",
        "| | pipelining on | pipelining off |",
        "|---|---|---|",
    ]
    for label, cell in rows:
        cells = []
        for k in ("on", "off"):
            try:
                cells.append(cell(s[k]))
            except (KeyError, TypeError, ValueError):
                cells.append("-")
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--first", type=int, default=2000, help="first world seed")
    parser.add_argument("--trials", type=int, default=20, help="trials per setting")
    parser.add_argument("--per-graph", type=int, default=5, help="trials per launched graph")
    parser.add_argument("--params", default=None, help="a parameter file under the bench's choices")
    parser.add_argument("--json", default="bench/pipeline_2cores.json")
    parser.add_argument("--resume", action="store_true", help="skip the trials already in --json")
    parser.add_argument("--timeout", type=float, default=600.0, help="longest task (s, wall clock)")
    parser.add_argument("--verbose", action="store_true", help="stream the nodes' output")
    parser.add_argument(
        "--summarize", action="store_true", help="only rewrite --json's summary from its trials"
    )
    parser.add_argument(
        "--readme", default=None, help="with --summarize: write the table between its markers"
    )
    args = parser.parse_args(argv)
    if args.readme:
        if not args.summarize:
            parser.error("--readme writes the table of a finished run: give --summarize with it")
        from avo_core.eval.report import saved_run_for_readme

        try:
            saved_run_for_readme(args.readme, None, README_MARKERS, "pipeline table")
        except ValueError as exc:
            parser.error(str(exc))

    from avo_ros.faults import FaultRig

    base: dict[str, Any] = {}
    if args.params:
        load_config(args.params)
        base = yaml.safe_load(Path(args.params).read_text(encoding="utf-8")) or {}
    out = Path(args.json)
    if args.summarize:
        prev = json.loads(out.read_text(encoding="utf-8"))
        firsts = _first_actions(load_config(args.params))
        action_s = float(prev["action_duration_s"])
        prev["summary"] = {k: _summary(prev["trials"][k], action_s, firsts) for k in SETTINGS}
        out.write_text(json.dumps(_clean(prev), indent=1) + "\n", encoding="utf-8")
        print(json.dumps(prev["summary"], indent=1))
        if args.readme:
            from avo_core.eval.report import replace_marked_section

            prev = dict(_clean(prev), json=args.json)
            shown = list(argv if argv is not None else sys.argv[1:])
            replace_marked_section(args.readme, readme_table(prev, shown), *README_MARKERS, "pipeline table")
        return 0
    done: dict[str, list[dict[str, Any]]] = {"on": [], "off": []}
    if args.resume and out.exists():
        prev = json.loads(out.read_text(encoding="utf-8"))
        done = {k: list(prev["trials"].get(k, [])) for k in SETTINGS}
    tmp = Path(tempfile.mkdtemp(prefix="avo_pipeline_"))
    seeds = list(range(args.first, args.first + args.trials))
    groups = [seeds[i : i + args.per_graph] for i in range(0, len(seeds), args.per_graph)]
    t0 = time.monotonic()
    cfg0 = load_config(_params(base, False, seeds[0], tmp))
    action_s = float(cfg0["ros"]["planner"]["action_duration_s"] or cfg0["sim"]["action_duration"])
    firsts = _first_actions(cfg0)

    def write(partial: bool) -> None:
        result = {
            "what": "bench/pipeline.py: pipelining on vs off in the launched sim graph, AVO, high budget",
            "partial": partial,
            "seeds": seeds,
            "per_graph": args.per_graph,
            "action_duration_s": action_s,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "wall_s": time.monotonic() - t0,
            "summary": {k: _summary(done[k], action_s, firsts) for k in SETTINGS},
            "trials": done,
        }
        out.write_text(json.dumps(_clean(result), indent=1) + "\n", encoding="utf-8")

    try:
        for g, group in enumerate(groups):
            order = ["on", "off"] if g % 2 == 0 else ["off", "on"]
            for name in order:
                todo = [s for s in group if s not in {t["seed"] for t in done[name]}]
                if not todo:
                    continue
                params = _params(base, SETTINGS[name], group[0], tmp)
                cfg = load_config(params)
                rig = FaultRig(cfg, params, node_output=sys.stdout if args.verbose else None)
                tilt = {"max": 0.0, "since": math.inf}
                try:
                    _track_tilt(rig, cfg, tilt)
                    rig.ready()
                    for seed in todo:
                        trial = _trial(cfg, rig, tilt, seed, args.timeout)
                        done[name].append(trial)
                        if not trial["finished"]:
                            print(rig.lines.tail(), flush=True)
                        write(partial=True)
                        ended = "finished" if trial["finished"] else trial["detail"]
                        print(
                            f"pipeline {name} seed {seed}: {ended}, {trial['actions']} actions, "
                            f"wall/action {np.mean(trial['action_wall_s'] or [math.nan]):.3f} s, "
                            f"angle {trial['angle_deg']:.1f} deg, prepared {trial['actions_prepared']} "
                            f"corrected {trial['actions_corrected']} misses {trial['deadline_misses']}, "
                            f"load {trial['load_average_1min']:.1f}",
                            flush=True,
                        )
                finally:
                    rig.close()
    except KeyboardInterrupt:
        print("interrupted: the JSON holds the trials so far", flush=True)
        write(partial=True)
        return 130
    write(partial=False)
    print(json.dumps({k: _summary(done[k], action_s, firsts) for k in SETTINGS}, indent=1))
    return 0


def _track_tilt(rig: Any, cfg: dict[str, Any], tilt: dict[str, float]) -> None:
    """The largest tilt of the valid states stamped after the task's start (``tilt['since']``)."""
    from avo_msgs.msg import TaskState

    from avo_core.objects.rotations_np import tilt_from_vertical
    from avo_rclpy import reliable_qos

    def on_state(msg: Any) -> None:
        if msg.valid and _stamp(msg.header) >= tilt["since"]:
            q = msg.object_orientation
            tilt.setdefault("first_yaw", float(msg.object_euler[2]))
            tilt["max"] = max(tilt["max"], float(tilt_from_vertical(np.array([q.x, q.y, q.z, q.w]))))

    rig.node.create_subscription(TaskState, cfg["ros"]["topics"]["state"], on_state, reliable_qos(10))


if __name__ == "__main__":
    sys.exit(main())
