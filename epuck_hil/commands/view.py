"""``epuck-hil view``: a robot's bus live in Foxglove, or a log with its playback controls."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
import time
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.commands import _common

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""The serving daemon's hub (``run --serve``)."""


def add_parser(subparsers: Any) -> None:
    """Register the ``view`` sub-command."""
    parser = subparsers.add_parser(
        "view", help="serve a robot's bus (or a log, --log) to Foxglove over its WebSocket "
                     "protocol",
        description="Subscribe to epuck/<robot>/** and serve it to Foxglove (Open connection → "
                    "Foxglove WebSocket, ws://127.0.0.1:8765): the bus topics with their JSON "
                    "Schemas, and /viz/scene, /viz/pose, /viz/log as in the log. With --log, serve "
                    "a finished log with Foxglove's play, pause, seek and speed controls. "
                    "Layout: docs/foxglove-layout.json. Needs the viewer extra.")
    parser.add_argument("--foxglove", metavar="HOST:PORT", default=None,
                        help="where to serve (default 127.0.0.1:8765; another host than "
                             "loopback exposes the robot's data to that network)")
    parser.add_argument("--log", metavar="LOG", default=None,
                        help="serve this MCAP log with playback controls instead of the bus")
    parser.add_argument("--picture", metavar="PNG", default=None,
                        help="with --log: draw the log's scene at its end (as the 3D panel shows "
                             "it from above) into PNG and exit (needs the plot extra)")
    _common.add_bus(parser, default_connect=DEFAULT_CONNECT)
    parser.add_argument("--via", metavar="LOCATOR", default=None,
                        help="join the hub of --connect through this other endpoint of it, with "
                             "its credentials: the watcher link a daemon opens for its own "
                             "viewer (run --foxglove), where the control-rate keys arrive "
                             "downsampled")
    _common.add_robot(parser)
    _common.add_node_common(parser)
    parser.set_defaults(func=run)


def _parent_gone(pid: int | None) -> bool:
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted."""
    from epuck_hil.viz.viewer import (
        LiveViewer,
        ViewerError,
        is_loopback,
        parse_address,
        serve_log,
        yield_to_nodes,
    )

    try:
        host, port = parse_address(args.foxglove)
    except ViewerError as err:
        print(f"epuck-hil view: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    if args.picture:
        return _picture(args)
    if not args.log:
        yield_to_nodes()  # before the SDK's and Zenoh's threads: they inherit it
    stop = _common.stop_on_signals()
    watchdog = threading.Thread(target=_watch_parent, args=(args.parent_pid, stop), daemon=True)
    watchdog.start()
    if not is_loopback(host):
        print(f"epuck-hil view: serving on {host}, not loopback: anyone who reaches this "
              "address sees the robot's data", file=sys.stderr)
    try:
        if args.log:
            def ready(player: Any) -> None:
                print(f"epuck-hil view: serving {args.log} on ws://{host}:{player.port} "
                      f"({(player.end_ns - player.start_ns) / 1e9:.1f} s; Ctrl-C to stop)",
                      file=sys.stderr, flush=True)

            counts = serve_log(args.log, args.foxglove, stop, on_ready=ready)
            print(f"sent {sum(counts.values())} messages on {len(counts)} topics")
            return exitcodes.INTERRUPTED if not _parent_gone(args.parent_pid) else exitcodes.OK
        viewer = LiveViewer(args.robot, host, port)
    except ViewerError as err:
        print(f"epuck-hil view: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        bus = _open_bus(args)
    except Exception:
        viewer.close()
        raise
    try:
        viewer.attach(bus)
        bus.declare_liveliness("viewer")
        print(f"epuck-hil view: robot {args.robot!r} on ws://{host}:{viewer.port} "
              "(Foxglove: Open connection → Foxglove WebSocket; Ctrl-C to stop)",
              file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        viewer.close()
        bus.close()
    stats = viewer.stats
    if args.report:
        _common.print_report({"node": "viewer", **dataclasses.asdict(stats)})
    else:
        print(f"received {stats.received} bus messages, sent {stats.sent}, dropped "
              f"{stats.dropped} (viewer behind), malformed {stats.malformed}")
    return exitcodes.OK if _parent_gone(args.parent_pid) else exitcodes.INTERRUPTED


def _open_bus(args: argparse.Namespace) -> Any:
    """The viewer's bus: on the hub's watcher link (``--via``) or as any node's."""
    if args.via is None or args.zenoh_config:
        return _common.open_node_bus(args, "viewer")
    from epuck_hil.bus import Endpoint

    return _common.open_client_bus(Endpoint(args.via).client_config(hub=args.connect),
                                   args.robot, command="viewer", where=args.via)


def _watch_parent(pid: int | None, stop: threading.Event) -> None:
    while pid is not None and not stop.is_set():
        if _parent_gone(pid):
            stop.set()
            return
        time.sleep(0.5)


def _picture(args: argparse.Namespace) -> int:
    from epuck_hil.viz.plotting import PlotUnavailableError
    from epuck_hil.viz.viewer import draw_scene, log_scene

    if not args.log:
        print("epuck-hil view: --picture draws a log's scene: give --log LOG", file=sys.stderr)
        return exitcodes.BAD_INPUT
    from pathlib import Path

    from epuck_hil.logs.reader import LogError, check_log_file

    try:
        check_log_file(Path(args.log))
        scene = log_scene(args.log)
    except LogError as err:
        print(_common.log_error_line("view", err), file=sys.stderr)
        return exitcodes.BAD_INPUT
    except Exception as err:  # an MCAP file the indexed reader cannot read
        print(_common.log_error_line("view", ValueError(f"{args.log}: {err}")), file=sys.stderr)
        return exitcodes.BAD_INPUT
    try:
        title = f"/viz/scene at the end of {Path(args.log).name}"
        lines = draw_scene(scene, args.picture, title=title)
    except PlotUnavailableError as err:
        print(f"epuck-hil view: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    print(f"{args.picture}: {len(scene['entities'])} entities, {lines} lines")
    return exitcodes.OK
