"""Compiled (numba) evaluation of one contact mode's constraint rows, one knot at a time.

``ModeConstraints.evaluate`` on the CPU (``solver.evaluation: compiled``) calls ``evaluate``
here instead of its torch code. The mathematics, the row order and the Jacobian entries are
those of ``avo_core.task.constraints`` (read its docstrings for the families and their
derivatives); the torch code stays the reference (and the GPU path), and
``tests/core/test_compiled_constraints.py`` holds the two equal to rounding in every mode.

Why: at the planner's sizes (one problem, 8 particles, 12 knots) the torch evaluation runs
about 1,800 small tensor operations, each a few microseconds of dispatch whatever its size;
the arithmetic of a knot is a few thousand flops. Here a knot is straight-line scalar code:
the four fingers' forward kinematics (Rodrigues steps from the URDF's folded constants,
``allegro._folded``), the screwdriver's capped-cylinder distances with their derivatives,
the rotation and angular-displacement derivatives, and the rows, written straight into the
zeroed dense blocks. It releases the GIL and takes a knot range, so that slices run on
threads (``banded._run_split``).

Everything is float64 inside; the caller casts to the problem's dtype.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import numba as nb
import numpy as np
import torch

if TYPE_CHECKING:
    from avo_core.task.constraints import ModeConstraints

_jit = nb.njit(cache=True, nogil=True)

# Below this radial distance (m) the radial direction is taken as +x (``objects.screwdriver``).
_AXIS_EPS = 1e-12
_TANGENT_EPS = 1e-9


class Tables(NamedTuple):
    """The constants of one mode's rows, as numpy arrays and numbers (``tables_of``).

    Integers: finger numbers are planned fingers (0 index, 1 middle, 2 thumb) unless named
    ``*4`` (the hand's four-finger order); -1 means none.
    """

    # hand: folded serial chains of the four fingers (allegro._Folded), the palm's pose
    p0: np.ndarray  # (4, 3)
    axis0: np.ndarray  # (4, 3)
    axes: np.ndarray  # (4, 4, 3)
    mat: np.ndarray  # (3, 4, 4, 3, 3)
    vec: np.ndarray  # (3, 4, 4, 3)
    base_rot: np.ndarray  # (3, 3)
    base_pos: np.ndarray  # (3,)
    ring: np.ndarray  # (4,) the held ring joints
    planned4: np.ndarray  # (3,) the planned fingers' rows in the four-finger order
    tip_radius: float
    # object
    parts: np.ndarray  # (3, 3) per part: radius, axial centre, half length
    tie: np.ndarray  # (3,) the tie bias of the nearest-part choice
    pivot: np.ndarray  # (3,)
    com: np.ndarray  # (3,)
    cap_center: np.ndarray  # (3,)
    gravity: np.ndarray  # (3,) the gravity force on the object
    pole: np.ndarray  # (3, 3) the tangent frame's pole rotation (geometry._POLE_ROT)
    # the mode
    contact: np.ndarray  # (nc,) contact fingers
    regrasp: np.ndarray  # (nr,) regrasping fingers
    cap: int  # the cap finger, -1 if none
    cap_in_contact: bool
    cap_spin: bool
    kp: float
    facets: np.ndarray  # (k, 2)
    mu_facet: float
    mu_pivot: float
    min_force: np.ndarray  # (nc,)
    q_mid: np.ndarray  # (12,)
    q_half_sq: np.ndarray  # (12,)
    cap_region_sq: float
    avoid_distance: float
    max_step: float  # < 0: no object_step row
    # link and finger clearance (n_samples 0: none)
    n_samples: int  # samples per finger (ns)
    link_distance: float
    link_radius: float
    s_finger4: np.ndarray  # (4 ns,) finger of each sample (four-finger order)
    s_segment: np.ndarray  # (4 ns,) its segment k (between joint origins k and k + 1)
    s_frac: np.ndarray  # (4 ns,)
    obj_points: np.ndarray  # (3 ns,) the planned fingers' samples, knot finger order
    pair_a: np.ndarray  # (n_pairs,) planned finger of side a, -1: not planned
    pair_b: np.ndarray  # (n_pairs,)
    pair_ia: np.ndarray  # (n_pairs, ns + 1) points of side a (samples, then 4 ns + tip finger)
    pair_ib: np.ndarray  # (n_pairs, ns + 1)
    pair_radii: np.ndarray  # (n_pairs, ns + 1)


def tables_of(mc: ModeConstraints) -> Tables:
    """The compiled rows' constants of a mode's ``ModeConstraints`` (its hand, object and
    parameters), in float64."""
    from avo_core.robots.allegro import FINGERS, PLANNED_FINGERS, _folded
    from avo_core.task.geometry import _POLE_ROT

    def a(t: Any) -> np.ndarray:
        return np.ascontiguousarray(t.detach().cpu().to(torch.float64).numpy())

    def ints(v: Any) -> np.ndarray:
        return np.asarray(v, dtype=np.int64).reshape(-1)

    hand, obj, lay, prm = mc.hand, mc.obj, mc.layout, mc.params
    fold = _folded(torch.float64, "cpu")
    links = mc.links
    if links is None:
        ns = 0
        s_finger4 = s_segment = obj_points = ints([])
        s_frac = np.zeros(0)
        pair_a = pair_b = ints([])
        pair_ia = pair_ib = np.zeros((0, 1), dtype=np.int64)
        pair_radii = np.zeros((0, 1))
        link_distance = link_radius = 0.0
    else:
        ns = links.ns
        s_finger4, s_segment, obj_points = ints(links.f_idx), ints(links.k_idx), ints(links.obj_points)
        s_frac = a(links.frac).reshape(-1)
        pair_a = ints([-1 if pa is None else pa for pa, _, _, _, _ in links.pairs])
        pair_b = ints([-1 if pb is None else pb for _, pb, _, _, _ in links.pairs])
        if links.pairs:
            pair_ia = np.stack([ints(ia) for _, _, ia, _, _ in links.pairs])
            pair_ib = np.stack([ints(ib) for _, _, _, ib, _ in links.pairs])
            pair_radii = np.stack([a(rd) for _, _, _, _, rd in links.pairs])
        else:  # link_clearance.finger_pairs: [] (the links against the object only)
            pair_ia = pair_ib = np.zeros((0, 1), dtype=np.int64)
            pair_radii = np.zeros((0, 1))
        link_distance, link_radius = float(links.distance), float(links.radius)
    q_mid = a(mc.q_mid)
    q_half = a(mc.q_half)
    return Tables(
        p0=a(fold.p0),
        axis0=a(fold.axis0),
        axes=a(fold.axes),
        mat=a(fold.mat),
        vec=a(fold.vec),
        base_rot=a(hand.base_rot),
        base_pos=a(hand.base_pos),
        ring=a(hand.ring_hold),
        planned4=ints([FINGERS.index(f) for f in PLANNED_FINGERS]),
        tip_radius=float(mc.radius),
        parts=a(obj._table),
        tie=a(obj._tie_bias),
        pivot=a(obj.pivot),
        com=a(obj.com),
        cap_center=a(obj.cap_center),
        gravity=a(mc.gravity_force),
        pole=np.asarray(_POLE_ROT, dtype=np.float64),
        contact=ints(lay.contact),
        regrasp=ints(lay.regrasp),
        cap=-1 if mc.cap is None else int(mc.cap),
        cap_in_contact=bool(mc.cap_in_contact),
        cap_spin=bool(mc.cap_spin),
        kp=float(mc.kp),
        facets=a(mc.facets),
        mu_facet=float(mc.mu_facet),
        mu_pivot=float(mc.mu_pivot),
        min_force=a(mc.min_force).reshape(-1),
        q_mid=q_mid,
        q_half_sq=q_half * q_half,
        cap_region_sq=float(prm.cap_region_radius) ** 2,
        avoid_distance=float(prm.avoid_contact_distance),
        max_step=-1.0 if mc.max_object_step is None else float(mc.max_object_step),
        n_samples=int(ns),
        link_distance=link_distance,
        link_radius=link_radius,
        s_finger4=s_finger4,
        s_segment=s_segment,
        s_frac=s_frac,
        obj_points=obj_points,
        pair_a=pair_a,
        pair_b=pair_b,
        pair_ia=pair_ia,
        pair_ib=pair_ib,
        pair_radii=pair_radii,
    )


# ----------------------------------------------------------------------------- geometry


@_jit
def _cross(a, b, out):  # type: ignore[no-untyped-def]
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    out[0] = x
    out[1] = y
    out[2] = z


@_jit
def _dot3(a, b):  # type: ignore[no-untyped-def]
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@_jit
def _fk(q, p0, axis0, axes, mat, vec, base_rot, base_pos, ring, tip, jpos, jax, col, tmp):  # type: ignore[no-untyped-def]
    """World-frame tips (4, 3), joint origins and axes (4, 4, 3) and columns (4, 4, 3) of the
    four fingers for the 12 planned joints q (ring held), ``allegro._chain``'s recursion."""
    r = tmp[0:3]
    r2 = tmp[3:6]
    step = tmp[6:9]
    v = tmp[9, :]
    pp = tmp[10, :]
    for f in range(4):
        for k in range(4):
            if f < 2:
                qk = q[4 * f + k]
            elif f == 2:
                qk = ring[k]
            else:
                qk = q[8 + k]
            s = math.sin(qk)
            o = 1.0 - math.cos(qk)
            for i in range(3):
                v[i] = vec[0, f, k, i] + s * vec[1, f, k, i] + o * vec[2, f, k, i]
            if k == 0:
                for i in range(3):
                    jpos[f, 0, i] = p0[f, i]
                    jax[f, 0, i] = axis0[f, i]
                    pp[i] = p0[f, i] + v[i]
                    for j in range(3):
                        r[i, j] = mat[0, f, 0, i, j] + s * mat[1, f, 0, i, j] + o * mat[2, f, 0, i, j]
                continue
            for i in range(3):
                jpos[f, k, i] = pp[i]
                jax[f, k, i] = r[i, 0] * axes[f, k, 0] + r[i, 1] * axes[f, k, 1] + r[i, 2] * axes[f, k, 2]
            for i in range(3):
                pp[i] += r[i, 0] * v[0] + r[i, 1] * v[1] + r[i, 2] * v[2]
            if k < 3:
                for i in range(3):
                    for j in range(3):
                        step[i, j] = mat[0, f, k, i, j] + s * mat[1, f, k, i, j] + o * mat[2, f, k, i, j]
                for i in range(3):
                    for j in range(3):
                        r2[i, j] = r[i, 0] * step[0, j] + r[i, 1] * step[1, j] + r[i, 2] * step[2, j]
                for i in range(3):
                    for j in range(3):
                        r[i, j] = r2[i, j]
        for i in range(3):
            tip[f, i] = pp[i]
        # columns a_k x (tip - o_k) in the palm, then everything to the world
        for k in range(4):
            for i in range(3):
                v[i] = pp[i] - jpos[f, k, i]
            _cross(jax[f, k], v, col[f, k])
        br, bp = base_rot, base_pos
        for k in range(5):  # joint origins and the tip to the world
            pt = jpos[f, k] if k < 4 else tip[f]
            x0, x1, x2 = pt[0], pt[1], pt[2]
            for i in range(3):
                pt[i] = br[i, 0] * x0 + br[i, 1] * x1 + br[i, 2] * x2 + bp[i]
        for k in range(4):  # axes and columns: rotated
            a = jax[f, k]
            x0, x1, x2 = a[0], a[1], a[2]
            for i in range(3):
                a[i] = br[i, 0] * x0 + br[i, 1] * x1 + br[i, 2] * x2
            a = col[f, k]
            x0, x1, x2 = a[0], a[1], a[2]
            for i in range(3):
                a[i] = br[i, 0] * x0 + br[i, 1] * x1 + br[i, 2] * x2


@_jit
def _euler(o, R, W, dR):  # type: ignore[no-untyped-def]
    """R = Rx Ry Rz (``rotations._matrix``), the world joint axes W (columns) and
    dR[i, j, l] = d R_ij / d o_l = (W_l x R_j)_i."""
    sa, sb, sc = math.sin(o[0]), math.sin(o[1]), math.sin(o[2])
    ca, cb, cc = math.cos(o[0]), math.cos(o[1]), math.cos(o[2])
    sasb, casb = sa * sb, ca * sb
    R[0, 0], R[0, 1], R[0, 2] = cb * cc, -cb * sc, sb
    R[1, 0], R[1, 1], R[1, 2] = ca * sc + sasb * cc, ca * cc - sasb * sc, -sa * cb
    R[2, 0], R[2, 1], R[2, 2] = sa * sc - casb * cc, sa * cc + casb * sc, ca * cb
    W[0, 0], W[0, 1], W[0, 2] = 1.0, 0.0, sb
    W[1, 0], W[1, 1], W[1, 2] = 0.0, ca, -sa * cb
    W[2, 0], W[2, 1], W[2, 2] = 0.0, sa, ca * cb
    for l in range(3):
        for j in range(3):
            wx, wy, wz = W[0, l], W[1, l], W[2, l]
            rx, ry, rz = R[0, j], R[1, j], R[2, j]
            dR[0, j, l] = wy * rz - wz * ry
            dR[1, j, l] = wz * rx - wx * rz
            dR[2, j, l] = wx * ry - wy * rx


@_jit
def _sphere(p, R, W, pivot, parts, tie, radius, n, dndp, dde, dnde, derivs):  # type: ignore[no-untyped-def]
    """``Screwdriver.sphere_contact_world`` of a sphere at p (world): returns dist; writes the
    normal n and d dist / d e, and with ``derivs`` d n / d p and d n / d e. Scalars, not
    arrays, for the small vectors: each view of an array costs more than its arithmetic."""
    r0, r1, r2 = p[0] - pivot[0], p[1] - pivot[1], p[2] - pivot[2]
    p0 = r0 * R[0, 0] + r1 * R[1, 0] + r2 * R[2, 0]
    p1 = r0 * R[0, 1] + r1 * R[1, 1] + r2 * R[2, 1]
    p2 = r0 * R[0, 2] + r1 * R[1, 2] + r2 * R[2, 2]
    # sqrt of the sum of squares, not math.hypot (libm's, guarded against overflow and several
    # times as slow): the lengths here are metres. Measured: a one-off A/B of the evaluation, B = 32.
    rho = math.sqrt(p0 * p0 + p1 * p1)
    best = -1
    bval = 0.0
    dist = 0.0
    for k in range(3):
        u = rho - parts[k, 0]
        v = abs(p2 - parts[k, 1]) - parts[k, 2]
        uo, vo = max(u, 0.0), max(v, 0.0)
        d = min(max(u, v), 0.0) + math.sqrt(uo * uo + vo * vo)
        if best < 0 or d - tie[k] < bval:
            best = k
            bval = d - tie[k]
            dist = d
    rad, zmid, half = parts[best, 0], parts[best, 1], parts[best, 2]
    dz = p2 - zmid
    u = rho - rad
    v = abs(dz) - half
    if rho < _AXIS_EPS:  # the radial direction is taken as +x on the axis
        e0, e1, inv_rho = 1.0, 0.0, 0.0
    else:
        e0, e1, inv_rho = p0 / rho, p1 / rho, 1.0 / rho
    outside = dist > 0.0
    d_safe = dist if outside else 1.0
    if outside:
        w_r = max(u, 0.0) / d_safe
        w_z = max(v, 0.0) / d_safe
    else:
        w_r = 1.0 if u > v else 0.0
        w_z = 1.0 if u <= v else 0.0
    if not dz >= 0.0:
        w_z = -w_z
    rim = outside and u > 0.0 and v > 0.0
    # the radial direction in the world, and the normal
    q0 = R[0, 0] * e0 + R[0, 1] * e1
    q1 = R[1, 0] * e0 + R[1, 1] * e1
    q2 = R[2, 0] * e0 + R[2, 1] * e1
    z0, z1, z2 = W[0, 2], W[1, 2], W[2, 2]
    n0, n1, n2 = w_r * q0 + w_z * z0, w_r * q1 + w_z * z1, w_r * q2 + w_z * z2
    n[0], n[1], n[2] = n0, n1, n2
    # x_k = w_k x rel: the sphere centre, seen from the object, turns by -x_k about joint axis k
    for k in range(3):
        w0, w1, w2 = W[0, k], W[1, k], W[2, k]
        x0, x1, x2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
        dde[k] = -(n0 * x0 + n1 * x1 + n2 * x2)
    if not derivs:
        return dist - radius
    qv = (q0, q1, q2)
    zv = (z0, z1, z2)
    nv = (n0, n1, n2)
    for i in range(3):
        for j in range(3):
            eye = 1.0 if i == j else 0.0
            d_er = (eye - zv[i] * zv[j] - qv[i] * qv[j]) * inv_rho
            if rim:
                dndp[i, j] = (eye - nv[i] * nv[j] - rad * d_er) / d_safe
            elif w_r > 0.5:
                dndp[i, j] = d_er
            else:
                dndp[i, j] = 0.0
    # d n / d e_k = w_k x n - dn/dp x_k
    for k in range(3):
        w0, w1, w2 = W[0, k], W[1, k], W[2, k]
        x0, x1, x2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
        t0, t1, t2 = w1 * n2 - w2 * n1, w2 * n0 - w0 * n2, w0 * n1 - w1 * n0
        dnde[0, k] = t0 - (dndp[0, 0] * x0 + dndp[0, 1] * x1 + dndp[0, 2] * x2)
        dnde[1, k] = t1 - (dndp[1, 0] * x0 + dndp[1, 1] * x1 + dndp[1, 2] * x2)
        dnde[2, k] = t2 - (dndp[2, 0] * x0 + dndp[2, 1] * x1 + dndp[2, 2] * x2)
    return dist - radius


@_jit
def _qmul(a, b, out):  # type: ignore[no-untyped-def]
    """Hamilton product of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw


@_jit
def _euler_quat(o, Q, dQ, tmp):  # type: ignore[no-untyped-def]
    """Q(o) = qx qy qz (``geometry.euler_quaternion``) and dQ[l] = d Q / d o_l."""
    qs = tmp[0:3]
    dqs = tmp[3:6]
    a = tmp[6]
    b = tmp[7]
    for k in range(3):
        h = 0.5 * o[k]
        ch, sh = math.cos(h), math.sin(h)
        qs[k, :] = 0.0
        dqs[k, :] = 0.0
        qs[k, 0] = ch
        qs[k, 1 + k] = sh
        dqs[k, 0] = -0.5 * sh
        dqs[k, 1 + k] = 0.5 * ch
    for l in range(4):  # l = 3: Q itself; else the derivative in angle l
        first = dqs[0] if l == 0 else qs[0]
        second = dqs[1] if l == 1 else qs[1]
        third = dqs[2] if l == 2 else qs[2]
        _qmul(first, second, a)
        if l == 3:
            _qmul(a, third, Q)
        else:
            _qmul(a, third, b)
            dQ[l, :] = b


@_jit
def _angular(op, o, omega, dprev, dcur, tmp):  # type: ignore[no-untyped-def]
    """omega = 2 vec(Q(o) Q(op)^*) and its derivatives [component, angle]
    (``geometry.angular_displacement``)."""
    Qp = tmp[8]
    Qc = tmp[9]
    dQp = tmp[10:13]
    dQc = tmp[13:16]
    conj = tmp[16]
    out = tmp[17]
    _euler_quat(op, Qp, dQp, tmp)
    _euler_quat(o, Qc, dQc, tmp)
    conj[0] = Qp[0]
    for i in range(1, 4):
        conj[i] = -Qp[i]
    _qmul(Qc, conj, out)
    for i in range(3):
        omega[i] = 2.0 * out[1 + i]
    for l in range(3):
        _qmul(dQc[l], conj, out)
        for i in range(3):
            dcur[i, l] = 2.0 * out[1 + i]
    for l in range(3):
        conj[0] = dQp[l, 0]
        for i in range(1, 4):
            conj[i] = -dQp[l, i]
        _qmul(Qc, conj, out)
        for i in range(3):
            dprev[i, l] = 2.0 * out[1 + i]


@_jit
def _tangent(n, P, t1, t2, dt1, dt2, tmp):  # type: ignore[no-untyped-def]
    """The tangent frame of a unit normal and dt_i[a, b] = d t_i,a / d n_b (``geometry.tangent_frame``)."""
    m = tmp[0]
    b1 = tmp[1]
    b2 = tmp[2]
    db1 = tmp[3:6]
    db2 = tmp[6:9]
    for i in range(3):
        m[i] = P[i, 0] * n[0] + P[i, 1] * n[1] + P[i, 2] * n[2]
    x, y, z = m[0], m[1], m[2]
    a = 1.0 / max(1.0 + z, _TANGENT_EPS)
    b = -x * y * a
    a2 = a * a
    ya, xa, xya2 = -y * a, -x * a, x * y * a2
    b1[0], b1[1], b1[2] = 1.0 - x * x * a, b, -x
    b2[0], b2[1], b2[2] = b, 1.0 - y * y * a, -y
    db1[0, 0], db1[0, 1], db1[0, 2] = -2.0 * x * a, 0.0, x * x * a2
    db1[1, 0], db1[1, 1], db1[1, 2] = ya, xa, xya2
    db1[2, 0], db1[2, 1], db1[2, 2] = -1.0, 0.0, 0.0
    db2[0, 0], db2[0, 1], db2[0, 2] = ya, xa, xya2
    db2[1, 0], db2[1, 1], db2[1, 2] = 0.0, -2.0 * y * a, y * y * a2
    db2[2, 0], db2[2, 1], db2[2, 2] = 0.0, -1.0, 0.0
    for j in range(3):
        t1[j] = b1[0] * P[0, j] + b1[1] * P[1, j] + b1[2] * P[2, j]
        t2[j] = b2[0] * P[0, j] + b2[1] * P[1, j] + b2[2] * P[2, j]
    # dt = P^T db P
    for i in range(3):
        for j in range(3):
            s1 = 0.0
            s2 = 0.0
            for a_ in range(3):
                for b_ in range(3):
                    s1 += P[a_, i] * db1[a_, b_] * P[b_, j]
                    s2 += P[a_, i] * db2[a_, b_] * P[b_, j]
            dt1[i, j] = s1
            dt2[i, j] = s2


# ----------------------------------------------------------------------------- the rows


@_jit
def _tangent_pair(t1, t2, gn1, gn2, du, dn):  # type: ignore[no-untyped-def]
    """A rolling row pair's derivative in one variable: t_b . du + gn_b . dn for b = 1, 2, with
    du = d u / d(variable), dn = d n / d(variable) and gn_b = u^T dt_b / dn."""
    a1 = _dot3(t1, du)
    a2 = _dot3(t2, du)
    for i in range(3):
        a1 += gn1[i] * dn[i]
        a2 += gn2[i] * dn[i]
    return a1, a2


@_jit
def _knot(prev, x, last, c, jac, eq, ineq, ejc, ejp, ijc, ijp, s):  # type: ignore[no-untyped-def]
    """The rows of one knot (``ModeConstraints.evaluate``): prev (15,), x (nv,), last flag;
    eq (ne,), ineq (ni,) and, with ``jac``, the zeroed blocks (ne | ni, nv) are written.
    ``s`` is the scratch of ``_Scratch``."""
    r = c.tip_radius
    nc = c.contact.shape[0]
    nr = c.regrasp.shape[0]
    k_f = c.facets.shape[0]
    lastf = 1.0 if last else 0.0
    q = x[0:12]
    o = x[12:15]
    dq = x[15:27]
    q_prev = prev[0:12]
    o_prev = prev[12:15]
    F0 = 27  # first force column
    FE = 27 + 3 * nc  # the pivot force's first column
    DQ = 15
    O = 12

    tip, jpos, jax, col = s.tip, s.jpos, s.jax, s.col
    _fk(q, c.p0, c.axis0, c.axes, c.mat, c.vec, c.base_rot, c.base_pos, c.ring, tip, jpos, jax, col, s.m3)
    R, W, dR = s.R, s.W, s.dR
    _euler(o, R, W, dR)
    # the planned tips' contacts
    n_all, dndp, dde, dnde = s.n, s.dndp, s.dde, s.dnde
    sd = s.sd
    for f in range(3):
        f4 = c.planned4[f]
        sd[f] = _sphere(tip[f4], R, W, c.pivot, c.parts, c.tie, r, n_all[f], dndp[f], dde[f], dnde[f], jac)
    # d n / d q_k = dn/dp c_k and d sd / d q_k = n . c_k, per planned finger (3, 3, 4) and (3, 4)
    dn_dq, dsd_dq = s.dn_dq, s.dsd_dq
    if jac:
        for f in range(3):
            f4 = c.planned4[f]
            for kk in range(4):
                cv = col[f4, kk]
                dsd_dq[f, kk] = _dot3(n_all[f], cv)
                for i in range(3):
                    dn_dq[f, i, kk] = dndp[f, i, 0] * cv[0] + dndp[f, i, 1] * cv[1] + dndp[f, i, 2] * cv[2]

    row = 0
    irow = 0
    v = s.v
    w3 = s.w3
    if nc:
        omega, dom_p0, dom_c0 = s.omega, s.dom_p0, s.dom_c0
        _angular(o_prev, o, omega, dom_p0, dom_c0, s.q4)
        t1, t2, dt1, dt2 = s.t1, s.t2, s.dt1, s.dt2
        rel, pc = s.rel, s.pc
        for j in range(nc):
            f = c.contact[j]
            for i in range(3):
                pc[j, i] = tip[c.planned4[f], i] - r * n_all[f, i]
                rel[j, i] = pc[j, i] - c.pivot[i]
            _tangent(n_all[f], c.pole, t1[j], t2[j], dt1[j], dt2[j], s.m3)

        # 1. contact
        for j in range(nc):
            f = c.contact[j]
            eq[row + j] = sd[f]
            if jac:
                for l in range(3):
                    ejc[row + j, O + l] = dde[f, l]
                for kk in range(4):
                    ejc[row + j, 4 * f + kk] = dsd_dq[f, kk]
        row += nc

        # 2. rolling
        axis_obj = s.axis_obj
        for i in range(3):
            axis_obj[i] = R[i, 2]
        om, dom_c, dom_p = s.om, s.dom_c, s.dom_p
        for j in range(nc):
            f = c.contact[j]
            f4 = c.planned4[f]
            om[:] = omega
            dom_c[:, :] = dom_c0
            dom_p[:, :] = dom_p0
            if f == c.cap and c.cap_in_contact:
                s_ax = _dot3(omega, axis_obj)
                for i in range(3):
                    om[i] = omega[i] - s_ax * axis_obj[i]
                # omega^T daxis (3 angle)
                for l in range(3):
                    w3[l] = omega[0] * dR[0, 2, l] + omega[1] * dR[1, 2, l] + omega[2] * dR[2, 2, l]
                for i in range(3):
                    for l in range(3):
                        pcur = 0.0
                        pprv = 0.0
                        for a in range(3):
                            pa = (1.0 if i == a else 0.0) - axis_obj[i] * axis_obj[a]
                            pcur += pa * dom_c0[a, l]
                            pprv += pa * dom_p0[a, l]
                        dom_c[i, l] = pcur - (s_ax * dR[i, 2, l] + axis_obj[i] * w3[l])
                        dom_p[i, l] = pprv
            axis = jax[f4]
            cl = col[f4]
            delta = s.delta
            for kk in range(4):
                delta[kk] = q[4 * f + kk] - q_prev[4 * f + kk]
            wv = s.wv
            for i in range(3):
                wv[i] = (
                    delta[0] * axis[0, i]
                    + delta[1] * axis[1, i]
                    + delta[2] * axis[2, i]
                    + delta[3] * axis[3, i]
                )
            n = n_all[f]
            u = s.u
            _cross(n, wv, v)
            _cross(om, rel[j], w3)
            for i in range(3):
                u[i] = (
                    (delta[0] * cl[0, i] + delta[1] * cl[1, i] + delta[2] * cl[2, i] + delta[3] * cl[3, i])
                    + r * v[i]
                    - w3[i]
                )
            eq[row + 2 * j] = _dot3(t1[j], u)
            eq[row + 2 * j + 1] = _dot3(t2[j], u)
            if jac:
                # hessian_times: hd_k = a_k x sum_{i>=k} d_i c_i + (sum_{i<k} d_i a_i) x c_k,
                # gd_k = a_k x sum_{i>k} d_i a_i
                hd, gd = s.hd, s.gd
                tail_c, head_a, tail_a = s.tail_c, s.head_a, s.tail_a
                for kk in range(4):
                    for i in range(3):
                        tc = 0.0
                        for jj in range(kk, 4):
                            tc += delta[jj] * cl[jj, i]
                        ha = 0.0
                        for jj in range(kk):
                            ha += delta[jj] * axis[jj, i]
                        ta = 0.0
                        for jj in range(kk + 1, 4):
                            ta += delta[jj] * axis[jj, i]
                        tail_c[i], head_a[i], tail_a[i] = tc, ha, ta
                    _cross(axis[kk], tail_c, hd[kk])
                    _cross(head_a, cl[kk], v)
                    for i in range(3):
                        hd[kk, i] += v[i]
                    _cross(axis[kk], tail_a, gd[kk])
                gn1, gn2 = s.gn1, s.gn2
                for jj in range(3):
                    gn1[jj] = u[0] * dt1[j, 0, jj] + u[1] * dt1[j, 1, jj] + u[2] * dt1[j, 2, jj]
                    gn2[jj] = u[0] * dt2[j, 0, jj] + u[1] * dt2[j, 1, jj] + u[2] * dt2[j, 2, jj]
                du = s.du
                dpc = s.dpc
                for kk in range(4):
                    # d u / d q_k = c_k + hd_k + r (dn_k x w + n x (a_k + gd_k)) - om x dpc_k
                    for i in range(3):
                        w3[i] = dn_dq[f, i, kk]
                        dpc[i] = cl[kk, i] - r * dn_dq[f, i, kk]
                    _cross(w3, wv, v)
                    for i in range(3):
                        w3[i] = axis[kk, i] + gd[kk, i]
                    _cross(n, w3, du)
                    for i in range(3):
                        du[i] = cl[kk, i] + hd[kk, i] + r * (v[i] + du[i])
                    _cross(om, dpc, v)
                    for i in range(3):
                        du[i] -= v[i]
                    a1, a2 = _tangent_pair(t1[j], t2[j], gn1, gn2, du, dn_dq[f, :, kk])
                    ejc[row + 2 * j, 4 * f + kk] = a1
                    ejc[row + 2 * j + 1, 4 * f + kk] = a2
                    # d u / d q_prev,k = -(c_k + r n x a_k)
                    _cross(n, axis[kk], v)
                    for i in range(3):
                        du[i] = -(cl[kk, i] + r * v[i])
                    ejp[row + 2 * j, 4 * f + kk] = _dot3(t1[j], du)
                    ejp[row + 2 * j + 1, 4 * f + kk] = _dot3(t2[j], du)
                for l in range(3):
                    # d u / d o_l = r dn_l x w - dom_c_l x rel - om x dpc_l, dpc_l = -r dn_l
                    for i in range(3):
                        w3[i] = dnde[f, i, l]
                    _cross(w3, wv, du)
                    for i in range(3):
                        du[i] *= r
                        dpc[i] = -r * dnde[f, i, l]
                    for i in range(3):
                        w3[i] = dom_c[i, l]
                    _cross(w3, rel[j], v)
                    for i in range(3):
                        du[i] -= v[i]
                    _cross(om, dpc, v)
                    for i in range(3):
                        du[i] -= v[i]
                    a1, a2 = _tangent_pair(t1[j], t2[j], gn1, gn2, du, dnde[f, :, l])
                    ejc[row + 2 * j, O + l] = a1
                    ejc[row + 2 * j + 1, O + l] = a2
                    # d u / d o_prev,l = -dom_p_l x rel
                    for i in range(3):
                        w3[i] = dom_p[i, l]
                    _cross(w3, rel[j], v)
                    ejp[row + 2 * j, O + l] = -_dot3(t1[j], v)
                    ejp[row + 2 * j + 1, O + l] = -_dot3(t2[j], v)
        row += 2 * nc

        # 3a. force and torque balance about the pivot
        fv = s.fv
        for i in range(3):
            tot = 0.0
            for j in range(nc):
                tot += x[F0 + 3 * j + i]
            eq[row + i] = tot + x[FE + i] + c.gravity[i]
        com_w = s.com_w
        for i in range(3):
            com_w[i] = R[i, 0] * c.com[0] + R[i, 1] * c.com[1] + R[i, 2] * c.com[2]
        _cross(com_w, c.gravity, w3)
        for j in range(nc):
            for i in range(3):
                fv[i] = x[F0 + 3 * j + i]
            _cross(rel[j], fv, v)
            for i in range(3):
                w3[i] += v[i]
        for i in range(3):
            eq[row + 3 + i] = w3[i]
        if jac:
            for i in range(3):
                ejc[row + i, FE + i] = 1.0
                for j in range(nc):
                    ejc[row + i, F0 + 3 * j + i] = 1.0
            # d torque / d o_l = -sum_j f_j x dpc_l - grav x dR_l com
            for l in range(3):
                for i in range(3):
                    w3[i] = dR[i, 0, l] * c.com[0] + dR[i, 1, l] * c.com[1] + dR[i, 2, l] * c.com[2]
                _cross(c.gravity, w3, v)
                for i in range(3):
                    s.acc[i] = -v[i]
                for j in range(nc):
                    f = c.contact[j]
                    for i in range(3):
                        fv[i] = x[F0 + 3 * j + i]
                        w3[i] = -r * dnde[f, i, l]
                    _cross(fv, w3, v)
                    for i in range(3):
                        s.acc[i] -= v[i]
                for i in range(3):
                    ejc[row + 3 + i, O + l] = s.acc[i]
            for j in range(nc):
                f = c.contact[j]
                f4 = c.planned4[f]
                rj = rel[j]
                # [rel]x
                ejc[row + 3, F0 + 3 * j + 1] = -rj[2]
                ejc[row + 3, F0 + 3 * j + 2] = rj[1]
                ejc[row + 4, F0 + 3 * j + 0] = rj[2]
                ejc[row + 4, F0 + 3 * j + 2] = -rj[0]
                ejc[row + 5, F0 + 3 * j + 0] = -rj[1]
                ejc[row + 5, F0 + 3 * j + 1] = rj[0]
                for i in range(3):
                    fv[i] = x[F0 + 3 * j + i]
                for kk in range(4):
                    for i in range(3):
                        w3[i] = col[f4, kk, i] - r * dn_dq[f, i, kk]
                    _cross(fv, w3, v)
                    for i in range(3):
                        ejc[row + 3 + i, 4 * f + kk] = -v[i]
        row += 6

        # 3b. the free cap takes no torque about the axis
        if c.cap_spin:
            j = 0
            for jj in range(nc):
                if c.contact[jj] == c.cap:
                    j = jj
            f = c.cap
            for i in range(3):
                fv[i] = x[F0 + 3 * j + i]
            fx = s.fx
            _cross(rel[j], fv, fx)
            eq[row] = _dot3(axis_obj, fx)
            if jac:
                fa = s.fa
                _cross(fv, axis_obj, fa)
                _cross(axis_obj, rel[j], v)
                for i in range(3):
                    ejc[row, F0 + 3 * j + i] = v[i]
                f4 = c.planned4[f]
                for kk in range(4):
                    tot = 0.0
                    for i in range(3):
                        tot += fa[i] * (col[f4, kk, i] - r * dn_dq[f, i, kk])
                    ejc[row, 4 * f + kk] = tot
                for l in range(3):
                    tot = 0.0
                    for i in range(3):
                        tot += fa[i] * (-r * dnde[f, i, l]) + fx[i] * dR[i, 2, l]
                    ejc[row, O + l] = tot
            row += 1

        # 3c. joint impedance balance: -J_c^T f + K_p (q_prev + dq - q) = 0
        nxf = s.nxf
        for j in range(nc):
            f = c.contact[j]
            f4 = c.planned4[f]
            axis = jax[f4]
            cl = col[f4]
            n = n_all[f]
            for i in range(3):
                fv[i] = x[F0 + 3 * j + i]
            _cross(n, fv, nxf)
            for kk in range(4):
                jtf = _dot3(cl[kk], fv) - r * _dot3(axis[kk], nxf)
                qi = 4 * f + kk
                eq[row + 4 * j + kk] = -jtf + c.kp * (q_prev[qi] + dq[qi] - q[qi])
            if jac:
                fa = s.fa
                ga = s.ga
                for kk in range(4):
                    rr = row + 4 * j + kk
                    for mm in range(4):
                        # d jtf_k / d q_m = H[m,k].f - r G[m,k].(n x f) - r a_k.(dn_m x f)
                        lo, hi = (mm, kk) if mm <= kk else (kk, mm)
                        _cross(fv, axis[lo], fa)
                        hf = _dot3(fa, cl[hi])
                        gg = 0.0
                        if mm < kk:
                            _cross(nxf, axis[mm], ga)
                            gg = _dot3(ga, axis[kk])
                        for i in range(3):
                            w3[i] = dn_dq[f, i, mm]
                        _cross(w3, fv, v)
                        d = hf - r * gg - r * _dot3(v, axis[kk])
                        ejc[rr, 4 * f + mm] = -d - (c.kp if mm == kk else 0.0)
                    for l in range(3):
                        for i in range(3):
                            w3[i] = dnde[f, i, l]
                        _cross(w3, fv, v)
                        ejc[rr, O + l] = r * _dot3(axis[kk], v)
                    _cross(n, axis[kk], v)
                    for i in range(3):
                        ejc[rr, F0 + 3 * j + i] = -(cl[kk, i] + r * v[i])
                    ejc[rr, DQ + 4 * f + kk] = c.kp
                    ejp[rr, 4 * f + kk] = c.kp
        row += 4 * nc

        # 4. friction pyramid and minimum normal force
        g1, g2 = s.g1, s.g2
        for j in range(nc):
            f = c.contact[j]
            n = n_all[f]
            for i in range(3):
                fv[i] = x[F0 + 3 * j + i]
            ft1 = _dot3(t1[j], fv)
            ft2 = _dot3(t2[j], fv)
            fn = -_dot3(n, fv)
            for sf in range(k_f):
                d1, d2 = c.facets[sf, 0], c.facets[sf, 1]
                ineq[irow + k_f * j + sf] = ft1 * d1 + ft2 * d2 - c.mu_facet * fn
            ineq[irow + k_f * nc + j] = c.min_force[j] - fn
            if jac:
                for jj in range(3):
                    g1[jj] = fv[0] * dt1[j, 0, jj] + fv[1] * dt1[j, 1, jj] + fv[2] * dt1[j, 2, jj]
                    g2[jj] = fv[0] * dt2[j, 0, jj] + fv[1] * dt2[j, 1, jj] + fv[2] * dt2[j, 2, jj]
                for sf in range(k_f):
                    rr = irow + k_f * j + sf
                    d1, d2 = c.facets[sf, 0], c.facets[sf, 1]
                    for i in range(3):
                        ejv = d1 * t1[j, i] + d2 * t2[j, i] + c.mu_facet * n[i]
                        ijc[rr, F0 + 3 * j + i] = ejv
                        v[i] = d1 * g1[i] + d2 * g2[i] + c.mu_facet * fv[i]
                    for kk in range(4):
                        ijc[rr, 4 * f + kk] = (
                            v[0] * dn_dq[f, 0, kk] + v[1] * dn_dq[f, 1, kk] + v[2] * dn_dq[f, 2, kk]
                        )
                    for l in range(3):
                        ijc[rr, O + l] = v[0] * dnde[f, 0, l] + v[1] * dnde[f, 1, l] + v[2] * dnde[f, 2, l]
                mr = irow + k_f * nc + j
                for i in range(3):
                    ijc[mr, F0 + 3 * j + i] = n[i]
                for kk in range(4):
                    ijc[mr, 4 * f + kk] = (
                        fv[0] * dn_dq[f, 0, kk] + fv[1] * dn_dq[f, 1, kk] + fv[2] * dn_dq[f, 2, kk]
                    )
                for l in range(3):
                    ijc[mr, O + l] = fv[0] * dnde[f, 0, l] + fv[1] * dnde[f, 1, l] + fv[2] * dnde[f, 2, l]
        irow += (k_f + 1) * nc

        # 3d. pivot force cone
        for sf in range(k_f):
            d1, d2 = c.facets[sf, 0], c.facets[sf, 1]
            ineq[irow + sf] = x[FE] * d1 + x[FE + 1] * d2 - c.mu_pivot * x[FE + 2]
            if jac:
                ijc[irow + sf, FE] = d1
                ijc[irow + sf, FE + 1] = d2
                ijc[irow + sf, FE + 2] = -c.mu_pivot
        irow += k_f

    # 5. cap region
    if c.cap >= 0:
        cf = c.cap
        cf4 = c.planned4[cf]
        e = s.e
        for i in range(3):
            top = (
                c.pivot[i] + R[i, 0] * c.cap_center[0] + R[i, 1] * c.cap_center[1] + R[i, 2] * c.cap_center[2]
            )
            e[i] = tip[cf4, i] - r * n_all[cf, i] - top
        val = _dot3(e, e) - c.cap_region_sq
        mask = 1.0 if c.cap_in_contact else lastf
        ineq[irow] = val if c.cap_in_contact else val * mask
        if jac:
            for kk in range(4):
                tot = 0.0
                for i in range(3):
                    tot += e[i] * (col[cf4, kk, i] - r * dn_dq[cf, i, kk])
                ijc[irow, 4 * cf + kk] = 2.0 * tot * mask
            for l in range(3):
                tot = 0.0
                for i in range(3):
                    dcap = (
                        dR[i, 0, l] * c.cap_center[0]
                        + dR[i, 1, l] * c.cap_center[1]
                        + dR[i, 2, l] * c.cap_center[2]
                    )
                    tot += e[i] * (-r * dnde[cf, i, l] - dcap)
                ijc[irow, O + l] = 2.0 * tot * mask
        irow += 1

    # 6-8. regrasping fingers: free motion, re-contact at T, avoid contact before T
    if nr:
        rc = row + 4 * nr
        for jr in range(nr):
            f = c.regrasp[jr]
            for kk in range(4):
                qi = 4 * f + kk
                eq[row + 4 * jr + kk] = q[qi] - q_prev[qi] - dq[qi]
                if jac:
                    ejc[row + 4 * jr + kk, qi] = 1.0
                    ejc[row + 4 * jr + kk, DQ + qi] = -1.0
                    ejp[row + 4 * jr + kk, qi] = -1.0
            eq[rc + jr] = sd[f] * lastf
            ineq[irow + jr] = (c.avoid_distance - sd[f]) * (1.0 - lastf)
            if jac:
                for kk in range(4):
                    ejc[rc + jr, 4 * f + kk] = dsd_dq[f, kk] * lastf
                    ijc[irow + jr, 4 * f + kk] = -dsd_dq[f, kk] * (1.0 - lastf)
                for l in range(3):
                    ejc[rc + jr, O + l] = dde[f, l] * lastf
                    ijc[irow + jr, O + l] = -dde[f, l] * (1.0 - lastf)
        row += 5 * nr
        irow += nr

    if not nc:  # no finger in contact: the object stays where it is
        for i in range(3):
            eq[row + i] = o[i] - o_prev[i]
            if jac:
                ejc[row + i, O + i] = 1.0
                ejp[row + i, O + i] = -1.0
        row += 3

    # joint limits on the commanded q_prev + dq of the contact fingers
    for j in range(nc):
        f = c.contact[j]
        for kk in range(4):
            qi = 4 * f + kk
            e1 = q_prev[qi] + dq[qi] - c.q_mid[qi]
            ineq[irow + 4 * j + kk] = e1 * e1 - c.q_half_sq[qi]
            if jac:
                ijc[irow + 4 * j + kk, DQ + qi] = 2.0 * e1
                ijp[irow + 4 * j + kk, qi] = 2.0 * e1
    irow += 4 * nc

    # object step (trust region)
    if c.max_step >= 0.0:
        tot = 0.0
        for i in range(3):
            st = o[i] - o_prev[i]
            tot += st * st
            if jac:
                ijc[irow, O + i] = 2.0 * st
                ijp[irow, O + i] = -2.0 * st
        ineq[irow] = tot - c.max_step * c.max_step
        irow += 1

    if c.n_samples:
        irow = _links(c, jac, ineq, ijc, irow, tip, jpos, jax, col, R, W, s)
    return row, irow


@_jit
def _links(c, jac, ineq, ijc, irow, tip, jpos, jax, col, R, W, s):  # type: ignore[no-untyped-def]
    """The link_clearance and finger_clearance rows (``constraints._LinkSpheres``)."""
    ns = c.n_samples
    npts = c.s_finger4.shape[0]
    pts, pj = s.pts, s.pj
    for i in range(npts):
        f4, kk = c.s_finger4[i], c.s_segment[i]
        fr = c.s_frac[i]
        for a in range(3):
            st = jpos[f4, kk, a]
            en = jpos[f4, kk + 1, a] if kk + 1 < 4 else tip[f4, a]
            pts[i, a] = st + fr * (en - st)
        if jac:  # d p / d q_j = a_j x (p - o_j) for the joints j <= segment
            for jj in range(4):
                if jj <= kk:
                    for a in range(3):
                        s.v[a] = pts[i, a] - jpos[f4, jj, a]
                    _cross(jax[f4, jj], s.v, pj[i, jj])
                else:
                    pj[i, jj, :] = 0.0
    no = c.obj_points.shape[0]
    n, dde, dndp, dnde = s.ln, s.lde, s.dndp[0], s.dnde[0]
    for a in range(no):
        i = c.obj_points[a]
        dist = _sphere(pts[i], R, W, c.pivot, c.parts, c.tie, c.link_radius, n, dndp, dde, dnde, False)
        ineq[irow + a] = c.link_distance - dist
        if jac:
            fi = a // ns
            for jj in range(4):
                ijc[irow + a, 4 * fi + jj] = -_dot3(pj[i, jj], n)
            for l in range(3):
                ijc[irow + a, 12 + l] = -dde[l]
    irow += no
    d = s.v
    for pp in range(c.pair_a.shape[0]):
        pa, pb = c.pair_a[pp], c.pair_b[pp]
        P = c.pair_ia.shape[1]
        for e in range(P):
            ia, ib = c.pair_ia[pp, e], c.pair_ib[pp, e]
            for a in range(3):
                xa = pts[ia, a] if ia < npts else tip[ia - npts, a]
                xb = pts[ib, a] if ib < npts else tip[ib - npts, a]
                d[a] = xa - xb
            dist = math.sqrt(_dot3(d, d))
            ineq[irow + e] = c.link_distance + c.pair_radii[pp, e] - dist
            if jac:
                for side in range(2):
                    pf = pa if side == 0 else pb
                    idx = ia if side == 0 else ib
                    sign = -1.0 if side == 0 else 1.0
                    if pf < 0:
                        continue
                    for jj in range(4):
                        if idx < npts:
                            g = _dot3(pj[idx, jj], d)
                        else:
                            g = _dot3(col[idx - npts, jj], d)
                        ijc[irow + e, 4 * pf + jj] = sign * g / dist
        irow += P
    return irow


class _Scratch(NamedTuple):
    """Per-thread working arrays of ``_knot`` (allocated once per call of ``evaluate``)."""

    tip: np.ndarray
    jpos: np.ndarray
    jax: np.ndarray
    col: np.ndarray
    m3: np.ndarray
    R: np.ndarray
    W: np.ndarray
    dR: np.ndarray
    n: np.ndarray
    dndp: np.ndarray
    dde: np.ndarray
    dnde: np.ndarray
    sd: np.ndarray
    v3: np.ndarray
    dn_dq: np.ndarray
    dsd_dq: np.ndarray
    v: np.ndarray
    w3: np.ndarray
    omega: np.ndarray
    dom_p0: np.ndarray
    dom_c0: np.ndarray
    q4: np.ndarray
    t1: np.ndarray
    t2: np.ndarray
    dt1: np.ndarray
    dt2: np.ndarray
    rel: np.ndarray
    pc: np.ndarray
    axis_obj: np.ndarray
    om: np.ndarray
    dom_c: np.ndarray
    dom_p: np.ndarray
    delta: np.ndarray
    wv: np.ndarray
    u: np.ndarray
    hd: np.ndarray
    gd: np.ndarray
    tail_c: np.ndarray
    head_a: np.ndarray
    tail_a: np.ndarray
    gn1: np.ndarray
    gn2: np.ndarray
    du: np.ndarray
    dpc: np.ndarray
    fv: np.ndarray
    com_w: np.ndarray
    acc: np.ndarray
    fx: np.ndarray
    fa: np.ndarray
    ga: np.ndarray
    nxf: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    e: np.ndarray
    pts: np.ndarray
    pj: np.ndarray
    ln: np.ndarray
    lde: np.ndarray


@_jit
def _scratch(npts):  # type: ignore[no-untyped-def]
    z = np.zeros
    return _Scratch(
        z((4, 3)), z((4, 4, 3)), z((4, 4, 3)), z((4, 4, 3)), z((12, 3)),
        z((3, 3)), z((3, 3)), z((3, 3, 3)),
        z((3, 3)), z((3, 3, 3)), z((3, 3)), z((3, 3, 3)), z(3), z((8, 3)),
        z((3, 3, 4)), z((3, 4)), z(3), z(3),
        z(3), z((3, 3)), z((3, 3)), z((18, 4)),
        z((3, 3)), z((3, 3)), z((3, 3, 3)), z((3, 3, 3)), z((3, 3)), z((3, 3)),
        z(3), z(3), z((3, 3)), z((3, 3)), z(4), z(3), z(3),
        z((4, 3)), z((4, 3)), z(3), z(3), z(3), z(3), z(3), z(3), z(3),
        z(3), z(3), z(3), z(3), z(3), z(3), z(3), z(3), z(3), z(3),
        z((max(npts, 1), 3)), z((max(npts, 1), 4, 3)), z(3), z(3),
    )  # fmt: skip


@_jit
def evaluate(
    prev, cur, last, c, jac, eq, ineq, ejc, ejp, ijc, ijp, m0, m1, vals, ptr, col, cols, first, check, outside
):  # type: ignore[no-untyped-def]  # noqa: E501
    """The rows of knots [m0, m1): prev (M, 15), cur (M, nv), last (M,) bool; writes eq (M, ne),
    ineq (M, ni) and, with ``jac``, the derivatives. Returns the (equality, inequality) row counts
    the last knot wrote, for the caller's check.

    Dense (vals of shape (0, 0)): into the zeroed blocks ejc, ejp (M, ne, nv), ijc, ijp (M, ni, nv);
    without ``jac`` the blocks are never indexed (pass (M, 0, 0) arrays).

    Compact (vals (M, nnz), ``jac`` True; the blocks are not used): each knot's rows are written
    into zeroed blocks of its own, of which the entries of the declared sparsity are moved into
    vals[k] in compressed-row order (``solver.structured.Pattern``: row r's entries are
    ptr[r]:ptr[r + 1], at the columns col of [x_t | x_{t-1}[cols]]), which leaves the blocks zero
    again for the next knot; the previous-knot entries of the knots k < first are 0 (the start
    state is data). With ``check``, anything left in the blocks is an entry outside the declared
    sparsity: the first one is recorded in outside = (knot, row, variable, of the previous knot)
    (outside[0] -1: none) and cleared.
    """
    s = _scratch(c.s_finger4.shape[0])
    rows = (-1, -1)
    if vals.shape[0] > 0:
        ne, ni, nv = eq.shape[1], ineq.shape[1], cur.shape[1]
        bc, bp = np.zeros((ne + ni, nv)), np.zeros((ne + ni, nv))
        for m in range(m0, m1):
            rows = _knot(
                prev[m], cur[m], last[m], c, True, eq[m], ineq[m], bc[:ne], bp[:ne], bc[ne:], bp[ne:], s
            )
            v = vals[m]
            start = m < first  # knot 0: its previous state is the start state
            for r in range(ne + ni):
                for e in range(ptr[r], ptr[r + 1]):
                    a = col[e]
                    if a < nv:
                        v[e] = bc[r, a]
                        bc[r, a] = 0.0
                    else:
                        ca = cols[a - nv]
                        v[e] = 0.0 if start else bp[r, ca]
                        bp[r, ca] = 0.0
            if check:
                for r in range(ne + ni):
                    for a in range(nv):
                        if bc[r, a] != 0.0:
                            if outside[0] < 0:
                                outside[0], outside[1], outside[2], outside[3] = m, r, a, 0
                            bc[r, a] = 0.0
                        if bp[r, a] != 0.0:
                            if outside[0] < 0 and not start:
                                outside[0], outside[1], outside[2], outside[3] = m, r, a, 1
                            bp[r, a] = 0.0
        return rows
    for m in range(m0, m1):
        if jac:
            rows = _knot(prev[m], cur[m], last[m], c, True, eq[m], ineq[m], ejc[m], ejp[m], ijc[m], ijp[m], s)
        else:
            rows = _knot(
                prev[m], cur[m], last[m], c, False, eq[m], ineq[m], ejc[0], ejp[0], ijc[0], ijp[0], s
            )
    return rows


@_jit
def trajectory_cost(x, start, goal, w, forces0, cost, grad):  # type: ignore[no-untyped-def]
    """``costs.trajectory_cost`` per particle: x (B, N, T, nv), start (B, 15), goal (B, 3), the
    weights w = (goal_final, goal_running, upright, force, env_force, object_delta, tilt_delta,
    dq, state_to_final, scale); forces (contact and pivot) are columns forces0 .. nv. Writes
    cost (B, N) and grad (B, N, T, nv) (overwritten)."""
    B, N, T, nv = x.shape
    gf, gr, up, wf, we, od, td, wdq, sf, scale = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7], w[8], w[9]
    ne = nv - 3 if forces0 < nv else nv  # the pivot force's first column (none without forces)
    for b in range(B):
        for n in range(N):
            g = grad[b, n]
            g[:, :] = 0.0
            xs = x[b, n]
            c = 0.0
            for t in range(T):
                for i in range(3):
                    e = xs[t, 12 + i] - goal[b, i]
                    wt = gf if t == T - 1 else gr
                    c += wt * e * e
                    g[t, 12 + i] += 2.0 * wt * e
                for i in range(2):
                    c += up * xs[t, 12 + i] * xs[t, 12 + i]
                    g[t, 12 + i] += 2.0 * up * xs[t, 12 + i]
                for k in range(forces0, nv):
                    wt = wf if k < ne else we
                    c += wt * xs[t, k] * xs[t, k]
                    g[t, k] += 2.0 * wt * xs[t, k]
                for i in range(3):
                    prev = start[b, 12 + i] if t == 0 else xs[t - 1, 12 + i]
                    d = xs[t, 12 + i] - prev
                    c += od * d * d
                    g[t, 12 + i] += 2.0 * od * d
                    if t > 0:
                        g[t - 1, 12 + i] -= 2.0 * od * d
                    if i < 2 and td != 0.0:
                        c += td * d * d
                        g[t, 12 + i] += 2.0 * td * d
                        if t > 0:
                            g[t - 1, 12 + i] -= 2.0 * td * d
                for k in range(15, 27):
                    c += wdq * xs[t, k] * xs[t, k]
                    g[t, k] += 2.0 * wdq * xs[t, k]
                if t < T - 1:
                    for k in range(15):
                        e = xs[t, k] - xs[T - 1, k]
                        c += sf * e * e
                        g[t, k] += 2.0 * sf * e
                        g[T - 1, k] -= 2.0 * sf * e
            cost[b, n] = scale * c
            for t in range(T):
                for k in range(nv):
                    g[t, k] *= scale


def compile_all() -> float:
    """Compile ``evaluate`` (one signature: float64 everywhere) or load it from numba's cache, on
    the shipped turn problem with and without Jacobians; returns the seconds it took. ``make
    env`` runs it (``python -m avo_core.task.compiled``), so that no solve waits for the compiler."""
    import time

    from avo_core.config import load_config
    from avo_core.task.problem import make_problem, perturbed_start_states
    from avo_core.task.spec import task_from_config

    t0 = time.perf_counter()
    cfg = load_config(None, {"solver": {"evaluation": "compiled"}})
    start = perturbed_start_states(cfg, 1, 0)
    problem = make_problem(task_from_config(cfg), "turn", start, cfg, horizon=2)
    x = start[:, None, None, :].expand(1, 1, 2, 15)
    x = torch.cat([x, torch.zeros(1, 1, 2, problem.knot_dim - 15, dtype=x.dtype)], -1)
    for jacobians in (True, False):
        ev = problem.evaluate(x, jacobians=jacobians)
        if not bool(torch.isfinite(ev.eq).all()):
            raise RuntimeError("the compiled constraint rows are not finite on their warm-up problem")
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"avo_core.task.compiled: compiled (or loaded from numba's cache) in {compile_all():.1f} s")
