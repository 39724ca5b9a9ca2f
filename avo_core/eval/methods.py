"""The value-guided methods of the paper: AVO and the single-VF ablation.

Both add J_V = alpha * mu + beta * sigma^2, summed over every knot of the plan, to the cost of
each sub-task that has a value function (``cfg["value"]["modes"]``: one per sub-task name),
through the planner's extra-cost hook (:class:`avo_core.value.ValueCost`, analytic gradients).

- ``avo``: the mode's ensemble checkpoint (M members), alpha and beta of the mode.
- ``single_vf``: the same checkpoint reduced to member ``value.single_vf.member`` (M = 1, so
  sigma^2 = 0), with beta ``value.single_vf.beta`` (0): a configuration, not another model.

Knot convention (:mod:`avo_core.data.dataset`): at planner step k of a sub-task, plan knot j
is the state the (k + j)-th action reaches, the value function's knot index k + j, so the
cost's ``knot_start`` is the planner step. zeta (turn) is the yaw at the sub-task's start,
read from the problem's goal (goal yaw = zeta + the sub-task's yaw offset).

Checkpoints are loaded (and checked against the configured sizes) when the method is built,
so a missing, corrupt or mismatched file fails before any trial with its path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from avo_core.eval.runner import Method
from avo_core.planner import ExtraCostFactory
from avo_core.task import ContactTrajectoryProblem, KnotLayout, TaskSpec
from avo_core.value.ensemble import ValueCost, ValueEnsemble, load_checkpoint

STATE_COLUMNS = tuple(range(KnotLayout.state.start, KnotLayout.state.stop))


def select_members(ensemble: ValueEnsemble, members: Sequence[int]) -> ValueEnsemble:
    """A new ensemble of the given members of ``ensemble`` (same inputs and normalisation)."""
    idx = [int(i) for i in members]
    if not idx or any(i < 0 or i >= ensemble.num_members for i in idx):
        raise ValueError(
            f"value ensemble '{ensemble.mode}' has members 0..{ensemble.num_members - 1}; cannot select {idx}"
        )
    ref = ensemble.input_mean
    sub = ValueEnsemble(
        len(idx), ensemble.hidden, ensemble.state_dim, ensemble.zeta_dim, ensemble.mode,
        device=ref.device, dtype=ref.dtype,
    )  # fmt: skip
    rows = torch.as_tensor(idx, dtype=torch.long, device=ref.device)
    state = ensemble.state_dict()
    with torch.no_grad():
        sub.load_state_dict(
            {k: (v.index_select(0, rows) if k in ("w1", "b1", "w2", "b2") else v) for k, v in state.items()}
        )
    sub.eval()
    return sub


def value_cost_factory(ensemble: ValueEnsemble, alpha: float, beta: float) -> ExtraCostFactory:
    """(problem, planner step) -> ValueCost over the problem's knot states."""
    alpha, beta = float(alpha), float(beta)
    if alpha < 0 or beta < 0:
        raise ValueError(f"value cost weights must be >= 0, got alpha {alpha}, beta {beta}")

    def factory(problem: ContactTrajectoryProblem, step: int) -> ValueCost:
        zeta = None
        if ensemble.zeta_dim:
            yaw0 = problem.goal[:, 2] - float(problem.subtask.goal.yaw_offset)
            zeta = yaw0.reshape(-1, 1).expand(-1, ensemble.zeta_dim)
        return ValueCost(ensemble, alpha, beta, zeta=zeta, knot_start=int(step), state_columns=STATE_COLUMNS)

    return factory


