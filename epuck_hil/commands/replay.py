"""``epuck-hil replay LOG``: republish a log on the bus with its timing, or (``--port``) re-drive a
robot with its wheel commands and compare the step counters and odometry with the recorded ones."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.commands import _common
from epuck_hil.commands._common import log_error_line
from epuck_hil.logs.reader import LogError, RunLog, open_log
from epuck_hil.logs.redrive import TIMINGS
from epuck_hil.logs.replay import ReplayError

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where ``replay`` looks for the bus without ``--connect``/``--listen``: the daemon's hub."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``replay`` sub-command."""
    parser = subparsers.add_parser(
        "replay",
        help="republish a log on the bus with its timing, or re-drive a robot with it (--port)",
        description="Without --port: publish the log's bus messages (epuck/<robot>/…) again with "
        "their original spacing divided by --speed, each marked as replayed (epuck-hil nodes "
        "never act on a replayed message). Wheel commands and job requests are left out for a "
        "robot whose link is alive, unless --actuate. With --port: send the log's wheel commands "
        "to a robot (real or epucksim://) with their original timing, record a new log, stop the "
        "robot, and report how far its step counters and odometry diverge from the recorded ones.",
    )
    parser.add_argument("log", metavar="LOG", help="the MCAP log of a run")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    bus = parser.add_argument_group("bus replay")
    bus.add_argument("--speed", type=_common.non_negative_float, default=1.0, metavar="X",
                     help="time scale: 2 = twice as fast, 0 = as fast as possible (default 1)")
    bus.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    bus.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                     metavar="HOST:PORT",
                     help="instead of the bus, serve the log to Foxglove with its play, pause, "
                          "seek and speed controls (default 127.0.0.1:8765; needs the viewer "
                          "extra)")
    bus.add_argument("--topics", action="append", metavar="GLOB",
                     help="only keys whose suffix (link/*, cmd/wheels) or topic matches "
                          "(repeatable)")
    bus.add_argument("--robot", default=None, metavar="NAME", type=_common.robot_name,
                     help="publish under epuck/NAME/… instead of the log's robot name")
    bus.add_argument("--actuate", action="store_true",
                     help="also publish cmd/wheels and job/request onto a robot whose link is "
                          "alive (still marked as replayed)")
    where = bus.add_mutually_exclusive_group()
    where.add_argument("--connect", metavar="LOCATOR", default=None,
                       help="Zenoh endpoint to connect to, loopback only "
                            f"(default {DEFAULT_CONNECT})")
    where.add_argument("--listen", metavar="LOCATOR", default=None,
                       help="listen on this loopback endpoint instead (tcp/127.0.0.1:PORT or "
                            "unixsock-stream/PATH); subscribers connect to it")
    where.add_argument("--zenoh-config", metavar="FILE",
                       help="your own Zenoh config (JSON5) for multi-host set-ups")
    bus.add_argument("--wait-for", metavar="NAME", default=None, type=_common.robot_name,
                     help="wait until the liveliness token epuck/<robot>/alive/NAME exists before "
                          "publishing (a subscriber that must see everything)")
    bus.add_argument("--drain", metavar="NAME", default=None, type=_common.robot_name,
                     help="before closing, wait until the subscriber serving "
                          "epuck/<robot>/sync/NAME confirms it received every message")
    bus.add_argument("--wait-timeout", type=_common.positive_float, default=10.0, metavar="S",
                     help="how long --wait-for and --drain wait (default 10)")
    hil = parser.add_argument_group("re-drive (hardware in the loop)")
    hil.add_argument("--port", metavar="URL", default=None,
                     help="re-drive this robot: /dev/rfcomm0, /dev/ttyACM0, epucksim://…")
    hil.add_argument("--timing", choices=TIMINGS, default="auto",
                     help="wire: the wheel commands as the recorded link sent them (link/wire "
                          "D/S transactions); commands: cmd/wheels, each at the recorded link's "
                          "next cycle; published: cmd/wheels at their own times; auto "
                          "(default): wire if the log has it, else commands")
    hil.add_argument("--rate", type=_common.positive_float, default=None, metavar="HZ",
                     help="step-counter polling rate (default: the recorded link's rate)")
    hil.add_argument("--settle", type=_common.non_negative_float, default=0.5, metavar="S",
                     help="keep polling this long after the last command (default 0.5)")
    hil.add_argument("--log-dir", default="logs", metavar="DIR", type=_common.log_dir,
                     help="folder for the re-drive's new log (default logs/)")
    hil.add_argument("-o", "--output", metavar="OUT", default=None,
                     help="path of the new log (default DIR/<utc-time>-<robot>-redrive.mcap)")
    parser.set_defaults(func=run)
    return parser


