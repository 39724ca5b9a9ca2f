"""avo_core.network: the project's DDS domain and localhost discovery unless the environment says
otherwise, and what lets discovery reach other machines."""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET

import pytest

from avo_core.config import ConfigError, load_config
from avo_core.network import (
    LOCALHOST_UDP_PROFILE,
    NetworkError,
    apply_network_defaults,
    network_exposure,
    network_settings,
)

CFG = load_config()


def test_defaults_apply_where_the_environment_sets_nothing() -> None:
    env: dict[str, str] = {}
    line = apply_network_defaults(CFG, env)
    # LOCALHOST without shared memory: rmw's own LOCALHOST mode always adds it, so avo's profile
    assert env == {
        "ROS_DOMAIN_ID": "42",
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(LOCALHOST_UDP_PROFILE),
    }
    assert line == (
        "ROS domain 42 (ros.network.domain_id), discovery LOCALHOST (ros.network.discovery_range), "
        "UDPv4 only, no shared memory (ros.network.shared_memory; "
        "FASTRTPS_DEFAULT_PROFILES_FILE: fastdds_localhost_udp.xml)"
    )
    assert network_exposure(env) is None
    # a child process resolves the parent's environment to the same, and says where it came from
    child = dict(env)
    line = apply_network_defaults(CFG, child)
    assert child == env and network_exposure(child) is None
    assert "discovery LOCALHOST (ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT with " in line


def test_the_profile_is_rmws_localhost_mode_on_udp_alone() -> None:
    root = ET.parse(LOCALHOST_UDP_PROFILE).getroot()
    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    (participant,) = root.findall("f:participant", ns)
    assert participant.get("is_default_profile") == "true"
    rtps = participant.find("f:rtps", ns)
    assert rtps.findtext("f:useBuiltinTransports", namespaces=ns) == "false"
    used = [t.text for t in rtps.findall("f:userTransports/f:transport_id", ns)]
    kinds = {
        d.findtext("f:transport_id", namespaces=ns): d.findtext("f:type", namespaces=ns)
        for d in root.findall("f:transport_descriptors/f:transport_descriptor", ns)
    }
    assert [kinds[t] for t in used] == ["UDPv4"]
    builtin = rtps.find("f:builtin", ns)
    assert builtin.find("f:metatrafficMulticastLocatorList", ns) is None
    peers = [a.text for a in builtin.findall("f:initialPeersList/f:locator/f:udpv4/f:address", ns)]
    assert peers == ["127.0.0.1"]
    period = builtin.find("f:discovery_config/f:leaseAnnouncement", ns)  # bench/dds_restart.py
    sec, nanosec = (int(period.findtext(f"f:{k}", namespaces=ns)) for k in ("sec", "nanosec"))
    assert sec + 1e-9 * nanosec == 0.5


@pytest.mark.parametrize(
    ("env", "range_", "expect"),
    [
        ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, "SUBNET", {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}),
        ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}, "OFF", {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}),
        ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"}, "SYSTEM_DEFAULT", {}),
        ({"FASTDDS_BUILTIN_TRANSPORTS": "SHM"}, "LOCALHOST", {}),
        ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/lab/fastdds.xml"}, "LOCALHOST", {}),
        ({"ROS_STATIC_PEERS": "10.0.0.2"}, "LOCALHOST", {}),
    ],
)
def test_shared_memory_is_switched_off_only_where_the_environment_leaves_it_to_us(
    env, range_, expect
) -> None:
    resolved = dict(env)
    line = apply_network_defaults(CFG, resolved)
    assert resolved["ROS_AUTOMATIC_DISCOVERY_RANGE"] == range_
    assert {k: v for k, v in resolved.items() if k not in env and k.startswith("FAST")} == expect, line
    if not expect:
        assert (
            "UDPv4 only" not in line and "FASTRTPS_DEFAULT_PROFILES_FILE" not in resolved.keys() - env.keys()
        )
    shared = load_config(overrides={"ros": {"network": {"shared_memory": True}}})
    resolved = {}
    assert "Fast DDS's shared memory and UDPv4 (ros.network.shared_memory)" in apply_network_defaults(
        shared, resolved
    )
    assert resolved["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and not any(
        k.startswith("FAST") for k in resolved
    )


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