def load_value_functions(
    cfg: Mapping[str, Any], task: TaskSpec, dtype: torch.dtype = torch.float32
) -> dict[str, ValueEnsemble]:
    """Each configured mode's checkpoint, for every mode in value.modes (all must name one).

    float32 by default: a value query is dispatch-bound either way, and ValueCost answers in the
    solver's dtype.
    """
    vcfg = cfg["value"]
    missing = [m for m, mc in vcfg["modes"].items() if not mc.get("checkpoint")]
    if missing:
        raise ValueError(
            f"value.modes.{missing[0]}.checkpoint is null: the value-guided methods need a trained ensemble "
            f"for every mode ({', '.join(vcfg['modes'])}); train one with `avo train --data DIR --mode "
            f"{missing[0]} --out FILE` and set the path in a --params file"
        )
    unknown = [m for m in vcfg["modes"] if m not in task.subtask_names]
    if unknown:
        raise ValueError(
            f"value.modes.{unknown[0]}: the task has no sub-task '{unknown[0]}' "
            f"(sub-tasks: {', '.join(task.subtask_names)})"
        )
    return {
        mode: load_checkpoint(
            mc["checkpoint"],
            expected_state_dim=int(vcfg["state_dim"]),
            expected_zeta_dim=int(mc["zeta_dim"]),
            expected_mode=mode,
            dtype=dtype,
        )
        for mode, mc in vcfg["modes"].items()
    }


def avo_method(cfg: Mapping[str, Any], task: TaskSpec) -> Method:
    """AVO: every mode's ensemble, J_V = alpha mu + beta sigma^2 with the mode's weights."""
    modes = cfg["value"]["modes"]
    ens = load_value_functions(cfg, task)
    return Method(
        "avo",
        extra_costs={m: [value_cost_factory(e, modes[m]["alpha"], modes[m]["beta"])] for m, e in ens.items()},
    )


def single_vf_method(cfg: Mapping[str, Any], task: TaskSpec) -> Method:
    """Single VF: one member of each mode's ensemble (M = 1), beta = value.single_vf.beta."""
    modes = cfg["value"]["modes"]
    scfg = cfg["value"]["single_vf"]
    ens = {m: select_members(e, [int(scfg["member"])]) for m, e in load_value_functions(cfg, task).items()}
    return Method(
        "single_vf",
        extra_costs={m: [value_cost_factory(e, modes[m]["alpha"], scfg["beta"])] for m, e in ens.items()},
    )


# name -> builder(cfg, task) -> Method, merged into avo_core.eval.experiment.METHODS.
VALUE_METHODS = {"avo": avo_method, "single_vf": single_vf_method}


# ---------------------------------------------------------------- diffusion baselines
# The paper's Diffusion+T.O., Diffusion+T.O.+Contact Cost and Hybrid (FORMULATION section 8):
# every sub-task of diffusion.modes starts its particles from the mode's trajectory diffusion
# model (avo_core.diffusion.planning.DiffusionInitializer); the rest is the same planner.


def diffusion_to_method(cfg: Mapping[str, Any], task: TaskSpec) -> Method:
    """Diffusion+T.O.: diffusion samples as the N initial particles, then CSVTO with J_V = 0."""
    from avo_core.diffusion.planning import load_initializers

    return Method("diffusion_to", initializers=dict(load_initializers(cfg, task)))


def diffusion_to_contact_method(cfg: Mapping[str, Any], task: TaskSpec) -> Method:
    """Diffusion+T.O.+Contact Cost: plus, in diffusion.contact_cost.subtasks, the distance of the
    last knot's regrasping fingertips to those of the diffusion samples (object frame)."""
    from avo_core.diffusion.planning import contact_cost_factory, load_initializers

    inits = load_initializers(cfg, task)
    ccfg = cfg["diffusion"]["contact_cost"]
    costs: dict[str, list[ExtraCostFactory]] = {}
    for sub in ccfg["subtasks"]:
        if sub not in inits:
            raise ValueError(
                f"diffusion.contact_cost.subtasks names '{sub}', which has no diffusion model "
                f"(diffusion.modes: {', '.join(inits)})"
            )
        costs[sub] = [contact_cost_factory(inits[sub], float(ccfg["weight"]))]
    return Method("diffusion_to_contact", extra_costs=costs, initializers=dict(inits))


def hybrid_method(cfg: Mapping[str, Any], task: TaskSpec) -> Method:
    """Hybrid: the diffusion initialisation plus AVO's J_V (every value mode's ensemble and weights)."""
    from avo_core.diffusion.planning import load_initializers

    avo = avo_method(cfg, task)
    return Method("hybrid", extra_costs=avo.extra_costs, initializers=dict(load_initializers(cfg, task)))


DIFFUSION_METHODS = {
    "diffusion_to": diffusion_to_method,
    "diffusion_to_contact": diffusion_to_contact_method,
    "hybrid": hybrid_method,
}
