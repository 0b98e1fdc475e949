"""``epuck-hil run``: the daemon (job mode with --demo, serve mode without)."""

from __future__ import annotations

import argparse
from typing import Any

from epuck_hil.commands import _common


def add_learner_options(parser: argparse.ArgumentParser) -> None:
    """``--demo``, ``--arena``, ``--mode``, ``--seed`` and the EDA sizes."""
    parser.add_argument("--demo", action="append", default=None, metavar="NAME|FILE",
                        help="demonstration: sine, inverse-w, inverse-l, or a CSV/JSON file "
                             "(repeat for several)")
    parser.add_argument("--arena", metavar="FILE", help="arena TOML (bounds and obstacles)")
    parser.add_argument("--mode", choices=["paper", "improved"], default="improved",
                        help="paper: faithful to the paper; improved (default): with elitism, "
                             "a tightening area and gene-level refinement")
    parser.add_argument("--seed", type=_common.seed, default=0, help="random seed (default 0)")
    parser.add_argument("--generations", type=_common.positive_int, default=None,
                        help="EDA generations")
    parser.add_argument("--population", type=_common.positive_int, default=None,
                        help="paths per generation N")
    parser.add_argument("--selected", type=_common.positive_int, default=None,
                        help="selected paths M")
    _common.add_set_option(parser)


def learner_parameters(args: argparse.Namespace) -> dict[str, Any]:
    """The learner parameters given on the command line (``--set`` and the EDA sizes)."""
    return _common.parameter_settings(args)


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``run`` sub-command."""
    parser = subparsers.add_parser(
        "run", help="the daemon: learn a demonstration and drive the robot (default: sine job "
                    "on the simulated e-puck)",
        description="Run the daemon. With --demo it runs that job and exits; with --serve it "
                    "serves jobs (epuck-hil teach) until stopped. With no arguments it runs the "
                    "sine job on the simulated e-puck.")
    _common.add_link_options(parser)
    add_learner_options(parser)
    _common.add_robot(parser)
    parser.add_argument("--log-dir", default="logs", type=_common.log_dir,
                        help="folder for the MCAP log (default logs/)")
    parser.add_argument("--log-split-minutes", type=_minutes, default=30.0, metavar="MIN",
                        help="start a new log file when the current one is older than this and "
                             "no job is running (default 30; 0 = never); serve mode also starts "
                             "one per job")
    _common.add_scale(parser)
    _common.add_robot_radius(parser)
    parser.add_argument("--serve", action="store_true",
                        help="serve jobs until stopped instead of running the default sine job")
    parser.add_argument("--listen", metavar="LOCATOR", default=None,
                        help="hub endpoint (default: a free loopback port in job mode, "
                             "tcp/127.0.0.1:7447 in serve mode)")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="your own Zenoh config for the hub (multi-host; see the README)")
    parser.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                        metavar="HOST:PORT",
                        help="also serve the run live to Foxglove (default 127.0.0.1:8765; "
                             "another host than loopback exposes the robot's data); needs the "
                             "viewer extra")
    parser.add_argument("--quiet", action="store_true", help="only the final summary")
    parser.set_defaults(func=run)


def _minutes(text: str) -> float:
    """A finite, non-negative number of minutes (argparse type)."""
    return _common.non_negative_float(text)


def run(args: argparse.Namespace) -> int:
    """Run the supervisor."""
    import sys

    from epuck_hil import exitcodes
    from epuck_hil.nodes.supervisor import RunConfig, Supervisor

    if args.foxglove is not None:
        from epuck_hil.viz.viewer import ViewerError, parse_address, require_sdk

        try:
            require_sdk()
            host, port = parse_address(args.foxglove)
        except ViewerError as err:
            print(f"epuck-hil run: {err}", file=sys.stderr)
            return exitcodes.BAD_INPUT
        args.foxglove = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    demos = args.demo if args.demo else ([] if args.serve else ["sine"])
    config = RunConfig(
        port=args.port, demos=demos, arena=args.arena, mode=args.mode, seed=args.seed,
        robot=args.robot, log_dir=args.log_dir, scale=args.scale,
        robot_radius_m=args.robot_radius,
        parameters=learner_parameters(args), rate_hz=args.rate,
        command_timeout_s=args.command_timeout, max_speed=args.max_speed,
        drive_now=args.drive_now,
        reconnect_budget_s=args.reconnect_budget, listen=args.listen,
        zenoh_config=args.zenoh_config, quiet=args.quiet, foxglove=args.foxglove,
        log_split_s=args.log_split_minutes * 60.0 if args.log_split_minutes > 0 else None)
    return Supervisor(config).run()
