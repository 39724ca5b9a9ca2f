"""Kinematics of the Allegro V4 right hand: fingertip positions and Jacobians, batched.

The shipped URDF (``URDF_PATH``) is the one source of the hand's geometry. It is parsed by
pytorch-kinematics; from the parsed chain this module takes, per finger, the serial path
``palm_link -> link_{4f} .. link_{4f+3} -> <finger>_tip`` with each joint's axis and fixed
origin, and evaluates it in closed form: four Rodrigues rotations per finger, all fingers
and all leading batch dimensions in one tensor pass, with the geometric Jacobian
(``axis_k x (p_tip - p_k)``) from the same pass. This is what pytorch-kinematics computes,
without its per-frame generality: several times faster than its generic path (timings:
``bench/fk_speed.py``); tests check both against pybullet and finite differences.

Joint order everywhere: ``joint_0.0 .. joint_15.0`` = index 0-3, middle 4-7, ring 8-11,
thumb 12-15. Fingertip order: index, middle, ring, thumb. Positions are tip-sphere centres.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import pytorch_kinematics as pk
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF
from torch import Tensor

# The hand's names and orders live in avo_core.robots.names; re-exported for the robot model's users.
from avo_core.robots.names import FINGER_JOINTS as FINGER_JOINTS
from avo_core.robots.names import FINGERS as FINGERS
from avo_core.robots.names import JOINT_NAMES as JOINT_NAMES
from avo_core.robots.names import N_JOINTS as N_JOINTS
from avo_core.robots.names import PLANNED_FINGERS as PLANNED_FINGERS
from avo_core.robots.names import PLANNED_JOINTS as PLANNED_JOINTS
from avo_core.robots.names import RING_JOINTS as RING_JOINTS
from avo_core.robots.names import TIP_LINKS as TIP_LINKS

URDF_PATH: Path = Path(str(resources.files("avo_core") / "assets" / "allegro_right.urdf"))

ROOT_LINK = "palm_link"


def _urdf_text() -> str:
    return URDF_PATH.read_text(encoding="utf-8")


@functools.lru_cache(maxsize=1)
def build_chain() -> pk.Chain:
    """The pytorch-kinematics chain of the shipped URDF (float32, CPU; ``.to()`` it as needed)."""
    return pk.build_chain_from_urdf(_urdf_text())


def _origin_matrix(xyz: Sequence[float] | None, rpy: Sequence[float] | None) -> list[list[float]]:
    """4x4 homogeneous transform of a URDF origin (R = Rz(yaw) Ry(pitch) Rx(roll)), float64 exact."""
    x, y, z = xyz if xyz is not None else (0.0, 0.0, 0.0)
    r, p, w = rpy if rpy is not None else (0.0, 0.0, 0.0)
    cr, sr, cp, sp, cw, sw = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(w), math.sin(w)
    return [
        [cw * cp, cw * sp * sr - sw * cr, cw * sp * cr + sw * sr, x],
        [sw * cp, sw * sp * sr + cw * cr, sw * sp * cr - cw * sr, y],
        [-sp, cp * sr, cp * cr, z],
        [0.0, 0.0, 0.0, 1.0],
    ]


def _path_to(frame: Any, name: str) -> list[Any] | None:
    if frame.name == name:
        return [frame]
    for child in frame.children:
        sub = _path_to(child, name)
        if sub is not None:
            return [frame, *sub]
    return None


@dataclass(frozen=True)
class _FingerTables:
    """Per-finger serial-chain constants (float64, CPU), read from the parsed URDF.

    static: (4, 5, 4, 4) fixed transforms: [0] palm -> joint 0 frame, [k] joint k-1 -> joint k,
            [4] joint 3 -> tip centre (fixed joints on the way folded in).
    axes:   (4, 4, 3) joint axes in their own frames.
    """

    static: Tensor
    axes: Tensor


@functools.lru_cache(maxsize=1)
def _finger_tables() -> _FingerTables:
    chain = build_chain()
    robot = URDF.from_xml_string(_urdf_text())
    if chain._root.name != ROOT_LINK:
        raise ValueError(f"{URDF_PATH}: root link is '{chain._root.name}', expected '{ROOT_LINK}'")
    names = chain.get_joint_parameter_names()
    if tuple(names) != JOINT_NAMES:
        raise ValueError(f"{URDF_PATH}: joints {names}, expected {list(JOINT_NAMES)} in this order")
    statics, axes = [], []
    for finger, tip in zip(FINGERS, TIP_LINKS, strict=True):
        path = _path_to(chain._root, tip)
        if path is None:
            raise ValueError(f"{URDF_PATH}: no link '{tip}' below '{ROOT_LINK}'")
        acc = torch.eye(4, dtype=torch.float64)
        seg_static, seg_axes, seen = [], [], []
        for frame in path[1:]:
            j = robot.joint_map[frame.joint.name]
            origin = j.origin
            xyz, rpy = (origin.xyz, origin.rpy) if origin is not None else (None, None)
            acc = acc @ torch.tensor(_origin_matrix(xyz, rpy), dtype=torch.float64)
            if frame.joint.joint_type == "revolute":
                seg_static.append(acc)
                seg_axes.append(frame.joint.axis.to(torch.float64))
                seen.append(names.index(frame.joint.name))
                acc = torch.eye(4, dtype=torch.float64)
            elif frame.joint.joint_type != "fixed":
                raise ValueError(f"{URDF_PATH}: joint '{frame.joint.name}' is {frame.joint.joint_type}")
        seg_static.append(acc)
        if tuple(seen) != FINGER_JOINTS[finger]:
            raise ValueError(
                f"{URDF_PATH}: {finger} chain moves joints {seen}, expected {FINGER_JOINTS[finger]}"
            )
        statics.append(torch.stack(seg_static))
        axes.append(torch.stack(seg_axes))
    return _FingerTables(static=torch.stack(statics), axes=torch.stack(axes))


@dataclass(frozen=True)
class _Folded:
    """Chain constants on one dtype/device, folded for the FK recursion.

    With K_k the skew matrix of joint k's axis, S_k the fixed transform after joint k and
    Rodrigues' R_k(q) = I + sin q K + (1 - cos q) K^2, one step of the recursion is
        r_{k+1} = r_k (A_k + s B_k + (1 - c) C_k),   p_{k+1} = p_k + r_k (a_k + s b_k + (1 - c) c_k)
    with A = rot(S), B = K A, C = K^2 A and a = pos(S), b = K a, c = K^2 a. The constant
    palm -> joint-0 rotation r_0 is multiplied into the k = 0 entries, so step 0 needs no product.
    """

    p0: Tensor  # (4, 3) joint-0 origins in the palm, per finger
    axis0: Tensor  # (4, 3) joint-0 axes in the palm
    axes: Tensor  # (4, 4, 3) joint axes in their own frames
    mat: Tensor  # (3, 4, 4, 3, 3) A, B, C (k = 0 entries premultiplied by r_0)
    vec: Tensor  # (3, 4, 4, 3)    a, b, c (k = 0 entries premultiplied by r_0)


@functools.lru_cache(maxsize=16)
def _folded(dtype: torch.dtype, device: str) -> _Folded:
    t = _finger_tables()
    rot = t.static[..., :3, :3]  # (4, 5, 3, 3)
    pos = t.static[..., :3, 3]  # (4, 5, 3)
    ax, ay, az = t.axes.unbind(-1)
    zero = torch.zeros_like(ax)
    skew = torch.stack(
        [
            torch.stack([zero, -az, ay], -1),
            torch.stack([az, zero, -ax], -1),
            torch.stack([-ay, ax, zero], -1),
        ],
        -2,
    )  # (4, 4, 3, 3)
    skew2 = skew @ skew
    a_mat, a_vec = rot[:, 1:], pos[:, 1:]
    mat = torch.stack([a_mat, skew @ a_mat, skew2 @ a_mat])
    vec = torch.stack([a_vec, (skew @ a_vec[..., None])[..., 0], (skew2 @ a_vec[..., None])[..., 0]])
    r0 = rot[:, 0]  # (4, 3, 3)
    mat[:, :, 0] = r0 @ mat[:, :, 0]
    vec[:, :, 0] = (r0 @ vec[:, :, 0, :, None])[..., 0]
    axis0 = (r0 @ t.axes[:, 0, :, None])[..., 0]

    def on(x: Tensor) -> Tensor:
        return x.to(dtype=dtype, device=device).contiguous()

    return _Folded(p0=on(pos[:, 0]), axis0=on(axis0), axes=on(t.axes), mat=on(mat), vec=on(vec))


def joint_limits(
    dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"
) -> tuple[Tensor, Tensor]:
    """Lower and upper joint limits (16,), (16,) in radians, read from the URDF."""
    lo, hi = build_chain().get_joint_limits()
    return (torch.tensor(lo, dtype=dtype, device=device), torch.tensor(hi, dtype=dtype, device=device))


def _check_q(q: Any, n: int = N_JOINTS, what: str = "q") -> Tensor:
    if not isinstance(q, Tensor):
        raise ValueError(f"{what} must be a torch.Tensor of shape (..., {n}), got {type(q).__name__}")
    if q.ndim < 1 or q.shape[-1] != n:
        raise ValueError(f"{what} must have shape (..., {n}), got {tuple(q.shape)}")
    if q.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{what} must be float32 or float64, got {q.dtype}")
    return q


def _chain(q: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Closed-form FK of all four fingers in the palm frame.

    q (..., 16) -> tips (..., 4, 3) and, with_jacobian, joint origins and unit axes (..., 4, 4, 3)
    (finger, joint). Written for few tensor operations: each is cheap, and on a busy CPU
    their count dominates.
    """
    c0 = _folded(q.dtype, str(q.device))
    batch = q.shape[:-1]
    qf = q.reshape(*batch, 4, 4)  # (..., finger, joint): joints are finger-contiguous (checked at parse)
    s = torch.sin(qf)[..., None]  # (..., 4, 4, 1)
    omc = 1.0 - torch.cos(qf)[..., None]
    vec = c0.vec[0] + s * c0.vec[1] + omc * c0.vec[2]  # (..., 4, 4, 3): step k's offset in frame k
    if with_jacobian:
        # Right-hand sides of steps 1..3: [offset | joint axis], one product per step gives both.
        rhs = torch.cat([vec[..., 1:, :, None], c0.axes[:, 1:, :, None].expand(*batch, 4, 3, 3, 1)], dim=-1)
    p = c0.p0 + vec[..., 0, :]  # (..., 4, 3) joint-1 origin (step 0 is premultiplied)
    s1, o1 = s[..., None], omc[..., None]  # (..., 4, 4, 1, 1)
    r = c0.mat[0, :, 0] + s1[..., 0, :, :] * c0.mat[1, :, 0] + o1[..., 0, :, :] * c0.mat[2, :, 0]
    joint_pos, joint_axis = [c0.p0.expand(*batch, 4, 3)], [c0.axis0.expand(*batch, 4, 3)]
    for k in range(1, 4):
        if with_jacobian:
            both = r @ rhs[..., k - 1, :, :]  # (..., 4, 3, 2)
            joint_pos.append(p)
            joint_axis.append(both[..., 1])
            p = p + both[..., 0]
        else:
            p = p + (r @ vec[..., k, :, None])[..., 0]
        if k < 3:
            r = r @ (
                c0.mat[0, :, k] + s1[..., k, :, :] * c0.mat[1, :, k] + o1[..., k, :, :] * c0.mat[2, :, k]
            )
    if not with_jacobian:
        return p, None, None
    return p, torch.stack(joint_pos, -2), torch.stack(joint_axis, -2)


