"""Small batched geometry the task's constraints need, each with its exact derivative.

- the XYZ Euler quaternion Q(o) = qx(roll) qy(pitch) qz(yaw) (the screwdriver's pivot
  joints about x, then y, then z, as ``avo_core.objects.rotations``) with dQ/do;
- the object's angular displacement between two knots from quaternions,
  omega = 2 vec((Q_t - Q_{t-1}) Q_{t-1}^*) = 2 vec(Q_t Q_{t-1}^*), with d omega / d o;
- a smooth orthonormal tangent frame (t1, t2) of a unit normal n and its derivative
  (Duff et al.'s branch-free basis, turned so that its one singular normal is
  TANGENT_POLE = (1, 1, -1)/sqrt(3): pointing down and sideways, a direction the
  screwdriver's normals take only on the lower rims of shaft and handle, where no finger
  makes contact; the cap top (+z), the handle side (horizontal) and even the handle's
  bottom face (-z) stay far from it).

Quaternions here are (w, x, y, z), Hamilton product. Every function broadcasts over
leading dimensions ``(...)``.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor


def skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) with skew(v) @ u = v x u."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )


def cross(a: Tensor, b: Tensor) -> Tensor:
    """a x b over the last dim, broadcasting (elementwise: far faster than linalg.cross on CPU)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


# quat_mul's terms: a_k times b permuted and signed, for k = x, y, z (the w term is a_w b).
_QUAT_PERM = (1, 0, 3, 2, 2, 3, 0, 1, 3, 2, 1, 0)
_QUAT_SIGN = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 1.0, 1.0)


