"""The sub-task cost of docs/FORMULATION.md section 4 and its analytic gradient.

With o* the goal orientation, s_t = (q_t, o_t) and o_0 the fixed start orientation:

    J / scale = goal_final |o_T - o*|^2 + goal_running sum_{t<T} |o_t - o*|^2
              + upright sum_t (roll_t^2 + pitch_t^2)
              + force sum_t sum_i |f_i,t|^2 + env_force sum_t |f_e,t|^2
              + object_delta sum_t |o_t - o_{t-1}|^2
              + tilt_delta sum_t ((roll_t - roll_{t-1})^2 + (pitch_t - pitch_{t-1})^2)
              + dq sum_t |dq_t|^2
              + state_to_final sum_{t<T} |s_t - s_T|^2

(t = 1..T over the knots). The yaw is continuous (unwrapped), so plain differences are used.
"""

from __future__ import annotations

import torch
from torch import Tensor

from avo_core.task.constraints import KnotLayout
from avo_core.task.spec import CostWeights


def trajectory_cost(
    x: Tensor, start_state: Tensor, goal: Tensor, w: CostWeights, layout: KnotLayout
) -> tuple[Tensor, Tensor]:
    """x (B, N, T, nv), start_state (B, 15), goal (B, 3) -> cost (B, N), grad (B, N, T, nv)."""
    grad = torch.zeros_like(x)
    o = x[..., layout.o]  # (B, N, T, 3)
    g = goal[:, None, None, :]
    err = o - g
    cost = w.goal_final * (err[..., -1, :] ** 2).sum(-1)
    grad[..., -1, layout.o].add_(2.0 * w.goal_final * err[..., -1, :])
    cost = cost + w.goal_running * (err[..., :-1, :] ** 2).sum((-1, -2))
    grad[..., :-1, layout.o].add_(2.0 * w.goal_running * err[..., :-1, :])

    tilt = o[..., :2]
    cost = cost + w.upright * (tilt**2).sum((-1, -2))
    grad[..., 12:14].add_(2.0 * w.upright * tilt)

    f = x[..., layout.forces]
    cost = cost + w.force * (f**2).sum((-1, -2))
    grad[..., layout.forces].add_(2.0 * w.force * f)
    fe = x[..., layout.env_force]
    cost = cost + w.env_force * (fe**2).sum((-1, -2))
    grad[..., layout.env_force].add_(2.0 * w.env_force * fe)

    o_prev = torch.cat([start_state[:, None, None, 12:15].expand(*o.shape[:2], 1, 3), o[..., :-1, :]], -2)
    d = o - o_prev
    cost = cost + w.object_delta * (d**2).sum((-1, -2))
    grad[..., layout.o].add_(2.0 * w.object_delta * d)
    grad[..., :-1, layout.o].sub_(2.0 * w.object_delta * d[..., 1:, :])
    if w.tilt_delta:
        dt = d[..., :2]
        cost = cost + w.tilt_delta * (dt**2).sum((-1, -2))
        grad[..., 12:14].add_(2.0 * w.tilt_delta * dt)
        grad[..., :-1, 12:14].sub_(2.0 * w.tilt_delta * dt[..., 1:, :])

    dq = x[..., layout.dq]
    cost = cost + w.dq * (dq**2).sum((-1, -2))
    grad[..., layout.dq].add_(2.0 * w.dq * dq)

    s = x[..., layout.state]
    e = s[..., :-1, :] - s[..., -1:, :]
    cost = cost + w.state_to_final * (e**2).sum((-1, -2))
    grad[..., :-1, layout.state].add_(2.0 * w.state_to_final * e)
    grad[..., -1, layout.state].sub_(2.0 * w.state_to_final * e.sum(-2))
    return w.scale * cost, w.scale * grad
