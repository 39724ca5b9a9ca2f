"""Contact modes: one bit per planned finger (index, middle, thumb).

A bit of 1 means the finger stays in contact with the object for the whole sub-task; 0
means it regrasps: it leaves the surface and is back on it by the last knot.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from avo_core.robots.names import PLANNED_FINGERS

# The planned fingers, in the order of the mode bits (the ring finger is held, never planned).
FINGERS: tuple[str, ...] = PLANNED_FINGERS


@dataclass(frozen=True)
class ContactMode:
    """Contact bits over ``fingers`` (default index, middle, thumb), e.g. ``ContactMode((1, 0, 0))``."""

    bits: tuple[int, ...]
    fingers: tuple[str, ...] = FINGERS

    def __post_init__(self) -> None:
        bits = tuple(int(b) for b in self.bits)
        if len(bits) != len(self.fingers):
            raise ValueError(
                f"contact mode {list(self.bits)} has {len(bits)} bits, expected {len(self.fingers)} "
                f"(one per finger: {', '.join(self.fingers)})"
            )
        if any(b not in (0, 1) for b in bits) or any(
            float(b) != float(r) for b, r in zip(bits, self.bits, strict=True)
        ):
            raise ValueError(f"contact mode {list(self.bits)}: every bit must be 0 or 1")
        object.__setattr__(self, "bits", bits)
        object.__setattr__(self, "fingers", tuple(self.fingers))

    @classmethod
    def from_fingers(cls, in_contact: Iterable[str], fingers: Sequence[str] = FINGERS) -> ContactMode:
        """The mode whose contact fingers are ``in_contact`` (names from ``fingers``)."""
        names = set(in_contact)
        unknown = sorted(names - set(fingers))
        if unknown:
            raise ValueError(f"unknown finger(s) {unknown}; allowed: {', '.join(fingers)}")
        return cls(tuple(int(f in names) for f in fingers), tuple(fingers))

    @property
    def contact(self) -> tuple[str, ...]:
        """Fingers that stay in contact (bit 1), in finger order."""
        return tuple(f for f, b in zip(self.fingers, self.bits, strict=True) if b)

    @property
    def regrasp(self) -> tuple[str, ...]:
        """Fingers that regrasp (bit 0), in finger order."""
        return tuple(f for f, b in zip(self.fingers, self.bits, strict=True) if not b)

    def in_contact(self, finger: str) -> bool:
        if finger not in self.fingers:
            raise ValueError(f"unknown finger '{finger}'; allowed: {', '.join(self.fingers)}")
        return bool(self.bits[self.fingers.index(finger)])

    def __str__(self) -> str:
        return "(" + ", ".join(str(b) for b in self.bits) + ")"
