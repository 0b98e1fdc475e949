"""``epuck-hil recover LOG -o OUT``: salvage a killed MCAP log into a fresh, finished file."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.logs.reader import LogError
from epuck_hil.logs.recover import recover


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``recover`` sub-command."""
    parser = subparsers.add_parser(
        "recover",
        help="salvage a killed log (no footer) into a finished MCAP file",
        description="Read a log record by record up to the first broken one and write every "
        "completed schema, channel, message and metadata record into a new, finished file.",
    )
    parser.add_argument("log", metavar="LOG", help="the MCAP log to salvage")
    parser.add_argument("-o", "--output", metavar="OUT", required=True,
                        help="where to write the recovered log (must not exist, unless --force)")
    parser.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Recover ``args.log`` into ``args.output``; print how many messages were saved."""
    try:
        report = recover(args.log, args.output, force=args.force)
    except LogError as err:
        print(f"epuck-hil recover: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    except OSError as err:
        print(f"epuck-hil recover: {args.output}: {err.strerror or err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    span = ""
    if report.first_log_time is not None and report.last_log_time is not None:
        span = f" spanning {(report.last_log_time - report.first_log_time) / 1e9:.3f} s"
    if not report.source_complete:
        state = f"stopped at the first incomplete record ({report.stopped})"
    elif report.not_json:
        state = (f"the log was complete, but {report.not_json} message(s) were not JSON: "
                 "kept on a malformed channel")
    elif report.missing:
        state = (f"the log was finished, but {report.missing} message(s) are missing "
                 "(sequence gaps; `epuck-hil info` names the keys)")
    else:
        state = "the log was already complete"
    print(f"recovered {report.messages} messages on {report.channels} channels{span} "
          f"into {args.output}; {state}")
    return exitcodes.OK
