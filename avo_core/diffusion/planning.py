"""The diffusion model in the planner: an initialiser and the contact cost (solver hooks).

- :class:`DiffusionInitializer` is the solver's ``Initializer``: at a sub-task's first solve it
  draws the N particles from the model conditioned on each problem's start state (and zeta),
  the noise from the planner's per-trial generators (reproducible per seed). The model gives
  the knot states and joint steps; the contact and pivot forces come from the problem's default
  particles (drawn first, as T.O. draws them). The particles are clamped to the problem's bounds.
  Sampling runs inside the solve, so its time counts in the planning time.
- :func:`contact_cost_factory` (Diffusion+T.O.+Contact Cost) is the planner's extra-cost factory:
  ``w * min_k sum_f |p_f(x_T) - p_f(sample k)|^2`` over the regrasping fingers f, tip centres at
  the last knot in the screwdriver's frame, against the initialiser's N samples of the same
  sub-task (the nearest one, so the solver's resampling of particles keeps every particle's
  target). Analytic gradient w.r.t. the last knot's joints and object angles.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from avo_core.diffusion.model import TrajectoryDiffusion
from avo_core.planner import ExtraCostFactory
from avo_core.solver.problem import TrajectoryProblem
from avo_core.task import ContactTrajectoryProblem


def _contact_problem(problem: TrajectoryProblem) -> ContactTrajectoryProblem:
    if not isinstance(problem, ContactTrajectoryProblem):
        raise TypeError(
            f"the diffusion initialiser plans contact-trajectory problems, got {type(problem).__name__}"
        )
    return problem


def start_yaw(problem: ContactTrajectoryProblem) -> Tensor:
    """zeta (B,): the yaw at the sub-task's start, read from the goal (goal yaw = zeta + offset)."""
    return problem.goal[:, 2] - float(problem.subtask.goal.yaw_offset)


# diffusers' DDIMScheduler timestep_spacing values.
SPACINGS = ("leading", "trailing", "linspace")


class DiffusionInitializer:
    """(problem, N, generators) -> particles (B, N, T, nv) from ``model``'s samples.

    After a call, ``last_tips`` (B, N, F, 3) holds the regrasping fingers' tip centres at the
    samples' last knot in the screwdriver's frame (F = 0 in a mode without regrasping fingers),
    for :func:`contact_cost_factory`; ``last_samples`` the raw knot states (B, N, T, 15).
    """

    def __init__(
        self,
        model: TrajectoryDiffusion,
        sampling_steps: int,
        clip: float | None = None,
        spacing: str = "leading",
    ) -> None:
        if int(sampling_steps) < 1:
            raise ValueError(f"diffusion.schedule.sampling_steps must be >= 1, got {sampling_steps}")
        if clip is not None and not float(clip) > 0.0:
            raise ValueError(f"diffusion.schedule.clip_sample_range must be > 0 or null, got {clip}")
        if spacing not in SPACINGS:
            raise ValueError(
                f"diffusion.schedule.timestep_spacing must be one of {', '.join(SPACINGS)}, got '{spacing}'"
            )
        self.model = model
        self.sampling_steps = int(sampling_steps)
        self.clip = None if clip is None else float(clip)
        self.spacing = spacing
        self.last_tips: Tensor | None = None
        self.last_samples: Tensor | None = None

    def sample(
        self, problem: ContactTrajectoryProblem, num_particles: int, generators: Sequence[torch.Generator]
    ) -> tuple[Tensor, Tensor]:
        """Raw samples of the problem: knot states (B, N, T, 15), joint steps (B, N, T, 12), solver dtype."""
        spec = self.model.spec
        if problem.horizon != spec.horizon:
            raise ValueError(
                f"diffusion model of '{spec.mode}' generates {spec.horizon} knots; "
                f"the problem has {problem.horizon} "
                f"(the initialiser serves a sub-task's first solve only)"
            )
        if len(generators) != problem.batch_size:
            raise ValueError(f"need one generator per problem ({problem.batch_size}), got {len(generators)}")
        flat = spec.horizon * spec.knot_dim
        noise = torch.stack(
            [
                torch.randn(num_particles, flat, generator=g, dtype=torch.float32, device=g.device)
                for g in generators
            ]
        ).to(self.model.x_mean.device)
        start = problem.start_state.to(self.model.x_mean)
        zeta = start_yaw(problem).to(start)[:, None] if spec.zeta_dim else None
        states, dq = self.model.sample(start, zeta, noise, self.sampling_steps, self.clip, self.spacing)
        return (
            states.to(device=problem.device, dtype=problem.dtype),
            dq.to(device=problem.device, dtype=problem.dtype),
        )

    def __call__(
        self, problem: TrajectoryProblem, num_particles: int, generators: Sequence[torch.Generator]
    ) -> Tensor:
        prob = _contact_problem(problem)
        x = prob.initial_particles(num_particles, generators)  # the forces (and the draws T.O. makes)
        states, dq = self.sample(prob, num_particles, generators)
        lay = prob.layout
        x[..., lay.state] = states
        x[..., lay.dq] = dq
        lo, hi = prob.bounds()
        x = x.clamp(lo[:, None], hi[:, None])
        self.last_samples = x[..., lay.state].clone()
        self.last_tips = regrasp_tips(prob, x[..., -1, lay.state])[0].detach()
        return x


