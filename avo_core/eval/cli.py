"""``avo report``: its parser and the command around :mod:`avo_core.eval.report` (which holds
the logic: reading evaluations, the statistics, the table, the plots, the README section)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from avo_core.cli import add_params, fail
from avo_core.eval.report import README_BEGIN, README_END


def _report(args: argparse.Namespace) -> int:
    from avo_core.config import ConfigError, load_config
    from avo_core.eval import report

    try:
        tilt = float(load_config(args.params)["sim"]["drop"]["max_tilt"])
    except ConfigError as exc:
        return fail("report", f"--params: {exc}")
    try:
        if args.readme:
            report.check_marked_section(args.readme)  # before any file is written
        evaluations = [report.load_evaluation(d) for d in args.dirs]
        report.ordered(evaluations)  # refuse duplicates before writing anything
        for e in evaluations:
            if not e.complete:
                print(
                    f"avo report: warning: {e.path} is incomplete ({len(e.trials)} of "
                    f"{e.summary.get('trials_requested', '?')} trials); rerun its 'avo evaluate' to finish",
                    file=sys.stderr,
                )
        plot = report.box_plot(evaluations, args.plot) if args.plot else None
        command = report.report_command(args.dirs, args.out, args.plot, args.readme, args.params)
        print(report.render_markdown(evaluations, Path.cwd(), plot, command, tilt), end="")
        report.write_report(evaluations, command, tilt, plot, out=args.out, readme=args.readme)
    except (report.ReportError, OSError) as exc:
        return fail("report", str(exc))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``avo report`` to the ``avo`` parser."""
    p = sub.add_parser(
        "report",
        help="results table (markdown, the paper's numbers beside ours) and box plots from evaluation dirs",
        description="Read 'avo evaluate --out' directories and print the results table in the paper's "
        "format; optionally write it to a file, draw box plots of the angle difference and rewrite the "
        f"results section of a README between '{README_BEGIN}' and '{README_END}'.",
    )
    p.add_argument("dirs", nargs="+", metavar="DIR", help="evaluation directories (avo evaluate --out)")
    p.add_argument("--out", metavar="FILE.md", help="also write the markdown to this file")
    p.add_argument("--plot", metavar="FILE.png", help="write box plots of the angle difference (PNG)")
    p.add_argument(
        "--readme",
        metavar="README.md",
        help=f"replace the text between '{README_BEGIN}' and '{README_END}' in this file",
    )
    add_params(p, "its sim.drop.max_tilt is the drop table's tilt")
    p.set_defaults(func=_report)
