"""Which DDS network the avo processes join: the domain id and the discovery range (no ROS here).

Fast DDS in the pip wheels has no DDS security (no authentication, access control or
encryption plugins), so any process that discovers the graph can publish to it. The defaults
keep it small: ``ros.network.domain_id`` (a project domain, not ROS's default 0) and
``ros.network.discovery_range`` (``LOCALHOST``: discovery never leaves this machine), each used
only where the environment does not set ``ROS_DOMAIN_ID`` / ``ROS_AUTOMATIC_DISCOVERY_RANGE``
itself. :func:`apply_network_defaults` writes them into an environment (``os.environ`` before
rclpy starts, or a child's); :func:`network_exposure` says why a resolved environment lets
discovery reach other machines (the hardware launch refuses that unless ``--allow-network``).
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from typing import Any

DOMAIN_VAR = "ROS_DOMAIN_ID"
RANGE_VAR = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PEERS_VAR = "ROS_STATIC_PEERS"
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
    if environ.get(RANGE_VAR, "").strip():
        rng = _range(environ[RANGE_VAR], f"the environment's {RANGE_VAR}")
        source["range"] = RANGE_VAR
    else:
        rng = _range(net["discovery_range"], "ros.network.discovery_range")
        source["range"] = "ros.network.discovery_range"
    return domain, rng, source


def apply_network_defaults(cfg: Mapping[str, Any], environ: MutableMapping[str, str]) -> str:
    """Set ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` in ``environ`` where it has
    none; returns one line saying what the processes use and why."""
    domain, rng, source = network_settings(cfg, environ)
    environ[DOMAIN_VAR] = str(domain)
    environ[RANGE_VAR] = rng
    return f"ROS domain {domain} ({source['domain']}), discovery {rng} ({source['range']})"


def network_exposure(environ: Mapping[str, str]) -> str | None:
    """Why discovery in ``environ`` (already resolved) can reach other machines, or None."""
    rng = environ.get(RANGE_VAR, "").strip().upper() or "SUBNET"
    reasons = []
    if rng in ("SUBNET", "SYSTEM_DEFAULT"):
        reasons.append(f"{RANGE_VAR}={rng}")
    if environ.get(PEERS_VAR, "").strip():
        reasons.append(f"{PEERS_VAR}={environ[PEERS_VAR].strip()}")
    return ", ".join(reasons) or None
