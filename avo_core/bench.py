"""``avo bench``: performance figures as JSON, and the design's targets beside them.

Benchmarks are contributed through the ``avo.benchmarks`` entry-point group, so the
simulator's figures (pybullet) are reported without avo_core importing pybullet.
Each provider is a mapping ``name -> fn(args) -> dict[str, float]``. The command's parser and
flag checks are :mod:`avo_core.bench_cli`.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

Benchmark = Callable[[argparse.Namespace], dict[str, Any]]

README_BEGIN = "<!-- performance:begin -->"
README_END = "<!-- performance:end -->"


@dataclass(frozen=True)
class Target:
    """A performance target of the design (docs/ARCHITECTURE.md section 5): ``figure`` <= ``limit``
    (or >= with ``at_least``).

    unit: "s" or "ms" (shown as they are), "ratio" (a ratio to a reference, shown as the
    overhead in per cent: 1.046 -> +4.6 %) or "x" (a speedup: 2.31 -> 2.31x). paper: the paper's
    figure, as text ("" if none).
    """

    figure: str
    label: str
    limit: float
    unit: str
    paper: str = ""
    at_least: bool = False

    def show(self, value: float) -> str:
        if self.unit == "ratio":
            return f"{100 * (value - 1):+.1f} %"
        if self.unit == "x":
            return f"{value:.2f}x"
        digits = 3 if self.unit == "s" else 1
        return f"{value:.{digits}f} {self.unit}"

    def met(self, value: float) -> bool:
        return value >= self.limit if self.at_least else value <= self.limit

    def bound(self) -> str:
        return f"{'>=' if self.at_least else '<='} {self.show(self.limit)}"


TARGETS = (
    Target("plan_s_per_action_low_avo", "planning time per action, low budget (AVO)", 0.4, "s", "2.53 s"),
    Target("plan_s_per_action_high_avo", "planning time per action, high budget (AVO)", 0.8, "s", "5.07 s"),
    # The baselines at the high budget, diffusion sampling included; held to AVO's target (the paper
    # gives no time for them).
    Target(
        "plan_s_per_action_high_diffusion_to",
        "planning time per action, high budget (Diffusion+T.O.)",
        0.8,
        "s",
    ),
    Target("plan_s_per_action_high_hybrid", "planning time per action, high budget (Hybrid)", 0.8, "s"),
    Target("value_overhead_ratio", "value-function overhead per action", 1.05, "ratio", "6.5 %"),
    Target("csvto_iter_ms", "one CSVTO iteration, N = 8, T = 12, turn mode", 15.0, "ms"),
    Target(
        "csvto_problem_iter_ms_batched",
        "batched: 32 problems x 8 particles, per problem-iteration",
        2.0,
        "ms",
    ),
    # Issue 19: the structured linear algebra against the dense one, the same solves alternating.
    Target(
        "csvto_structured_speedup",
        "CSVTO iteration, dense over structured linear algebra, one problem",
        2.0,
        "x",
        at_least=True,
    ),
    Target(
        "csvto_structured_speedup_batched",
        "CSVTO iteration, dense over structured linear algebra, 32 problems",
        3.0,
        "x",
        at_least=True,
    ),
    Target("ros_overhead_ratio", "ROS overhead, whole stack vs in-process, per action", 1.10, "ratio"),
)


class BenchReportError(ValueError):
    """A saved ``avo bench --json`` report that cannot be read or rendered."""


def load_report(path: str | Path) -> dict[str, Any]:
    """A report written by ``avo bench --json``, checked for its ``figures`` and ``machine``."""
    try:
        report = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise BenchReportError(f"--from {path}: cannot read it ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise BenchReportError(f"--from {path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    except UnicodeDecodeError:
        raise BenchReportError(f"--from {path}: not UTF-8 JSON text") from None
    if not isinstance(report, dict) or not isinstance(report.get("figures"), dict):
        raise BenchReportError(f"--from {path}: no 'figures' object; is it a report of 'avo bench --json'?")
    if not isinstance(report.get("machine"), dict):
        raise BenchReportError(f"--from {path}: no 'machine' object; is it a report of 'avo bench --json'?")
    if not isinstance(report.get("errors", {}), dict):
        raise BenchReportError(f"--from {path}: 'errors' must map benchmark names to messages")
    return report


def render_markdown(report: Mapping[str, Any], command: str) -> str:
    """The README's performance section: each target's figure from ``report``, met or not."""
    figures = report["figures"]
    lines = [
        "| figure | measured | target on 2 CPU cores | met | paper (GPU workstation) |",
        "|---|---|---|---|---|",
    ]
    for t in TARGETS:
        value = figures.get(t.figure)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            measured, met = f"{t.show(float(value))} (`{t.figure}`)", "yes" if t.met(float(value)) else "no"
        else:
            measured, met = f"not measured (`{t.figure}`)", "-"
        lines.append(f"| {t.label} | {measured} | {t.bound()} | {met} | {t.paper or '-'} |")
    failed = report.get("errors") or {}
    if failed:
        lines += [
            "",
            "Failed in this run, so not measured: " + "; ".join(f"`{k}` ({v})" for k, v in failed.items()),
        ]
    m = report["machine"]
    where = ", ".join(f"{k} {m[k]}" for k in ("cpu", "threads", "python", "torch") if k in m)
    commit = report.get("commit")
    lines += [
        "",
        f"Generated by `{command}` from one `avo bench` run"
        + (f" at commit {commit}" if commit else "")
        + f" ({where}). One run on a shared machine: a run in a busier phase of the machine can be up "
        "to 2x slower; the report's `sim_step_us` shows the machine's speed at the time"
        + (f" ({figures['sim_step_us']} us here)." if "sim_step_us" in figures else "."),
    ]
    return "\n".join(lines) + "\n"


def _commit() -> str | None:
    """The checkout's commit (``git describe --always --dirty``), or None outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=10"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None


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


