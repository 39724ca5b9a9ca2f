"""Which hardware_bridge processes a launcher starts for a configuration (one place, no ROS).

``node_commands(cfg, params, emulate)`` returns the argv of each process, to run as given:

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


def node_commands(cfg: dict[str, Any], params: str | Path | None, emulate: bool) -> list[list[str]]:
    """argv lists (``python -m module --params FILE [--emulate]``) of the bridge processes."""
    bridge = cfg["hardware"]["bridge"]
    if bridge not in BRIDGES:
        raise ValueError(f"hardware.bridge is {bridge!r}; use one of {', '.join(BRIDGES)}")
    modules = [BRIDGES["can"] if emulate else BRIDGES[bridge], VICON]
    tail = (["--params", str(params)] if params is not None else []) + (["--emulate"] if emulate else [])
    return [[sys.executable, "-m", m, *tail] for m in modules]
