"""The ``epuck-hil`` command line: one parser, one sub-command module per command.

Errors become messages and exit codes here and nowhere else: :func:`error_exit_code` is the table
of error classes to the design's exit codes, :func:`describe_error` the one line each prints.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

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
    "record": "record",
    "status": "status",
    "fleet": "fleet",
}


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (and exit 2), not the usage
    block: ``epuck-hil run: argument --rate: '0': must be a number > 0 (epuck-hil run --help)``."""

    def error(self, message: str) -> NoReturn:
        """Print one line and exit with the bad-input code."""
        self.exit(exitcodes.BAD_INPUT, f"{self.prog}: {message} ({self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser with every sub-command."""
    parser = OneLineParser(
        prog="epuck-hil",
        description="Hardware-in-the-loop controller daemon for the e-puck robot.",
    )
    parser.add_argument("--version", action="version", version=f"epuck-hil {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND",
                                       parser_class=OneLineParser)
    for module_name in COMMANDS.values():
        module = importlib.import_module(f"epuck_hil.commands.{module_name}")
        module.add_parser(subparsers)
    return parser


def error_exit_code(err: BaseException) -> int | None:
    """Map a known error class to the design's exit code, or None for an unexpected error."""
    from epuck_hil.bus import BusConfigError, BusError
    from epuck_hil.commands._common import DaemonUnreachableError, is_unreachable
    from epuck_hil.logs.reader import LogError
    from firmware_protocol.errors import LinkError, PortError
    from learner.errors import LearnerInputError, PlanningError

    if isinstance(err, (LearnerInputError, LogError, BusConfigError)):
        return exitcodes.BAD_INPUT
    if isinstance(err, (PortError, DaemonUnreachableError)) or is_unreachable(err):
        return exitcodes.PORT_ERROR
    if isinstance(err, (LinkError, PlanningError, BusError)):
        return exitcodes.JOB_FAILED
    return None


def describe_error(err: BaseException) -> str:
    """The one line that says what went wrong, each reason said once.

    A port error carries the operating system's reason twice (its short name, then pyserial's
    text, which repeats ``[Errno N]`` and the path): the short name alone is kept.
    """
    from firmware_protocol.errors import PortError

    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    cause = err.__cause__
    if isinstance(err, PortError) and cause is not None and getattr(cause, "errno", None):
        inner = str(cause).splitlines()[0] if str(cause) else ""
        if inner:
            text = text.replace(f" ({inner})", "")
    return text


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # a bad argument: argparse's one line and SystemExit(2)
    if args.command is None:
        parser.print_help(sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        return int(args.func(args))
    except Exception as err:  # the one place errors become messages and exit codes
        code = error_exit_code(err)
        if code is None:
            raise
        print(f"epuck-hil {args.command}: {describe_error(err)}", file=sys.stderr)
        return code


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI and return the process exit code (130 for SIGINT at any moment)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)  # commands may install their own
    try:
        return _main(argv)
    except KeyboardInterrupt:
        return _interrupted()
    except Exception as err:
        # an extension module hit by SIGINT while it loads may turn the KeyboardInterrupt into
        # an ImportError (numpy does): it is still the interrupt
        if _caused_by_interrupt(err):
            return _interrupted()
        raise


_SIGINT_SEEN: list[bool] = []


def _on_sigint(signum: int, frame: object) -> None:
    _SIGINT_SEEN.append(True)
    raise KeyboardInterrupt


def _caused_by_interrupt(err: BaseException) -> bool:
    if _SIGINT_SEEN:
        return True
    seen: BaseException | None = err
    for _ in range(16):
        if seen is None:
            return False
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _interrupted() -> int:
    ignore_further_interrupts()
    print("epuck-hil: interrupted", file=sys.stderr)
    return exitcodes.INTERRUPTED


def ignore_further_interrupts() -> None:
    """After the first SIGINT the process is on its way out: a second one must not turn the
    orderly exit into a traceback."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
