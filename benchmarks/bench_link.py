"""Link benchmark at what a real link sees: Bluetooth-like latency, jitter and loss, both dialects.

For each round trip R (10, 20, 40 ms: one-way latency R/4 plus a uniform jitter of up to R/2,
so round trips spread over R ± 50 %) with 1 % of the replies lost, on ``epucksim://`` at 115200
baud:

* **cycles/s**: ``drive_and_read`` back to back (one ``−D l r −Q`` packet per control cycle, the
  speeds changing every cycle) against the limit of one round trip per cycle, 1/R
  (target ≥ 90 % at 20 and 40 ms); the wire time of the packet and its reply is part of what
  the link spends, not of the limit.
* **command latency**: the link node (``epuck_hil.nodes.link.LinkNode`` in this process on a
  small in-memory stand-in for the bus, cycling back to back) gets a ``cmd/wheels`` every
  10 ms; the latency of a command is the time from its delivery to the node to the start of
  the first write that carries it or a newer one (the node applies the newest command only):
  p50, p99; target p99 ≤ one cycle (the mean time between the control cycle's writes). Twice:
  the node as it is (a command waits for the round trip in flight, under jitter up to 1.5 R,
  and for the retry of a lost reply), and with ``EpuckLink.drive_now`` called from its
  command handler (:class:`DrivingNode`: the speeds go out at once as a ``−D l r`` packet).
  Measured after ``WARM_UP_S`` of commands (the start from standstill is a cycle's business).

The same on zero latency (and no loss) against the wire limit (bytes × 10 / 115200 s), for
reference (no target). The link sends a D every cycle here (``power_save="off"``): its default
on an e-puck1 sends one at most 10 times a second below 601 steps/s (the motors' power save),
which caps a slow wheel command's latency at 100 ms by design. Figures depend on the machine's
load: it is printed with them.
Run: ``.venv/bin/python benchmarks/bench_link.py [--seconds S]``.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import os
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import firmware_protocol  # noqa: F401  (registers epucksim://)
from epuck_hil.messages import WheelCommand
from epuck_hil.nodes.link import LinkNode, LinkNodeConfig
from firmware_protocol.codec import decode_drive_command
from firmware_protocol.constants import BAUD
from firmware_protocol.errors import LinkError
from firmware_protocol.link import EpuckLink, Transaction

ROUND_TRIPS_MS = (10.0, 20.0, 40.0)
LOSS = 0.01
PACKET_BYTES = 7 + 4
"""``−D l r −Q 0x00`` and its 4-byte reply."""
WARM_UP_S = 0.3
"""Commands before the latency is measured: the robot starts from standstill through the
control cycle (``drive_now`` moves only a moving robot), by design."""


def sim_url(dialect: str, rtt_ms: float, loss: float, seed: int) -> str:
    """``epucksim://`` with round trips of ``rtt_ms`` ± 50 % and ``loss`` of the replies lost
    (a robot of its own: named after its settings)."""
    name = f"bench-{dialect}-{rtt_ms:g}-{seed}"
    return (f"epucksim://{name}?dialect={dialect}&baud={BAUD}&latency_ms={rtt_ms / 4:g}"
            f"&jitter_ms={rtt_ms / 2:g}&drop={loss:g}&seed={seed}&sensor_noise=0")


def speeds(i: int) -> tuple[int, int]:
    """A new speed pair every cycle (the path follower's)."""
    return 300 + (i * 37) % 400, 700 - (i * 53) % 400


def cycles_per_second(url: str, seconds: float) -> tuple[float, dict[str, int]]:
    """``drive_and_read`` back to back for ``seconds``: cycles/s and the link's fault counters."""
    with EpuckLink(url, power_save="off") as link:
        for i in range(20):  # warm up: the adaptive deadline needs its samples
            link.drive_and_read(*speeds(i))
        base = (link.stats.timeouts, link.stats.retries, link.stats.rejected_replies)
        count = 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            link.drive_and_read(*speeds(count))
            count += 1
        elapsed = time.perf_counter() - start
        faults = {"timeouts": link.stats.timeouts - base[0],
                  "retries": link.stats.retries - base[1],
                  "rejected": link.stats.rejected_replies - base[2], "cycles": count}
        link.stop()
    return count / elapsed, faults


class _Bus:
    """The part of ``epuck_hil.bus.Bus`` the link node uses, in memory: it keeps the handlers."""

    def __init__(self) -> None:
        self.handlers: dict[str, Callable[[Any], None]] = {}
        self.published: dict[str, int] = {}
        self.malformed = 0

    def subscribe_typed(self, key: str, handler: Callable[[Any], None]) -> None:
        self.handlers[key] = handler

    def watch_liveliness(self, name: str, handler: Callable[[bool], None]) -> None:
        handler(True)  # the learner is there

    def declare_liveliness(self, name: str) -> None:
        pass

    def publish(self, key: str, message: object) -> None:
        self.published[key] = self.published.get(key, 0) + 1

    def publish_fault(self, kind: str, detail: str) -> None:
        self.published["fault"] = self.published.get("fault", 0) + 1


class DrivingNode(LinkNode):
    """The link node with a wheel command sent at once (``EpuckLink.drive_now``) from its
    command handler, while the control cycle goes on as before."""

    def _on_command(self, msg: WheelCommand) -> None:
        super()._on_command(msg)
        link = self.link
        if (link is not None and self._learner_alive and self._state == "connected"
                and math.isfinite(msg.left) and math.isfinite(msg.right)):
            with contextlib.suppress(LinkError):
                self.stats["drive_now" if link.drive_now(msg.left, msg.right)
                           else "drive_now_refused"] += 1


def command_latency(url: str, seconds: float, node_class: type[LinkNode] = LinkNode
                    ) -> tuple[float, float, float, int, dict[str, int]]:
    """The link node under a ``cmd/wheels`` every 10 ms: latency p50, p99 (ms) from a command's
    delivery to the start of the first write that carries it or a newer command (the node
    applies the newest only), the mean cycle time (ms), and how many commands were measured."""
    bus = _Bus()
    seq_of: dict[tuple[int, int], int] = {}
    deliveries: list[tuple[int, int]] = []  # (delivery ns, seq)
    writes: list[tuple[int, int]] = []  # (write ns, seq of the command it carries)
    cycles: list[int] = []  # the control cycle's writes (ns)

    def on_wire(record: Transaction) -> None:
        commanded = decode_drive_command(record.tx)
        if commanded is not None and commanded in seq_of:
            writes.append((record.t_ns, seq_of[commanded]))
            if record.command != "drive":
                cycles.append(record.t_ns)

    def factory(link_url: str, **kwargs: Any) -> EpuckLink:
        node_hook = kwargs.pop("on_transaction")

        def both(record: Transaction) -> None:
            on_wire(record)
            node_hook(record)

        return EpuckLink(link_url, on_transaction=both, power_save="off", **kwargs)

    config = LinkNodeConfig(port=url, rate_hz=1000.0, record_wire=False)  # cycles back to back
    node = node_class(config, bus, link_factory=factory)  # type: ignore[arg-type]
    runner = threading.Thread(target=node.run)
    runner.start()
    while "cmd/wheels" not in bus.handlers or node.link is None or not node.link.is_open:
        time.sleep(0.01)
    time.sleep(0.5)
    start = time.monotonic()
    end = start + WARM_UP_S + seconds
    seq = 0
    while time.monotonic() < end:
        left, right = speeds(seq)
        seq_of[(left, right)] = seq
        if time.monotonic() >= start + WARM_UP_S:  # (the start from standstill is not counted)
            deliveries.append((time.time_ns(), seq))
        bus.handlers["cmd/wheels"](WheelCommand(t_ns=time.time_ns(), seq=seq, left=left,
                                                right=right))
        seq += 1
        time.sleep(0.01)
    stats = node.link.stats if node.link is not None else None
    faults = {name: getattr(stats, name, 0) for name in ("timeouts", "rejected_replies",
                                                          "resyncs", "reconnects")}
    faults.update({k: v for k, v in node.stats.items() if k.startswith("drive_now")})
    node.stop_event.set()
    runner.join(timeout=10)
    latencies: list[float] = []
    index = 0
    for delivered, number in deliveries:
        while index < len(writes) and (writes[index][0] < delivered or writes[index][1] < number):
            index += 1
        if index < len(writes):
            latencies.append((writes[index][0] - delivered) / 1e6)
    writes.sort()
    starts = sorted(set(cycles))
    cycle_ms = statistics.mean(b - a for a, b in itertools.pairwise(starts)) / 1e6
    return (_percentile(latencies, 50), _percentile(latencies, 99), cycle_ms, len(latencies),
            faults)


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def _load() -> str:
    try:
        one, five, fifteen = os.getloadavg()
    except OSError:
        return "load unknown"
    return f"load {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def main(argv: Sequence[str] | None = None) -> int:
    """Print cycles/s against 1/RTT and the command latency, per round trip and dialect."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="per measurement")
    args = parser.parse_args(argv)
    wire_ms = PACKET_BYTES * 10.0 / BAUD * 1000.0
    print(f"EpuckLink on epucksim:// at {BAUD} baud, {LOSS:.0%} of replies lost, round trips "
          f"R ± 50 %; {args.seconds:g} s per figure; {_load()}")
    print(f"{'dialect':8} {'R ms':>5} {'cycles/s':>9} {'1/R':>6} {'ratio':>6}  latency p50/p99 "
          f"(ms), cycle (ms), p99/cycle: node as is | with drive_now;  faults")
    results = []
    for rtt_ms in ROUND_TRIPS_MS:
        for dialect in ("epuck1", "epuck2"):
            url = sim_url(dialect, rtt_ms, LOSS, seed=3)
            rate, faults = cycles_per_second(url, args.seconds)
            limit = 1000.0 / rtt_ms
            ratios = []
            cells = []
            for node_class in (LinkNode, DrivingNode):
                p50, p99, cycle_ms, _, node_faults = command_latency(
                    sim_url(dialect, rtt_ms, LOSS, seed=4), args.seconds, node_class)
                ratios.append(p99 / cycle_ms)
                cells.append(f"{p50:5.1f}/{p99:5.1f} {cycle_ms:5.1f} {p99 / cycle_ms:5.2f}")
                faults[node_class.__name__] = node_faults  # type: ignore[assignment]
            results.append((rtt_ms, rate / limit, ratios[1]))
            print(f"{dialect:8} {rtt_ms:5.0f} {rate:9.1f} {limit:6.1f} {rate / limit:6.1%}  "
                  f"{cells[0]} | {cells[1]};  {faults}")
    for dialect in ("epuck1", "epuck2"):  # reference: zero latency, no loss, vs the wire
        url = f"epucksim://?dialect={dialect}&baud={BAUD}&latency_ms=0&jitter_ms=0&sensor_noise=0"
        rate, faults = cycles_per_second(url, args.seconds)
        limit = 1000.0 / wire_ms
        print(f"{dialect:8} {0:5.0f} {rate:9.1f} {limit:6.1f} {rate / limit:6.1%}  "
              f"(reference: against the wire limit, {PACKET_BYTES} bytes = {wire_ms:.2f} ms)")
    met = all(ratio >= 0.9 for rtt, ratio, _ in results if rtt >= 20.0)
    latency_met = all(p99_ratio <= 1.0 for *_, p99_ratio in results)
    print(f"target >= 90 % of 1/R at 20 and 40 ms: {'met' if met else 'MISSED'}; "
          f"command latency p99 <= one cycle with drive_now: "
          f"{'met' if latency_met else 'MISSED'}; {_load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
