"""``epuck-hil fleet FILE``: many robots on one Zenoh network from one TOML file.

The file format is in ``docs/fleet.md``; :mod:`epuck_hil.fleet_file` reads it,
:mod:`epuck_hil.fleet` runs it.
"""

from __future__ import annotations

import argparse
import sys

from epuck_hil.commands import _common


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``fleet`` sub-command."""
    parser = subparsers.add_parser(
        "fleet", help="run many robots on one Zenoh network from one TOML file",
        description="Run a fleet: one hub, a link node (under its watchdog) and a learner node per "
                    "robot of FILE, and one recorder writing one log per robot per job. SIGINT or "
                    "SIGTERM stop every robot; SIGHUP (or `--reload`) re-reads FILE: robots "
                    "added are started, removed ones stopped, changed ones restarted. "
                    "`epuck-hil teach --robot NAME` submits a job to one robot. File format: "
                    "docs/fleet.md.")
    parser.add_argument("file", metavar="FILE", help="the fleet file (TOML)")
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--reload", action="store_true",
                        help="make the fleet running from FILE re-read it (SIGHUP) and exit")
    action.add_argument("--check", action="store_true",
                        help="check FILE, print its robots and exit")
    parser.add_argument("--log-dir", type=_common.log_dir, default=None,
                        help="folder for the logs (default: log_dir of FILE, else logs/)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run, check or reload the fleet of ``args.file``; a bad file is one line and exit 2."""
    from epuck_hil import exitcodes
    from epuck_hil.fleet import Fleet, describe_robots, signal_reload
    from epuck_hil.fleet_file import FleetFileError, load_fleet

    try:
        spec = load_fleet(args.file)
    except FleetFileError as err:
        print(f"epuck-hil fleet: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        log_dir = args.log_dir or _common.log_dir(spec.log_dir)
    except argparse.ArgumentTypeError as err:
        print(f"epuck-hil fleet: {args.file}: log_dir: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    if args.check:
        for line in describe_robots(spec):
            print(line)
        for subject, robots in spec.drivers_by_subject().items():
            print(f"driver {subject}: {', '.join(robots)}")
        return exitcodes.OK
    if args.reload:
        pid = signal_reload(args.file)
        if pid is None:
            print(f"epuck-hil fleet: no fleet runs from {args.file}", file=sys.stderr)
            return exitcodes.PORT_ERROR
        print(f"epuck-hil fleet: asked the fleet (pid {pid}) to reload {args.file}",
              file=sys.stderr)
        return exitcodes.OK
    return Fleet(spec, log_dir=log_dir).run()
