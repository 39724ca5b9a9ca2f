"""Vicon adapter: bad quaternions and jumps rejected, calibration applied, sample age tracked."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avo_core.config import load_config

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseStamped, TransformStamped  # noqa: E402

from avo_core.objects.rotations_np import quat_angle  # noqa: E402
from avo_rclpy import qos, to_time  # noqa: E402
from hardware_bridge.vicon_adapter import MocapFilter, ViconAdapterNode  # noqa: E402

S2 = math.sqrt(0.5)
CAL = {"mocap_to_world_xyz": [1.0, 2.0, 3.0], "mocap_to_world_quat": [0.0, 0.0, S2, S2]}  # 90 deg about z


VICON = load_config()["hardware"]["vicon"]


def vicon_cfg(**over):
    v = dict(VICON)
    v.update(over)
    return v


@pytest.mark.parametrize(
    ("quat", "why"),
    [
        ([0.0, 0.0, 0.0, 0.0], "zero (occluded)"),
        ([float("nan"), 0.0, 0.0, 1.0], "norm nan"),
        ([0.0, 0.0, 0.0, 1.2], "norm 1.2"),
        ([0.0, 0.0, 0.0, 0.5], "norm 0.5"),
    ],
)
def test_bad_quaternions_are_rejected(quat, why):
    f = MocapFilter(vicon_cfg())
    v = f([0.0, 0.0, 1.0], quat, now=0.0)
    assert not v.ok and why in v.reason and f.rejected["quaternion"] == 1 and f.last is None


def test_nan_position_rejected_and_near_unit_quaternion_renormalised():
    f = MocapFilter(vicon_cfg())
    assert not f([math.nan, 0, 0], [0, 0, 0, 1], 0.0).ok
    v = f([0, 0, 1], [0, 0, 0, 1.02], 0.0)
    assert v.ok and np.linalg.norm(v.quat) == pytest.approx(1.0)


def test_calibration_maps_mocap_to_world():
    f = MocapFilter(vicon_cfg(**CAL))
    v = f([1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], 0.0)
    np.testing.assert_allclose(v.position, [1.0, 3.0, 3.0], atol=1e-12)  # x_m -> y_w, then shifted
    np.testing.assert_allclose(v.quat, [0.0, 0.0, S2, S2], atol=1e-12)


unit_quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


@settings(max_examples=50, deadline=None)
@given(p=st.lists(st.floats(-2, 2), min_size=3, max_size=3), q=unit_quats, cal=unit_quats)
def test_to_mocap_inverts_to_world(p, q, cal):
    q = np.array(q) / np.linalg.norm(q)
    cal = np.array(cal) / np.linalg.norm(cal)
    f = MocapFilter(vicon_cfg(mocap_to_world_xyz=[0.3, -0.2, 1.0], mocap_to_world_quat=cal.tolist()))
    pw, qw = f.to_world(np.array(p), q)
    pm, qm = f.to_mocap(pw, qw)
    np.testing.assert_allclose(pm, p, atol=1e-9)
    assert quat_angle(qm, q) < 1e-6
    # distances are preserved by the calibration
    assert np.linalg.norm(pw - f.t_cal) == pytest.approx(np.linalg.norm(p), abs=1e-9)


def test_jumps_rejected_until_the_last_good_sample_is_stale():
    f = MocapFilter(vicon_cfg(jump_distance=0.05, jump_angle=0.5, stale_age=0.5))
    ident = [0.0, 0.0, 0.0, 1.0]
    assert f([0, 0, 1], ident, 0.0).ok
    assert f([0.03, 0, 1], ident, 0.01).ok  # small move: fine
    v = f([0.2, 0, 1], ident, 0.02)
    assert not v.ok and "jump rejected" in v.reason
    turned = [math.sin(0.4), 0.0, 0.0, math.cos(0.4)]  # 0.8 rad about x
    assert not f([0.03, 0, 1], turned, 0.03).ok
    assert f.rejected["jump"] == 2
    assert f.age(0.3) == pytest.approx(0.29)
    assert f([0.2, 0, 1], ident, 0.6).ok  # last good is 0.59 s old: re-anchor
    assert f.age(0.6) == 0.0 and f.accepted == 3


def test_node_receiver_source_filters_calibrates_and_reports_age(ros_graph):
    cfg = load_config(
        overrides={"hardware": {"vicon": {"source": "pose", "source_topic": "/lab/screwdriver/screwdriver",
                                          "stale_age": 0.3, **CAL}}}
    )  # fmt: skip
    ros_graph.add(ViconAdapterNode(cfg, context=ros_graph.context))
    probe = ros_graph.node("probe")
    src = probe.create_publisher(PoseStamped, "/lab/screwdriver/screwdriver", qos(5, False))
    out: list[TransformStamped] = []
    probe.create_subscription(TransformStamped, cfg["ros"]["topics"]["mocap"], out.append, qos(50, False))
    diags: list[DiagnosticArray] = []
    probe.create_subscription(
        DiagnosticArray, cfg["hardware"]["vicon"]["diagnostics_topic"], diags.append, qos(5, True)
    )
    ros_graph.spin_until(lambda: src.get_subscription_count() > 0, what="adapter subscription")

    def pose(x, q):
        m = PoseStamped()
        m.pose.position.x, m.pose.position.z = x, 0.5
        o = m.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        return m

    seq = [
        pose(0.0, (0, 0, 0, 1)),
        pose(0.0, (0, 0, 0, 0)),  # occluded
        pose(0.0, (math.nan, 0, 0, 1)),
        pose(0.5, (0, 0, 0, 1)),  # jump
        pose(0.01, (0, 0, 0, 1)),
    ]
    for m in seq:
        src.publish(m)
        ros_graph.spin_for(0.02)
    ros_graph.spin_until(lambda: len(out) >= 2, what="two good samples")
    ros_graph.spin_for(0.05)
    assert len(out) == 2
    t = out[-1].transform
    np.testing.assert_allclose(
        [t.translation.x, t.translation.y, t.translation.z], [1.0, 2.01, 3.5], atol=1e-9
    )
    np.testing.assert_allclose([t.rotation.z, t.rotation.w], [S2, S2], atol=1e-9)
    assert out[-1].header.frame_id == "world" and out[-1].child_frame_id == "vicon/screwdriver/screwdriver"

    def last_diag():
        return {kv.key: kv.value for kv in diags[-1].status[0].values} if diags else {}

    ros_graph.spin_until(lambda: last_diag().get("accepted") == "2", what="diagnostics")
    d = last_diag()
    assert d["quaternion"] == "2" and d["jump"] == "1" and float(d["age_s"]) < 0.3
    ros_graph.spin_until(
        lambda: diags[-1].status[0].level == DiagnosticStatus.STALE, timeout=2.0, what="stale"
    )
    assert float(last_diag()["age_s"]) > 0.3


def test_node_emulated_ethz_bridge_gives_the_upright_screwdriver(ros_graph):
    cfg = load_config(overrides={"hardware": {"vicon": CAL}})
    ros_graph.add(ViconAdapterNode(cfg, context=ros_graph.context, emulate=True))
    out: list[TransformStamped] = []
    ros_graph.node("probe").create_subscription(
        TransformStamped, cfg["ros"]["topics"]["mocap"], out.append, qos(50, False)
    )
    ros_graph.spin_until(lambda: len(out) >= 5, what="emulated samples")
    t = out[-1].transform
    pivot = cfg["scene"]["screwdriver"]["pivot_pos"]
    np.testing.assert_allclose([t.translation.x, t.translation.y, t.translation.z], pivot, atol=1e-9)
    np.testing.assert_allclose(
        [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w], [0, 0, 0, 1], atol=1e-9
    )


def test_source_topic_equal_to_output_is_refused(ros_graph):
    cfg = load_config(overrides={"hardware": {"vicon": {"source_topic": "/vicon/screwdriver/screwdriver"}}})
    with pytest.raises(ValueError, match="equals the output topic"):
        ViconAdapterNode(cfg, context=ros_graph.context)


@pytest.mark.parametrize("mode", ["source", "receive"])
def test_node_keeps_a_sane_bridge_stamp_and_replaces_a_bad_one(ros_graph, mode):
    cfg = load_config(overrides={"hardware": {"vicon": {"stamp": mode}}})
    node = ros_graph.add(ViconAdapterNode(cfg, context=ros_graph.context))
    probe = ros_graph.node("probe")
    src = probe.create_publisher(TransformStamped, cfg["hardware"]["vicon"]["source_topic"], qos(5, False))
    out: list[TransformStamped] = []
    probe.create_subscription(TransformStamped, cfg["ros"]["topics"]["mocap"], out.append, qos(50, False))
    ros_graph.spin_until(lambda: src.get_subscription_count() > 0, what="adapter subscription")
    max_age = cfg["hardware"]["vicon"]["stamp_max_age"]

    def sample(stamp_s):
        m = TransformStamped()
        m.header.stamp = to_time(stamp_s)
        m.transform.translation.z = 1.2
        m.transform.rotation.w = 1.0
        return m

    clock = node.get_clock()
    now = clock.now().nanoseconds * 1e-9
    sent = [now - 0.02, now - 0.02, 0.0, now - 10 * max_age, now + 5.0]  # latency-corrected, x2, then bad
    for t in sent:
        src.publish(sample(t))
        ros_graph.spin_for(0.02)
    ros_graph.spin_until(lambda: len(out) == len(sent), what="all samples out")
    got = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in out]
    received = now - 0.5  # every output stamp of a bad sample is a receive time after `now`
    if mode == "source":
        assert got[:2] == pytest.approx(sent[:2], abs=1e-6)  # the bridge's, latency correction kept
        assert all(g > received for g in got[2:]) and node.stamp_fallbacks == 3
    else:
        assert all(g >= now for g in got) and node.stamp_fallbacks == 0
