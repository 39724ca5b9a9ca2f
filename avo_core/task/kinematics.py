"""Fingertip kinematics the contact constraints need beyond positions and Jacobians.

The rolling and joint-balance constraints contain ``J_c(q) v`` and ``J_c(q)^T f`` with the
contact-point Jacobian ``J_c = J_v + r [n]x J_w``; their exact derivatives need the joint
axes and origins along each finger (for ``J_w`` and for dJ/dq). ``avo_core.robots.allegro``
exposes tip positions and translational Jacobians only, so this module reads the same URDF
(``allegro.URDF_PATH``, the one source of the geometry) and runs the serial recursion
palm -> joint 0..3 -> tip per planned finger, keeping each joint's axis and origin. A test
checks it against ``HandModel.fingertip_jacobians``.

For a revolute chain with world axes a_k, origins o_k and tip p, column k of J_v is
c_k = a_k x (p - o_k) and column k of J_w is a_k; their derivatives are
    d c_j / d q_k = a_k x c_j (k <= j),  a_j x c_k (k > j)     (symmetric in j, k)
    d a_j / d q_k = a_k x a_j (k < j),   0 otherwise.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF
from torch import Tensor

from avo_core.robots import allegro
from avo_core.task.geometry import cross, matmul_const, skew


def _origin(xyz: list[float] | None, rpy: list[float] | None) -> Tensor:
    """4x4 transform of a URDF origin, R = Rz(yaw) Ry(pitch) Rx(roll), float64."""
    x, y, z = xyz if xyz is not None else (0.0, 0.0, 0.0)
    r, p, w = rpy if rpy is not None else (0.0, 0.0, 0.0)
    cr, sr, cp, sp, cw, sw = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(w), math.sin(w)
    return torch.tensor(
        [
            [cw * cp, cw * sp * sr - sw * cr, cw * sp * cr + sw * sr, x],
            [sw * cp, sw * sp * sr + cw * cr, sw * sp * cr - cw * sr, y],
            [-sp, cp * sr, cp * cr, z],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=torch.float64,
    )


@functools.lru_cache(maxsize=1)
def _chain_tables() -> tuple[Tensor, Tensor]:
    """Per planned finger: static transforms (F, 5, 4, 4) and joint axes (F, 4, 3), float64.

    static[f, k] (k < 4) maps joint k-1's rotated frame (the palm for k = 0) to joint k's frame;
    static[f, 4] maps joint 3's rotated frame to the tip-sphere centre. Fixed joints are folded in.
    """
    robot = URDF.from_xml_string(allegro.URDF_PATH.read_text(encoding="utf-8"))
    statics, axes = [], []
    for finger in allegro.PLANNED_FINGERS:
        tip = f"{finger}_tip"
        names = robot.get_chain(allegro.ROOT_LINK, tip, joints=True, links=False)
        acc = torch.eye(4, dtype=torch.float64)
        seg, ax, moved = [], [], []
        for name in names:
            j = robot.joint_map[name]
            origin = j.origin
            acc = acc @ _origin(*((origin.xyz, origin.rpy) if origin is not None else (None, None)))
            if j.type == "revolute":
                seg.append(acc)
                ax.append(torch.tensor(j.axis, dtype=torch.float64))
                moved.append(allegro.JOINT_NAMES.index(name))
                acc = torch.eye(4, dtype=torch.float64)
            elif j.type != "fixed":
                raise ValueError(
                    f"{allegro.URDF_PATH}: joint '{name}' is {j.type}; expected revolute or fixed"
                )
        seg.append(acc)
        if tuple(moved) != allegro.FINGER_JOINTS[finger]:
            raise ValueError(
                f"{allegro.URDF_PATH}: {finger} chain moves joints {moved}, "
                f"expected {allegro.FINGER_JOINTS[finger]}"
            )
        statics.append(torch.stack(seg))
        axes.append(torch.stack(ax))
    return torch.stack(statics), torch.stack(axes)


@functools.lru_cache(maxsize=16)
def _folded(dtype: torch.dtype, device: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Recursion constants: static rotations (F, 5, 3, 3) and offsets (F, 5, 3), axes (F, 4, 3) and
    the Rodrigues matrices (2, F, 4, 3, 3) = (K, K^2) of each joint axis."""
    static, axes = _chain_tables()
    k = skew(axes)
    rod = torch.stack([k, k @ k])

    def on(x: Tensor) -> Tensor:
        return x.to(dtype=dtype, device=device).contiguous()

    return on(static[..., :3, :3]), on(static[..., :3, 3]), on(axes), on(rod)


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
        low = cross(a_k, c_j)  # k <= j
        high = cross(a_j, c_k)  # k > j
        idx = torch.arange(4, device=a.device)
        upper = (idx[:, None] <= idx[None, :])[..., None]  # (k, j, 1)
        h = torch.where(upper, low, high)
        strict = (idx[:, None] < idx[None, :])[..., None].to(a.dtype)
        g = cross(a_k, a_j) * strict
        return h, g

    def hessian_times(self, delta: Tensor) -> tuple[Tensor, Tensor]:
        """sum_j H[k, j] delta_j and sum_j G[k, j] delta_j, (..., F, 4, 3) each, for delta (..., F, 4).

        Without forming H: sum_j H[k,j] d_j = a_k x sum_{j>=k} d_j c_j + (sum_{j<k} d_j a_j) x c_k
        and sum_j G[k,j] d_j = a_k x sum_{j>k} d_j a_j.
        """
        a, c = self.axis, self.col
        dc = delta[..., None] * c
        da = delta[..., None] * a
        tail_c = dc.flip(-2).cumsum(-2).flip(-2)  # sum_{j >= k}
        incl_a = da.cumsum(-2)
        head_a = incl_a - da  # sum_{j < k}
        tail_a = incl_a[..., -1:, :] - incl_a  # sum_{j > k}
        return cross(a, tail_c) + cross(head_a, c), cross(a, tail_a)

    def hessian_dot(self, f: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
        """H[m, k] . f and G[m, k] . g, (..., F, 4 m, 4 k) each, for vectors f, g (..., F, 3).

        (a_m x c_k) . f = c_k . (f x a_m): one small product per finger, then the symmetric
        fill H[m, k] = H[k, m] below the diagonal; G is strictly upper triangular.
        """
        a, c = self.axis, self.col
        x = cross(f[..., None, :], a) @ c.transpose(-1, -2)  # [m, k] = (a_m x c_k) . f
        hf = torch.triu(x) + torch.tril(x.transpose(-1, -2), -1)
        y = cross(g[..., None, :], a) @ a.transpose(-1, -2)  # [m, k] = (a_m x a_k) . g
        return hf, torch.triu(y, 1)


def finger_frames(hand: allegro.HandModel, q: Tensor) -> FingerFrames:
    """World-frame tip, joint axes and Jacobian columns of the planned fingers: q (..., 16)."""
    if q.ndim < 1 or q.shape[-1] != allegro.N_JOINTS:
        raise ValueError(f"q must have shape (..., {allegro.N_JOINTS}), got {tuple(q.shape)}")
    srot, spos, axes, rod = _folded(q.dtype, str(q.device))
    batch = q.shape[:-1]
    nf = len(allegro.PLANNED_FINGERS)
    qf = torch.stack(
        [q[..., list(allegro.FINGER_JOINTS[f])] for f in allegro.PLANNED_FINGERS], -2
    )  # (..., F, 4)
    s = torch.sin(qf)[..., None, None]
    omc = (1.0 - torch.cos(qf))[..., None, None]
    r = hand.base_rot.expand(*batch, nf, 3, 3)  # world <- palm
    p = hand.base_pos.expand(*batch, nf, 3)
    joint_pos, joint_axis = [], []
    for k in range(4):
        p = p + _mv(r, spos[:, k])
        r = matmul_const(r, srot[:, k])  # joint k's frame
        joint_pos.append(p)
        joint_axis.append(_mv(r, axes[:, k]))
        r = (
            r
            + matmul_const(r, rod[0, :, k]) * s[..., k, :, :]
            + matmul_const(r, rod[1, :, k]) * omc[..., k, :, :]
        )
    p = p + _mv(r, spos[:, 4])
    jp = torch.stack(joint_pos, -2)  # (..., F, 4, 3)
    ja = torch.stack(joint_axis, -2)
    col = cross(ja, p[..., None, :] - jp)
    return FingerFrames(tip=p, axis=ja, col=col)


def _mv(m: Tensor, v: Tensor) -> Tensor:
    return (m @ v[..., None])[..., 0]
