"""The pybullet world: the Allegro hand turning a pivoting screwdriver.

One :class:`ScrewdriverEnv` is one pybullet client (DIRECT unless ``gui=True``). Every
pybullet call passes ``physicsClientId``, so several worlds can live in one process
(:mod:`sim_bridge.batched`). The design notes (docs/SIMULATION.md; "trap N" below is item N
of its section 2) explain the choices:

- Joints: explicit PD torque ``tau = K_p (q* - q) - K_d qd + g(q)`` at ``dt`` with the
  default motors off, extra link inertia (reflected motor inertia) that keeps the explicit
  PD stable, and gravity compensation from inverse dynamics with the gravity expressed in
  the hand's base frame (pybullet trap 2). The stiffness is ``scene.hand.kp``, the number the
  planner's torque balance uses.
- Screwdriver: pivot joints x, y, z with motors off and the damping of the scene applied
  semi-implicitly, ``tau = -b v / (1 + dt b / I)`` (trap 4); implicit cylinders (trap 5);
  a free cap; friction on both bodies (trap 7). Every hand link collides with it and with the
  other fingers' links (trap 6: filtering all but the tips hid real physics; a real hand's
  phalanges push the handle, so nothing is filtered): the links' boxes are the official
  description's, their distal ends where its meshes end (``scene.hand.links``).
- Reset (docs/FORMULATION.md section 7): joints around the nominal grasp, small tilt, uniform yaw;
  the grasp fingers start ``approach_gap`` outside the surface and close in onto targets that
  press with ``press_force`` (``dq = J^T (-F n) / K_p``) while a fixture holds the
  screwdriver; then the fixture lets go, the grasp settles and infeasible starts are
  re-sampled with a seed derived from ``(seed, attempt)``.

Observations are :class:`Observation` objects: attribute access (``obs.q``) and key access
(``obs["q"]``) both work. ``fingertip_distance`` is the signed distance of each tip sphere
to the screwdriver from the planner's closed-form geometry (``avo_core.objects.screwdriver``)
at the simulated tip centres and pivot angles; it agrees with pybullet's collision shapes
(``getClosestPoints``, used while placing the fingers at reset) within ~0.04 mm on the
handle and shaft; pybullet's contact with the 1 mm thin cap disk is off by up to ~0.9 mm.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
import torch

import avo_core
from avo_core.config import section
from avo_core.config.schema import Sim as SimSettings
from avo_core.objects.rotations_np import tilt_from_euler
from avo_core.objects.screwdriver import Screwdriver
from avo_core.robots.names import FINGERS, JOINT_NAMES
from avo_core.robots.urdf_gen import allegro_urdf, screwdriver_urdf
from avo_core.task.outcome import DropRule

OBJECT_JOINTS: tuple[str, ...] = ("pivot_x", "pivot_y", "pivot_z")
CAP_JOINT = "cap_joint"
ASSETS_DIR = Path(avo_core.__file__).resolve().parent / "assets"
HAND_URDF = ASSETS_DIR / "allegro_right.urdf"
SCREWDRIVER_URDF = ASSETS_DIR / "screwdriver.urdf"

# Self-collision of the hand: every pair of links but a link and its parent, which overlap at
# their joint by construction (pybullet's URDF_USE_SELF_COLLISION_EXCLUDE_PARENT).
_SELF_COLLISION_EXCLUSION = p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT

# Query radius of getClosestPoints (m): a tip farther away than this reports +inf.
_CLOSEST_QUERY = 1.0
# Query radius of the reset's link-clearance check (m).
_LINK_QUERY = 0.01


class InfeasibleStartError(RuntimeError):
    """No feasible start state was found for a seed within the configured attempts."""


@dataclass
class Observation:
    """The world after a reset or one action. Attribute and key access: ``obs.q == obs["q"]``.

    Shapes: ``q, qd, q_target, tau`` (16,) in ``joint_0.0..joint_15.0`` order;
    ``fingertip_pos`` (4, 3) world, fingers (index, middle, ring, thumb);
    ``fingertip_distance`` (4,) signed (m, negative = penetration);
    ``contact_normal_force`` (4,) summed normal force of each tip on the screwdriver (N);
    ``contact_normal`` (4, 3) unit outward surface normal at each tip's contact (zero if none);
    ``object_euler`` (3,) XYZ Euler = pivot joint angles (roll, pitch, yaw), yaw unwrapped
    (continuous joint); ``object_euler_rate`` (3,); ``object_quat`` (4,) xyzw of the
    screwdriver frame (origin at the pivot) in the world; ``max_link_penetration`` (m) the
    deepest contact of a non-tip hand link with the screwdriver, or between two hand links,
    since the reset (pybullet's contact distance, sign flipped: 0 with no such contact), and
    ``max_link_penetration_link`` where it was ("link_7", "link_3/link_7"; "" with none).
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    q_target: np.ndarray
    tau: np.ndarray
    object_euler: np.ndarray
    object_euler_rate: np.ndarray
    object_quat: np.ndarray
    cap_angle: float
    fingertip_pos: np.ndarray
    fingertip_distance: np.ndarray
    contact_normal_force: np.ndarray
    contact_normal: np.ndarray
    tilt: float
    max_tilt: float
    dropped: bool
    max_link_penetration: float
    max_link_penetration_link: str

    def __getitem__(self, key: str) -> Any:
        if key not in self.keys():
            raise KeyError(f"Observation has no field '{key}'; fields: {', '.join(self.keys())}")
        return getattr(self, key)

    def __contains__(self, key: object) -> bool:
        return key in self.keys()

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.keys()}


