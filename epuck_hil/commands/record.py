"""``epuck-hil record``: record every robot of a network into the logs ``run`` writes."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from epuck_hil.commands import _common


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``record`` sub-command."""
    parser = subparsers.add_parser(
        "record", help="record every robot of a Zenoh network (multi-host, fleets) to MCAP",
        description="Join a Zenoh network and record epuck/<robot>/** of every robot (or the "
                    "named ones) into the logs `run` writes: one file per robot per job, "
                    "<log-dir>/<utc>-<robot>.mcap. SIGINT/SIGTERM finish every log and print "
                    "the paths on stdout.")
    parser.add_argument("--robot", dest="robots", action="append", type=_common.robot_name,
                        default=[], metavar="NAME",
                        help="record this robot only (repeat for several; default: every robot)")
    parser.add_argument("--log-dir", default="logs", type=_common.log_dir,
                        help="folder for the logs (default: logs)")
    _common.add_bus(parser, default_connect="tcp/127.0.0.1:7447")
    parser.set_defaults(func=run)


def open_network_bus(args: argparse.Namespace, command: str) -> Any:
    """A :class:`~epuck_hil.bus.NetworkBus` from ``--zenoh-config`` or a client of
    ``--connect`` (with a loopback daemon's credentials); nothing listening raises
    :class:`~epuck_hil.commands._common.DaemonUnreachableError` (exit 3)."""
    from epuck_hil.bus import Endpoint, NetworkBus, config_from_file

    if args.zenoh_config:
        config, where, user = config_from_file(args.zenoh_config), args.zenoh_config, True
    elif args.connect:
        config, where, user = Endpoint(args.connect).client_config(), args.connect, False
    else:
        raise SystemExit(f"epuck-hil {command}: give --connect LOCATOR or --zenoh-config FILE")
    try:
        return NetworkBus.open(config, source=command, user_config=user)
    except Exception as err:
        if _common.is_unreachable(err):
            raise _common.DaemonUnreachableError(
                f"nothing reachable at {where}: start the hub first (`epuck-hil run --serve`, "
                "`epuck-hil fleet FILE`, or the multi-host hub), or give its endpoint with "
                "--connect / --zenoh-config") from err
        raise


def run(args: argparse.Namespace) -> int:
    """Record until SIGINT (exit 130) or SIGTERM (exit 0); exit 1 when a log cannot be written
    (every other log finished), 3 when the network cannot be reached."""
    from epuck_hil import exitcodes
    from epuck_hil.logs.network import NetworkRecorder
    from epuck_hil.logs.recorder import RecorderError

    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        received.append(signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_open(robot: str, path: Path) -> None:
        print(f"epuck-hil record: recording {robot} to {path}", file=sys.stderr, flush=True)

    try:
        net = open_network_bus(args, "record")
        recorder = NetworkRecorder(args.log_dir, robots=args.robots, on_open=on_open,
                                   on_error=lambda _text: stop.set())
        error: str | None = None
        try:
            recorder.attach(net)
            who = ", ".join(args.robots) if args.robots else "every robot"
            print(f"epuck-hil record: recording {who} on {args.zenoh_config or args.connect} "
                  f"into {args.log_dir}; Ctrl-C to stop", file=sys.stderr, flush=True)
            while not stop.wait(0.2):
                pass
        finally:
            code = exitcodes.INTERRUPTED if signal.SIGINT in received else exitcodes.OK
            try:
                paths = recorder.close({"exit_code": code})
            except RecorderError as err:
                error = str(err)
                paths = recorder.paths
            net.close()
        for robot_paths in paths.values():
            for path in robot_paths:
                if path.exists():
                    print(path, flush=True)
        if error is not None:
            print(f"epuck-hil record: {error}; the other logs are finished", file=sys.stderr)
            return exitcodes.JOB_FAILED
        return code
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