def _columns(tip: Tensor, joint_pos: Tensor, joint_axis: Tensor) -> Tensor:
    """Translational Jacobian columns a_k x (p - o_k): (..., 4 finger, 4 joint, 3)."""
    return torch.linalg.cross(joint_axis, tip[..., None, :] - joint_pos, dim=-1)


def _fk(q: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
    """Tips (..., 4, 3) and, with_jacobian, their Jacobians (..., 4, 3, 16), palm frame."""
    p, jp, ja = _chain(q, with_jacobian)
    if jp is None or ja is None:
        return p, None
    batch = q.shape[:-1]
    cols = _columns(p, jp, ja)
    # Finger f's 4 columns go to block f of the 16: write the (f, g = f) diagonal of (..., f, 3, g, k).
    jac = torch.zeros(*batch, 4, 3, 4, 4, dtype=q.dtype, device=q.device)
    jac.diagonal(dim1=-4, dim2=-2).copy_(cols.permute(*range(len(batch)), -1, -2, -3))
    return p, jac.reshape(*batch, 4, 3, N_JOINTS)


@dataclass
class FingerFrames:
    """Per-finger serial-chain quantities (finger order index, middle, ring, thumb).

    tip:        (..., 4, 3)     tip-sphere centres
    joint_pos:  (..., 4, 4, 3)  joint origins [finger, joint k]
    joint_axis: (..., 4, 4, 3)  unit joint axes; also the angular Jacobian columns of the tip
    col:        (..., 4, 4, 3)  translational Jacobian columns a_k x (tip - o_k)
    """

    tip: Tensor
    joint_pos: Tensor
    joint_axis: Tensor
    col: Tensor


def finger_frames(q: Tensor) -> FingerFrames:
    """Tips, joint origins/axes and Jacobian columns of every finger in ``palm_link``: q (..., 16).

    The tip's full Jacobian of finger f w.r.t. its own joints FINGER_JOINTS[f] is
    [col; joint_axis] (translation; rotation), which is what the Jacobian of the sphere's
    contact point p - r n, J_c = J_v + r [n]x J_w (n fixed), and its derivatives need.
    """
    p, jp, ja = _chain(_check_q(q), with_jacobian=True)
    assert jp is not None and ja is not None
    return FingerFrames(tip=p, joint_pos=jp, joint_axis=ja, col=_columns(p, jp, ja))


def fingertip_positions(q: Tensor) -> Tensor:
    """Tip-sphere centres in ``palm_link``: q (..., 16) rad -> (..., 4, 3) m (index, middle, ring, thumb)."""
    return _fk(_check_q(q), with_jacobian=False)[0]


def fingertip_jacobians(q: Tensor) -> tuple[Tensor, Tensor]:
    """Tip centres and their Jacobians in ``palm_link``.

    q (..., 16) -> pos (..., 4, 3), jac (..., 4, 3, 16) with jac[..., f, :, j] = d pos[..., f, :] / d q_j.
    """
    p, jac = _fk(_check_q(q), with_jacobian=True)
    assert jac is not None
    return p, jac


def quat_xyzw_to_matrix(quat: Sequence[float], dtype: torch.dtype = torch.float64) -> Tensor:
    """Rotation matrix (3, 3) of a quaternion (x, y, z, w); normalised first (config values are rounded)."""
    qt = torch.as_tensor(quat, dtype=torch.float64)
    norm = float(qt.norm())
    if qt.shape != (4,) or not math.isfinite(norm) or norm < 1e-6:
        raise ValueError(
            f"quaternion must be 4 finite numbers (x, y, z, w) with non-zero norm, got {list(quat)}"
        )
    x, y, z, w = (qt / norm).tolist()
    m = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.tensor(m, dtype=dtype)


class HandModel:
    """The hand placed in the world: ``palm_link`` at ``cfg["scene"]["hand"]`` base_pos / base_quat.

    ``cfg`` is the loaded config (``load_config()``) or its ``scene`` section. All outputs are
    in the world frame and in the model's dtype/device; inputs must match them.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any],
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        scene = cfg["scene"] if "scene" in cfg else cfg
        hand = scene["hand"]
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.device = torch.empty(0, device=device).device  # canonical form: "cuda" -> cuda:0
        self.dtype = dtype
        pos = [float(v) for v in hand["base_pos"]]
        if len(pos) != 3:
            raise ValueError(f"scene.hand.base_pos must have 3 numbers, got {hand['base_pos']}")
        self.base_pos = torch.tensor(pos, dtype=dtype, device=self.device)  # (3,)
        self.base_rot = quat_xyzw_to_matrix(hand["base_quat"]).to(dtype=dtype, device=self.device)  # (3, 3)
        self.tip_radius = float(hand["fingertip_radius"])
        ring = [float(v) for v in hand["ring_hold"]]
        if len(ring) != 4:
            raise ValueError(f"scene.hand.ring_hold must have 4 numbers, got {hand['ring_hold']}")
        self.ring_hold = torch.tensor(ring, dtype=dtype, device=self.device)  # (4,)
        self.lower, self.upper = joint_limits(dtype, self.device)  # (16,), (16,)
        # Fraction of each finger's distal segment (joint 3 to the tip centre) that is solid link,
        # the rest being the fingertip (scene.hand.links; the URDF's collision boxes end there).
        from avo_core.robots.urdf_gen import distal_solid_fractions

        self.distal_solid = torch.tensor(
            distal_solid_fractions(hand), dtype=dtype, device=self.device
        )  # (4,)
        self._planned = torch.tensor(PLANNED_JOINTS, device=self.device)
        self._planned_tips = torch.tensor([FINGERS.index(f) for f in PLANNED_FINGERS], device=self.device)

    def _check(self, q: Tensor, n: int = N_JOINTS, what: str = "q") -> Tensor:
        _check_q(q, n, what)
        if q.dtype != self.dtype or q.device != self.device:
            raise ValueError(
                f"{what} is {q.dtype} on {q.device}; this HandModel is {self.dtype} on {self.device}: "
                f"convert with .to(dtype={self.dtype}, device='{self.device}')"
            )
        return q

    def full_joints(self, q_planned: Tensor) -> Tensor:
        """Insert the held ring joints: q_planned (..., 12) in PLANNED_JOINTS order -> q (..., 16)."""
        self._check(q_planned, len(PLANNED_JOINTS), "q_planned")
        ring = self.ring_hold.expand(*q_planned.shape[:-1], 4)
        return torch.cat([q_planned[..., :8], ring, q_planned[..., 8:]], dim=-1)

    def palm_to_world(self, p_palm: Tensor) -> Tensor:
        """Points (..., 3) in ``palm_link`` -> world (..., 3)."""
        return p_palm @ self.base_rot.T + self.base_pos

    def world_to_palm(self, p_world: Tensor) -> Tensor:
        """Points (..., 3) in the world -> ``palm_link`` (..., 3)."""
        return (p_world - self.base_pos) @ self.base_rot

    def fingertip_positions(self, q: Tensor) -> Tensor:
        """World tip-sphere centres: q (..., 16) -> (..., 4, 3) (index, middle, ring, thumb)."""
        p, _ = _fk(self._check(q), with_jacobian=False)
        return self.palm_to_world(p)

    def fingertip_jacobians(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """World tip centres (..., 4, 3) and Jacobians (..., 4, 3, 16) for q (..., 16)."""
        p, jac = _fk(self._check(q), with_jacobian=True)
        assert jac is not None
        return self.palm_to_world(p), self.base_rot @ jac

    def planned_fingertips(self, q_planned: Tensor) -> tuple[Tensor, Tensor]:
        """World tips and Jacobians of the planned fingers w.r.t. the planned joints.

        q_planned (..., 12) in PLANNED_JOINTS order (ring held at ``ring_hold``) ->
        pos (..., 3, 3) for PLANNED_FINGERS (index, middle, thumb), jac (..., 3, 3, 12).
        """
        pos, jac = self.fingertip_jacobians(self.full_joints(q_planned))
        jac = jac.index_select(-3, self._planned_tips).index_select(-1, self._planned)
        return pos.index_select(-2, self._planned_tips), jac

    def finger_frames(self, q: Tensor) -> FingerFrames:
        """``finger_frames`` in the world frame: q (..., 16) -> FingerFrames (world)."""
        ff = finger_frames(self._check(q))
        rt = self.base_rot.T
        return FingerFrames(
            tip=self.palm_to_world(ff.tip),
            joint_pos=self.palm_to_world(ff.joint_pos),
            joint_axis=ff.joint_axis @ rt,
            col=ff.col @ rt,
        )