def regrasp_tips(problem: ContactTrajectoryProblem, state: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Regrasping fingers' tip centres in the screwdriver frame for knot states (..., 15).

    -> p_obj (..., F, 3), tip Jacobians jac (..., F, 3, 12) (world, w.r.t. the planned joints),
    R (..., 3, 3) object-to-world, dR/de (..., 3, 3, 3), F = the mode's regrasping fingers.
    """
    lay = problem.layout
    pos, jac = problem.hand.planned_fingertips(state[..., lay.q])
    rows = torch.as_tensor(lay.regrasp, dtype=torch.long, device=state.device)
    pos, jac = pos.index_select(-2, rows), jac.index_select(-3, rows)
    euler = state[..., lay.o]
    r, dr = problem.screwdriver.rotation(euler)
    d = pos - problem.screwdriver.pivot
    p_obj = (d[..., None, :] @ r[..., None, :, :])[..., 0, :]  # R^T d per finger
    return p_obj, jac, r, dr


class ContactCost:
    """w * min_k sum_f |p_f(x_T) - targets[b, k, f]|^2: x (B, N, T, nv) -> (cost (B, N), grad)."""

    def __init__(
        self, problem: ContactTrajectoryProblem, initializer: DiffusionInitializer, weight: float
    ) -> None:
        self.problem = problem
        self.initializer = initializer
        self.weight = float(weight)

    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor]:
        targets = self.initializer.last_tips
        if targets is None:
            raise RuntimeError(
                "the diffusion contact cost needs the diffusion samples of the sub-task's first solve; "
                "use it together with the same method's DiffusionInitializer"
            )
        prob = self.problem
        lay = prob.layout
        b, n = x.shape[:2]
        if targets.shape[0] != b:
            raise ValueError(
                f"contact cost: {targets.shape[0]} trials of diffusion samples, the problem has {b}"
            )
        grad = torch.zeros_like(x)
        if targets.shape[-2] == 0:
            return x.new_zeros(b, n), grad
        p, jac, r, dr = regrasp_tips(prob, x[:, :, -1, lay.state])  # (B, N, F, 3), ...
        tgt = targets.to(x)
        diff = p[:, :, None] - tgt[:, None]  # (B, N, K, F, 3)
        sq = (diff**2).sum((-1, -2))  # (B, N, K)
        best, k = sq.min(-1)
        g = (
            2.0
            * self.weight
            * torch.gather(diff, 2, k[:, :, None, None, None].expand(-1, -1, 1, *diff.shape[-2:]))[:, :, 0]
        )  # d cost / d p_obj (B, N, F, 3)
        # p_obj = R^T (p - c): d/dq = R^T jac, d/de_m = dR[..., m]^T (p - c).
        g_world = (r[:, :, None] @ g[..., None])[..., 0]  # R g (B, N, F, 3)
        grad[:, :, -1, lay.q] = (g_world[..., None, :] @ jac)[..., 0, :].sum(-2)
        d = (r[:, :, None] @ p[..., None])[..., 0]  # R p_obj = p - c (B, N, F, 3)
        # sum_f sum_ij d_j dR_ji/de_m g_i
        grad[:, :, -1, lay.o] = torch.einsum("bnfj,bnjim,bnfi->bnm", d, dr, g)
        return self.weight * best, grad


def contact_cost_factory(initializer: DiffusionInitializer, weight: float) -> ExtraCostFactory:
    """(problem, planner step) -> ContactCost against ``initializer``'s latest samples."""
    if float(weight) < 0:
        raise ValueError(f"diffusion.contact_cost.weight must be >= 0, got {weight}")

    def factory(problem: ContactTrajectoryProblem, step: int) -> ContactCost:
        del step
        return ContactCost(problem, initializer, weight)

    return factory


def load_initializers(cfg: Mapping[str, Any], task: Any) -> dict[str, DiffusionInitializer]:
    """One initialiser per configured diffusion mode, its checkpoint checked against the task and config."""
    from avo_core.diffusion.model import load_checkpoint

    dcfg = cfg["diffusion"]
    out: dict[str, DiffusionInitializer] = {}
    for mode, mc in dcfg["modes"].items():
        if mode not in task.subtask_names:
            raise ValueError(
                f"diffusion.modes.{mode}: the task has no sub-task '{mode}' "
                f"(sub-tasks: {', '.join(task.subtask_names)})"
            )
        if not mc.get("checkpoint"):
            raise ValueError(
                f"diffusion.modes.{mode}.checkpoint is null: the diffusion methods need one per mode "
                f"({', '.join(dcfg['modes'])}); train one with "
                f"`avo train-diffusion --data DIR --mode {mode} --out FILE`"
            )
        model = load_checkpoint(
            mc["checkpoint"],
            expected_mode=mode,
            expected_horizon=int(task.subtask(mode).horizon),
            expected_state_dim=int(dcfg["state_dim"]),
            expected_action_dim=int(dcfg["action_dim"]),
            expected_zeta_dim=int(mc["zeta_dim"]),
        )
        sch = dcfg["schedule"]
        out[mode] = DiffusionInitializer(
            model, int(sch["sampling_steps"]), sch["clip_sample_range"], str(sch["timestep_spacing"])
        )
    return out
