"""``epuck-hil plot LOG -o PNG``: the paper's figures from a run's log (needs matplotlib)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.commands._common import log_error_line, positive_int
from epuck_hil.logs.reader import LogError, open_log


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``plot`` sub-command."""
    parser = subparsers.add_parser(
        "plot",
        help="figures of a run: paths on the floor, fitness per generation, wheels over time",
        description="Write one PNG with the demonstration, learned and executed path on the "
        "floor (with the obstacles), the fitness per generation (best, mean of the selected, "
        "mean of the population), the wheel speeds and the step counters over time. Needs "
        "matplotlib (pip install 'epuck-hil[plot]').",
    )
    parser.add_argument("log", metavar="LOG", help="the MCAP log of a run")
    parser.add_argument("-o", "--output", metavar="PNG", required=True, help="the PNG to write")
    parser.add_argument("--area", action="store_true",
                        help="also draw the final distribution area, recomputed by re-running the "
                             "job's learning from its seed (drawn only if it reproduces the "
                             "logged fitness)")
    parser.add_argument("--dpi", type=positive_int, default=100, help="resolution (default 100)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Plot ``args.log`` into ``args.output``."""
    from epuck_hil.viz.plot_log import plot_log, relearn_area
    from epuck_hil.viz.plotting import PlotUnavailableError

    try:
        log = open_log(args.log)
    except LogError as err:
        print(log_error_line("plot", err), file=sys.stderr)
        return exitcodes.BAD_INPUT
    area = None
    if args.area:
        area = relearn_area(log)
        if area is None:
            print("epuck-hil plot: the distribution area could not be reproduced from the log "
                  "(no job, or the re-run gave another fitness): drawn without it",
                  file=sys.stderr)
    try:
        summary = plot_log(log, args.output, area=area, dpi=args.dpi)
    except PlotUnavailableError as err:
        print(f"epuck-hil plot: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    except OSError as err:
        print(f"epuck-hil plot: {args.output}: {err.strerror or err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    drawn = ", ".join(f"{k} {v}" for k, v in summary.drawn.items())
    print(f"wrote {summary.path} ({drawn})")
    if summary.missing:
        print(f"epuck-hil plot: not drawn: {', '.join(summary.missing)}", file=sys.stderr)
    return exitcodes.OK
