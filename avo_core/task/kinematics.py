"""Fingertip kinematics the contact constraints need beyond positions and Jacobians.

The rolling and joint-balance constraints contain ``J_c(q) v`` and ``J_c(q)^T f`` with the
contact-point Jacobian ``J_c = J_v + r [n]x J_w``; their exact derivatives need the joint
axes and origins along each finger (for ``J_w`` and for dJ/dq). ``avo_core.robots.allegro``
exposes tip positions and translational Jacobians only, so this module runs the same
closed-form recursion over the URDF tables that module parsed (its ``_folded`` tables,
so the geometry still has one source) and also keeps each joint's axis and origin.

For a revolute chain with world axes a_k, origins o_k and tip p, column k of J_v is
c_k = a_k x (p - o_k) and column k of J_w is a_k; their derivatives are
    d c_j / d q_k = a_k x c_j (k <= j),  a_j x c_k (k > j)     (symmetric in j, k)
    d a_j / d q_k = a_k x a_j (k < j),   0 otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from avo_core.robots import allegro

# Planned fingers and their rows in allegro's four-finger tables (index, middle, ring, thumb).
PLANNED_FINGER_ROWS: tuple[int, ...] = tuple(allegro.FINGERS.index(f) for f in allegro.PLANNED_FINGERS)


@dataclass
class FingerFrames:
    """World-frame kinematics of the planned fingers (index, middle, thumb), F = 3.

    tip:  (..., F, 3)    tip-sphere centre p
    axis: (..., F, 4, 3) joint axes a_k
    col:  (..., F, 4, 3) translational Jacobian columns c_k = d p / d q_k
    """

    tip: Tensor
    axis: Tensor
    col: Tensor

    def hessian(self) -> tuple[Tensor, Tensor]:
        """H (..., F, 4, 4, 3): H[k, j] = d c_j / d q_k; G (..., F, 4, 4, 3): G[k, j] = d a_j / d q_k."""
        a = self.axis
        c = self.col
        a_k = a[..., :, None, :]  # (..., F, k, 1, 3)
        a_j = a[..., None, :, :]
        c_k = c[..., :, None, :]
        c_j = c[..., None, :, :]
        low = torch.linalg.cross(a_k.expand_as(c_j + c_k), c_j.expand_as(c_j + c_k), dim=-1)  # k <= j
        high = torch.linalg.cross(a_j.expand_as(c_j + c_k), c_k.expand_as(c_j + c_k), dim=-1)  # k > j
        idx = torch.arange(4, device=a.device)
        upper = (idx[:, None] <= idx[None, :])[..., None]  # (k, j, 1)
        h = torch.where(upper, low, high)
        strict = (idx[:, None] < idx[None, :])[..., None].to(a.dtype)
        g = torch.linalg.cross(a_k.expand_as(a_j + a_k), a_j.expand_as(a_j + a_k), dim=-1) * strict
        return h, g


def finger_frames(hand: allegro.HandModel, q: Tensor) -> FingerFrames:
    """World-frame tip, joint axes and Jacobian columns of the planned fingers: q (..., 16)."""
    if q.ndim < 1 or q.shape[-1] != allegro.N_JOINTS:
        raise ValueError(f"q must have shape (..., {allegro.N_JOINTS}), got {tuple(q.shape)}")
    c0 = allegro._folded(q.dtype, str(q.device))
    rows = list(PLANNED_FINGER_ROWS)
    batch = q.shape[:-1]
    qf = q.reshape(*batch, 4, 4)[..., rows, :]  # (..., F, 4)
    s = torch.sin(qf)
    omc = 1.0 - torch.cos(qf)
    vec = (
        c0.vec[0, rows] + s[..., None] * c0.vec[1, rows] + omc[..., None] * c0.vec[2, rows]
    )  # (..., F, 4, 3)
    rot0 = hand.base_rot  # world <- palm
    r = (rot0 @ c0.r0[rows]).expand(*batch, len(rows), 3, 3)
    p = (c0.p0[rows] @ rot0.T + hand.base_pos).expand(*batch, len(rows), 3)
    mats = c0.mat[:, rows]  # (3, F, 4, 3, 3)
    axes_local = c0.axes[rows]  # (F, 4, 3)
    joint_pos, joint_axis = [], []
    for k in range(4):
        joint_pos.append(p)
        joint_axis.append((r @ axes_local[:, k, :, None])[..., 0])
        p = p + (r @ vec[..., k, :, None])[..., 0]
        if k < 3:
            r = r @ (
                mats[0, :, k]
                + s[..., k, None, None] * mats[1, :, k]
                + omc[..., k, None, None] * mats[2, :, k]
            )
    jp = torch.stack(joint_pos, -2)  # (..., F, 4, 3)
    ja = torch.stack(joint_axis, -2)
    col = torch.linalg.cross(ja, p[..., None, :] - jp, dim=-1)
    return FingerFrames(tip=p, axis=ja, col=col)
