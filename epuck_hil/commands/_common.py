"""Argument builders and helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

# ------------------------------------------------------------------------- argument types
#
# Every number, name and folder a command takes goes through one of these: a bad one is one line
# from argparse ("argument --rate: ...") and exit 2, before anything starts.

ROBOT_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
"""A robot name: one Zenoh key chunk that is also safe in a file name (it is in the log's)."""

def _number(text: str, kind: Callable[[str], float]) -> float:
    try:
        return kind(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def finite_float(text: str) -> float:
    """A finite number."""
    value = _number(text, float)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number > 0")
    return value


def non_negative_float(text: str) -> float:
    """A finite number ≥ 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number >= 0")
    return value


def scale_m(text: str) -> float:
    """Metres per demonstration unit: finite, > 0 and at most the job limit
    (:data:`epuck_hil.jobs.MAX_SCALE_M`, the same rule the daemon applies to a job)."""
    from epuck_hil.jobs import MAX_SCALE_M

    value = positive_float(text)
    if value > MAX_SCALE_M:
        raise argparse.ArgumentTypeError(f"{text!r}: at most {MAX_SCALE_M:g} m per unit")
    return value


def robot_radius_m(text: str) -> float:
    """The robot's body radius in metres: finite, ≥ 0 and at most the job limit
    (:data:`epuck_hil.jobs.MAX_ROBOT_RADIUS_M`)."""
    from epuck_hil.jobs import MAX_ROBOT_RADIUS_M

    value = non_negative_float(text)
    if value > MAX_ROBOT_RADIUS_M:
        raise argparse.ArgumentTypeError(f"{text!r}: at most {MAX_ROBOT_RADIUS_M:g} m")
    return value


def _integer(text: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def positive_int(text: str) -> int:
    """A whole number > 0."""
    value = _integer(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a whole number > 0")
    return value


def seed(text: str) -> int:
    """A random seed: a whole number from 0 to :data:`epuck_hil.jobs.MAX_SEED`."""
    from epuck_hil.jobs import MAX_SEED

    value = _integer(text)
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"{text!r}: a seed is a whole number from 0 to 2**63-1")
    return value


def robot_name(text: str) -> str:
    """A robot name that makes valid bus keys and file names (letters, digits, ``_.-``, ≤ 64)."""
    if not ROBOT_NAME_RE.match(text):
        raise argparse.ArgumentTypeError(
            f"{text[:80]!r}: a robot name is 1-64 letters, digits, '_', '.' or '-'")
    return text


def log_dir(text: str) -> str:
    """A folder for logs: an existing writable folder, or one that can be made (every existing
    parent a writable folder); not under ``/proc``, ``/sys`` or ``/dev``."""
    if not text.strip():
        raise argparse.ArgumentTypeError("empty folder name")
    path = Path(text).expanduser()
    resolved = path.resolve()
    if any(resolved == Path(p) or Path(p) in resolved.parents for p in ("/proc", "/sys", "/dev")):
        raise argparse.ArgumentTypeError(f"{text}: not a place for logs ({resolved})")
    probe = resolved
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        what = "is a file" if probe == resolved else f"is under a file ({probe})"
        raise argparse.ArgumentTypeError(f"{text}: {what}, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: {probe} is not writable")
    return text


def add_robot(parser: argparse.ArgumentParser) -> None:
    """``--robot NAME``: the key prefix ``epuck/<robot>/``."""
    parser.add_argument("--robot", default="epuck", type=robot_name,
                        help="robot name: bus keys are epuck/<robot>/… (default: epuck)")


def add_scale(parser: argparse.ArgumentParser) -> None:
    """``--scale M``: metres per demonstration unit on the floor."""
    parser.add_argument("--scale", type=scale_m, default=None, metavar="M",
                        help="metres per demonstration unit on the floor (default 0.05): "
                             "converts files that state units, and the robot's radius")


def add_robot_radius(parser: argparse.ArgumentParser, default: float = 0.037) -> None:
    """``--robot-radius M``: the body that obstacles are grown by when planning."""
    parser.add_argument("--robot-radius", type=robot_radius_m, default=default, metavar="M",
                        help=f"the robot's radius in metres (default {default:g}"
                             + (": the e-puck" if default == 0.037 else "") + "): planning "
                             "grows obstacles by it plus the clearance")


def add_bus(parser: argparse.ArgumentParser, *, default_connect: str | None = None) -> None:
    """``--connect LOCATOR`` / ``--zenoh-config FILE``: where a node finds the bus."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--connect", default=default_connect, metavar="LOCATOR",
                       help="Zenoh endpoint to connect to, loopback only, e.g. tcp/127.0.0.1:7447 "
                            f"(default: {default_connect})")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help="your own Zenoh config (JSON5) for multi-host set-ups; see the README")


def add_node_common(parser: argparse.ArgumentParser) -> None:
    """Flags the supervisor passes to the nodes it starts."""
    parser.add_argument("--report", action="store_true",
                        help="print a JSON report of what the node published on exit (stdout)")
    parser.add_argument("--parent-pid", type=positive_int, default=None,
                        help="stop (and the robot with it) when this process is gone")


