"""pyserial URL handler ``epucksim://[NAME]?dialect=epuck2&latency_ms=20&drop=0.05&seed=3…``.

Serves a :class:`~firmware_protocol.simulator.SimulatedEpuck` on ``time.monotonic``. Query
parameters: ``dialect``, ``seed`` and every :class:`~firmware_protocol.simulator.SimOptions` field.
An optional NAME (``epucksim://robot1?…``) shares one simulated robot between every port opened
with that name in this process, so a link that closes and reopens its port finds the same robot.
Imports stay light: pyserial reports any ImportError here as "protocol not known".
"""

from __future__ import annotations

import os
import sys
import threading
import time
import urllib.parse
import weakref
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from firmware_protocol.simulator import SimulatedEpuck, parse_sim_query

_IDLE_POLL_S = 0.05
"""Longest sleep while nothing is pending (to notice close/disconnect)."""
_OVERSHOOT_START_S = 50e-6
"""First guess of how late a sleep wakes up."""
_OVERSHOOT_QUANTILE = 0.8
"""The spin margin tracks this quantile of the overshoot. Not higher: on a loaded machine a
tenth or more of all wake-ups come milliseconds late (the CPU is taken), which no margin can
absorb, and a margin chasing them would only burn CPU in spins."""
_OVERSHOOT_STEP_S = 5e-6
"""Step of the quantile tracker: up by ``q·step`` after a later wake, down by ``(1−q)·step``."""
_SPIN_EXTRA_S = 15e-6
"""Spin this much on top of the expected overshoot."""
_WARM_MAX_S = 1e-3
"""Longest extra spin before a due byte while the CPU is ours (see ``Serial._wait_until``)."""
_WARM_STEP_S = 10e-6
"""The warm spin grows by this per precise sleep that ends on time; a late one resets it."""
_LATE_WAKE_S = 150e-6
"""A sleep that ends this much later than asked: the CPU was busy with others when it ended."""
_CONTENTION_EVERY = 16
"""Look at the machine's run queue (``/proc/loadavg``) every this many precise waits."""
_SPIN_MAX_S = 1.3e-3
"""Never spin longer than this per wait (bounds CPU and GIL use)."""
_PROCESS_LEAD_S = 150e-6
"""While no reply byte is queued, wake (precisely) this long before the awaited bytes can be due
at the earliest (:meth:`SimulatedEpuck.wake_time`), not when the firmware may start writing:
the reply is then queued (the firmware's steps run with their true times, which takes some
Python) and a short spin for its bytes follows. A sleep until the firmware may write, as before,
often woke after the whole of a short reply was due (a late wake-up on a VM)."""
_FINE_SLACK_NS = 1000
"""Linux timer slack (ns) of the calling thread during a precise wait's sleep (default 50 µs)."""
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30

_NAMED: weakref.WeakValueDictionary[str, SimulatedEpuck] = weakref.WeakValueDictionary()
_NAMED_LOCK = threading.Lock()
_SIM_LOCKS: weakref.WeakKeyDictionary[SimulatedEpuck, threading.Lock] = weakref.WeakKeyDictionary()


class _TimerSlack:
    """Lowers the calling thread's Linux timer slack around one sleep, then restores it.

    With the default 50 µs slack a sleep ends 50–70 µs late, most of a byte time at 115200 baud;
    with 1 µs it ends ~10 µs late, so a precise wait needs only a short spin (little CPU, which
    matters on a loaded machine: a process that spins loses the scheduler's favour). A no-op
    where ``prctl`` is unavailable (not Linux, no libc): the spin margin then widens by itself.
    """

    def __init__(self) -> None:
        self._resolved = False
        self._prctl_fn: Any = None

    @property
    def _prctl(self) -> Any:
        """libc ``prctl`` if it can read the timer slack, else None (looked up once, lazily)."""
        if not self._resolved:
            self._resolved = True
            if sys.platform.startswith("linux"):
                try:
                    import ctypes

                    prctl = ctypes.CDLL(None, use_errno=True).prctl
                    prctl.restype = ctypes.c_int
                    prctl.argtypes = [ctypes.c_int] + [ctypes.c_ulong] * 4
                    if prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0) > 0:
                        self._prctl_fn = prctl
                except (ImportError, OSError, AttributeError):
                    self._prctl_fn = None
        return self._prctl_fn

    def sleep(self, seconds: float) -> None:
        """``time.sleep(seconds)`` with the fine timer slack."""
        prctl = self._prctl
        if prctl is None:
            time.sleep(seconds)
            return
        old = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        prctl(_PR_SET_TIMERSLACK, _FINE_SLACK_NS, 0, 0, 0)
        try:
            time.sleep(seconds)
        finally:
            if old > 0:
                prctl(_PR_SET_TIMERSLACK, old, 0, 0, 0)


_FINE_SLEEP = _TimerSlack()


