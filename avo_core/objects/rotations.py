"""Rotations for the screwdriver's pose: XYZ Euler angles, quaternions (x, y, z, w), batched.

The screwdriver's URDF chain is ``pivot_x -> pivot_y -> pivot_z`` (roll phi about x, then
pitch theta about the rotated y, then yaw psi about the twice-rotated z), so the object-to-
world rotation is

    R(phi, theta, psi) = Rx(phi) @ Ry(theta) @ Rz(psi).

Quaternions are Hamilton quaternions stored (x, y, z, w), pybullet's and ROS's order.
Every function takes tensors with any leading batch shape.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def _check(x: Tensor, n: int, what: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(f"{what} must be a torch.Tensor of shape (..., {n}), got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{what} must have shape (..., {n}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{what} must be a floating-point tensor, got {x.dtype}")
    return x


def euler_to_matrix(e: Tensor) -> Tensor:
    """R = Rx(phi) Ry(theta) Rz(psi): e (..., 3) = (phi, theta, psi) -> (..., 3, 3) object-to-world."""
    _check(e, 3, "euler")
    return _matrix(torch.sin(e), torch.cos(e))


def _matrix(s: Tensor, c: Tensor) -> Tensor:
    sa, sb, sc = s.unbind(-1)
    ca, cb, cc = c.unbind(-1)
    sasb, casb = sa * sb, ca * sb
    # Rx(a) Ry(b) Rz(c), multiplied out, row-major.
    entries = [
        cb * cc, -cb * sc, sb,
        ca * sc + sasb * cc, ca * cc - sasb * sc, -sa * cb,
        sa * sc - casb * cc, sa * cc + casb * sc, ca * cb,
    ]  # fmt: skip
    return torch.stack(entries, dim=-1).unflatten(-1, (3, 3))


def euler_world_axes(e: Tensor) -> Tensor:
    """World-frame rotation axes of the three pivot joints, as columns: W (..., 3, 3).

    W[..., :, k] is the axis of joint k (x; y after the roll; z after roll and pitch), so the
    object's angular velocity is omega = W @ d e / dt and d R / d e_k = [W_k]x R.
    """
    _check(e, 3, "euler")
    return _axes(torch.sin(e), torch.cos(e))


def _axes(s: Tensor, c: Tensor) -> Tensor:
    sa, sb = s[..., 0], s[..., 1]
    ca, cb = c[..., 0], c[..., 1]
    zero, one = torch.zeros_like(sa), torch.ones_like(sa)
    # Columns e_x, Rx e_y, Rx Ry e_z (= R e_z), written row-major.
    entries = [one, zero, sb, zero, ca, -sa * cb, zero, sa, ca * cb]
    return torch.stack(entries, dim=-1).unflatten(-1, (3, 3))


def euler_to_matrix_and_axes(e: Tensor) -> tuple[Tensor, Tensor]:
    """R (..., 3, 3) and the world joint axes W (..., 3, 3) (see ``euler_world_axes``) together."""
    _check(e, 3, "euler")
    s, c = torch.sin(e), torch.cos(e)
    return _matrix(s, c), _axes(s, c)


def euler_to_matrix_and_jacobian(e: Tensor) -> tuple[Tensor, Tensor]:
    """R (..., 3, 3) and dR (..., 3, 3, 3) with dR[..., i, j, k] = d R_ij / d e_k.

    Uses d R / d e_k = [w_k]x R with w_k the world axis of joint k (``euler_world_axes``).
    """
    r, w = euler_to_matrix_and_axes(e)
    return r, matrix_jacobian(r, w)


def matrix_jacobian(r: Tensor, w: Tensor) -> Tensor:
    """dR (..., 3, 3, 3), dR[..., i, j, k] = d R_ij / d e_k, from R and W of ``euler_to_matrix_and_axes``."""
    # cross(w_k, column j of R) -> (..., k, j, i), then reorder to (..., i, j, k).
    d = torch.linalg.cross(w.transpose(-1, -2)[..., :, None, :], r.transpose(-1, -2)[..., None, :, :], dim=-1)
    return d.permute(*range(d.ndim - 3), -1, -2, -3)


def matrix_to_euler(r: Tensor) -> Tensor:
    """Inverse of ``euler_to_matrix``: (..., 3, 3) -> (..., 3), theta in [-pi/2, pi/2].

    At theta = +-pi/2 (gimbal lock) phi and psi are not separable; psi is then set from the
    remaining rotation and phi = 0 is not enforced (the pair returned reproduces R).
    """
    if not isinstance(r, Tensor) or r.ndim < 2 or r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3), got {tuple(getattr(r, 'shape', ()))}")
    theta = torch.asin(r[..., 0, 2].clamp(-1.0, 1.0))
    phi = torch.atan2(-r[..., 1, 2], r[..., 2, 2])
    psi = torch.atan2(-r[..., 0, 1], r[..., 0, 0])
    return torch.stack([phi, theta, psi], dim=-1)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of (..., 4) quaternions (x, y, z, w); broadcasts."""
    _check(a, 4, "a")
    _check(b, 4, "b")
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        dim=-1,
    )


