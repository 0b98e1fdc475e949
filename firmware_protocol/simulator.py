"""Simulated e-puck: firmware command loop, robot and Bluetooth-like wire, as a pure state machine.

Nothing here sleeps, spawns threads or reads the real time: every call first advances the
simulation to ``clock()`` (the injected clock), processing in time order the host bytes that have
reached the robot, the firmware's busy periods and the scheduled faults. The parser follows the
firmware's loop (``docs/protocol.md`` §2.2, §3) byte for byte, including its traps (the
CRLF-then-binary swallow, the ``sscanf`` that leaves values unchanged, binary replies only after
0x00, a binary payload cut short taking the next bytes, the e-puck1's 64-byte receive ring).
The e-puck1's wheels step on the firmware's agenda with its power-save cycle
(:mod:`firmware_protocol.sim_motors`). The robot keeps driving at its last speed when the host
goes silent.
"""

from __future__ import annotations

import itertools
import math
import random
import struct
from bisect import bisect_right
from collections import deque
from collections.abc import Callable, Generator, Iterator
from typing import Any

from firmware_protocol.constants import (
    BANNER,
    COMMAND_NOT_FOUND,
    DIALECTS,
    HELP_LINES,
    HW_VERSION_EPUCK1,
    HW_VERSION_EPUCK2,
    VERSION_ASERCOM_2,
    VERSION_ASERCOM_122,
    VERSION_BTCOM_20,
    VERSION_WEBOTS_153,
    DialectSpec,
)
from firmware_protocol.sim_motors import TICK_HZ, AgendaMotor
from firmware_protocol.sim_options import (
    FIRMWARES,
    TRANSPORTS,
    CircleObstacle,
    SimArena,
    SimConfig,
    SimOptions,
    parse_sim_query,
)

__all__ = [
    "FIRMWARES",
    "PROX_ANGLES_RAD",
    "TRANSPORTS",
    "CircleObstacle",
    "SimArena",
    "SimConfig",
    "SimEvent",
    "SimOptions",
    "SimulatedEpuck",
    "parse_sim_query",
]

PROX_ANGLES_RAD = (-0.3, -0.8, -1.57, -2.64, 2.64, 1.57, 0.8, 0.3)
"""Directions of the eight IR proximity sensors (0 = forward, counter-clockwise positive)."""

BODY_RADIUS_M = 0.035
"""Radius of the e-puck body, where the proximity sensors sit."""

SPEED_IR = 600
"""Wheel speed used by the TV-remote handler of every firmware."""

CAPTURE_S = 0.02
"""Time the camera needs to capture one frame before a binary −'I' reply can be sent."""

I2C_SCAN_S = 0.05
"""Time of the ASCII Z I2C scan."""

EPUCK2_ACTUATOR_SLEEP_S = 0.010
"""``Asercom2.c``: ``chThdSleepMilliseconds(10)`` after −0x09, −0x0F, −0x10, −0x11 over USB."""

WEBOTS_CAMERA_WIDTH, WEBOTS_CAMERA_HEIGHT = 52, 39
"""The Webots firmware's ``DEFAULT_WIDTH`` × ``DEFAULT_HEIGHT`` (its J limit and fallback)."""

EPUCK2_ONE_G = 768
"""``e_acc.c`` (e-puck2): 1 g of the IMU's 16-bit ±2 g reading, ``(v >> 4) - (v >> 6)``."""

APP_START_S = 0.05
"""e-puck1: time from the bootloader's exit to the banner (port, camera and accelerometer set-up
before ``run_asercom`` prints it); an estimate, not a measurement."""

EPUCK1_RX_RING = 64
"""``e_uart1_rx_char.s``: ``_U1RXBuf`` is 64 bytes, indexed by a received-byte count & 0x3f."""

EPUCK2_BT_QUEUE = 128
"""``halconf.h`` ``SERIAL_BUFFERS_SIZE``: the input queue of the UART to the ESP32."""

SimEvent = tuple[float, str, dict[str, Any]]
"""One ground-truth event: (clock time, kind, detail)."""

EVENT_LOG_MAX = 4096
"""Most ground-truth events kept in memory (~0.6 KiB each, so at most ~2.5 MiB: a test run or a
job needs a few hundred); beyond it the oldest half is dropped and counted in
``events_dropped`` (the pty server's events file keeps them all). At 20 000 the link node of a
serve-mode daemon grew 12 MB over 180 jobs before the cap was reached."""

_TERMINATORS = (0x0D, 0x0A)
_CAN_EMIT = bytes(1 if b in (0x00, 0x0A, 0x0D) or b >= 0x80 else 0 for b in range(256))
"""Bytes on whose arrival the firmware may write: the ends of ASCII lines and of binary
requests, and binary command bytes (``−U`` writes at once); any other byte only adds to a line
or a payload."""
_WHITESPACE = b" \t\n\v\f\r"


# --------------------------------------------------------------------------------------------
# Small helpers mirroring C behaviour
# --------------------------------------------------------------------------------------------


def _wrap(value: int, bits: int) -> int:
    """Two's complement wrap of an integer to ``bits`` bits (C ``int`` overflow)."""
    mask = (1 << bits) - 1
    value &= mask
    return value - (1 << bits) if value >> (bits - 1) else value


def c_sscanf_ints(data: bytes, pattern: str) -> list[int]:
    """The integers a C ``sscanf(data, pattern)`` assigns before its first matching failure.

    Only literal characters, whitespace and ``%d`` are supported (all the firmware uses). The data
    ends at its first NUL byte, as a C string does.
    """
    nul = data.find(0)
    if nul >= 0:
        data = data[:nul]
    out: list[int] = []
    i = j = 0
    n = len(data)
    while j < len(pattern):
        if pattern.startswith("%d", j):
            while i < n and data[i] in _WHITESPACE:
                i += 1
            start = i
            if i < n and data[i] in b"+-":
                i += 1
            digits = i
            while i < n and 0x30 <= data[i] <= 0x39:
                i += 1
            if i == digits:
                return out
            out.append(int(data[start:i]))
            j += 2
        elif pattern[j].isspace():
            while i < n and data[i] in _WHITESPACE:
                i += 1
            j += 1
        else:
            if i >= n or data[i] != ord(pattern[j]):
                return out
            i += 1
            j += 1
    return out


