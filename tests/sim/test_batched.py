"""B worlds in one process behave exactly like B lone worlds (no mixing of pybullet clients)."""

from __future__ import annotations

import numpy as np
import pytest

from avo_core.config import load_config
from sim_bridge.batched import BatchedScrewdriverEnv
from sim_bridge.env import Observation, ScrewdriverEnv


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_batched_worlds_equal_lone_worlds(cfg):
    seeds = [21, 22, 23]
    rng = np.random.default_rng(1)
    with BatchedScrewdriverEnv(cfg, len(seeds)) as batch:
        obs = batch.reset(seeds)
        assert (
            obs.q.shape == (3, 16) and obs.dropped.shape == (3,) and obs["fingertip_pos"].shape == (3, 4, 3)
        )
        actions = [
            np.clip(obs.q_target + rng.normal(0, 0.03, (3, 16)), batch.envs[0].lower, batch.envs[0].upper)
            for _ in range(2)
        ]
        batched = [obs] + [batch.step(a) for a in actions]
        assert np.array_equal(batch.object_joint_angles(), batched[-1].object_euler)
    for b, seed in enumerate(seeds):
        with ScrewdriverEnv(cfg) as lone:
            single = [lone.reset(seed=seed)] + [lone.step(a[b]) for a in actions]
        for bo, so in zip(batched, single, strict=True):
            world = bo.world(b)
            for key in Observation.keys():
                assert np.array_equal(np.asarray(world[key]), np.asarray(so[key])), (b, key)
    assert not np.allclose(batched[-1].object_euler[0], batched[-1].object_euler[1])


def test_batched_refuses_bad_shapes_and_targets(cfg):
    with BatchedScrewdriverEnv(cfg, 2) as batch:
        with pytest.raises(ValueError, match="2 seeds for 2 worlds|1 seeds for 2 worlds"):
            batch.reset([1])
        obs = batch.reset([1, 2])
        with pytest.raises(ValueError, match=r"expected \(2, 16\)"):
            batch.step(np.zeros((3, 16)))
        bad = obs.q_target.copy()
        bad[1, 5] = np.inf
        t_before = obs.t.copy()
        with pytest.raises(ValueError, match="world 1: q_target is not finite at .*joint_5.0"):
            batch.step(bad)
        assert np.array_equal(batch.observe().t, t_before)  # no world moved
    with pytest.raises(ValueError, match="num_worlds"):
        BatchedScrewdriverEnv(cfg, 0)
