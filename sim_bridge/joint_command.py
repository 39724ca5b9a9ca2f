"""Validation of joint position commands (``/allegroHand_0/joint_cmd``), free of ROS.

A command maps joint names to position targets. It is refused, with a reason naming the
fault and the fix, when it names no joint, has a different number of names and positions,
names a joint twice or one that does not exist, lacks joints (when every joint is required),
carries NaN/inf, or asks for a target outside the joint limits. The caller then keeps its
last valid target. The sim bridge uses this; a hardware driver can use the same function.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

JOINT_NAMES: tuple[str, ...] = tuple(f"joint_{i}.0" for i in range(16))


@dataclass(frozen=True)
class CommandCheck:
    """Outcome of :func:`validate_joint_command`: ``target`` (16,) when ``ok``, else ``reason``."""

    ok: bool
    target: np.ndarray | None
    reason: str = ""


def _refuse(reason: str) -> CommandCheck:
    return CommandCheck(False, None, reason)


def _span(names: Sequence[str]) -> str:
    return ", ".join(names) if len(names) <= 4 else f"{names[0]}..{names[-1]} ({len(names)} joints)"


def validate_joint_command(
    names: Sequence[str],
    positions: Sequence[float],
    current: Sequence[float] | np.ndarray,
    lower: Sequence[float] | np.ndarray,
    upper: Sequence[float] | np.ndarray,
    *,
    joint_names: Sequence[str] = JOINT_NAMES,
    require_all: bool = True,
    limit_tolerance: float = 1e-6,
) -> CommandCheck:
    """Check a by-name position command against ``joint_names`` and their limits.

    ``current``, ``lower``, ``upper`` are (J,) in ``joint_names`` order; the returned target
    is ``current`` with the named joints replaced (all of them when ``require_all``).
    """
    names = [str(n) for n in names]
    positions = list(positions)
    expected = list(joint_names)
    if not names:
        if positions:
            return _refuse(
                f"joint_cmd has {len(positions)} positions but no names; name every target "
                f"({_span(expected)}), commands are matched by name, never by index"
            )
        return _refuse(f"joint_cmd names no joints; send position targets by name ({_span(expected)})")
    if not positions:
        return _refuse("joint_cmd has names but no positions; this bridge takes position targets only")
    if len(positions) != len(names):
        return _refuse(f"joint_cmd has {len(names)} names but {len(positions)} positions; they must pair up")
    seen: set[str] = set()
    twice = sorted({n for n in names if n in seen or seen.add(n)})
    if twice:
        return _refuse(f"joint_cmd names {', '.join(twice)} more than once")
    index = {n: i for i, n in enumerate(expected)}
    unknown = [n for n in names if n not in index]
    if unknown:
        return _refuse(f"joint_cmd names unknown joints {unknown}; expected {_span(expected)}")
    if require_all and len(names) != len(expected):
        missing = [n for n in expected if n not in seen]
        return _refuse(
            f"joint_cmd has {len(names)} names, expected {len(expected)}: missing {_span(missing)}"
        )
    bad = [n for n, x in zip(names, positions, strict=True) if not math.isfinite(float(x))]
    if bad:
        return _refuse(f"joint_cmd positions are not finite for {_span(bad)}")
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    outside = []
    for n, x in zip(names, positions, strict=True):
        i = index[n]
        if float(x) < lo[i] - limit_tolerance or float(x) > hi[i] + limit_tolerance:
            outside.append(f"{n}={float(x):.4f} not in [{lo[i]:.3f}, {hi[i]:.3f}]")
    if outside:
        return _refuse(f"joint_cmd targets outside the joint limits: {'; '.join(outside)}")
    target = np.array(current, dtype=float).copy()
    for n, x in zip(names, positions, strict=True):
        target[index[n]] = float(x)
    return CommandCheck(True, target)
