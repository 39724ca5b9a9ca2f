import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from avo_core.config import load_config
from avo_core.estimation import (
    JOINT_NAMES,
    EstimatorConfig,
    Pacer,
    StateFuser,
    map_joint_state,
    quaternion_problem,
    unwrap_near,
)
from avo_core.objects.rotations_np import (
    euler_xyz_to_quat,
    quat_multiply,
    quat_to_euler_xyz,
    quat_to_matrix,
    tilt_from_vertical,
)

angles = st.floats(-3.1, 3.1)
pitch = st.floats(-1.5, 1.5)


@settings(max_examples=200, deadline=None)
@given(angles, pitch, angles)
def test_euler_quaternion_round_trip_matches_scipy_intrinsic_xyz(
    phi: float, theta: float, psi: float
) -> None:
    q = euler_xyz_to_quat([phi, theta, psi])
    ref = Rotation.from_euler("XYZ", [phi, theta, psi]).as_quat()  # scipy: (x, y, z, w)
    assert np.allclose(quat_to_matrix(q), Rotation.from_quat(ref).as_matrix(), atol=1e-12)
    assert np.allclose(quat_to_euler_xyz(q), [phi, theta, psi], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4), st.lists(st.floats(-1, 1), min_size=4, max_size=4))
def test_quat_multiply_composes_rotations(a: list[float], b: list[float]) -> None:
    a, b = np.asarray(a), np.asarray(b)
    if np.linalg.norm(a) < 1e-3 or np.linalg.norm(b) < 1e-3:
        return
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    assert np.allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-20, 20), st.floats(-3.0, 3.0))
def test_unwrap_picks_the_branch_nearest_previous(previous: float, delta: float) -> None:
    raw = math.remainder(previous + delta, 2 * math.pi)  # what atan2 would report
    out = unwrap_near(np.array([raw]), np.array([previous]))
    assert out[0] == pytest.approx(previous + delta, abs=1e-9)


def test_tilt_from_vertical() -> None:
    assert tilt_from_vertical(euler_xyz_to_quat([0.3, 0.0, 2.0])) == pytest.approx(0.3)
    assert tilt_from_vertical(euler_xyz_to_quat([0.0, 0.0, -1.0])) == pytest.approx(0.0, abs=1e-7)


def test_quaternion_problems() -> None:
    assert quaternion_problem([0, 0, 0, 1], 0.01) is None
    assert quaternion_problem([0, 0, 0, 0], 0.01) == "quaternion is zero"
    assert "not finite" in quaternion_problem([0, float("nan"), 0, 1], 0.01)
    assert "not unit: norm 2.0000" in quaternion_problem([0, 0, 0, 2], 0.01)


def test_joint_mapping_by_name_any_order_with_extras() -> None:
    rng = np.random.default_rng(0)
    perm = rng.permutation(16)
    names = [JOINT_NAMES[i] for i in perm] + ["wrist"]
    pos = [float(i) * 0.1 for i in perm] + [9.0]
    vel = [float(i) for i in perm] + [9.0]
    s = map_joint_state(names, pos, vel)
    assert s.problem is None
    assert np.allclose(s.position, np.arange(16) * 0.1) and np.allclose(s.velocity, np.arange(16))
    # velocity omitted by the driver: allowed, zeros
    s = map_joint_state(JOINT_NAMES, np.zeros(16), [])
    assert s.problem is None and np.all(s.velocity == 0)


def test_joint_mapping_reports_missing_nan_and_malformed() -> None:
    s = map_joint_state(JOINT_NAMES[:12], np.zeros(12), np.zeros(12))
    assert s.problem == "joint_states missing joint_12.0..joint_15.0"
    assert np.isnan(s.position[12:]).all() and np.all(s.position[:12] == 0)
    pos = np.zeros(16)
    pos[3] = np.nan
    s = map_joint_state(JOINT_NAMES, pos, np.zeros(16))
    assert s.problem == "joint_states not finite (NaN/inf) at joint_3.0"
    assert "16 names but 15 positions" in map_joint_state(JOINT_NAMES, np.zeros(15)).problem
    dup = list(JOINT_NAMES[:15]) + ["joint_0.0"]
    assert "repeats joint names ['joint_0.0']" in map_joint_state(dup, np.zeros(16)).problem


def make_fuser(**kw) -> StateFuser:
    return StateFuser(EstimatorConfig(**kw))


def test_fuser_validity_staleness_and_ages() -> None:
    f = make_fuser(max_joint_age_s=0.1, max_mocap_age_s=0.05)
    est = f.estimate(0.0)
    assert not est.valid and "no joint_states" in est.invalid_reason and "no mocap" in est.invalid_reason
    f.update_joints(JOINT_NAMES, np.ones(16), np.zeros(16), t=1.0)
    f.update_mocap(euler_xyz_to_quat([0.01, -0.02, 1.0]), t=1.0)
    est = f.estimate(1.02)
    assert est.valid and est.invalid_reason == ""
    assert est.joint_age == pytest.approx(0.02) and est.object_age == pytest.approx(0.02)
    assert np.allclose(est.euler, [0.01, -0.02, 1.0])
    est = f.estimate(1.07)  # mocap stopped
    assert not est.valid and est.invalid_reason == "mocap stale: 0.07 s > 0.05 s"
    est = f.estimate(1.2)
    assert "joint_states stale: 0.20 s > 0.10 s" in est.invalid_reason


