"""The layering of pyproject.toml's import-linter contracts (run by `make test` as `lint-imports`)
holds, and a forbidden import breaks it: a copy of the packages' sources with one bad module
added is checked with the project's own contracts."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("avo_core", "avo_rclpy", "avo_ros", "sim_bridge", "hardware_bridge")
LINT = Path(sys.executable).with_name("lint-imports")


def _copy(tmp: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(
            ROOT / pkg,
            tmp / pkg,
            ignore=lambda d, names: [n for n in names if not (n.endswith(".py") or (Path(d) / n).is_dir())],
        )
    shutil.copy(ROOT / "pyproject.toml", tmp / "pyproject.toml")
    return tmp


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the packages' sources that passes the contracts as it is."""
    tmp = _copy(tmp_path_factory.mktemp("layers"))
    clean = _lint(tmp)
    assert clean.returncode == 0 and "0 broken" in clean.stdout, clean.stdout + clean.stderr
    return tmp


def _lint(tmp: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=f"{tmp}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    return subprocess.run(
        [str(LINT), "--config", str(tmp / "pyproject.toml"), "--no-cache"],  # (a cache would hide the probe)
        cwd=tmp,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    "module, source, broken",
    [
        ("avo_core/_probe.py", "import rclpy\n", "avo_core imports no ROS"),
        ("avo_core/_probe.py", "from sim_bridge import world\n", "avo_core imports no ROS"),
        ("avo_rclpy/_probe.py", "import avo_ros.launcher\n", "avo_rclpy (shared plumbing)"),
        ("sim_bridge/_probe.py", "from hardware_bridge import driver\n", "never import one another"),
    ],
)
def test_a_forbidden_import_breaks_the_contracts(
    sources: Path, module: str, source: str, broken: str
) -> None:
    (sources / module).write_text(source)
    try:
        bad = _lint(sources)
    finally:
        (sources / module).unlink()
    assert bad.returncode != 0, bad.stdout
    probe = module.removesuffix(".py").replace("/", ".")
    assert f"{broken}" in bad.stdout and "BROKEN" in bad.stdout and probe in bad.stdout, bad.stdout
