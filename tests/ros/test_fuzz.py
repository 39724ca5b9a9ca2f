"""bench/fuzz.py, briefly: every subscription of the graph's nodes and the value service take
hypothesis's adversarial messages without raising and without sending an unsafe command.
(`OMP_NUM_THREADS=1 .venv/bin/python bench/fuzz.py --examples 500` is the long run.)"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros


def test_every_input_takes_adversarial_messages_without_a_crash_or_an_unsafe_command() -> None:
    path = Path(__file__).resolve().parents[2] / "bench" / "fuzz.py"
    spec = importlib.util.spec_from_file_location("avo_bench_fuzz", path)
    assert spec is not None and spec.loader is not None
    fuzz = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fuzz)
    results = fuzz.run(examples=12)
    assert len(results) == 14
    failures = {name: r["first_failure"] for name, r in results.items() if r["failures"]}
    assert not failures, failures
    assert all(r["cases"] >= 12 for r in results.values())