def test_fuser_zero_quaternion_keeps_last_good_orientation_but_invalid() -> None:
    f = make_fuser()
    f.update_joints(JOINT_NAMES, np.zeros(16), np.zeros(16), t=0.0)
    f.update_mocap(euler_xyz_to_quat([0.0, 0.0, 0.5]), t=0.0)
    assert f.estimate(0.0).valid
    assert f.update_mocap([0, 0, 0, 0], t=0.01) == "mocap quaternion is zero"
    est = f.estimate(0.01)
    assert not est.valid and est.invalid_reason == "mocap quaternion is zero"
    assert np.allclose(est.euler, [0, 0, 0.5])
    f.update_mocap(euler_xyz_to_quat([0.0, 0.0, 0.6]), t=0.02)
    assert f.estimate(0.02).valid


def test_fuser_unwraps_yaw_through_turns_and_applies_frames() -> None:
    # mocap frame y-up (world = mocap rotated 90 deg about x); marker body tilted 30 deg about y
    to_world = Rotation.from_euler("x", 90, degrees=True)
    marker = Rotation.from_euler("y", 30, degrees=True)
    f = make_fuser(mocap_to_world=to_world.as_quat(), marker_to_object=marker.as_quat())
    yaws = np.linspace(0.0, -2.5 * math.pi, 60)  # turning clockwise past -pi several times
    for k, yaw in enumerate(yaws):
        world = Rotation.from_euler("XYZ", [0.05, -0.03, yaw])
        seen = to_world.inv() * world * marker.inv()  # what the mocap reports for the marker body
        f.update_mocap(seen.as_quat(), t=0.01 * k)
        f.update_joints(JOINT_NAMES, np.zeros(16), np.zeros(16), t=0.01 * k)
        est = f.estimate(0.01 * k)
        assert est.valid
        assert np.allclose(est.euler, [0.05, -0.03, yaw], atol=1e-9)
        assert np.allclose(quat_to_matrix(est.quaternion), world.as_matrix(), atol=1e-9)


def test_estimator_config_from_shipped_yaml_and_bad_rotation() -> None:
    cfg = load_config()
    ec = EstimatorConfig.from_config(cfg["ros"]["estimator"])
    assert ec.max_mocap_age_s > 0
    bad = dict(cfg["ros"]["estimator"], mocap_to_world_quat=[0, 0, 0, 0])
    with pytest.raises(ValueError, match="mocap_to_world_quat: quaternion is zero"):
        EstimatorConfig.from_config(bad)


@settings(max_examples=100, deadline=None)
@given(angles, pitch, angles)
def test_numpy_rotations_agree_with_the_planners_torch_rotations(
    phi: float, theta: float, psi: float
) -> None:
    import torch

    from avo_core.objects import rotations

    e = np.array([phi, theta, psi])
    q = euler_xyz_to_quat(e)
    assert np.allclose(q, rotations.euler_to_quat(torch.tensor(e)).numpy(), atol=1e-12)
    assert np.allclose(quat_to_euler_xyz(q), rotations.quat_to_euler(torch.tensor(q)).numpy(), atol=1e-9)
    assert np.allclose(quat_to_matrix(q), rotations.quat_to_matrix(torch.tensor(q)).numpy(), atol=1e-12)


def test_pacer_keeps_the_average_rate_and_restarts_after_a_pause() -> None:
    pacer = Pacer(100.0)
    times = np.arange(1, 334) / 333.0  # one second of a 333 Hz stream
    acted = [t for t in times if pacer.due(float(t))]
    assert len(acted) == 100  # the average rate, not every 4th sample (83 Hz)
    assert np.diff(acted).min() >= 0.009 - 1e-9 and np.diff(acted).max() <= 0.0121
    # After a pause the next sample acts at once, and the schedule counts from it.
    assert pacer.due(5.0) and not pacer.due(5.005) and pacer.due(5.0101)
    # A clock set back (wall time on the hardware) does not silence it until it catches up.
    assert pacer.due(2.0) and not pacer.due(2.004) and pacer.due(2.01)
    # Sim time under a 100 Hz /clock (first 1/240 s step at or after each 1/100 s instant):
    # 333 Hz samples read the same instant three or four times; only the first acts.
    pacer = Pacer(100.0)
    steps = np.arange(1, 241) / 240.0
    ticks = [steps[np.searchsorted(steps, k / 100 - 1e-9)] for k in range(1, 100)]
    clock = lambda t: max([0.0] + [c for c in ticks if c <= t])  # noqa: E731
    acted = [clock(t) for t in times if pacer.due(clock(t))]
    instants = {clock(t) for t in times}
    assert len(acted) == len(set(acted)) and 90 <= len(acted) <= len(instants) < len(times)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="rate must be > 0"):
            Pacer(bad)


@settings(max_examples=100, deadline=None)
@given(angles, pitch, angles)
def test_the_two_tilts_agree(phi, theta, psi) -> None:
    # tilt from XYZ Euler angles (the sim, the runner, the dataset) and from the quaternion (the nodes)
    from avo_core.objects.rotations_np import tilt_from_euler

    e = np.array([phi, theta, psi])
    from_quat = float(tilt_from_vertical(euler_xyz_to_quat(e)))
    assert float(tilt_from_euler(e)) == pytest.approx(from_quat, abs=1e-7)
