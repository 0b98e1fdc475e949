"""The wheel-command latency harnesses the bus benchmarks share.

:class:`EchoHub`: this process is the hub (as the supervisor is): it publishes a ``WheelCommand``
on ``cmd/wheels`` and a spawned client (the stand-in for the link node,
:func:`epuck_hil.bus.echo_node`) sends the same bytes back on ``echo/wheels``. One-way latency is
reported as round trip / 2.

    with EchoHub(endpoint) as hub:
        rtts = hub.round_trips(2000)
    print(one_way_line("plain", rtts))

:class:`ControlLoop`: the wheel command on its real path. A spawned hub (the supervisor's
stand-in: a peer listening on loopback, with the viewer's watcher link, subscribed to every key as
its recorder is), a spawned link stand-in (a client of the hub publishing step counters at the
link's 20 Hz and echoing each wheel command), and this process as the learner (a client of the
hub answering each step-counter reading with a wheel command, as the path follower does). The
time is from the command's put to its echo: learner → hub → link → hub → learner.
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


LINK_PERIOD_S = 0.05
"""The link's control cycle (20 Hz): one step-counter reading, one wheel command."""


def hub_stand_in(locator: str, robot: str, watcher: B.WatcherLink | None, ready: Any,
                 stop: Any) -> None:
    """Spawn target: the supervisor's stand-in, the hub session listening on ``locator`` (and
    on ``watcher``'s link), subscribed to every key of ``robot`` as the recorder is."""
    with B.open_bus(B.Endpoint(locator).listen_config(None, watcher), robot,
                    source="hub") as bus:
        bus.subscribe("**", lambda _key, _data: None)
        ready.set()
        while not stop.wait(0.05):
            pass


def link_stand_in(locator: str, robot: str, period_s: float, ready: Any, stop: Any) -> None:
    """Spawn target: the link node's stand-in, a client of the hub: a step-counter reading on
    ``link/encoders`` every ``period_s``, each ``cmd/wheels`` sent back on ``echo/wheels``."""
    with B.open_bus(B.Endpoint(locator).client_config(), robot, source="link") as bus:
        echo = bus.publisher("echo/wheels")
        bus.subscribe("cmd/wheels", lambda _key, data: echo.put(data))
        encoders = bus.publisher("link/encoders")
        bus.declare_liveliness("link")
        ready.set()
        seq = 0
        while not stop.wait(period_s):
            encoders.put(m.encode(m.Encoders(t_ns=time.time_ns(), seq=seq, left=seq,
                                             right=-seq, raw_left=seq, raw_right=seq)))
            seq += 1


class ControlLoop:
    """The wheel command on its real path (see the module's docstring), for a ``with`` block:
    :attr:`locator` is the hub's endpoint, :attr:`watcher` its watcher link (None without)."""

    def __init__(self, watcher: bool = True, robot: str = ROBOT,
                 period_s: float = LINK_PERIOD_S) -> None:
        from epuck_hil.viz.viewer import watcher_link

        self.locator = B.Endpoint.tcp().locator
        self.robot = robot
        self.watcher = watcher_link(self.locator) if watcher else None
        self._stop = SPAWN.Event()
        self._hub_ready, self._link_ready = SPAWN.Event(), SPAWN.Event()
        self._hub = spawn(hub_stand_in, self.locator, robot, self.watcher, self._hub_ready,
                          self._stop)
        self._link = spawn(link_stand_in, self.locator, robot, period_s, self._link_ready,
                           self._stop)
        self._reading = threading.Event()
        self._echoed = threading.Event()

    def __enter__(self) -> ControlLoop:
        try:
            self._hub.start()
            if not self._hub_ready.wait(60):
                raise RuntimeError("the hub stand-in did not come up")
            self._link.start()
            if not self._link_ready.wait(60):
                raise RuntimeError("the link stand-in did not come up")
            self.bus = B.Bus.open(B.Endpoint(self.locator).client_config(), self.robot,
                                  source="learner")
            self.bus.subscribe("link/encoders", lambda _k, _d: self._reading.set())
            self.bus.subscribe("echo/wheels", lambda _k, _d: self._echoed.set())
            self._pub = self.bus.publisher("cmd/wheels")
            if not B.wait_for_subscriber(self._pub, 10):
                raise RuntimeError("the link stand-in does not subscribe to cmd/wheels")
        except BaseException:
            self.__exit__()
            raise
        return self

    def round_trips(self, n: int, warmup: int = 20) -> list[float]:
        """Times (s) from a wheel command's put to its echo, one command per step-counter
        reading, ``n`` after ``warmup`` more."""
        times: list[float] = []
        for i in range(warmup + n):
            self._reading.clear()
            if not self._reading.wait(5):
                raise RuntimeError("no step-counter reading for 5 s")
            data = wheel_command(i)
            self._echoed.clear()
            t0 = time.perf_counter()
            self._pub.put(data)
            if not self._echoed.wait(5):
                raise RuntimeError(f"echo {i} lost")
            if i >= warmup:
                times.append(time.perf_counter() - t0)
        return times

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        bus = getattr(self, "bus", None)
        if bus is not None:
            bus.close()
        for proc in (self._link, self._hub):
            if proc.pid is not None:
                proc.join(10)
                if proc.is_alive():
                    proc.kill()
