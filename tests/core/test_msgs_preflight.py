"""The avo_msgs build names a missing tool and the package to install, instead of a CMake trace."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

BUILD_ENV = Path(__file__).resolve().parents[2] / "msgs_schemas" / "build_env.py"


def _module():
    spec = importlib.util.spec_from_file_location("avo_msgs_build_env", BUILD_ENV)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_this_machine_has_every_build_tool() -> None:
    assert _module().missing_tools() == []


@pytest.mark.parametrize(
    ("variable", "needle"),
    [
        ("CC", "no C compiler (cc): install it with 'apt-get install build-essential'"),
        ("CXX", "no C++ compiler (c++): install it with 'apt-get install build-essential'"),
    ],
)
def test_missing_compiler_is_named_with_its_package(monkeypatch, variable: str, needle: str) -> None:
    monkeypatch.setenv(variable, "no-such-compiler-here")
    assert any(needle in p for p in _module().missing_tools())


def test_missing_cmake_and_headers_are_named(monkeypatch, tmp_path: Path) -> None:
    mod = _module()
    monkeypatch.setenv("PATH", str(tmp_path))  # nothing on PATH: no cmake, no compilers
    monkeypatch.setattr(mod.sysconfig, "get_paths", lambda: {"include": str(tmp_path)})
    problems = "\n".join(mod.missing_tools())
    assert "cmake not found: install it with 'apt-get install cmake'" in problems
    assert f"Python headers not found (no Python.h in {tmp_path})" in problems
    assert (
        "python3.11-dev" in problems
        or f"python{sys.version_info.major}.{sys.version_info.minor}-dev" in problems
    )


def test_the_build_stops_with_the_message_and_exit_2(tmp_path: Path) -> None:
    env = {"PATH": str(tmp_path), "CC": "cc", "CXX": "c++"}
    r = subprocess.run([sys.executable, str(BUILD_ENV)], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "avo_msgs cannot be built on this machine:" in r.stderr
    assert "cmake not found" in r.stderr and "Traceback" not in r.stderr
