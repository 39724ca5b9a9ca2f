"""Physical honesty: every hand link collides (held grasps keep the links out of the screwdriver,
a finger curled into the handle is stopped by its phalanges, the reset filters starts whose links
touch it), and planner and simulator read one object."""

from __future__ import annotations

import copy

import numpy as np
import pybullet as p
import pytest

from avo_core.robots.urdf_gen import LinkShapes, allegro_urdf
from sim_bridge.env import InfeasibleStartError, ScrewdriverEnv

# The bound on any non-tip link's penetration (m).
MAX_PENETRATION = 0.0015


def _deepest_link_overlap(env: ScrewdriverEnv) -> tuple[float, str]:
    """The geometric overlap (m, > 0 inside) of the deepest non-tip link with the screwdriver.

    ``getClosestPoints`` ignores collision filters, so this measures the shapes themselves: a
    simulator that let links pass through the handle would show their overlap here.
    """
    deepest, where = 0.0, ""
    for j in env._non_tip_links:
        for cp in p.getClosestPoints(env.hand, env.obj, 0.005, linkIndexA=j, physicsClientId=env.cid):
            if -cp[8] > deepest:
                deepest, where = -cp[8], env._link_names[j]
    return deepest, where


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_a_held_grasp_keeps_every_link_out_for_5_s(env, seed):
    env.reset(seed=seed)
    worst = (0.0, "")
    for _ in range(25):  # 5 s in 0.2 s steps, holding the reset's targets
        env.advance(round(0.2 / env.dt))
        worst = max(worst, _deepest_link_overlap(env))
    obs = env.observe()
    assert worst[0] <= MAX_PENETRATION, f"seed {seed}: {worst[1]} {1e3 * worst[0]:.2f} mm inside"
    assert obs.max_link_penetration <= MAX_PENETRATION, obs.max_link_penetration_link
    assert not obs.dropped


def test_a_finger_curled_into_the_handle_is_stopped_by_its_links(env):
    """Fails with the tip-only collision filter: the phalanges would pass through the handle."""
    obs = env.reset(seed=0)
    q = obs.q_target.copy()
    q[[5, 6, 7]] += [0.5, 1.0, 1.0]  # the middle finger curls around the handle
    env.step(np.clip(q, env.lower, env.upper))
    obs = env.observe()
    link = obs.max_link_penetration_link
    assert link in {"link_5", "link_6", "link_7"}, f"no middle-finger link touched the handle: {link!r}"
    # a contact, not a pass-through: the link is stopped at the surface
    assert _deepest_link_overlap(env)[0] <= MAX_PENETRATION
    assert obs.max_link_penetration <= MAX_PENETRATION


def test_starts_whose_links_touch_the_screwdriver_are_resampled(cfg):
    strict = copy.deepcopy(cfg)
    strict["sim"]["reset"]["min_link_clearance"] = 0.5  # no link can be 0.5 m away
    strict["sim"]["reset"]["max_attempts"] = 2
    with ScrewdriverEnv(strict) as e, pytest.raises(InfeasibleStartError, match=r"link_\d+ is .* mm from"):
        e.reset(seed=0)


def test_reset_record_starts_clean_and_the_trial_record_is_kept(env):
    obs = env.reset(seed=3)
    assert obs.max_link_penetration == 0.0 and obs.max_link_penetration_link == ""
    state = env.get_state()
    env.step(env.q_target)
    restored = env.set_state(state)
    assert restored.max_link_penetration == state.max_link_penetration


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda links: links.update(distal_length=-0.01), "scene.hand.links.distal_length"),
        (lambda links: links.update(thumb_distal_length=0.0), "scene.hand.links.thumb_distal_length"),
        (lambda links: links.update(cross_section=[0.0196, -0.02]), r"scene.hand.links.cross_section\[1\]"),
        (lambda links: links.update(cross_section=[0.0196]), "scene.hand.links.cross_section"),
        (lambda links: links.update(distal_length=0.05), "scene.hand.links.distal_length"),
    ],
)
def test_a_link_shape_that_does_not_fit_is_refused_naming_the_key(cfg, edit, key):
    hand = copy.deepcopy(cfg["scene"]["hand"])
    edit(hand["links"])
    with pytest.raises(ValueError, match=key):
        LinkShapes.from_config(hand)
    bad = copy.deepcopy(cfg)
    bad["scene"]["hand"] = hand
    with pytest.raises(ValueError, match=key):
        ScrewdriverEnv(bad)