@contextlib.contextmanager
def _signals_set(event: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``event`` inside the block; the previous handlers come back after."""
    def handler(signum: int, frame: Any) -> None:
        event.set()

    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.Signals.SIGINT, signal.Signals.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _sleeper(stop: threading.Event) -> Callable[[float], None]:
    """A sleep that a signal cuts short."""
    def sleep(seconds: float) -> None:
        stop.wait(seconds)

    return sleep


def run(args: argparse.Namespace) -> int:
    """Replay or re-drive ``args.log``; returns the exit code."""
    if args.port is not None and (args.speed != 1.0 or args.loop or args.topics or args.actuate):
        print("epuck-hil replay: --speed, --loop, --topics and --actuate are for the bus replay; "
              "a re-drive keeps the original timing", file=sys.stderr)
        return exitcodes.BAD_INPUT
    if args.foxglove is not None:
        return _foxglove(args)
    try:
        log = open_log(args.log)
    except LogError as err:
        print(log_error_line("replay", err), file=sys.stderr)
        return exitcodes.BAD_INPUT
    stop = threading.Event()
    try:
        with _signals_set(stop):
            if args.port is not None:
                return _redrive(args, log, stop)
            return _bus_replay(args, log, stop)
    except ReplayError as err:
        print(f"epuck-hil replay: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT


# ------------------------------------------------------------------------------- Foxglove


def _foxglove(args: argparse.Namespace) -> int:
    """Serve the log with playback controls until interrupted (read chunk by chunk: the log is
    never loaded whole, unlike the bus replay)."""
    from epuck_hil.viz.viewer import ViewerError, serve_log

    if args.port is not None or args.loop or args.topics:
        print("epuck-hil replay: --foxglove serves the log with Foxglove's own controls; "
              "--port, --loop and --topics are for the other replays", file=sys.stderr)
        return exitcodes.BAD_INPUT
    stop = threading.Event()

    def ready(player: Any) -> None:
        print(f"epuck-hil replay: serving {args.log} to Foxglove on "
              f"ws://{player.host}:{player.port}; Ctrl-C to stop", file=sys.stderr, flush=True)

    try:
        with _signals_set(stop):
            counts = serve_log(args.log, args.foxglove, stop, on_ready=ready)
    except ViewerError as err:
        print(f"epuck-hil replay: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    print(f"sent {sum(counts.values())} messages on {len(counts)} topics to Foxglove")
    return exitcodes.INTERRUPTED


# ------------------------------------------------------------------------------- bus replay


def _open_bus(args: argparse.Namespace, robot: str) -> Any:
    from epuck_hil.bus import Bus, Endpoint, config_from_file

    if args.zenoh_config:
        return _common.open_client_bus(config_from_file(args.zenoh_config), robot,
                                       command="replay", where=args.zenoh_config,
                                       user_config=True)
    if args.listen:
        return Bus.open(Endpoint(args.listen).listen_config(), robot, source="replay")
    where = args.connect or DEFAULT_CONNECT
    return _common.open_client_bus(Endpoint(where).client_config(), robot, command="replay",
                                   where=where)


def _keep_off_live_robots(args: argparse.Namespace, bus: Any, log: RunLog,
                          replayer_args: dict[str, Any]) -> Any:
    """The :class:`Replayer` to use: without the actuating keys of robots whose link is alive
    (unless ``--actuate``, which is then announced); says on stderr what it left out."""
    from epuck_hil.logs.replay import Replayer, actuating_keys, live_links

    replayer = Replayer(log, **replayer_args)
    counts = replayer.expected_counts()
    every_robot = {key.split("/")[1] for key in counts}
    robots = {key.split("/")[1] for key in actuating_keys(counts, every_robot)}
    alive = live_links(bus, robots) if robots else []
    keys = actuating_keys(counts, set(alive))
    if not keys:
        return replayer
    what = ", ".join(f"{counts[k]} {k}" for k in sorted(keys))
    where = ", ".join(f"epuck/{r}" for r in alive)
    if args.actuate:
        print(f"epuck-hil replay: --actuate: publishing {what} onto {where}, where a link is "
              "alive (marked as replayed: epuck-hil nodes ignore them, other subscribers may "
              "not)", file=sys.stderr)
        return replayer
    print(f"epuck-hil replay: a link is alive on {where}: leaving out {what} "
          "(--actuate publishes them)", file=sys.stderr)
    return Replayer(log, exclude=keys, **replayer_args)


def _bus_replay(args: argparse.Namespace, log: RunLog, stop: threading.Event) -> int:
    from epuck_hil.bus import BusConfigError
    from epuck_hil.logs.replay import Replayer, publish_replay, wait_for_liveliness

    replayer_args: dict[str, Any] = dict(speed=args.speed, loop=args.loop, topics=args.topics,
                                         robot=args.robot, sleep=_sleeper(stop),
                                         stop=stop.is_set)
    try:
        replayer = Replayer(log, **replayer_args)
    except ValueError as err:
        print(f"epuck-hil replay: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    robot = args.robot or log.robot or "epuck"
    try:
        bus = _open_bus(args, robot)
    except BusConfigError as err:
        print(f"epuck-hil replay: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    started = time.monotonic()
    with bus:
        replayer = _keep_off_live_robots(args, bus, log, replayer_args)
        if args.wait_for and not wait_for_liveliness(bus, args.wait_for, args.wait_timeout):
            print(f"epuck-hil replay: no epuck/{robot}/alive/{args.wait_for} within "
                  f"{args.wait_timeout:g} s", file=sys.stderr)
            return exitcodes.JOB_FAILED
        counts, drained = publish_replay(replayer, bus, drain=args.drain,
                                         drain_timeout=args.wait_timeout)
    elapsed = time.monotonic() - started
    report = {
        "log": str(log.path),
        "robot": robot,
        "speed": args.speed,
        "messages": sum(counts.values()),
        "keys": dict(sorted(counts.items())),
        "elapsed_s": round(elapsed, 3),
        "original_span_s": round(replayer.span_s, 3),
        "max_late_ms": round(replayer.max_late_s * 1000.0, 3),
        "drained": drained,
        "interrupted": stop.is_set(),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"replayed {report['messages']} messages on {len(counts)} keys as robot {robot!r} "
              f"in {elapsed:.3f} s (original span {replayer.span_s:.3f} s, speed {args.speed:g}, "
              f"latest {report['max_late_ms']:.1f} ms behind)")
        if drained is not None:
            print(f"subscriber {args.drain!r} " + ("confirmed every message" if drained
                                                   else "did NOT confirm every message"))
    if stop.is_set():
        return exitcodes.INTERRUPTED
    if drained is False:
        return exitcodes.JOB_FAILED
    return exitcodes.OK


# --------------------------------------------------------------------------------- re-drive


def _redrive(args: argparse.Namespace, log: RunLog, stop: threading.Event) -> int:
    from epuck_hil.logs.recorder import Recorder, default_log_path
    from epuck_hil.logs.redrive import (
        RedriveRecorder,
        compare,
        record_job,
        record_result,
        redrive,
        redrive_plan,
    )
    from firmware_protocol.link import EpuckLink

    plan = redrive_plan(log, rate_hz=args.rate, timing=args.timing)
    output = Path(args.output) if args.output else default_log_path(
        args.log_dir, f"{plan.robot}-redrive")
    metadata = {"command": "replay", "source_log": str(log.path), "port": args.port,
                "timing": plan.timing, "robot": plan.robot}
    if plan.job is not None:
        metadata.update({"job": plan.job.job, "seed": plan.job.seed, "mode": plan.job.mode,
                         "scale": plan.job.scale, "parameters": plan.job.parameters})
    link = EpuckLink(args.port, power_save="off")  # every recorded D re-sent, none held back
    link.open()  # PortError → exit 3 (cli); the handshake stops the robot
    try:
        with Recorder(output, plan.robot, metadata) as recorder:
            writer = RedriveRecorder(recorder)
            record_job(writer, plan)
            link.on_transaction = writer.wire
            result = redrive(plan, link, recorder=writer, sleep=_sleeper(stop), stop=stop.is_set,
                             settle_s=args.settle)
            divergence = compare(plan, result)
            record_result(writer, plan, result, divergence)
            link.on_transaction = None
    finally:
        with contextlib.suppress(Exception):
            link.stop()  # redrive() stopped it already; this covers a failure before it ran
        link.close()
    report = {
        "log": str(log.path),
        "new_log": str(output),
        "port": args.port,
        "timing": plan.timing,
        "dialect": plan.dialect,
        "commands": len(plan.commands),
        "commands_sent": result.commands_sent,
        "poll_period_s": round(plan.poll_period_s, 6),
        "readings": len(result.counters),
        "duration_s": round(result.duration_s, 3),
        "max_command_late_ms": round(result.max_command_late_s * 1000.0, 3),
        "interrupted": result.interrupted,
        **divergence.to_dict(),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(_table(report))
    return exitcodes.INTERRUPTED if result.interrupted else exitcodes.OK


def _table(r: dict[str, Any]) -> str:
    lines = [f"re-drive of {r['log']}",
             f"  on {r['port']} ({r['dialect']}), timing from {r['timing']}: "
             f"{r['commands']} commands ({r['commands_sent']} sent), {r['readings']} readings, "
             f"{r['duration_s']:.2f} s (recorded {r['recorded_duration_s']:.2f} s)",
             f"{'wheel':<6} {'recorded':>9} {'re-driven':>10} {'final diff':>11} {'% travel':>9} "
             f"{'max diff':>9} {'% travel':>9}"]
    for w in r["wheels"]:
        lines.append(f"{w['wheel']:<6} {w['recorded_steps']:>9} {w['redriven_steps']:>10} "
                     f"{w['final_difference']:>+11} {w['final_difference_pct']:>8.2f}% "
                     f"{w['max_difference']:>9} {w['max_difference_pct']:>8.2f}%")
    units = r["fitness_demo_units"]
    lines.append(f"executed paths: fitness {r['fitness']:.4f} (metres)"
                 + (f", {units:.4f} (demonstration units)" if units is not None else "")
                 + f"; distance mean {r['mean_distance_m'] * 1000:.1f} mm, "
                 f"max {r['max_distance_m'] * 1000:.1f} mm, "
                 f"final {r['final_distance_m'] * 1000:.1f} mm")
    rec, new = r["recorded_executed_fitness"], r["redriven_executed_fitness"]
    if rec is not None or new is not None:
        fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
        lines.append(f"fitness vs the demonstration: recorded {fmt(rec)}, re-driven {fmt(new)}")
    lines.append(f"new log: {r['new_log']}")
    if r["interrupted"]:
        lines.append("INTERRUPTED: the robot was stopped before the end of the commands")
    return "\n".join(lines)
