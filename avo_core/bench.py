"""``avo bench``: performance figures as JSON.

Benchmarks are contributed through the ``avo.benchmarks`` entry-point group, so the
simulator's figures (pybullet) are reported without avo_core importing pybullet.
Each provider is a mapping ``name -> fn(args) -> dict[str, float]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

Benchmark = Callable[[argparse.Namespace], dict[str, Any]]


def best_ms(fn: Callable[[], object], repeats: int, inner: int = 5) -> float:
    """Milliseconds per call of fn: the best of ``repeats`` timings of ``inner`` calls each,
    after one warm-up call (on a shared machine the minimum is the least disturbed run)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best * 1e3


def collect_benchmarks() -> dict[str, Benchmark]:
    found: dict[str, Benchmark] = {}
    for ep in sorted(entry_points(group="avo.benchmarks"), key=lambda e: e.name):
        try:
            provider = ep.load()
        except ImportError as exc:
            print(f"avo bench: benchmarks of '{ep.name}' unavailable: {exc}", file=sys.stderr)
            continue
        for name, fn in provider.items():
            found[name] = fn
    return found


def run(args: argparse.Namespace) -> int:
    import torch  # here, not at import: `avo --help` must not pay for torch

    benches = collect_benchmarks()
    if args.list:
        for name in sorted(benches):
            print(name)
        return 0
    selected = sorted(benches)
    if args.only:
        unknown = [n for n in args.only if n not in benches]
        if unknown:
            print(
                f"avo bench: unknown benchmark(s) {', '.join(unknown)}; "
                f"available: {', '.join(sorted(benches))}",
                file=sys.stderr,
            )
            return 2
        selected = list(args.only)
    torch.set_num_threads(args.threads)
    report: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(),
        },
        "figures": {},
        "seconds": {},
    }
    for name in selected:
        t0 = time.perf_counter()
        print(f"avo bench: {name} ...", file=sys.stderr, flush=True)
        report["figures"].update(benches[name](args))
        report["seconds"][name] = round(time.perf_counter() - t0, 2)
    text = json.dumps(report, indent=2, sort_keys=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    print(text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure performance figures and print them as JSON")
    p.add_argument("--json", metavar="FILE", help="also write the report to FILE")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks")
    p.add_argument("--list", action="store_true", help="list the available benchmarks")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--device", default="cpu", help="torch device for solver benchmarks")
    p.set_defaults(func=run)
