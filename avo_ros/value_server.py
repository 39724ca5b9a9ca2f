"""Value-function server: answers ``/avo/value/evaluate`` (avo_msgs/srv/EvaluateValue).

At start-up it loads one ensemble checkpoint per contact mode named in
``cfg["value"]["modes"][mode]["checkpoint"]`` (a missing, corrupt or mismatched file stops
the node at start with the path and the mismatch). A request is answered with the ensemble
mean and variance per state and, when asked, their gradients with respect to the state,
all in one batched evaluation, over the whole ensemble or the members the request names (Single
VF: one member). A request is refused (``success = false`` with a message
naming the problem and what to do) when its mode has no checkpoint configured, the mode
is unknown, a member does not exist, the array sizes do not fit (states a multiple of 15, one knot index per
state, zeta K x Z), or a value is not finite. The node never crashes on a request. It runs
on wall time whatever ``ros.use_sim_time`` says (it has no timers, and does not subscribe to
``/clock``).

Run: ``python -m avo_ros.value_server --params FILE``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from avo_msgs.srv import EvaluateValue
from rclpy.context import Context

from avo_core.runtime import torch_threads
from avo_core.value import ValueEnsemble, load_mode_ensembles, select_members
from avo_rclpy import GraphNode, exit_process, run_node
from avo_ros.common import float64_field


class ValueServerNode(GraphNode):
    def __init__(
        self,
        cfg: dict[str, Any],
        context: Context | None = None,
        ensembles: dict[str, ValueEnsemble] | None = None,
    ) -> None:
        # Always on wall time, even under /clock: it has no timers or stamps to keep, and on sim
        # time it would wake for every /clock message on the 2 cores the planner needs.
        super().__init__("avo_value_server", context=context)
        threads = torch_threads(
            cfg, cfg["ros"]["value_server"]["torch_threads"], "ros.value_server.torch_threads"
        )
        if threads:
            torch.set_num_threads(threads)
        vcfg = cfg["value"]
        self.state_dim = int(vcfg["state_dim"])
        self.modes = {m: int(spec["zeta_dim"]) for m, spec in vcfg["modes"].items()}
        self.ensembles = ensembles if ensembles is not None else load_mode_ensembles(cfg, dtype=torch.float64)
        for mode, ens in self.ensembles.items():
            self.get_logger().info(
                f"mode '{mode}': ensemble of {ens.num_members} x {ens.hidden} hidden, "
                f"zeta size {ens.zeta_dim}"
            )
        missing = sorted(set(self.modes) - set(self.ensembles))
        if missing:
            self.get_logger().warning(
                f"no value-function checkpoint configured for {missing}: requests for them are refused"
            )
        self.served = 0
        self.refused = 0
        self._selected: dict[tuple[str, tuple[int, ...]], ValueEnsemble] = {}
        self.create_service(EvaluateValue, cfg["ros"]["services"]["evaluate_value"], self._on_request)

    def _refuse(self, response: EvaluateValue.Response, message: str) -> EvaluateValue.Response:
        response.success = False
        response.message = message
        self.refused += 1
        self.get_logger().warning(f"EvaluateValue refused: {message}")
        return response

    def _on_request(
        self, request: EvaluateValue.Request, response: EvaluateValue.Response
    ) -> EvaluateValue.Response:
        mode = request.mode
        if mode not in self.modes:
            return self._refuse(response, f"unknown mode '{mode}'; modes: {', '.join(sorted(self.modes))}")
        ens = self.ensembles.get(mode)
        if ens is None:
            return self._refuse(
                response,
                f"no value-function checkpoint configured for mode '{mode}' (value.modes.{mode}.checkpoint "
                "is null); train one with `avo train` and set the path, or plan without the value function",
            )
        members = tuple(int(m) for m in request.members)
        if members:
            bad = [m for m in members if m >= ens.num_members]
            if bad:
                return self._refuse(
                    response,
                    f"mode '{mode}' has ensemble members 0..{ens.num_members - 1}; member {bad[0]} does not "
                    "exist (value.single_vf.member must name one of them)",
                )
            key = (mode, members)
            if key not in self._selected:
                self._selected[key] = select_members(ens, members)
            ens = self._selected[key]
        s, z = self.state_dim, ens.zeta_dim
        states = np.asarray(request.states, dtype=float)
        if states.size == 0 or states.size % s:
            return self._refuse(
                response, f"states has {states.size} values; expected K x {s} (K >= 1), row-major"
            )
        k = states.size // s
        knots = np.asarray(request.knot_indices, dtype=float)
        if knots.size != k:
            return self._refuse(
                response, f"{k} states but {knots.size} knot_indices; give one knot index per state"
            )
        zeta = np.asarray(request.zeta, dtype=float)
        if zeta.size != k * z:
            return self._refuse(
                response,
                f"mode '{mode}' takes zeta of size {z} per state: expected {k * z} values, got {zeta.size}",
            )
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(zeta))):
            return self._refuse(response, "states or zeta contain NaN or inf")
        with torch.no_grad():
            st = ens.evaluate(
                torch.from_numpy(states.reshape(k, s)),
                torch.from_numpy(knots),
                torch.from_numpy(zeta.reshape(k, z)) if z else None,
                gradients=bool(request.want_gradients),
            )
        response.success = True
        response.message = ""
        response.mean = float64_field(st.mean)
        response.variance = float64_field(st.variance)
        response.ensemble_size = ens.num_members
        if request.want_gradients:
            assert st.mean_grad is not None and st.variance_grad is not None
            response.mean_grad = float64_field(st.mean_grad)
            response.variance_grad = float64_field(st.variance_grad)
        self.served += 1
        return response


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(lambda cfg, args, ctx: ValueServerNode(cfg, context=ctx), argv, "avo_ros.value_server")


if __name__ == "__main__":
    exit_process(main())
