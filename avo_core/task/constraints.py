"""The constraints of one contact mode at one knot, with their Jacobian blocks.

Knot layout (``KnotLayout``): knot t = 1..T holds

    v_t = [ q_t (12 planned joints), o_t (3, XYZ Euler), dq_{t-1} (12),
            f_{i,t-1} (3 per contact finger, world frame), f_e,t-1 (3, pivot force) ]

so that the rows of knot t use the previous state s_{t-1} = (q_{t-1}, o_{t-1}) (knot t-1,
or the fixed start state for t = 1) and v_t. The forces of knot t act in the quasi-static
equilibrium reached at s_t: the hand commanded to q_{t-1} + dq_{t-1} settles at q_t under
the contact forces. Regrasping fingers have no force variables; with no finger in contact
(pregrasp) there is no pivot force either and the object is held still.

Forces f_i are the fingers' forces on the object (pushing: -n.f > 0 with n the outward
normal), f_e the pivot's force on it (world frame), so the finger feels -f_i.

Rows per knot (the same at every knot; rows that do not apply at a knot are zero):
equalities  contact (sd = 0), rolling (2 tangential components of the relative contact
            displacement), force_balance and torque_balance (object, about the pivot,
            with gravity), cap_spin (the free cap takes no torque about its axis; only when
            another finger is in contact too, else the axial torque balance says it),
            joint_balance (J_c^T(-f) + K_p(q_{t-1} + dq_{t-1} - q_t) = 0), free_motion
            (q_t = q_{t-1} + dq_{t-1}), recontact (sd = 0, last knot only), object_still
            (no contact finger);
inequalities friction (k-sided pyramid on f in the contact frame), min_force, pivot_cone,
            index_region (cap finger within a radius of the cap centre; for a regrasping cap
            finger at the last knot only), avoid_contact (sd >= delta before the last knot),
            joint_limits (the commanded q_{t-1} + dq_{t-1} inside the joint limits),
            object_step (|o_t - o_{t-1}| <= max_object_step; only with a finger in contact
            and max_object_step set), link_clearance (spheres on the planned fingers' links
            keep a distance from the object) and finger_clearance (the same spheres and the
            tips of neighbouring fingers keep it from each other), with
            constraints.link_clearance on.

The contact point on the finger is p_c = p - r n (tip centre p, tip radius r, outward
object normal n) and its Jacobian J_c = J_v + r [n]x J_w (the finger's material point).
Everything below works on flattened knots: leading shape ``(M,)`` = B * N * T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from avo_core.objects.rotations import euler_to_matrix_and_axes, matrix_jacobian
from avo_core.objects.screwdriver import Screwdriver
from avo_core.robots.allegro import FINGERS as HAND_FINGERS
from avo_core.robots.allegro import PLANNED_JOINTS, HandModel
from avo_core.solver.banded import _run_split
from avo_core.solver.problem import CompactLayout, Sparsity
from avo_core.task.geometry import angular_displacement, cross, skew, tangent_frame
from avo_core.task.kinematics import FingerFrames, planned_frames
from avo_core.task.modes import ContactMode
from avo_core.task.spec import ConstraintParams, LinkClearance

STATE_DIM = 15
N_PLANNED = 12


@dataclass(frozen=True)
class KnotLayout:
    """Where each quantity sits in a knot vector of a given contact mode."""

    mode: ContactMode
    contact: tuple[int, ...]  # finger numbers (0 index, 1 middle, 2 thumb) in contact
    regrasp: tuple[int, ...]

    @classmethod
    def of(cls, mode: ContactMode) -> KnotLayout:
        c = tuple(i for i, b in enumerate(mode.bits) if b)
        r = tuple(i for i, b in enumerate(mode.bits) if not b)
        return cls(mode, c, r)

    q = slice(0, 12)
    o = slice(12, 15)
    state = slice(0, 15)
    dq = slice(15, 27)

    @property
    def num_contact(self) -> int:
        return len(self.contact)

    @property
    def has_pivot_force(self) -> bool:
        return bool(self.contact)

    def force(self, j: int) -> slice:
        """Slice of the j-th contact finger's force (j counts contact fingers only)."""
        return slice(27 + 3 * j, 30 + 3 * j)

    @property
    def forces(self) -> slice:
        return slice(27, 27 + 3 * self.num_contact)

    @property
    def env_force(self) -> slice:
        """Pivot force slice (empty when no finger is in contact)."""
        start = 27 + 3 * self.num_contact
        return slice(start, start + (3 if self.has_pivot_force else 0))

    @property
    def dim(self) -> int:
        return 27 + 3 * self.num_contact + (3 if self.has_pivot_force else 0)


def finger_q(f: int) -> slice:
    """Slice of finger f (0 index, 1 middle, 2 thumb) in the 12 planned joints."""
    return slice(4 * f, 4 * f + 4)


def kernel_array(t: Tensor) -> Any:
    """A tensor as the compiled kernels (``avo_core.task.compiled``) take it: a contiguous
    float64 numpy array, detached (a view when it is one already)."""
    return t.detach().to(torch.float64).contiguous().numpy()


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _mv(m: Tensor, v: Tensor) -> Tensor:
    """(..., i, j) @ (..., j) -> (..., i)."""
    return (m @ v[..., None])[..., 0]


def _vm(v: Tensor, m: Tensor) -> Tensor:
    """(..., i) @ (..., i, j) -> (..., j)."""
    return (v[..., None, :] @ m)[..., 0, :]


def _put_diag(dst: Tensor, row0: int, col0: int, blocks: Tensor) -> None:
    """Block-diagonal write in one copy: dst[:, row0 + h j : + h, col0 + w j : + w] = blocks[:, j].

    dst (M, rows, cols), blocks (M, n, h, w).
    """
    _, n, h, w = blocks.shape
    view = dst[:, row0 : row0 + n * h, col0 : col0 + n * w].unflatten(1, (n, h)).unflatten(3, (n, w))
    view.diagonal(dim1=1, dim2=3).copy_(blocks.permute(0, 2, 3, 1))


