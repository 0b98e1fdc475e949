"""``epuck-hil status``: the robots of a network (a daemon, a fleet, a multi-host set-up)."""

from __future__ import annotations

import argparse
import json
import time

from epuck_hil.commands import _common


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``status`` sub-command."""
    parser = subparsers.add_parser(
        "status", help="the network's robots: link up, rate, dialect, faults, job",
        description="Join the network for a moment and list its robots from their liveliness "
                    "tokens and their latest heartbeat, link status and faults: one row per "
                    "robot (link up or down, rate in Hz, dialect, faults seen, current job).")
    parser.add_argument("--json", action="store_true", help="print one JSON list of robots")
    parser.add_argument("--listen-s", type=_common.positive_float, default=None, metavar="S",
                        help="how long to listen (default 1.5 s)")
    _common.add_bus(parser, default_connect="tcp/127.0.0.1:7447")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the table (or JSON) on stdout; 0, or 3 when the network cannot be reached."""
    from epuck_hil import exitcodes
    from epuck_hil.commands.record import open_network_bus
    from epuck_hil.status import WINDOW_S, StatusBoard, format_table

    board = StatusBoard()
    net = open_network_bus(args, "status")
    try:
        board.attach(net)
        time.sleep(args.listen_s or WINDOW_S)
        rows = board.rows()
    finally:
        net.close()
    if args.json:
        print(json.dumps([row.to_dict() for row in rows], indent=2))
    elif rows:
        print(format_table(rows))
    else:
        print(f"no robots on {args.zenoh_config or args.connect}")
    return exitcodes.OK
