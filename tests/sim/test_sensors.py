"""Sensor emulation: sample instants, interpolation, Vicon noise / latency / drop-outs."""

from __future__ import annotations

import numpy as np
import pytest

from avo_core.objects.rotations_np import rotvec_to_quat
from sim_bridge.sensors import RateSampler, ViconEmulator, interpolate

DT = 1.0 / 240.0


def test_rate_sampler_gives_333_hz_from_240_hz_steps():
    s = RateSampler(333.0)
    instants = [t for k in range(1, 241) for t in s.due(k * DT)]
    assert len(instants) == 333
    assert np.allclose(np.diff(instants), 1 / 333.0)
    assert instants[-1] <= 1.0 + 1e-9
    with pytest.raises(ValueError, match=r"sim\.node\.clock_rate must be > 0 Hz, got 0"):
        RateSampler(0.0, what="sim.node.clock_rate")


def test_interpolate():
    a, b = np.array([0.0, 2.0]), np.array([1.0, 4.0])
    assert np.allclose(interpolate(0.0, a, 1.0, b, 0.25), [0.25, 2.5])
    assert np.allclose(interpolate(0.0, a, 1.0, b, 2.0), b)


def run(vicon: ViconEmulator, seconds: float):
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    out = []
    for k in range(1, round(seconds / DT) + 1):
        t = k * DT
        vicon.capture(t, np.zeros(3), quat)
        out += [(t, f) for f in vicon.ready(t)]
    return out


def test_vicon_rate_and_latency():
    frames = run(ViconEmulator(100.0, latency=0.02), 1.0)
    stamps = np.array([f.stamp for _, f in frames])
    assert len(frames) == 98  # frames captured after 0.98 s are still in flight at 1 s
    assert np.allclose(np.diff(stamps), 0.01)
    delay = np.array([t - f.stamp for t, f in frames])
    assert np.all(delay >= 0.02 - 1e-9) and np.all(delay < 0.02 + DT)


def test_vicon_noise_and_dropout_statistics():
    vicon = ViconEmulator(200.0, position_noise=0.001, rotation_noise=0.01, dropout=0.2, seed=3)
    frames = run(vicon, 10.0)
    assert vicon.captured == 2000
    assert 0.17 < vicon.dropped / vicon.captured < 0.23
    assert len(frames) == vicon.captured - vicon.dropped
    pos = np.array([f.position for _, f in frames])
    assert pos.std(axis=0) == pytest.approx([0.001] * 3, rel=0.1)
    quats = np.array([f.quat for _, f in frames])
    assert np.allclose(np.linalg.norm(quats, axis=1), 1.0)
    angles = 2 * np.arccos(np.clip(np.abs(quats[:, 3]), 0, 1))
    # |rotation vector| of a 3-D Gaussian with std s has RMS s sqrt(3).
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(0.01 * np.sqrt(3), rel=0.1)


def test_vicon_is_reproducible_for_a_seed():
    a = run(ViconEmulator(100.0, position_noise=0.001, dropout=0.3, seed=5), 0.5)
    b = run(ViconEmulator(100.0, position_noise=0.001, dropout=0.3, seed=5), 0.5)
    assert [f.stamp for _, f in a] == [f.stamp for _, f in b]
    assert all(np.array_equal(x.position, y.position) for (_, x), (_, y) in zip(a, b, strict=True))


def test_vicon_zero_pose_dropouts():
    vicon = ViconEmulator(100.0, dropout=0.5, seed=1, dropout_mode="zero")
    frames = run(vicon, 1.0)
    zeros = [f for _, f in frames if not np.any(f.quat)]
    assert len(frames) == vicon.captured  # every frame published, the lost ones as zeros
    assert len(zeros) == vicon.dropped > 20
    assert all(not np.any(f.position) for f in zeros)


def test_vicon_bad_settings_refused():
    with pytest.raises(ValueError, match="dropout_mode"):
        ViconEmulator(100.0, dropout_mode="nan")
    with pytest.raises(ValueError, match="probability"):
        ViconEmulator(100.0, dropout=1.0)
    with pytest.raises(ValueError, match="> 0 Hz"):
        ViconEmulator(0.0)


def test_rotvec_to_quat():
    q = rotvec_to_quat(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(q, [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
