"""XYZ Euler angles and quaternions: algebra, derivatives, and agreement with the screwdriver URDF."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from avo_core.config import load_config
from avo_core.objects import rotations as rot
from avo_core.robots import urdf_gen

angle = st.floats(-math.pi, math.pi, allow_nan=False)
tilt = st.floats(-1.5, 1.5, allow_nan=False)  # away from the pitch gimbal lock at +-pi/2


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@settings(max_examples=60, deadline=None)
@given(angle, tilt, angle)
def test_matrix_is_rx_ry_rz(a, b, c):
    r = rot.euler_to_matrix(torch.tensor([a, b, c], dtype=torch.float64)).numpy()
    assert np.abs(r - _rx(a) @ _ry(b) @ _rz(c)).max() < 1e-12


def test_matrix_jacobian_matches_central_differences():
    g = torch.Generator().manual_seed(0)
    e = (torch.rand(50, 3, generator=g, dtype=torch.float64) - 0.5) * 6.0
    _, dr = rot.euler_to_matrix_and_jacobian(e)
    eps = 1e-6
    for k in range(3):
        de = torch.zeros(3, dtype=torch.float64)
        de[k] = eps
        fd = (rot.euler_to_matrix(e + de) - rot.euler_to_matrix(e - de)) / (2 * eps)
        assert (dr[..., k] - fd).abs().max() < 1e-9


def test_world_axes_give_the_angular_velocity():
    """[W de]x = dR R^T: the columns of W are the world axes of pivot_x, pivot_y, pivot_z."""
    g = torch.Generator().manual_seed(1)
    e = (torch.rand(40, 3, generator=g, dtype=torch.float64) - 0.5) * 3.0
    w = rot.euler_world_axes(e)
    r, dr = rot.euler_to_matrix_and_jacobian(e)
    r2, w2 = rot.euler_to_matrix_and_axes(e)
    assert torch.equal(r, r2) and torch.equal(w, w2)
    for k in range(3):
        skew = dr[..., k] @ r.transpose(-1, -2)
        omega = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1)
        assert torch.allclose(omega, w[..., k], atol=1e-12)
        assert torch.allclose(skew, -skew.transpose(-1, -2), atol=1e-12)
    assert torch.allclose(w[..., 2], r[..., :, 2], atol=1e-12)  # yaw axis = the object's z axis


@settings(max_examples=100, deadline=None)
@given(angle, tilt, angle)
def test_euler_quat_round_trip(a, b, c):
    e = torch.tensor([a, b, c], dtype=torch.float64)
    q = rot.euler_to_quat(e)
    assert abs(float(q.norm()) - 1.0) < 1e-12
    assert torch.allclose(rot.quat_to_matrix(q), rot.euler_to_matrix(e), atol=1e-12)
    back = rot.quat_to_euler(q)
    assert (rot.wrap_angle(back - e)).abs().max() < 1e-9
    # -q is the same rotation.
    assert (rot.wrap_angle(rot.quat_to_euler(-q) - e)).abs().max() < 1e-9


@settings(max_examples=60, deadline=None)
@given(angle, tilt, angle, angle, tilt, angle)
def test_quaternion_product_composes_rotations_and_angle_is_the_relative_rotation(a, b, c, d, e, f):
    qa = rot.euler_to_quat(torch.tensor([a, b, c], dtype=torch.float64))
    qb = rot.euler_to_quat(torch.tensor([d, e, f], dtype=torch.float64))
    ra, rb = rot.quat_to_matrix(qa), rot.quat_to_matrix(qb)
    assert torch.allclose(rot.quat_to_matrix(rot.quat_multiply(qa, qb)), ra @ rb, atol=1e-12)
    ident = rot.quat_multiply(qa, rot.quat_conjugate(qa))
    assert torch.allclose(ident, torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12)
    rel = ra.T @ rb
    expect = math.acos(max(-1.0, min(1.0, (float(torch.trace(rel)) - 1.0) / 2.0)))
    assert abs(float(rot.quat_angle(qa, qb)) - expect) < 1e-6
    assert abs(float(rot.quat_angle(qa, -qb)) - expect) < 1e-6


def test_quat_angle_of_a_pure_yaw_is_the_yaw():
    psi = torch.linspace(0.0, 3.0, 7, dtype=torch.float64)
    e = torch.stack([torch.zeros_like(psi), torch.zeros_like(psi), psi], dim=-1)
    q0 = rot.euler_to_quat(torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(rot.quat_angle(q0, rot.euler_to_quat(e)), psi, atol=1e-7)


def test_unwrap_yaw_removes_jumps_along_the_sequence():
    true = torch.linspace(0.0, -7.0, 40, dtype=torch.float64).expand(3, 40) + torch.tensor(
        [[0.0], [1.0], [2.0]]
    )
    wrapped = torch.atan2(torch.sin(true), torch.cos(true))
    un = rot.unwrap_yaw(wrapped)
    assert torch.allclose(un - un[:, :1], true - true[:, :1], atol=1e-12)
    assert torch.allclose(rot.unwrap_yaw(wrapped.T, dim=0), un.T)
    with pytest.raises(ValueError, match="floating-point"):
        rot.unwrap_yaw(torch.arange(4))


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"euler must have shape \(\.\.\., 3\), got \(2, 4\)"):
        rot.euler_to_matrix(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"quaternion must have shape \(\.\.\., 4\)"):
        rot.quat_to_euler(torch.zeros(3))
    with pytest.raises(ValueError, match=r"rotation must have shape \(\.\.\., 3, 3\)"):
        rot.matrix_to_euler(torch.zeros(3, 4))


def test_euler_matches_pybullet_screwdriver_link_orientation():
    cfg = load_config()
    sd = cfg["scene"]["screwdriver"]
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(
            str(urdf_gen.SCREWDRIVER_FILE), sd["pivot_pos"], useFixedBase=True, physicsClientId=cid
        )
        names = {
            p.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
            for j in range(p.getNumJoints(body, physicsClientId=cid))
        }
        g = np.random.default_rng(0)
        for _ in range(100):
            e = np.array([g.uniform(-1.5, 1.5), g.uniform(-1.5, 1.5), g.uniform(-np.pi, np.pi)])
            for joint, val in zip(("pivot_x", "pivot_y", "pivot_z"), e, strict=True):
                p.resetJointState(body, names[joint], float(val), physicsClientId=cid)
            p.resetJointState(body, names["cap_joint"], float(g.uniform(-3, 3)), physicsClientId=cid)
            state = p.getLinkState(
                body, names["handle_joint"], computeForwardKinematics=True, physicsClientId=cid
            )
            q_link = torch.tensor(state[5], dtype=torch.float64)  # link frame orientation (x, y, z, w)
            q_ours = rot.euler_to_quat(torch.tensor(e, dtype=torch.float64))
            assert float(rot.quat_angle(q_link, q_ours)) < 1e-6
            # Euler extraction amplifies pybullet's ~1e-8 quaternion rounding by 1 / cos(pitch).
            assert (rot.wrap_angle(rot.quat_to_euler(q_link) - torch.tensor(e)).abs() < 1e-5).all()
            # The handle link's origin sits shaft_length up the rotated axis from the pivot.
            r = rot.euler_to_matrix(torch.tensor(e, dtype=torch.float64)).numpy()
            expect = np.asarray(sd["pivot_pos"]) + r @ np.array([0.0, 0.0, sd["shaft_length"]])
            assert np.abs(np.asarray(state[4]) - expect).max() < 1e-6
    finally:
        p.disconnect(physicsClientId=cid)
