"""``epuck-hil sim``: serve a simulated e-puck on a pseudo-terminal; first line out is its path."""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any

from epuck_hil import exitcodes


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``sim`` sub-command."""
    from firmware_protocol.sim_options import FIRMWARES, TRANSPORTS

    parser = subparsers.add_parser(
        "sim",
        help="serve a simulated e-puck on a pseudo-terminal",
        description=(
            "Serve a simulated e-puck on a pseudo-terminal until SIGINT/SIGTERM. The first line "
            "printed is the pty path (/dev/pts/N) to open as the robot's serial port."
        ),
    )
    parser.add_argument("--dialect", choices=("epuck1", "epuck2"), default="epuck1")
    parser.add_argument("--firmware", choices=FIRMWARES, default="asercom")
    parser.add_argument(
        "--transport",
        choices=TRANSPORTS,
        default="bluetooth",
        help="e-puck2: asercom over Bluetooth (selector 3) or USB (selector 8)",
    )
    parser.add_argument("--baud", type=int, default=115200, help="wire speed; 0 = no byte time")
    parser.add_argument("--latency-ms", type=float, default=20.0, help="one-way latency")
    parser.add_argument("--jitter-ms", type=float, default=5.0, help="extra one-way delay, uniform")
    parser.add_argument("--drop", type=float, default=0.0, help="probability a reply is lost")
    parser.add_argument("--corrupt", type=float, default=0.0, help="per-byte corruption chance")
    parser.add_argument("--disconnect-at", type=float, default=None, metavar="S")
    parser.add_argument("--reconnect-after", type=float, default=None, metavar="S")
    parser.add_argument("--reset-at", type=float, default=None, metavar="S")
    parser.add_argument("--faults-from-motion", action="store_true",
                        help="count --disconnect-at and --reset-at from the wheels' first turn")
    parser.add_argument(
        "--rx-buffer", type=int, default=None, help="receive ring size (default: dialect's)"
    )
    parser.add_argument(
        "--arena", default=None, metavar="XMIN,XMAX,YMIN,YMAX[;CX,CY,R]...", help="walls, obstacles"
    )
    parser.add_argument(
        "--power-save",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="e-puck1: model the motors' power-save cycle (every D below 601 steps/s delays "
        "the next step); --no-power-save: the firmware built without it",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--events", default=None, metavar="FILE", help="write events as JSON lines")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted; exit code 130 when stopped by SIGINT/SIGTERM."""
    from firmware_protocol.pty_server import serve
    from firmware_protocol.sim_options import SimOptions

    try:
        options = SimOptions.from_mapping(
            {
                name: str(value)
                for name, value in {
                    "firmware": args.firmware,
                    "transport": args.transport,
                    "baud": args.baud,
                    "latency_ms": args.latency_ms,
                    "jitter_ms": args.jitter_ms,
                    "drop": args.drop,
                    "corrupt": args.corrupt,
                    "disconnect_at": args.disconnect_at,
                    "reconnect_after": args.reconnect_after,
                    "reset_at": args.reset_at,
                    "faults_from_motion": args.faults_from_motion,
                    "rx_buffer": args.rx_buffer,
                    "arena": args.arena,
                    "power_save": "on" if args.power_save else "off",
                }.items()
                if value is not None
            }
        )
        if args.dialect == "epuck2" and args.firmware != "asercom":
            raise ValueError(f"--firmware {args.firmware} exists only on the e-puck1")
        if args.dialect == "epuck1" and args.transport != "bluetooth":
            raise ValueError("--transport usb exists only on the e-puck2")
    except ValueError as err:
        print(f"epuck-hil sim: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT

    def announce(path: str) -> None:
        print(path, flush=True)

    try:
        signum = serve(
            args.dialect,
            seed=args.seed,
            options=options,
            events_path=args.events,
            on_ready=announce,
        )
    except OSError as err:
        print(f"epuck-hil sim: cannot serve a pty: {err}", file=sys.stderr)
        return exitcodes.PORT_ERROR
    if signum in (signal.SIGINT, signal.SIGTERM):
        return exitcodes.INTERRUPTED
    return exitcodes.OK
