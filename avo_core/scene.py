"""What a 3D viewer draws, as plain arrays: the hand's links at given joints, the screwdriver, plans.

No ROS and no viewer library here (``avo view``, :mod:`avo_ros.view`, turns this into Foxglove
messages). Everything comes from the project's own models, with no copy of the robot:

- the hand: the shipped URDF (:data:`avo_core.robots.allegro.URDF_PATH`): its links, their
  visual shapes (boxes, spheres, cylinders; the URDF has no meshes) and colours, and the joint
  tree (each joint's parent, child, fixed origin and axis); ``palm_link`` sits at
  ``scene.hand.base_pos`` / ``base_quat`` in the world;
- fingertip paths of planned joint trajectories: the planner's own forward kinematics
  (:meth:`avo_core.robots.allegro.HandModel.fingertip_positions`);
- the screwdriver: the planner's object model (:class:`avo_core.objects.screwdriver.Screwdriver`:
  the part cylinders about the pivot), placed at ``scene.screwdriver.pivot_pos`` with a measured
  quaternion or planned XYZ Euler angles.

Transforms are 4x4 homogeneous matrices (float64 numpy): ``T_parent_child`` maps points in the
child frame to the parent frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from avo_core.objects.rotations import euler_to_matrix
from avo_core.objects.screwdriver import PARTS, Screwdriver
from avo_core.robots.allegro import FINGERS, JOINT_NAMES, ROOT_LINK, URDF_PATH, HandModel, quat_xyzw_to_matrix

WORLD_FRAME = "world"
SCREWDRIVER_FRAME = "screwdriver"

RGBA = tuple[float, float, float, float]


def rgba(values: Sequence[float], what: str) -> RGBA:
    """A colour (r, g, b, a), each in [0, 1]; ValueError naming ``what`` otherwise."""
    v = [float(x) for x in values]
    if len(v) != 4 or not all(0.0 <= x <= 1.0 for x in v):
        raise ValueError(f"{what} must be 4 numbers r, g, b, a in [0, 1], got {list(values)}")
    return (v[0], v[1], v[2], v[3])


@dataclass(frozen=True)
class Shape:
    """One visual primitive in its link's frame.

    kind:   "box", "sphere" or "cylinder" (a cylinder's axis is the shape frame's z, as in URDF)
    size:   (3,) extent along x, y, z (box: its sides; sphere: the diameter thrice; cylinder: the
            diameter, the diameter, the length), m
    pose:   (4, 4) shape frame in the link frame
    rgba:   (4,) colour, 0..1
    """

    kind: str
    size: np.ndarray
    pose: np.ndarray
    rgba: RGBA


@dataclass(frozen=True)
class Joint:
    """A URDF joint: ``child`` is at ``origin`` in ``parent``, then turned by q about ``axis``.

    index: position of the joint's angle in ``JOINT_NAMES`` order, None for a fixed joint.
    """

    name: str
    parent: str
    child: str
    origin: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,) unit, in the child frame
    index: int | None


def transform(rotation: np.ndarray, translation: Sequence[float] | np.ndarray) -> np.ndarray:
    """(4, 4) from a rotation (3, 3) and a translation (3,)."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = np.asarray(translation, dtype=float)
    return out


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll), (3, 3)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle`` about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (3, 3)."""
    m = np.asarray(r, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    out = np.asarray(q)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0.0 else out


def quat_from_x_to(v: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) turning the +x axis onto the direction of ``v`` (3,) (an arrow's)."""
    n = float(np.linalg.norm(v))
    if n == 0.0:
        return np.array([0.0, 0.0, 0.0, 1.0])
    d = np.asarray(v, dtype=float) / n
    w = 1.0 + d[0]
    if w < 1e-9:  # opposite to +x: half a turn about z
        return np.array([0.0, 0.0, 1.0, 0.0])
    q = np.array([0.0, -d[2], d[1], w])  # (x cross d, 1 + x . d), normalised
    return q / np.linalg.norm(q)