def add_set_option(parser: argparse.ArgumentParser) -> None:
    """``--set NAME=VALUE`` (repeatable): any field of ``learner.params.LearnerParameters``."""
    parser.add_argument(
        "--set", dest="set_parameters", action="append", type=parameter_setting, default=[],
        metavar="NAME=VALUE",
        help="any learner parameter of learner/params.py, e.g. --set sigma_distance=root "
             "--set impedance_scale=0.5 (VALUE is read as JSON: numbers, null, [lists], "
             "else a string); repeat for several. --generations, --population and --selected "
             "win over --set")


def parameter_setting(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` → (name, value): the argparse type of ``--set`` (VALUE read as JSON, else
    taken as a string; the mode is refused: it has ``--mode``)."""
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, not {text!r}")
    if name == "mode":
        raise argparse.ArgumentTypeError("the mode is set with --mode, not --set")
    try:
        value: Any = json.loads(raw)
    except ValueError:
        value = raw  # a bare word: a string
    return name, value


def parameter_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--set`` values (the last of a name given twice), then the EDA size options."""
    settings: dict[str, Any] = dict(getattr(args, "set_parameters", None) or [])
    for name in ("generations", "population", "selected"):
        value = getattr(args, name, None)
        if value is not None:
            settings[name] = value
    return settings


def add_link_options(parser: argparse.ArgumentParser) -> None:
    """Options of the link node (also accepted by ``run``)."""
    parser.add_argument("--port", default="epucksim://",
                        help="serial port URL: /dev/rfcomm0, /dev/ttyACM0, /dev/pts/N, socket://…, "
                             "epucksim://?dialect=epuck2… (default: the simulated e-puck)")
    parser.add_argument("--rate", type=positive_float, default=20.0, metavar="HZ",
                        help="step-counter polling rate (default: 20 Hz, what Bluetooth sustains)")
    parser.add_argument("--command-timeout", type=positive_float, default=0.5, metavar="S",
                        help="stop the robot when no wheel command came for this long "
                             "(default 0.5)")
    parser.add_argument("--max-speed", type=positive_int, default=None, metavar="STEPS",
                        help="clamp wheel speeds to this many steps/s (below the dialect's limit)")
    parser.add_argument("--reconnect-budget", type=non_negative_float, default=20.0, metavar="S",
                        help="give up (exit 1) after this long without the robot (default 20)")
    parser.add_argument("--drive-now", action="store_true",
                        help="send a new wheel command to a moving robot at once, also while a "
                             "request waits for its reply (lower command latency; relaxes the "
                             "one-transaction-in-flight rule for those reply-less packets)")


class DaemonUnreachableError(Exception):
    """Nothing answers at the bus endpoint a command connects to (exit 3, like a dead port)."""


def unreachable_message(command: str, where: str) -> str:
    """The one line for a bus endpoint where nothing listens: what was tried and what to do."""
    hint = "start `epuck-hil run --serve` (or pass --connect LOCATOR of a running daemon)"
    if command == "replay":
        hint += ", or replay with --listen LOCATOR for viewers that connect to you"
    return f"no daemon reachable at {where}: {hint}"


def is_unreachable(err: BaseException) -> bool:
    """True when opening a client session failed because nothing listens at the endpoint."""
    from epuck_hil.bus import BusUnreachableError

    return isinstance(err, BusUnreachableError)


def open_client_bus(config: Any, robot: str, *, command: str, where: str,
                    user_config: bool = False) -> Any:
    """Open a :class:`~epuck_hil.bus.Bus` from ``config``; nothing listening at ``where`` raises
    :class:`DaemonUnreachableError` with :func:`unreachable_message` (a user's config keeps the
    bus's own diagnosis, and so does a refusal)."""
    from epuck_hil.bus import Bus, BusRefusedError

    try:
        return Bus.open(config, robot, source=command, user_config=user_config)
    except Exception as err:
        if is_unreachable(err) and not user_config and not isinstance(err, BusRefusedError):
            raise DaemonUnreachableError(unreachable_message(command, where)) from err
        raise


def open_node_bus(args: argparse.Namespace, source: str) -> Any:
    """The node's bus: a client of the given endpoint, or the user's Zenoh config."""
    from epuck_hil.bus import Endpoint, config_from_file

    if args.zenoh_config:
        return open_client_bus(config_from_file(args.zenoh_config), args.robot, command=source,
                               where=args.zenoh_config, user_config=True)
    if not args.connect:
        raise SystemExit(f"epuck-hil {source}: give --connect LOCATOR or --zenoh-config FILE")
    return open_client_bus(Endpoint(args.connect).client_config(), args.robot, command=source,
                           where=args.connect)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the node then stops the robot and exits)."""
    event = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event


def print_report(report: dict[str, Any]) -> None:
    """The node's report as one JSON line on stdout (the supervisor reads it)."""
    try:
        print(json.dumps(report, default=str), flush=True)
        sys.stdout.flush()
    except (BrokenPipeError, ValueError, OSError):
        # the supervisor is gone (kill -9): nobody reads the report; do not die on the way out
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def log_error_line(command: str, err: Exception) -> str:
    """One line for a log that cannot be read (the error says whether ``recover`` can help)."""
    return f"epuck-hil {command}: {err}"
