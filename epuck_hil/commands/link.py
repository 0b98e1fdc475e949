"""``epuck-hil link``: the link node alone, against a given Zenoh endpoint."""

from __future__ import annotations

import argparse
import sys

from epuck_hil.commands import _common


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``link`` sub-command."""
    parser = subparsers.add_parser(
        "link", help="run the link node (owns the serial port) against a Zenoh endpoint",
        description="Run the link node alone: it owns the robot's port, applies the newest wheel "
                    "command, publishes step counters, and stops the robot on every safety rule.")
    _common.add_link_options(parser)
    _common.add_robot(parser)
    _common.add_bus(parser, default_connect="tcp/127.0.0.1:7447")
    _common.add_node_common(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the link node until SIGINT/SIGTERM; exit 3 if the port cannot be opened."""
    from epuck_hil import exitcodes
    from epuck_hil.link_node import LinkNode, LinkNodeConfig
    from firmware_protocol.errors import PortError

    stop = _common.stop_on_signals()
    config = LinkNodeConfig(
        port=args.port, rate_hz=args.rate, command_timeout_s=args.command_timeout,
        max_speed=args.max_speed, reconnect_budget_s=args.reconnect_budget,
        parent_pid=args.parent_pid)
    bus = _common.open_node_bus(args, "link")
    node = LinkNode(config, bus, stop_event=stop)
    try:
        code = node.run()
    except PortError as err:
        print(f"epuck-hil link: {err}", file=sys.stderr)
        code = exitcodes.PORT_ERROR
    finally:
        bus.drain(timeout=3.0)  # closing drops what is still queued: let the recorder catch up
        if args.report:
            _common.print_report(node.report())
        bus.close()
    if stop.is_set() and code == exitcodes.OK and args.parent_pid is None:
        return exitcodes.INTERRUPTED
    return code
