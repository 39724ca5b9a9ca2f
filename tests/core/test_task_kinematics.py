"""The task's finger kinematics (joint axes, origins, Jacobian derivatives) and geometry helpers."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from avo_core.config import load_config
from avo_core.objects.rotations import euler_to_matrix, euler_to_quat
from avo_core.robots.allegro import HandModel
from avo_core.task.geometry import TANGENT_POLE, angular_displacement, euler_quaternion, tangent_frame
from avo_core.task.kinematics import finger_frames

CFG = load_config()
HAND = HandModel(CFG, dtype=torch.float64)
PLANNED_ROWS = [0, 1, 3]  # index, middle, thumb among allegro's four tips


def _q(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = HAND.lower, HAND.upper
    return lo + (hi - lo) * torch.rand(n, 16, generator=gen, dtype=torch.float64)


def test_frames_agree_with_hand_model() -> None:
    q = _q(200, 0)
    fr = finger_frames(HAND, q)
    tips, jac = HAND.fingertip_jacobians(q)
    torch.testing.assert_close(fr.tip, tips[:, PLANNED_ROWS], atol=1e-12, rtol=0)
    for i, f in enumerate(PLANNED_ROWS):
        torch.testing.assert_close(
            fr.col[:, i].transpose(-1, -2), jac[:, f, :, 4 * f : 4 * f + 4], atol=1e-12, rtol=0
        )
    torch.testing.assert_close(fr.axis.norm(dim=-1), torch.ones(200, 3, 4, dtype=torch.float64))


def test_jacobian_derivatives_match_finite_differences() -> None:
    q = _q(20, 1)
    fr = finger_frames(HAND, q)
    h, g = fr.hessian()
    eps = 1e-6
    joints = [0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 14, 15]
    for j16 in joints:
        f, k = [0, 1, 2][joints.index(j16) // 4], j16 % 4
        dq = torch.zeros(16, dtype=torch.float64)
        dq[j16] = eps
        fp, fm = finger_frames(HAND, q + dq), finger_frames(HAND, q - dq)
        dcol = (fp.col - fm.col) / (2 * eps)
        dax = (fp.axis - fm.axis) / (2 * eps)
        assert (dcol[:, f] - h[:, f, k]).abs().max() < 1e-8
        assert (dax[:, f] - g[:, f, k]).abs().max() < 1e-8
        others = [i for i in range(3) if i != f]
        assert dcol[:, others].abs().max() < 1e-8  # a finger's joints move only that finger


def test_bad_q_shape() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., 16\)"):
        finger_frames(HAND, torch.zeros(3, 12, dtype=torch.float64))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_euler_quaternion_matches_rotations_module(angles) -> None:
    o = torch.tensor(angles, dtype=torch.float64)
    q, dq = euler_quaternion(o)
    xyzw = euler_to_quat(o)
    torch.testing.assert_close(q, torch.cat([xyzw[3:], xyzw[:3]]))
    eps = 1e-6
    for k in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[k] = eps
        fd = (euler_quaternion(o + d)[0] - euler_quaternion(o - d)[0]) / (2 * eps)
        torch.testing.assert_close(dq[k], fd, atol=1e-8, rtol=0)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
)
def test_angular_displacement(angles, step) -> None:
    """omega: the world-frame rotation vector from o_prev to o_cur (first order), exact derivatives."""
    o0 = torch.tensor(angles, dtype=torch.float64)
    o1 = o0 + torch.tensor(step, dtype=torch.float64)
    omega, d_prev, d_cur = angular_displacement(o0, o1)
    rel = euler_to_matrix(o1) @ euler_to_matrix(o0).T  # R_1 = rel R_0: rotation in the world frame
    vec = 0.5 * torch.stack([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    angle = float(torch.linalg.norm(vec))
    assert (omega - vec).abs().max() <= 2e-3 * max(angle, 1e-9) + 1e-12  # sin vs 2 sin(a/2): agree to O(a^3)
    eps = 1e-6
    for k in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[k] = eps
        torch.testing.assert_close(
            d_cur[:, k],
            (angular_displacement(o0, o1 + d)[0] - angular_displacement(o0, o1 - d)[0]) / (2 * eps),
        )
        torch.testing.assert_close(
            d_prev[:, k],
            (angular_displacement(o0 + d, o1)[0] - angular_displacement(o0 - d, o1)[0]) / (2 * eps),
        )


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 2.0 * math.pi), st.floats(0.0, math.pi))
def test_tangent_frame_orthonormal_and_smooth(azimuth, polar) -> None:
    n = torch.tensor(
        [math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)],
        dtype=torch.float64,
    )
    assume(float(n @ torch.tensor(TANGENT_POLE, dtype=torch.float64)) < math.cos(0.3))  # away from the pole
    t1, t2, dt1, dt2 = tangent_frame(n)
    frame = torch.stack([t1, t2, n])
    torch.testing.assert_close(frame @ frame.T, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(torch.linalg.cross(t1, t2, dim=-1), n)
    eps = 1e-6
    for j in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[j] = eps
        p, m = tangent_frame(n + d), tangent_frame(n - d)
        torch.testing.assert_close(dt1[:, j], (p[0] - m[0]) / (2 * eps), atol=1e-5, rtol=1e-6)
        torch.testing.assert_close(dt2[:, j], (p[1] - m[1]) / (2 * eps), atol=1e-5, rtol=1e-6)


@pytest.mark.parametrize("normal", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (1, 1, 0), (-1, -1, 0)])
def test_tangent_frame_is_well_conditioned_on_the_screwdriver_faces(normal) -> None:
    """Cap top, handle bottom and every side direction are far from the frame's singular normal."""
    n = torch.nn.functional.normalize(torch.tensor(normal, dtype=torch.float64), dim=0)
    _, _, dt1, dt2 = tangent_frame(n)
    assert max(float(dt1.abs().max()), float(dt2.abs().max())) < 10.0


def test_hessian_contractions_match_dense() -> None:
    q = _q(30, 2)
    fr = finger_frames(HAND, q)
    h, g = fr.hessian()  # [k, j]
    gen = torch.Generator().manual_seed(0)
    delta = torch.randn(30, 3, 4, generator=gen, dtype=torch.float64)
    f = torch.randn(30, 3, 3, generator=gen, dtype=torch.float64)
    v = torch.randn(30, 3, 3, generator=gen, dtype=torch.float64)
    hd, gd = fr.hessian_times(delta)
    torch.testing.assert_close(hd, (h * delta[..., None, :, None]).sum(-2))
    torch.testing.assert_close(gd, (g * delta[..., None, :, None]).sum(-2))
    hf, gv = fr.hessian_dot(f, v)
    torch.testing.assert_close(hf, (h * f[..., None, None, :]).sum(-1))
    torch.testing.assert_close(gv, (g * v[..., None, None, :]).sum(-1))