def quat_conjugate(q: Tensor) -> Tensor:
    """Conjugate (the inverse, for unit quaternions) of (..., 4) (x, y, z, w)."""
    _check(q, 4, "quaternion")
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def euler_to_quat(e: Tensor) -> Tensor:
    """Unit quaternion (..., 4) (x, y, z, w) of R = Rx(phi) Ry(theta) Rz(psi); e (..., 3)."""
    _check(e, 3, "euler")
    h = 0.5 * e
    s, c = torch.sin(h), torch.cos(h)
    zero = torch.zeros_like(h[..., 0])
    qx = torch.stack([s[..., 0], zero, zero, c[..., 0]], dim=-1)
    qy = torch.stack([zero, s[..., 1], zero, c[..., 1]], dim=-1)
    qz = torch.stack([zero, zero, s[..., 2], c[..., 2]], dim=-1)
    return quat_multiply(quat_multiply(qx, qy), qz)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) of a quaternion (..., 4) (x, y, z, w); normalised first."""
    _check(q, 4, "quaternion")
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def quat_to_euler(q: Tensor) -> Tensor:
    """XYZ Euler angles (..., 3) of a quaternion (..., 4) (x, y, z, w); inverse of ``euler_to_quat``."""
    return matrix_to_euler(quat_to_matrix(q))


def quat_angle(a: Tensor, b: Tensor) -> Tensor:
    """Rotation angle (...) between unit quaternions, 2 acos |<a, b>| in [0, pi] (sign-invariant).

    Evaluated as 2 atan2(|vec(a* b)|, |<a, b>|), the same value without acos's loss of
    precision near 0.
    """
    _check(a, 4, "a")
    _check(b, 4, "b")
    rel = quat_multiply(quat_conjugate(a), b)
    return 2.0 * torch.atan2(rel[..., :3].norm(dim=-1), rel[..., 3].abs())


def wrap_angle(x: Tensor) -> Tensor:
    """Angles wrapped to [-pi, pi)."""
    return torch.remainder(x + math.pi, 2.0 * math.pi) - math.pi


def unwrap_yaw(yaw: Tensor, dim: int = -1) -> Tensor:
    """Remove 2 pi jumps along ``dim`` of a yaw sequence (e.g. (B, T)); the first sample is kept."""
    if not isinstance(yaw, Tensor) or not yaw.is_floating_point() or yaw.ndim < 1:
        raise ValueError("yaw must be a floating-point torch.Tensor with a sequence dimension")
    step = wrap_angle(torch.diff(yaw, dim=dim))
    first = yaw.narrow(dim, 0, 1)
    return torch.cat([first, first + torch.cumsum(step, dim=dim)], dim=dim)
