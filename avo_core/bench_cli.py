"""``avo bench``: its parser and the command around :mod:`avo_core.bench` (which holds the
logic: the targets, collecting and running the benchmarks, the report and its table)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from avo_core import bench
from avo_core.cli import fail


def _command(args: argparse.Namespace) -> str:
    """The ``avo bench`` command line that made a table (paths relative to the working directory)."""
    from avo_core.eval.report import shown_path

    command = "avo bench"
    if getattr(args, "only", None):
        command += " --only " + " ".join(args.only)
    for flag, value in (("--from", args.source), ("--json", args.json), ("--readme", args.readme)):
        if value:
            command += f" {flag} {shown_path(value)}"
    return command


def _write_readme(report: dict[str, Any], args: argparse.Namespace) -> int:
    from avo_core.eval.report import ReportError

    try:
        bench.write_readme(report, args.readme, _command(args))
    except ReportError as exc:
        return fail("bench", str(exc))
    except OSError as exc:
        return fail("bench", f"--readme {args.readme}: cannot write it ({exc.strerror})")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.source:
        if args.only or args.json or args.list:
            return fail(
                "bench", "--from renders a saved report and measures nothing; drop --only, --json and --list"
            )
        try:
            saved = bench.load_report(args.source)
        except bench.BenchReportError as exc:
            return fail("bench", str(exc))
        print(bench.render_markdown(saved, _command(args)), end="")
        return _write_readme(saved, args) if args.readme else 0

    if args.threads < 1:
        return fail("bench", f"--threads must be >= 1, got {args.threads}")
    problem = bench.unwritable_outputs(args.json, args.readme)  # refused now, not after minutes of measuring
    if problem:
        return fail("bench", problem)

    benches = bench.collect_benchmarks()
    if args.list:
        for name in sorted(benches):
            print(name)
        return 0
    selected = sorted(benches)
    if args.only:
        unknown = [n for n in args.only if n not in benches]
        if unknown:
            return fail(
                "bench", f"unknown benchmark(s) {', '.join(unknown)}; available: {', '.join(sorted(benches))}"
            )
        selected = list(args.only)
    report = bench.measure(benches, selected, args, args.threads)
    text = json.dumps(report, indent=2, sort_keys=True)
    print(text, flush=True)  # first: whatever happens to the files, the figures are on the screen
    code = 0
    if args.json:
        try:
            Path(args.json).write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            code = fail("bench", f"--json {args.json}: cannot write it ({exc.strerror})")
    if args.readme:
        code = _write_readme(report, args) or code
    errors = report.get("errors") or {}
    if errors:
        fail("bench", f"{len(errors)} benchmark(s) failed: {', '.join(errors)}")
        return code or 1
    return code


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo bench`` to the ``avo`` parser."""
    p = sub.add_parser(
        "bench",
        help="measure performance figures and print them as JSON",
        description="Run the benchmarks every installed package contributes (avo.benchmarks entry points; "
        "--list names them), print the figures as JSON with the design's targets, and optionally write "
        "the report (--json) and the README's performance table (--readme). Figures are measured at "
        "--threads torch threads, not commands.torch_threads, so that runs compare.",
    )
    p.add_argument("--json", metavar="FILE", help="also write the report to FILE")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks")
    p.add_argument("--list", action="store_true", help="list the available benchmarks")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--device", default="cpu", help="torch device for solver benchmarks")
    p.add_argument(
        "--from",
        dest="source",
        metavar="FILE",
        help="measure nothing: render the targets table of a saved report (--json FILE of an earlier run)",
    )
    p.add_argument(
        "--readme",
        metavar="README.md",
        help=f"replace the text between '{bench.README_BEGIN}' and '{bench.README_END}' in this file "
        "with the targets table",
    )
    p.set_defaults(func=run)
