"""The task outcome: when the screwdriver counts as dropped (docs/FORMULATION.md section 9, ours).

One rule and one setting, read by the simulator, the offline runner, the demo and the
sequencer node alike: ``sim.drop.max_tilt`` (rad), the screwdriver axis tilted further than
this from vertical at any time of the task, and ``sim.drop.max_fingertip_distance`` (m), a
task's contact fingertip farther than this from the surface at the end. numpy only (the ROS
nodes use it without torch).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

DROP_KEYS = ("max_tilt", "max_fingertip_distance")


@dataclass(frozen=True)
class DropRule:
    """``max_tilt`` (rad) and ``max_fingertip_distance`` (m), both > 0."""

    max_tilt: float
    max_fingertip_distance: float

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> DropRule:
        """The rule of a loaded configuration (``cfg["sim"]["drop"]``); ValueError naming the key."""
        drop = cfg["sim"]["drop"]
        values = []
        for key in DROP_KEYS:
            v = drop[key]
            try:
                x = math.nan if isinstance(v, bool) else float(v)
            except (TypeError, ValueError):
                x = math.nan
            if not (math.isfinite(x) and x > 0):
                raise ValueError(f"sim.drop.{key} must be a number > 0, got {v!r}")
            values.append(x)
        return cls(*values)

    def tilted(self, max_tilt: Any) -> Any:
        """Whether a tilt (rad; scalar or array) is past the limit: a drop, at any time."""
        return max_tilt > self.max_tilt

    def dropped(self, max_tilt: np.ndarray, final_tip_distance: np.ndarray) -> np.ndarray:
        """The outcome of B trials: the largest tilt seen (B,) past ``max_tilt``, or any of the
        task's contact fingertips (B, F) farther than ``max_fingertip_distance`` at the end."""
        tips = np.asarray(final_tip_distance)
        return np.asarray(self.tilted(np.asarray(max_tilt))) | (tips > self.max_fingertip_distance).any(
            axis=-1
        )
