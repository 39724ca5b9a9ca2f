"""avo_core.scene: the viewer's hand and screwdriver agree with the planner's own models."""

from __future__ import annotations

import numpy as np
import torch

from avo_core.config import load_config
from avo_core.objects.rotations import euler_to_matrix, euler_to_quat
from avo_core.robots.allegro import JOINT_NAMES, HandModel, joint_limits
from avo_core.scene import HandScene, ScrewdriverScene, matrix_to_quat, quat_from_x_to

CFG = load_config()
COLORS = {"shaft": [0.5] * 4, "handle": [0.5] * 4, "cap": [0.5] * 4}


def test_hand_scene_links_and_tips_match_the_planner_fk() -> None:
    hand = HandScene(CFG)
    assert hand.links[0] == "palm_link" and len(hand.links) == 21  # the palm and 20 links below it
    assert len(hand.joints) == 20 and sum(j.index is not None for j in hand.joints) == len(JOINT_NAMES)
    lo, hi = joint_limits(torch.float64)
    gen = torch.Generator().manual_seed(3)
    model = HandModel(CFG, dtype=torch.float64)
    for _ in range(5):
        q = lo + (hi - lo) * torch.rand(16, generator=gen, dtype=torch.float64)
        world = hand.world_transforms(q.numpy())
        tips = np.stack([world[t][:3, 3] for t in hand.tip_links])
        np.testing.assert_allclose(tips, model.fingertip_positions(q).numpy(), atol=1e-12)
        np.testing.assert_allclose(hand.fingertip_paths(q.numpy()), tips, atol=1e-12)
        # each link's frame: a rotation, and the palm at the configured base pose
        for t in world.values():
            np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(world["palm_link"][:3, 3], CFG["scene"]["hand"]["base_pos"], atol=1e-12)
    # every link has its URDF visual
    assert all(hand.shapes[link] for link in hand.links)


def test_screwdriver_pose_and_cap_path_use_the_object_model() -> None:
    sd = ScrewdriverScene(CFG, COLORS)
    e = torch.tensor([0.1, -0.2, 1.3], dtype=torch.float64)
    t = sd.pose_from_quat(euler_to_quat(e).tolist())
    np.testing.assert_allclose(t[:3, :3], euler_to_matrix(e).numpy(), atol=1e-9)
    np.testing.assert_allclose(t[:3, 3], CFG["scene"]["screwdriver"]["pivot_pos"])
    top = float(sd.model.length)
    np.testing.assert_allclose(sd.cap_path(e.numpy()), t[:3, :3] @ [0.0, 0.0, top] + t[:3, 3], atol=1e-9)
    # the three part cylinders stack from the pivot to the cap's top face
    tops = [s.pose[2, 3] + 0.5 * s.size[2] for s in sd.shapes]
    assert abs(max(tops) - top) < 1e-12


def test_quaternion_helpers() -> None:
    gen = np.random.default_rng(0)
    for _ in range(20):
        e = torch.as_tensor(gen.uniform(-3, 3, 3))
        r = euler_to_matrix(e).numpy()
        q = matrix_to_quat(r)
        q_ref = euler_to_quat(e).numpy()
        assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 1e-9
        v = gen.normal(size=3)
        qx = quat_from_x_to(v)
        rx = ScrewdriverScene(CFG, COLORS).pose_from_quat(qx)[:3, :3]
        np.testing.assert_allclose(rx[:, 0], v / np.linalg.norm(v), atol=1e-9)
    rx = ScrewdriverScene(CFG, COLORS).pose_from_quat(quat_from_x_to(np.array([-1.0, 0.0, 0.0])))[:3, :3]
    np.testing.assert_allclose(rx[:, 0], [-1.0, 0.0, 0.0], atol=1e-12)
