"""The cost of the daemon's authenticated bus on the wheel-command latency.

Run: ``.venv/bin/python benchmarks/bench_auth.py [--n 2000] [--rounds 3]``.

This process is the hub; a spawned process (the stand-in for the link node) receives each
``WheelCommand`` on ``cmd/wheels`` and echoes the same bytes back. One-way latency is the round
trip / 2, p50 and p99, over loopback TCP: with the hub taking only sessions that show the
daemon's credentials (Zenoh user/password, what ``epuck-hil run`` does) and without (the plain
loopback config), alternated ``--rounds`` times in one run. User/password is checked when a
session opens, not per message, so the two should agree within the noise.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _latency import EchoHub, one_way, ratio_line

from epuck_hil import bus as B


def round_trips(auth: bool, n: int, warmup: int = 200) -> list[float]:
    """Round-trip times (s) of wheel commands echoed by a spawned client of the hub."""
    endpoint = B.Endpoint.tcp()
    credentials = B.Credentials.create(endpoint.locator) if auth else None
    try:
        with EchoHub(endpoint, endpoint.listen_config(credentials)) as hub:
            return hub.round_trips(n, warmup)
    finally:
        if credentials is not None:
            credentials.remove()


def main() -> None:
    """Print p50/p99 one-way latency with and without authentication, and their ratio."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="round trips per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the two")
    args = parser.parse_args()
    samples: dict[str, list[float]] = {"authenticated": [], "plain": []}
    for _ in range(args.rounds):
        samples["authenticated"] += round_trips(True, args.n)
        samples["plain"] += round_trips(False, args.n)
    print(f"wheel-command one-way latency (round trip / 2), {args.rounds} x {args.n} each, "
          "loopback TCP")
    for name, values in samples.items():
        p50, p99 = one_way(values)
        mean = statistics.fmean(values) / 2 * 1e6
        print(f"  {name:14s} p50 {p50:7.1f} us  p99 {p99:7.1f} us  mean {mean:7.1f} us")
    print(ratio_line("authenticated / plain", samples["authenticated"], samples["plain"]))


if __name__ == "__main__":
    main()