def _cpu_contended() -> bool | None:
    """True if more threads are runnable right now than there are CPUs (Linux); None: unknown."""
    try:
        with open("/proc/loadavg", "rb") as stat:
            runnable = int(stat.read().split()[3].split(b"/")[0])
    except (OSError, ValueError, IndexError):
        return None
    return runnable > (os.cpu_count() or 1)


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
        self._overshoot = _OVERSHOOT_START_S
        self._warm = 0.0
        self._waits = 0
        self._roomy = False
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
            waiting, connected = sim.poll()
            if not waiting and not connected:  # (bytes waiting imply a link that is up)
                raise self._gone()
            return waiting

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, waiting at most ``timeout`` seconds (None = forever).

        Like an OS serial buffer: returns as soon as ``size`` bytes have arrived, with everything
        that has arrived by then in one call. The wait for queued reply bytes ends when the awaited
        byte is due (sleep to just before, then spin), not a scheduler tick later; while none is
        queued, the wait ends a little before the awaited bytes can be due at the earliest (the
        firmware's reply is then queued, with the times it has on the wire). Raises
        SerialException while the simulated link is down (nothing is readable then: a link loss
        drops the bytes in flight).
        """
        sim = self._sim()
        if size <= 0:
            return b""
        timeout = self._timeout
        lock = self._lock
        with lock:
            data = sim.read(size)
            if not data and not sim.connected:
                raise self._gone()
            if len(data) >= size or timeout == 0:
                return data
            wake, _ = sim.wake_time(size - len(data), _PROCESS_LEAD_S)
        deadline = None if timeout is None else time.monotonic() + timeout
        buffer = bytearray(data)
        while True:
            if not self.is_open:
                break
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            until = now + _IDLE_POLL_S if wake is None else wake
            # a precise wait for a due byte, and also, a lead before the awaited bytes can be
            # due, for the firmware's reply (the firmware writes by then, or it is not for this
            # read): a sleep that wakes late there would make the reply late too
            precise = wake is not None
            if deadline is not None and until > deadline:
                until, precise = deadline, False
            if until > now:
                self._wait_until(until, precise=precise)
            with lock:
                data = sim.read(size - len(buffer))
                if not data and not sim.connected:
                    raise self._gone()
                if not buffer and len(data) >= size:
                    return data  # the usual case: all of it in one go
                buffer += data
                if len(buffer) >= size:
                    break
                wake, _ = sim.wake_time(size - len(buffer), _PROCESS_LEAD_S)
        return bytes(buffer)

    def _wait_until(self, until: float, *, precise: bool) -> None:
        """Wait until ``until`` (monotonic). ``precise``: end within microseconds of it.

        A plain ``time.sleep`` wakes tens of microseconds late (timer slack, scheduling),
        comparable to one byte time at 115200 baud. A precise wait (for a reply byte due then)
        sleeps with a fine timer slack until a margin before and spins the rest. The margin is
        the overshoot those sleeps show, plus a "warm" spin: a thread that has just slept runs
        its next Python several times slower (on a VM the idle core's caches go to others), and
        that is exactly when the host handles the reply and sends the next request. The warm
        spin grows slowly while sleeps end on time, and drops to 0 after one ends late or while
        more threads are runnable than there are CPUs: there spinning would take CPU from the
        others and, once past its fair share, get the spinning thread woken late. A wait
        shorter than the margin is spun too: a sleep would overshoot it anyway.
        """
        remaining = until - time.monotonic()
        if remaining <= 0:
            return
        margin = self._overshoot + _SPIN_EXTRA_S
        if precise:
            self._waits += 1
            if self._waits % _CONTENTION_EVERY == 1:
                # others want the CPUs (or unknown): no spinning for warmth until that changes
                self._roomy = _cpu_contended() is False
                if not self._roomy:
                    self._warm = 0.0
            margin = min(_SPIN_MAX_S, margin + self._warm)
        if remaining > margin:
            asked = remaining - margin if precise else remaining
            start = time.monotonic()
            if precise:
                _FINE_SLEEP.sleep(asked)
            else:
                time.sleep(asked)
            late = time.monotonic() - start - asked
            if late > _LATE_WAKE_S:
                self._warm = 0.0
            elif precise and self._roomy:
                self._warm = min(_WARM_MAX_S, self._warm + _WARM_STEP_S)
            if not precise:
                return
            # track a high quantile of the overshoot: a loaded machine widens the margin
            if late > self._overshoot:
                self._overshoot += _OVERSHOOT_QUANTILE * _OVERSHOOT_STEP_S
            else:
                self._overshoot = max(
                    0.0, self._overshoot - (1.0 - _OVERSHOOT_QUANTILE) * _OVERSHOOT_STEP_S
                )
        while time.monotonic() < until:
            pass

    def write(self, data: bytes) -> int:  # type: ignore[override]
        """Send bytes to the simulated robot."""
        sim = self._sim()
        payload = bytes(memoryview(data))
        with self._lock:
            # write first, so the bytes go on the wire now; the simulator drops them while the
            # link is down, and then this raises as a write to a vanished device does
            written = sim.write(payload)
            if not sim.connected:
                raise self._gone()
            return written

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
