"""Bus and recorder figures: wheel-command latency over Zenoh next to a Pipe, recorder throughput.

Run: ``.venv/bin/python benchmarks/bench_bus.py [--n 2000] [--messages 50000]``.

1. Command latency: this process publishes a ``WheelCommand`` on ``cmd/wheels``; a spawned process
   (the stand-in for the link node) has it and echoes the same bytes back. One-way latency is
   reported as round trip / 2, over TCP loopback and over a unix socket, next to a
   ``multiprocessing.Pipe`` round trip of the same bytes measured in the same run.
2. Recorder throughput: a spawned process publishes as fast as it can (``BLOCK``, never dropped);
   the recorder in this process writes every message; count in = count in the file.
3. Recorder alone: ``record_message`` in a loop (decode + validate + write), no bus.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _latency import ROBOT, SPAWN, EchoHub, percentile
from _latency import wheel_command as _command

from epuck_hil import bus as B
from epuck_hil import messages as m
from epuck_hil.logs.reader import open_log
from epuck_hil.logs.recorder import Recorder


def zenoh_round_trips(endpoint: B.Endpoint, n: int, warmup: int = 200) -> list[float]:
    """Round-trip times (s) of wheel commands echoed by a spawned process over ``endpoint``."""
    with EchoHub(endpoint) as hub:
        return hub.round_trips(n, warmup)


def _pipe_echo(conn: Any) -> None:
    while True:
        data = conn.recv_bytes()
        if not data:
            return
        conn.send_bytes(data)


def pipe_round_trips(n: int, warmup: int = 200) -> list[float]:
    """Round-trip times (s) of the same bytes over a ``multiprocessing.Pipe`` to a spawned echo."""
    parent, child_end = SPAWN.Pipe()
    child = SPAWN.Process(target=_pipe_echo, args=(child_end,), daemon=True)
    child.start()
    times = []
    try:
        for i in range(warmup + n):
            data = _command(i)
            t0 = time.perf_counter()
            parent.send_bytes(data)
            parent.recv_bytes()
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    finally:
        parent.send_bytes(b"")
        child.join(10)
        if child.is_alive():
            child.kill()
    return times


def flood(locator: str, count: int, ready: Any, go: Any) -> None:
    """Spawn target: publish ``count`` valid encoder messages as fast as possible (BLOCK)."""
    with B.open_bus(B.Endpoint(locator).connect_config(), ROBOT, source="flood") as bus:
        pub = bus.publisher("link/encoders")
        B.wait_for_subscriber(pub, 10)
        ready.set()
        go.wait(30)
        for i in range(count):
            pub.put(m.encode(m.Encoders(t_ns=time.time_ns(), seq=i, left=i, right=-i,
                                        raw_left=i & 0xFFFF, raw_right=-i & 0xFFFF)))
        if not bus.drain(60):  # closing with puts still queued would lose them
            raise RuntimeError("the recorder did not confirm the flood")


def recorder_over_bus(count: int, directory: Path) -> tuple[float, int, int]:
    """(messages/s, sent, in file) for the recorder fed by a spawned publisher over Zenoh."""
    endpoint = B.Endpoint.tcp()
    path = directory / "flood.mcap"
    ready, go = SPAWN.Event(), SPAWN.Event()
    child = SPAWN.Process(target=flood, args=(endpoint.locator, count, ready, go), daemon=True)
    with B.Bus.open(endpoint.listen_config(), ROBOT, source="recorder") as bus:
        rec = Recorder(path, ROBOT)
        rec.attach(bus)
        child.start()
        try:
            if not ready.wait(30):
                raise RuntimeError("publisher did not come up")
            key = m.key(ROBOT, "link/encoders")
            t0 = time.perf_counter()
            go.set()
            deadline = time.monotonic() + 120
            while rec.counts[key] < count and time.monotonic() < deadline:
                time.sleep(0.001)
            elapsed = time.perf_counter() - t0
        finally:
            rec.close()
            child.join(30)
            if child.is_alive():
                child.kill()
    in_file = open_log(path).counts[key]
    return count / elapsed, count, in_file


def recorder_alone(count: int, directory: Path) -> tuple[float, int]:
    """(messages/s, in file) for ``record_message`` in a loop with pre-encoded payloads."""
    path = directory / "alone.mcap"
    payloads = [m.encode(m.WheelCommand(t_ns=time.time_ns(), seq=i, left=i % 1000, right=0))
                for i in range(count)]
    key = m.key(ROBOT, "cmd/wheels")
    with Recorder(path, ROBOT) as rec:
        t0 = time.perf_counter()
        for data in payloads:
            rec.record_message(key, data)
        elapsed = time.perf_counter() - t0
    return count / elapsed, open_log(path).counts[key]


def _report(name: str, rtts: list[float]) -> None:
    us = [t * 1e6 for t in rtts]
    print(f"  {name:<28} round trip p50 {percentile(us, 0.5):7.1f} µs  "
          f"p99 {percentile(us, 0.99):7.1f} µs   one way (rtt/2) p50 "
          f"{percentile(us, 0.5) / 2:6.1f} µs  p99 {percentile(us, 0.99) / 2:6.1f} µs  "
          f"(mean {statistics.fmean(us):.1f} µs, n={len(us)})")


def main() -> None:
    """Run every benchmark and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="round trips per transport")
    parser.add_argument("--messages", type=int, default=50000, help="recorder flood size")
    args = parser.parse_args()
    print(f"command latency, {len(_command(0))}-byte WheelCommand, {args.n} round trips, "
          f"{os.cpu_count()} CPUs")
    pipe = pipe_round_trips(args.n)
    tcp = zenoh_round_trips(B.Endpoint.tcp(), args.n)
    with tempfile.TemporaryDirectory(prefix="ehb") as d:
        unix = zenoh_round_trips(B.Endpoint.unix(B.unix_socket_path(d)), args.n)
    _report("multiprocessing.Pipe", pipe)
    _report("zenoh pub/sub tcp loopback", tcp)
    _report("zenoh pub/sub unix socket", unix)
    ratio = percentile(tcp, 0.5) / percentile(pipe, 0.5)
    print(f"  zenoh tcp / Pipe p50 ratio: {ratio:.1f}x")
    with tempfile.TemporaryDirectory() as d:
        rate, sent, in_file = recorder_over_bus(args.messages, Path(d))
        print(f"recorder over the bus: {rate:,.0f} msg/s sustained; sent {sent}, in file "
              f"{in_file}, dropped {sent - in_file}")
        rate_alone, in_file_alone = recorder_alone(args.messages, Path(d))
        print(f"recorder alone (decode + validate + write): {rate_alone:,.0f} msg/s; "
              f"{in_file_alone} of {args.messages} in file")


if __name__ == "__main__":
    main()