@dataclass
class SimState:
    """Positions, velocities and targets that :meth:`ScrewdriverEnv.set_state` restores.

    ``object_joints`` / ``object_joint_velocities`` (3,) are the pivot joints (x, y, z).
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    q_target: np.ndarray
    object_joints: np.ndarray
    object_joint_velocities: np.ndarray
    cap_angle: float
    cap_velocity: float
    max_tilt: float
    max_link_penetration: float = 0.0
    max_link_penetration_link: str = ""


def tilt_of(euler: np.ndarray) -> float:
    """Angle (rad) between the screwdriver axis and the world z axis for XYZ Euler angles."""
    return float(tilt_from_euler(euler))


def drop_check(obs: Observation, cfg: dict[str, Any]) -> bool:
    """docs/FORMULATION.md section 9: dropped if the tilt ever exceeded the limit or, at the end of a
    task, a grasp fingertip is farther than ``sim.drop.max_fingertip_distance`` from the surface
    (:class:`avo_core.task.outcome.DropRule`)."""
    fingers = cfg["sim"]["reset"]["grasp_fingers"]
    dist = np.array([obs.fingertip_distance[FINGERS.index(f)] for f in fingers])
    return bool(DropRule.from_config(cfg).dropped(np.asarray(obs.max_tilt), dist))


class ScrewdriverEnv:
    """The hand and screwdriver in one pybullet client.

    ``env = ScrewdriverEnv(cfg)``; ``obs = env.reset(seed=3)``; ``obs = env.step(q_target)``
    where ``q_target`` (16,) is held for ``cfg["sim"]["action_duration"]`` seconds.
    """

    def __init__(self, cfg: dict[str, Any], gui: bool = False) -> None:
        if "sim" not in cfg or "scene" not in cfg:
            raise ValueError("ScrewdriverEnv needs the loaded config with 'sim' and 'scene' sections")
        self.cfg = cfg
        self.sim: SimSettings = section(cfg, "sim")  # kinds and ranges checked by the schema
        sim, scene = self.sim, cfg["scene"]
        self.dt = sim.dt
        self.kp = float(scene["hand"]["kp"])
        self.kd = sim.impedance.kd
        added = sim.impedance.added_inertia
        if added < 1.6 * self.kd * self.dt:
            raise ValueError(
                f"sim.impedance.added_inertia {added} is below 1.6 kd dt = {1.6 * self.kd * self.dt:.3g}: "
                "the explicit PD would be unstable; raise it or lower kd / dt"
            )
        self.substeps = max(1, round(sim.action_duration / self.dt))
        unknown = [f for f in sim.reset.grasp_fingers if f not in FINGERS]
        if unknown:
            raise ValueError(
                f"sim.reset.grasp_fingers names unknown fingers {unknown}; choose from {FINGERS}"
            )
        self._gravity = np.asarray(sim.gravity, dtype=float)
        if gui:
            if not os.environ.get("DISPLAY"):
                raise RuntimeError("gui=True needs a display (DISPLAY is not set); use gui=False")
            self.cid = p.connect(p.GUI)
        else:
            self.cid = p.connect(p.DIRECT)
        if self.cid < 0:
            raise RuntimeError("pybullet could not connect a physics client")
        self._build()
        self._ext_force = np.zeros((4, 3))
        self.steps = 0
        self.max_tilt = 0.0
        self.max_link_penetration = 0.0
        self.max_link_penetration_link = ""
        self.q_target = self._nominal.copy()
        self._tau = np.zeros(16)
        self.last_seed: int | None = None
        self.reset_attempts = 0

    # ----------------------------------------------------------------------------- world
    def _build(self) -> None:
        c = self.cid
        sim, scene = self.sim, self.cfg["scene"]
        p.resetSimulation(physicsClientId=c)
        p.setTimeStep(self.dt, physicsClientId=c)
        p.setGravity(*self._gravity, physicsClientId=c)
        p.setPhysicsEngineParameter(
            numSolverIterations=sim.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        hand = scene["hand"]
        self._base_quat = np.asarray(hand["base_quat"], dtype=float)
        # The shipped URDFs, or ones generated for a config whose hand links or screwdriver differ.
        hand_text = allegro_urdf(hand)
        text = screwdriver_urdf(scene["screwdriver"])
        with tempfile.TemporaryDirectory(prefix="avo_sim_") as tmp:
            hand_path = HAND_URDF
            if not (hand_path.exists() and hand_path.read_text(encoding="utf-8") == hand_text):
                hand_path = Path(tmp) / "allegro_right.urdf"
                hand_path.write_text(hand_text, encoding="utf-8")
            # Every link collides: with the screwdriver, and with the links of the other fingers
            # (self-collision, except between a link and its parent, which touch at their joint).
            self.hand = p.loadURDF(
                str(hand_path),
                hand["base_pos"],
                self._base_quat.tolist(),
                useFixedBase=True,
                flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION | _SELF_COLLISION_EXCLUSION,
                physicsClientId=c,
            )
            path = SCREWDRIVER_URDF
            if not (path.exists() and path.read_text(encoding="utf-8") == text):
                path = Path(tmp) / "screwdriver.urdf"
                path.write_text(text, encoding="utf-8")
            self.obj = p.loadURDF(
                str(path),
                scene["screwdriver"]["pivot_pos"],
                [0.0, 0.0, 0.0, 1.0],
                useFixedBase=True,
                flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER,
                physicsClientId=c,
            )
        self._base_rot = np.asarray(
            p.getMatrixFromQuaternion(self._base_quat.tolist(), physicsClientId=c)
        ).reshape(3, 3)

        joints = {}
        links = {}
        for j in range(p.getNumJoints(self.hand, physicsClientId=c)):
            info = p.getJointInfo(self.hand, j, physicsClientId=c)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        missing = [n for n in JOINT_NAMES if n not in joints]
        if missing:
            raise RuntimeError(f"{HAND_URDF.name} lacks joints {missing}")
        self._hj = [joints[n] for n in JOINT_NAMES]
        self._tips = [links[f"{f}_tip"] for f in FINGERS]
        self._link_names = {j: name for name, j in links.items()}
        self._link_names[-1] = "palm_link"
        tips = set(self._tips)
        self._non_tip_links = [
            j for j in range(-1, p.getNumJoints(self.hand, physicsClientId=c)) if j not in tips
        ]
        self.lower = np.array([p.getJointInfo(self.hand, j, physicsClientId=c)[8] for j in self._hj])
        self.upper = np.array([p.getJointInfo(self.hand, j, physicsClientId=c)[9] for j in self._hj])
        self.effort = np.array([p.getJointInfo(self.hand, j, physicsClientId=c)[10] for j in self._hj])

        ojoints = {}
        for j in range(p.getNumJoints(self.obj, physicsClientId=c)):
            info = p.getJointInfo(self.obj, j, physicsClientId=c)
            ojoints[info[1].decode()] = j
        self._oj = [ojoints[n] for n in OBJECT_JOINTS]
        self._cap = ojoints[CAP_JOINT]
        self._shaft_link = self._oj[2]
        self._handle_link = ojoints["handle_joint"]

        # Dynamics: no built-in damping anywhere, added inertia on the moving hand links.
        added = sim.impedance.added_inertia
        for j in self._hj:
            inertia = p.getDynamicsInfo(self.hand, j, physicsClientId=c)[2]
            p.changeDynamics(
                self.hand,
                j,
                localInertiaDiagonal=[x + added for x in inertia],
                linearDamping=0.0,
                angularDamping=0.0,
                jointDamping=0.0,
                physicsClientId=c,
            )
        for j in range(-1, p.getNumJoints(self.obj, physicsClientId=c)):
            p.changeDynamics(
                self.obj, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=c
            )
        # Friction: pybullet multiplies the two coefficients, so each side gets sqrt(mu).
        mu_side = math.sqrt(float(scene["friction"]["fingertip_object"]))
        for t in self._tips:
            p.changeDynamics(self.hand, t, lateralFriction=mu_side, physicsClientId=c)
        # The other links meet the screwdriver with scene.friction.link_object (pybullet's product).
        link_side = float(scene["friction"]["link_object"]) / mu_side
        for j in self._non_tip_links:
            p.changeDynamics(self.hand, j, lateralFriction=link_side, physicsClientId=c)
        for j in range(-1, p.getNumJoints(self.obj, physicsClientId=c)):
            p.changeDynamics(
                self.obj,
                j,
                lateralFriction=mu_side,
                rollingFriction=sim.object.rolling_friction,
                spinningFriction=sim.object.spinning_friction,
                physicsClientId=c,
            )
        # Default velocity motors off (trap 3).
        p.setJointMotorControlArray(
            self.hand, self._hj, p.VELOCITY_CONTROL, forces=[0.0] * 16, physicsClientId=c
        )
        self._release_fixture()
        p.setJointMotorControl2(self.obj, self._cap, p.VELOCITY_CONTROL, force=0.0, physicsClientId=c)

        # Pivot damping, semi-implicit with the joint-space inertia (trap 4).
        sd = scene["screwdriver"]
        self._obj_damping = np.array(
            [float(sd["damping_roll_pitch"]), float(sd["damping_roll_pitch"]), float(sd["damping_yaw"])]
        )
        n_dof = len(self._oj) + 1
        mass = np.asarray(p.calculateMassMatrix(self.obj, [0.0] * n_dof, physicsClientId=c))
        inertia = np.array([mass[i, i] for i in range(3)])
        self._obj_damping_eff = self._obj_damping / (1.0 + self.dt * self._obj_damping / inertia)

        self._geometry = Screwdriver(self.cfg, dtype=torch.float64)
        self._tip_radius = float(hand["fingertip_radius"])
        n = [float(x) for x in hand["nominal_grasp"]]
        if len(n) != 16:
            raise ValueError(f"scene.hand.nominal_grasp has {len(n)} values, expected 16")
        self._nominal = np.array(n)
        self._ring_hold = np.asarray(hand["ring_hold"], dtype=float)
        # A visual-only stripe on the handle, so videos show the yaw (no collision, no mass).
        r = float(sd["handle_radius"])
        stripe = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=[0.0015, 0.003, 0.45 * float(sd["handle_length"])],
            rgbaColor=[1.0, 0.85, 0.1, 1.0],
            physicsClientId=c,
        )
        self._stripe = p.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=stripe, physicsClientId=c
        )
        self._stripe_offset = [r, 0.0, 0.5 * float(sd["handle_length"])]
        self._clean_state = p.saveState(physicsClientId=c)

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if getattr(self, "cid", -1) >= 0:
            try:
                p.disconnect(physicsClientId=self.cid)
            except p.error:
                pass
            self.cid = -1

    def __enter__(self) -> ScrewdriverEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may already be gone
            pass

    # ------------------------------------------------------------------------ low level
    def _hold_fixture(self, euler: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.obj,
            self._oj,
            p.POSITION_CONTROL,
            targetPositions=[float(x) for x in euler],
            forces=[self.sim.reset.fixture_max_torque] * 3,
            physicsClientId=self.cid,
        )
        self._fixture = True

    def _release_fixture(self) -> None:
        p.setJointMotorControlArray(
            self.obj, self._oj, p.VELOCITY_CONTROL, forces=[0.0] * 3, physicsClientId=self.cid
        )
        self._fixture = False

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Hand joint positions and velocities, (16,) each."""
        return self._joint_state()

    def object_quat(self) -> np.ndarray:
        """Orientation xyzw (4,) of the screwdriver frame (origin at the pivot) in the world."""
        ls = p.getLinkState(
            self.obj, self._shaft_link, computeForwardKinematics=True, physicsClientId=self.cid
        )
        return np.asarray(ls[5])

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        js = p.getJointStates(self.hand, self._hj, physicsClientId=self.cid)
        return np.array([s[0] for s in js]), np.array([s[1] for s in js])

    def _object_state(self) -> tuple[np.ndarray, np.ndarray]:
        js = p.getJointStates(self.obj, self._oj, physicsClientId=self.cid)
        return np.array([s[0] for s in js]), np.array([s[1] for s in js])

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """Joint torques (16,) that hold the fingers against gravity at ``q``."""
        c = self.cid
        g_base = self._base_rot.T @ self._gravity  # fixed base: ID uses the base frame (trap 2)
        p.setGravity(*g_base, physicsClientId=c)
        tau = p.calculateInverseDynamics(self.hand, q.tolist(), [0.0] * 16, [0.0] * 16, physicsClientId=c)
        p.setGravity(*self._gravity, physicsClientId=c)
        return np.asarray(tau)

    def _substep(self) -> None:
        c = self.cid
        q, qd = self._joint_state()
        tau = self.kp * (self.q_target - q) - self.kd * qd
        imp = self.sim.impedance
        if imp.gravity_compensation:
            tau += self.gravity_torque(q)
        if imp.clamp_to_effort_limits:
            tau = np.clip(tau, -self.effort, self.effort)
        self._tau = tau
        p.setJointMotorControlArray(
            self.hand, self._hj, p.TORQUE_CONTROL, forces=tau.tolist(), physicsClientId=c
        )
        oq, oqd = self._object_state()
        self.max_tilt = max(self.max_tilt, tilt_of(oq))
        if not self._fixture:
            p.setJointMotorControlArray(
                self.obj,
                self._oj,
                p.TORQUE_CONTROL,
                forces=(-self._obj_damping_eff * oqd).tolist(),
                physicsClientId=c,
            )
        if np.any(self._ext_force):
            for i, link in enumerate(self._tips):
                if np.any(self._ext_force[i]):
                    pos = p.getLinkState(self.hand, link, computeForwardKinematics=True, physicsClientId=c)[4]
                    p.applyExternalForce(
                        self.hand, link, self._ext_force[i].tolist(), pos, p.WORLD_FRAME, physicsClientId=c
                    )
        p.stepSimulation(physicsClientId=c)
        self.steps += 1
        self._track_link_contacts()

    def _track_link_contacts(self) -> None:
        """Update the deepest non-tip contact with the screwdriver, and between hand links."""
        c = self.cid
        tips = self._tips
        deepest, where = self.max_link_penetration, self.max_link_penetration_link
        for cp in p.getContactPoints(self.hand, self.obj, physicsClientId=c):
            if cp[3] not in tips and -cp[8] > deepest:
                deepest, where = -cp[8], self._link_names[cp[3]]
        for cp in p.getContactPoints(self.hand, self.hand, physicsClientId=c):
            if -cp[8] > deepest:
                deepest, where = -cp[8], f"{self._link_names[cp[3]]}/{self._link_names[cp[4]]}"
        self.max_link_penetration, self.max_link_penetration_link = deepest, where

    def link_clearance(self) -> tuple[float, str]:
        """The smallest distance (m) of a non-tip hand link to the screwdriver, and the link
        (``getClosestPoints`` within 1 cm: 0.01 and "" when every link is farther)."""
        best, where = _LINK_QUERY, ""
        for j in self._non_tip_links:
            for cp in p.getClosestPoints(
                self.hand, self.obj, _LINK_QUERY, linkIndexA=j, physicsClientId=self.cid
            ):
                if cp[8] < best:
                    best, where = float(cp[8]), self._link_names[j]
        return best, where

    def _run(self, n: int, on_substep: Callable[[ScrewdriverEnv], None] | None = None) -> None:
        for _ in range(n):
            self._substep()
            if on_substep is not None:
                on_substep(self)

    # ---------------------------------------------------------------------- geometry
    def fingertip_positions(self) -> np.ndarray:
        """Tip sphere centres (4, 3) in the world, fingers (index, middle, ring, thumb)."""
        states = p.getLinkStates(
            self.hand, self._tips, computeForwardKinematics=True, physicsClientId=self.cid
        )
        return np.array([s[4] for s in states])

    def tip_jacobian(self, finger: int, q: np.ndarray | None = None) -> np.ndarray:
        """Linear Jacobian (3, 16) of a tip centre in the WORLD frame at ``q`` (default: now)."""
        if q is None:
            q, _ = self._joint_state()
        zeros = [0.0] * 16
        jl, _ = p.calculateJacobian(
            self.hand, self._tips[finger], [0.0, 0.0, 0.0], q.tolist(), zeros, zeros, physicsClientId=self.cid
        )
        return self._base_rot @ np.asarray(jl)  # fixed base: pybullet returns it in the base frame (trap 1)

    def _closest(self, finger: int) -> tuple[float, np.ndarray]:
        """Signed distance (m) of a tip sphere to the screwdriver and the outward normal there."""
        pts = p.getClosestPoints(
            self.hand, self.obj, _CLOSEST_QUERY, linkIndexA=self._tips[finger], physicsClientId=self.cid
        )
        if not pts:
            return math.inf, np.zeros(3)
        best = min(pts, key=lambda x: x[8])
        return float(best[8]), np.asarray(best[7])  # contactNormalOnB points from the object to the tip

    def fingertip_distances(self) -> np.ndarray:
        """Signed distance (4,) of each tip sphere to the screwdriver (m, negative = penetration):
        the planner's closed-form geometry (``avo_core.objects.screwdriver``) at the simulated
        tip centres and pivot angles."""
        tips = torch.as_tensor(self.fingertip_positions(), dtype=torch.float64)
        euler = torch.as_tensor(self.object_joint_angles(), dtype=torch.float64).expand(4, 3)
        return self._geometry.sphere_contact_world(tips, euler, self._tip_radius).dist.numpy()

    def fingertip_distances_pybullet(self) -> np.ndarray:
        """The same distances (4,) from pybullet's collision shapes (``getClosestPoints``)."""
        return np.array([self._closest(i)[0] for i in range(4)])

    def _contacts(self) -> tuple[np.ndarray, np.ndarray]:
        force = np.zeros(4)
        normal = np.zeros((4, 3))
        for i, link in enumerate(self._tips):
            for cp in p.getContactPoints(self.hand, self.obj, linkIndexA=link, physicsClientId=self.cid):
                force[i] += cp[9]
                normal[i] += cp[9] * np.asarray(cp[7])
            norm = np.linalg.norm(normal[i])
            if norm > 0:
                normal[i] /= norm
        return force, normal

    def object_joint_angles(self) -> np.ndarray:
        """Pivot joint angles (3,): XYZ Euler (roll, pitch, yaw), yaw unwrapped. Ground truth."""
        return self._object_state()[0]

    def set_external_tip_forces(self, forces: np.ndarray | None) -> None:
        """Apply world-frame forces (4, 3) N at the tip centres on every substep until cleared (None)."""
        if forces is None:
            self._ext_force = np.zeros((4, 3))
            return
        f = np.asarray(forces, dtype=float)
        if f.shape != (4, 3) or not np.all(np.isfinite(f)):
            raise ValueError(f"external tip forces must be a finite (4, 3) array, got shape {f.shape}")
        self._ext_force = f.copy()

    def observe(self) -> Observation:
        """The current world as an :class:`Observation`."""
        c = self.cid
        q, qd = self._joint_state()
        oq, oqd = self._object_state()
        tilt = tilt_of(oq)
        self.max_tilt = max(self.max_tilt, tilt)
        quat = self.object_quat()
        cap = p.getJointState(self.obj, self._cap, physicsClientId=c)[0]
        force, normal = self._contacts()
        return Observation(
            t=self.t,
            q=q,
            qd=qd,
            q_target=self.q_target.copy(),
            tau=self._tau.copy(),
            object_euler=oq,
            object_euler_rate=oqd,
            object_quat=quat,
            cap_angle=float(cap),
            fingertip_pos=self.fingertip_positions(),
            fingertip_distance=self.fingertip_distances(),
            contact_normal_force=force,
            contact_normal=normal,
            tilt=tilt,
            max_tilt=self.max_tilt,
            dropped=bool(DropRule.from_config(self.cfg).tilted(self.max_tilt)),
            max_link_penetration=self.max_link_penetration,
            max_link_penetration_link=self.max_link_penetration_link,
        )

    # ------------------------------------------------------------------------ control
    def check_target(self, q_target: Sequence[float] | np.ndarray) -> np.ndarray:
        """A copy of ``q_target`` as a (16,) float array, or ValueError naming what is wrong."""
        q = np.asarray(q_target, dtype=float)
        if q.shape != (16,):
            raise ValueError(f"q_target has shape {q.shape}, expected (16,) in joint_0.0..joint_15.0 order")
        bad = ~np.isfinite(q)
        if bad.any():
            raise ValueError(f"q_target is not finite at {[JOINT_NAMES[i] for i in np.flatnonzero(bad)]}")
        tol = self.sim.node.commands.limit_tolerance
        out = (q < self.lower - tol) | (q > self.upper + tol)
        if out.any():
            which = ", ".join(
                f"{JOINT_NAMES[i]}={q[i]:.4f} not in [{self.lower[i]:.3f}, {self.upper[i]:.3f}]"
                for i in np.flatnonzero(out)
            )
            raise ValueError(f"q_target outside the joint limits: {which}")
        return q.copy()

    def step(
        self,
        q_target: Sequence[float] | np.ndarray,
        on_substep: Callable[[ScrewdriverEnv], None] | None = None,
    ) -> Observation:
        """Hold ``q_target`` (16,) for one action (``sim.action_duration``); return the new observation.

        ``on_substep(env)`` is called after every physics step (rendering, logging).
        """
        self.q_target = self.check_target(q_target)
        self._run(self.substeps, on_substep)
        return self.observe()

    def advance(self, n_substeps: int) -> None:
        """Run ``n_substeps`` physics steps with the current target (used by the ROS node)."""
        self._run(int(n_substeps))

    def set_target(self, q_target: Sequence[float] | np.ndarray) -> None:
        """Set the joint target held by the following physics steps (validated)."""
        self.q_target = self.check_target(q_target)

    @property
    def t(self) -> float:
        """Simulated time since the end of the last reset (s): ``steps * dt``."""
        return self.steps * self.dt

    @property
    def tau(self) -> np.ndarray:
        """Joint torques (16,) commanded on the last physics step (Nm)."""
        return self._tau.copy()

    # --------------------------------------------------------------------------- reset
    def _restore_clean(self) -> None:
        p.restoreState(self._clean_state, physicsClientId=self.cid)
        self._release_fixture()
        self._ext_force = np.zeros((4, 3))
        self._tau = np.zeros(16)

    def reset_to(
        self,
        q: Sequence[float] | np.ndarray,
        object_euler: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        q_target: Sequence[float] | np.ndarray | None = None,
        cap_angle: float = 0.0,
    ) -> Observation:
        """Put the world in a given state at rest, no settling, no checks (tests, scripted starts)."""
        q = self.check_target(q)
        euler = np.asarray(object_euler, dtype=float)
        if euler.shape != (3,) or not np.all(np.isfinite(euler)):
            raise ValueError(f"object_euler must be 3 finite angles, got {object_euler!r}")
        self._restore_clean()
        self._set_joints(q, np.zeros(16), euler, np.zeros(3), cap_angle, 0.0)
        self.q_target = q.copy() if q_target is None else self.check_target(q_target)
        self.steps = 0
        self.max_tilt = tilt_of(euler)
        self._clear_link_record()
        return self.observe()

    def _clear_link_record(self) -> None:
        self.max_link_penetration, self.max_link_penetration_link = 0.0, ""

    def _set_joints(
        self, q: np.ndarray, qd: np.ndarray, oq: np.ndarray, oqd: np.ndarray, cap: float, cap_v: float
    ) -> None:
        c = self.cid
        for j, a, v in zip(self._hj, q, qd, strict=True):
            p.resetJointState(self.hand, j, float(a), float(v), physicsClientId=c)
        for j, a, v in zip(self._oj, oq, oqd, strict=True):
            p.resetJointState(self.obj, j, float(a), float(v), physicsClientId=c)
        p.resetJointState(self.obj, self._cap, float(cap), float(cap_v), physicsClientId=c)

    def get_state(self) -> SimState:
        """Positions, velocities and targets of everything (see :meth:`set_state`)."""
        q, qd = self._joint_state()
        oq, oqd = self._object_state()
        cap = p.getJointState(self.obj, self._cap, physicsClientId=self.cid)
        return SimState(
            t=self.t,
            q=q,
            qd=qd,
            q_target=self.q_target.copy(),
            object_joints=oq,
            object_joint_velocities=oqd,
            cap_angle=float(cap[0]),
            cap_velocity=float(cap[1]),
            max_tilt=self.max_tilt,
            max_link_penetration=self.max_link_penetration,
            max_link_penetration_link=self.max_link_penetration_link,
        )

    def set_state(self, state: SimState) -> Observation:
        """Restore a :meth:`get_state` snapshot: positions, velocities, targets and time exactly;
        the contact solver's warm start is cleared, so a continuation matches the original run
        closely but not bit for bit. Two runs from the same ``set_state`` are identical."""
        self._restore_clean()
        self._set_joints(
            state.q,
            state.qd,
            state.object_joints,
            state.object_joint_velocities,
            state.cap_angle,
            state.cap_velocity,
        )
        self.q_target = self.check_target(state.q_target)
        self.steps = round(float(state.t) / self.dt)
        self.max_tilt = float(state.max_tilt)
        self.max_link_penetration = float(state.max_link_penetration)
        self.max_link_penetration_link = str(state.max_link_penetration_link)
        return self.observe()

    def sample_start(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Joints (16,) and object XYZ Euler (3,) per docs/FORMULATION.md section 7 (before placement)."""
        r = self.sim.reset
        q = self._nominal + rng.normal(0.0, r.joint_noise, 16)
        q[8:12] = self._ring_hold
        m = r.joint_limit_margin
        q = np.clip(q, self.lower + m, self.upper - m)
        tilt = rng.normal(0.0, r.tilt_noise, 2)
        lo, hi = r.yaw_range
        yaw = rng.uniform(lo, hi)
        return q, np.array([tilt[0], tilt[1], yaw])

    def _place(self, q: np.ndarray, finger: int, gap: float) -> np.ndarray:
        """Move one finger's joints so its tip sphere is ``gap`` (m) outside the surface (Newton)."""
        r = self.sim.reset
        cols = slice(4 * finger, 4 * finger + 4)
        q = q.copy()
        for _ in range(r.placement_iterations):
            self._set_hand(q)
            d, n = self._closest(finger)
            if not math.isfinite(d):
                break
            err = gap - d
            if abs(err) < r.placement_tolerance:
                break
            g = self.tip_jacobian(finger, q)[:, cols].T @ n  # d(distance)/dq
            q[cols] += g * err / max(float(g @ g), 1e-9)
            q = np.clip(q, self.lower, self.upper)
        return q

    def _set_hand(self, q: np.ndarray) -> None:
        for j, a in zip(self._hj, q, strict=True):
            p.resetJointState(self.hand, j, float(a), 0.0, physicsClientId=self.cid)

    def _grasp_start(self, q0: np.ndarray, euler: np.ndarray) -> tuple[bool, str]:
        r = self.sim.reset
        self._restore_clean()
        self._set_joints(q0, np.zeros(16), euler, np.zeros(3), 0.0, 0.0)
        fingers = [FINGERS.index(f) for f in r.grasp_fingers]
        gap, force = r.approach_gap, r.press_force
        q_out, q_press = q0.copy(), q0.copy()
        for i in fingers:
            cols = slice(4 * i, 4 * i + 4)
            qc = self._place(q0, i, 0.0)
            self._set_hand(qc)
            d, n = self._closest(i)
            if not math.isfinite(d) or np.linalg.norm(n) < 0.5:
                return False, f"{FINGERS[i]} tip cannot reach the screwdriver"
            jac = self.tip_jacobian(i, qc)
            q_press[cols] = qc[cols] + (jac.T @ (-force * n))[cols] / self.kp
            q_out[cols] = self._place(qc, i, gap)[cols]
        q_press = np.clip(q_press, self.lower, self.upper)
        self._set_joints(q_out, np.zeros(16), euler, np.zeros(3), 0.0, 0.0)
        self._hold_fixture(euler)
        n_app = max(1, round(r.approach_time / self.dt))
        for k in range(n_app):
            s = (k + 1) / n_app
            s = s * s * (3.0 - 2.0 * s)
            self.q_target = q_out + (q_press - q_out) * s
            self._substep()
        self.q_target = q_press
        self._run(round(r.fixture_hold_time / self.dt))
        self._release_fixture()
        self.max_tilt = 0.0
        self._run(round(r.settle_time / self.dt))
        oq, oqd = self._object_state()
        if not np.all(np.isfinite(oq)):
            return False, "the simulation diverged"
        if self.max_tilt > r.max_tilt:
            return False, f"tilt {self.max_tilt:.3f} rad > {r.max_tilt} while settling"
        dist = self.fingertip_distances_pybullet()
        far = [FINGERS[i] for i in fingers if dist[i] > r.max_tip_distance]
        if far:
            return False, f"{', '.join(far)} not in contact after settling"
        speed = float(np.max(np.abs(oqd)))
        if speed > r.max_object_speed:
            return False, f"screwdriver still moving at {speed:.3f} rad/s after settling"
        clearance, link = self.link_clearance()
        if clearance < r.min_link_clearance:
            return False, f"{link} is {clearance * 1e3:.2f} mm from the screwdriver after settling"
        return True, ""

    def reset(self, seed: int | None = None) -> Observation:
        """Sample a grasped start state (docs/FORMULATION.md section 7); the same seed gives the same start.

        Infeasible samples are re-drawn from ``SeedSequence([seed, attempt])``; after
        ``sim.reset.max_attempts`` failures :class:`InfeasibleStartError` is raised.
        """
        if seed is None:
            seed = int(np.random.SeedSequence().entropy % (2**63))
        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        reason = ""
        attempts = self.sim.reset.max_attempts
        for attempt in range(attempts):
            rng = np.random.default_rng(np.random.SeedSequence([seed, attempt]))
            q0, euler = self.sample_start(rng)
            ok, reason = self._grasp_start(q0, euler)
            if ok:
                self.last_seed = seed
                self.reset_attempts = attempt + 1
                self.steps = 0
                self.max_tilt = 0.0
                self._clear_link_record()
                return self.observe()
        raise InfeasibleStartError(
            f"no feasible start for seed {seed} in {attempts} attempts (last: {reason}); "
            "raise sim.reset.max_attempts or loosen the sim.reset thresholds"
        )

    # ------------------------------------------------------------------------- render
    def render(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 from the offscreen renderer (camera in ``sim.render``)."""
        rc = self.sim.render
        ls = p.getLinkState(
            self.obj, self._handle_link, computeForwardKinematics=True, physicsClientId=self.cid
        )
        pos, _ = p.multiplyTransforms(
            ls[4], ls[5], self._stripe_offset, [0, 0, 0, 1], physicsClientId=self.cid
        )
        p.resetBasePositionAndOrientation(self._stripe, pos, ls[5], physicsClientId=self.cid)
        w = int(width or rc.width)
        h = int(height or rc.height)
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=list(rc.target),
            distance=rc.distance,
            yaw=rc.yaw,
            pitch=rc.pitch,
            roll=0.0,
            upAxisIndex=2,
            physicsClientId=self.cid,
        )
        proj = p.computeProjectionMatrixFOV(
            fov=rc.fov, aspect=w / h, nearVal=0.01, farVal=5.0, physicsClientId=self.cid
        )
        img = p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0, physicsClientId=self.cid
        )[2]
        return np.asarray(img, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