class _Fingers:
    """A set of fingers (numbers into the planned fingers, increasing): selection of their
    entries and the writes of their per-finger blocks to the columns of their joints
    (4 per finger, ``finger_q``), in one copy where those columns are one run."""

    def __init__(self, fingers: tuple[int, ...], total: int, device: torch.device) -> None:
        self.fingers = list(fingers)
        self.index = torch.tensor(self.fingers, dtype=torch.long, device=device)
        self.all = self.fingers == list(range(total))
        first = self.fingers[0] if self.fingers else 0
        self.run = self.fingers == list(range(first, first + len(self.fingers)))
        self.first = first

    def pick(self, t: Tensor) -> Tensor:
        """The set's entries of a per-finger tensor (M, fingers, ...) -> (M, n, ...)."""
        return t if self.all else t.index_select(1, self.index)

    def put_diag(self, dst: Tensor, row0: int, blocks: Tensor, col0: int = 0) -> None:
        """dst[:, row0 + h j : + h, col0 + finger_q(f_j)] = blocks[:, j]; blocks (M, n, h, 4)."""
        if self.run:
            _put_diag(dst, row0, col0 + 4 * self.first, blocks)
            return
        h = blocks.shape[2]
        for j, fi in enumerate(self.fingers):
            dst[:, row0 + h * j : row0 + h * (j + 1), col0 + 4 * fi : col0 + 4 * fi + 4] = blocks[:, j]

    def put_rows(self, dst: Tensor, rows: slice, blocks: Tensor, col0: int = 0) -> None:
        """dst[:, rows, col0 + finger_q(f_j)] = blocks[:, j] for every j; blocks (M, n, h, 4)."""
        if self.run:
            c = col0 + 4 * self.first
            dst[:, rows, c : c + 4 * len(self.fingers)].unflatten(-1, (-1, 4)).copy_(blocks.transpose(1, 2))
            return
        for j, fi in enumerate(self.fingers):
            dst[:, rows, col0 + 4 * fi : col0 + 4 * fi + 4] = blocks[:, j]


@dataclass
class KnotConstraints:
    """Constraint values (M, ne), (M, ni) and Jacobian blocks (M, rows, nv) w.r.t. v_{t-1}, v_t."""

    eq: Tensor
    ineq: Tensor
    eq_jac_prev: Tensor | None
    eq_jac_cur: Tensor | None
    ineq_jac_prev: Tensor | None
    ineq_jac_cur: Tensor | None


