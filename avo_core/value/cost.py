"""J_V, the value term of AVO and Single VF, over any evaluator (FORMULATION.md section 6).

    J_V = alpha * sum_t mean(s_t, t, zeta) + beta * sum_t var(s_t, t, zeta)

A :class:`ValueEvaluator` answers the per-state mean and variance of the predicted task cost
and their gradients with respect to the state: a :class:`avo_core.value.ValueEnsemble` in
this process (the whole ensemble, or a member selection for Single VF), or the ROS value
service (``avo_ros.remote_value.ServiceEvaluator``). :class:`ValueCost` is the one place where
the knot indices, zeta and the weighted sum are made, whichever evaluator answers.

An evaluator that cannot answer (a service absent, slow or refusing) raises
:class:`ValueUnavailable`; the cost then switches its term off for the rest of the solve
(cost 0, gradient 0: the solve goes on as plain trajectory optimisation), keeps the reason in
:attr:`ValueCost.error` and reports it through ``on_failure``. The planner builds one cost per
solve (or calls :meth:`ValueCost.begin_solve`), so the next solve asks again.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import torch
from torch import Tensor

from avo_core.value.ensemble import ValueStats


class ValueUnavailable(RuntimeError):
    """The evaluator could not answer this query (and may answer a later solve's)."""


class ValueEvaluator(Protocol):
    """Per-state ensemble statistics: states (..., S), knots (...), zeta (..., Z) or None
    -> ValueStats with (...) means and variances and, with ``gradients``, (..., S) gradients."""

    @property
    def state_dim(self) -> int: ...

    @property
    def zeta_dim(self) -> int: ...

    def evaluate(
        self, states: Tensor, knots: Tensor, zeta: Tensor | None = None, gradients: bool = False
    ) -> ValueStats: ...


def trajectory_value_cost(
    evaluator: ValueEvaluator,
    states: Tensor,
    knots: Tensor,
    zeta: Tensor | None,
    alpha: float,
    beta: float,
    gradients: bool = True,
) -> tuple[Tensor, Tensor | None, ValueStats]:
    """J_V of a batch of trajectories.

    states (B, N, T, S), knots broadcastable to (B, N, T), zeta broadcastable to (B, N, T, Z)
    -> (J_V (B, N), d J_V / d states (B, N, T, S) or None, per-knot ValueStats (B, N, T)).
    """
    stats = evaluator.evaluate(states, knots, zeta, gradients=gradients)
    cost = alpha * stats.mean.sum(-1) + beta * stats.variance.sum(-1)
    grad = None
    if gradients:
        assert stats.mean_grad is not None and stats.variance_grad is not None
        grad = alpha * stats.mean_grad + beta * stats.variance_grad
    return cost, grad, stats


class LogOnce:
    """``on_failure`` for :class:`ValueCost`: logs each new reason once (a service that stays
    down is reported when it goes down, not at every solve)."""

    def __init__(self, log: Callable[[str], Any]) -> None:
        self._log = log
        self._last: str | None = None

    def __call__(self, reason: str) -> None:
        if reason != self._last:
            self._log(f"value term off for this solve: {reason}")
        self._last = reason


class ValueCost:
    """J_V as the solver's ``ExtraCost``: x (B, N, T, nv) -> (cost (B, N), grad (B, N, T, nv)).

    The planner states are taken from the solver's knot variables in one of two ways:

    - ``state_columns``: the S columns of each knot's variables that hold the state
      (x[..., state_columns] is (B, N, T, S)); the gradient is scattered back directly,
      no autograd (the fast path);
    - ``states_of(x)``: any torch-differentiable map to states (B, N, T', S); the gradient
      flows back through it by one vector-Jacobian product.

    The knot index of state j is ``knot_start + j``; ``knot_start`` is an int or a (B,) tensor
    (the step within the sub-task under a shrinking horizon) and ``zeta`` is (B, Z) (one per
    problem) or None for a mode without auxiliary inputs (:meth:`set_context` updates both).
    After a call, ``last_stats`` holds the per-knot statistics and ``last_cost`` the J_V of
    every particle; ``calls`` and ``eval_s`` count the evaluator's queries and their seconds,
    ``error`` is the reason the term is off for this solve (None while it is on).
    """

    def __init__(
        self,
        evaluator: ValueEvaluator,
        alpha: float,
        beta: float,
        states_of: Callable[[Tensor], Tensor] | None = None,
        zeta: Tensor | None = None,
        knot_start: int | Tensor = 0,
        *,
        state_columns: Sequence[int] | Tensor | None = None,
        on_failure: Callable[[str], Any] | None = None,
    ) -> None:
        if (states_of is None) == (state_columns is None):
            raise ValueError("ValueCost: give exactly one of states_of and state_columns")
        self.evaluator = evaluator
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.states_of = states_of
        self.columns: Tensor | None = None
        if state_columns is not None:
            cols = torch.as_tensor(state_columns, dtype=torch.long).reshape(-1)
            if cols.numel() != evaluator.state_dim or len(set(cols.tolist())) != cols.numel():
                raise ValueError(
                    f"ValueCost: state_columns must name {evaluator.state_dim} distinct columns, "
                    f"got {cols.tolist()}"
                )
            self.columns = cols
        self.zeta = zeta
        self.knot_start = knot_start
        self.on_failure = on_failure
        self.begin_solve()

    def set_context(self, zeta: Tensor | None, knot_start: int | Tensor) -> None:
        self.zeta = zeta
        self.knot_start = knot_start

    def begin_solve(self) -> None:
        """Forget the last solve's failure and statistics: the next call asks the evaluator again."""
        self.error: str | None = None
        self.calls = 0
        self.eval_s = 0.0
        self.last_stats: ValueStats | None = None
        self.last_cost: Tensor | None = None

    def _context(self, states: Tensor) -> tuple[Tensor, Tensor | None]:
        """Knot indices (B or 1, 1, T') and zeta (B or 1, 1, 1, Z) for states (B, N, T', S)."""
        b, _, t = states.shape[:3]
        start = torch.as_tensor(self.knot_start, dtype=states.dtype, device=states.device).reshape(-1)
        if start.numel() not in (1, b):
            raise ValueError(f"ValueCost: knot_start must be an int or ({b},), got {tuple(start.shape)}")
        steps = torch.arange(t, dtype=states.dtype, device=states.device)
        knots = (start.reshape(-1, 1) + steps).reshape(-1, 1, t)
        zeta = None
        if self.zeta is not None:
            z = torch.as_tensor(self.zeta, dtype=states.dtype, device=states.device)
            if z.ndim == 1:
                z = z.unsqueeze(0)
            zeta = z.reshape(z.shape[0], 1, 1, z.shape[-1])
        return knots, zeta

    def _evaluate(self, states: Tensor) -> tuple[Tensor, Tensor, ValueStats] | None:
        """J_V and its state gradient for states (B, N, T', S); None when the evaluator failed."""
        knots, zeta = self._context(states)
        t0 = time.perf_counter()
        try:
            cost, grad, stats = trajectory_value_cost(
                self.evaluator, states, knots, zeta, self.alpha, self.beta, gradients=True
            )
        except ValueUnavailable as exc:
            self.error = str(exc)
            if self.on_failure is not None:
                self.on_failure(self.error)
            return None
        finally:
            self.calls += 1
            self.eval_s += time.perf_counter() - t0
        assert grad is not None
        return cost, grad, stats

    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor]:
        off = (x.new_zeros(x.shape[:2]), torch.zeros_like(x))
        if self.error is not None:
            return off
        if self.columns is not None:
            cols = self.columns.to(x.device)
            value = self._evaluate(x.detach().index_select(-1, cols))
            if value is None:
                return off
            cost, grad_states, stats = value
            grad_x = torch.zeros_like(x)
            grad_x.index_copy_(-1, cols, grad_states.to(dtype=x.dtype, device=x.device))
        else:
            assert self.states_of is not None
            with torch.enable_grad():
                xr = x.detach().requires_grad_(True)
                states = self.states_of(xr)
                if states.ndim != 4 or states.shape[:2] != x.shape[:2]:
                    raise ValueError(
                        f"ValueCost: states_of must return (B, N, T', {self.evaluator.state_dim}) for x of "
                        f"shape {tuple(x.shape)}, got {tuple(states.shape)}"
                    )
                value = self._evaluate(states.detach())
                if value is None:
                    return off
                cost, grad_states, stats = value
                grad_states = grad_states.to(dtype=states.dtype, device=states.device)
                (g,) = torch.autograd.grad(states, xr, grad_outputs=grad_states, allow_unused=True)
            grad_x = torch.zeros_like(x) if g is None else g.detach()
        cost = cost.detach().to(dtype=x.dtype, device=x.device)
        self.last_stats = stats
        self.last_cost = cost
        return cost, grad_x
