"""``avo bench`` figures of the ROS graph: ``ros_overhead_ratio`` and ``ros_value_service_ratio``.

The same trial (start seed, planner seeds, budget, action duration) twice:

- through the graph: ``avo demo``'s run (:func:`avo_ros.demo.run_graph_trial`): the
  launched sim bridge, estimator, sequencer, value server and planner; per action = wall
  time from the STARTED to the FINISHED event at an observer node / actions;
- in-process: :func:`avo_core.eval.runner.run_batch` on one pybullet world, each action
  held for at least the action duration of wall time (the graph's sim runs in real time,
  so its actions take that long; the in-process reference is paced the same way); per
  action = wall time from the end of the reset to the end of the last action / actions.

Budgets are cut to one CSVTO iteration per solve with two particles, so the figure is the
graph's overhead (messaging, waiting for a fresh state after each action, the sequencer's
acknowledgement), not planning. Such plans tip the screwdriver over; the sequencer's drop
abort is switched off so both runs execute all 25 actions. The planner uses one torch
thread on both sides (``ros.planner.torch_threads``).

``ros_value_service_ratio``: the same AVO trial through the graph at the low budget twice,
J_V from the value server (``ros.planner.value_source: service``, the default) and loaded in
the planner process (``local``); the ratio of the mean planning seconds per action. Both runs
share the 2 cores with the real-time sim, so the figure includes the server process's
scheduling, which an isolated round trip does not show.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

TINY_SOLVER = {
    "num_particles": 2,
    "budgets": {
        "low": {
            "pregrasp": {"first": 1, "online": 0},
            "regrasp": {"first": 1, "online": 1},
            "turn": {"first": 1, "online": 1},
        }
    },
}
SEED = 0


class _PacedEnv:
    """A batched env whose actions take at least ``duration`` seconds of wall time."""

    def __init__(self, env: Any, duration: float) -> None:
        self.env = env
        self.duration = duration
        self.ready_at = 0.0
        self.end_at = 0.0
        self.actions = 0

    @property
    def num_worlds(self) -> int:
        return int(self.env.num_worlds)

    def reset(self, seeds: Sequence[int]) -> Any:
        obs = self.env.reset(seeds)
        self.ready_at = time.perf_counter()
        return obs

    def step(self, q_targets: np.ndarray) -> Any:
        t0 = time.perf_counter()
        obs = self.env.step(q_targets)
        left = self.duration - (time.perf_counter() - t0)
        if left > 0:
            time.sleep(left)
        self.end_at = time.perf_counter()
        self.actions += 1
        return obs


def _in_process(cfg: dict[str, Any], duration: float) -> tuple[float, float, int]:
    """(wall s per action, mean solve s per action, actions) of the paced in-process trial."""
    import torch

    from avo_core.eval.runner import Method, run_batch
    from avo_core.runtime import torch_threads
    from avo_core.task import task_from_config
    from sim_bridge.batched import BatchedScrewdriverEnv

    threads = torch.get_num_threads()
    planner = torch_threads(cfg, cfg["ros"]["planner"]["torch_threads"], "ros.planner.torch_threads")
    torch.set_num_threads(planner or threads)
    try:
        with BatchedScrewdriverEnv(cfg, 1) as env:
            paced = _PacedEnv(env, duration)
            outcome = run_batch(paced, cfg, task_from_config(cfg), [SEED], method=Method("to"), budget="low")
    finally:
        torch.set_num_threads(threads)
    per_action = (paced.end_at - paced.ready_at) / max(paced.actions, 1)
    return per_action, float(outcome.plan_s_per_action), paced.actions


def _graph_trial(planner: dict[str, Any], what: str, solver: dict[str, Any] | None = None) -> tuple[Any, Any]:
    """(trial, config) of one ``avo demo`` run from seed SEED at the low budget, with the
    sequencer's drop abort off (every action executed); raises unless it finished cleanly."""
    from avo_ros.demo import demo_params, run_graph_trial

    overrides: dict[str, Any] = {
        "ros": {"planner": {"budget": "low", "seed": SEED, **planner}, "sequencer": {"abort_on_drop": False}},
        "sim": {"node": {"seed": SEED}},
    }
    if solver is not None:
        overrides["solver"] = solver
    with tempfile.TemporaryDirectory(prefix="avo_bench_ros_") as tmp:
        params, cfg = demo_params(None, Path(tmp), overrides)
        trial, code = run_graph_trial(cfg, params)
    if not trial.finished or code != 0:
        raise RuntimeError(
            f"the graph trial {what} did not finish cleanly ({trial.detail}, launcher exit {code})"
        )
    return trial, cfg


def bench_ros_overhead(args: argparse.Namespace) -> dict[str, float]:
    trial, cfg = _graph_trial({}, "(tiny budget)", solver=TINY_SOLVER)
    duration = cfg["ros"]["planner"]["action_duration_s"]
    duration = float(cfg["sim"]["action_duration"] if duration is None else duration)
    inproc_s, inproc_solve_s, inproc_actions = _in_process(cfg, duration)
    if inproc_actions != trial.actions:
        raise RuntimeError(f"in-process trial ran {inproc_actions} actions, the graph {trial.actions}")
    ros_s = trial.wall_per_action_s
    return {
        "ros_overhead_ratio": ros_s / inproc_s,
        "ros_per_action_s": ros_s,
        "inprocess_per_action_s": inproc_s,
        "ros_overhead_s_per_action": ros_s - inproc_s,
        # The same span in sim time: below ros_per_action_s when the sim falls behind real time.
        "ros_sim_time_per_action_s": trial.ros_s / max(trial.actions, 1),
        "ros_solve_s_per_action": float(np.mean(trial.solve_s)),
        "inprocess_solve_s_per_action": inproc_solve_s,
        "ros_action_duration_s": duration,
    }


def bench_ros_value_service(args: argparse.Namespace) -> dict[str, float]:
    solve: dict[str, float] = {}
    for source in ("service", "local"):
        trial, _ = _graph_trial({"method": "avo", "value_source": source}, f"with value_source {source}")
        solve[source] = float(np.mean(trial.solve_s))
    return {
        "ros_value_service_ratio": round(solve["service"] / solve["local"], 3),
        "ros_value_service_solve_s_per_action": round(solve["service"], 3),
        "ros_value_local_solve_s_per_action": round(solve["local"], 3),
    }


BENCHMARKS = {"ros_overhead": bench_ros_overhead, "ros_value_service": bench_ros_value_service}