class ModeConstraints:
    """All constraint rows of one contact mode; see the module docstring for the families."""

    def __init__(
        self,
        mode: ContactMode,
        params: ConstraintParams,
        hand: HandModel,
        screwdriver: Screwdriver,
        kp: float,
        compiled: bool = False,
    ) -> None:
        if hand.dtype != screwdriver.dtype or hand.device != screwdriver.device:
            raise ValueError("hand and screwdriver models must share dtype and device")
        self.mode = mode
        self.layout = KnotLayout.of(mode)
        self.params = params
        self.hand = hand
        self.obj = screwdriver
        self.kp = float(kp)
        self.dtype = hand.dtype
        self.device = hand.device
        self.radius = hand.tip_radius
        lay = self.layout
        nc, nr = lay.num_contact, len(lay.regrasp)
        fingers = mode.fingers
        self.cap = None if params.cap_finger is None else fingers.index(params.cap_finger)
        self.cap_in_contact = self.cap is not None and self.cap in lay.contact
        # With the cap finger as the only contact, the axial torque balance already says it
        # exerts no torque about the axis: the cap_spin row would repeat it (a singular dC dC^T).
        self.cap_spin = self.cap_in_contact and nc > 1
        self.min_force = torch.tensor(
            [params.min_normal_force[fingers[f]] for f in lay.contact], dtype=self.dtype, device=self.device
        )

        k = params.pyramid_sides
        ang = torch.arange(k, dtype=self.dtype, device=self.device) * (2.0 * math.pi / k)
        self.facets = torch.stack([torch.cos(ang), torch.sin(ang)], -1)  # (k, 2)
        mu = screwdriver.friction  # scene.friction.fingertip_object: the simulator's mu too
        self.mu_facet = mu * math.cos(math.pi / k)
        self.mu_pivot = params.pivot_mu_factor * mu * math.cos(math.pi / k)
        mu_col = torch.full((k, 1), -self.mu_pivot, dtype=self.dtype, device=self.device)
        self.pivot_cone = torch.cat([self.facets, mu_col], -1)  # (k, 3): rows of the pivot pyramid
        g = params.gravity * screwdriver.mass  # the simulated object's mass (scene.screwdriver)
        self.gravity_force = torch.tensor([0.0, 0.0, -g], dtype=self.dtype, device=self.device)
        self.com = screwdriver.com
        self.cap_center = screwdriver.cap_center
        self.pivot = screwdriver.pivot

        # Constant blocks, made once: on the CPU the count of small tensor operations is what an
        # evaluation costs, so nothing that does not depend on the knots is rebuilt per call.
        self._eye3 = torch.eye(3, dtype=self.dtype, device=self.device)
        self._eye4 = torch.eye(4, dtype=self.dtype, device=self.device)
        self._kp_eye4 = self.kp * self._eye4
        self._neg_eye4 = -self._eye4
        self._contact_fingers = _Fingers(self.layout.contact, len(fingers), self.device)
        self._regrasp_fingers = _Fingers(self.layout.regrasp, len(fingers), self.device)

        lo, hi = hand.lower[_planned_index(hand)], hand.upper[_planned_index(hand)]
        self.q_mid = 0.5 * (lo + hi)
        self.q_half = 0.5 * (hi - lo)
        self._q_mid_contact = self._contact_fingers.pick(self.q_mid.view(1, 3, 4))[0]  # (nc, 4)
        self._q_half_sq_contact = self._contact_fingers.pick(self.q_half.view(1, 3, 4))[0] ** 2

        eq_names: list[str] = []
        eq_names += ["contact"] * nc + ["rolling"] * (2 * nc)
        if nc:
            eq_names += ["force_balance"] * 3 + ["torque_balance"] * 3
        if self.cap_spin:
            eq_names += ["cap_spin"]
        eq_names += ["joint_balance"] * (4 * nc) + ["free_motion"] * (4 * nr) + ["recontact"] * nr
        if not nc:
            eq_names += ["object_still"] * 3
        ineq_names: list[str] = ["friction"] * (k * nc) + ["min_force"] * nc
        if nc:
            ineq_names += ["pivot_cone"] * k
        if self.cap is not None:
            ineq_names += ["index_region"]
        ineq_names += ["avoid_contact"] * nr + ["joint_limits"] * (4 * nc)
        # The trust region's bound (rad per knot), or None: no object_step row in this mode.
        self.max_object_step = params.max_object_step if nc else None
        if self.max_object_step is not None:
            ineq_names += ["object_step"]
        self.links = (
            None if params.link_clearance is None else _LinkSpheres(params.link_clearance, hand, fingers)
        )
        if self.links is not None:
            ineq_names += ["link_clearance"] * self.links.num_object + [
                "finger_clearance"
            ] * self.links.num_pair
        self.eq_names = tuple(eq_names)
        self.ineq_names = tuple(ineq_names)
        # solver.evaluation: compiled -- the same rows from avo_core.task.compiled (CPU only).
        self.compiled = bool(compiled) and self.device.type == "cpu"
        self._tables: Any = None

    @property
    def num_eq(self) -> int:
        return len(self.eq_names)

    @property
    def num_ineq(self) -> int:
        return len(self.ineq_names)

    def sparsity(self) -> Sparsity:
        """The Jacobian entries each row may write (``avo_core.solver.problem.Sparsity``), declared
        per family in the row order of ``eq_names`` then ``ineq_names``; fixed for the mode.

        Columns: q of finger f (``finger_q``), o, dq of finger f, the forces of contact finger j,
        the pivot force. A family's rows read the previous knot through q_{t-1} and o_{t-1} only.
        """
        lay = self.layout
        nv = lay.dim
        rows: list[tuple[set[int], set[int]]] = []
        o = set(range(lay.o.start, lay.o.stop))

        def q(f: int) -> set[int]:
            return set(range(4 * f, 4 * f + 4))

        def dq(f: int) -> set[int]:
            return set(range(lay.dq.start + 4 * f, lay.dq.start + 4 * f + 4))

        def span(s: slice) -> set[int]:
            return set(range(s.start, s.stop))

        def add(count: int, cur: set[int], prev: set[int] | None = None) -> None:
            rows.extend((cur, prev or set()) for _ in range(count))

        ci, ri = lay.contact, lay.regrasp
        nc = len(ci)
        k = self.facets.shape[0]
        q_contact = set().union(*(q(f) for f in ci)) if nc else set()
        # equalities
        for f in ci:
            add(1, o | q(f))  # contact
        for f in ci:
            add(2, o | q(f), o | q(f))  # rolling
        if nc:
            add(3, span(lay.forces) | span(lay.env_force))  # force_balance
            add(3, o | span(lay.forces) | q_contact)  # torque_balance
        if self.cap_spin:
            assert self.cap is not None
            add(1, o | q(self.cap) | span(lay.force(ci.index(self.cap))))  # cap_spin
        for j, f in enumerate(ci):
            add(4, o | q(f) | dq(f) | span(lay.force(j)), q(f))  # joint_balance
        for f in ri:
            add(4, q(f) | dq(f), q(f))  # free_motion
        for f in ri:
            add(1, o | q(f))  # recontact
        if not nc:
            add(3, o, o)  # object_still
        # inequalities
        for j, f in enumerate(ci):
            add(k, o | q(f) | span(lay.force(j)))  # friction
        for j, f in enumerate(ci):
            add(1, o | q(f) | span(lay.force(j)))  # min_force
        if nc:
            add(k, span(lay.env_force))  # pivot_cone
        if self.cap is not None:
            add(1, o | q(self.cap))  # index_region
        for f in ri:
            add(1, o | q(f))  # avoid_contact
        for f in ci:  # joint_limits: one joint each, its dq_{t-1} and q_{t-1}
            for c in range(4):
                rows.append(({lay.dq.start + 4 * f + c}, {4 * f + c}))
        if self.max_object_step is not None:
            add(1, o, o)  # object_step
        if self.links is not None:
            for f in range(len(self.mode.fingers)):
                add(self.links.ns, o | q(f))  # link_clearance
            for pa, pb, ia, _, _ in self.links.pairs:
                cols = set().union(*(q(fi) for fi in (pa, pb) if fi is not None))
                add(int(ia.shape[0]), cols)  # finger_clearance
        assert len(rows) == self.num_eq + self.num_ineq, (len(rows), self.num_eq, self.num_ineq)
        cur = torch.zeros(len(rows), nv, dtype=torch.bool)
        prev = torch.zeros(len(rows), nv, dtype=torch.bool)
        for r, (cur_cols, prev_cols) in enumerate(rows):
            cur[r, sorted(cur_cols)] = True
            if prev_cols:
                prev[r, sorted(prev_cols)] = True
        return Sparsity(cur=cur.to(self.device), prev=prev.to(self.device))

    def evaluate(
        self, prev: Tensor, cur: Tensor, last: Tensor, jacobians: bool = True, workers: int = 1
    ) -> KnotConstraints:
        """Rows of knots with previous state ``prev`` (M, 15) and knot vector ``cur`` (M, nv).

        ``last`` (M,) bool marks knots t = T (re-contact instead of avoid-contact). ``workers``:
        threads the compiled rows split the knots over (the torch path ignores it).
        """
        if self.compiled:
            return self._evaluate_compiled(prev, cur, last, jacobians, workers)
        lay = self.layout
        nv = lay.dim
        m = cur.shape[0]
        dt, dev = self.dtype, self.device
        nc, nr = lay.num_contact, len(lay.regrasp)
        r = self.radius
        q, o, dq = cur[:, lay.q], cur[:, lay.o], cur[:, lay.dq]
        q_prev, o_prev = prev[:, :12], prev[:, 12:15]
        lastf = last.to(dt)

        ff = self.hand.finger_frames(self.hand.full_joints(q))  # all four fingers, world frame
        fr = planned_frames(ff)  # tip (M, 3, 3), axis/col (M, 3, 4, 3)
        rot, axes = euler_to_matrix_and_axes(o)  # (M, 3, 3) each
        drot = matrix_jacobian(rot, axes)  # (M, 3, 3, 3 angle)
        sc = self.obj.sphere_contact_world(fr.tip, o[:, None, :], r, frame=(rot[:, None], axes[:, None]))
        n_all = sc.normal  # (M, 3, 3)
        sd_all = sc.dist  # (M, 3)
        assert sc.ddist_de is not None and sc.dnormal_de is not None
        dn_dq_all = sc.dnormal_dp @ fr.col.transpose(-1, -2)  # (M, 3 finger, 3, 4)
        dsd_dq_all = _vm(n_all, fr.col.transpose(-1, -2))  # (M, 3, 4)

        eq = torch.zeros(m, self.num_eq, dtype=dt, device=dev)
        ineq = torch.zeros(m, self.num_ineq, dtype=dt, device=dev)
        if jacobians:
            ejc = torch.zeros(m, self.num_eq, nv, dtype=dt, device=dev)
            ejp = torch.zeros(m, self.num_eq, nv, dtype=dt, device=dev)
            ijc = torch.zeros(m, self.num_ineq, nv, dtype=dt, device=dev)
            ijp = torch.zeros(m, self.num_ineq, nv, dtype=dt, device=dev)
        row = 0
        irow = 0
        O = lay.o
        contact = self._contact_fingers

        if nc:
            ci = list(lay.contact)
            pick = contact.pick
            n = pick(n_all)  # (M, nc, 3)
            p = pick(fr.tip)
            axis = pick(fr.axis)  # (M, nc, 4, 3)
            col = pick(fr.col)
            fr_c = FingerFrames(tip=p, axis=axis, col=col)  # the contact fingers only
            dn_dq = pick(dn_dq_all)  # (M, nc, 3, 4)
            dn_do = pick(sc.dnormal_de)  # (M, nc, 3, 3)
            pc = p - r * n  # contact point on the finger
            rel = pc - self.pivot
            dpc_dq = col.transpose(-1, -2) - r * dn_dq  # (M, nc, 3, 4)
            dpc_do = -r * dn_do
            f = cur[:, lay.forces].unflatten(-1, (nc, 3))  # (M, nc, 3)
            fe = cur[:, lay.env_force]

            # 1. contact
            eq[:, row : row + nc] = pick(sd_all)
            if jacobians:
                ejc[:, row : row + nc, O] = pick(sc.ddist_de)
                contact.put_diag(ejc, row, pick(dsd_dq_all)[:, :, None])
            row += nc

            # 2. rolling: tangential part of J_c (q_t - q_{t-1}) - omega x (p_c - p_pivot)
            omega, dom_prev, dom_cur = angular_displacement(o_prev, o)
            axis_obj = rot[..., :, 2]  # screwdriver axis in the world (M, 3)
            daxis = drot[..., :, 2, :]  # (M, 3, 3 angle)
            om = omega[:, None, :].expand(m, nc, 3).clone()
            dom_c = dom_cur[:, None].expand(m, nc, 3, 3).clone()
            dom_p = dom_prev[:, None].expand(m, nc, 3, 3).clone()
            if self.cap is not None and self.cap_in_contact:
                # The cap spins freely: it follows the handle's tilt but not its turn about the axis.
                j = ci.index(self.cap)
                s_ax = _dot(omega, axis_obj)
                proj = self._eye3 - axis_obj[:, :, None] * axis_obj[:, None, :]
                om[:, j] = omega - s_ax[:, None] * axis_obj
                corr = s_ax[:, None, None] * daxis + axis_obj[:, :, None] * _vm(omega, daxis)[:, None, :]
                dom_c[:, j] = proj @ dom_cur - corr
                dom_p[:, j] = proj @ dom_prev
            qf = pick(q.unflatten(-1, (3, 4)))  # (M, nc, 4)
            qpf = pick(q_prev.unflatten(-1, (3, 4)))
            delta = qf - qpf
            w = _vm(delta, axis)  # (M, nc, 3) = J_w delta
            # The cross products of this section and of 3a-3c, in a few batched calls (each is
            # elementwise, so batching leaves every bit as it was; their count is what costs).
            if jacobians:
                hd, gd = fr_c.hessian_times(delta)  # (M, nc, 4, 3)
                dn_k = dn_dq.transpose(-1, -2)  # (M, nc, 4 joint, 3)
                dn_l = dn_do.transpose(-1, -2)  # (M, nc, 3 angle, 3)
                # n x [w, a_k + gd_k, a_k, f]
                nx = cross(n[:, :, None], torch.cat([w[:, :, None], axis + gd, axis, f[:, :, None]], -2))
                # om x [rel, d pc / d q_k, d pc / d o_l]
                omx = cross(
                    om[:, :, None],
                    torch.cat([rel[:, :, None], dpc_dq.transpose(-1, -2), dpc_do.transpose(-1, -2)], -2),
                )
                # [dn_k, dn_l] x w, [dn_k, dn_l, rel] x f
                dnx = cross(
                    torch.cat([dn_k, dn_l, dn_k, dn_l, rel[:, :, None]], -2),
                    torch.cat([w[:, :, None].expand(m, nc, 7, 3), f[:, :, None].expand(m, nc, 8, 3)], -2),
                )
                # [d om / d o_l (cur), d om / d o_l (prev)] x rel
                domx = cross(
                    torch.cat([dom_c.transpose(-1, -2), dom_p.transpose(-1, -2)], -2), rel[:, :, None]
                )
                n_x_w, nxf, om_x_rel = nx[:, :, 0], nx[:, :, 9], omx[:, :, 0]
                rel_x_f = dnx[:, :, 14].contiguous()
            else:
                nx = cross(n[:, :, None], torch.stack([w, f], -2))
                n_x_w, nxf = nx[:, :, 0], nx[:, :, 1]
                om_x_rel = cross(om, rel)
                rel_x_f = cross(rel, f)
            u = _vm(delta, col) + r * n_x_w - om_x_rel
            t1, t2, dt1, dt2 = tangent_frame(n)
            eq[:, row : row + 2 * nc] = torch.stack([_dot(t1, u), _dot(t2, u)], -1).reshape(m, 2 * nc)
            if jacobians:
                # du/dq_k = c_k + sum_j H[k,j] d_j + r (dn_k x w + n x (a_k + sum_j G[k,j] d_j)) - om x dpc_k
                du_dq = (
                    col + hd + r * (dnx[:, :, 0:4] + nx[:, :, 1:5]) - omx[:, :, 1:5]
                )  # (M, nc, 4, 3) rows = joint
                du_dqp = -(col + r * nx[:, :, 5:9])
                du_do = r * dnx[:, :, 4:7] - domx[:, :, 0:3] - omx[:, :, 5:8]  # (M, nc, 3 angle, 3)
                du_dop = -domx[:, :, 3:6]
                tm = torch.stack([t1, t2], -2)  # (M, nc, 2, 3)
                gn = torch.stack([_vm(u, dt1), _vm(u, dt2)], -2)  # (M, nc, 2, 3): d(t_b . u)/dn via t_b
                r_q = tm @ du_dq.transpose(-1, -2) + gn @ dn_dq  # (M, nc, 2, 4)
                r_qp = tm @ du_dqp.transpose(-1, -2)
                r_o = tm @ du_do.transpose(-1, -2) + gn @ dn_do  # (M, nc, 2, 3)
                r_op = tm @ du_dop.transpose(-1, -2)
                ejc[:, row : row + 2 * nc, O] = r_o.reshape(m, 2 * nc, 3)
                ejp[:, row : row + 2 * nc, O] = r_op.reshape(m, 2 * nc, 3)
                contact.put_diag(ejc, row, r_q)
                contact.put_diag(ejp, row, r_qp)
            row += 2 * nc

            # 3a. object force and torque balance (about the pivot, gravity at the centre of mass)
            com_w = _mv(rot, self.com)
            eq[:, row : row + 3] = f.sum(1) + fe + self.gravity_force
            torque = rel_x_f.sum(1) + cross(com_w, self.gravity_force)
            eq[:, row + 3 : row + 6] = torque
            if jacobians:
                eye = self._eye3
                ejc[:, row : row + 3, lay.env_force] = eye
                skew_f, skew_rel = skew(torch.stack([f, rel])).unbind(0)  # (M, nc, 3, 3) each
                dt_do = -(skew_f @ dpc_do).sum(1)  # (M, 3, 3)
                dcom = (drot * self.com[:, None]).sum(-2)  # (M, 3, 3 angle): dR_l com
                dt_do = dt_do - cross(self.gravity_force, dcom.transpose(-1, -2)).transpose(-1, -2)
                ejc[:, row + 3 : row + 6, O] = dt_do
                fcols = lay.forces
                ejc[:, row : row + 3, fcols].unflatten(-1, (nc, 3)).copy_(eye[:, None])
                ejc[:, row + 3 : row + 6, fcols].unflatten(-1, (nc, 3)).copy_(skew_rel.transpose(1, 2))
                contact.put_rows(ejc, slice(row + 3, row + 6), -skew_f @ dpc_dq)
            row += 6

            # 3b. the free-spinning cap takes no torque about the screwdriver axis
            if self.cap is not None and self.cap_spin:
                j = ci.index(self.cap)
                fx = rel_x_f[:, j]
                eq[:, row] = _dot(axis_obj, fx)
                if jacobians:
                    # [f_j x axis (d/d rel), axis x rel_j]
                    fa, ax_rel = cross(torch.stack([f[:, j], axis_obj]), torch.stack([axis_obj, rel[:, j]]))
                    ejc[:, row, lay.force(j)] = ax_rel
                    ejc[:, row, finger_q(self.cap)] = _vm(fa, dpc_dq[:, j])
                    ejc[:, row, O] = _vm(fa, dpc_do[:, j]) + _vm(fx, daxis)
                row += 1

            # 3c. joint impedance balance: -J_c^T f + K_p (q_{t-1} + dq - q_t) = 0
            dqf = pick(dq.unflatten(-1, (3, 4)))
            jtf = _mv(col, f) - r * _mv(axis, nxf)  # (M, nc, 4)
            eq[:, row : row + 4 * nc] = (-jtf + self.kp * (qpf + dqf - qf)).reshape(m, 4 * nc)
            if jacobians:
                # d jtf_k / d q_m = H[m,k].f - r (G[m,k].(n x f) + a_k.(dn_m x f))
                dnm_x_f = dnx[:, :, 7:11]  # (M, nc, 4 m, 3)
                hf, gg = fr_c.hessian_dot(f, nxf)
                djtf_dq = hf - r * gg - r * (dnm_x_f @ axis.transpose(-1, -2))  # (M, nc, 4 m, 4 k)
                dnl_x_f = dnx[:, :, 11:14]  # (M, nc, 3 l, 3)
                djtf_do = -r * (axis @ dnl_x_f.transpose(-1, -2))  # (M, nc, 4 k, 3 l)
                djtf_df = col + r * nx[:, :, 5:9]  # (M, nc, 4 k, 3): c_k - r a_k x n
                kp_eye = self._kp_eye4.expand(m, nc, 4, 4)
                contact.put_diag(ejc, row, -djtf_dq.transpose(-1, -2) - self._kp_eye4)
                ejc[:, row : row + 4 * nc, O] = (-djtf_do).reshape(m, 4 * nc, 3)
                _put_diag(ejc, row, lay.forces.start, -djtf_df)
                contact.put_diag(ejc, row, kp_eye, col0=lay.dq.start)
                contact.put_diag(ejp, row, kp_eye)
            row += 4 * nc

            # 4. friction pyramid on f in the contact frame (t1, t2, n); minimum normal force.
            # f acts on the object and pushes into it: its normal component is -n.f >= 0.
            k = self.facets.shape[0]
            ft1, ft2, fn = _dot(t1, f), _dot(t2, f), -_dot(n, f)  # (M, nc)
            fric = ft1[..., None] * self.facets[:, 0] + ft2[..., None] * self.facets[:, 1]
            fric = fric - self.mu_facet * fn[..., None]  # (M, nc, k)
            ineq[:, irow : irow + k * nc] = fric.reshape(m, k * nc)
            ineq[:, irow + k * nc : irow + (k + 1) * nc] = self.min_force - fn
            if jacobians:
                d1 = self.facets[:, 0][:, None]  # (k, 1)
                d2 = self.facets[:, 1][:, None]
                # d/df: d1 t1 + d2 t2 + mu n ; d/dn: d1 dt1^T f + d2 dt2^T f + mu f
                g1 = _vm(f, dt1)  # (M, nc, 3) = dt1^T f
                g2 = _vm(f, dt2)
                df = (
                    d1 * t1[:, :, None] + d2 * t2[:, :, None] + self.mu_facet * n[:, :, None]
                )  # (M, nc, k, 3)
                dn = d1 * g1[:, :, None] + d2 * g2[:, :, None] + self.mu_facet * f[:, :, None]
                _put_diag(ijc, irow, lay.forces.start, df)
                contact.put_diag(ijc, irow, dn @ dn_dq)
                ijc[:, irow : irow + k * nc, O] = (dn @ dn_do).reshape(m, k * nc, 3)
                mr = irow + k * nc  # the min_force rows, one per finger
                _put_diag(ijc, mr, lay.forces.start, n[:, :, None])
                contact.put_diag(ijc, mr, _vm(f, dn_dq)[:, :, None])
                ijc[:, mr : mr + nc, O] = _vm(f, dn_do)
            irow += (k + 1) * nc

            # 3d. pivot force cone: |f_e tangential| <= (mu/2) f_e,z (pyramid, world z up)
            piv = fe[:, 0:1] * self.facets[:, 0] + fe[:, 1:2] * self.facets[:, 1] - self.mu_pivot * fe[:, 2:3]
            ineq[:, irow : irow + k] = piv
            if jacobians:
                ijc[:, irow : irow + k, lay.env_force] = self.pivot_cone
            irow += k

        # 5. cap region: the cap finger's contact point within a radius of the cap's top centre
        if self.cap is not None:
            cf = self.cap
            n_c = n_all[:, cf]
            pc_c = fr.tip[:, cf] - r * n_c
            top = self.pivot + _mv(rot, self.cap_center)
            e = pc_c - top
            val = _dot(e, e) - self.params.cap_region_radius**2
            mask = None if self.cap_in_contact else lastf
            ineq[:, irow] = val if mask is None else val * mask
            if jacobians:
                dpc_q = fr.col[:, cf].transpose(-1, -2) - r * dn_dq_all[:, cf]  # (M, 3, 4)
                dpc_o = -r * sc.dnormal_de[:, cf] - (drot * self.cap_center[:, None]).sum(-2)
                jq = 2.0 * _vm(e, dpc_q)
                jo = 2.0 * _vm(e, dpc_o)
                if mask is not None:
                    jq, jo = jq * mask[:, None], jo * mask[:, None]
                ijc[:, irow, finger_q(cf)] = jq
                ijc[:, irow, O] = jo
            irow += 1

        # 6-8. regrasping fingers: free motion, avoid contact before T, re-contact at T
        if nr:
            rf = self._regrasp_fingers
            qr, qpr, dqr = (rf.pick(v.unflatten(-1, (3, 4))) for v in (q, q_prev, dq))  # (M, nr, 4)
            eq[:, row : row + 4 * nr] = (qr - qpr - dqr).reshape(m, 4 * nr)
            sd_r = rf.pick(sd_all)  # (M, nr)
            rc = row + 4 * nr
            eq[:, rc : rc + nr] = sd_r * lastf[:, None]
            ineq[:, irow : irow + nr] = (self.params.avoid_contact_distance - sd_r) * (1.0 - lastf[:, None])
            if jacobians:
                eye, neg = self._eye4.expand(m, nr, 4, 4), self._neg_eye4.expand(m, nr, 4, 4)
                rf.put_diag(ejc, row, eye)
                rf.put_diag(ejc, row, neg, col0=lay.dq.start)
                rf.put_diag(ejp, row, neg)
                on, off = lastf[:, None, None], 1.0 - lastf[:, None, None]
                dsd_dq_r, dsd_do_r = rf.pick(dsd_dq_all), rf.pick(sc.ddist_de)  # (M, nr, 4), (M, nr, 3)
                rf.put_diag(ejc, rc, (dsd_dq_r * on)[:, :, None])
                ejc[:, rc : rc + nr, O] = dsd_do_r * on
                rf.put_diag(ijc, irow, (-dsd_dq_r * off)[:, :, None])
                ijc[:, irow : irow + nr, O] = -dsd_do_r * off
            row += 5 * nr
            irow += nr

        # no finger in contact: the object stays where it is
        if not nc:
            eq[:, row : row + 3] = o - o_prev
            if jacobians:
                eye = torch.eye(3, dtype=dt, device=dev)
                ejc[:, row : row + 3, O] = eye
                ejp[:, row : row + 3, O] = -eye
            row += 3

        # joint limits on the commanded target q_{t-1} + dq_{t-1} of contact fingers
        if nc:
            e = qpf + dqf - self._q_mid_contact  # (M, nc, 4)
            ineq[:, irow : irow + 4 * nc] = (e * e - self._q_half_sq_contact).reshape(m, 4 * nc)
            if jacobians:
                d = torch.diag_embed(2.0 * e)
                contact.put_diag(ijc, irow, d, col0=lay.dq.start)
                contact.put_diag(ijp, irow, d)
            irow += 4 * nc

        # the object turns by at most max_object_step (rad, Euler-vector norm) per knot
        if self.max_object_step is not None:
            step = o - o_prev
            ineq[:, irow] = _dot(step, step) - self.max_object_step**2
            if jacobians:
                ijc[:, irow, O] = 2.0 * step
                ijp[:, irow, O] = -2.0 * step
            irow += 1

        if self.links is not None:
            irow = self.links.rows(ineq, ijc if jacobians else None, irow, ff, o, (rot, axes), self.obj, O)

        assert row == self.num_eq and irow == self.num_ineq, (row, irow)
        if not jacobians:
            return KnotConstraints(eq, ineq, None, None, None, None)
        return KnotConstraints(eq, ineq, ejp, ejc, ijp, ijc)

    def _evaluate_compiled(
        self, prev: Tensor, cur: Tensor, last: Tensor, jacobians: bool, workers: int
    ) -> KnotConstraints:
        """``evaluate`` by ``avo_core.task.compiled``: float64 arithmetic into zeroed float64
        tensors (one compiled signature), cast to the model's dtype."""
        from avo_core.task import compiled

        if self._tables is None:
            self._tables = compiled.tables_of(self)
        m, nv = cur.shape[0], self.layout.dim
        ne, ni = self.num_eq, self.num_ineq

        def zeros(*shape: int) -> Tensor:
            return torch.zeros(*shape, dtype=torch.float64)

        eq, ineq = zeros(m, ne), zeros(m, ni)
        blocks = [zeros(m, r, nv) if jacobians else zeros(m, 0, 0) for r in (ne, ne, ni, ni)]
        self._run_compiled(prev, cur, last, jacobians, (eq, ineq, *blocks), _DENSE, workers)
        if self.dtype != torch.float64:
            eq, ineq = eq.to(self.dtype), ineq.to(self.dtype)
            blocks = [b.to(self.dtype) for b in blocks]
        if not jacobians:
            return KnotConstraints(eq, ineq, None, None, None, None)
        ejc, ejp, ijc, ijp = blocks
        return KnotConstraints(eq, ineq, ejp, ejc, ijp, ijc)

    def evaluate_compact(
        self,
        prev: Tensor,
        cur: Tensor,
        last: Tensor,
        layout: CompactLayout,
        out: Tensor,
        first: int,
        check: bool,
        workers: int = 1,
    ) -> tuple[Tensor, Tensor, tuple[int, int, int, bool] | None]:
        """``evaluate`` with the Jacobian as the declared entries only (compiled rows only).

        out (M, nnz) float64, contiguous: receives each knot's entries in ``layout``'s order
        (``solver.problem.CompactLayout``); the previous-knot entries of the first ``first``
        knots are 0 (their previous state is data). Returns eq (M, ne), ineq (M, ni) in the
        model's dtype and, with ``check``, the first entry written outside the layout as
        (knot, row, variable, of the previous knot), else None.
        """
        if not self.compiled:
            raise ValueError("evaluate_compact needs the compiled rows (solver.evaluation: compiled)")
        m = cur.shape[0]
        if tuple(out.shape) != (m, layout.col.size) or out.dtype != torch.float64 or not out.is_contiguous():
            raise ValueError(
                f"evaluate_compact: out must be a contiguous float64 ({m}, {layout.col.size}) tensor, "
                f"got {out.dtype} {tuple(out.shape)}"
            )
        eq = torch.zeros(m, self.num_eq, dtype=torch.float64)
        ineq = torch.zeros(m, self.num_ineq, dtype=torch.float64)
        outside = np.full(4, -1, dtype=np.int64)
        compact = (out.numpy(), layout.ptr, layout.col, layout.cols, int(first), bool(check), outside)
        self._run_compiled(prev, cur, last, True, (eq, ineq, *_NO_BLOCKS), compact, workers)
        if self.dtype != torch.float64:
            out.copy_(out.to(self.dtype))  # the values a model of this dtype gives
            eq, ineq = eq.to(self.dtype), ineq.to(self.dtype)
        bad = (
            None if outside[0] < 0 else (int(outside[0]), int(outside[1]), int(outside[2]), bool(outside[3]))
        )
        return eq, ineq, bad

    def _run_compiled(
        self,
        prev: Tensor,
        cur: Tensor,
        last: Tensor,
        jacobians: bool,
        outs: tuple[Tensor, ...],
        compact: tuple[Any, ...],
        workers: int,
    ) -> None:
        """``compiled.evaluate`` over the knots, split over ``workers`` threads (the kernel
        releases the GIL); checks the row counts against the mode's."""
        from avo_core.task import compiled

        if self._tables is None:
            self._tables = compiled.tables_of(self)
        m = cur.shape[0]
        kernel: Any = compiled.evaluate  # a numba dispatcher
        flags = last.detach().to(torch.bool).contiguous().numpy()
        args = (kernel_array(prev), kernel_array(cur), flags, self._tables, jacobians)
        arrays = tuple(o.numpy() for o in outs)
        # Each thread records into its own copy of the outside-the-layout marker; the first is kept.
        marks = [] if compact is _DENSE else [compact[-1]]
        counts: list[tuple[int, int]] = []

        def run(sl: slice) -> None:
            extra = compact
            if marks:
                own = np.full(4, -1, dtype=np.int64)
                extra = (*compact[:-1], own)
                marks.append(own)
            counts.append(kernel(*args, *arrays, sl.start, sl.stop, *extra))

        _run_split(run, m, max(1, int(workers)))
        if marks:
            hits = [mk for mk in marks[1:] if mk[0] >= 0]
            if hits:
                marks[0][:] = min(hits, key=lambda mk: int(mk[0]))
        rows = max(counts) if m else (self.num_eq, self.num_ineq)
        assert tuple(rows) == (self.num_eq, self.num_ineq), (rows, self.num_eq, self.num_ineq)