class _RxBuffer:
    """The firmware's receive buffer, each byte with its arrival time (size 0 = unlimited).

    ``overwrite``: the e-puck1's ring (``e_uart1_rx_char.s``): the interrupt stores byte n in
    slot ``n % size`` and the reader takes slot ``read % size`` while its count is behind, so
    past ``size`` unread bytes the newest overwrite the oldest and the reader gets those slots'
    current contents. Otherwise a queue that drops a byte arriving while it is full (ChibiOS).
    """

    def __init__(self, size: int, *, overwrite: bool) -> None:
        self.size = size
        self.overwrite = overwrite and size > 0
        self._times: deque[float] = deque()
        self._queue: deque[int] = deque()
        self._slots = bytearray(max(size, 1))
        self._received = 0
        self._read = 0

    def __len__(self) -> int:
        return len(self._times)

    def push(self, t: float, byte: int) -> bool:
        """Store one received byte; True if the buffer overflowed (a byte lost or overwritten)."""
        if self.overwrite:
            self._slots[self._received % self.size] = byte
            self._received += 1
            self._times.append(t)
            return len(self._times) > self.size
        if self.size and len(self._queue) >= self.size:
            return True
        self._queue.append(byte)
        self._times.append(t)
        return False

    def pending(self) -> Iterator[tuple[float, int]]:
        """The unread bytes with their arrival times, oldest first (as the reader will get them)."""
        if not self.overwrite:
            yield from zip(self._times, self._queue, strict=True)
            return
        for i, t in enumerate(self._times):
            yield t, self._slots[(self._read + i) % self.size]

    def peek_time(self) -> float:
        """Arrival time of the oldest unread byte."""
        return self._times[0]

    def pop(self) -> tuple[float, int]:
        """Take the oldest unread byte."""
        t = self._times.popleft()
        if self.overwrite:
            byte = self._slots[self._read % self.size]
            self._read += 1
            return t, byte
        return t, self._queue.popleft()

    def clear(self) -> None:
        """Forget everything (MCU reset, ``e_init_uart1`` clearing both counts)."""
        self._times.clear()
        self._queue.clear()
        self._received = self._read = 0


class _Downlink:
    """Reply bytes on their way to the host: the bytes and their (non-decreasing) delivery times.

    Kept as a flat list of times and a bytearray with a read index, so that reading everything
    that has arrived by now is one binary search and one slice, not a loop over bytes.
    """

    __slots__ = ("data", "head", "times")

    _COMPACT_AT = 4096

    def __init__(self) -> None:
        self.times: list[float] = []
        self.data = bytearray()
        self.head = 0

    def __len__(self) -> int:
        return len(self.times) - self.head

    def append(self, times: list[float], data: bytes) -> None:
        """Queue ``data``; ``times[i]`` is when byte i reaches the host."""
        self.times += times
        self.data += data

    def ready(self, now: float) -> int:
        """Number of queued bytes delivered by ``now``."""
        return bisect_right(self.times, now, self.head) - self.head

    def take(self, now: float, max_bytes: int) -> bytes:
        """Remove and return the bytes delivered by ``now`` (at most ``max_bytes``)."""
        head = self.head
        stop = min(len(self.times), head + max(0, max_bytes))
        end = bisect_right(self.times, now, head, stop)
        if end == head:
            return b""
        out = bytes(self.data[head:end])
        if end == len(self.times):
            self.clear()
        elif end >= self._COMPACT_AT:
            del self.times[:end]
            del self.data[:end]
            self.head = 0
        else:
            self.head = end
        return out

    def due(self, count: int) -> float:
        """Delivery time of the ``count``-th queued byte (of the last one, if fewer are queued)."""
        return self.times[min(self.head + max(count, 1), len(self.times)) - 1]

    def clear(self) -> None:
        """Drop everything queued."""
        self.times.clear()
        self.data.clear()
        self.head = 0


# --------------------------------------------------------------------------------------------
# The simulated robot
# --------------------------------------------------------------------------------------------


_AMBIENT_BASE = (3520, 3568, 3772, 3749, 3862, 3784, 3766, 3451)  # ELIB sample "o,…"
_IR_BASELINE = 40.0  # reflected IR with nothing in range (raw − ambient)
_FLOOR_BASE = (740, 760, 750, 620, 630)