def _origin(element: Any) -> np.ndarray:
    o = getattr(element, "origin", None)
    xyz = o.xyz if o is not None and o.xyz is not None else (0.0, 0.0, 0.0)
    rpy = o.rpy if o is not None and o.rpy is not None else (0.0, 0.0, 0.0)
    return transform(rpy_matrix(rpy), xyz)


def _shape(visual: Any, colors: Mapping[str, RGBA], where: str) -> Shape:
    g = visual.geometry
    kind = type(g).__name__.lower()
    if kind == "box":
        size = np.asarray(g.size, dtype=float)
    elif kind == "sphere":
        size = np.full(3, 2.0 * float(g.radius))
    elif kind == "cylinder":
        size = np.array([2.0 * float(g.radius), 2.0 * float(g.radius), float(g.length)])
    else:
        raise ValueError(
            f"{URDF_PATH}: {where} has a {kind} visual; the viewer draws boxes, spheres, cylinders"
        )
    material = visual.material
    color: RGBA = (0.5, 0.5, 0.5, 1.0)
    if material is not None:
        if material.color is not None:
            color = rgba(material.color.rgba, f"{URDF_PATH}: {where}'s colour")
        elif material.name in colors:
            color = colors[material.name]
    return Shape(kind=kind, size=size, pose=_origin(visual), rgba=color)


class HandScene:
    """The hand's links and joint tree from the shipped URDF, placed by ``cfg["scene"]["hand"]``.

    ``links``: every link, the root ``palm_link`` first, then in joint order; ``joints``: the
    URDF's joints in tree order (a parent before its children); ``shapes[link]``: its visuals.
    """

    def __init__(self, cfg: Mapping[str, Any]) -> None:
        scene = cfg["scene"] if "scene" in cfg else cfg
        hand = scene["hand"]
        robot = URDF.from_xml_string(URDF_PATH.read_text(encoding="utf-8"))
        if robot.get_root() != ROOT_LINK:
            raise ValueError(f"{URDF_PATH}: root link is '{robot.get_root()}', expected '{ROOT_LINK}'")
        colors = {
            m.name: rgba(m.color.rgba, f"{URDF_PATH}: material '{m.name}'")
            for m in robot.materials
            if m.color is not None
        }
        by_parent: dict[str, list[Any]] = {}
        for j in robot.joints:
            by_parent.setdefault(j.parent, []).append(j)
        joints: list[Joint] = []
        todo = [ROOT_LINK]
        while todo:
            parent = todo.pop(0)
            for j in by_parent.get(parent, []):
                if j.type not in ("revolute", "continuous", "fixed"):
                    raise ValueError(
                        f"{URDF_PATH}: joint '{j.name}' is {j.type}; the viewer moves revolute joints"
                    )
                moving = j.type != "fixed"
                if moving and j.name not in JOINT_NAMES:
                    raise ValueError(
                        f"{URDF_PATH}: joint '{j.name}' is not one of {JOINT_NAMES[0]}..{JOINT_NAMES[-1]}"
                    )
                axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
                joints.append(
                    Joint(
                        name=j.name,
                        parent=j.parent,
                        child=j.child,
                        origin=_origin(j),
                        axis=axis / np.linalg.norm(axis),
                        index=JOINT_NAMES.index(j.name) if moving else None,
                    )
                )
                todo.append(j.child)
        self.joints: tuple[Joint, ...] = tuple(joints)
        self.links: tuple[str, ...] = (ROOT_LINK, *(j.child for j in joints))
        self.shapes: dict[str, tuple[Shape, ...]] = {
            link.name: tuple(_shape(v, colors, f"link '{link.name}'") for v in link.visuals)
            for link in robot.links
        }
        self.base = transform(
            quat_xyzw_to_matrix(hand["base_quat"]).numpy(), [float(v) for v in hand["base_pos"]]
        )  # world -> palm_link
        self.model = HandModel(cfg, dtype=torch.float64)
        self.tip_links: tuple[str, ...] = tuple(f"{f}_tip" for f in FINGERS)

    def _q(self, q: Any) -> np.ndarray:
        arr = np.asarray(q, dtype=float).reshape(-1)
        if arr.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(arr)):
            raise ValueError(
                f"joint positions must be {len(JOINT_NAMES)} finite numbers, got shape {arr.shape}"
            )
        return arr

    def joint_transforms(self, q: Any) -> list[tuple[str, str, np.ndarray]]:
        """(parent, child, T_parent_child) of every joint at ``q`` (16,), world -> palm_link first."""
        qa = self._q(q)
        out = [(WORLD_FRAME, ROOT_LINK, self.base)]
        for j in self.joints:
            t = j.origin
            if j.index is not None:
                t = t @ transform(axis_angle_matrix(j.axis, float(qa[j.index])), (0.0, 0.0, 0.0))
            out.append((j.parent, j.child, t))
        return out

    def world_transforms(self, q: Any) -> dict[str, np.ndarray]:
        """T_world_link (4, 4) of every link at ``q`` (16,)."""
        out: dict[str, np.ndarray] = {WORLD_FRAME: np.eye(4)}
        for parent, child, t in self.joint_transforms(q):
            out[child] = out[parent] @ t
        del out[WORLD_FRAME]
        return out

    def fingertip_paths(self, q: Any) -> np.ndarray:
        """World tip-sphere centres of joint trajectories: q (..., 16) -> (..., 4, 3), FINGERS order,
        from the planner's forward kinematics."""
        qt = torch.as_tensor(np.asarray(q, dtype=float), dtype=torch.float64)
        if qt.ndim < 1 or qt.shape[-1] != len(JOINT_NAMES):
            raise ValueError(
                f"joint trajectories must have shape (..., {len(JOINT_NAMES)}), got {tuple(qt.shape)}"
            )
        return self.model.fingertip_positions(qt).numpy()


