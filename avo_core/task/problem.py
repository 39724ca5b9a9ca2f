"""The trajectory problem of one sub-task (one contact mode), as CSVTO solves it.

``ContactTrajectoryProblem`` implements ``avo_core.solver.problem.TrajectoryProblem``:
B problems (start states (B, 15), goals) x N particles, each particle a ``(T, nv)`` array of
knot vectors (layout in ``avo_core.task.constraints``). Rows of knot t depend on knots t-1
and t only; inequalities are returned as g <= 0 (the solver adds the slacks).

``make_problem`` builds one from a measured state; ``planner_state`` / ``split_state`` /
``full_joints`` / ``planned_joints`` convert between the hand's 16 joints + object Euler
angles and the 15-D planner state (12 planned joints, then roll, pitch, yaw).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from avo_core.objects.screwdriver import Screwdriver
from avo_core.robots import allegro
from avo_core.robots.allegro import PLANNED_JOINTS, HandModel
from avo_core.solver.problem import CompactLayout, Evaluation
from avo_core.solver.structured import sparsity_error
from avo_core.task.constraints import STATE_DIM, KnotLayout, ModeConstraints, finger_q, kernel_array
from avo_core.task.costs import trajectory_cost
from avo_core.task.spec import SubTask, TaskSpec

_FLOATS = (torch.float32, torch.float64)


def _check_tensor(x: Any, shape: Sequence[int | None], what: str, dtype: torch.dtype | None = None) -> Tensor:
    """Refuse anything but a float tensor of ``shape`` (None = any size) and, if given, ``dtype``."""
    expected = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if not isinstance(x, Tensor):
        raise ValueError(f"{what} must be a torch.Tensor of shape {expected}, got {type(x).__name__}")
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape, strict=True)):
        raise ValueError(f"{what} must have shape {expected}, got {tuple(x.shape)}")
    if x.dtype not in _FLOATS:
        raise ValueError(f"{what} must be float32 or float64, got {x.dtype}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{what} is {x.dtype}; this problem is {dtype}: convert with .to({dtype})")
    return x


def planned_joints(q: Tensor) -> Tensor:
    """The 12 planned joints (index, middle, thumb) of q (..., 16)."""
    if not isinstance(q, Tensor) or q.ndim < 1 or q.shape[-1] != allegro.N_JOINTS:
        raise ValueError(
            f"q must be a tensor of shape (..., 16), got {getattr(q, 'shape', type(q).__name__)}"
        )
    return q[..., list(PLANNED_JOINTS)]


def full_joints(q_planned: Tensor, ring_hold: Sequence[float] | Tensor) -> Tensor:
    """q_planned (..., 12) + the held ring joints (4,) -> q (..., 16) in joint_0.0..joint_15.0 order."""
    if not isinstance(q_planned, Tensor) or q_planned.ndim < 1 or q_planned.shape[-1] != len(PLANNED_JOINTS):
        raise ValueError(
            f"q_planned must be a tensor of shape (..., 12), "
            f"got {getattr(q_planned, 'shape', type(q_planned).__name__)}"
        )
    ring = torch.as_tensor(ring_hold, dtype=q_planned.dtype, device=q_planned.device)
    if ring.shape != (4,):
        raise ValueError(f"ring_hold must have 4 values, got {tuple(ring.shape)}")
    ring = ring.expand(*q_planned.shape[:-1], 4)
    return torch.cat([q_planned[..., :8], ring, q_planned[..., 8:]], dim=-1)


def planner_state(q: Tensor, euler: Tensor) -> Tensor:
    """Hand joints q (..., 16) and object XYZ Euler angles (..., 3) -> planner state (..., 15)."""
    if not isinstance(euler, Tensor) or euler.ndim < 1 or euler.shape[-1] != 3:
        raise ValueError(
            f"euler must be a tensor of shape (..., 3), got {getattr(euler, 'shape', type(euler))}"
        )
    return torch.cat([planned_joints(q), euler], dim=-1)


def perturbed_start_states(cfg: Mapping[str, Any], batch: int, seed: int) -> Tensor:
    """Planner states (batch, 15), float64, near the nominal grasp, for benchmarks and checks.

    Joints: the config's nominal grasp + 0.05 rad Gaussian noise; roll and pitch 0.02 rad
    Gaussian; yaw uniform in [0, 2 pi). All drawn from one generator seeded with ``seed``.
    """
    gen = torch.Generator().manual_seed(int(seed))
    nominal = torch.tensor(cfg["scene"]["hand"]["nominal_grasp"], dtype=torch.float64)
    q = nominal + 0.05 * torch.randn(batch, 16, generator=gen, dtype=torch.float64)
    tilt = 0.02 * torch.randn(batch, 2, generator=gen, dtype=torch.float64)
    yaw = 2 * math.pi * torch.rand(batch, 1, generator=gen, dtype=torch.float64)
    return planner_state(q, torch.cat([tilt, yaw], -1))


def split_state(s: Tensor, ring_hold: Sequence[float] | Tensor) -> tuple[Tensor, Tensor]:
    """Planner state (..., 15) -> hand joints q (..., 16) and object Euler angles (..., 3)."""
    if not isinstance(s, Tensor) or s.ndim < 1 or s.shape[-1] != STATE_DIM:
        raise ValueError(f"state must be a tensor of shape (..., 15), got {getattr(s, 'shape', type(s))}")
    return full_joints(s[..., :12], ring_hold), s[..., 12:15]


class ContactTrajectoryProblem:
    """One sub-task's trajectory problem for B start states (a ``TrajectoryProblem``).

    start_state: (B, 15) planner states (12 planned joints, roll, pitch, yaw), fixed data.
    goal:        (B, 3)  goal orientation o* (roll, pitch, yaw_0 + yaw_offset).
    """

    def __init__(
        self,
        task: TaskSpec,
        subtask: SubTask,
        start_state: Tensor,
        goal: Tensor,
        cfg: Mapping[str, Any],
        horizon: int,
        device: torch.device,
        dtype: torch.dtype,
    ) -> None:
        if set(task.fingers) != set(allegro.PLANNED_FINGERS):
            raise ValueError(
                f"{task.source}: the trajectory problem plans fingers {', '.join(allegro.PLANNED_FINGERS)}; "
                f"the task lists {', '.join(task.fingers)}"
            )
        if tuple(task.fingers) != allegro.PLANNED_FINGERS:
            raise ValueError(
                f"{task.source}: 'fingers' must be in joint order {list(allegro.PLANNED_FINGERS)}, "
                f"got {list(task.fingers)}"
            )
        self.task = task
        self.subtask = subtask
        self.mode = subtask.mode
        self.device = device
        self.dtype = dtype
        self.start_state = start_state
        self.goal = goal
        self.batch_size = int(start_state.shape[0])
        self.horizon = int(horizon)
        scene = cfg["scene"]
        self.hand = HandModel(cfg, device=device, dtype=dtype)
        self.screwdriver = Screwdriver(cfg, device=device, dtype=dtype)
        self.constraints = ModeConstraints(
            subtask.mode,
            task.constraints,
            self.hand,
            self.screwdriver,
            kp=float(scene["hand"]["kp"]),
            compiled=cfg["solver"]["evaluation"] == "compiled",
        )
        # The compiled rows split the knots over the linear algebra's threads, by its rule.
        # count 0 ("torch's thread count") is read here, not per evaluation: the solver runs torch
        # on one thread while its kernels split (csvto._torch_on_one_thread).
        threads = cfg["solver"]["linalg_threads"]
        self._threads = int(threads["count"]) or torch.get_num_threads()
        self._split_min = int(threads["min_particles"])
        self.layout: KnotLayout = self.constraints.layout
        self.knot_dim = self.layout.dim
        self.num_eq = self.constraints.num_eq
        self.num_ineq = self.constraints.num_ineq
        self.eq_names = self.constraints.eq_names
        self.ineq_names = self.constraints.ineq_names
        self.weights = subtask.costs
        self._tilt_limit = float(scene["screwdriver"]["tilt_joint_limit"])
        last = torch.zeros(self.horizon, dtype=torch.bool, device=device)
        last[-1] = True
        self._last = last
        # The rows of knot t read the previous knot's state part only (solver.problem): the solver
        # then takes just these columns of the prev blocks instead of scanning them for zeros.
        self.prev_columns = tuple(range(STATE_DIM))
        # The Jacobian entries each row family writes (solver.linalg: structured).
        self.sparsity = self.constraints.sparsity()
        # The compiled rows can write the Jacobian's declared entries only (evaluate_compact).
        self.compact_jacobians = self.constraints.compiled
        self._cost_weights: np.ndarray | None = None  # the compiled cost's weights

    # ---------------------------------------------------------------- protocol

    def evaluate(self, x: Tensor, jacobians: bool = True) -> Evaluation:
        """x (B, N, T, nv) -> cost, constraints and (optionally) their derivatives."""
        b, t, nv = self.batch_size, self.horizon, self.knot_dim
        _check_tensor(x, (b, None, t, nv), "x (B, N, T, nv)", self.dtype)
        n = x.shape[1]
        # Knots are evaluated knot-major (rows ordered t, b, n): the solver wants the Jacobian
        # blocks as (T, B*N, ...), and copies these permuted views contiguously.
        prev, cur, last = self._knots(x)
        kc = self.constraints.evaluate(prev, cur, last, jacobians=jacobians, workers=self._workers(b * n))

        def bnt(v: Tensor) -> Tensor:
            return _bnt(v, t, b, n)

        if self.constraints.compiled:
            cost, grad = self._compiled_cost(x)
        else:
            cost, grad = trajectory_cost(x, self.start_state, self.goal, self.weights, self.layout)
        if not jacobians:
            return Evaluation(
                cost=cost,
                cost_grad=None,
                eq=bnt(kc.eq),
                eq_jac_prev=None,
                eq_jac_cur=None,
                ineq=bnt(kc.ineq),
                ineq_jac_prev=None,
                ineq_jac_cur=None,
            )
        assert kc.eq_jac_prev is not None and kc.ineq_jac_prev is not None
        ejp = bnt(kc.eq_jac_prev)
        ijp = bnt(kc.ineq_jac_prev)
        ejp[:, :, 0] = 0.0  # knot 1's previous state is the fixed start state
        ijp[:, :, 0] = 0.0
        assert kc.eq_jac_cur is not None and kc.ineq_jac_cur is not None
        return Evaluation(
            cost=cost,
            cost_grad=grad,
            eq=bnt(kc.eq),
            eq_jac_prev=ejp,
            eq_jac_cur=bnt(kc.eq_jac_cur),
            ineq=bnt(kc.ineq),
            ineq_jac_prev=ijp,
            ineq_jac_cur=bnt(kc.ineq_jac_cur),
        )

    def evaluate_compact(
        self, x: Tensor, layout: CompactLayout, out: Tensor, check: bool = False
    ) -> Evaluation:
        """``evaluate`` with the Jacobian as its declared entries only (``solver.problem``'s
        optional ``evaluate_compact``): out (T, B*N, nnz) float64 receives them, knot-major,
        and is the Evaluation's jac_values. With check, an entry outside the layout raises
        SparsityError naming its family, knot and column."""
        b, t, nv = self.batch_size, self.horizon, self.knot_dim
        _check_tensor(x, (b, None, t, nv), "x (B, N, T, nv)", self.dtype)
        n = x.shape[1]
        prev, cur, last = self._knots(x)
        eq, ineq, bad = self.constraints.evaluate_compact(
            prev,
            cur,
            last,
            layout,
            out.view(t * b * n, -1),
            first=b * n,
            check=check,
            workers=self._workers(b * n),
        )
        if bad is not None:
            k, row, var, of_prev = bad
            j = k % (b * n)
            raise sparsity_error(
                (self.eq_names, self.ineq_names), self.num_eq, row, k // (b * n), of_prev, var, j // n, j % n
            )
        cost, grad = self._compiled_cost(x)
        return Evaluation(
            cost=cost,
            cost_grad=grad,
            eq=_bnt(eq, t, b, n),
            eq_jac_prev=None,
            eq_jac_cur=None,
            ineq=_bnt(ineq, t, b, n),
            ineq_jac_prev=None,
            ineq_jac_cur=None,
            jac_values=out,
        )

    def _knots(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The knots of x (B, N, T, nv), knot-major (rows ordered t, b, n): previous states
        (T*B*N, 15), knot vectors (T*B*N, nv) and the last-knot flags (T*B*N,)."""
        b, t, nv = self.batch_size, self.horizon, self.knot_dim
        n = x.shape[1]
        prev = torch.cat(
            [self.start_state[:, None, None, :].expand(b, n, 1, STATE_DIM), x[:, :, :-1, :STATE_DIM]], dim=2
        )
        last = self._last.expand(b, n, t)
        return (
            prev.permute(2, 0, 1, 3).reshape(-1, STATE_DIM),
            x.permute(2, 0, 1, 3).reshape(-1, nv),
            last.permute(2, 0, 1).reshape(-1),
        )

    def _workers(self, particles: int) -> int:
        """Threads the compiled rows split the knots over: the linear algebra's rule."""
        return self._threads if particles >= self._split_min else 1

    def _compiled_cost(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``trajectory_cost`` by ``avo_core.task.compiled`` (float64 inside)."""
        from avo_core.task import compiled

        w = self.weights
        if self._cost_weights is None:
            self._cost_weights = np.array(
                [w.goal_final, w.goal_running, w.upright, w.force, w.env_force, w.object_delta]
                + [w.tilt_delta, w.dq, w.state_to_final, w.scale],
                dtype=np.float64,
            )

        b, n = x.shape[:2]
        cost = torch.empty(b, n, dtype=torch.float64)
        grad = torch.empty(x.shape, dtype=torch.float64)
        kernel: Any = compiled.trajectory_cost  # a numba dispatcher
        kernel(
            kernel_array(x), kernel_array(self.start_state), kernel_array(self.goal), self._cost_weights,
            self.layout.forces.start,
            cost.numpy(), grad.numpy(),
        )  # fmt: skip
        return cost.to(self.dtype), grad.to(self.dtype)

    def bounds(self) -> tuple[Tensor, Tensor]:
        """Lower and upper bounds (B, T, nv): joints inside their limits by the margin, roll and
        pitch within the pivot's joint limit, |dq| <= dq_bound, |f| <= force_bound per component."""
        p = self.task.constraints
        lay = self.layout
        lo = torch.full((self.knot_dim,), -float("inf"), dtype=self.dtype, device=self.device)
        hi = torch.full((self.knot_dim,), float("inf"), dtype=self.dtype, device=self.device)
        idx = list(PLANNED_JOINTS)
        lo[lay.q] = self.hand.lower[idx] + p.joint_limit_margin
        hi[lay.q] = self.hand.upper[idx] - p.joint_limit_margin
        lo[12:14] = -self._tilt_limit
        hi[12:14] = self._tilt_limit
        lo[lay.dq] = -p.dq_bound
        hi[lay.dq] = p.dq_bound
        forces = slice(lay.forces.start, lay.dim)
        lo[forces] = -p.force_bound
        hi[forces] = p.force_bound
        shape = (self.batch_size, self.horizon, self.knot_dim)
        return lo.expand(shape).clone(), hi.expand(shape).clone()

    def initial_particles(self, num_particles: int, generators: Sequence[torch.Generator]) -> Tensor:
        """Default initialisation (B, N, T, nv), docs/FORMULATION.md section 5.

        dq ~ N(0, dq_std^2); joints integrate dq from the start state (kept inside the bounds,
        dq recomputed from the clamped joints); the object is held still; contact forces
        ~ force_std N(0, 1) times the finger's force_scale; the pivot force closes the object's
        force balance. generators[b] drives problem b.
        """
        b, t, nv = self.batch_size, self.horizon, self.knot_dim
        if len(generators) != b:
            raise ValueError(
                f"initial_particles needs one generator per problem ({b}), got {len(generators)}"
            )
        if num_particles < 1:
            raise ValueError(f"num_particles must be >= 1, got {num_particles}")
        lay = self.layout
        init = self.task.init
        nc = lay.num_contact
        dq = []
        fn = []
        for gen in generators:  # one draw per problem: reproducible per problem, independent of B
            dq.append(
                torch.randn(num_particles, t, 12, generator=gen, dtype=torch.float64, device=gen.device)
            )
            fn.append(
                torch.randn(num_particles, t, nc, 3, generator=gen, dtype=torch.float64, device=gen.device)
            )
        dqs = torch.stack(dq).to(device=self.device, dtype=self.dtype) * init.dq_std
        fns = torch.stack(fn).to(device=self.device, dtype=self.dtype)
        lo, hi = self.bounds()
        q0 = self.start_state[:, None, None, :12]
        q = (q0 + torch.cumsum(dqs, dim=2)).clamp(lo[:, None, :, lay.q], hi[:, None, :, lay.q])
        q_prev = torch.cat([q0.expand(b, num_particles, 1, 12), q[:, :, :-1]], dim=2)
        x = torch.zeros(b, num_particles, t, nv, dtype=self.dtype, device=self.device)
        x[..., lay.q] = q
        x[..., lay.o] = self.start_state[:, None, None, 12:15]
        x[..., lay.dq] = (q - q_prev).clamp(-self.task.constraints.dq_bound, self.task.constraints.dq_bound)
        if nc:
            scale = torch.tensor(
                [init.force_scale[self.mode.fingers[f]] for f in lay.contact],
                dtype=self.dtype,
                device=self.device,
            )
            f = init.force_std * fns * scale[:, None]
            x[..., lay.forces] = f.reshape(b, num_particles, t, 3 * nc)
            x[..., lay.env_force] = -(f.sum(-2) + self.constraints.gravity_force)
        return x.clamp(lo[:, None], hi[:, None])

    # ---------------------------------------------------------------- helpers

    def states(self, x: Tensor) -> Tensor:
        """Planner states s_1..s_T (B, N, T, 15) of particles x (B, N, T, nv)."""
        return x[..., self.layout.state]

    def joint_targets(self, x: Tensor) -> Tensor:
        """Commanded joint targets q_{t-1} + dq_{t-1} (B, N, T, 12) for the knots t = 1..T."""
        _check_tensor(x, (self.batch_size, None, self.horizon, self.knot_dim), "x (B, N, T, nv)", self.dtype)
        q_prev = torch.cat(
            [self.start_state[:, None, None, :12].expand(x.shape[0], x.shape[1], 1, 12), x[:, :, :-1, :12]],
            dim=2,
        )
        return q_prev + x[..., self.layout.dq]

    def finger_joints(self, finger: str) -> slice:
        """Slice of a planned finger's joints in the 12 planned joints / the knot's q."""
        return finger_q(self.mode.fingers.index(finger))


def _bnt(v: Tensor, t: int, b: int, n: int) -> Tensor:
    """(T*B*N, ...) knot-major -> a (B, N, T, ...) view."""
    u = v.view(t, b, n, *v.shape[1:])
    return u.permute(1, 2, 0, *range(3, u.dim()))


def make_problem(
    task: TaskSpec,
    subtask: str,
    start_state: Tensor,
    cfg: Mapping[str, Any],
    horizon: int | None = None,
    zeta: Tensor | None = None,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
    goal: Tensor | None = None,
) -> ContactTrajectoryProblem:
    """The problem of sub-task ``subtask`` from measured planner states.

    start_state: (B, 15) (12 planned joints, roll, pitch, yaw). horizon: knots T (default the
    sub-task's; the runner passes T, T-1, ..., 1 as steps execute). zeta: (B,) yaw at the
    start of the sub-task (default the start states' yaw): goal = (roll, pitch, zeta + yaw_offset)
    from the task file, unless ``goal`` (B, 3) gives the goal orientation explicitly.
    device/dtype default to start_state's.
    """
    sub = task.subtask(subtask)
    _check_tensor(start_state, (None, STATE_DIM), "start_state (B, 15)")
    dtype = start_state.dtype if dtype is None else dtype
    if dtype not in _FLOATS:
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    dev = torch.device(device) if device is not None else start_state.device
    start = start_state.to(device=dev, dtype=dtype)
    b = start.shape[0]
    if b < 1:
        raise ValueError("start_state (B, 15) must hold at least one state (B >= 1)")
    horizon = sub.horizon if horizon is None else horizon
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    if zeta is None:
        yaw0 = start[:, 14]
    else:
        _check_tensor(zeta, (b,), f"zeta (B,) with B = {b}")
        yaw0 = zeta.to(device=dev, dtype=dtype)
    if goal is None:
        g = sub.goal
        o_goal = torch.stack(
            [torch.full_like(yaw0, g.roll), torch.full_like(yaw0, g.pitch), yaw0 + g.yaw_offset], -1
        )
    else:
        _check_tensor(goal, (b, 3), f"goal (B, 3) with B = {b}")
        o_goal = goal.to(device=dev, dtype=dtype)
    return ContactTrajectoryProblem(task, sub, start, o_goal, cfg, horizon, dev, dtype)
