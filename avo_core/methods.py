"""The planning methods: what distinguishes T.O., AVO, Single VF and the diffusion baselines.

A :class:`Method` is extra cost terms and an initialiser per sub-task, passed to the one
planning loop (:class:`avo_core.planner.SubtaskPlanner`), offline and in the ROS planner alike.

Value-guided methods add J_V = alpha * mu + beta * sigma^2, summed over every knot of the plan,
to each sub-task that has a value function (``cfg["value"]["modes"]``: one per sub-task name),
as a :class:`avo_core.value.ValueCost` over an *evaluator* of the mode's ensemble statistics:

- ``avo``: the mode's whole ensemble (M members), alpha and beta of the mode;
- ``single_vf``: member ``value.single_vf.member`` of it (M = 1, so sigma^2 = 0) with beta
  ``value.single_vf.beta`` (0): a configuration, not another model.

:func:`value_terms` says which ensemble (mode, members) and weights a method needs; the
evaluators come from the checkpoints in this process by default (:func:`local_evaluators`), or
from the caller (the ROS planner passes the value service's). Either way the knot indices,
zeta and the weighted sum are :class:`~avo_core.value.ValueCost`'s.

Knot convention (:mod:`avo_core.data.dataset`): at planner step k of a sub-task, plan knot j
is the state the (k + j)-th action reaches, the value function's knot index k + j, so the
cost's ``knot_start`` is the planner step. zeta (turn) is the yaw at the sub-task's start,
read from the problem's goal (goal yaw = zeta + the sub-task's yaw offset).

Local checkpoints are loaded (and checked against the configured sizes) when the method is
built, so a missing, corrupt or mismatched file fails before any trial with its path.

The diffusion baselines (FORMULATION section 8) use the same hooks: an initialiser per
sub-task (the diffusion samples) and, for the contact-cost variant, an extra cost.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from avo_core.planner import ExtraCostFactory
from avo_core.solver.problem import Initializer
from avo_core.task import ContactTrajectoryProblem, KnotLayout, TaskSpec
from avo_core.value import (
    ValueCost,
    ValueEnsemble,
    ValueEvaluator,
    load_mode_ensembles,
    select_members,
)

STATE_COLUMNS = tuple(range(KnotLayout.state.start, KnotLayout.state.stop))


@dataclass
class Method:
    """What distinguishes T.O., AVO, Single VF, ...: extra cost terms and an initialiser per sub-task."""

    name: str
    extra_costs: Mapping[str, Sequence[ExtraCostFactory]] = field(default_factory=dict)
    initializers: Mapping[str, Initializer] = field(default_factory=dict)


@dataclass(frozen=True)
class ValueTerm:
    """The value term of one sub-task: the ensemble of ``mode`` (``members`` None: all of them,
    else that selection), J_V = alpha * mu + beta * sigma^2."""

    mode: str
    alpha: float
    beta: float
    zeta_dim: int
    members: tuple[int, ...] | None = None


# A value term -> the evaluator of its ensemble statistics (local ensemble, ROS service, ...).
EvaluatorSource = Callable[[ValueTerm], ValueEvaluator]

VALUE_METHOD_NAMES = ("avo", "single_vf")


def value_terms(name: str, cfg: Mapping[str, Any], task: TaskSpec) -> dict[str, ValueTerm]:
    """The value term of every sub-task of value method ``name`` (``avo`` or ``single_vf``)."""
    if name not in VALUE_METHOD_NAMES:
        raise ValueError(f"'{name}' is not a value method ({', '.join(VALUE_METHOD_NAMES)})")
    vcfg = cfg["value"]
    unknown = [m for m in vcfg["modes"] if m not in task.subtask_names]
    if unknown:
        raise ValueError(
            f"value.modes.{unknown[0]}: the task has no sub-task '{unknown[0]}' "
            f"(sub-tasks: {', '.join(task.subtask_names)})"
        )
    terms = {}
    for mode, mc in vcfg["modes"].items():
        alpha, beta, members = float(mc["alpha"]), float(mc["beta"]), None
        if name == "single_vf":
            member, size = int(vcfg["single_vf"]["member"]), int(vcfg["num_members"])
            if not 0 <= member < size:
                raise ValueError(
                    f"value.single_vf.member {member} is not a member of the ensembles: they have members "
                    f"0..{size - 1} (value.num_members {size}); set value.single_vf.member to one of them"
                )
            beta, members = float(vcfg["single_vf"]["beta"]), (member,)
        if alpha < 0 or beta < 0:
            raise ValueError(f"value cost weights must be >= 0, got alpha {alpha}, beta {beta} ({mode})")
        terms[mode] = ValueTerm(mode, alpha, beta, int(mc["zeta_dim"]), members)
    return terms


def value_cost_factory(
    evaluator: ValueEvaluator, alpha: float, beta: float, on_failure: Callable[[str], Any] | None = None
) -> ExtraCostFactory:
    """(problem, planner step) -> a ValueCost over the problem's knot states, one per solve."""
    alpha, beta = float(alpha), float(beta)
    if alpha < 0 or beta < 0:
        raise ValueError(f"value cost weights must be >= 0, got alpha {alpha}, beta {beta}")

    def factory(problem: ContactTrajectoryProblem, step: int) -> ValueCost:
        zeta = None
        if evaluator.zeta_dim:
            yaw0 = problem.goal[:, 2] - float(problem.subtask.goal.yaw_offset)
            zeta = yaw0.reshape(-1, 1).expand(-1, evaluator.zeta_dim)
        return ValueCost(
            evaluator,
            alpha,
            beta,
            zeta=zeta,
            knot_start=int(step),
            state_columns=STATE_COLUMNS,
            on_failure=on_failure,
        )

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
    return load_mode_ensembles(cfg, dtype=dtype)


