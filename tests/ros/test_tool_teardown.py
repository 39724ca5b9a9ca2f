"""A tool whose ROS clean-up hangs (seen once: a stopped ``topic hz`` inside the DDS participant's
destruction for over 30 s) stops waiting for it after ``tools.TEARDOWN_TIMEOUT_S`` and says so."""

from __future__ import annotations

import threading
import time

import pytest
from rclpy.node import Node

from avo_ros import tools


@pytest.fixture
def hanging_destroy(monkeypatch):
    release = threading.Event()
    real = Node.destroy_node

    def stuck(self):  # noqa: ANN001, ANN202
        release.wait(60.0)
        return real(self)

    monkeypatch.setattr(Node, "destroy_node", stuck)
    monkeypatch.setattr(tools, "TEARDOWN_TIMEOUT_S", 0.5)
    tools.teardown_hung.clear()
    yield release
    release.set()  # the stuck clean-up finishes in the background
    tools.teardown_hung.clear()


def test_a_hung_clean_up_is_left_behind_and_said(hanging_destroy, capsys):
    t0 = time.monotonic()
    with tools.tool("avo_teardown_test") as t:
        assert t.node.get_name() == "avo_teardown_test"
    took = time.monotonic() - t0
    assert took < 5.0, f"the tool waited {took:.1f} s for its clean-up"
    assert tools.teardown_hung.is_set()
    assert "the ROS clean-up did not finish within 0.5 s; not waiting for it" in capsys.readouterr().err


def test_a_clean_up_that_finishes_marks_nothing():
    tools.teardown_hung.clear()
    with tools.tool("avo_teardown_test_ok"):
        pass
    assert not tools.teardown_hung.is_set()
