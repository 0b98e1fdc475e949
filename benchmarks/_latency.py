"""The wheel-command latency harness the bus benchmarks share.

This process is the hub (as the supervisor is): it publishes a ``WheelCommand`` on ``cmd/wheels``
and a spawned client (the stand-in for the link node, :func:`epuck_hil.bus.echo_node`) sends the
same bytes back on ``echo/wheels``. One-way latency is reported as round trip / 2.

    with EchoHub(endpoint) as hub:
        rtts = hub.round_trips(2000)
    print(one_way_line("plain", rtts))
"""

from __future__ import annotations

import multiprocessing
import statistics
import threading
import time
from typing import Any

import zenoh

from epuck_hil import bus as B
from epuck_hil import messages as m

SPAWN = multiprocessing.get_context("spawn")
ROBOT = "bench"


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile (0 to 1) of ``values``, nearest rank."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def wheel_command(seq: int) -> bytes:
    """An encoded ``WheelCommand`` stamped now (the bytes every round trip sends)."""
    return m.encode(m.WheelCommand(t_ns=time.time_ns(), seq=seq, left=512.0, right=-512.0))


class EchoHub:
    """A hub session listening on ``endpoint`` (``config`` replaces its listen config, e.g. with
    credentials) and a spawned echo of ``cmd/wheels``, for a ``with`` block; :attr:`bus` is the
    hub's bus (for more traffic) and :attr:`locator` where other clients connect."""

    def __init__(self, endpoint: B.Endpoint, config: zenoh.Config | None = None,
                 robot: str = ROBOT) -> None:
        self.locator = endpoint.locator
        self.robot = robot
        self._config = config if config is not None else endpoint.listen_config()
        self._ready, self._stop = SPAWN.Event(), SPAWN.Event()
        # the echo connects with Endpoint.connect_config(), which finds a credentials file
        self._echo = SPAWN.Process(target=B.echo_node, args=(self.locator, robot, "cmd/wheels",
                                                             "echo/wheels", self._ready,
                                                             self._stop), daemon=True)
        self._got = threading.Event()

    def __enter__(self) -> EchoHub:
        self.bus = B.Bus.open(self._config, self.robot, source="hub")
        try:
            self._echo.start()
            self.bus.subscribe("echo/wheels", lambda _k, _d: self._got.set())
            self._pub = self.bus.publisher("cmd/wheels")
            if not self._ready.wait(30) or not B.wait_for_subscriber(self._pub, 10):
                raise RuntimeError("the echo process did not come up (refused?)")
        except BaseException:
            self.__exit__()
            raise
        return self

    def round_trips(self, n: int, warmup: int = 200, period_s: float = 0.0) -> list[float]:
        """Round-trip times (s) of ``n`` commands after ``warmup`` more, one every ``period_s``
        (0: back to back)."""
        times: list[float] = []
        for i in range(warmup + n):
            data = wheel_command(i)
            self._got.clear()
            t0 = time.perf_counter()
            self._pub.put(data)
            if not self._got.wait(5):
                raise RuntimeError(f"echo {i} lost")
            if i >= warmup:
                times.append(time.perf_counter() - t0)
            if period_s:
                time.sleep(period_s)
        return times

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._echo.pid is not None:
            self._echo.join(10)
            if self._echo.is_alive():
                self._echo.kill()
        self.bus.close()


def one_way(rtts: list[float]) -> tuple[float, float]:
    """(p50, p99) one-way latency in µs of round-trip times in seconds."""
    us = [t / 2 * 1e6 for t in rtts]
    return percentile(us, 0.5), percentile(us, 0.99)


def one_way_line(name: str, rtts: list[float], width: int = 24) -> str:
    """One report line: one-way p50, p99 and mean (µs) and the count."""
    p50, p99 = one_way(rtts)
    mean = statistics.fmean(rtts) / 2 * 1e6
    return (f"  {name:<{width}} one way p50 {p50:7.1f} µs  p99 {p99:7.1f} µs  "
            f"mean {mean:7.1f} µs  (n={len(rtts)})")


def ratio_line(name: str, rtts: list[float], base: list[float]) -> str:
    """``name / base`` ratios of the one-way p50 and p99."""
    (p50, p99), (b50, b99) = one_way(rtts), one_way(base)
    return f"  ratio {name}: p50 {p50 / b50:.3f}  p99 {p99 / b99:.3f}"


def spawn(target: Any, *args: Any) -> Any:
    """A daemon process of ``target(*args)`` in the spawn context (not started)."""
    return SPAWN.Process(target=target, args=args, daemon=True)