class ScrewdriverScene:
    """The screwdriver of the planner's object model: its part cylinders in the object frame and its
    pose (the pivot at ``scene.screwdriver.pivot_pos``, turned by the measured or planned rotation)."""

    def __init__(self, cfg: Mapping[str, Any], colors: Mapping[str, Sequence[float]]) -> None:
        self.model = Screwdriver(cfg, dtype=torch.float64)
        missing = [p for p in PARTS if p not in colors]
        if missing:
            raise ValueError(
                f"screwdriver colours: no colour for {', '.join(missing)} (parts: {', '.join(PARTS)})"
            )
        shapes = []
        for k, part in enumerate(PARTS):
            d, z, half = (
                float(self.model.radius[k]) * 2.0,
                float(self.model.z_mid[k]),
                float(self.model.half[k]),
            )
            color = rgba(colors[part], f"the screwdriver's {part} colour")
            shapes.append(
                Shape(
                    kind="cylinder",
                    size=np.array([d, d, 2.0 * half]),
                    pose=transform(np.eye(3), (0.0, 0.0, z)),
                    rgba=color,
                )
            )
        self.shapes: tuple[Shape, ...] = tuple(shapes)
        self.pivot = self.model.pivot.numpy().copy()  # (3,) world
        self.cap_center = self.model.cap_center.numpy().copy()  # (3,) object frame

    def pose_from_quat(self, quat_xyzw: Sequence[float]) -> np.ndarray:
        """T_world_screwdriver (4, 4) of a measured orientation (x, y, z, w)."""
        return transform(quat_xyzw_to_matrix(list(quat_xyzw)).numpy(), self.pivot)

    def cap_path(self, euler: Any) -> np.ndarray:
        """World positions of the cap's top centre for XYZ Euler angles (..., 3) -> (..., 3)."""
        e = torch.as_tensor(np.asarray(euler, dtype=float), dtype=torch.float64)
        r = euler_to_matrix(e).numpy()
        return r @ self.cap_center + self.pivot
