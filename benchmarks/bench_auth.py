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
import multiprocessing
import statistics
import threading
import time

from epuck_hil import bus as B
from epuck_hil import messages as m

SPAWN = multiprocessing.get_context("spawn")
ROBOT = "bench"


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def round_trips(auth: bool, n: int, warmup: int = 200) -> list[float]:
    """Round-trip times (s) of wheel commands echoed by a spawned client of the hub."""
    endpoint = B.Endpoint.tcp()
    credentials = B.Credentials.create(endpoint.locator) if auth else None
    ready, stop = SPAWN.Event(), SPAWN.Event()
    # the echo connects with Endpoint.connect_config(), which finds the credentials file
    child = SPAWN.Process(target=B.echo_node, args=(endpoint.locator, ROBOT, "cmd/wheels",
                                                    "echo/wheels", ready, stop), daemon=True)
    times: list[float] = []
    try:
        with B.Bus.open(endpoint.listen_config(credentials), ROBOT, source="bench") as bus:
            child.start()
            got = threading.Event()
            bus.subscribe("echo/wheels", lambda _k, _d: got.set())
            pub = bus.publisher("cmd/wheels")
            if not ready.wait(30) or not B.wait_for_subscriber(pub, 10):
                raise RuntimeError("echo process did not come up (refused?)")
            for i in range(warmup + n):
                data = m.encode(m.WheelCommand(t_ns=time.time_ns(), seq=i, left=512.0,
                                               right=-512.0))
                got.clear()
                t0 = time.perf_counter()
                pub.put(data)
                if not got.wait(5):
                    raise RuntimeError(f"echo {i} lost")
                if i >= warmup:
                    times.append(time.perf_counter() - t0)
    finally:
        stop.set()
        child.join(10)
        if child.is_alive():
            child.kill()
        if credentials is not None:
            credentials.remove()
    return times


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
    figures = {}
    for name, values in samples.items():
        one_way = [v / 2 * 1e6 for v in values]
        figures[name] = (_percentile(one_way, 0.5), _percentile(one_way, 0.99))
        print(f"  {name:14s} p50 {figures[name][0]:7.1f} us  p99 {figures[name][1]:7.1f} us  "
              f"mean {statistics.fmean(one_way):7.1f} us")
    auth, plain = figures["authenticated"], figures["plain"]
    print(f"  ratio authenticated / plain: p50 {auth[0] / plain[0]:.2f}, "
          f"p99 {auth[1] / plain[1]:.2f}")


if __name__ == "__main__":
    main()
