"""Link throughput against the simulated e-puck at 115200 baud and zero latency vs the wire limit.

The wire limit of a transaction is the time its bytes (request + reply) take at 115200 8N1:
bytes × 10 / 115200 s (target: the link reaches ≥ 90 % of it). For reference the "port floor" is
a bare write + exact-length read loop on the same ``epucksim://`` port with no link at all: what
the URL handler itself allows (floor/wire: where the machine's load holds that below 90 %, no
link can meet the target); link/floor is the share the link keeps of it, the two measured
alternately so that both see the same load. Each figure is the best of ``--repeat`` runs; the
ratio's median over those runs is printed too (a shared machine's load mostly makes runs slower,
so best-of is the closer estimate, the median the steadier one).
Run: ``.venv/bin/python benchmarks/bench_link.py [--transactions N]``.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from collections.abc import Callable, Sequence

import serial

import firmware_protocol  # noqa: F401  (registers epucksim://)
from firmware_protocol.constants import BAUD
from firmware_protocol.link import EpuckLink, Transaction

URL = "epucksim://?dialect={dialect}&baud=115200&latency_ms=0&jitter_ms=0&sensor_noise=0"


def measure(
    link: EpuckLink, operation: Callable[[], object], transactions: int
) -> tuple[float, float]:
    """Run ``operation`` ``transactions`` times; return (tx/s, wire-limit tx/s)."""
    sent, received = link.stats.bytes_sent, link.stats.bytes_received
    start = time.perf_counter()
    for _ in range(transactions):
        operation()
    elapsed = time.perf_counter() - start
    wire_bytes = link.stats.bytes_sent - sent + link.stats.bytes_received - received
    wire_s = wire_bytes * 10.0 / BAUD
    return transactions / elapsed, transactions / wire_s


def port_floor(url: str, tx: bytes, reply_len: int, transactions: int) -> float:
    """Transactions/s of a bare write + read(reply_len) loop on a fresh port (no link)."""
    port = serial.serial_for_url(url, timeout=0.5)
    try:
        port.write(b"V\r")  # an ASCII command, never a bare \r, before binary (§5.1)
        time.sleep(0.02)
        port.reset_input_buffer()
        start = time.perf_counter()
        for _ in range(transactions):
            port.write(tx)
            if len(port.read(reply_len)) != reply_len:
                raise RuntimeError(f"short reply to {tx!r}")
        return transactions / (time.perf_counter() - start)
    finally:
        port.close()


def _load() -> str:
    """The 1/5/15-minute load averages: timings on a shared machine depend on them."""
    try:
        one, five, fifteen = os.getloadavg()
    except OSError:
        return "load unknown"
    return f"load {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def main(argv: Sequence[str] | None = None) -> int:
    """Print transactions per second, the wire limit and the ratio for each operation."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transactions", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=3, help="best of N runs (noise from load)")
    args = parser.parse_args(argv)
    print(
        f"EpuckLink vs epucksim:// at {BAUD} baud, zero latency, "
        f"{args.transactions} transactions, best of {args.repeat}; {_load()}"
    )
    header = f"{'dialect':8} {'operation':18} {'tx/s':>7} {'wire tx/s':>9} {'ratio':>6}"
    print(header + f" {'median':>6} {'port floor':>10} {'floor/wire':>10} {'link/floor':>10}")
    worst = worst_median = worst_floor = 1.0
    for dialect in ("epuck1", "epuck2"):
        url = URL.format(dialect=dialect)
        for binary in (False, True):
            records: list[Transaction] = []
            with EpuckLink(url, binary_steps=binary, drain_s=0.05) as link:
                link.on_transaction = records.append
                cases: list[tuple[str, Callable[[], object]]] = [
                    ("read_steps -Q" if binary else "read_steps Q", link.read_steps)
                ]
                if not binary:
                    cases += [
                        ("set_speeds D", functools.partial(link.set_speeds, 0, 0)),
                        ("read_proximity N", link.read_proximity),
                    ]
                for name, operation in cases:
                    operation()  # warm up, and one exchange to size the floor loop
                    sample = records[-1]
                    runs, floors = [], []
                    for _ in range(args.repeat):  # alternated: both see the same load
                        runs.append(measure(link, operation, args.transactions))
                        floors.append(port_floor(url, sample.tx, len(sample.rx), args.transactions))
                    rate, wire_rate = max(runs)
                    median = statistics.median(r / w for r, w in runs)
                    floor = max(floors)
                    ratio = rate / wire_rate
                    worst = min(worst, ratio)
                    worst_median = min(worst_median, median)
                    worst_floor = min(worst_floor, floor / wire_rate)
                    print(
                        f"{dialect:8} {name:18} {rate:7.0f} {wire_rate:9.0f} {ratio:6.1%}"
                        f" {median:6.1%} {floor:10.0f} {floor / wire_rate:10.1%}"
                        f" {rate / floor:10.1%}"
                    )
                link.stop()
    print(f"worst ratio {worst:.1%} (target >= 90%), of the medians {worst_median:.1%}; {_load()}")
    print(
        f"the bare port loop alone reached {worst_floor:.1%} of the wire limit at worst: below 90 %"
        " no link can meet the target on this machine at this load"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