def print_report(report: Mapping[str, Any], path: str | Path | None = None) -> None:
    """A bench script's report: printed as indented JSON, and also written to ``path`` if given."""
    text = json.dumps(report, indent=2)
    print(text)
    if path:
        Path(path).write_text(text + "\n", encoding="utf-8")


def _log(message: str) -> None:
    print(f"avo bench: {message}", file=sys.stderr, flush=True)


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


def measure(
    benches: Mapping[str, Benchmark],
    selected: Sequence[str],
    args: argparse.Namespace,
    threads: int,
    log: Callable[[str], None] = _log,
) -> dict[str, Any]:
    """Run the ``selected`` benchmarks at ``threads`` torch threads: the report of ``avo bench``
    (``machine``, ``figures``, ``seconds`` per benchmark, ``commit``, and ``errors``: benchmark ->
    message for each one that raised; one failure does not lose the others' figures).
    ``args`` goes to every benchmark (``avo bench``'s options, e.g. ``device``)."""
    import torch  # here, not at import: `avo --help` must not pay for torch

    torch.set_num_threads(threads)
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
    commit = _commit()
    if commit:
        report["commit"] = commit
    errors: dict[str, str] = {}
    for name in selected:
        t0 = time.perf_counter()
        log(f"{name} ...")
        try:
            report["figures"].update(benches[name](args))
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # one failed benchmark must not lose the others' minutes of figures
            traceback.print_exc()
            errors[name] = f"{type(exc).__name__}: {exc}"
            log(f"{name} failed ({errors[name]}); going on with the others")
        report["seconds"][name] = round(time.perf_counter() - t0, 2)
    if errors:
        report["errors"] = errors
    return report


def unwritable_outputs(json_path: str | Path | None, readme: str | Path | None) -> str | None:
    """Why a ``--json`` report or a ``--readme`` table could not be written after a run, or None
    (asked before measuring, so a bad path is refused before minutes of benchmarks)."""
    from avo_core.eval.report import ReportError, check_marked_section

    if json_path:
        out = Path(json_path)
        if out.is_dir():
            return f"--json {out}: is a directory; give a file name"
        if not out.parent.is_dir():
            return f"--json {out}: its folder {out.parent} does not exist"
    if readme:
        try:
            check_marked_section(readme, README_BEGIN, README_END, "figures")
        except ReportError as exc:
            return str(exc)
    return None


def write_readme(report: Mapping[str, Any], readme: str | Path, command: str) -> None:
    """Replace the README's performance section with the targets table of ``report``, crediting
    ``command``. Raises :class:`avo_core.eval.report.ReportError` (no markers) or OSError."""
    from avo_core.eval.report import replace_marked_section

    replace_marked_section(readme, render_markdown(report, command), README_BEGIN, README_END, "figures")
