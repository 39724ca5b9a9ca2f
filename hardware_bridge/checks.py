"""Checks every joint command passes before it reaches a hand (CAN driver and Wonik adapter).

Refused (nothing changes, the reason says what was wrong): no positions (effort-only commands
are not supported), unknown or repeated names, length mismatches, NaN/inf. Clipped (or refused
when ``refuse_out_of_range``), naming joints and amounts: targets beyond the joint limits, and
targets further than ``max_step`` from the measured position.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hardware_bridge.joints import JOINT_INDEX


@dataclass
class CommandResult:
    accepted: bool
    message: str
    clipped: list[str] = field(default_factory=list)
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (k,) joint indices
    position: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) checked targets, rad
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) target velocities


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
