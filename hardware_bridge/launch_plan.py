"""Which hardware_bridge processes a launcher starts for a configuration (one place, no ROS).

``bridge_modules(cfg)`` names the modules (each runnable as ``python -m MODULE --params FILE``;
with ``hardware.emulate: true`` in FILE they run the dry run); ``node_commands(cfg, params,
emulate)`` returns complete argv lists with ``--emulate`` as a flag:

| lab | processes (modules of hardware_bridge) |
|---|---|
| direct CAN (``hardware.bridge: can``) | ``allegro_can`` + ``vicon_adapter`` |
| Wonik's stack (``hardware.bridge: wonik``) | ``wonik_adapter`` + ``vicon_adapter`` |
| ``--emulate`` (no hand, no Vicon) | ``allegro_can --emulate`` + ``vicon_adapter --emulate`` |

The Vicon adapter reads an ethz-asl vicon_bridge (``hardware.vicon.source: transform``) or an
ros2-vicon-receiver (``pose``) topic; those bridges, and Wonik's stack, are the lab's own
processes and are not started here.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

BRIDGES = {"can": "hardware_bridge.allegro_can", "wonik": "hardware_bridge.wonik_adapter"}
VICON = "hardware_bridge.vicon_adapter"


def bridge_modules(cfg: dict[str, Any], emulate: bool | None = None) -> list[str]:
    """Modules to start for ``cfg`` (``emulate`` defaults to ``hardware.emulate``)."""
    hw = cfg["hardware"]
    bridge = hw["bridge"]
    if bridge not in BRIDGES:
        raise ValueError(f"hardware.bridge is {bridge!r}; use one of {', '.join(BRIDGES)}")
    emulate = bool(hw["emulate"]) if emulate is None else emulate
    return [BRIDGES["can"] if emulate else BRIDGES[bridge], VICON]


def node_commands(cfg: dict[str, Any], params: str | Path | None, emulate: bool) -> list[list[str]]:
    """argv lists (``python -m module --params FILE [--emulate]``) of the bridge processes."""
    modules = bridge_modules(cfg, emulate)
    tail = (["--params", str(params)] if params is not None else []) + (["--emulate"] if emulate else [])
    return [[sys.executable, "-m", m, *tail] for m in modules]