def test_a_changed_link_shape_reaches_the_simulator(cfg):
    wide = copy.deepcopy(cfg)
    wide["scene"]["hand"]["links"]["distal_length"] = 0.0267
    assert allegro_urdf(wide["scene"]["hand"]) != allegro_urdf(cfg["scene"]["hand"])
    with ScrewdriverEnv(wide) as e:
        link3 = next(j for j, n in e._link_names.items() if n == "link_3")
        shape = p.getCollisionShapeData(e.hand, link3, physicsClientId=e.cid)[0]
        assert shape[3][2] == pytest.approx(0.0267)  # the box's length along the finger


def test_evaluate_refuses_a_bad_link_shape_before_making_its_directory(tmp_path, capsys):
    from avo_core.cli import main

    params = tmp_path / "p.yaml"
    params.write_text("scene:\n  hand:\n    links:\n      distal_length: -0.01\n", encoding="utf-8")
    out = tmp_path / "ev"
    argv = ["evaluate", "--budget", "low", "--trials", "1", "--seed", "2000", "--params", str(params)]
    assert main([*argv, "--out", str(out)]) == 2
    assert "'scene.hand.links.distal_length' must be a number > 0" in capsys.readouterr().err
    assert not out.exists()


def test_the_evaluation_hash_covers_what_decides_a_trial(cfg):
    from avo_core.eval.experiment import config_hash, evaluation_config

    base = config_hash(evaluation_config(cfg))
    other = copy.deepcopy(cfg)
    other["ros"]["node"]["spin_timeout_s"] = 1.0  # how nodes run: not the trials
    other["hardware"] = {"anything": 1}
    assert config_hash(evaluation_config(other)) == base
    other["task"]["costs"]["goal_final"] = 30.0
    assert config_hash(evaluation_config(other)) != base
    other = copy.deepcopy(cfg)
    other["scene"]["hand"]["links"]["distal_length"] = 0.02
    assert config_hash(evaluation_config(other)) != base
    # the diffusion section decides the diffusion methods' trials only
    other = copy.deepcopy(cfg)
    other["diffusion"]["contact_cost"]["weight"] = 123.0
    for method in ("to", "avo", "single_vf"):
        assert config_hash(evaluation_config(other, method)) == config_hash(evaluation_config(cfg, method))
    for method in ("diffusion_to", "diffusion_to_contact", "hybrid"):
        assert config_hash(evaluation_config(other, method)) != config_hash(evaluation_config(cfg, method))


def test_planner_and_simulator_read_one_mass_and_one_friction(cfg):
    """One source each: the part masses (their sum and centre of mass in the planner's gravity
    term, the simulated bodies' masses and, through the generated URDF, their inertias) and
    scene.friction.fingertip_object (the planner's friction pyramid, the simulated contact)."""
    import math

    import torch

    from avo_core.objects.screwdriver import Screwdriver
    from avo_core.robots.allegro import HandModel
    from avo_core.task import task_from_config
    from avo_core.task.constraints import ModeConstraints
    from avo_core.task.modes import ContactMode

    heavy = copy.deepcopy(cfg)
    heavy["scene"]["screwdriver"]["handle_mass"] = 0.5
    heavy["scene"]["friction"]["fingertip_object"] = 0.6
    for c in (cfg, heavy):
        sd, fr = c["scene"]["screwdriver"], c["scene"]["friction"]["fingertip_object"]
        total = sd["shaft_mass"] + sd["handle_mass"] + sd["cap_mass"]
        model = Screwdriver(c, dtype=torch.float64)
        task = task_from_config(c)
        rows = ModeConstraints(
            ContactMode((1, 1, 1), task.fingers),
            task.constraints,
            HandModel(c, dtype=torch.float64),
            model,
            3.0,
        )
        assert float(-rows.gravity_force[2]) == pytest.approx(task.constraints.gravity * total)
        assert rows.mu_facet == pytest.approx(fr * math.cos(math.pi / task.constraints.pyramid_sides))
        with ScrewdriverEnv(c) as e:
            masses = {
                p.getJointInfo(e.obj, j, physicsClientId=e.cid)[12].decode(): p.getDynamicsInfo(
                    e.obj, j, physicsClientId=e.cid
                )[0]
                for j in range(p.getNumJoints(e.obj, physicsClientId=e.cid))
            }
            assert masses["shaft"] + masses["handle"] + masses["cap"] == pytest.approx(total)
            tip = p.getDynamicsInfo(e.hand, e._tips[0], physicsClientId=e.cid)[1]
            handle = p.getDynamicsInfo(e.obj, e._handle_link, physicsClientId=e.cid)[1]
            assert tip * handle == pytest.approx(fr)  # pybullet multiplies the two sides