class SimulatedEpuck:
    """A simulated e-puck: firmware parser, differential drive and wire, on an injected clock.

    ``write`` feeds bytes from the host; ``read`` returns the reply bytes whose delivery time is
    ≤ ``clock()``. All randomness comes from ``seed``; the same inputs at the same clock readings
    give the same bytes.
    """

    _ir_last_move: int

    def __init__(
        self,
        dialect: str = "epuck1",
        *,
        clock: Callable[[], float],
        seed: int = 0,
        options: SimOptions | None = None,
    ) -> None:
        if dialect not in DIALECTS:
            raise ValueError(f"unknown dialect {dialect!r} (known: {', '.join(DIALECTS)})")
        self.options = options if options is not None else SimOptions()
        if dialect == "epuck2" and self.options.firmware != "asercom":
            raise ValueError(
                f"simulator option 'firmware': {self.options.firmware!r} exists only on the e-puck1"
            )
        self.spec: DialectSpec = DIALECTS[dialect]
        self.dialect = dialect
        self.firmware = self.options.firmware
        self.seed = seed
        self._clock = clock
        self._asercom = self.firmware == "asercom"
        self._epuck2 = dialect == "epuck2"
        self._int_bits = 32 if self._epuck2 else 16
        self._rng_link = random.Random(f"epucksim:{seed}:link")
        self._rng_sensor = random.Random(f"epucksim:{seed}:sensor")
        self._rng_memory = random.Random(f"epucksim:{seed}:memory")

        opts = self.options
        self._byte_time = 10.0 / opts.baud if opts.baud else 0.0
        self._latency = opts.latency_ms / 1000.0
        self._jitter = opts.jitter_ms / 1000.0
        if dialect != "epuck2" and opts.transport != "bluetooth":
            raise ValueError("simulator option 'transport': the e-puck1 talks over Bluetooth only")
        self._usb = self._epuck2 and opts.transport == "usb"
        self._selector = 8 if self._usb else 3
        if opts.rx_buffer is not None:
            ring = opts.rx_buffer
        else:
            ring = EPUCK1_RX_RING if not self._epuck2 else 0 if self._usb else EPUCK2_BT_QUEUE

        self.start_time = float(clock())
        self._now = self.start_time
        self.events: list[SimEvent] = []
        """Ground-truth events ``(clock time, kind, detail)`` in time order."""
        self.events_dropped = 0
        """Oldest events discarded to keep ``events`` at most :data:`EVENT_LOG_MAX` long."""

        # wire
        self._uplink: deque[tuple[float, int]] = deque()
        self._uplink_last = -math.inf
        self._downlink = _Downlink()
        self._downlink_last = -math.inf
        self._connected = True
        self._rx = _RxBuffer(ring, overwrite=not self._epuck2)
        self._uart_overrun = False  # e-puck2: serial_get_last_errors() != 0
        self._boot_until = -math.inf  # e-puck1: bootloader listening; e-puck2: booting
        self._scheduled: list[tuple[float, int, str]] = []
        self._sched_seq = 0
        self._faults_due = opts.faults_from_motion  # scheduled when the wheels first turn

        # robot (pose is physical: a reset does not move it)
        x, y, theta = opts.start_pose
        self._seg_t0 = self.start_time
        self._seg_pose = (float(x), float(y), float(theta))
        self._seg_count = [0, 0]  # integer step counters at the segment start
        self._seg_phase = [0.0, 0.0]  # e-puck2: progress towards the next step, in [0, 1)
        self._seg_hold = [0.0, 0.0]  # e-puck1: time each wheel stands before moving on
        self._motors: list[AgendaMotor] | None = None  # e-puck1: the wheels' agenda state
        self._tick_origin = self.start_time  # e-puck1: time of agenda tick 0
        self._rates = [0.0, 0.0]
        self._clamped = [0, 0]
        self._fw_time = self.start_time
        self._power_on(self.start_time)
        self._firmware = self._firmware_loop()
        next(self._firmware)

        if not opts.faults_from_motion:
            self._schedule_faults(self.start_time)

    def _schedule_faults(self, origin: float) -> None:
        """Schedule the optional disconnect and reset, their times counted from ``origin``."""
        self._faults_due = False
        if self.options.disconnect_at is not None:
            self._schedule(origin + self.options.disconnect_at, "disconnect")
        if self.options.reset_at is not None:
            self._schedule(origin + self.options.reset_at, "hardware_reset")

    # ---------------------------------------------------------------- public API: wire

    def write(self, data: bytes) -> int:
        """Bytes from the host; they reach the firmware after latency and byte time. Returns len."""
        data = bytes(data)
        self._advance()
        if not self._connected or not data:
            return len(data)
        jitter = self._rng_link.uniform(0.0, self._jitter) if self._jitter else 0.0
        t = max(self._now + self._latency + jitter, self._uplink_last)
        for byte in data:
            t += self._byte_time
            self._uplink.append((t, byte))
        self._uplink_last = t
        self._run_until(self._now)
        return len(data)

    def read(self, max_bytes: int = 1 << 20) -> bytes:
        """Reply bytes whose delivery time is ≤ clock() (at most ``max_bytes``)."""
        self._advance()
        return self._downlink.take(self._now, max_bytes)

    @property
    def in_waiting(self) -> int:
        """Number of reply bytes readable now."""
        self._advance()
        return self._downlink.ready(self._now)

    def poll(self) -> tuple[int, bool]:
        """``(in_waiting, connected)`` at one clock reading (what a port's ``in_waiting`` needs)."""
        self._advance()
        return self._downlink.ready(self._now), self._connected

    def next_delivery_time(self) -> float | None:
        """Clock time at which more bytes may become readable, or None if nothing is pending.

        The delivery time of the next queued reply byte; when none is queued, the time of the
        simulator's next internal step (a byte reaching the firmware, the end of a busy period, a
        scheduled fault), which may or may not produce bytes. Adapters sleep until then.
        """
        self._advance()
        if self._downlink:
            return self._downlink.due(1)
        nxt = self._next_internal_time()
        return None if math.isinf(nxt) else nxt

    def delivery_time(self, count: int) -> float | None:
        """Clock time by which ``count`` more reply bytes (or all queued, if fewer) are readable;
        like :meth:`next_delivery_time` when nothing is queued. Lets an adapter that waits for a
        known number of bytes sleep once instead of once per byte."""
        return self.wait_target(count)[0]

    def wait_target(self, count: int) -> tuple[float | None, bool]:
        """When an adapter waiting for ``count`` more reply bytes should look again.

        ``(t, True)``: reply bytes are queued and ``t`` is when the ``count``-th of them (or the
        last queued one, if fewer are queued) reaches the host; no byte queued later can arrive
        earlier, so waking exactly at ``t`` loses nothing. ``(t, False)``: nothing is queued and
        ``t`` is the earliest time the firmware could start writing: a scheduled event, or a
        pending request byte on which it may write (a line or request end, a binary command)
        reaching it; the bytes before that one only extend a line or a payload, and are
        processed with their own arrival times whenever the simulator next advances.
        ``(None, False)``: nothing is pending at all.
        """
        self._advance()
        if self._downlink:
            return self._downlink.due(count), True
        nxt = self._next_output_time()
        return (None if math.isinf(nxt) else nxt), False

    @property
    def bytes_in_flight(self) -> int:
        """Reply bytes queued for the host, readable now or not yet."""
        self._advance()
        return len(self._downlink)

    def reset_input_buffer(self) -> None:
        """Discard reply bytes already queued for the host (like tcflush of the host's input)."""
        self._advance()
        self._downlink.clear()

    @property
    def connected(self) -> bool:
        """False while the simulated Bluetooth link is down."""
        self._advance()
        return self._connected

    # ---------------------------------------------------------------- public API: ground truth

    @property
    def now(self) -> float:
        """The clock reading the simulation has advanced to."""
        self._advance()
        return self._now

    @property
    def commanded_speeds(self) -> tuple[int, int]:
        """Last commanded (unclamped) speeds, as E reports them."""
        self._advance()
        return (self._speedl, self._speedr)

    @property
    def clamped_speeds(self) -> tuple[int, int]:
        """Speeds handed to the motors after the firmware's clamp (steps/s)."""
        self._advance()
        return (self._clamped[0], self._clamped[1])

    @property
    def actual_speeds(self) -> tuple[float, float]:
        """The true, quantised step rates of the wheels (steps/s)."""
        self._advance()
        return (self._rates[0], self._rates[1])

    @property
    def step_counters(self) -> tuple[int, int]:
        """The true, unwrapped step counters."""
        self._advance()
        return self._counters_at(self._now)

    @property
    def pose(self) -> tuple[float, float, float]:
        """True pose (x m, y m, theta rad in (−π, π]) from the exact integration of the wheels."""
        self._advance()
        x, y, theta = self._pose_at(self._now)
        return (x, y, math.atan2(math.sin(theta), math.cos(theta)))

    @property
    def leds(self) -> dict[str, Any]:
        """LED state: ``ring`` (8 bools), ``body``, ``front``."""
        self._advance()
        return {"ring": list(self._ring_leds), "body": self._body_led, "front": self._front_led}

    def proximity(self) -> list[int]:
        """Calibrated proximity values (what N reports) at the current pose."""
        self._advance()
        return self._prox_values(self._now, calibrated=True)

    def press_remote_key(self, key: int, address: int = 0) -> None:
        """Inject a TV-remote (RC5) key: keys 1–9 drive the motors at ±600, as on every firmware."""
        self._advance()
        self._remote = (1, address & 0xFF, key & 0xFF)
        if address not in (0, 8) or key == self._ir_last_move:
            return
        self._ir_last_move = key
        table = {
            1: (SPEED_IR // 2, SPEED_IR),
            2: (SPEED_IR, SPEED_IR),
            3: (SPEED_IR, SPEED_IR // 2),
            4: (-SPEED_IR, SPEED_IR),
            5: (0, 0),
            6: (SPEED_IR, -SPEED_IR),
            7: (-SPEED_IR // 2, -SPEED_IR),
            8: (-SPEED_IR, -SPEED_IR),
            9: (-SPEED_IR, -SPEED_IR // 2),
        }
        if key == 0:
            return  # plays a sound
        left, right = table.get(key, (0, 0))
        self._speedl, self._speedr = left, right
        self._set_motor_speeds(self._now, left, right, "remote")

    def state(self) -> dict[str, Any]:
        """A JSON-ready snapshot of the ground truth."""
        self._advance()
        x, y, theta = self.pose
        return {
            "t": self._now,
            "dialect": self.dialect,
            "firmware": self.firmware,
            "connected": self._connected,
            "pose": [x, y, theta],
            "commanded_speeds": list(self.commanded_speeds),
            "actual_speeds": list(self.actual_speeds),
            "step_counters": list(self.step_counters),
        }

    # ---------------------------------------------------------------- scheduler

    def _schedule(self, t: float, kind: str) -> None:
        self._sched_seq += 1
        self._scheduled.append((t, self._sched_seq, kind))
        self._scheduled.sort()

    def _reschedule(self, kind: str, t: float) -> None:
        self._scheduled = [event for event in self._scheduled if event[2] != kind]
        self._schedule(t, kind)

    def _advance(self) -> None:
        now = float(self._clock())
        if now > self._now:
            self._now = now
        if self._scheduled or self._uplink or len(self._rx):  # else nothing can happen
            self._run_until(self._now)

    def _next_internal_time(self) -> float:
        t = self._scheduled[0][0] if self._scheduled else math.inf
        if self._uplink:
            t = min(t, self._uplink[0][0])
        if len(self._rx):
            t = min(t, max(self._fw_time, self._rx.peek_time()))
        return t

    def _next_output_time(self) -> float:
        """Earliest time a reply byte may be written (a lower bound; see :meth:`wait_target`)."""
        t = self._scheduled[0][0] if self._scheduled else math.inf
        return min(t, self._next_write_time())

    def _next_write_time(self) -> float:
        """Earliest time the firmware may write because of a received byte (scheduled events
        aside): when the first pending byte on which it may write is consumed; inf if none."""
        for arrival, byte in itertools.chain(self._rx.pending(), self._uplink):
            if _CAN_EMIT[byte]:  # the first such byte is consumed before any later one
                return max(self._fw_time, arrival)
        return math.inf

    def _run_until(self, now: float) -> None:
        while True:
            t_sched = self._scheduled[0][0] if self._scheduled else math.inf
            t_arrive = self._uplink[0][0] if self._uplink else math.inf
            t_consume = max(self._fw_time, self._rx.peek_time()) if len(self._rx) else math.inf
            t = min(t_sched, t_arrive, t_consume)
            if t > now:
                return
            if t_sched <= t_consume and t_sched <= t_arrive:
                _, _, kind = self._scheduled.pop(0)
                self._handle_scheduled(t_sched, kind)
            elif t_consume <= t_arrive:
                arrival, byte = self._rx.pop()
                self._fw_time = max(self._fw_time, arrival)
                self._firmware.send(byte)
            else:
                arrival, byte = self._uplink.popleft()
                if arrival < self._boot_until:
                    if not self._epuck2:  # the bootloader takes it (not 0xC1: no upload)
                        self._boot_until = arrival
                        self._reschedule("boot", arrival)
                    continue  # e-puck2 booting: the UART is not listening yet
                if self._rx.push(arrival, byte):
                    self._log(arrival, "rx_overflow", {"size": self._rx.size})
                    self._uart_overrun = self._epuck2  # ChibiOS flags SD_OVERRUN_ERROR

    def _handle_scheduled(self, t: float, kind: str) -> None:
        if kind == "disconnect":
            self._connected = False
            self._uplink.clear()
            self._downlink.clear()
            self._log(t, "disconnect", {})
            if self.options.reconnect_after is not None:
                self._schedule(t + self.options.reconnect_after, "reconnect")
        elif kind == "reconnect":
            self._connected = True
            self._uplink_last = self._downlink_last = -math.inf
            self._log(t, "reconnect", {})
        elif kind in ("reset", "hardware_reset"):
            self._reset(t, kind)
        elif kind == "boot":
            self._boot(t)

    def _reset(self, t: float, kind: str) -> None:
        """MCU reset: motors and counters to 0, receive buffer cleared, then the boot.

        e-puck1: the tiny bootloader (``tinybld_ds6014A…uart1….s``) listens up to ~1 s; a byte
        other than its 0xC1 ends that at once, consumed. Bytes after it are buffered by the
        firmware and executed once it has printed the banner. e-puck2: bytes are lost until
        the banner.
        """
        self._log(t, "reset", {"cause": "R" if kind == "reset" else "hardware"})
        self._rx.clear()
        self._power_on(t)
        self._set_motor_speeds(t, 0, 0, "reset", log=False)
        self._set_counters(t, 0, 0, "reset", log=False)
        self._firmware = self._firmware_loop()
        next(self._firmware)
        self._boot_until = t + self.options.boot_s
        self._fw_time = math.inf  # nothing runs until the boot
        self._reschedule("boot", self._boot_until)

    def _boot(self, t: float) -> None:
        """The firmware starts: DemoGCtronic's ``main`` prints ``Selector pos 3`` before
        ``run_asercom`` (AS1 only), the banner follows."""
        self._rx.clear()  # e_init_uart1 clears its counts
        self._fw_time = t
        if not self._epuck2:
            self._boot_until = t
            if self._asercom:
                self._emit(b"Selector pos 3\r\n")
            self._busy(APP_START_S)
        self._emit(BANNER)

    def _log(self, t: float, kind: str, detail: dict[str, Any]) -> None:
        self.events.append((t, kind, detail))
        if len(self.events) > EVENT_LOG_MAX:  # a robot served for days: keep the newest half
            drop = len(self.events) - EVENT_LOG_MAX // 2
            del self.events[:drop]
            self.events_dropped += drop

    # ---------------------------------------------------------------- wire out

    def _emit(self, data: bytes) -> None:
        """The firmware writes ``data`` and busy-waits until it is sent (``docs/protocol.md``
        §2.2 step 5)."""
        if not data:
            return
        start = self._fw_time
        self._fw_time = start + len(data) * self._byte_time
        if not self._connected:
            return
        rng = self._rng_link
        if self.options.drop and rng.random() < self.options.drop:
            self._log(start, "drop", {"bytes": len(data)})
            return
        jitter = rng.uniform(0.0, self._jitter) if self._jitter else 0.0
        if self.options.spike and rng.random() < self.options.spike:
            jitter += self.options.spike_ms / 1000.0
            self._log(start, "spike", {"ms": self.options.spike_ms})
        byte_time, latency = self._byte_time, self._latency
        # byte i is on the host's side once its 10 bit times are through, plus the link delay;
        # bytes never overtake those of an earlier chunk (they bunch up behind them instead)
        times = [start + (i + 1) * byte_time + latency + jitter for i in range(len(data))]
        last = self._downlink_last
        if times[0] < last:
            times = [max(t, last) for t in times]
        corrupted = 0
        if self.options.corrupt:
            out = bytearray(data)
            for i in range(len(out)):
                if rng.random() < self.options.corrupt:
                    out[i] ^= rng.randrange(1, 256)
                    corrupted += 1
            data = bytes(out)
        self._downlink.append(times, data)
        self._downlink_last = times[-1]
        if corrupted:
            self._log(start, "corrupt", {"bytes": corrupted})

    def _busy(self, seconds: float) -> None:
        self._fw_time += seconds

    # ---------------------------------------------------------------- robot state

    def _power_on(self, t: float) -> None:
        if not self._epuck2:  # RESET: agendas restart with cycle 0, phase_on cleared
            self._tick_origin = t
            self._motors = [AgendaMotor(power_save=self.options.power_save)] * 2
        if self.firmware == "btcom":
            # uninitialised locals until the first D (docs/protocol.md §2, E)
            self._speedl = _wrap(self._rng_memory.randrange(1 << 16), 16)
            self._speedr = _wrap(self._rng_memory.randrange(1 << 16), 16)
        else:
            self._speedl = self._speedr = 0
        self._positionl = self._positionr = 0
        self._led_nbr = self._led_action = self._sound = 0
        self._mod = self._reg = self._val = 0
        self._ring_leds = [False] * 8
        self._body_led = self._front_led = False
        self._cam_mode, self._cam_width, self._cam_height, self._cam_zoom = 1, 40, 40, 8
        self._cam_size = 3200
        self._ir_offsets = [_IR_BASELINE] * 8
        self._ir_last_move = 0
        self._remote = (0, 0, 0)

    def _tick(self, t: float) -> int:
        """The last e-puck1 agenda tick at or before ``t`` (ticks count from power-on)."""
        return math.floor((t - self._tick_origin) * TICK_HZ + 1e-6)

    def _counters_at(self, t: float) -> tuple[int, int]:
        if self._motors is not None:
            tick = self._tick(t)
            left, right = (motor.advanced(tick).steps for motor in self._motors)
            return (left, right)
        dt = t - self._seg_t0
        return (
            self._seg_count[0] + self._steps_since(0, dt)[0],
            self._seg_count[1] + self._steps_since(1, dt)[0],
        )

    def _steps_since(self, wheel: int, dt: float) -> tuple[int, float]:
        """e-puck2: signed whole steps a wheel made ``dt`` after the segment start, new phase."""
        rate = self._rates[wheel]
        if rate == 0 or dt <= 0:
            return (0, self._seg_phase[wheel])
        total = self._seg_phase[wheel] + abs(rate) * dt
        steps = math.floor(total + 1e-9)
        return (steps if rate > 0 else -steps, max(0.0, total - steps))

    def _arc(
        self, pose: tuple[float, float, float], left_m: float, right_m: float
    ) -> tuple[float, float, float]:
        """The pose after the wheels roll ``left_m`` and ``right_m`` at a constant ratio."""
        x, y, theta = pose
        ds = (left_m + right_m) / 2.0
        dth = (right_m - left_m) / self.spec.axle_m
        if abs(dth) < 1e-12:
            return (x + ds * math.cos(theta), y + ds * math.sin(theta), theta)
        radius = ds / dth
        return (
            x + radius * (math.sin(theta + dth) - math.sin(theta)),
            y - radius * (math.cos(theta + dth) - math.cos(theta)),
            theta + dth,
        )

    def _pose_at(self, t: float) -> tuple[float, float, float]:
        """Pose at ``t``: each wheel stands for its hold, then rolls at its rate."""
        pose = self._seg_pose
        dt = t - self._seg_t0
        if dt <= 0 or (self._rates[0] == 0 and self._rates[1] == 0):
            return pose
        mps = self.spec.metres_per_step
        hold_l, hold_r = self._seg_hold
        previous = 0.0
        for until in sorted((min(hold_l, dt), min(hold_r, dt), dt)):
            span = until - previous
            if span > 0:
                left = self._rates[0] * mps * span if previous >= hold_l else 0.0
                right = self._rates[1] * mps * span if previous >= hold_r else 0.0
                if left or right:
                    pose = self._arc(pose, left, right)
            previous = until
        return pose

    def _checkpoint(self, t: float) -> None:
        dt = t - self._seg_t0
        self._seg_pose = self._pose_at(t)
        for i in (0, 1):
            steps, phase = self._steps_since(i, dt)
            self._seg_count[i] += steps
            self._seg_phase[i] = phase
            self._seg_hold[i] = max(0.0, self._seg_hold[i] - max(dt, 0.0))
        self._seg_t0 = t

    def _set_motor_speeds(
        self, t: float, left: int, right: int, source: str, *, log: bool = True
    ) -> None:
        spec = self.spec
        if self._epuck2:  # e_set_speed_left casts to int16_t before motors.c clamps
            left, right = _wrap(left, 16), _wrap(right, 16)
        clamped = [spec.clamp(left), spec.clamp(right)]
        rates = [spec.quantise(clamped[0]), spec.quantise(clamped[1])]
        changed = clamped != self._clamped or rates != self._rates
        if self._faults_due and any(rates):  # faults_from_motion: the wheels turn first now
            self._schedule_faults(t)
        self._checkpoint(t)
        self._clamped = clamped
        self._rates = rates
        if self._motors is not None:
            tick = self._tick(t)
            self._motors = [
                motor.with_speed(v, tick) for motor, v in zip(self._motors, clamped, strict=True)
            ]
            self._seg_hold = [self._hold(motor, t) for motor in self._motors]
        if log and changed:
            self._log(
                t,
                "speeds",
                {
                    "source": source,
                    "commanded": [self._speedl, self._speedr],
                    "clamped": list(clamped),
                    "actual": list(rates),
                    "step_counters": list(self._counters_at(t)),
                },
            )

    def _hold(self, motor: AgendaMotor, t: float) -> float:
        """How long a wheel stands after ``t`` before rolling on (its next step comes one step
        period after that): what a power-save re-arm delays it by."""
        tick = motor.next_step_tick()
        if tick is None:
            return 0.0
        step_at = self._tick_origin + tick / TICK_HZ
        return max(0.0, step_at - motor.period_ticks / TICK_HZ - t)

    def _set_counters(
        self, t: float, left: int, right: int, source: str, *, log: bool = True
    ) -> None:
        self._checkpoint(t)
        before = self._counters_at(t)
        self._seg_count = [left, right]  # the step phase (agenda timing) carries on
        if self._motors is not None:
            tick = self._tick(t)
            self._motors = [
                motor.with_steps(v, tick)
                for motor, v in zip(self._motors, (left, right), strict=True)
            ]
        if log:
            self._log(
                t,
                "step_counters",
                {"source": source, "before": list(before), "after": [left, right]},
            )

    def _reported_counters(self, t: float, bits: int) -> tuple[int, int]:
        left, right = self._counters_at(t)
        return (_wrap(left, bits), _wrap(right, bits))

    def _set_led(self, number: int, action: int) -> None:
        def apply(state: bool) -> bool:
            return False if action == 0 else True if action == 1 else not state

        if 0 <= number <= 7:
            self._ring_leds[number] = apply(self._ring_leds[number])
        else:
            self._ring_leds = [apply(s) for s in self._ring_leds]

    @staticmethod
    def _apply_led(state: bool, action: int) -> bool:
        return False if action == 0 else True if action == 1 else not state

    # ---------------------------------------------------------------- sensors

    def _noise(self, sigma: float) -> float:
        scale = self.options.sensor_noise
        return self._rng_sensor.gauss(0.0, sigma * scale) if scale else 0.0

    def _prox_reflected(self, t: float) -> list[float]:
        arena = self.options.arena
        if arena is None:
            return [_IR_BASELINE] * 8
        x, y, theta = self._pose_at(t)
        out = []
        for angle in PROX_ANGLES_RAD:
            a = theta + angle
            sx, sy = x + BODY_RADIUS_M * math.cos(a), y + BODY_RADIUS_M * math.sin(a)
            d = arena.ray_distance(sx, sy, a)
            out.append(_IR_BASELINE + 3800.0 * math.exp(-d / 0.01))
        return out

    def _prox_values(self, t: float, *, calibrated: bool) -> list[int]:
        values = []
        for i, raw in enumerate(self._prox_reflected(t)):
            v = raw + self._noise(3.0) - (self._ir_offsets[i] if calibrated else 0.0)
            values.append(int(min(4095, max(0, round(v)))))
        return values

    def _ambient(self) -> list[int]:
        return [int(min(4095, max(0, round(b + self._noise(8.0))))) for b in _AMBIENT_BASE]

    def _accelerometer(self) -> list[int]:
        """A and −a: e-puck1 raw 12-bit ADC; e-puck2 ``e_get_acc_filtered``, +2048 offset."""
        base = (2048, 2048, 2048 + EPUCK2_ONE_G) if self._epuck2 else (2000, 2000, 2800)
        return [round(b + self._noise(4.0)) for b in base]

    def _acc_centred(self) -> list[int]:
        """e-puck2 ``e_get_acc`` (the 0x08 packet): the same scale, centred on zero."""
        return [round(b + self._noise(4.0)) for b in (0, 0, EPUCK2_ONE_G)]

    def _acc_spheric(self) -> tuple[float, float, float]:
        if self._epuck2:
            x, y, z = self._acc_centred()
        else:
            ax, ay, az = self._accelerometer()
            x, y, z = ax - 2000, ay - 2000, az - 2000
        magnitude = math.sqrt(x * x + y * y + z * z)
        cos_incl = max(-1.0, min(1.0, z / magnitude)) if magnitude else 1.0
        inclination = math.degrees(math.acos(cos_incl))
        orientation = math.degrees(math.atan2(y, x)) % 360.0
        return (magnitude, orientation, inclination)

    def _gyro(self) -> list[int]:
        return [round(self._noise(2.0)) for _ in range(3)]

    def _mics(self, n: int = 3) -> list[int]:
        return [int(max(0, round(10 + abs(self._noise(3.0))))) for _ in range(n)]

    def _floor(self, n: int) -> list[int]:
        return [int(max(0, round(b + self._noise(5.0)))) for b in _FLOOR_BASE[:n]]

    def _battery_raw(self) -> int:
        return 3195 if self._epuck2 else 2300

    def _battery_percent(self) -> int:
        if self._epuck2:
            volts = self._battery_raw() / 819.2
            return int(max(0, min(100, round((volts - 3.4) / 0.8 * 100))))
        return int(max(0, min(100, round((self._battery_raw() - 2070) / (2500 - 2070) * 100))))

    def _tof_mm(self, t: float) -> int:
        arena = self.options.arena
        if arena is None:
            return 2000
        x, y, theta = self._pose_at(t)
        sx, sy = x + BODY_RADIUS_M * math.cos(theta), y + BODY_RADIUS_M * math.sin(theta)
        return int(min(2000, round(arena.ray_distance(sx, sy, theta) * 1000)))

    def _image(self) -> bytes:
        size = max(0, min(self._cam_size, 65535))
        width = max(1, self._cam_width)
        out = bytearray(size)
        if self._cam_mode == 0:
            for i in range(size):
                out[i] = (i % width) * 255 // width
        else:
            for px in range(size // 2):
                x, y = px % width, px // width
                green = (y * 63 // max(1, self._cam_height)) & 63
                value = ((x * 31 // width) << 11) | green << 5 | 16
                out[2 * px] = (value >> 8) & 0xFF
                out[2 * px + 1] = value & 0xFF
        return bytes(out)

    # ---------------------------------------------------------------- the firmware

    def _firmware_loop(self) -> Generator[None, int, None]:
        """The main loop of BTcom/asercom: one received byte per ``send``."""
        while True:
            c = yield
            if c == 0:
                continue  # stray NUL while idle
            if c >= 0x80:
                block = bytearray()
                while c != 0:
                    yield from self._binary_command(c, block)
                    c = yield
                if block:
                    self._emit(bytes(block))
                continue
            while c in _TERMINATORS:
                c = yield  # leading terminators: block for the next byte, whatever it is
            line = bytearray([c])
            while True:
                c = yield
                line.append(c)
                if c in _TERMINATORS:
                    break
            self._ascii_command(bytes(line))

    # ---------------------------------------------------------------- ASCII

    def _scan(self, line: bytes, pattern: str) -> list[int]:
        return [_wrap(v, self._int_bits) for v in c_sscanf_ints(line, pattern)]

    def _ascii_command(self, line: bytes) -> None:
        first = line[0]
        exempt = self._asercom and first in (ord("b"), ord("g"))
        if not exempt and 0x61 <= first <= 0x7A:
            first -= 0x20
            line = bytes([first]) + line[1:]
        letter = chr(first)
        t = self._fw_time
        handler = getattr(self, f"_ascii_{letter}", None) if letter.isalpha() else None
        if handler is None or not handler(line, t):
            self._emit(COMMAND_NOT_FOUND)

    # Each _ascii_<letter> returns False when that firmware has no such command.

    def _ascii_A(self, line: bytes, t: float) -> bool:
        ax, ay, az = self._accelerometer()
        self._emit(f"a,{ax},{ay},{az}\r\n".encode())
        return True

    def _ascii_B(self, line: bytes, t: float) -> bool:
        values = self._scan(line, "B,%d\r")
        if values:
            self._led_action = values[0]
        self._body_led = self._apply_led(self._body_led, self._led_action)
        self._emit(b"b\r\n")
        return True

    def _ascii_b(self, line: bytes, t: float) -> bool:
        self._emit(f"b,{self._battery_raw()} ({self._battery_percent()}%)\r\n".encode())
        return True

    def _ascii_C(self, line: bytes, t: float) -> bool:
        self._emit(f"c,{self._selector}\r\n".encode())
        return True

    def _ascii_D(self, line: bytes, t: float) -> bool:
        values = self._scan(line, "D,%d,%d\r")
        if len(values) >= 1:
            self._speedl = values[0]
        if len(values) >= 2:
            self._speedr = values[1]
        self._set_motor_speeds(t, self._speedl, self._speedr, "D")
        self._emit(b"d\r\n")
        return True

    def _ascii_E(self, line: bytes, t: float) -> bool:
        self._emit(f"e,{self._speedl},{self._speedr}\r\n".encode())
        return True

    def _ascii_F(self, line: bytes, t: float) -> bool:
        values = self._scan(line, "F,%d\r")
        if values:
            self._led_action = values[0]
        self._front_led = self._apply_led(self._front_led, self._led_action)
        self._emit(b"f\r\n")
        return True

    def _ascii_G(self, line: bytes, t: float) -> bool:
        check, address, data = self._remote
        self._emit(
            f"g IR check : 0x{check:x}, address : 0x{address:x}, data : 0x{data:x}\r\n".encode()
        )
        return True

    def _ascii_g(self, line: bytes, t: float) -> bool:
        gx, gy, gz = self._gyro()
        self._emit(f"g,{gx},{gy},{gz}\r\n".encode())
        return True

    def _ascii_H(self, line: bytes, t: float) -> bool:
        for help_line in HELP_LINES[self.firmware]:
            self._emit(help_line.encode())
        return True

    def _ascii_I(self, line: bytes, t: float) -> bool:
        self._emit(
            f"i,{self._cam_mode},{self._cam_width},{self._cam_height},{self._cam_zoom},"
            f"{self._cam_size}\r\n".encode()
        )
        return True

    def _ascii_J(self, line: bytes, t: float) -> bool:
        if self.firmware == "btcom":
            values = self._scan(line, "J,%d,%d,%d,%d\r")
        else:
            values = self._scan(line, "J,%d,%d,%d,%d,%d,%d\r")
        names = ["_cam_mode", "_cam_width", "_cam_height", "_cam_zoom"]
        for name, value in zip(names, values, strict=False):
            setattr(self, name, value)
        pixels = self._cam_width * self._cam_height
        size = _wrap(pixels if self._cam_mode == 0 else pixels * 2, self._int_bits)
        if self.firmware == "webots":  # compares bytes with 52 × 39, falls back to 52 × 39 RGB
            limit, fallback = WEBOTS_CAMERA_WIDTH * WEBOTS_CAMERA_HEIGHT, (
                WEBOTS_CAMERA_WIDTH,
                WEBOTS_CAMERA_HEIGHT,
            )
        elif self.firmware == "asercom":
            limit, fallback = (4136 if self._epuck2 else 3456), (40, 40)
        else:
            limit, fallback = None, (40, 40)
        if limit is not None and size > limit:
            self._cam_mode = 1
            self._cam_width, self._cam_height = fallback
            size = fallback[0] * fallback[1] * 2
        self._cam_size = size
        self._emit(b"j\r\n")
        return True

    def _ascii_K(self, line: bytes, t: float) -> bool:
        self._emit(b"k, Starting calibration - Remove any object in sensors range\r\n")
        self._busy(self.options.calibration_s)
        self._ir_offsets = self._prox_reflected(self._fw_time)
        self._log(t, "calibration", {"offsets": [round(v) for v in self._ir_offsets]})
        self._emit(b"k, Calibration finished\r\n")
        return True

    def _ascii_L(self, line: bytes, t: float) -> bool:
        values = self._scan(line, "L,%d,%d\r")
        if len(values) >= 1:
            self._led_nbr = values[0]
        if len(values) >= 2:
            self._led_action = values[1]
        self._set_led(self._led_nbr, self._led_action)
        self._emit(b"l\r\n")
        return True

    def _ascii_M(self, line: bytes, t: float) -> bool:
        if self.firmware == "btcom":
            self._emit(b"m,0,0,0\r\n")
        else:
            values = self._floor(5 if self._asercom else 3)
            self._emit(("m," + ",".join(str(v) for v in values) + "\r\n").encode())
        return True

    def _ascii_N(self, line: bytes, t: float) -> bool:
        values = self._prox_values(t, calibrated=True)
        self._emit(("n," + ",".join(str(v) for v in values) + "\r\n").encode())
        return True

    def _ascii_O(self, line: bytes, t: float) -> bool:
        self._emit(("o," + ",".join(str(v) for v in self._ambient()) + "\r\n").encode())
        return True

    def _ascii_P(self, line: bytes, t: float) -> bool:
        values = self._scan(line, "P,%d,%d\r")
        if len(values) >= 1:
            self._positionl = values[0]
        if len(values) >= 2:
            self._positionr = values[1]
        self._set_counters(t, self._positionl, self._positionr, "P")
        self._emit(b"p\r\n")
        return True

    def _ascii_Q(self, line: bytes, t: float) -> bool:
        left, right = self._reported_counters(t, self.spec.ascii_counter_bits)
        self._emit(f"q,{left},{right}\r\n".encode())
        return True

    def _ascii_R(self, line: bytes, t: float) -> bool:
        if not self.spec.reset_replies:
            return True  # AS2: reply and reset are commented out
        self._emit(b"r\r\n")
        self._schedule(self._fw_time, "reset")  # RESET() once the reply is out
        return True

    def _ascii_S(self, line: bytes, t: float) -> bool:
        if self.firmware == "webots":  # speedr = speedl = 0; body and front LEDs off too
            self._speedl = self._speedr = 0
            self._body_led = self._front_led = False
        self._set_motor_speeds(t, 0, 0, "S")
        self._ring_leds = [False] * 8
        self._emit(b"s\r\n")
        return True

    def _ascii_T(self, line: bytes, t: float) -> bool:
        if self.firmware == "webots":
            return False  # "play sound: Not implemented to save memory"
        values = self._scan(line, "T,%d")
        if values:
            self._sound = values[0]
        self._emit(b"t\r\n")
        return True

    def _ascii_U(self, line: bytes, t: float) -> bool:
        m0, m1, m2 = self._mics(3)
        self._emit(f"u,{m0},{m1},{m2}\r\n".encode())
        return True

    def _ascii_V(self, line: bytes, t: float) -> bool:
        if self._epuck2:
            text = f"{VERSION_ASERCOM_2}\r\n{HW_VERSION_EPUCK2}\r\n"
        elif self.firmware == "btcom":
            text = f"{VERSION_BTCOM_20}\r\n"
        elif self.firmware == "webots":
            text = f"{VERSION_WEBOTS_153}\r\n{HW_VERSION_EPUCK1}\r\n"
        else:
            text = f"{VERSION_ASERCOM_122}\r\n{HW_VERSION_EPUCK1}\r\n"
        self._emit(text.encode())
        return True

    def _ascii_W(self, line: bytes, t: float) -> bool:
        values = self._scan(line, "W,%d,%d,%d\r")
        for name, value in zip(("_mod", "_reg", "_val"), values, strict=False):
            setattr(self, name, value)
        if self._asercom:
            self._emit(b"w\r\n")
        return True  # BTcom without sensor turret and Webots: no reply at all

    def _ascii_X(self, line: bytes, t: float) -> bool:
        if self._asercom:
            return False
        values = self._scan(line, "X,%d\r")
        if values:
            self._positionl = values[0]  # BTcom reuses the P variable
        count = max(0, min(self._positionl, 4096))
        self._emit(b"x," + b"1" * count + b"\r\n")
        return True

    def _ascii_Y(self, line: bytes, t: float) -> bool:
        if not self._asercom:
            return False
        values = self._scan(line, "Y,%d,%d\r")
        for name, value in zip(("_mod", "_reg"), values, strict=False):
            setattr(self, name, value)
        self._emit(f"y,{self._mod},{self._reg}\r\n".encode())
        self._emit(b"y,0\r\n")
        return True

    def _ascii_Z(self, line: bytes, t: float) -> bool:
        if not self._asercom:
            return False
        self._busy(I2C_SCAN_S)
        devices = (82, 208) if self._epuck2 else (60, 212, 220)
        for address in devices:
            self._emit(f"{address}: 0\r\n".encode())
        return True

    # ---------------------------------------------------------------- binary

    def _payload(self, n: int) -> Generator[None, int, bytes]:
        data = bytearray()
        for _ in range(n):
            data.append((yield))
        return bytes(data)

    def _binary_command(self, c: int, block: bytearray) -> Generator[None, int, None]:
        """One binary command byte (≥ 0x80); reads its payload blockingly, appends its reply."""
        cmd = 256 - c  # -c as the firmware's switch sees it
        e2 = self._epuck2
        fw = self.firmware
        letter = chr(cmd) if cmd < 128 else ""
        t = self._fw_time
        if letter == "a":
            block += struct.pack("<3h", *self._accelerometer())
        elif letter == "A":
            block += struct.pack("<3f", *self._acc_spheric())
        elif letter == "b" and self._asercom:
            block += struct.pack("<H", self._battery_raw())
        elif letter == "D":
            payload = yield from self._payload(4)
            left, right = self._binary_pair(payload)
            self._speedl, self._speedr = left, right
            self._set_motor_speeds(self._fw_time, left, right, "binary D")
        elif letter == "E":
            block += struct.pack("<HH", self._speedl & 0xFFFF, self._speedr & 0xFFFF)
        elif letter == "g" and self._asercom:
            block += struct.pack("<3h", *self._gyro())
        elif letter == "I":
            self._busy(CAPTURE_S)
            block += bytes([self._cam_mode & 0xFF, self._cam_width & 0xFF, self._cam_height & 0xFF])
            block += self._image()
        elif letter == "L":
            number, action = yield from self._payload(2)
            if number == 8:
                self._body_led = self._apply_led(self._body_led, action)
            elif number == 9:
                self._front_led = self._apply_led(self._front_led, action)
            else:
                self._set_led(number, action)
        elif letter == "M":
            count = {"btcom": 0, "webots": 3}.get(fw, 4 if e2 else 5)
            if count == 0:
                block += bytes(6)
            else:
                block += struct.pack(f"<{count}H", *self._floor(count))
        elif letter == "N":
            values = self._prox_values(t, calibrated=fw != "webots")
            block += struct.pack("<8H", *values)
        elif letter == "O":
            block += struct.pack("<8H", *self._ambient())
        elif letter == "P" and fw != "btcom":
            payload = yield from self._payload(4)
            left, right = self._binary_pair(payload)
            self._positionl, self._positionr = left, right
            self._set_counters(self._fw_time, left, right, "binary P")
        elif letter == "Q":
            left, right = self._reported_counters(t, self.spec.binary_counter_bits)
            block += struct.pack("<hh", left, right)
        elif letter == "t" and self._asercom:
            block.append(0 if e2 else 30)
        elif letter == "u":
            block += struct.pack("<3H", *self._mics(3))
        elif letter == "U":
            if not e2:
                self._emit(bytes(600))  # raw mic buffer goes out at once, ahead of the block
                block.append(0)
        elif letter == "W" and self._asercom:
            yield from self._payload(3)
        elif letter == "Y" and e2:
            yield from self._payload(2)
            block.append(0)
        elif letter == "w" and self._asercom:
            yield from self._payload(35)
        elif e2 and cmd == 0x08:
            block += self._all_sensors(t)
        elif e2 and cmd == 0x09:
            payload = yield from self._payload(19)
            if self._usb:
                self._busy(EPUCK2_ACTUATOR_SLEEP_S)
            if not self._skip_after_overrun():
                self._set_all_actuators(payload)
        elif e2 and cmd == 0x0A:
            yield from self._payload(12)
        elif e2 and cmd == 0x0B:
            block.append(0)
        elif e2 and cmd == 0x0C:
            block += struct.pack("<4H", *self._mics(4))
        elif e2 and cmd == 0x0D:
            block += struct.pack("<H", self._tof_mm(t))
        elif e2 and cmd == 0x0E:
            block.append(1)
        elif e2 and cmd in (0x0F, 0x10, 0x11):
            yield from self._payload(1)
            if self._usb:
                self._busy(EPUCK2_ACTUATOR_SLEEP_S)
            if not self._skip_after_overrun():
                block.append(0)
        # anything else: silently ignored (no bytes)

    def _all_sensors(self, t: float) -> bytes:
        out = bytearray()
        out += struct.pack("<3h", *self._acc_centred())
        out += struct.pack("<3f", *self._acc_spheric())
        out += struct.pack("<3h", *self._gyro())
        out += struct.pack("<3f", 0.0, 0.0, 0.0)
        out.append(25)
        out += struct.pack("<8H", *self._prox_values(t, calibrated=True))
        out += struct.pack("<8H", *self._ambient())
        out += struct.pack("<H", self._tof_mm(t))
        out += struct.pack("<4H", *self._mics(4))
        out += struct.pack("<hh", *self._reported_counters(t, 16))
        out += struct.pack("<H", self._battery_raw())
        out.append(1)
        out += bytes(self._remote)
        out.append(self._selector)
        out += struct.pack("<3H", *self._floor(3))
        out += struct.pack("<3H", 900, 900, 900)
        out.append(0)
        return bytes(out)

    def _skip_after_overrun(self) -> bool:
        """Asercom2.c 0x9, 0xF–0x11: "In case of errors, skip the packet" (and clear them): a
        Bluetooth queue overflow raised SD_OVERRUN_ERROR, which serial_comm.c listens for."""
        if not self._uart_overrun:
            return False
        self._uart_overrun = False
        self._log(self._fw_time, "packet_skipped", {"reason": "uart overrun"})
        return True

    def _binary_pair(self, payload: bytes) -> tuple[int, int]:
        """Two values built as ``(unsigned char) c1 + ((unsigned int) c2 << 8)``: into a 16-bit
        ``int`` on the e-puck1 (signed again), a 32-bit one on the e-puck2 (0…65535)."""
        left, right = struct.unpack("<HH", payload[:4])
        if self._epuck2:
            return left, right
        return _wrap(left, 16), _wrap(right, 16)

    def _set_all_actuators(self, payload: bytes) -> None:
        flags = payload[0]
        left, right = self._binary_pair(payload[1:5])
        t = self._fw_time
        if flags & 0x04:
            self._positionl, self._positionr = left, right
            self._set_counters(t, left, right, "binary 0x09")
        else:
            self._speedl, self._speedr = left, right
            self._set_motor_speeds(t, left, right, "binary 0x09")
        leds = payload[5]
        for bit, index in enumerate((0, 2, 4, 6)):
            self._ring_leds[index] = bool(leds & (1 << bit))
        self._body_led = bool(leds & 0x10)
        self._front_led = bool(leds & 0x20)
        if flags & 0x01:
            self._ir_offsets = self._prox_reflected(t)
