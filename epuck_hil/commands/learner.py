"""``epuck-hil learner``: the learner node alone, against a given Zenoh endpoint."""

from __future__ import annotations

import argparse

from epuck_hil.commands import _common


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``learner`` sub-command."""
    parser = subparsers.add_parser(
        "learner", help="run the learner node (learns and drives) against a Zenoh endpoint",
        description="Run the learner node alone: it takes jobs from job/request, learns the path, "
                    "and drives the robot through the link node.")
    _common.add_robot(parser)
    _common.add_bus(parser, default_connect="tcp/127.0.0.1:7447")
    parser.add_argument("--once", action="store_true", help="exit after the first job")
    parser.add_argument("--quiet", action="store_true", help="no progress notices on stderr")
    parser.add_argument("--max-speed", type=float, default=600.0, metavar="STEPS",
                        help="top wheel speed of the path follower in steps/s (default 600)")
    _common.add_node_common(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve jobs until SIGINT/SIGTERM (or one job with --once)."""
    from epuck_hil.nodes.learner import LearnerNode, LearnerNodeConfig

    stop = _common.stop_on_signals()
    config = LearnerNodeConfig(once=args.once, max_speed=args.max_speed,
                               parent_pid=args.parent_pid, quiet=args.quiet)
    bus = _common.open_node_bus(args, "learner")
    node = LearnerNode(config, bus, stop_event=stop)
    try:
        code = node.run()
    finally:
        bus.drain(timeout=3.0)  # closing drops what is still queued: let the recorder catch up
        if args.report:
            _common.print_report(node.report())
        bus.close()
    return code
