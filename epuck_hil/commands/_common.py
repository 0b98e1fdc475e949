"""Argument builders and helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
from typing import Any


def add_robot(parser: argparse.ArgumentParser) -> None:
    """``--robot NAME``: the key prefix ``epuck/<robot>/``."""
    parser.add_argument("--robot", default="epuck",
                        help="robot name: bus keys are epuck/<robot>/… (default: epuck)")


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
    parser.add_argument("--parent-pid", type=int, default=None,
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
    parser.add_argument("--rate", type=float, default=20.0, metavar="HZ",
                        help="step-counter polling rate (default: 20 Hz, what Bluetooth sustains)")
    parser.add_argument("--command-timeout", type=float, default=0.5, metavar="S",
                        help="stop the robot when no wheel command came for this long "
                             "(default 0.5)")
    parser.add_argument("--max-speed", type=int, default=None, metavar="STEPS",
                        help="clamp wheel speeds to this many steps/s (below the dialect's limit)")
    parser.add_argument("--reconnect-budget", type=float, default=20.0, metavar="S",
                        help="give up (exit 1) after this long without the robot (default 20)")


def open_node_bus(args: argparse.Namespace, source: str) -> Any:
    """The node's bus: a client of the given endpoint, or the user's Zenoh config."""
    from epuck_hil.bus import Bus, Endpoint, config_from_file

    if args.zenoh_config:
        return Bus.open(config_from_file(args.zenoh_config), args.robot, source=source,
                        user_config=True)
    if not args.connect:
        raise SystemExit(f"epuck-hil {source}: give --connect LOCATOR or --zenoh-config FILE")
    return Bus.open(Endpoint(args.connect).client_config(), args.robot, source=source)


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
    """One line for a bad log, always pointing to ``recover``."""
    text = str(err)
    if "recover" not in text:
        text += ("; if it is an epuck-hil log whose writer was killed, try "
                 "`epuck-hil recover LOG -o OUT`")
    return f"epuck-hil {command}: {text}"
