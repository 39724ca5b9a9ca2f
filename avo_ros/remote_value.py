"""The value-function service as an evaluator of J_V (:class:`avo_core.value.ValueCost`).

:class:`ServiceEvaluator` answers the ensemble statistics of one value term (a mode's whole
ensemble for AVO, a member selection for Single VF) by calling ``/avo/value/evaluate``
(avo_msgs/srv/EvaluateValue) synchronously; J_V itself (knot indices, zeta, the weighted
sum) is ValueCost's, the same as over a local ensemble. It must be called from a thread other
than the one spinning the client's node (the planner's worker thread): the executor delivers
the response while the caller waits on it.

Policy for a missing, slow or refusing service (never a hang):

- each query waits at most ``timeout_s`` (``value.service_timeout_s``) for a server to be
  discovered and at most ``timeout_s`` for its answer;
- a query that fails raises :class:`ValueServiceError` (a
  :class:`avo_core.value.ValueUnavailable`): the ValueCost of that solve switches its term
  off for the rest of the solve (cost 0, gradient 0: the solve continues as plain trajectory
  optimisation, J_V = 0) and reports the reason (``LogOnce``: logged once per distinct reason);
- the planner builds a new ValueCost for every solve, so the next solve asks the service again.
"""

from __future__ import annotations

import threading

import numpy as np
import torch
from avo_msgs.srv import EvaluateValue
from rclpy.client import Client
from torch import Tensor

from avo_core.value import ValueStats, ValueUnavailable
from avo_ros.common import float64_field, uint32_field

STATE_DIM = 15


class ValueServiceError(ValueUnavailable):
    """The value service could not answer a query (absent, timed out, refused, malformed answer)."""


class ServiceEvaluator:
    """Ensemble statistics of one value term from the value service.

    client:    an rclpy client of EvaluateValue on a node spun by another thread (None: a
               method resolved for its checks only; a query then fails)
    mode:      the sub-task whose ensemble the server should use ("regrasp", "turn")
    zeta_dim:  auxiliary inputs per state (turn: 1, the start yaw; regrasp: 0)
    timeout_s: longest wait for a server, and for one answer
    members:   the ensemble members to evaluate (None: all; Single VF: its one member)
    """

    state_dim = STATE_DIM

    def __init__(
        self,
        client: Client | None,
        mode: str,
        zeta_dim: int,
        timeout_s: float,
        members: tuple[int, ...] | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"ServiceEvaluator: timeout_s must be > 0, got {timeout_s}")
        if int(zeta_dim) < 0:
            raise ValueError(f"ServiceEvaluator: zeta_dim must be >= 0, got {zeta_dim}")
        self.client = client
        self.mode = mode
        self.zeta_dim = int(zeta_dim)
        self.timeout_s = float(timeout_s)
        self.members = tuple(int(m) for m in members) if members is not None else None
        self.queries = 0
        self.failures = 0

    def evaluate(
        self, states: Tensor, knots: Tensor, zeta: Tensor | None = None, gradients: bool = True
    ) -> ValueStats:
        """states (..., 15), knots (...), zeta (..., Z) or None -> ValueStats (float64, with
        gradients); raises ValueServiceError when the service does not answer."""
        lead = states.shape[:-1]
        flat = states.detach().to(torch.float64).cpu().reshape(-1, STATE_DIM).numpy()
        k = torch.broadcast_to(torch.as_tensor(knots).detach().cpu(), lead).reshape(-1)
        knot_rows = np.rint(k.to(torch.float64).numpy())
        if self.zeta_dim == 0:
            zeta_rows = np.zeros((flat.shape[0], 0))
        else:
            if zeta is None:
                raise ValueError(f"ServiceEvaluator('{self.mode}'): mode takes zeta of size {self.zeta_dim}")
            z = torch.as_tensor(zeta).detach().to(torch.float64).cpu()
            zeta_rows = torch.broadcast_to(z, (*lead, self.zeta_dim)).reshape(-1, self.zeta_dim).numpy()
        self.queries += 1
        try:
            mean, var, mg, vg = self.query(flat, knot_rows, zeta_rows)
        except ValueServiceError:
            self.failures += 1
            raise
        return ValueStats(
            torch.from_numpy(mean).reshape(lead),
            torch.from_numpy(var).reshape(lead),
            torch.from_numpy(mg).reshape(*lead, STATE_DIM),
            torch.from_numpy(vg).reshape(*lead, STATE_DIM),
        )

    def query(
        self, states: np.ndarray, knots: np.ndarray, zeta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """states (K, 15), knots (K,), zeta (K, Z) -> mean (K,), variance (K,), their gradients (K, 15).

        Raises ValueServiceError when the service is absent, silent for ``timeout_s``, refuses,
        or answers with the wrong sizes or non-finite values.
        """
        if self.client is None:
            raise ValueServiceError("no value-service client (the method was resolved for its checks only)")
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
        req.members = uint32_field(self.members or ())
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
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var))):
            raise ValueServiceError(f"service {name} answered non-finite values")
        return mean, var, mg.reshape(k, STATE_DIM), vg.reshape(k, STATE_DIM)
