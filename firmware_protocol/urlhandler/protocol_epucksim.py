"""pyserial URL handler ``epucksim://[NAME]?dialect=epuck2&latency_ms=20&drop=0.05&seed=3…``.

Serves a :class:`~firmware_protocol.simulator.SimulatedEpuck` on ``time.monotonic``. Query
parameters: ``dialect``, ``seed`` and every :class:`~firmware_protocol.sim_options.SimOptions`
field.
An optional NAME (``epucksim://robot1?…``) shares one simulated robot between every port opened
with that name in this process, so a link that closes and reopens its port finds the same robot.
A read waits on a condition until the simulator's next delivery time (or a write from another
thread), like an OS serial buffer. Imports stay light: pyserial reports any ImportError here as
"protocol not known".
"""

from __future__ import annotations

import threading
import time
import urllib.parse
import weakref
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from firmware_protocol.sim_options import parse_sim_query
from firmware_protocol.simulator import SimulatedEpuck

_IDLE_WAIT_S = 0.05
"""Longest wait while nothing is pending (to notice a close or a scheduled link loss)."""

_NAMED: weakref.WeakValueDictionary[str, SimulatedEpuck] = weakref.WeakValueDictionary()
_NAMED_LOCK = threading.Lock()
_CONDITIONS: weakref.WeakKeyDictionary[SimulatedEpuck, threading.Condition] = (
    weakref.WeakKeyDictionary()
)


def _condition_for(simulator: SimulatedEpuck) -> threading.Condition:
    """The one lock (with its condition) of a simulator, shared by every port on it."""
    with _NAMED_LOCK:
        condition = _CONDITIONS.get(simulator)
        if condition is None:
            condition = threading.Condition()
            _CONDITIONS[simulator] = condition
        return condition


class Serial(SerialBase):
    """A pyserial port whose far end is a simulated e-puck."""

    BAUDRATES = (9600, 19200, 38400, 57600, 115200, 230400)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.simulator: SimulatedEpuck | None = None
        self._condition = threading.Condition()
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
        self._condition = _condition_for(self.simulator)
        with self._condition:
            if not self.simulator.connected:
                raise SerialException(
                    f"could not open port {self._port}: simulated e-puck link is down"
                )
        self.is_open = True

    def close(self) -> None:
        """Close the port (the simulated robot keeps running, as a real one does)."""
        self.is_open = False
        with self._condition:
            self._condition.notify_all()  # a read waiting in another thread returns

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
        with self._condition:
            waiting, connected = sim.poll()
            if not waiting and not connected:  # (bytes waiting imply a link that is up)
                raise self._gone()
            return waiting

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, waiting at most ``timeout`` seconds (None = forever).

        Returns as soon as ``size`` bytes have arrived. Between looks it waits until the
        simulator's next delivery time of the awaited bytes (or until a write wakes it). Raises
        SerialException while the simulated link is down (a link loss drops the bytes in flight).
        """
        sim = self._sim()
        if size <= 0:
            return b""
        timeout = self._timeout
        deadline = None if timeout is None else time.monotonic() + timeout
        buffer = bytearray()
        with self._condition:
            while self.is_open:
                data = sim.read(size - len(buffer))
                if not data and not buffer and not sim.connected:
                    raise self._gone()
                buffer += data
                if len(buffer) >= size:
                    break
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                due, _ = sim.wait_target(size - len(buffer))
                until = now + _IDLE_WAIT_S if due is None else min(due, now + _IDLE_WAIT_S)
                if deadline is not None:
                    until = min(until, deadline)
                self._condition.wait(max(0.0, until - now))
        return bytes(buffer)

    def write(self, data: bytes) -> int:  # type: ignore[override]
        """Send bytes to the simulated robot."""
        sim = self._sim()
        payload = bytes(memoryview(data))
        with self._condition:
            # write first, so the bytes go on the wire now; the simulator drops them while the
            # link is down, and then this raises as a write to a vanished device does
            written = sim.write(payload)
            self._condition.notify_all()
            if not sim.connected:
                raise self._gone()
            return written

    def flush(self) -> None:
        """Nothing is buffered on the host side."""

    def reset_input_buffer(self) -> None:
        """Discard the reply bytes waiting to be read."""
        sim = self._sim()
        with self._condition:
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
