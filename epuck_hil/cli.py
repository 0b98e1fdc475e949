"""The ``epuck-hil`` command line: one parser, one sub-command module per command."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from epuck_hil import __version__, exitcodes

# name -> module under epuck_hil.commands; each has add_parser(subparsers) and run(args) -> int.
COMMANDS: dict[str, str] = {
    "run": "run",
    "teach": "teach",
    "learn": "learn",
    "sim": "sim",
    "link": "link",
    "learner": "learner",
    "replay": "replay",
    "info": "info",
    "plot": "plot",
    "recover": "recover",
    "ports": "ports",
    "view": "view",
}


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser with every available sub-command."""
    parser = argparse.ArgumentParser(
        prog="epuck-hil",
        description="Hardware-in-the-loop controller daemon for the e-puck robot.",
    )
    parser.add_argument("--version", action="version", version=f"epuck-hil {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in COMMANDS.values():
        try:
            module = importlib.import_module(f"epuck_hil.commands.{module_name}")
        except ModuleNotFoundError as err:
            if err.name == f"epuck_hil.commands.{module_name}":
                continue  # command not built yet
            raise
        module.add_parser(subparsers)
    return parser


def error_exit_code(err: BaseException) -> int | None:
    """Map a known error class to the design's exit code, or None for an unexpected error."""
    from epuck_hil.bus import BusConfigError, BusError
    from epuck_hil.logreader import LogError
    from firmware_protocol.errors import LinkError, PortError
    from learner.errors import LearnerInputError, PlanningError

    if isinstance(err, (LearnerInputError, LogError, BusConfigError)):
        return exitcodes.BAD_INPUT
    if isinstance(err, PortError):
        return exitcodes.PORT_ERROR
    if isinstance(err, (LinkError, PlanningError, BusError)):
        return exitcodes.JOB_FAILED
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI and return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("epuck-hil: interrupted", file=sys.stderr)
        return exitcodes.INTERRUPTED
    except Exception as err:  # the one place errors become messages and exit codes
        code = error_exit_code(err)
        if code is None:
            raise
        print(f"epuck-hil {args.command}: {err}", file=sys.stderr)
        return code
