"""Simulator figures for ``avo bench``: real-time factor of one world, throughput of a batch."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from avo_core.config import load_config
from sim_bridge.batched import BatchedScrewdriverEnv
from sim_bridge.env import ScrewdriverEnv

_HOLD_ACTIONS = 10
_BATCH_WORLDS = 8
_BATCH_ACTIONS = 3
_PLAN_REPEATS = 3


def bench_single(args: argparse.Namespace) -> dict[str, Any]:
    """One world holding the reset grasp: simulated seconds per wall second, and reset time."""
    cfg = load_config(getattr(args, "params", None))
    with ScrewdriverEnv(cfg) as env:
        t0 = time.perf_counter()
        resets = 5
        for seed in range(resets):
            obs = env.reset(seed=seed)
        t_reset = (time.perf_counter() - t0) / resets
        t0 = time.perf_counter()
        for _ in range(_HOLD_ACTIONS):
            obs = env.step(obs.q_target)
        wall = time.perf_counter() - t0
        steps = _HOLD_ACTIONS * env.substeps
    return {
        "sim_realtime_factor": round(obs.t / wall, 2),
        "sim_step_us": round(1e6 * wall / steps, 1),
        "sim_reset_ms": round(1e3 * t_reset, 1),
    }


def bench_batched(args: argparse.Namespace) -> dict[str, Any]:
    """B worlds in one process: physics steps per wall second summed over worlds."""
    cfg = load_config(getattr(args, "params", None))
    with BatchedScrewdriverEnv(cfg, _BATCH_WORLDS) as batch:
        obs = batch.reset(np.arange(_BATCH_WORLDS))
        t0 = time.perf_counter()
        for _ in range(_BATCH_ACTIONS):
            obs = batch.step(obs.q_target)
        wall = time.perf_counter() - t0
        steps = _BATCH_WORLDS * _BATCH_ACTIONS * batch.envs[0].substeps
    return {
        "sim_batched_steps_per_s": round(steps / wall, 0),
        "sim_batched_worlds": _BATCH_WORLDS,
    }


def bench_plan(args: argparse.Namespace) -> dict[str, Any]:
    """T.O. planning time per action of one trial (B = 1, seed 0), at the low and high budgets.

    The latency one hand sees: each action's problem build + CSVTO solve, averaged over
    the trial's actions (pregrasp, regrasp, turn). The simulator's time is not counted.
    """
    import torch

    from avo_core.eval.runner import run_batch
    from avo_core.task import task_from_config

    cfg = load_config(getattr(args, "params", None))
    task = task_from_config(cfg)
    device = getattr(args, "device", "cpu")
    out: dict[str, Any] = {}
    for budget in ("low", "high"):
        with BatchedScrewdriverEnv(cfg, 1) as env:
            outcome = run_batch(env, cfg, task, [0], budget=budget, device=device, dtype=torch.float64)
        plan = [s for r in outcome.records for s in r.plan_s]
        out[f"plan_s_per_action_{budget}"] = round(float(np.mean(plan)), 3)
        out[f"plan_s_per_action_{budget}_max"] = round(float(np.max(plan)), 3)
    return out


def _avo_method(cfg: dict[str, Any], task: Any) -> tuple[Any, str]:
    """The AVO method, and whether its ensembles are the configured checkpoints or untrained."""
    from avo_core.eval.runner import Method
    from avo_core.methods import avo_method, value_cost_factory
    from avo_core.value.ensemble import ensemble_from_config

    modes = cfg["value"]["modes"]
    if all(mc.get("checkpoint") for mc in modes.values()):
        return avo_method(cfg, task), "trained"
    # No checkpoints: untrained ensembles of the configured sizes. A query costs the same
    # whatever the weights, so the timing holds; the plans it makes are not AVO's.
    extra = {
        m: [value_cost_factory(ensemble_from_config(cfg, m), mc["alpha"], mc["beta"])]
        for m, mc in modes.items()
    }
    return Method("avo", extra_costs=extra), "untrained"


def bench_plan_avo(args: argparse.Namespace) -> dict[str, Any]:
    """AVO planning time per action of one trial (B = 1, seed 0), and its ratio to T.O.'s.

    ``plan_s_per_action_{low,high}_avo``: the mean over every action of every repeat.

    ``value_overhead_ratio`` (``_high``: at the high budget): AVO / T.O. per-action planning
    time at the low budget, paired within each action. At a fixed budget the two planners do
    the same work on a problem (the same iterations, factorisations and evaluations, whatever
    the values) except for the value term: building it for the step and evaluating it in every
    iteration (``PlanStep.extra_cost_s``). So an AVO action less that part costs what a T.O.
    action on the same problem costs, and the ratio is sum(plan_s) / sum(plan_s - extra_cost_s)
    over the trial's actions, the median over the repeats. Both parts are timed in the same solve, so a
    slow spell of the machine scales both.

    ``value_overhead_ratio_trials`` (``_high``): the same ratio from a whole T.O. trial and a
    whole AVO trial, each action its fastest over the repeats, the methods alternating. The
    two trials visit different states; on a machine whose speed drifts between minutes (a
    shared VM) this one carries that drift.

    With no trained checkpoints configured, the ensembles are untrained ones of the configured
    sizes (``value_checkpoints: untrained``).
    """
    import torch

    from avo_core.eval.runner import Method, run_batch
    from avo_core.task import task_from_config

    cfg = load_config(getattr(args, "params", None))
    task = task_from_config(cfg)
    device = getattr(args, "device", "cpu")
    avo, checkpoints = _avo_method(cfg, task)
    out: dict[str, Any] = {"value_checkpoints": checkpoints}
    for budget in ("low", "high"):
        times: dict[str, list[list[float]]] = {"to": [], "avo": []}
        paired: list[float] = []
        for _ in range(_PLAN_REPEATS):
            for method in (Method("to"), avo):
                steps: list[tuple[float, float]] = []
                with BatchedScrewdriverEnv(cfg, 1) as env:
                    run_batch(
                        env,
                        cfg,
                        task,
                        [0],
                        method=method,
                        budget=budget,
                        device=device,
                        dtype=torch.float64,
                        on_step=lambda _name, _k, step, steps=steps: steps.append(
                            (step.plan_s, step.extra_cost_s)
                        ),
                    )
                times[method.name].append([p for p, _ in steps])
                if method is avo:
                    total = sum(p for p, _ in steps)
                    paired.append(total / (total - sum(e for _, e in steps)))
        fastest = {name: np.min(np.asarray(t), axis=0) for name, t in times.items()}  # per action
        suffix = "" if budget == "low" else "_high"
        out[f"plan_s_per_action_{budget}_avo"] = round(float(np.mean(times["avo"])), 3)
        out[f"value_overhead_ratio{suffix}"] = round(float(np.median(paired)), 3)
        out[f"value_overhead_ratio_trials{suffix}"] = round(
            float(fastest["avo"].mean() / fastest["to"].mean()), 3
        )
    return out


def bench_plan_diffusion(args: argparse.Namespace) -> dict[str, Any]:
    """Diffusion+T.O. and Hybrid planning time per action of one trial (B = 1, seed 0), high budget.

    ``plan_s_per_action_high_{diffusion_to,hybrid}``: the mean over every action of every repeat,
    the diffusion model's sampling of the N initial particles included (it runs inside the step's
    solve, before CSVTO's first iteration), as the paper's table counts it. The checkpoints are the
    configured ones (``diffusion.modes``); a missing one is refused by the method, naming it.
    """
    import torch

    from avo_core.eval.experiment import build_method
    from avo_core.eval.runner import run_batch
    from avo_core.task import task_from_config

    cfg = load_config(getattr(args, "params", None))
    task = task_from_config(cfg)
    device = getattr(args, "device", "cpu")
    out: dict[str, Any] = {}
    for name in ("diffusion_to", "hybrid"):
        method = build_method(name, cfg, task)
        plan: list[float] = []
        for _ in range(_PLAN_REPEATS):
            with BatchedScrewdriverEnv(cfg, 1) as env:
                outcome = run_batch(
                    env, cfg, task, [0], method=method, budget="high", device=device, dtype=torch.float64
                )
            plan += [s for r in outcome.records for s in r.plan_s]
        out[f"plan_s_per_action_high_{name}"] = round(float(np.mean(plan)), 3)
    return out


BENCHMARKS = {
    "sim_single": bench_single,
    "sim_batched": bench_batched,
    "plan_to": bench_plan,
    "plan_avo": bench_plan_avo,
    "plan_diffusion": bench_plan_diffusion,
}
