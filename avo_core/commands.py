"""Offline sub-commands of ``avo`` provided by avo_core (no ROS, no pybullet): each command's
parser lives in a CLI module beside the logic it calls."""

from __future__ import annotations

import argparse

from avo_core import bench_cli
from avo_core.data import cli as data_cli
from avo_core.diffusion import cli as diffusion_cli
from avo_core.eval import cli as eval_cli


def register(sub: argparse._SubParsersAction) -> None:
    bench_cli.register(sub)
    eval_cli.register(sub)
    data_cli.register(sub)
    diffusion_cli.register(sub)
