"""Rotation and tilt helpers in numpy: the twins of the torch ones (:mod:`avo_core.objects.rotations`).

The same conventions (tests check they agree): quaternions are (x, y, z, w); XYZ Euler means
R = Rx(phi) Ry(theta) Rz(psi), the screwdriver's pivot joints about x, then y, then z
(docs/FORMULATION.md section 1). For the ROS nodes, the bridges and the simulator, which work per
message and start without torch.
"""

from __future__ import annotations

import math

import numpy as np


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions (x, y, z, w)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_to_euler_xyz(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3) XYZ Euler (phi, theta, psi), R = Rx Ry Rz.

    theta in [-pi/2, pi/2], phi and psi in (-pi, pi].
    """
    r = quat_to_matrix(q)
    theta = np.arcsin(np.clip(r[..., 0, 2], -1.0, 1.0))
    phi = np.arctan2(-r[..., 1, 2], r[..., 2, 2])
    psi = np.arctan2(-r[..., 0, 1], r[..., 0, 0])
    return np.stack([phi, theta, psi], axis=-1)


def euler_xyz_to_quat(e: np.ndarray) -> np.ndarray:
    """(..., 3) XYZ Euler (phi, theta, psi) -> (..., 4) quaternions (x, y, z, w), w >= 0 not enforced."""
    e = np.asarray(e, dtype=float)
    half = e / 2.0
    c, s = np.cos(half), np.sin(half)
    zeros = np.zeros_like(half[..., 0])
    qx = np.stack([s[..., 0], zeros, zeros, c[..., 0]], -1)
    qy = np.stack([zeros, s[..., 1], zeros, c[..., 1]], -1)
    qz = np.stack([zeros, zeros, s[..., 2], c[..., 2]], -1)
    return quat_multiply(quat_multiply(qx, qy), qz)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse, for unit quaternions) of (..., 4) (x, y, z, w)."""
    return np.asarray(q, dtype=float) * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    vq = np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
    return quat_multiply(quat_multiply(q, vq), quat_conjugate(q))[..., :3]


def quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle (rad) between two unit quaternions (4,), 2 acos |<a, b>| (sign-invariant)."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(a, b)))))


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Quaternion xyzw of the rotation vector ``v`` (3,)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = v / angle
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


def tilt_from_vertical(q: np.ndarray) -> np.ndarray:
    """Angle between the body z axis of (..., 4) quaternions and world z, rad."""
    x, y = np.asarray(q, dtype=float)[..., 0], np.asarray(q, dtype=float)[..., 1]
    return np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0))


def tilt_from_euler(euler: np.ndarray) -> np.ndarray:
    """Angle (rad) between the screwdriver axis and the world vertical, XYZ Euler (..., 3) -> (...).

    For R = Rx(phi) Ry(theta) Rz(psi) the axis is R e_z, whose z component is cos(phi) cos(theta).
    """
    e = np.asarray(euler, dtype=float)
    return np.arccos(np.clip(np.cos(e[..., 0]) * np.cos(e[..., 1]), -1.0, 1.0))