def local_evaluators(cfg: Mapping[str, Any], task: TaskSpec) -> EvaluatorSource:
    """The checkpoints of every mode loaded here (now, so a bad file fails before any trial)."""
    ensembles = load_value_functions(cfg, task)

    def evaluator(term: ValueTerm) -> ValueEvaluator:
        ens = ensembles[term.mode]
        return ens if term.members is None else select_members(ens, term.members)

    return evaluator


def value_method(
    name: str,
    cfg: Mapping[str, Any],
    task: TaskSpec,
    evaluators: EvaluatorSource | None = None,
    on_failure: Callable[[str], Any] | None = None,
) -> Method:
    """Value method ``name``: J_V of :func:`value_terms` over ``evaluators`` (default: local)."""
    terms = value_terms(name, cfg, task)
    source = evaluators if evaluators is not None else local_evaluators(cfg, task)
    return Method(
        name,
        extra_costs={
            sub: [value_cost_factory(source(t), t.alpha, t.beta, on_failure)] for sub, t in terms.items()
        },
    )


def avo_method(
    cfg: Mapping[str, Any], task: TaskSpec, evaluators: EvaluatorSource | None = None, **kw: Any
) -> Method:
    """AVO: every mode's ensemble, J_V = alpha mu + beta sigma^2 with the mode's weights."""
    return value_method("avo", cfg, task, evaluators, **kw)


def single_vf_method(
    cfg: Mapping[str, Any], task: TaskSpec, evaluators: EvaluatorSource | None = None, **kw: Any
) -> Method:
    """Single VF: one member of each mode's ensemble (M = 1), beta = value.single_vf.beta."""
    return value_method("single_vf", cfg, task, evaluators, **kw)


def to_method(cfg: Mapping[str, Any], task: TaskSpec, evaluators: EvaluatorSource | None = None) -> Method:
    """T.O.: CSVTO with the task's costs only (J_V = 0), default particle initialisation."""
    return Method("to")


# ---------------------------------------------------------------- diffusion baselines
# The paper's Diffusion+T.O., Diffusion+T.O.+Contact Cost and Hybrid (FORMULATION section 8):
# every sub-task of diffusion.modes starts its particles from the mode's trajectory diffusion
# model (avo_core.diffusion.planning.DiffusionInitializer); the rest is the same planner.


def diffusion_to_method(
    cfg: Mapping[str, Any], task: TaskSpec, evaluators: EvaluatorSource | None = None
) -> Method:
    """Diffusion+T.O.: diffusion samples as the N initial particles, then CSVTO with J_V = 0."""
    from avo_core.diffusion.planning import load_initializers

    return Method("diffusion_to", initializers=dict(load_initializers(cfg, task)))


def diffusion_to_contact_method(
    cfg: Mapping[str, Any], task: TaskSpec, evaluators: EvaluatorSource | None = None
) -> Method:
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


def hybrid_method(
    cfg: Mapping[str, Any], task: TaskSpec, evaluators: EvaluatorSource | None = None, **kw: Any
) -> Method:
    """Hybrid: the diffusion initialisation plus AVO's J_V (every value mode's ensemble and weights)."""
    from avo_core.diffusion.planning import load_initializers

    avo = avo_method(cfg, task, evaluators, **kw)
    return Method("hybrid", extra_costs=avo.extra_costs, initializers=dict(load_initializers(cfg, task)))


# name -> builder(cfg, task, evaluators=None) -> Method. Methods with a value term take their
# evaluators from the caller when given (the ROS planner's value service), else load them here.
MethodBuilder = Callable[..., Method]
VALUE_METHODS: dict[str, MethodBuilder] = {"avo": avo_method, "single_vf": single_vf_method}
DIFFUSION_METHODS: dict[str, MethodBuilder] = {
    "diffusion_to": diffusion_to_method,
    "diffusion_to_contact": diffusion_to_contact_method,
    "hybrid": hybrid_method,
}
METHODS: dict[str, MethodBuilder] = {"to": to_method, **VALUE_METHODS, **DIFFUSION_METHODS}
# The methods with a value term (their J_V can come from the value service).
USES_VALUE = ("avo", "single_vf", "hybrid")


def method_names() -> list[str]:
    return sorted(METHODS)


def build_method(
    name: str,
    cfg: Mapping[str, Any],
    task: TaskSpec,
    evaluators: EvaluatorSource | None = None,
    **kw: Any,
) -> Method:
    """The method ``name`` of :data:`METHODS`; ValueError naming the known ones when there is none."""
    if name not in METHODS:
        raise ValueError(f"unknown method '{name}'; available: {', '.join(method_names())}")
    builder = METHODS[name]
    return builder(cfg, task, evaluators, **kw) if name in USES_VALUE else builder(cfg, task)
