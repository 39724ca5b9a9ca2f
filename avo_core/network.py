"""Which DDS network the avo processes join: the domain id and the discovery range (no ROS here).

Fast DDS in the pip wheels has no DDS security (no authentication, access control or
encryption plugins), so any process that discovers the graph can publish to it. The defaults
keep it small: ``ros.network.domain_id`` (a project domain, not ROS's default 0) and
``ros.network.discovery_range`` (``LOCALHOST``: discovery never leaves this machine), each used
only where the environment does not set ``ROS_DOMAIN_ID`` / ``ROS_AUTOMATIC_DISCOVERY_RANGE``
itself. :func:`apply_network_defaults` writes them into an environment (``os.environ`` before
rclpy starts, or a child's); :func:`network_exposure` says why a resolved environment lets
discovery reach other machines (the hardware launch refuses that unless ``--allow-network``).

Shared memory (``ros.network.shared_memory``, off as shipped). Fast DDS 2.14's shared-memory
transport is reported not to survive a participant killed mid-operation: the others that deliver
to it can stall for good, even after it restarts (eProsima/Fast-DDS#5469, #2811, #1144). The
launcher restarts a killed node by design and the fault matrix kills nodes; with shared memory a
CI run saw /avo/state stop ~4 s after the planner was SIGKILLed (about when its restarted copy
joins) and never come back, every process alive, so the next task could not start. A dead
process's UDP socket only drops datagrams. How it is switched off:

- discovery LOCALHOST: rmw_fastrtps's LOCALHOST mode always adds the shared-memory transport, so
  the processes get ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` and the Fast DDS profile
  :data:`LOCALHOST_UDP_PROFILE` (``FASTRTPS_DEFAULT_PROFILES_FILE``), which does what that mode
  does on UDPv4 alone (no multicast, 127.0.0.1 the one initial peer), and announces each
  participant every 0.5 s instead of 3 s, so a restarted node is heard within about that
  (bench/dds_restart.py; the profile's comment has the figures). Such an environment counts
  as LOCALHOST here, so a child process resolves it again to the same;
- SUBNET or OFF: ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``;
- an environment that sets either Fast DDS variable itself, or SYSTEM_DEFAULT, is left as it is,
  and so is LOCALHOST with ``ROS_STATIC_PEERS`` (rmw adds the peers in its own LOCALHOST mode only).
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from pathlib import Path
from typing import Any

DOMAIN_VAR = "ROS_DOMAIN_ID"
RANGE_VAR = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PEERS_VAR = "ROS_STATIC_PEERS"
PROFILE_VAR = "FASTRTPS_DEFAULT_PROFILES_FILE"  # Fast DDS 2.x's name
TRANSPORTS_VAR = "FASTDDS_BUILTIN_TRANSPORTS"
LOCALHOST_UDP_PROFILE = Path(__file__).resolve().parent / "config" / "fastdds_localhost_udp.xml"
# rmw's values of ROS_AUTOMATIC_DISCOVERY_RANGE (Jazzy; unset means SUBNET).
RANGES = ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")
# Fast DDS computes its UDP ports from the domain id; above 232 they overflow 65535.
MAX_DOMAIN_ID = 232


class NetworkError(ValueError):
    """A domain id or discovery range that ROS would not accept, named with where it came from."""


def _domain(value: Any, where: str) -> int:
    text = str(value).strip()
    if isinstance(value, bool) or not text.isdigit() or not 0 <= int(text) <= MAX_DOMAIN_ID:
        raise NetworkError(f"{where} must be an integer 0..{MAX_DOMAIN_ID}, got {value!r}")
    return int(text)


def _range(value: Any, where: str) -> str:
    text = str(value).strip().upper()
    if text not in RANGES:
        raise NetworkError(f"{where} must be one of {', '.join(RANGES)}, got {value!r}")
    return text


def _udp_localhost(environ: Mapping[str, str]) -> bool:
    """Whether ``environ`` is LOCALHOST discovery on UDP alone as :func:`apply_network_defaults`
    writes it (SYSTEM_DEFAULT with avo's profile)."""
    return environ.get(RANGE_VAR, "").strip().upper() == "SYSTEM_DEFAULT" and environ.get(
        PROFILE_VAR, ""
    ) == str(LOCALHOST_UDP_PROFILE)


def network_settings(cfg: Mapping[str, Any], environ: Mapping[str, str]) -> tuple[int, str, dict[str, str]]:
    """(domain id, discovery range, where each came from) for ``environ`` with the defaults of
    ``cfg["ros"]["network"]``. Raises NetworkError naming the variable or key that is wrong."""
    net = cfg["ros"]["network"]
    source: dict[str, str] = {}
    if environ.get(DOMAIN_VAR, "").strip():
        domain = _domain(environ[DOMAIN_VAR], f"the environment's {DOMAIN_VAR}")
        source["domain"] = DOMAIN_VAR
    else:
        domain = _domain(net["domain_id"], "ros.network.domain_id")
        source["domain"] = "ros.network.domain_id"
    if _udp_localhost(environ):
        rng, source["range"] = "LOCALHOST", f"{RANGE_VAR}=SYSTEM_DEFAULT with {PROFILE_VAR}=avo's UDP profile"
    elif environ.get(RANGE_VAR, "").strip():
        rng = _range(environ[RANGE_VAR], f"the environment's {RANGE_VAR}")
        source["range"] = RANGE_VAR
    else:
        rng = _range(net["discovery_range"], "ros.network.discovery_range")
        source["range"] = "ros.network.discovery_range"
    return domain, rng, source


def apply_network_defaults(cfg: Mapping[str, Any], environ: MutableMapping[str, str]) -> str:
    """Set ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` in ``environ`` where it has
    none, and the Fast DDS variables that switch shared memory off (``ros.network.shared_memory``;
    the module's docstring); returns one line saying what the processes use and why."""
    domain, rng, source = network_settings(cfg, environ)
    environ[DOMAIN_VAR] = str(domain)
    transports = _apply_transports(bool(cfg["ros"]["network"]["shared_memory"]), rng, environ)
    return f"ROS domain {domain} ({source['domain']}), discovery {rng} ({source['range']}), {transports}"


def _apply_transports(shared_memory: bool, rng: str, environ: MutableMapping[str, str]) -> str:
    """Write discovery range ``rng`` and the transports into ``environ``; what they are, and why."""
    if _udp_localhost(environ):  # resolved by the avo process that started this one
        return f"UDPv4 only, no shared memory ({PROFILE_VAR}: {LOCALHOST_UDP_PROFILE.name})"
    environ[RANGE_VAR] = rng
    own = [v for v in (PROFILE_VAR, TRANSPORTS_VAR) if environ.get(v, "").strip()]
    if own:
        return f"Fast DDS transports as the environment's {' and '.join(own)} say"
    if shared_memory:
        return "Fast DDS's shared memory and UDPv4 (ros.network.shared_memory)"
    if rng == "LOCALHOST" and environ.get(PEERS_VAR, "").strip():
        # rmw adds static peers in its own LOCALHOST mode only (with its shared memory)
        return f"Fast DDS's shared memory and UDPv4 (rmw's LOCALHOST mode, which {PEERS_VAR} needs)"
    if rng == "LOCALHOST":
        environ[RANGE_VAR] = "SYSTEM_DEFAULT"
        environ[PROFILE_VAR] = str(LOCALHOST_UDP_PROFILE)
        why = f"ros.network.shared_memory; {PROFILE_VAR}: {LOCALHOST_UDP_PROFILE.name}"
        return f"UDPv4 only, no shared memory ({why})"
    if rng == "SYSTEM_DEFAULT":
        return f"Fast DDS transports as the middleware's own configuration says ({RANGE_VAR}=SYSTEM_DEFAULT)"
    environ[TRANSPORTS_VAR] = "UDPv4"
    return f"UDPv4 only, no shared memory (ros.network.shared_memory; {TRANSPORTS_VAR}=UDPv4)"


def network_exposure(environ: Mapping[str, str]) -> str | None:
    """Why discovery in ``environ`` (already resolved) can reach other machines, or None."""
    rng = "LOCALHOST" if _udp_localhost(environ) else environ.get(RANGE_VAR, "").strip().upper() or "SUBNET"
    reasons = []
    if rng in ("SUBNET", "SYSTEM_DEFAULT"):
        reasons.append(f"{RANGE_VAR}={rng}")
    if environ.get(PEERS_VAR, "").strip():
        reasons.append(f"{PEERS_VAR}={environ[PEERS_VAR].strip()}")
    return ", ".join(reasons) or None
