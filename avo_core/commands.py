"""Offline sub-commands of ``avo`` provided by avo_core (no ROS, no pybullet)."""

from __future__ import annotations

import argparse

from avo_core import bench
from avo_core.data import cli as data_cli
from avo_core.diffusion import cli as diffusion_cli
from avo_core.eval import report


def register(sub: argparse._SubParsersAction) -> None:
    bench.register(sub)
    report.register(sub)
    data_cli.register(sub)
    diffusion_cli.register(sub)