@functools.lru_cache(maxsize=8)
def _quat_terms(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    return (
        torch.tensor(_QUAT_PERM, dtype=torch.long, device=device),
        torch.tensor(_QUAT_SIGN, dtype=dtype, device=device),
    )


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z).

    Each component is the four-term sum of the textbook formula, left to right
    (w = aw bw - ax bx - ay by - az bz, ...), written as a_w b + a_x B_x + a_y B_y + a_z B_z
    with B_k = b permuted and signed: the same roundings (x - y is x + (-y)), in a few
    tensor operations instead of thirty.
    """
    perm, sign = _quat_terms(b.dtype, b.device)
    bb = (b.index_select(-1, perm) * sign).unflatten(-1, (3, 4))  # (..., 3, 4)
    aw, ax, ay, az = a[..., None].unbind(-2)  # (..., 1) each
    return aw * b + ax * bb[..., 0, :] + ay * bb[..., 1, :] + az * bb[..., 2, :]


def quat_conj(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def euler_quaternion(o: Tensor) -> tuple[Tensor, Tensor]:
    """Q(o) = qx(o0) qy(o1) qz(o2) and dQ/do.

    o (..., 3) -> Q (..., 4) (w, x, y, z), dQ (..., 3, 4) with dQ[..., k, :] = dQ / d o_k.
    The seven products are two batched ``quat_mul`` calls (elementwise, so the same bits as
    one call each): on the CPU the count of small tensor operations is what costs.
    """
    h = 0.5 * o
    c = torch.cos(h)
    s = torch.sin(h)
    zero = torch.zeros_like(c[..., 0])

    def axis_quats(cos: Tensor, sin: Tensor) -> Tensor:
        """The axis quaternions (cos_k, sin_k on axis k) of the three angles, (3, ..., 4)."""
        cs, ss = cos.unbind(-1), sin.unbind(-1)
        return torch.stack(
            [
                torch.stack([cs[0], ss[0], zero, zero], -1),
                torch.stack([cs[1], zero, ss[1], zero], -1),
                torch.stack([cs[2], zero, zero, ss[2]], -1),
            ]
        )

    qs = axis_quats(c, s)
    dqs = 0.5 * axis_quats(-s, c)
    # [q0 q1, dq0 q1, q0 dq1], then [(q0 q1) q2, (dq0 q1) q2, (q0 dq1) q2, (q0 q1) dq2].
    first = quat_mul(torch.stack([qs[0], dqs[0], qs[0]]), torch.stack([qs[1], qs[1], dqs[1]]))
    q01 = first[0]
    second = quat_mul(torch.cat([first, q01[None]]), torch.stack([qs[2], qs[2], qs[2], dqs[2]]))
    return second[0], torch.stack([second[1], second[2], second[3]], -2)


def angular_displacement(o_prev: Tensor, o_cur: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """World-frame angular displacement from orientation o_prev to o_cur (XYZ Euler, (..., 3)).

    omega = 2 vec(Q(o_cur) Q(o_prev)^*) (first order in the rotation between them).
    Returns omega (..., 3), d omega / d o_prev (..., 3, 3), d omega / d o_cur (..., 3, 3)
    (row = component of omega, column = angle).
    """
    o_prev, o_cur = torch.broadcast_tensors(o_prev, o_cur)
    q, dq = euler_quaternion(torch.stack([o_prev, o_cur]))
    conj = quat_conj(torch.cat([q[0, ..., None, :], dq[0]], -2))  # [Q_prev^*, dQ_prev^*] (..., 4, 4)
    qp_conj = conj[..., :1, :]
    qc = q[1, ..., None, :]
    # One product for [Q_cur Q_prev^*, dQ_cur Q_prev^*, Q_cur dQ_prev^*]: (..., 7, 4).
    left = torch.cat([qc, dq[1], qc.expand(*qc.shape[:-2], 3, 4)], -2)
    right = torch.cat([qp_conj, qp_conj.expand(*qc.shape[:-2], 3, 4), conj[..., 1:, :]], -2)
    prod = 2.0 * quat_mul(left, right)[..., 1:]  # (..., 7, 3)
    omega = prod[..., 0, :]
    d_cur = prod[..., 1:4, :]  # (..., 3 angle, 3)
    d_prev = prod[..., 4:7, :]
    return omega, d_prev.transpose(-1, -2), d_cur.transpose(-1, -2)


_S3, _S2, _S6 = 3.0**0.5, 2.0**0.5, 6.0**0.5
# Rows u1, u2, -pole: a rotation taking TANGENT_POLE to -z (u1 x u2 = -pole).
_POLE_ROT = (
    (1.0 / _S2, -1.0 / _S2, 0.0),
    (1.0 / _S6, 1.0 / _S6, 2.0 / _S6),
    (-1.0 / _S3, -1.0 / _S3, 1.0 / _S3),
)
TANGENT_POLE = (1.0 / _S3, 1.0 / _S3, -1.0 / _S3)


def _basis_about_z(m: Tensor, eps: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Duff et al.'s basis of a unit m (..., 3), singular at m = -z, and d t / d m."""
    x, y, z = m.unbind(-1)
    a = 1.0 / (1.0 + z).clamp_min(eps)
    b = -x * y * a
    zero = torch.zeros_like(x)
    one = torch.ones_like(x)
    a2 = a * a
    ya, xa, xya2 = -y * a, -x * a, x * y * a2  # shared by dt1's second row and dt2's first
    # One stack: t1, t2, then dt[..., i, j] = d t_i / d m_j of t1 and t2, row-major.
    # fmt: off
    entries = [
        one - x * x * a, b, -x,
        b, one - y * y * a, -y,
        -2 * x * a, zero, x * x * a2,  ya, xa, xya2,  -one, zero, zero,
        ya, xa, xya2,  zero, -2 * y * a, y * y * a2,  zero, -one, zero,
    ]
    # fmt: on
    out = torch.stack(entries, -1)
    return (
        out[..., 0:3],
        out[..., 3:6],
        out[..., 6:15].unflatten(-1, (3, 3)),
        out[..., 15:24].unflatten(-1, (3, 3)),
    )


@functools.lru_cache(maxsize=8)
def _pole_rotation(dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.tensor(_POLE_ROT, dtype=dtype, device=device)


def tangent_frame(n: Tensor, eps: float = 1e-9) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Tangent vectors of a unit normal and their derivatives with respect to n.

    n (..., 3) -> t1, t2 (..., 3) with (t1, t2, n) right-handed orthonormal for |n| = 1, and
    dt1, dt2 (..., 3, 3) with dt[..., i, j] = d t_i / d n_j. Smooth except at n = TANGENT_POLE.
    With P the fixed rotation taking the pole to -z: t_i(n) = P^T b_i(P n), dt_i = P^T db_i P.
    """
    rot = _pole_rotation(n.dtype, n.device)
    lead = n.shape[:-1]
    m = (n.reshape(-1, 3) @ rot.T).reshape(*lead, 3)
    b1, b2, db1, db2 = _basis_about_z(m, eps)
    t = (torch.stack([b1, b2]).reshape(-1, 3) @ rot).reshape(2, *lead, 3)
    dt = (rot.T @ torch.stack([db1, db2]).reshape(-1, 3, 3) @ rot).reshape(2, *lead, 3, 3)
    return t[0], t[1], dt[0], dt[1]
