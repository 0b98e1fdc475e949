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
    parser.add_argument("--no-watchdog", action="store_true",
                        help="run the node without its local watchdog (the watchdog sends S "
                             "when the node dies or freezes, then restarts it)")
    parser.add_argument("--heartbeat-fd", type=int, default=None, help=argparse.SUPPRESS)
    parser.set_defaults(func=run)


def _node_argv(args: argparse.Namespace) -> list[str]:
    """The ``link`` arguments of the watched node (what the user gave, without the watchdog)."""
    argv = ["link", "--port", args.port, "--rate", str(args.rate), "--command-timeout",
            str(args.command_timeout), "--reconnect-budget", str(args.reconnect_budget),
            "--robot", args.robot]
    if args.max_speed is not None:
        argv += ["--max-speed", str(args.max_speed)]
    if args.drive_now:
        argv.append("--drive-now")
    if args.zenoh_config:
        argv += ["--zenoh-config", args.zenoh_config]
    elif args.connect:
        argv += ["--connect", args.connect]
    if args.report:
        argv.append("--report")
    return argv


def run(args: argparse.Namespace) -> int:
    """Run the link node until SIGINT/SIGTERM; exit 3 if the port cannot be opened."""
    from epuck_hil import exitcodes
    from epuck_hil.nodes.link import LinkNode, LinkNodeConfig
    from firmware_protocol.errors import PortError

    if args.parent_pid is None and args.heartbeat_fd is None and not args.no_watchdog:
        # started by hand (not by a supervisor): a watchdog process keeps an eye on the node
        from epuck_hil.nodes.watchdog import Watchdog

        return Watchdog(_node_argv(args), args.port).run()
    stop = _common.stop_on_signals()
    config = LinkNodeConfig(
        port=args.port, rate_hz=args.rate, command_timeout_s=args.command_timeout,
        max_speed=args.max_speed, reconnect_budget_s=args.reconnect_budget,
        drive_now=args.drive_now,
        parent_pid=args.parent_pid, heartbeat_fd=args.heartbeat_fd)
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
