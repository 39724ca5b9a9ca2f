"""Allegro hand kinematics: the closed-form FK against pybullet and pytorch-kinematics, FD Jacobians."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import torch

from avo_core.config import load_config
from avo_core.robots import allegro, urdf_gen
from avo_core.robots.allegro import HandModel


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def bullet():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(physicsClientId=cid)


def _load_hand(cid, pos=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0)):
    body = p.loadURDF(str(allegro.URDF_PATH), pos, quat, useFixedBase=True, physicsClientId=cid)
    joints, tips = {}, {}
    for j in range(p.getNumJoints(body, physicsClientId=cid)):
        info = p.getJointInfo(body, j, physicsClientId=cid)
        if info[2] == p.JOINT_REVOLUTE:
            joints[info[1].decode()] = j
        tips[info[12].decode()] = j
    order = [joints[name] for name in allegro.JOINT_NAMES]
    return body, order, [tips[t] for t in allegro.TIP_LINKS]


def _bullet_tips(cid, body, order, tip_ids, q: np.ndarray) -> np.ndarray:
    out = np.empty((q.shape[0], 4, 3))
    for n, qn in enumerate(q):
        for j, v in zip(order, qn, strict=True):
            p.resetJointState(body, j, float(v), physicsClientId=cid)
        for f, t in enumerate(tip_ids):
            out[n, f] = p.getLinkState(body, t, computeForwardKinematics=True, physicsClientId=cid)[4]
    return out


def _random_q(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    lo, hi = allegro.joint_limits(dtype)
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, 16, generator=g, dtype=dtype)


def test_shipped_urdfs_are_what_the_generator_writes(cfg):
    assert allegro.URDF_PATH.read_text(encoding="utf-8") == urdf_gen.allegro_urdf()
    sd = cfg["scene"]["screwdriver"]
    assert urdf_gen.SCREWDRIVER_FILE.read_text(encoding="utf-8") == urdf_gen.screwdriver_urdf(sd)


def test_joint_names_and_limits_follow_hardware_table():
    chain = allegro.build_chain()
    assert tuple(chain.get_joint_parameter_names()) == allegro.JOINT_NAMES
    lo, hi = allegro.joint_limits(torch.float64)
    finger = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
    thumb = [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]
    expect = torch.tensor(finger * 3 + thumb, dtype=torch.float64)
    assert torch.equal(lo, expect[:, 0]) and torch.equal(hi, expect[:, 1])
    assert allegro.PLANNED_JOINTS == (0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 14, 15)


def test_fk_matches_pybullet_on_1000_random_configurations(bullet):
    body, order, tip_ids = _load_hand(bullet)
    q = _random_q(1000, seed=1)
    ours = allegro.fingertip_positions(q).numpy()
    ref = _bullet_tips(bullet, body, order, tip_ids, q.numpy())
    err = np.abs(ours - ref).max()
    assert err < 1e-6, f"max |FK - pybullet| = {err:.3e} m"
    # float32 stays within float32 rounding of the same geometry.
    err32 = np.abs(allegro.fingertip_positions(q.float()).double().numpy() - ref).max()
    assert err32 < 2e-6


def test_fk_matches_pytorch_kinematics_generic_chain():
    q = _random_q(200, seed=2)
    chain = allegro.build_chain().to(dtype=torch.float64)
    frames = chain.forward_kinematics(q)
    ref = torch.stack([frames[t].get_matrix()[:, :3, 3] for t in allegro.TIP_LINKS], dim=1)
    # pytorch-kinematics stores the URDF origins in float32: agreement to its rounding.
    assert (allegro.fingertip_positions(q) - ref).abs().max() < 1e-7


def test_jacobian_matches_central_differences():
    q = _random_q(64, seed=3)
    pos, jac = allegro.fingertip_jacobians(q)
    assert pos.shape == (64, 4, 3) and jac.shape == (64, 4, 3, 16)
    assert torch.allclose(pos, allegro.fingertip_positions(q))
    eps = 1e-6
    eye = torch.eye(16, dtype=torch.float64)
    fd = torch.stack(
        [
            (allegro.fingertip_positions(q + eps * eye[j]) - allegro.fingertip_positions(q - eps * eye[j]))
            / (2 * eps)
            for j in range(16)
        ],
        dim=-1,
    )
    rel = ((jac - fd).norm(dim=(-2, -1)) / fd.norm(dim=(-2, -1))).max()
    assert rel <= 1e-5, f"relative Jacobian error {rel:.2e}"
    # Each fingertip depends on its own finger's joints only.
    for f, name in enumerate(allegro.FINGERS):
        others = [j for j in range(16) if j not in allegro.FINGER_JOINTS[name]]
        assert torch.count_nonzero(jac[:, f, :, others]) == 0


def test_jacobian_matches_pybullet(bullet):
    body, order, tip_ids = _load_hand(bullet)
    q = _random_q(20, seed=4)
    _, jac = allegro.fingertip_jacobians(q)
    zeros = [0.0] * 16
    for n in range(q.shape[0]):
        qn = q[n].tolist()
        for j, v in zip(order, qn, strict=True):
            p.resetJointState(body, j, v, physicsClientId=bullet)
        # pybullet orders the Jacobian columns by its movable joints, which is our joint order here.
        for f, t in enumerate(tip_ids):
            lin, _ = p.calculateJacobian(body, t, [0.0, 0.0, 0.0], qn, zeros, zeros, physicsClientId=bullet)
            assert np.abs(np.asarray(lin) - jac[n, f].numpy()).max() < 1e-6


def test_finger_frames_match_jacobians_and_pybullet_angular_jacobian(cfg, bullet):
    hand_cfg = cfg["scene"]["hand"]
    quat = np.asarray(hand_cfg["base_quat"], dtype=float)
    body, order, tip_ids = _load_hand(bullet, hand_cfg["base_pos"], (quat / np.linalg.norm(quat)).tolist())
    model = HandModel(cfg, dtype=torch.float64)
    q = _random_q(10, seed=8)
    ff = model.finger_frames(q)
    pos, jac = model.fingertip_jacobians(q)
    assert torch.allclose(ff.tip, pos, atol=1e-12)
    assert torch.allclose(ff.joint_axis.norm(dim=-1), torch.ones(10, 4, 4, dtype=torch.float64))
    for f, name in enumerate(allegro.FINGERS):
        idx = list(allegro.FINGER_JOINTS[name])
        assert torch.allclose(ff.col[:, f].transpose(-1, -2), jac[:, f][..., idx], atol=1e-12)
    palm = allegro.finger_frames(q)
    assert torch.allclose(model.palm_to_world(palm.joint_pos), ff.joint_pos, atol=1e-12)
    rot = model.base_rot.numpy()
    zeros = [0.0] * 16
    for n in range(q.shape[0]):
        qn = q[n].tolist()
        for j, v in zip(order, qn, strict=True):
            p.resetJointState(body, j, v, physicsClientId=bullet)
        # A link's world position: the joint origins are where pybullet puts the child links.
        for f, name in enumerate(allegro.FINGERS):
            for k, j in enumerate(allegro.FINGER_JOINTS[name]):
                link = p.getLinkState(body, order[j], computeForwardKinematics=True, physicsClientId=bullet)
                assert np.abs(np.asarray(link[4]) - ff.joint_pos[n, f, k].numpy()).max() < 1e-6
            _, ang = p.calculateJacobian(
                body, tip_ids[f], [0.0, 0.0, 0.0], qn, zeros, zeros, physicsClientId=bullet
            )
            # pybullet: base frame for a fixed base (docs/SIMULATION.md section 2, trap 1)
            ang_world = rot @ np.asarray(ang)
            idx = list(allegro.FINGER_JOINTS[name])
            assert np.abs(ang_world[:, idx] - ff.joint_axis[n, f].numpy().T).max() < 1e-6


def test_hand_model_world_frame_matches_pybullet(cfg, bullet):
    hand_cfg = cfg["scene"]["hand"]
    quat = np.asarray(hand_cfg["base_quat"], dtype=float)
    body, order, tip_ids = _load_hand(bullet, hand_cfg["base_pos"], (quat / np.linalg.norm(quat)).tolist())
    model = HandModel(cfg, dtype=torch.float64)
    q = _random_q(50, seed=5)
    pos, jac = model.fingertip_jacobians(q)
    ref = _bullet_tips(bullet, body, order, tip_ids, q.numpy())
    assert np.abs(pos.numpy() - ref).max() < 1e-6
    assert torch.allclose(model.fingertip_positions(q), pos)
    # World Jacobian = R_base x palm Jacobian; check by differences in the world frame.
    eps = 1e-6
    dq = torch.zeros(16, dtype=torch.float64)
    dq[13] = eps
    fd = (model.fingertip_positions(q + dq) - model.fingertip_positions(q - dq)) / (2 * eps)
    assert (fd - jac[..., 13]).abs().max() < 1e-8
    back = model.world_to_palm(pos)
    assert (back - allegro.fingertip_positions(q)).abs().max() < 1e-12


def test_batch_shapes_broadcast():
    q = _random_q(24, seed=6, dtype=torch.float32).reshape(2, 3, 4, 16)
    pos, jac = allegro.fingertip_jacobians(q)
    assert pos.shape == (2, 3, 4, 4, 3) and jac.shape == (2, 3, 4, 4, 3, 16)
    assert pos.dtype == torch.float32
    flat = allegro.fingertip_positions(q.reshape(-1, 16))
    assert torch.allclose(pos.reshape(-1, 4, 3), flat)
    single = allegro.fingertip_positions(q[0, 0, 0])
    assert single.shape == (4, 3)


def test_full_joints_inserts_ring_hold(cfg):
    model = HandModel(cfg, dtype=torch.float64)
    q12 = torch.arange(12, dtype=torch.float64).expand(5, 12)
    q = model.full_joints(q12)
    assert q.shape == (5, 16)
    assert torch.equal(q[:, allegro.PLANNED_JOINTS], q12)
    assert torch.equal(q[:, allegro.RING_JOINTS], model.ring_hold.expand(5, 4))


def test_planned_fingertips_select_fingers_and_joints(cfg):
    model = HandModel(cfg, dtype=torch.float64)
    q12 = _random_q(10, seed=7)[:, list(allegro.PLANNED_JOINTS)]
    pos, jac = model.planned_fingertips(q12)
    assert pos.shape == (10, 3, 3) and jac.shape == (10, 3, 3, 12)
    full_pos, full_jac = model.fingertip_jacobians(model.full_joints(q12))
    tips = [allegro.FINGERS.index(f) for f in allegro.PLANNED_FINGERS]
    assert torch.equal(pos, full_pos[:, tips])
    assert torch.equal(jac, full_jac[:, tips][..., list(allegro.PLANNED_JOINTS)])
    eps = 1e-6
    d = torch.zeros(12, dtype=torch.float64)
    d[9] = eps  # joint_13.0
    fd = (model.planned_fingertips(q12 + d)[0] - model.planned_fingertips(q12 - d)[0]) / (2 * eps)
    assert (fd - jac[..., 9]).abs().max() < 1e-8


def test_bad_input_is_refused_with_the_expected_shape(cfg):
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 16\), got \(3, 12\)"):
        allegro.fingertip_positions(torch.zeros(3, 12))
    with pytest.raises(ValueError, match="float32 or float64"):
        allegro.fingertip_jacobians(torch.zeros(3, 16, dtype=torch.int64))
    with pytest.raises(ValueError, match="torch.Tensor"):
        allegro.fingertip_positions(np.zeros((3, 16)))
    model = HandModel(cfg, dtype=torch.float32)
    with pytest.raises(ValueError, match="this HandModel is torch.float32"):
        model.fingertip_positions(torch.zeros(2, 16, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"q_planned must have shape \(\.\.\., 12\)"):
        model.full_joints(torch.zeros(2, 16))
    with pytest.raises(ValueError, match="dtype must be"):
        HandModel(cfg, dtype=torch.float16)
