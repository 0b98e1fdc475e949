"""pyserial URL handler ``epucksim://[NAME]?dialect=epuck2&latency_ms=20&drop=0.05&seed=3…``.

Serves a :class:`~firmware_protocol.simulator.SimulatedEpuck` on ``time.monotonic``. Query
parameters: ``dialect``, ``seed`` and every :class:`~firmware_protocol.simulator.SimOptions` field.
An optional NAME (``epucksim://robot1?…``) shares one simulated robot between every port opened
with that name in this process, so a link that closes and reopens its port finds the same robot.
Imports stay light: pyserial reports any ImportError here as "protocol not known".
"""

from __future__ import annotations

import threading
import time
import urllib.parse
import weakref
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from firmware_protocol.simulator import SimulatedEpuck, parse_sim_query

_IDLE_POLL_S = 0.05
"""Longest sleep while nothing is pending (to notice close/disconnect)."""

_NAMED: weakref.WeakValueDictionary[str, SimulatedEpuck] = weakref.WeakValueDictionary()
_NAMED_LOCK = threading.Lock()
_SIM_LOCKS: weakref.WeakKeyDictionary[SimulatedEpuck, threading.Lock] = weakref.WeakKeyDictionary()


def _lock_for(simulator: SimulatedEpuck) -> threading.Lock:
    with _NAMED_LOCK:
        lock = _SIM_LOCKS.get(simulator)
        if lock is None:
            lock = threading.Lock()
            _SIM_LOCKS[simulator] = lock
        return lock


class Serial(SerialBase):
    """A pyserial port whose far end is a simulated e-puck."""

    BAUDRATES = (9600, 19200, 38400, 57600, 115200, 230400)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.simulator: SimulatedEpuck | None = None
        self._lock = threading.Lock()
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Create (or attach to) the simulated robot described by the URL."""
        if self.is_open:  # type: ignore[has-type]
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.simulator is None:
            self.simulator = self._simulator_from_url(self._port)
        self._lock = _lock_for(self.simulator)
        with self._lock:
            if not self.simulator.connected:
                raise SerialException(
                    f"could not open port {self._port}: simulated e-puck link is down"
                )
        self.is_open = True

    def close(self) -> None:
        """Close the port (the simulated robot keeps running, as a real one does)."""
        self.is_open = False

    @staticmethod
    def _simulator_from_url(url: str) -> SimulatedEpuck:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "epucksim":
            raise SerialException(
                f"expected a URL of the form epucksim://[NAME][?option=value&…], not {url!r}"
            )
        try:
            config = parse_sim_query(parts.query)
        except ValueError as err:
            raise SerialException(f"{url}: {err}") from err
        name = parts.netloc + parts.path.strip("/")

        def create() -> SimulatedEpuck:
            return SimulatedEpuck(
                config.dialect, clock=time.monotonic, seed=config.seed, options=config.options
            )

        try:
            if not name:
                return create()
            with _NAMED_LOCK:
                simulator = _NAMED.get(name)
                if simulator is None:
                    simulator = create()
                    _NAMED[name] = simulator
                return simulator
        except ValueError as err:
            raise SerialException(f"{url}: {err}") from err

    def _reconfigure_port(self) -> None:
        """Nothing to configure: the simulator's own byte time models the baud rate."""

    # ------------------------------------------------------------------ I/O

    def _sim(self) -> SimulatedEpuck:
        if not self.is_open or self.simulator is None:
            raise PortNotOpenError()
        return self.simulator

    def _gone(self) -> SerialException:
        return SerialException(f"{self._port}: device disconnected (simulated link loss)")

    @property
    def in_waiting(self) -> int:
        """Reply bytes readable now."""
        sim = self._sim()
        with self._lock:
            if not sim.connected:
                raise self._gone()
            return sim.in_waiting

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, waiting at most ``timeout`` seconds (None = forever)."""
        sim = self._sim()
        timeout = self._timeout
        deadline = None if timeout is None else time.monotonic() + timeout
        data = bytearray()
        while len(data) < size:
            with self._lock:
                if not sim.connected:
                    raise self._gone()
                data += sim.read(size - len(data))
                wake = sim.delivery_time(size - len(data))  # one wake-up for what we wait for
            if len(data) >= size or not self.is_open:
                break
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            until = now + _IDLE_POLL_S if wake is None else max(wake, now)
            if deadline is not None:
                until = min(until, deadline)
            delay = until - now
            if delay > 0:
                time.sleep(delay)
        return bytes(data)

    def write(self, data: bytes) -> int:  # type: ignore[override]
        """Send bytes to the simulated robot."""
        sim = self._sim()
        payload = bytes(memoryview(data))
        with self._lock:
            if not sim.connected:
                raise self._gone()
            return sim.write(payload)

    def flush(self) -> None:
        """Nothing is buffered on the host side."""

    def reset_input_buffer(self) -> None:
        """Discard the reply bytes waiting to be read."""
        sim = self._sim()
        with self._lock:
            sim.reset_input_buffer()

    def reset_output_buffer(self) -> None:
        """Nothing is buffered on the host side; bytes already written are in flight."""
        self._sim()

    @property
    def out_waiting(self) -> int:
        """Nothing is ever waiting on the host side."""
        self._sim()
        return 0

    def _update_break_state(self) -> None:
        """Break is not modelled."""

    def _update_rts_state(self) -> None:
        """RTS is not modelled."""

    def _update_dtr_state(self) -> None:
        """DTR is not modelled."""

    @property
    def cts(self) -> bool:
        """Always clear to send."""
        return True

    @property
    def dsr(self) -> bool:
        """Always ready."""
        return True

    @property
    def ri(self) -> bool:
        """Never ringing."""
        return False

    @property
    def cd(self) -> bool:
        """Carrier present while the simulated link is up."""
        return bool(self.simulator is not None and self.simulator.connected)
