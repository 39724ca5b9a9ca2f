"""avo_msgs is built and usable: two rclpy nodes exchange a ContactMode and an EvaluateValue call."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from avo_msgs.msg import ContactMode
from avo_msgs.srv import EvaluateValue
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

pytestmark = pytest.mark.ros


@pytest.fixture
def context():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def test_contact_mode_topic_and_evaluate_value_service(context) -> None:
    talker = rclpy.create_node("msgs_talker", context=context)
    listener = rclpy.create_node("msgs_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(talker)
    executor.add_node(listener)
    qos = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )

    received: list[ContactMode] = []
    listener.create_subscription(ContactMode, "/avo/contact_mode", received.append, qos)
    pub = talker.create_publisher(ContactMode, "/avo/contact_mode", qos)

    # The server computes something real from the request: mean = sum of each state row,
    # variance = number of the knot, so the test checks the payload made the round trip.
    def evaluate(req: EvaluateValue.Request, resp: EvaluateValue.Response) -> EvaluateValue.Response:
        k = len(req.knot_indices)
        rows = [req.states[15 * i : 15 * (i + 1)] for i in range(k)]
        resp.success = req.mode == "turn"
        resp.message = "" if resp.success else f"no ensemble for mode '{req.mode}'"
        resp.mean = [float(sum(r)) for r in rows]
        resp.variance = [float(t) for t in req.knot_indices]
        resp.ensemble_size = 16
        return resp

    talker.create_service(EvaluateValue, "/avo/value/evaluate", evaluate)
    client = listener.create_client(EvaluateValue, "/avo/value/evaluate")

    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        msg = ContactMode()
        msg.finger_names = ["index", "middle", "thumb"]
        msg.in_contact = [True, False, False]
        msg.subtask = "regrasp"
        msg.subtask_index = 1
        msg.horizon = 12
        pub.publish(msg)
        deadline = time.monotonic() + 10.0
        while not received and time.monotonic() < deadline:
            time.sleep(0.01)
        assert received, "ContactMode not received within 10 s"
        got = received[-1]
        assert list(got.finger_names) == ["index", "middle", "thumb"]
        assert list(got.in_contact) == [True, False, False]
        assert (got.subtask, got.subtask_index, got.horizon) == ("regrasp", 1, 12)

        assert client.wait_for_service(timeout_sec=10.0)
        req = EvaluateValue.Request()
        req.mode = "turn"
        req.states = [0.1 * i for i in range(30)]
        req.knot_indices = [3, 7]
        req.zeta = [1.0, 1.0]
        future = client.call_async(req)
        deadline = time.monotonic() + 10.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert future.done(), "EvaluateValue call did not complete within 10 s"
        resp = future.result()
        assert resp.success
        assert resp.mean.tolist() == pytest.approx(
            [sum(0.1 * i for i in range(15)), sum(0.1 * i for i in range(15, 30))]
        )
        assert resp.variance.tolist() == [3.0, 7.0]
        assert resp.ensemble_size == 16
    finally:
        executor.shutdown()
        talker.destroy_node()
        listener.destroy_node()


def test_array_fields_keep_every_value_and_refuse_what_does_not_fit() -> None:
    from avo_ros.common import float64_field, uint32_field

    values = np.array([[0.5, -1e-300], [np.inf, 1e300]])
    req = EvaluateValue.Request()
    req.states = float64_field(values)
    assert req.states.typecode == "d" and list(req.states) == [0.5, -1e-300, np.inf, 1e300]
    req.knot_indices = uint32_field(np.array([0, 7, 2**32 - 1]))
    assert req.knot_indices.typecode == "I" and list(req.knot_indices) == [0, 7, 2**32 - 1]
    for bad in ([-1], [2**32]):
        with pytest.raises(ValueError, match="uint32"):
            uint32_field(np.array(bad))
    assert len(float64_field(np.zeros((0, 15)))) == 0
