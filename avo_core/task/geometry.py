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


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_conj(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def euler_quaternion(o: Tensor) -> tuple[Tensor, Tensor]:
    """Q(o) = qx(o0) qy(o1) qz(o2) and dQ/do.

    o (..., 3) -> Q (..., 4) (w, x, y, z), dQ (..., 3, 4) with dQ[..., k, :] = dQ / d o_k.
    """
    h = 0.5 * o
    c = torch.cos(h)
    s = torch.sin(h)
    zero = torch.zeros_like(c[..., 0])

    def axis_quat(k: int, ck: Tensor, sk: Tensor) -> Tensor:
        parts = [ck, zero, zero, zero]
        parts[1 + k] = sk
        return torch.stack(parts, -1)

    qs = [axis_quat(k, c[..., k], s[..., k]) for k in range(3)]
    dqs = [0.5 * axis_quat(k, -s[..., k], c[..., k]) for k in range(3)]
    q01 = quat_mul(qs[0], qs[1])
    q = quat_mul(q01, qs[2])
    dq = torch.stack(
        [
            quat_mul(quat_mul(dqs[0], qs[1]), qs[2]),
            quat_mul(quat_mul(qs[0], dqs[1]), qs[2]),
            quat_mul(q01, dqs[2]),
        ],
        -2,
    )
    return q, dq


def angular_displacement(o_prev: Tensor, o_cur: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """World-frame angular displacement from orientation o_prev to o_cur (XYZ Euler, (..., 3)).

    omega = 2 vec(Q(o_cur) Q(o_prev)^*) (first order in the rotation between them).
    Returns omega (..., 3), d omega / d o_prev (..., 3, 3), d omega / d o_cur (..., 3, 3)
    (row = component of omega, column = angle).
    """
    qp, dqp = euler_quaternion(o_prev)
    qc, dqc = euler_quaternion(o_cur)
    qp_conj = quat_conj(qp)
    omega = 2.0 * quat_mul(qc, qp_conj)[..., 1:]
    d_cur = 2.0 * quat_mul(dqc, qp_conj[..., None, :])[..., 1:]  # (..., 3 angle, 3)
    d_prev = 2.0 * quat_mul(qc[..., None, :], quat_conj(dqp))[..., 1:]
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
    t1 = torch.stack([one - x * x * a, b, -x], -1)
    t2 = torch.stack([b, one - y * y * a, -y], -1)
    a2 = a * a
    # dt[..., i, j] = d t_i / d m_j.
    dt1 = torch.stack(
        [
            torch.stack([-2 * x * a, zero, x * x * a2], -1),
            torch.stack([-y * a, -x * a, x * y * a2], -1),
            torch.stack([-one, zero, zero], -1),
        ],
        -2,
    )
    dt2 = torch.stack(
        [
            torch.stack([-y * a, -x * a, x * y * a2], -1),
            torch.stack([zero, -2 * y * a, y * y * a2], -1),
            torch.stack([zero, -one, zero], -1),
        ],
        -2,
    )
    return t1, t2, dt1, dt2


def tangent_frame(n: Tensor, eps: float = 1e-9) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Tangent vectors of a unit normal and their derivatives with respect to n.

    n (..., 3) -> t1, t2 (..., 3) with (t1, t2, n) right-handed orthonormal for |n| = 1, and
    dt1, dt2 (..., 3, 3) with dt[..., i, j] = d t_i / d n_j. Smooth except at n = TANGENT_POLE.
    With P the fixed rotation taking the pole to -z: t_i(n) = P^T b_i(P n), dt_i = P^T db_i P.
    """
    rot = torch.tensor(_POLE_ROT, dtype=n.dtype, device=n.device)
    lead = n.shape[:-1]
    m = (n.reshape(-1, 3) @ rot.T).reshape(*lead, 3)
    b1, b2, db1, db2 = _basis_about_z(m, eps)
    t1 = (b1.reshape(-1, 3) @ rot).reshape(*lead, 3)
    t2 = (b2.reshape(-1, 3) @ rot).reshape(*lead, 3)
    dt1 = rot.T @ db1.reshape(-1, 3, 3) @ rot
    dt2 = rot.T @ db2.reshape(-1, 3, 3) @ rot
    return t1, t2, dt1.reshape(*lead, 3, 3), dt2.reshape(*lead, 3, 3)
