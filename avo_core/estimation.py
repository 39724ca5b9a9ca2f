"""State estimation: fuse hand joint readings and the mocap pose into one planner state.

Pure logic, no ROS: the ``avo_ros.state_estimator`` node feeds messages in and publishes
what :meth:`StateFuser.estimate` returns. Joint readings are mapped by name onto the 16
hand joints ``joint_0.0 .. joint_15.0``; the mocap orientation is taken to the world frame
with the configured mocap-to-world rotation (and the marker-to-object rotation of the
tracked body), converted to XYZ Euler angles and unwrapped so the angles are continuous.

Conventions: quaternions are (x, y, z, w); XYZ Euler means R = Rx(phi) Ry(theta) Rz(psi),
the screwdriver's pivot joints about x, then y, then z (docs/FORMULATION.md section 1).
The numpy rotation helpers are :mod:`avo_core.objects.rotations_np` (the ROS nodes start
without torch).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from avo_core.objects.rotations_np import quat_multiply, quat_to_euler_xyz
from avo_core.robots.names import JOINT_NAMES


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi


def unwrap_near(angles: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """The representative of ``angles`` (mod 2 pi, per entry) closest to ``previous``."""
    angles = np.asarray(angles, dtype=float)
    if previous is None:
        return angles.copy()
    return previous + wrap_angle(angles - previous)


def quaternion_problem(q: Sequence[float] | np.ndarray, tolerance: float) -> str | None:
    """Why ``q`` (x, y, z, w) is not a usable unit quaternion, or None when it is."""
    arr = np.asarray(q, dtype=float)
    if arr.shape != (4,):
        return f"quaternion has {arr.size} components, expected 4"
    if not np.all(np.isfinite(arr)):
        return f"quaternion not finite: {arr.tolist()}"
    norm = float(np.linalg.norm(arr))
    if norm == 0.0:
        return "quaternion is zero"
    if abs(norm - 1.0) > tolerance:
        return f"quaternion not unit: norm {norm:.4f} (tolerance {tolerance:g})"
    return None


# ---------------------------------------------------------------------- joints
def _ranges(names: Sequence[str], order: Sequence[str]) -> str:
    """'joint_12.0..joint_15.0, joint_3.0': consecutive runs (in ``order``) compressed."""
    idx = sorted(order.index(n) for n in names)
    runs: list[list[int]] = []
    for i in idx:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return ", ".join(order[r[0]] if len(r) == 1 else f"{order[r[0]]}..{order[r[-1]]}" for r in runs)


@dataclass
class JointSample:
    """Joint readings mapped onto ``JOINT_NAMES``: position, velocity (16,) (NaN where unknown)."""

    position: np.ndarray
    velocity: np.ndarray
    problem: str | None = None


def map_joint_state(
    names: Sequence[str],
    position: Sequence[float],
    velocity: Sequence[float] = (),
    order: Sequence[str] = JOINT_NAMES,
) -> JointSample:
    """Map a driver's JointState (any order, possibly extra joints) onto ``order`` by name.

    Missing joints, duplicate names, mismatched array lengths and non-finite readings are
    reported in ``problem``; an empty velocity array is allowed (velocities become 0).
    """
    n = len(order)
    pos = np.full(n, np.nan)
    vel = np.full(n, np.nan)
    names = list(names)
    position = list(position)
    velocity = list(velocity)
    if len(position) != len(names):
        return JointSample(pos, vel, f"joint_states has {len(names)} names but {len(position)} positions")
    if velocity and len(velocity) != len(names):
        return JointSample(pos, vel, f"joint_states has {len(names)} names but {len(velocity)} velocities")
    seen: set[str] = set()
    dups = sorted({nm for nm in names if nm in seen or seen.add(nm)})  # type: ignore[func-returns-value]
    if dups:
        return JointSample(pos, vel, f"joint_states repeats joint names {dups}")
    index = {nm: i for i, nm in enumerate(order)}
    for k, nm in enumerate(names):
        i = index.get(nm)
        if i is None:
            continue
        pos[i] = position[k]
        vel[i] = velocity[k] if velocity else 0.0
    problems = []
    missing = [nm for nm in order if nm not in seen]
    if missing:
        problems.append(f"joint_states missing {_ranges(missing, order)}")
    bad = [
        order[i] for i in range(n) if order[i] in seen and not (np.isfinite(pos[i]) and np.isfinite(vel[i]))
    ]
    if bad:
        problems.append(f"joint_states not finite (NaN/inf) at {_ranges(bad, order)}")
    return JointSample(pos, vel, "; ".join(problems) or None)


# ---------------------------------------------------------------------- fusion
@dataclass
class FusedState:
    """One estimate. position/velocity (16,), quaternion (4,) x y z w, euler (3,) unwrapped."""

    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    euler: np.ndarray
    valid: bool
    invalid_reason: str
    joint_age: float
    object_age: float


@dataclass
class EstimatorConfig:
    """Thresholds and frames of the estimator (``cfg["ros"]["estimator"]``)."""

    max_joint_age_s: float = 0.1
    max_mocap_age_s: float = 0.1
    quat_norm_tolerance: float = 0.01
    mocap_to_world: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    marker_to_object: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> EstimatorConfig:
        """From ``cfg["ros"]["estimator"]``; the two rotations must be unit quaternions."""
        out = cls(
            max_joint_age_s=float(section["max_joint_age_s"]),
            max_mocap_age_s=float(section["max_mocap_age_s"]),
            quat_norm_tolerance=float(section["quat_norm_tolerance"]),
            mocap_to_world=np.asarray(section["mocap_to_world_quat"], dtype=float),
            marker_to_object=np.asarray(section["marker_to_object_quat"], dtype=float),
        )
        for key, q in (
            ("mocap_to_world_quat", out.mocap_to_world),
            ("marker_to_object_quat", out.marker_to_object),
        ):
            problem = quaternion_problem(q, 1e-6)
            if problem:
                raise ValueError(f"ros.estimator.{key}: {problem}; give a unit quaternion [x, y, z, w]")
        return out


class Pacer:
    """Decides which of a faster stream's instants to act on, for ``rate`` actions per second.

    ``due(now)`` is true once per period on average, never twice at one instant: the schedule
    advances by whole periods, so a 333 Hz input paced to 100 Hz acts at 100 Hz on the average
    (every third or fourth sample), not at the 83 Hz that "at least a period since the last
    one" would give; two actions may then come closer than a period (a late sample, then one on
    time). On a coarse clock (sim time under a 100 Hz /clock) many samples share an instant:
    only the first acts. A gap longer than a period (the input paused), or a clock that went
    back by more than a period (a wall clock set back), restarts the schedule at that instant.
    """

    def __init__(self, rate: float, what: str = "rate") -> None:
        if not rate > 0:
            raise ValueError(f"{what} must be > 0 Hz, got {rate}")
        self.period = 1.0 / float(rate)
        self._next = -math.inf
        self._last = -math.inf

    def due(self, now: float) -> bool:
        if abs(now - self._last) <= 1e-9:  # the instant acted on already
            return False
        if self._next - self.period <= now < self._next - 1e-9:  # inside the current period
            return False
        on_time = 0.0 <= now - self._next + 1e-9 and now - self._next < self.period
        self._next = self._next + self.period if on_time else now + self.period
        self._last = now
        return True


class StateFuser:
    """Keeps the newest joint and mocap samples (with their receive times) and fuses them.

    Times are seconds on one clock (the node's), so ages are ``now - receive time``.
    """

    def __init__(self, config: EstimatorConfig, order: Sequence[str] = JOINT_NAMES) -> None:
        self.config = config
        self.order = tuple(order)
        self._joints: JointSample | None = None
        self._joint_time: float | None = None
        self._quat: np.ndarray | None = None  # world-frame object quaternion of the newest mocap sample
        self._quat_problem: str | None = "no mocap pose received yet"
        self._mocap_time: float | None = None
        self._last_good_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._euler: np.ndarray | None = None  # unwrapped Euler of the last good orientation

    def update_joints(
        self, names: Sequence[str], position: Sequence[float], velocity: Sequence[float], t: float
    ) -> JointSample:
        sample = map_joint_state(names, position, velocity, self.order)
        self._joints = sample
        self._joint_time = t
        return sample

    def update_mocap(self, quat_xyzw: Sequence[float], t: float) -> str | None:
        """Store a mocap orientation (mocap frame, of the tracked marker body); returns its problem."""
        self._mocap_time = t
        problem = quaternion_problem(quat_xyzw, self.config.quat_norm_tolerance)
        self._quat_problem = f"mocap {problem}" if problem else None
        if problem:
            self._quat = None
            return self._quat_problem
        q = np.asarray(quat_xyzw, dtype=float)
        q = q / np.linalg.norm(q)
        q = quat_multiply(quat_multiply(self.config.mocap_to_world, q), self.config.marker_to_object)
        q = q / np.linalg.norm(q)
        if q[3] < 0:  # one hemisphere, so consecutive messages compare directly
            q = -q
        self._quat = q
        euler = quat_to_euler_xyz(q)
        self._euler = unwrap_near(euler, self._euler)
        self._last_good_quat = q
        return None

    def estimate(self, now: float) -> FusedState:
        reasons: list[str] = []
        if self._joints is None or self._joint_time is None:
            joint_age = math.inf
            pos = np.full(len(self.order), np.nan)
            vel = np.full(len(self.order), np.nan)
            reasons.append("no joint_states received yet")
        else:
            joint_age = now - self._joint_time
            pos, vel = self._joints.position.copy(), self._joints.velocity.copy()
            if self._joints.problem:
                reasons.append(self._joints.problem)
            if joint_age > self.config.max_joint_age_s:
                reasons.append(f"joint_states stale: {joint_age:.2f} s > {self.config.max_joint_age_s:.2f} s")
        if self._mocap_time is None:
            object_age = math.inf
            reasons.append("no mocap pose received yet")
        else:
            object_age = now - self._mocap_time
            if self._quat_problem:
                reasons.append(self._quat_problem)
            if object_age > self.config.max_mocap_age_s:
                reasons.append(f"mocap stale: {object_age:.2f} s > {self.config.max_mocap_age_s:.2f} s")
        euler = self._euler.copy() if self._euler is not None else np.full(3, np.nan)
        return FusedState(
            position=pos,
            velocity=vel,
            quaternion=self._last_good_quat.copy(),
            euler=euler,
            valid=not reasons,
            invalid_reason="; ".join(reasons),
            joint_age=joint_age,
            object_age=object_age,
        )
