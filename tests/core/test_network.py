"""avo_core.network: the project's DDS domain and localhost discovery unless the environment says
otherwise, and what lets discovery reach other machines."""

from __future__ import annotations

import copy

import pytest

from avo_core.config import ConfigError, load_config
from avo_core.network import NetworkError, apply_network_defaults, network_exposure, network_settings

CFG = load_config()


def test_defaults_apply_where_the_environment_sets_nothing() -> None:
    env: dict[str, str] = {}
    line = apply_network_defaults(CFG, env)
    assert env == {"ROS_DOMAIN_ID": "42", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    assert line == "ROS domain 42 (ros.network.domain_id), discovery LOCALHOST (ros.network.discovery_range)"
    assert network_exposure(env) is None


def test_the_environment_wins_and_is_named() -> None:
    env = {"ROS_DOMAIN_ID": "7", "ROS_AUTOMATIC_DISCOVERY_RANGE": "subnet"}
    line = apply_network_defaults(CFG, env)
    assert env["ROS_DOMAIN_ID"] == "7" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert "(ROS_DOMAIN_ID)" in line and "(ROS_AUTOMATIC_DISCOVERY_RANGE)" in line
    assert network_exposure(env) == "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET"


def test_static_peers_and_an_unset_range_count_as_exposure() -> None:
    assert network_exposure({}) == "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET"  # rmw's own default
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_STATIC_PEERS": "192.168.1.5"}
    assert network_exposure(env) == "ROS_STATIC_PEERS=192.168.1.5"
    assert network_exposure({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}) is None


@pytest.mark.parametrize(
    ("env", "overrides", "message"),
    [
        (
            {"ROS_DOMAIN_ID": "abc"},
            {},
            "the environment's ROS_DOMAIN_ID must be an integer 0..232, got 'abc'",
        ),
        ({"ROS_DOMAIN_ID": "300"}, {}, "must be an integer 0..232"),
        ({}, {"domain_id": -1}, "ros.network.domain_id must be an integer 0..232, got -1"),
        (
            {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LAN"},
            {},
            "must be one of LOCALHOST, SUBNET, OFF, SYSTEM_DEFAULT",
        ),
        ({}, {"discovery_range": "everywhere"}, "ros.network.discovery_range must be one of"),
    ],
)
def test_bad_values_are_named(env, overrides, message) -> None:
    cfg = copy.deepcopy(CFG)
    cfg["ros"]["network"].update(overrides)  # past the load's check (a config value is refused there too)
    with pytest.raises(NetworkError, match=message.replace(".", r"\.").replace("(", r"\(")):
        network_settings(cfg, env)
    if overrides:
        with pytest.raises(
            ConfigError, match=rf"^overrides: 'ros\.network\.{next(iter(overrides))}' must be"
        ):
            load_config(overrides={"ros": {"network": overrides}})
