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
            and max_object_step set).

The contact point on the finger is p_c = p - r n (tip centre p, tip radius r, outward
object normal n) and its Jacobian J_c = J_v + r [n]x J_w (the finger's material point).
Everything below works on flattened knots: leading shape ``(M,)`` = B * N * T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from avo_core.objects.rotations import euler_to_matrix_and_jacobian
from avo_core.objects.screwdriver import Screwdriver
from avo_core.robots.allegro import PLANNED_JOINTS, HandModel
from avo_core.task.geometry import angular_displacement, cross, skew, tangent_frame
from avo_core.task.kinematics import FingerFrames, finger_frames
from avo_core.task.modes import ContactMode
from avo_core.task.spec import ConstraintParams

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


def finger_dq(f: int) -> slice:
    return slice(15 + 4 * f, 19 + 4 * f)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _mv(m: Tensor, v: Tensor) -> Tensor:
    """(..., i, j) @ (..., j) -> (..., i)."""
    return (m @ v[..., None])[..., 0]


def _vm(v: Tensor, m: Tensor) -> Tensor:
    """(..., i) @ (..., i, j) -> (..., j)."""
    return (v[..., None, :] @ m)[..., 0, :]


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
        self.mu_facet = params.friction_mu * math.cos(math.pi / k)
        self.mu_pivot = params.pivot_mu_factor * params.friction_mu * math.cos(math.pi / k)
        mu_col = torch.full((k, 1), -self.mu_pivot, dtype=self.dtype, device=self.device)
        self.pivot_cone = torch.cat([self.facets, mu_col], -1)  # (k, 3): rows of the pivot pyramid
        g = params.gravity * screwdriver.planner_mass
        self.gravity_force = torch.tensor([0.0, 0.0, -g], dtype=self.dtype, device=self.device)
        self.com = screwdriver.com
        self.cap_center = screwdriver.cap_center
        self.pivot = screwdriver.pivot

        lo, hi = hand.lower[_planned_index(hand)], hand.upper[_planned_index(hand)]
        self.q_mid = 0.5 * (lo + hi)
        self.q_half = 0.5 * (hi - lo)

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
        self.eq_names = tuple(eq_names)
        self.ineq_names = tuple(ineq_names)

    @property
    def num_eq(self) -> int:
        return len(self.eq_names)

    @property
    def num_ineq(self) -> int:
        return len(self.ineq_names)

    def evaluate(self, prev: Tensor, cur: Tensor, last: Tensor, jacobians: bool = True) -> KnotConstraints:
        """Rows of knots with previous state ``prev`` (M, 15) and knot vector ``cur`` (M, nv).

        ``last`` (M,) bool marks knots t = T (re-contact instead of avoid-contact).
        """
        lay = self.layout
        nv = lay.dim
        m = cur.shape[0]
        dt, dev = self.dtype, self.device
        nc, nr = lay.num_contact, len(lay.regrasp)
        r = self.radius
        q, o, dq = cur[:, lay.q], cur[:, lay.o], cur[:, lay.dq]
        q_prev, o_prev = prev[:, :12], prev[:, 12:15]
        lastf = last.to(dt)

        fr = finger_frames(self.hand, self.hand.full_joints(q))  # tip (M, 3, 3), axis/col (M, 3, 4, 3)
        sc = self.obj.sphere_contact_world(fr.tip, o[:, None, :], r)
        rot, drot = euler_to_matrix_and_jacobian(o)  # (M, 3, 3), (M, 3, 3, 3 angle)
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

        if nc:
            ci = list(lay.contact)
            n = n_all[:, ci]  # (M, nc, 3)
            p = fr.tip[:, ci]
            axis = fr.axis[:, ci]  # (M, nc, 4, 3)
            col = fr.col[:, ci]
            fr_c = FingerFrames(tip=p, axis=axis, col=col)  # the contact fingers only
            dn_dq = dn_dq_all[:, ci]  # (M, nc, 3, 4)
            dn_do = sc.dnormal_de[:, ci]  # (M, nc, 3, 3)
            pc = p - r * n  # contact point on the finger
            rel = pc - self.pivot
            dpc_dq = col.transpose(-1, -2) - r * dn_dq  # (M, nc, 3, 4)
            dpc_do = -r * dn_do
            f = torch.stack([cur[:, lay.force(j)] for j in range(nc)], 1)  # (M, nc, 3)
            fe = cur[:, lay.env_force]

            # 1. contact
            eq[:, row : row + nc] = sd_all[:, ci]
            if jacobians:
                ejc[:, row : row + nc, O] = sc.ddist_de[:, ci]
                for j, fi in enumerate(ci):
                    ejc[:, row + j, finger_q(fi)] = dsd_dq_all[:, fi]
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
                proj = torch.eye(3, dtype=dt, device=dev) - axis_obj[:, :, None] * axis_obj[:, None, :]
                om[:, j] = omega - s_ax[:, None] * axis_obj
                corr = s_ax[:, None, None] * daxis + axis_obj[:, :, None] * _vm(omega, daxis)[:, None, :]
                dom_c[:, j] = proj @ dom_cur - corr
                dom_p[:, j] = proj @ dom_prev
            qf = torch.stack([q[:, finger_q(fi)] for fi in ci], 1)  # (M, nc, 4)
            qpf = torch.stack([q_prev[:, finger_q(fi)] for fi in ci], 1)
            delta = qf - qpf
            w = _vm(delta, axis)  # (M, nc, 3) = J_w delta
            u = _vm(delta, col) + r * cross(n, w) - cross(om, rel)
            t1, t2, dt1, dt2 = tangent_frame(n)
            eq[:, row : row + 2 * nc] = torch.stack([_dot(t1, u), _dot(t2, u)], -1).reshape(m, 2 * nc)
            if jacobians:
                # du/dq_k = c_k + sum_j H[k,j] d_j + r (dn_k x w + n x (a_k + sum_j G[k,j] d_j)) - om x dpc_k
                hd, gd = fr_c.hessian_times(delta)  # (M, nc, 4, 3)
                dn_k = dn_dq.transpose(-1, -2)  # (M, nc, 4, 3)
                du_dq = (
                    col
                    + hd
                    + r * (cross(dn_k, w[:, :, None]) + cross(n[:, :, None], axis + gd))
                    - cross(om[:, :, None], dpc_dq.transpose(-1, -2))
                )  # (M, nc, 4, 3) rows = joint
                du_dqp = -(col + r * cross(n[:, :, None], axis))
                dn_l = dn_do.transpose(-1, -2)  # (M, nc, 3 angle, 3)
                du_do = (
                    r * cross(dn_l, w[:, :, None])
                    - cross(dom_c.transpose(-1, -2), rel[:, :, None])
                    - cross(om[:, :, None], dpc_do.transpose(-1, -2))
                )  # (M, nc, 3 angle, 3)
                du_dop = -cross(dom_p.transpose(-1, -2), rel[:, :, None])
                tm = torch.stack([t1, t2], -2)  # (M, nc, 2, 3)
                gn = torch.stack([_vm(u, dt1), _vm(u, dt2)], -2)  # (M, nc, 2, 3): d(t_b . u)/dn via t_b
                r_q = tm @ du_dq.transpose(-1, -2) + gn @ dn_dq  # (M, nc, 2, 4)
                r_qp = tm @ du_dqp.transpose(-1, -2)
                r_o = tm @ du_do.transpose(-1, -2) + gn @ dn_do  # (M, nc, 2, 3)
                r_op = tm @ du_dop.transpose(-1, -2)
                ejc[:, row : row + 2 * nc, O] = r_o.reshape(m, 2 * nc, 3)
                ejp[:, row : row + 2 * nc, O] = r_op.reshape(m, 2 * nc, 3)
                for j, fi in enumerate(ci):
                    ejc[:, row + 2 * j : row + 2 * j + 2, finger_q(fi)] = r_q[:, j]
                    ejp[:, row + 2 * j : row + 2 * j + 2, finger_q(fi)] = r_qp[:, j]
            row += 2 * nc

            # 3a. object force and torque balance (about the pivot, gravity at the centre of mass)
            com_w = _mv(rot, self.com)
            eq[:, row : row + 3] = f.sum(1) + fe + self.gravity_force
            torque = cross(rel, f).sum(1) + cross(com_w, self.gravity_force)
            eq[:, row + 3 : row + 6] = torque
            if jacobians:
                eye = torch.eye(3, dtype=dt, device=dev)
                ejc[:, row : row + 3, lay.env_force] = eye
                skew_f = skew(f)  # (M, nc, 3, 3)
                dt_do = -(skew_f @ dpc_do).sum(1)  # (M, 3, 3)
                dcom = (drot * self.com[:, None]).sum(-2)  # (M, 3, 3 angle): dR_l com
                dt_do = dt_do - cross(self.gravity_force, dcom.transpose(-1, -2)).transpose(-1, -2)
                ejc[:, row + 3 : row + 6, O] = dt_do
                for j, fi in enumerate(ci):
                    ejc[:, row : row + 3, lay.force(j)] = eye
                    ejc[:, row + 3 : row + 6, lay.force(j)] = skew(rel[:, j])
                    ejc[:, row + 3 : row + 6, finger_q(fi)] = -skew_f[:, j] @ dpc_dq[:, j]
            row += 6

            # 3b. the free-spinning cap takes no torque about the screwdriver axis
            if self.cap is not None and self.cap_spin:
                j = ci.index(self.cap)
                fx = cross(rel[:, j], f[:, j])
                eq[:, row] = _dot(axis_obj, fx)
                if jacobians:
                    fa = cross(f[:, j], axis_obj)  # d/d rel
                    ejc[:, row, lay.force(j)] = cross(axis_obj, rel[:, j])
                    ejc[:, row, finger_q(self.cap)] = _vm(fa, dpc_dq[:, j])
                    ejc[:, row, O] = _vm(fa, dpc_do[:, j]) + _vm(fx, daxis)
                row += 1

            # 3c. joint impedance balance: -J_c^T f + K_p (q_{t-1} + dq - q_t) = 0
            dqf = torch.stack([dq[:, finger_q(fi)] for fi in ci], 1)
            nxf = cross(n, f)  # (M, nc, 3)
            jtf = _mv(col, f) - r * _mv(axis, nxf)  # (M, nc, 4)
            eq[:, row : row + 4 * nc] = (-jtf + self.kp * (qpf + dqf - qf)).reshape(m, 4 * nc)
            if jacobians:
                eye4 = torch.eye(4, dtype=dt, device=dev)
                # d jtf_k / d q_m = H[m,k].f - r (G[m,k].(n x f) + a_k.(dn_m x f))
                dnm_x_f = cross(dn_dq.transpose(-1, -2), f[:, :, None])  # (M, nc, 4 m, 3)
                hf, gg = fr_c.hessian_dot(f, nxf)
                djtf_dq = hf - r * gg - r * (dnm_x_f @ axis.transpose(-1, -2))  # (M, nc, 4 m, 4 k)
                dnl_x_f = cross(dn_do.transpose(-1, -2), f[:, :, None])  # (M, nc, 3 l, 3)
                djtf_do = -r * (axis @ dnl_x_f.transpose(-1, -2))  # (M, nc, 4 k, 3 l)
                djtf_df = col - r * cross(axis, n[:, :, None])  # (M, nc, 4 k, 3)
                for j, fi in enumerate(ci):
                    rs = slice(row + 4 * j, row + 4 * j + 4)
                    ejc[:, rs, finger_q(fi)] = -djtf_dq[:, j].transpose(-1, -2) - self.kp * eye4
                    ejc[:, rs, O] = -djtf_do[:, j]
                    ejc[:, rs, lay.force(j)] = -djtf_df[:, j]
                    ejc[:, rs, finger_dq(fi)] = self.kp * eye4
                    ejp[:, rs, finger_q(fi)] = self.kp * eye4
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
                for j, fi in enumerate(ci):
                    rs = slice(irow + k * j, irow + k * j + k)
                    df = (
                        d1 * t1[:, j, None] + d2 * t2[:, j, None] + self.mu_facet * n[:, j, None]
                    )  # (M, k, 3)
                    dn = d1 * g1[:, j, None] + d2 * g2[:, j, None] + self.mu_facet * f[:, j, None]
                    ijc[:, rs, lay.force(j)] = df
                    ijc[:, rs, finger_q(fi)] = dn @ dn_dq[:, j]
                    ijc[:, rs, O] = dn @ dn_do[:, j]
                    mr = irow + k * nc + j
                    ijc[:, mr, lay.force(j)] = n[:, j]
                    ijc[:, mr, finger_q(fi)] = _vm(f[:, j], dn_dq[:, j])
                    ijc[:, mr, O] = _vm(f[:, j], dn_do[:, j])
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
            ri = list(lay.regrasp)
            for j, fi in enumerate(ri):
                rs = slice(row + 4 * j, row + 4 * j + 4)
                eq[:, rs] = q[:, finger_q(fi)] - q_prev[:, finger_q(fi)] - dq[:, finger_q(fi)]
            sd_r = sd_all[:, ri]  # (M, nr)
            rc = row + 4 * nr
            eq[:, rc : rc + nr] = sd_r * lastf[:, None]
            ineq[:, irow : irow + nr] = (self.params.avoid_contact_distance - sd_r) * (1.0 - lastf[:, None])
            if jacobians:
                eye4 = torch.eye(4, dtype=dt, device=dev)
                for j, fi in enumerate(ri):
                    rs = slice(row + 4 * j, row + 4 * j + 4)
                    ejc[:, rs, finger_q(fi)] = eye4
                    ejc[:, rs, finger_dq(fi)] = -eye4
                    ejp[:, rs, finger_q(fi)] = -eye4
                    ejc[:, rc + j, finger_q(fi)] = dsd_dq_all[:, fi] * lastf[:, None]
                    ejc[:, rc + j, O] = sc.ddist_de[:, fi] * lastf[:, None]
                    ijc[:, irow + j, finger_q(fi)] = -dsd_dq_all[:, fi] * (1.0 - lastf[:, None])
                    ijc[:, irow + j, O] = -sc.ddist_de[:, fi] * (1.0 - lastf[:, None])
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
            for j, fi in enumerate(lay.contact):
                sl = finger_q(fi)
                e = q_prev[:, sl] + dq[:, sl] - self.q_mid[sl]
                rs = slice(irow + 4 * j, irow + 4 * j + 4)
                ineq[:, rs] = e * e - self.q_half[sl] ** 2
                if jacobians:
                    d = torch.diag_embed(2.0 * e)
                    ijc[:, rs, finger_dq(fi)] = d
                    ijp[:, rs, sl] = d
            irow += 4 * nc

        # the object turns by at most max_object_step (rad, Euler-vector norm) per knot
        if self.max_object_step is not None:
            step = o - o_prev
            ineq[:, irow] = _dot(step, step) - self.max_object_step**2
            if jacobians:
                ijc[:, irow, O] = 2.0 * step
                ijp[:, irow, O] = -2.0 * step
            irow += 1

        assert row == self.num_eq and irow == self.num_ineq, (row, irow)
        if not jacobians:
            return KnotConstraints(eq, ineq, None, None, None, None)
        return KnotConstraints(eq, ineq, ejp, ejc, ijp, ijc)


def _planned_index(hand: HandModel) -> Tensor:
    return torch.tensor(PLANNED_JOINTS, device=hand.device)
