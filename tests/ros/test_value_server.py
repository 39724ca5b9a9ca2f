"""The value-function server with a small ensemble made and saved in the test."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from avo_msgs.srv import EvaluateValue

from avo_core.config import ConfigError, load_config
from avo_core.value import ValueEnsemble, load_checkpoint, save_checkpoint, select_members
from avo_ros.value_server import ValueServerNode

pytestmark = pytest.mark.ros


@pytest.fixture
def server(graph, tmp_path: Path):
    gen = torch.Generator().manual_seed(0)
    ens = ValueEnsemble(4, 8, 15, 1, "turn", generator=gen, dtype=torch.float64)
    ens.set_normalisation(
        torch.zeros(17, dtype=torch.float64), torch.ones(17, dtype=torch.float64) * 0.5, 1.0, 2.0
    )
    path = save_checkpoint(ens, tmp_path / "turn.pt")
    # regrasp without a checkpoint (the shipped one is replaced): its queries must be refused
    modes = {"turn": {"checkpoint": str(path)}, "regrasp": {"checkpoint": None}}
    cfg = load_config(overrides={"value": {"modes": modes}, "ros": {"use_sim_time": True}})
    node = graph.add(ValueServerNode(cfg, context=graph.context))
    # Wall time even in a sim-time graph: no /clock subscription waking it.
    assert node.get_parameter("use_sim_time").value is False
    assert "/clock" not in dict(node.get_subscriber_names_and_types_by_node("avo_value_server", "/"))
    client = graph.node("planner_stub").create_client(EvaluateValue, cfg["ros"]["services"]["evaluate_value"])
    assert graph.spin_until(client.service_is_ready)

    def call(**fields) -> EvaluateValue.Response:
        req = EvaluateValue.Request()
        for k, v in fields.items():
            setattr(req, k, v)
        fut = client.call_async(req)
        assert graph.spin_until(fut.done)
        return fut.result()

    return node, call, path


def test_answers_means_variances_and_gradients_like_in_process(server) -> None:
    node, call, path = server
    rng = np.random.default_rng(1)
    k = 6
    states = rng.normal(size=(k, 15))
    knots = np.arange(k, dtype=np.uint32)
    zeta = rng.normal(size=(k, 1))
    resp = call(
        mode="turn", states=states.ravel(), knot_indices=knots, zeta=zeta.ravel(), want_gradients=True
    )
    assert resp.success, resp.message
    assert resp.ensemble_size == 4
    ref = load_checkpoint(path, dtype=torch.float64).evaluate(
        torch.from_numpy(states),
        torch.from_numpy(knots.astype(float)),
        torch.from_numpy(zeta),
        gradients=True,
    )
    assert np.allclose(resp.mean, ref.mean.numpy()) and np.allclose(resp.variance, ref.variance.numpy())
    assert np.allclose(np.reshape(resp.mean_grad, (k, 15)), ref.mean_grad.numpy())
    assert np.allclose(np.reshape(resp.variance_grad, (k, 15)), ref.variance_grad.numpy())
    resp = call(
        mode="turn", states=states.ravel(), knot_indices=knots, zeta=zeta.ravel(), want_gradients=False
    )
    assert resp.success and len(resp.mean_grad) == 0 and len(resp.variance_grad) == 0


def test_a_member_selection_is_that_sub_ensemble_single_vf(server) -> None:
    node, call, path = server
    rng = np.random.default_rng(2)
    states, knots, zeta = rng.normal(size=(5, 15)), np.arange(5, dtype=np.uint32), rng.normal(size=(5, 1))
    full = load_checkpoint(path, dtype=torch.float64)
    for members in ([2], [3, 0]):
        resp = call(
            mode="turn", states=states.ravel(), knot_indices=knots, zeta=zeta.ravel(), want_gradients=True,
            members=members,
        )  # fmt: skip
        assert resp.success, resp.message
        assert resp.ensemble_size == len(members)
        ref = select_members(full, members).evaluate(
            torch.from_numpy(states), torch.from_numpy(knots.astype(float)), torch.from_numpy(zeta), True
        )
        assert np.allclose(resp.mean, ref.mean.numpy()) and np.allclose(resp.variance, ref.variance.numpy())
        assert np.allclose(np.reshape(resp.mean_grad, (5, 15)), ref.mean_grad.numpy())
    assert np.all(np.asarray(call(
        mode="turn", states=states.ravel(), knot_indices=knots, zeta=zeta.ravel(), members=[1]
    ).variance) == 0)  # fmt: skip


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        (
            {"mode": "turn", "states": np.zeros(14), "knot_indices": [0], "zeta": [0.0]},
            "states has 14 values",
        ),
        (
            {"mode": "turn", "states": np.zeros(30), "knot_indices": [0], "zeta": [0.0, 0.0]},
            "2 states but 1 knot",
        ),
        (
            {"mode": "turn", "states": np.zeros(15), "knot_indices": [0], "zeta": []},
            "zeta of size 1 per state",
        ),
        ({"mode": "turn", "states": np.full(15, np.nan), "knot_indices": [0], "zeta": [0.0]}, "NaN"),
        ({"mode": "regrasp", "states": np.zeros(15), "knot_indices": [0]}, "no value-function checkpoint"),
        ({"mode": "spin", "states": np.zeros(15), "knot_indices": [0]}, "unknown mode 'spin'"),
        (
            {"mode": "turn", "states": np.zeros(15), "knot_indices": [0], "zeta": [0.0], "members": [1, 4]},
            "mode 'turn' has ensemble members 0..3; member 4 does not exist",
        ),
    ],
)
def test_bad_requests_are_refused_with_a_message(server, fields, match) -> None:
    node, call, _ = server
    resp = call(**fields)
    assert not resp.success and match in resp.message
    assert len(resp.mean) == 0
    # and the server keeps serving
    ok = call(mode="turn", states=np.zeros(15), knot_indices=[3], zeta=[0.2])
    assert ok.success and len(ok.mean) == 1


def test_corrupt_checkpoint_stops_the_node_at_start_with_the_path(tmp_path: Path) -> None:
    bad = tmp_path / "turn.pt"
    bad.write_bytes(b"garbage")
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"value": {"modes": {"turn": {"checkpoint": str(bad)}}}}))
    proc = subprocess.run(
        [sys.executable, "-m", "avo_ros.value_server", "--params", str(params)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "not a readable value checkpoint" in proc.stderr


def test_torch_threads_are_set_and_a_negative_count_is_refused(graph) -> None:
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        cfg = load_config(overrides={"ros": {"value_server": {"torch_threads": 1}}})
        graph.add(ValueServerNode(cfg, context=graph.context))
        assert torch.get_num_threads() == 1
        with pytest.raises(ConfigError, match=r"'ros\.value_server\.torch_threads' must be an integer >= 0"):
            load_config(overrides={"ros": {"value_server": {"torch_threads": -1}}})
    finally:
        torch.set_num_threads(before)
