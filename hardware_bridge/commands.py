"""Sub-commands of ``avo`` provided by hardware_bridge."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add this package's sub-commands (none yet) to the ``avo`` parser."""
