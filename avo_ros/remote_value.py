"""J_V over ROS: the value-function service as the solver's extra cost term.

:class:`RemoteValueCost` has the interface of :class:`avo_core.value.ValueCost` (an
``ExtraCost``: x (B, N, T, nv) -> (cost (B, N), grad (B, N, T, nv)), with
:meth:`set_context`), but evaluates the ensemble by calling ``/avo/value/evaluate``
(avo_msgs/srv/EvaluateValue) synchronously. It must be called from a thread other than the
one spinning the client's node (the planner's worker thread): the executor delivers the
response while the caller waits on it.

Policy for a missing, slow or refusing service (never a hang):

- each query waits at most ``timeout_s`` (``value.service_timeout_s``) for a server to be
  discovered and at most ``timeout_s`` for its answer;
- on the first failure within a solve the term is switched off for the rest of that solve
  (cost 0, gradient 0: the solve continues as plain trajectory optimisation, J_V = 0), the
  reason is kept in :attr:`error` and logged once per distinct reason;
- :meth:`begin_solve` (the planner calls it before every solve) clears the failure, so the
  next solve tries the service again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from avo_msgs.srv import EvaluateValue
from rclpy.client import Client
from torch import Tensor

from avo_ros.common import float64_field, uint32_field

STATE_DIM = 15


class ValueServiceError(RuntimeError):
    """The value service could not answer a query (absent, timed out, refused, malformed answer)."""


class RemoteValueCost:
    """J_V = alpha * sum_t mean + beta * sum_t variance, evaluated by the value service.

    client:        an rclpy client of EvaluateValue on a node spun by another thread
    mode:          the sub-task whose ensemble the server should use ("regrasp", "turn")
    alpha, beta:   weights of the ensemble mean and variance
    zeta_dim:      auxiliary inputs per state (turn: 1, the start yaw; regrasp: 0)
    timeout_s:     longest wait for one answer
    state_columns: the 15 columns of a knot's variables holding the planner state
    log:           called with a message on each new failure reason (e.g. a node logger's warning)
    """

    def __init__(
        self,
        client: Client,
        mode: str,
        alpha: float,
        beta: float,
        zeta_dim: int,
        timeout_s: float,
        state_columns: slice = slice(0, STATE_DIM),
        log: Callable[[str], Any] | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"RemoteValueCost: timeout_s must be > 0, got {timeout_s}")
        if int(zeta_dim) < 0:
            raise ValueError(f"RemoteValueCost: zeta_dim must be >= 0, got {zeta_dim}")
        self.client = client
        self.mode = mode
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.zeta_dim = int(zeta_dim)
        self.timeout_s = float(timeout_s)
        self.columns = state_columns
        self._log = log
        self.zeta: Tensor | None = None
        self.knot_start = 0
        self.error: str | None = None
        self._logged: str | None = None
        self.calls = 0
        self.failures = 0
        self.query_s = 0.0
        self.last_cost: Tensor | None = None

    def set_context(self, zeta: Tensor | None, knot_start: int) -> None:
        """zeta (B, Z) or (B,) for Z = 1, or None for Z = 0; knot index of the problem's first knot."""
        self.zeta = zeta
        self.knot_start = int(knot_start)

    def begin_solve(self) -> None:
        """Forget the last solve's failure and statistics: the next call queries the service again."""
        self.error = None
        self.calls = 0
        self.query_s = 0.0
        self.last_cost = None

    # ----------------------------------------------------------------- the query
    def _zeta_rows(self, b: int, n: int, t: int) -> np.ndarray:
        """Zeta per state, (B * N * T, Z) row-major."""
        if self.zeta_dim == 0:
            return np.zeros((b * n * t, 0))
        if self.zeta is None:
            raise ValueError(f"RemoteValueCost('{self.mode}'): set_context(zeta, ...) before the solve")
        z = torch.as_tensor(self.zeta, dtype=torch.float64).detach().cpu().reshape(-1, self.zeta_dim)
        if z.shape[0] not in (1, b):
            raise ValueError(f"RemoteValueCost('{self.mode}'): zeta has {z.shape[0]} rows for {b} problems")
        z = z.expand(b, self.zeta_dim).numpy()
        return np.repeat(z, n * t, axis=0)

    def query(
        self, states: np.ndarray, knots: np.ndarray, zeta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """states (K, 15), knots (K,), zeta (K, Z) -> mean (K,), variance (K,), their gradients (K, 15).

        Raises ValueServiceError when the service is absent, silent for ``timeout_s``, refuses,
        or answers with the wrong sizes.
        """
        name = self.client.service_name
        # (discovery of a server that just came up can take a moment: wait for it within the timeout)
        if not self.client.service_is_ready() and not self.client.wait_for_service(
            timeout_sec=self.timeout_s
        ):
            raise ValueServiceError(f"service {name} is not available (is the value server running?)")
        req = EvaluateValue.Request()
        req.mode = self.mode
        req.states = float64_field(states)
        req.knot_indices = uint32_field(knots)
        req.zeta = float64_field(zeta)
        req.want_gradients = True
        done = threading.Event()
        future = self.client.call_async(req)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(self.timeout_s):
            self.client.remove_pending_request(future)
            raise ValueServiceError(f"service {name} did not answer within {self.timeout_s:g} s")
        resp = future.result()
        if resp is None:
            raise ValueServiceError(f"service {name} returned no response")
        if not resp.success:
            raise ValueServiceError(f"service {name} refused the query: {resp.message}")
        k = states.shape[0]
        mean = np.asarray(resp.mean, dtype=float)
        var = np.asarray(resp.variance, dtype=float)
        mg = np.asarray(resp.mean_grad, dtype=float)
        vg = np.asarray(resp.variance_grad, dtype=float)
        if mean.size != k or var.size != k or mg.size != k * STATE_DIM or vg.size != k * STATE_DIM:
            raise ValueServiceError(
                f"service {name} answered {mean.size} means, {var.size} variances, {mg.size} and "
                f"{vg.size} gradient values for {k} states"
            )
        return mean, var, mg.reshape(k, STATE_DIM), vg.reshape(k, STATE_DIM)

    def _fail(self, reason: str) -> None:
        self.error = reason
        self.failures += 1
        if reason != self._logged and self._log is not None:
            self._log(f"value term off for this solve: {reason}")
        self._logged = reason

    # ------------------------------------------------------------ ExtraCost
    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x (B, N, T, nv) -> J_V (B, N), d J_V / d x (B, N, T, nv); zeros while the service fails."""
        b, n, t, _ = x.shape
        zero_cost = x.new_zeros(b, n)
        grad_x = torch.zeros_like(x)
        if self.error is not None:
            return zero_cost, grad_x
        states = x.detach()[..., self.columns].to(torch.float64).cpu().reshape(-1, STATE_DIM).numpy()
        knots = np.tile(self.knot_start + np.arange(t), b * n)
        t0 = time.perf_counter()
        try:
            mean, var, mg, vg = self.query(states, knots, self._zeta_rows(b, n, t))
        except ValueServiceError as exc:
            self._fail(str(exc))
            return zero_cost, grad_x
        finally:
            self.calls += 1
            self.query_s += time.perf_counter() - t0
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var))):
            self._fail(f"service {self.client.service_name} answered non-finite values")
            return zero_cost, grad_x
        cost = (self.alpha * mean + self.beta * var).reshape(b, n, t).sum(-1)
        grad = (self.alpha * mg + self.beta * vg).reshape(b, n, t, STATE_DIM)
        grad_x[..., self.columns] = torch.from_numpy(grad).to(dtype=x.dtype, device=x.device)
        cost_t = torch.from_numpy(cost).to(dtype=x.dtype, device=x.device)
        self.last_cost = cost_t
        return cost_t, grad_x