# The compact arguments of ``compiled.evaluate`` for a dense call, and the dense blocks of a
# compact one (never indexed).
_DENSE: tuple[Any, ...] = (
    np.zeros((0, 0)), np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
    0, False, np.full(4, -1, dtype=np.int64),
)  # fmt: skip
_NO_BLOCKS = tuple(torch.zeros(1, 0, 0, dtype=torch.float64) for _ in range(4))


class _LinkSpheres:
    """The link_clearance and finger_clearance rows (``constraints.link_clearance``).

    Sphere centres lie on the links' axes: sample (segment k, fraction s) of a finger is
    o_k + s' (o_{k+1} - o_k), o_k its joint origins and o_4 its tip centre, s' = s except on the
    distal segment, where it is s times the solid part (``HandModel.distal_solid``). A point of
    link k moves with joints j <= k: d p / d q_j = a_j x (p - o_j). Rows are <= 0 when clear:
    object rows ``distance - sd(p)`` with sd the sphere's signed distance to the screwdriver,
    pair rows ``distance + r_a + r_b - |p_a - p_b|``.
    """

    def __init__(self, spec: LinkClearance, hand: HandModel, fingers: tuple[str, ...]) -> None:
        dt, dev = hand.dtype, hand.device
        self.distance = spec.distance
        self.radius = spec.radius
        ns = len(spec.samples)
        self.ns = ns
        # Samples of all four fingers (finger-major), then the four tips.
        f_idx, k_idx, frac, reach = [], [], [], []
        for f in range(4):
            for seg, s in spec.samples:
                f_idx.append(f)
                k_idx.append(seg)
                frac.append(s * float(hand.distal_solid[f]) if seg == 3 else s)
                reach.append([1.0 if j <= seg else 0.0 for j in range(4)])
        self.f_idx = torch.tensor(f_idx, device=dev)
        self.k_idx = torch.tensor(k_idx, device=dev)
        self.frac = torch.tensor(frac, dtype=dt, device=dev)[:, None]
        self.reach = torch.tensor(reach, dtype=dt, device=dev)[..., None]  # (4 ns, 4, 1)
        # The planned fingers' samples, in the knot's finger order (their columns finger_q(0..2)).
        full = [HAND_FINGERS.index(f) for f in fingers]
        self.obj_points = torch.tensor([f * ns + i for f in full for i in range(ns)], device=dev)
        self.num_object = len(fingers) * ns
        # Pairs: rows (sample i of finger a, sample i of finger b) for every i, then the tips.
        self.pairs: list[tuple[int | None, int | None, Tensor, Tensor, Tensor]] = []
        tip_r = hand.tip_radius
        for fa, fb in spec.finger_pairs:
            a, b = HAND_FINGERS.index(fa), HAND_FINGERS.index(fb)
            ia = torch.tensor([a * ns + i for i in range(ns)] + [4 * ns + a], device=dev)
            ib = torch.tensor([b * ns + i for i in range(ns)] + [4 * ns + b], device=dev)
            radii = torch.tensor([2.0 * spec.radius] * ns + [2.0 * tip_r], dtype=dt, device=dev)
            pa = fingers.index(fa) if fa in fingers else None
            pb = fingers.index(fb) if fb in fingers else None
            self.pairs.append((pa, pb, ia, ib, radii))
        self.num_pair = len(self.pairs) * (ns + 1)

    def rows(
        self,
        ineq: Tensor,
        ijc: Tensor | None,
        irow: int,
        ff: Any,
        o: Tensor,
        frame: tuple[Tensor, Tensor],
        obj: Screwdriver,
        o_cols: slice,
    ) -> int:
        """Write the rows at ``irow`` of ``ineq`` (and ``ijc``); returns the next row."""
        m = o.shape[0]
        ends = torch.cat([ff.joint_pos, ff.tip[:, :, None]], -2)  # (M, 4, 5, 3)
        start = ends[:, self.f_idx, self.k_idx]  # (M, 4 ns, 3)
        pts = start + self.frac * (ends[:, self.f_idx, self.k_idx + 1] - start)
        no = self.num_object
        po = pts.index_select(1, self.obj_points)  # (M, no, 3)
        rot, axes = frame
        sc = obj.sphere_contact_world(po, o[:, None, :], self.radius, frame=(rot[:, None], axes[:, None]))
        ineq[:, irow : irow + no] = self.distance - sc.dist
        if ijc is not None:
            # d p / d q_j for every sample of every finger: (M, 4 ns, 4 joints, 3)
            axis = ff.joint_axis[:, self.f_idx]
            jac = cross(axis, pts[:, :, None] - ff.joint_pos[:, self.f_idx]) * self.reach
            jo = jac.index_select(1, self.obj_points)  # (M, no, 4, 3)
            g = -(jo @ sc.normal[..., None])[..., 0]  # (M, no, 4): - n . d p / d q_j
            _put_diag(ijc, irow, 0, g.view(m, no // self.ns, self.ns, 4))
            assert sc.ddist_de is not None
            ijc[:, irow : irow + no, o_cols] = -sc.ddist_de
            jall = torch.cat([jac, ff.col], 1)  # tips' columns after the samples
        irow += no
        allp = torch.cat([pts, ff.tip], 1)  # (M, 4 ns + 4, 3)
        for pa, pb, ia, ib, radii in self.pairs:
            d = allp.index_select(1, ia) - allp.index_select(1, ib)  # (M, P, 3)
            dist = d.norm(dim=-1)
            n = ia.shape[0]
            ineq[:, irow : irow + n] = self.distance + radii - dist
            if ijc is not None:
                u = d / dist[..., None]
                for pf, idx, sign in ((pa, ia, -1.0), (pb, ib, 1.0)):
                    if pf is not None:
                        ja = jall.index_select(1, idx)  # (M, P, 4, 3)
                        ijc[:, irow : irow + n, 4 * pf : 4 * pf + 4] = sign * (ja @ u[..., None])[..., 0]
            irow += n
        return irow


def _planned_index(hand: HandModel) -> Tensor:
    return torch.tensor(PLANNED_JOINTS, device=hand.device)
