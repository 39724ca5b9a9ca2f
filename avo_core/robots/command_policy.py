"""The one joint-command policy of the hand, applied by the CAN driver, the Wonik adapter and the
sim bridge alike (``/allegroHand_0/joint_cmd``: position targets by name).

Refused (nothing changes, the reason says what was wrong): no positions (effort-only commands
are not supported), unknown or repeated names, length mismatches, NaN/inf. A command may name
any subset of the joints; the others keep their targets. Clipped (or refused when the policy's
``out_of_range`` is ``refuse``), naming joints and amounts: targets beyond the joint limits, and
targets further than ``max_step`` from the measured position.

The numbers are ``hardware.command.max_step`` and ``hardware.command.out_of_range``
(``avo_core/config/hardware.yaml``), read by every bridge: the sim behaves like the hand.
No ROS, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from avo_core.robots.names import JOINT_INDEX

OUT_OF_RANGE = ("clip", "refuse")


@dataclass
class CommandResult:
    accepted: bool
    message: str
    clipped: list[str] = field(default_factory=list)
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (k,) joint indices
    position: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) checked targets, rad
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) target velocities


@dataclass(frozen=True)
class CommandPolicy:
    """``max_step`` (rad, > 0) and whether an out-of-range target refuses the whole command."""

    max_step: float
    refuse_out_of_range: bool

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> CommandPolicy:
        """The policy of a loaded configuration (``cfg["hardware"]["command"]``)."""
        cmd = cfg["hardware"]["command"]
        max_step = float(cmd["max_step"])
        if not (math.isfinite(max_step) and max_step > 0):
            raise ValueError(f"hardware.command.max_step must be > 0 (rad), got {cmd['max_step']!r}")
        if cmd["out_of_range"] not in OUT_OF_RANGE:
            raise ValueError(
                f"hardware.command.out_of_range is {cmd['out_of_range']!r}; "
                f"use one of {', '.join(OUT_OF_RANGE)}"
            )
        return cls(max_step, cmd["out_of_range"] == "refuse")

    def check(
        self,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float],
        efforts: Sequence[float],
        q_measured: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
    ) -> CommandResult:
        """Validate a by-name command against the measured positions (16,) and limits (16,)."""
        return check_joint_command(
            names, positions, velocities, efforts, q_measured, lower, upper, self.max_step,
            self.refuse_out_of_range,
        )  # fmt: skip


def check_joint_command(
    names: Sequence[str],
    positions: Sequence[float],
    velocities: Sequence[float],
    efforts: Sequence[float],
    q_measured: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_step: float,
    refuse_out_of_range: bool,
) -> CommandResult:
    """Validate a by-name command against the measured positions (16,) and limits (16,)."""
    names = list(names)
    if len(positions) == 0:
        if len(efforts):
            return CommandResult(False, "effort-only joint_cmd refused: send position targets")
        return CommandResult(False, "joint_cmd without positions refused")
    unknown = [n for n in names if n not in JOINT_INDEX]
    if unknown:
        return CommandResult(
            False, f"joint_cmd refused: unknown joint names {unknown}; expected joint_0.0..joint_15.0"
        )
    if len(set(names)) != len(names):
        return CommandResult(False, f"joint_cmd refused: repeated joint names in {names}")
    if len(positions) != len(names) or (len(velocities) and len(velocities) != len(names)):
        return CommandResult(
            False,
            f"joint_cmd refused: {len(names)} names but {len(positions)} positions, "
            f"{len(velocities)} velocities",
        )
    idx = np.array([JOINT_INDEX[n] for n in names], dtype=np.int64)
    want = np.asarray(positions, dtype=np.float64)
    vel = np.asarray(velocities, dtype=np.float64) if len(velocities) else np.zeros(len(idx))
    bad = ~np.isfinite(want) | ~np.isfinite(vel)
    if np.any(bad):
        return CommandResult(
            False, f"joint_cmd refused: NaN/inf for {[names[i] for i in np.flatnonzero(bad)]}"
        )
    pos = np.clip(want, lower[idx], upper[idx])
    lim_hit = pos != want
    q = q_measured[idx]
    stepped = np.clip(pos, q - max_step, q + max_step)
    step_hit = stepped != pos
    notes = []
    if np.any(lim_hit):
        notes.append(
            "beyond joint limits: "
            + ", ".join(f"{names[i]} {want[i]:.3f}->{pos[i]:.3f}" for i in np.flatnonzero(lim_hit))
        )
    if np.any(step_hit):
        notes.append(
            f"step beyond max_step {max_step} rad from measured: "
            + ", ".join(f"{names[i]} {pos[i]:.3f}->{stepped[i]:.3f}" for i in np.flatnonzero(step_hit))
        )
    clipped = [names[i] for i in np.flatnonzero(lim_hit | step_hit)]
    if notes and refuse_out_of_range:
        return CommandResult(False, "joint_cmd refused, " + "; ".join(notes), clipped)
    msg = ("joint_cmd clipped, " + "; ".join(notes)) if notes else "ok"
    return CommandResult(True, msg, clipped, idx, stepped, vel)
