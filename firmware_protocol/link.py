"""Host side of the e-puck link: request/response over any pyserial port (docs/protocol.md §5, §7).

:class:`EpuckLink` owns the port, the handshake, deadlines, the retry state machine (markers,
resyncs, reconnects) and the zero-byte padding that brings the firmware back from a cut-short
binary command. Step-counter plausibility and unwrapping are :mod:`firmware_protocol.counters`;
the byte-level work (encoding, framing, parsing) is :mod:`firmware_protocol.codec`.
"""

from __future__ import annotations

import contextlib
import errno
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum
from types import TracebackType
from typing import Any, Protocol

import serial

from firmware_protocol import codec
from firmware_protocol.codec import (
    Accelerometer,
    Calibration,
    CommandNotFound,
    FirmwareInfo,
    LineFramer,
    Proximity,
    Reply,
    Selector,
    Speeds,
    StepCounters,
    Version,
)
from firmware_protocol.constants import BAUD, DIALECTS, DialectSpec
from firmware_protocol.counters import CounterChecker, OdometerReading, ResetEvent
from firmware_protocol.errors import (
    LinkError,
    LinkLostError,
    LinkTimeoutError,
    NotAnEpuckError,
    PortError,
    ProtocolError,
)

__all__ = [
    "EpuckLink",
    "LinkSettings",
    "LinkStats",
    "OdometerReading",
    "PortFactory",
    "ResetEvent",
    "RttEstimator",
    "SerialLike",
    "Transaction",
    "open_serial_port",
    "send_emergency_stop",
]

_WELCOME = b"WELCOME to the SerCom protocol"
_REPLY_FIELDS = {"Q": 2, "E": 2, "N": 8, "A": 3, "C": 1}
"""Comma-separated values in the one-line reply of these commands (``q,left,right``)."""
_MIN_REPLY_LEN = {"V": 12, "K": 10, **{c: 1 + 2 * n + 2 for c, n in _REPLY_FIELDS.items()}}
"""Shortest possible reply per command incl. CRLF: lets a read ask for that many bytes at once."""
_Q_ASCII = codec.encode_get_steps()
_Q_BINARY = codec.encode_binary_query("Q")
_BYTE_S = 10.0 / BAUD
"""Wire time of one byte at 115200 8N1 (the e-puck's UART; the floor of every exchange)."""
_SYNC_MARKERS = ("C", "E", "A", "N")
"""Commands of the marker exchange (:meth:`EpuckLink._sync`): harmless queries, tried in order,
skipping any whose reply letter an unaccounted try may still produce."""
_MARKER_VALUE = {"C": rb"[0-9]{1,2}"}
"""Digits of one value of a marker reply (default: a signed integer of up to 10 digits)."""
_MARKER_REPLY = {
    letter: re.compile(
        # not preceded by a value byte: a corrupted stale reply ("q,123c,4") is no marker; any
        # other byte may precede it (a late binary reply has no line end of its own)
        rb"(?<![0-9,\-])"
        + letter.lower().encode()
        + (rb"," + _MARKER_VALUE.get(letter, rb"-?[0-9]{1,10}")) * _REPLY_FIELDS[letter]
        + rb"\r\n"
    )
    for letter in _SYNC_MARKERS
}
"""The whole reply line of each marker command, as it is found in the raw bytes."""
_MARKER_WIRE_BYTES = 2 + 6
"""Wire bytes a marker adds to an exchange (``C\r``, ``c,NN\r\n``): its share of a deadline."""
_RTT_ALPHA, _RTT_BETA = 1.0 / 8.0, 1.0 / 4.0
"""Gains of the smoothed RTT and of its mean deviation (RFC 6298)."""
_POWER_SAVE_BELOW = 601
"""e-puck1 wheel speeds (steps/s) below which the motors' power save applies (``e_motors.c``)."""
_BINARY_KIND = "binary"
"""The unaccounted-try kind of every binary request (its reply has no letter)."""


class SerialLike(Protocol):
    """The part of a pyserial port the link uses (lets tests pass a scripted fake)."""

    @property
    def in_waiting(self) -> int:
        """Bytes ready to read without blocking."""
        ...

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, blocking at most the port's timeout."""
        ...

    def write(self, data: bytes, /) -> int | None:
        """Write all bytes."""
        ...

    def reset_input_buffer(self) -> None:
        """Discard received, unread bytes."""
        ...

    def close(self) -> None:
        """Close the port."""
        ...


PortFactory = Callable[[str, float], SerialLike]
"""Opens ``url`` with a read timeout (seconds) and returns the port; raises PortError."""


@dataclass(slots=True)
class RttEstimator:
    """Round-trip time of one kind of exchange, estimated as TCP does (RFC 6298).

    Samples are the time a first try took beyond the wire time of its bytes at 115200 baud (so
    one estimator serves a command whatever the length of its arguments and reply); retried
    requests are never sampled (Karn's rule: their reply may belong to an earlier try).
    ``srtt_s`` is the smoothed excess, ``rttvar_s`` its mean deviation; ``bound_s`` =
    ``srtt_s + 4 * rttvar_s`` is the excess a reply may take before it counts as lost.
    ``rx_bytes`` is the length of the last reply (for the wire time of the next one) and
    ``deadline_s`` the per-try deadline last derived from this estimate.
    """

    srtt_s: float = 0.0
    rttvar_s: float = 0.0
    samples: int = 0
    rx_bytes: int = 0
    deadline_s: float = 0.0

    def add(self, excess_s: float, rx_bytes: int) -> None:
        """Add one sample: a first try took ``excess_s`` beyond its wire time."""
        if self.samples == 0:
            self.srtt_s = excess_s
            self.rttvar_s = abs(excess_s) / 2.0
        else:
            self.rttvar_s += _RTT_BETA * (abs(self.srtt_s - excess_s) - self.rttvar_s)
            self.srtt_s += _RTT_ALPHA * (excess_s - self.srtt_s)
        self.samples += 1
        self.rx_bytes = rx_bytes

    @property
    def bound_s(self) -> float:
        """``srtt_s + 4 * rttvar_s``: the excess beyond which a reply is presumed lost."""
        return self.srtt_s + 4.0 * self.rttvar_s


@dataclass
class LinkStats:
    """Counters of what the link had to do to keep the conversation going.

    ``early_timeouts`` counts first tries that ended at the adaptive reply deadline (shorter than
    ``timeout``); ``syncs`` the marker exchanges that proved no late reply was still on its way
    (:meth:`EpuckLink._sync`). ``reply_deadline_s`` is the per-try deadline of the last request's
    first try and ``rtt`` the round-trip estimator per kind of exchange (transaction label).
    """

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    resyncs: int = 0
    reconnects: int = 0
    rejected_replies: int = 0
    resets_detected: int = 0
    discontinuities: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    early_timeouts: int = 0
    syncs: int = 0
    reply_deadline_s: float = 0.0
    rtt: dict[str, RttEstimator] = field(default_factory=dict)


@dataclass(frozen=True)
class Transaction:
    """One wire exchange (one attempt): what was sent, what came back, how long it took.

    ``retries`` is the attempt number within its request (0 for the first try); ``command`` is the
    command letter, ``"-Q"`` for binary Q, ``"handshake"`` or ``"resync"``.
    """

    t_ns: int
    tx: bytes
    rx: bytes
    rtt_ms: float
    retries: int
    ok: bool
    command: str


class _Status(Enum):
    OK = "ok"
    TIMEOUT = "timeout"
    GARBAGE = "garbage"
    NOT_FOUND = "not found"
    REJECTED = "rejected"
    UNCONFIRMED = "unconfirmed"  # a first reading, read again to confirm it (not a retry)
    RESYNCED = "resynced"  # a marker could not be sent: resynced instead, nothing sent


@dataclass(frozen=True)
class _NextTry:
    """How the next try of a request goes out after a lost or garbled reply."""

    adaptive: bool
    """It waits as long as round trips suggest (else the per-try timeout)."""
    free: bool
    """Ending at that adaptive deadline does not count against the retries."""
    marker: bool | None
    """A marker goes ahead of it; None after a resync: as the request needed from the start."""


@dataclass
class _Retry:
    """The state of one request's retry loop (:meth:`EpuckLink._exchange`).

    ``attempt`` counts the tries charged to the retries, ``number`` every try; ``answered`` the
    garbled or rejected replies (a budget of their own: the robot is answering); ``unconfirmed``
    the readings read again to confirm them (a third budget, one more than the retries: a robot
    that resets in every reply never confirms one); ``failures`` the tries in a row whose reply
    was lost or garbled.
    ``unsynced``: the next try needs a marker; ``needs_marker``: the request needed one from the
    start. ``quick``: the next try has the adaptive deadline, ``free``: ending at it is not
    charged. ``confirming``: the last try's reading is read again (the link's first reading).
    The rest describes the current try.
    """

    attempts: int
    per_try: float
    sample: bool
    """The request has the default timeout: its first try samples the RTT, and with
    ``adaptive_deadline`` its tries may have the adaptive deadline."""
    attempt: int = 0
    number: int = 0
    answered: int = 0
    unconfirmed: int = 0
    failures: int = 0
    not_found: int = 0
    unsynced: bool = False
    needs_marker: bool = False
    quick: bool = True
    free: bool = True
    confirming: bool = False
    t_first: float | None = None
    problems: list[str] = field(default_factory=list)
    kind: str = ""
    label: str = ""
    tx: bytes = b""
    t0: float = 0.0
    t_ns: int = 0
    heard: bool = False
    free_try: bool = True
    early: bool = False

    def more(self) -> bool:
        """True while the three budgets (lost replies, garbled or rejected ones, unconfirmed
        readings) last."""
        return (self.attempt < self.attempts and self.answered < self.attempts
                and self.unconfirmed <= self.attempts)

    def try_started(self, kind: str, label: str, tx: bytes, t0: float, t_ns: int) -> None:
        """A new try of ``kind`` goes out."""
        self.kind, self.label, self.tx, self.t0, self.t_ns = kind, label, tx, t0, t_ns
        self.heard = self.early = False
        self.free_try = self.free


class _Synced(Enum):
    OK = "ok"
    LOST = "lost"
    RESYNCED = "resynced"


@dataclass(slots=True)
class _Outcome:
    status: _Status
    rx: bytes
    reply: Any = None
    detail: str = ""


_Reader = Callable[[float], _Outcome]
"""A reply reader: reads and parses one reply by its deadline (link clock)."""


_REASONS = {
    errno.ENOENT: "no such device",
    errno.ENODEV: "no such device",
    errno.ENXIO: "no such device",
    errno.EACCES: "permission denied (is the user in the dialout group?)",
    errno.EPERM: "permission denied (is the user in the dialout group?)",
    errno.EBUSY: "busy (another program has it open)",
    errno.EAGAIN: "busy (another program has it open)",
    errno.ECONNREFUSED: "connection refused",
    errno.EHOSTUNREACH: "host unreachable",
}


def _reason(err: BaseException) -> str:
    code = getattr(err, "errno", None)
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    if isinstance(code, int) and code in _REASONS:
        return f"{_REASONS[code]} ({text})"
    return text


def open_serial_port(url: str, timeout: float) -> SerialLike:
    """Open ``url`` through ``serial.serial_for_url`` at 115200 8N1, exclusively where supported.

    Raises PortError naming the port and the reason (missing, permission, busy, bad URL).
    """
    kwargs: dict[str, Any] = {
        "baudrate": BAUD,
        "bytesize": serial.EIGHTBITS,
        "parity": serial.PARITY_NONE,
        "stopbits": serial.STOPBITS_ONE,
        "timeout": timeout,
        "write_timeout": max(1.0, timeout),
    }
    try:
        try:
            return serial.serial_for_url(url, exclusive=True, **kwargs)  # type: ignore[no-any-return]
        except TypeError:  # a handler whose constructor does not know 'exclusive'
            return serial.serial_for_url(url, **kwargs)  # type: ignore[no-any-return]
    except (serial.SerialException, OSError, ValueError) as err:
        raise PortError(f"{url}: cannot open: {_reason(err)}") from err


@dataclass
class LinkSettings:
    """Everything that tunes an :class:`EpuckLink` (times in seconds)."""

    timeout: float = 0.5
    """Per-try reply deadline (the longest; see ``adaptive_deadline``)."""
    retries: int = 3
    """Tries after lost replies (and as many after garbled or rejected ones)."""
    expected_dialect: str | None = None
    """Refuse a robot of the other dialect (``epuck1``/``epuck2``)."""
    max_speed: int | None = None
    """Clamp wheel speeds below the dialect's limit."""
    binary_steps: bool = False
    """``read_steps`` uses binary −Q (16-bit counters) instead of ASCII Q."""
    drain_s: float = 0.5
    """Drain after the handshake's opening bytes (§5.2)."""
    resync_drain_s: float = 0.1
    """Each of the two drains of a resync."""
    calibrate_timeout: float = 3.0
    """Per-try deadline of K (calibration blocks the firmware)."""
    stop_on_connect: bool = True
    """The handshake stops the robot (before V, and confirmed after it)."""
    auto_reconnect: bool = True
    """A failed port reconnects (``reconnect_attempts``) instead of raising."""
    reconnect_attempts: int = 3
    reconnect_delay_s: float = 0.5
    poll_s: float = 0.01
    """Read timeout of the port (at most ``timeout``): how often a blocked read looks again."""
    adaptive_deadline: bool = True
    """First tries wait SRTT + 4·RTTVAR beyond their wire time (RFC 6298), not ``timeout``."""
    deadline_floor_s: float = 0.05
    """The adaptive deadline is at least the wire time plus this."""
    deadline_samples: int = 8
    """Round trips sampled before the adaptive deadline applies."""
    power_save: str = "rate"
    """e-puck1 only: every D re-arms the motors' power-save cycle below 601 steps/s and delays
    the next step (docs/protocol.md, addendum). ``rate``: ``drive_and_read`` sends at most
    ``power_save_rate_hz`` Ds per second while a wheel is below 601 steps/s (reading the
    counters alone in between); ``deadband``: no D while no wheel speed changed by more than
    ``power_save_deadband``; ``off``: a D every cycle. On the modelled robot 10 Hz brings the
    sine's executed fitness from 0.97 back to 0.98–0.99 (``benchmarks/bench_power_save.py``) and
    does nothing when the link cycles slower than that (high latency); a 50 steps/s deadband
    does as well there but makes the follower oscillate at 80 ± 40 ms of latency."""
    power_save_deadband: int = 50
    """steps/s (``power_save`` ``deadband``)."""
    power_save_rate_hz: float = 10.0
    """(``power_save`` ``rate``)."""

    def __post_init__(self) -> None:
        if self.expected_dialect is not None and self.expected_dialect not in DIALECTS:
            raise ValueError(f"unknown dialect {self.expected_dialect!r}")
        if self.retries < 0 or self.timeout <= 0:
            raise ValueError("retries must be >= 0 and timeout > 0")
        if self.deadline_floor_s < 0 or self.deadline_samples < 1:
            raise ValueError("deadline_floor_s must be >= 0 and deadline_samples >= 1")
        if self.power_save not in ("off", "deadband", "rate"):
            raise ValueError(f"power_save {self.power_save!r}: off, deadband or rate")


def send_emergency_stop(port_url: str, dialect: str | None, *, repeat: int = 3) -> None:
    """Open ``port_url``, write :func:`codec.emergency_stop_bytes` ``repeat`` times without
    waiting for replies, close it.

    For whoever must stop the robot without a link (the supervisor when the link node died):
    the padding ends any binary command the dead link left cut short. Each repetition stands on
    its own, so one that a full e-puck1 receive ring garbled is followed by a whole one.
    Raises PortError when the port cannot be opened, LinkError when writing fails.
    """
    data = codec.emergency_stop_bytes(dialect) * max(1, repeat)
    port = open_serial_port(port_url, 0.05)
    try:
        port.write(data)
        flush = getattr(port, "flush", None)
        if callable(flush):
            flush()  # (a real port: until the bytes have left)
        time.sleep(0.05)
    except (serial.SerialException, OSError) as err:
        raise LinkError(f"{port_url}: emergency stop failed: {_reason(err)}") from err
    finally:
        with contextlib.suppress(Exception):
            port.close()


class EpuckLink:
    """Request/response link to one e-puck over any pyserial URL (one transaction in flight).

    ``open()`` does the §5.2 handshake (padded, the robot stopped first) and detects the
    dialect. Every operation is a request (:meth:`_exchange`) with a per-try deadline, up to
    ``retries`` retries after lost replies (and as many after garbled or rejected ones: the
    robot is answering), markers or the padding and a CR ahead of retries, a resync every third
    failure in a row, and validation (the right reply letter; step counters judged by the
    :class:`CounterChecker`). I/O failure reconnects (``auto_reconnect``), then raises
    :class:`LinkLostError`. Settings are one :class:`LinkSettings`; clocks, sleep and the port
    factory are injectable so tests run on a fake clock without sleeping.

    With ``adaptive_deadline`` the first try of a request waits only as long as the round trips
    of that kind of exchange suggest (RFC 6298's SRTT + 4·RTTVAR, sampled from first tries only:
    Karn's rule), at least its wire time plus ``deadline_floor_s``, at most ``timeout``; ending
    there does not count against ``retries``. A reply that was only late may then arrive during
    a later try: the link tracks which kinds of reply may still be on their way (``_suspect``),
    never reads a binary reply (which has no letter) while any may, and makes a marker exchange
    (:meth:`_sync`) before a request whose reply could be confused with a late one.
    """

    def __init__(
        self,
        url: str,
        settings: LinkSettings | None = None,
        *,
        on_transaction: Callable[[Transaction], None] | None = None,
        on_reset: Callable[[ResetEvent], None] | None = None,
        port_factory: PortFactory | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
        **changes: Any,
    ) -> None:
        self.url = url
        self.settings = replace(settings or LinkSettings(), **changes)
        """The link's settings (:class:`LinkSettings`; keyword arguments change single ones)."""
        self.on_transaction = on_transaction
        self.on_reset = on_reset
        self._port_factory: PortFactory = port_factory or open_serial_port
        self._clock = clock
        self._wall_ns = wall_clock_ns
        self._sleep = sleep
        self._lock = threading.RLock()
        self._port: SerialLike | None = None
        self._framer = LineFramer()
        self._lines: deque[bytes] = deque()
        self._pushback = b""  # read after a marker reply: the start of the next reply
        self._info: FirmwareInfo | None = None
        self._spec: DialectSpec | None = None
        self._in_handshake = False
        self._deadline: float | None = None  # the caller's bound on a handshake (link clock)
        self._binary_safe = False
        # kinds (ASCII letter, or _BINARY_KIND) of tries whose reply never came or came garbled
        # and may still be on its way; empty once a reply no such try can send has arrived
        self._suspect: set[str] = set()
        self.stats = LinkStats()
        self.last_commanded: tuple[int, int] = (0, 0)
        self._checker = CounterChecker(clock, wall_clock_ns)
        self._banner_tail = b""
        self._last_drive = -math.inf  # when drive_and_read last sent speeds
        # a try failed since the last valid reply: the firmware may be inside a cut-short
        # binary command, so a stop goes behind the padding
        self._faulted = True

    @property
    def timeout(self) -> float:
        """``settings.timeout``: the per-try reply deadline (the link node adapts it)."""
        return self.settings.timeout

    @timeout.setter
    def timeout(self, value: float) -> None:
        self.settings.timeout = value

    @property
    def resync_drain_s(self) -> float:
        """``settings.resync_drain_s`` (the link node adapts it)."""
        return self.settings.resync_drain_s

    @resync_drain_s.setter
    def resync_drain_s(self, value: float) -> None:
        self.settings.resync_drain_s = value

    def _poll_s(self) -> float:
        return min(self.settings.poll_s, self.settings.timeout)

    # ------------------------------------------------------------------ lifecycle

    @property
    def info(self) -> FirmwareInfo | None:
        """What the handshake found (None before ``open()``)."""
        return self._info

    @property
    def spec(self) -> DialectSpec:
        """Limits of the connected dialect (raises LinkError before ``open()``)."""
        if self._spec is None:
            raise LinkError(f"{self.url}: link is not open")
        return self._spec

    @property
    def is_open(self) -> bool:
        """True while a port is open."""
        return self._port is not None

    @property
    def port(self) -> SerialLike | None:
        """The underlying port object (e.g. ``port.simulator`` for ``epucksim://``)."""
        return self._port

    def open(self, *, deadline: float | None = None) -> FirmwareInfo:
        """Open the port and do the handshake; returns the detected firmware.

        ``deadline`` (the link's clock, ``time.monotonic`` by default) bounds the whole
        handshake: past it the link gives up (NotAnEpuckError) whatever its retries.
        """
        with self._lock:
            if self._port is not None:
                assert self._info is not None
                return self._info
            self._port = self._port_factory(self.url, self._poll_s())
            try:
                info = self._bounded_handshake(deadline)
            except BaseException:
                self._close_port()
                raise
        self._flush_events()
        return info

    def close(self) -> None:
        """Close the port (idempotent). Does not stop the robot: call ``stop()`` first."""
        with self._lock:
            self._close_port()

    def __enter__(self) -> EpuckLink:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def reconnect(self, *, deadline: float | None = None) -> FirmwareInfo:
        """Close, reopen and handshake again (``reconnect_attempts`` tries), re-basing odometry.

        ``deadline`` (the link's clock) bounds every attempt, handshakes included: no attempt
        starts after it and none outlasts it by more than one port read. Raises LinkLostError
        when every attempt failed or the deadline passed.
        """
        with self._lock:
            last_error: Exception | None = None
            info: FirmwareInfo | None = None
            attempt = 0
            for attempt in range(max(1, self.settings.reconnect_attempts)):
                self._close_port()
                if attempt:
                    delay = self.settings.reconnect_delay_s
                    if deadline is not None:
                        delay = min(delay, deadline - self._clock())
                    if delay > 0:
                        self._sleep(delay)
                if deadline is not None and self._clock() >= deadline:
                    break
                try:
                    self._port = self._port_factory(self.url, self._poll_s())
                    self._checker.rebase_pending = True
                    info = self._bounded_handshake(deadline)
                except LinkError as err:
                    last_error = err
                    continue
                self.stats.reconnects += 1
                break
            if info is None:
                self._close_port()
                raise LinkLostError(
                    f"{self.url}: robot unreachable after {attempt + 1} reconnect "
                    f"attempt{'s' if attempt else ''}: {last_error or 'deadline passed'}"
                ) from last_error
        self._flush_events()
        return info

    def _bounded_handshake(self, deadline: float | None) -> FirmwareInfo:
        """:meth:`_handshake` with every request and drain of it ending by ``deadline``."""
        self._deadline = deadline
        try:
            return self._handshake()
        finally:
            self._deadline = None

    def _flush_events(self) -> None:
        """Call ``on_reset`` for queued events, outside any read in progress."""
        while self._checker.events:
            event = self._checker.events.pop(0)
            if self.on_reset is not None:
                self.on_reset(event)

    def _close_port(self) -> None:
        port, self._port = self._port, None
        self._framer.clear()
        self._lines.clear()
        self._binary_safe = False
        self._suspect.clear()
        self._pushback = b""
        if port is not None:
            with contextlib.suppress(Exception):  # closing a dead port must not raise
                port.close()

    # ------------------------------------------------------------------ handshake

    def _handshake(self) -> FirmwareInfo:
        """§5.2: drain, ``\\r``, drain, ``V\\r``, read 1 or 2 lines, detect the dialect."""
        self._in_handshake = True
        try:
            info = self._handshake_exchange()
        except (serial.SerialException, OSError) as err:
            raise PortError(f"{self.url}: port failed during handshake: {_reason(err)}") from err
        finally:
            self._in_handshake = False
        expected = self.settings.expected_dialect
        if expected is not None and info.dialect != expected:
            raise NotAnEpuckError(
                f"{self.url}: expected an {expected} but the firmware is "
                f"{info.version_text!r} ({info.dialect})"
            )
        self._info = info
        spec = DIALECTS[info.dialect]
        self._checker.configure(spec, 16 if self.settings.binary_steps else spec.ascii_counter_bits)
        self._spec = spec
        self._binary_safe = not self._suspect  # a late V line may follow: no binary yet
        if self.settings.stop_on_connect:
            self._in_handshake = True
            try:
                self.stop()
            except LinkError as err:  # (before OSError: a LinkTimeoutError is one too)
                raise NotAnEpuckError(f"{self.url}: no reply to S after V: {err}") from err
            except (serial.SerialException, OSError) as err:
                raise PortError(
                    f"{self.url}: port failed during handshake: {_reason(err)}"
                ) from err
            finally:
                self._in_handshake = False
        return info

    def _handshake_exchange(self) -> FirmwareInfo:
        """§5.2 with the padding first: zeros (end any cut-short binary command), ``\r`` and,
        with ``stop_on_connect``, ``S\r`` (the robot stops before anything else), a drain, then
        ``V\r`` until a version reply comes.

        A V reply that comes late (after its try's deadline) is taken by a later try: the tries
        after the first are sent without draining, behind the padding and a ``\r``, and the
        reader keeps what it has read of the reply across tries.
        """
        port = self._require_port()
        with contextlib.suppress(serial.SerialException, OSError):
            if port.in_waiting:
                self._read_chunk(0)  # notes a banner waiting there (a reset) before we drop it
        with contextlib.suppress(AttributeError, NotImplementedError):
            port.reset_input_buffer()
        self._framer.clear()
        self._lines.clear()
        t0 = self._clock()
        t_ns = self._wall_ns()
        stop = codec.encode_stop() if self.settings.stop_on_connect else b""
        opening = self._padding() + b"\r" + stop
        self._write(opening)
        self._emit("handshake", opening, self._drain(self.settings.drain_s), t_ns, t0, 0, True)
        self._framer.clear()
        self._lines.clear()
        self._suspect.clear()
        received = bytearray()
        problem = "no reply"
        first: list[bytes] = []  # the reply's first line, once read (kept across tries)
        attempts = 0
        for attempts in range(1, self.settings.retries + 2):
            if self._past_deadline():
                problem = "deadline passed"
                break
            tx = codec.encode_version()
            if attempts > 1:
                tx = self._padding() + b"\r" + tx
            t0 = self._clock()
            t_ns = self._wall_ns()
            self._write(tx)
            outcome = self._read_version(self._try_deadline(t0 + self.settings.timeout), first)
            received += outcome.rx
            ok = outcome.status is _Status.OK
            self._emit("handshake", tx, outcome.rx, t_ns, t0, attempts - 1, ok)
            if ok:
                self._faulted = False
                return outcome.reply  # type: ignore[no-any-return]
            self._suspect.add("V")  # its reply may still come, during a later try
            problem = outcome.detail or outcome.status.value
            if outcome.status is _Status.GARBAGE:
                first.clear()
        shown = bytes(received[:48])
        got = f"; got {shown!r}" + ("…" if len(received) > 48 else "") if received else ""
        raise NotAnEpuckError(
            f"{self.url} does not answer like an e-puck ({problem} to V after "
            f"{attempts} attempt{'s' if attempts != 1 else ''}{got})"
        )

    def _read_version(self, deadline: float, first: list[bytes]) -> _Outcome:
        """Read a V reply by ``deadline``; ``first`` holds its first line once read (a reply
        that straddles two tries is completed by the second)."""
        rx = bytearray()
        while True:
            while self._lines:
                line = self._lines.popleft()
                if codec.is_banner_line(line) or codec.is_command_not_found(line):
                    continue
                if not first:
                    if line.startswith(b"v,"):
                        try:
                            info = codec.detect_dialect([line])
                        except ProtocolError as err:
                            return _Outcome(_Status.GARBAGE, bytes(rx), detail=_short(err))
                        first.append(line)
                        if info.reply_lines == 1:
                            self._finish_line(rx, deadline)
                            return _Outcome(_Status.OK, bytes(rx), info)
                        continue
                    if _looks_like_reply(line) or line.startswith(b"HW version"):
                        continue  # a late reply to something else, or an earlier V's end
                    return _Outcome(_Status.GARBAGE, bytes(rx), detail="garbage")
                if line.startswith(b"v,"):  # a second V reply (an earlier try's): start again
                    first[:] = [line]
                    continue
                try:
                    info = codec.detect_dialect([first[0], line])
                except ProtocolError as err:
                    return _Outcome(_Status.GARBAGE, bytes(rx), detail=_short(err))
                self._finish_line(rx, deadline)
                return _Outcome(_Status.OK, bytes(rx), info)
            if self._clock() >= deadline:
                return _Outcome(_Status.TIMEOUT, bytes(rx), detail="no reply")
            want = _bytes_still_due(
                self._framer.pending,
                rx[-1:] == b"\r",
                b"v",
                0,
                _MIN_REPLY_LEN["V"] if not first else 3,
            )
            chunk = self._read_chunk(want)
            rx += chunk
            self._lines.extend(self._framer.feed(chunk))

    def _padding(self) -> bytes:
        """:func:`codec.padding` of the connected dialect (before the handshake: the expected
        one, else the longest of both)."""
        spec = self._spec
        return codec.padding(spec.name if spec is not None else self.settings.expected_dialect)

    def _past_deadline(self) -> bool:
        """True once the caller's deadline on a handshake or reconnect has passed."""
        return self._deadline is not None and self._clock() >= self._deadline

    def _try_deadline(self, deadline: float) -> float:
        """A try's own deadline, no later than the caller's (:meth:`_bounded_handshake`)."""
        return deadline if self._deadline is None else min(deadline, self._deadline)

    # ------------------------------------------------------------------ transport helpers

    def _require_port(self) -> SerialLike:
        if self._port is None:
            raise LinkError(f"{self.url}: link is not open")
        return self._port

    def _write(self, data: bytes) -> None:
        self._require_port().write(data)
        self.stats.bytes_sent += len(data)

    def _read_chunk(self, want: int, *, exact: bool = False) -> bytes:
        """Read what is waiting, or block (≤ poll_s) for at least ``want`` bytes; with
        ``exact`` (and ``want`` > 0) just block for ``want`` bytes, without asking the port what
        is waiting (a system call on a real port): for a reply of a known length, whatever
        follows it is left for the discard before the next request."""
        if self._pushback:  # already read (and looked at for the banner) with a marker reply
            data, self._pushback = self._pushback, b""
            return data
        port = self._require_port()
        size = want if exact and want > 0 else max(port.in_waiting, want, 1)
        data = port.read(size)
        if data:
            self.stats.bytes_received += len(data)
            # look for the banner across chunk boundaries, once per occurrence; the marker has
            # one "W", its first byte: a marker split by a chunk boundary starts at the last W
            # of the kept tail, and a chunk without a W can only continue one
            tail = self._banner_tail
            if tail or b"W" in data:
                tail += data
                if _WELCOME in tail:
                    self._note_reset("banner")
                    tail = tail[tail.rindex(_WELCOME) + len(_WELCOME) :]
                tail = tail[-len(_WELCOME) :]
                start = tail.rfind(b"W")
                self._banner_tail = tail[start:] if start >= 0 else b""
        return bytes(data)

    def _finish_line(self, rx: bytearray, deadline: float) -> None:
        """The reply's last line ended in ``\r``: read its ``\n`` too (one byte time later).

        Then the reply is whole in ``rx`` and nothing of it is still arriving when the next
        request goes out. A device that ends lines with a bare ``\r`` costs one port timeout.
        """
        if rx[-1:] == b"\r" and self._clock() < deadline:
            chunk = self._read_chunk(1)
            rx += chunk
            self._lines.extend(self._framer.feed(chunk))

    def _drain(self, duration: float) -> bytes:
        """Read and keep everything that arrives during ``duration`` seconds."""
        received = bytearray()
        end = self._try_deadline(self._clock() + duration)
        port = self._require_port()
        while True:
            remaining = end - self._clock()
            if remaining <= 0:
                return bytes(received)
            if port.in_waiting:
                received += self._read_chunk(0)
            else:  # poll: a blocking read could overshoot a short drain by the port timeout
                self._sleep(min(remaining, 0.001))

    def _resync(self, duration: float, *, count: bool = True, label: str = "resync") -> None:
        """Drain, send the padding and a single ``\\r`` (end any cut-short binary command and
        any half-received ASCII line), drain again."""
        t0 = self._clock()
        t_ns = self._wall_ns()
        rx = self._drain(duration)
        tx = self._padding() + b"\r"
        self._write(tx)
        rx += self._drain(duration)
        self._framer.clear()
        self._lines.clear()
        self._pushback = b""
        # after a bare \r the firmware takes the next byte as the start of an ASCII line (§5.1)
        self._binary_safe = False
        if count:
            self.stats.resyncs += 1
        self._emit(label, tx, rx, t_ns, t0, 0, True)

    def _discard_stale(self) -> None:
        """Before a request: drop leftover lines and bytes (late replies); note banners."""
        port = self._require_port()
        self._pushback = b""
        if port.in_waiting:
            self._read_chunk(0)
        if self._lines:
            self._lines.clear()
        self._framer.clear()

    def _emit(
        self, command: str, tx: bytes, rx: bytes, t_ns: int, t0: float, attempt: int, ok: bool
    ) -> None:
        if self.on_transaction is not None:
            rtt_ms = (self._clock() - t0) * 1000.0
            self.on_transaction(Transaction(t_ns, tx, rx, rtt_ms, attempt, ok, command))

    # ------------------------------------------------------------------ the retry state machine

    def _exchange(
        self,
        command: str,
        build: Callable[[], tuple[bytes, str, _Reader]],
        *,
        timeout: float | None = None,
        judge: Callable[[_Outcome, float, float, float], _Outcome] | None = None,
    ) -> Any:
        """Run one request with deadlines, retries, markers, resyncs and reconnects; return the
        reply (validated by ``judge(outcome, t_attempt, t_first, t_rx)`` when given).

        Each turn of the loop is one try (:meth:`_try`); what it came to moves the request's
        :class:`_Retry` state on (:meth:`_after_try`), which decides how the next try goes out.
        """
        try:
            with self._lock:
                self._require_port()
                per_try = self.settings.timeout if timeout is None else timeout
                state = _Retry(self.settings.retries + 1, per_try, timeout is None)
                while state.more() and not self._past_deadline():
                    try:
                        outcome = self._try(state, build, judge)
                    except (serial.SerialException, OSError) as err:
                        self._on_port_error(state, err)
                        continue
                    if outcome.status is _Status.OK:
                        self.stats.transactions += 1
                        self._faulted = False
                        return outcome.reply
                    self._after_try(state, outcome)
                self.stats.transactions += 1
                if state.not_found == state.attempts:
                    raise ProtocolError(
                        f"{self.url}: firmware does not know {command}", b"z,Command not found"
                    )
                raise LinkTimeoutError(
                    f"{self.url}: no valid reply to {command} after {state.number} attempts "
                    f"({', '.join(state.problems)})"
                )
        finally:
            if self._checker.events:
                self._flush_events()

    def _try(
        self,
        state: _Retry,
        build: Callable[[], tuple[bytes, str, _Reader]],
        judge: Callable[[_Outcome, float, float, float], _Outcome] | None,
    ) -> _Outcome:
        """One try of a request: write it (behind a marker, or the padding and a CR, as
        ``state`` says), read its reply by the try's deadline, judge it, record it."""
        if state.number and not state.confirming:
            self.stats.retries += 1
        plain, state.confirming = state.confirming, False
        tx, label, reader = build()
        kind = _BINARY_KIND if label[0] == "-" else label
        if state.number == 0:  # a late reply to an earlier request could pass for its own
            state.unsynced = state.needs_marker = bool(self._suspect) and kind in self._suspect
        t0 = self._clock()
        state.t_first = t0 if state.t_first is None else state.t_first
        state.try_started(kind, label, tx, t0, self._wall_ns())
        marked = bool(self._suspect) and (state.unsynced or kind == _BINARY_KIND)
        wire = len(tx) + (_MARKER_WIRE_BYTES + len(self._padding()) if marked else 0)
        deadline = self._try_deadline(t0 + self._deadline_s(state, label, wire))
        if marked:
            synced, state.heard = self._sync(deadline, tx)
            if synced is _Synced.RESYNCED:
                return _Outcome(_Status.RESYNCED, b"", detail="resynced")
            if synced is _Synced.LOST:
                return _Outcome(_Status.TIMEOUT, b"", detail="no marker reply")
            state.unsynced = state.needs_marker = False
        elif state.failures % 3 and kind != _BINARY_KIND and not plain:  # (3rd: resynced)
            # an ASCII retry: the padding and a bare CR end any cut-short binary command and
            # any half-received line first (§5.2), in the same write (no drains)
            self._discard_stale()
            resync = self._padding() + b"\r"
            self._write(resync + tx)
            self.stats.resyncs += 1
            self._emit("resync", resync, b"", state.t_ns, t0, 0, True)
        else:
            self._discard_stale()
            self._write(tx)
        outcome = reader(deadline)
        if outcome.status is _Status.OK:
            if state.number == 0 and state.sample and not marked:  # Karn: first tries only
                estimator = self.stats.rtt.setdefault(label, RttEstimator())
                rx_bytes = len(outcome.rx)
                estimator.add(self._clock() - t0 - (len(tx) + rx_bytes) * _BYTE_S, rx_bytes)
            if judge is not None:
                outcome = judge(outcome, t0, state.t_first, self._clock())
            self._account(kind)
        ok = outcome.status is _Status.OK
        self._emit(label, tx, outcome.rx, state.t_ns, t0, state.number, ok)
        if ok and kind != _BINARY_KIND:
            self._binary_safe = True  # the firmware's parser is idle again
        return outcome

    def _deadline_s(self, state: _Retry, label: str, wire_bytes: int) -> float:
        """A try's reply deadline (seconds after it starts): the adaptive one while ``state``
        allows it (:meth:`_reply_deadline`), else the per-try timeout."""
        deadline_s = state.per_try
        if state.quick:
            estimator = self.stats.rtt.get(label)
            if self.settings.adaptive_deadline and state.sample and estimator is not None:
                deadline_s = self._reply_deadline(estimator, wire_bytes, state.per_try)
            if state.number == 0:
                self.stats.reply_deadline_s = deadline_s
        state.early = deadline_s < state.per_try
        return deadline_s

    def _after_try(self, state: _Retry, outcome: _Outcome) -> None:
        """Move the retry state on after a try that brought no valid reply."""
        status = outcome.status
        lost = (_Status.TIMEOUT, _Status.GARBAGE, _Status.RESYNCED)
        self._faulted = self._faulted or status in lost
        if status is _Status.RESYNCED:  # nothing was sent: not a try of the retries
            state.problems.append("no marker reply")
            state.quick = state.free = False
            state.number += 1
            return
        state.problems.append(outcome.detail or status.value)
        if status is _Status.TIMEOUT or status is _Status.GARBAGE:
            if status is _Status.TIMEOUT:
                self.stats.timeouts += 1
                if state.early:  # retried with the full timeout, not counted as a retry
                    self.stats.early_timeouts += 1
                    state.attempt -= state.free_try
            else:
                self.stats.rejected_replies += 1
                state.answered += 1
                state.attempt -= 1
            self._suspect.add(state.kind)
            state.failures += 1
            state.heard = state.heard or bool(outcome.rx)
            plan = self._next_try(state.failures, state.heard, state.kind)
            state.quick, state.free = plan.adaptive, plan.free
            state.unsynced = state.needs_marker if plan.marker is None else (
                state.unsynced or plan.marker
            )
        else:
            state.quick = state.free = False
            if status is _Status.REJECTED:
                self.stats.rejected_replies += 1
                state.answered += 1
                state.attempt -= 1
            elif status is _Status.UNCONFIRMED:
                state.unconfirmed += 1
                state.attempt -= 1
                state.confirming = True
            elif status is _Status.NOT_FOUND:
                state.not_found += 1
        state.attempt += 1
        state.number += 1

    def _on_port_error(self, state: _Retry, err: BaseException) -> None:
        """The port failed during a try: reconnect (its handshake stops the robot), or raise."""
        self._faulted = True
        self._emit(state.label, state.tx, b"", state.t_ns, state.t0, state.number, False)
        if self._in_handshake:
            raise err
        if not self.settings.auto_reconnect:
            raise LinkError(f"{self.url}: port failed: {_reason(err)}") from err
        state.problems.append("port lost")
        self.reconnect()
        state.t_first = None
        state.quick = state.free = False
        state.attempt += 1
        state.number += 1

    def _next_try(self, failures: int, heard: bool, kind: str) -> _NextTry:
        """How the next try of a request goes out after ``failures`` tries in a row lost or
        garbled their reply (of ``kind``).

        The retry goes at once, without the resync's drains: a binary one right behind a marker
        (one write, one round trip; a binary reply has no letter to tell a late one by), an ASCII
        one right behind the padding and a bare CR (a late reply to an earlier try of the same
        request may serve it; the next request of that kind is preceded by a marker). The first
        retry waits as long as round trips suggest and ending early does not count (a silent
        robot is still waited for as long as before); later ones have the adaptive deadline only
        while the robot is talking (bytes came). Every third failure in a row, and any later one
        while the robot is silent (a reboot, an outage), resyncs (§5.2: drains, padding and a
        bare CR; binary is unsafe after it, so the tries after it are ASCII).
        """
        if failures % 3 == 0 or (failures > 1 and not heard):
            self._resync(self.settings.resync_drain_s)
            return _NextTry(adaptive=heard, free=False, marker=None)
        return _NextTry(adaptive=failures == 1 or heard, free=failures == 1,
                        marker=kind == _BINARY_KIND)

    def _reply_deadline(self, estimator: RttEstimator, tx_bytes: int, timeout: float) -> float:
        """Per-try reply deadline (seconds after the write) of a first try of the estimator's
        kind of exchange, sending ``tx_bytes``.

        SRTT + 4·RTTVAR of this kind of exchange beyond its wire time, within [wire time +
        ``deadline_floor_s``, ``timeout``]; ``timeout`` until ``deadline_samples`` samples.
        """
        if estimator.samples < self.settings.deadline_samples:
            return timeout
        wire = (tx_bytes + estimator.rx_bytes) * _BYTE_S
        deadline = min(timeout, wire + max(self.settings.deadline_floor_s, estimator.bound_s))
        estimator.deadline_s = deadline
        return deadline

    def _account(self, kind: str) -> None:
        """A reply of ``kind`` came: replies to earlier tries have come or are lost (the firmware
        answers in order), unless an earlier try of the same kind is unaccounted (it may be its
        reply, and then this try's is still on its way)."""
        if self._suspect and kind not in self._suspect:
            self._suspect.clear()

    def _sync(self, deadline: float, request: bytes = b"") -> tuple[_Synced, bool]:
        """Marker exchange: a query whose reply letter no unaccounted try can produce.

        Everything before its reply is stale and skipped; once it came, every earlier reply has
        come or is lost (the firmware answers in order). Runs before a request whose reply a
        late one could pass for (a binary request, or an ASCII one of a kind still unaccounted),
        as one of its tries. ``request`` goes out in the same write, right behind the marker:
        the bytes after the marker's reply are the start of its reply (left for its reader),
        and the pair costs one round trip. Returns ``OK`` when synchronised, ``LOST`` when the
        marker's reply did not come by ``deadline`` (``request`` was sent), ``RESYNCED`` when
        every marker letter was suspect (resynced instead, ``request`` not sent); and whether any
        bytes came.
        """
        letter = next((c for c in _SYNC_MARKERS if c not in self._suspect), None)
        if letter is None:  # every marker may have a late reply on its way: start over,
            # draining for as long as a reply may be late (the full per-try timeout)
            self._resync(max(self.settings.drain_s, self.settings.timeout))
            self._suspect.clear()
            return _Synced.RESYNCED, False
        tx = codec.encode_ascii(letter)
        t0 = self._clock()
        t_ns = self._wall_ns()
        self._discard_stale()
        tx = self._padding() + tx  # a binary try before it may have been cut short
        self._write(tx + request)
        outcome = self._read_marker(letter, deadline)
        ok = outcome.status is _Status.OK
        self._emit("sync", tx, outcome.rx, t_ns, t0, 0, ok)
        if ok:
            self.stats.syncs += 1
            self._suspect.clear()
            return _Synced.OK, True
        self._suspect.add(letter)
        return _Synced.LOST, bool(outcome.rx)

    def _read_marker(self, letter: str, deadline: float) -> _Outcome:
        """Read raw bytes until the reply line of the marker ``letter``; everything before it is
        stale (skipped, one rejected reply per line), everything after it is left in
        ``_pushback`` for the reader of the request that followed the marker."""
        pattern = _MARKER_REPLY[letter]
        rx = bytearray()
        last_look = False
        want = 5  # the shortest marker reply, c,N\r\n
        while True:
            if self._clock() >= deadline:
                if last_look or not self._require_port().in_waiting:
                    stale = bytes(rx)
                    self.stats.rejected_replies += stale.count(b"\n") or bool(stale)
                    return _Outcome(_Status.TIMEOUT, stale, detail="no marker reply")
                last_look, want = True, 0  # what came by the deadline still counts
            seen = len(rx)
            rx += self._read_chunk(want)
            # a marker reply is at most 2 + 11 * fields + 2 bytes: look where a new one can be
            match = pattern.search(rx, max(0, seen - 96))
            if match is not None:
                stale = bytes(rx[: match.start()])
                self.stats.rejected_replies += stale.count(b"\n") or bool(stale)
                self._pushback = bytes(rx[match.end() :])
                self._lines.clear()
                self._framer.clear()
                return _Outcome(_Status.OK, bytes(rx[: match.end()]))

    def _ascii_reader(self, command: str, n_lines: int) -> _Reader:
        """The reader of the ``n_lines``-line ASCII reply to ``command``: skips banner lines
        and late replies to other commands, reads until the last line has ended."""
        letter = command.lower().encode()
        min_len = _MIN_REPLY_LEN.get(command, 3)
        fields = _REPLY_FIELDS.get(command, 0) if n_lines == 1 else 0
        dialect = self._info.dialect if self._info is not None else None
        lines = self._lines

        def read(deadline: float) -> _Outcome:
            rx = bytearray()
            got: list[bytes] = []
            last_look = False
            while True:
                while lines:
                    line = lines.popleft()
                    if codec.is_banner_line(line):
                        continue
                    if not got:
                        if codec.is_command_not_found(line):
                            self._finish_line(rx, deadline)
                            return _Outcome(_Status.NOT_FOUND, bytes(rx), CommandNotFound())
                        if line[:1] != letter or line[1:2] not in (b"", b","):
                            if _looks_like_reply(line):
                                self.stats.rejected_replies += 1
                                continue  # a late reply to an earlier command
                            return _Outcome(_Status.GARBAGE, bytes(rx), detail="garbage")
                    got.append(line)
                    if len(got) == n_lines:
                        try:
                            reply = codec.parse_reply(command, got, dialect=dialect)
                        except ProtocolError as err:
                            return _Outcome(_Status.GARBAGE, bytes(rx), detail=_short(err))
                        self._finish_line(rx, deadline)
                        return _Outcome(_Status.OK, bytes(rx), reply)
                if self._clock() < deadline:
                    # ask for all the reply must still contain: one wake-up, not one per byte
                    want = _bytes_still_due(
                        self._framer.pending, rx[-1:] == b"\r", letter,
                        fields if not got else 0, min_len if not got else 3,
                    )
                elif last_look or not (self._pushback or self._require_port().in_waiting):
                    return _Outcome(_Status.TIMEOUT, bytes(rx), detail="timeout")
                else:  # bytes that came by the deadline count (the caller may have been late)
                    last_look, want = True, 0
                chunk = self._read_chunk(want)
                rx += chunk
                lines.extend(self._framer.feed(chunk))

        return read

    def _binary_reader(self, size: int) -> _Reader:
        """The reader of a fixed-size binary reply: exactly ``size`` bytes by the deadline."""

        def read(deadline: float) -> _Outcome:
            rx = b""
            last_look = False
            while len(rx) < size:
                want = size - len(rx)
                if self._clock() >= deadline:
                    if last_look or not (self._pushback or self._require_port().in_waiting):
                        return _Outcome(_Status.TIMEOUT, rx, detail="timeout")
                    last_look, want = True, 0  # bytes that came by the deadline count
                rx += self._read_chunk(want, exact=True)
            if len(rx) > size or _WELCOME in rx:
                return _Outcome(_Status.GARBAGE, rx, detail="binary reply too long")
            return _Outcome(_Status.OK, rx, rx)

        return read

    # ------------------------------------------------------------------ public requests

    def request(self, command: str, *args: int, timeout: float | None = None) -> Reply:
        """Send one ASCII command and return its validated reply (retried, resynced).

        Raises LinkTimeoutError when no valid reply came within the retries, ProtocolError when
        the firmware answered every attempt with ``z,Command not found``.
        """
        tx = codec.encode_ascii(command, *args)
        n_lines = codec.expected_reply_lines(command, self._info)
        if command == "K" and timeout is None:
            timeout = self.settings.calibrate_timeout
        reader = self._ascii_reader(command, n_lines)
        reply: Reply = self._exchange(command, lambda: (tx, command, reader), timeout=timeout)
        return reply

    def _clamp_speeds(self, left: float, right: float) -> tuple[int, int]:
        """Wheel speeds as integers within the dialect's limit and ``max_speed``."""
        limit = self.spec.speed_limit
        if self.settings.max_speed is not None:
            limit = min(limit, abs(int(self.settings.max_speed)))
        if type(left) is int and type(right) is int and -limit <= left <= limit >= right >= -limit:
            return (left, right)  # what the rounding and clamping below give for these
        return (
            int(max(-limit, min(limit, round(left)))),
            int(max(-limit, min(limit, round(right)))),
        )

    def set_speeds(self, left: float, right: float) -> None:
        """D: set wheel speeds in steps/s, clamped to the dialect's limit and ``max_speed``."""
        clamped = self._clamp_speeds(left, right)
        self._commanded("D", clamped)
        self.last_commanded = clamped

    def drive_and_read(self, left: float, right: float) -> OdometerReading:
        """Set the wheel speeds and read the step counters in **one** round trip.

        One binary packet ``−D l r −Q 0x00`` (as ROS1 and the Webots plugin do) answered by the
        4-byte counters: a control cycle costs one link latency instead of two. The counters are
        validated like :meth:`read_steps`. A lost or garbled reply is retried with the same
        packet right behind a marker (:meth:`_sync`, one write); only after a full resync (a bare
        CR, after which binary would be swallowed, §5.1: every third failure in a row) is the
        retry an ASCII ``Q``, and the speeds then count as old or new until the next cycle sends
        them again; with binary unsafe from the start it falls back to ASCII ``D`` then ``Q``.
        """
        clamped = self._clamp_speeds(left, right)
        with self._lock:
            if self._keeps_speeds(clamped):
                return self._exchange("-Q", self._build_binary_steps, judge=self._judge_steps)
            self._last_drive = self._clock()
            if not self._binary_safe:
                self._commanded("D", clamped)
                self.last_commanded = clamped
                return self.read_steps()
            set_speed = codec.binary_command("D", codec.pack_int16_pair(*clamped))
            binary_tx = codec.encode_binary(set_speed, codec.binary_command("Q"))
            binary_reader = self._binary_reader(4)
            ascii_tx = codec.encode_get_steps()
            ascii_reader = self._ascii_reader("Q", 1)
            labels: list[str] = []

            def build() -> tuple[bytes, str, _Reader]:
                if labels:
                    # a retry: an earlier try's D may have been executed (its reply lost or
                    # rejected), so since t0 the wheels turn at the old or at the new speeds;
                    # judging the retry's counters by the old ones alone rejects true readings
                    self._checker.note_speeds(t0, self._clock(), either)
                label = "-D-Q" if self._binary_safe else "Q"
                labels.append(label)
                if label == "Q":
                    return ascii_tx, label, ascii_reader
                return binary_tx, label, binary_reader

            either = self._checker.either(clamped)
            t0 = self._clock()
            try:
                reading: OdometerReading = self._exchange(
                    "-D-Q", build, judge=self._judge_steps
                )
            except BaseException:
                self._checker.note_speeds(t0, self._clock(), either)  # may or may not have run
                raise
            sent = labels[-1] == "-D-Q"
            self._checker.note_speeds(t0, self._clock(), clamped if sent else either)
            if sent:
                self.last_commanded = clamped
            return reading

    def _keeps_speeds(self, wanted: tuple[int, int]) -> bool:
        """True when ``drive_and_read`` leaves the speeds as they are, for the e-puck1's power
        save (``settings.power_save``): some wheel below 601 steps/s, no start or stop."""
        answer = self.settings.power_save
        sent = self.last_commanded
        if answer == "off" or self._spec is None or self._spec.name != "epuck1":
            return False
        if wanted == sent or 0 in wanted or 0 in sent or not self._binary_safe:
            return False
        if min(abs(v) for v in (*wanted, *sent)) >= _POWER_SAVE_BELOW:
            return False
        if answer == "deadband":
            band = self.settings.power_save_deadband
            return all(abs(w - s) <= band for w, s in zip(wanted, sent, strict=True))
        return self._clock() - self._last_drive < 1.0 / self.settings.power_save_rate_hz

    def _build_binary_steps(self) -> tuple[bytes, str, _Reader]:
        if self._binary_safe:
            return _Q_BINARY, "-Q", self._binary_reader(4)
        return _Q_ASCII, "Q", self._ascii_reader("Q", 1)

    def stop(self) -> None:
        """S: both motors to 0 (and the ring LEDs off), confirmed by the robot's ``s``.

        ``S`` goes out at once, behind the padding and a ``\\r`` after a fault (whatever state
        it left the firmware's parser in), and again so padded every reply deadline without
        waiting for the earlier ones' replies, until an ``s`` comes
        (:meth:`_stop_until_confirmed`): a lost reply delays the confirmation, never the stop.
        Raises LinkTimeoutError when no ``s`` came within ``timeout`` × (``retries`` + 1).
        """
        with self._lock:
            either = self._checker.either((0, 0))
            t0 = self._clock()
            try:
                self._stop_until_confirmed()
            except BaseException:
                self._checker.note_speeds(t0, self._clock(), either)  # may or may not have run
                raise
            finally:
                if self._checker.events:
                    self._flush_events()
            self._checker.note_speeds(t0, self._clock(), (0, 0))
        self.last_commanded = (0, 0)

    def _stop_until_confirmed(self) -> None:
        """Write S (padded first), re-send it every reply deadline, return at the first ``s``."""
        try:
            port = self._require_port()
            self._discard_stale()
            estimator = self.stats.rtt.get("S")
            stop = codec.encode_stop()
            interval = self.settings.timeout
            if self.settings.adaptive_deadline and estimator is not None:
                interval = self._reply_deadline(estimator, len(stop), self.settings.timeout)
            t0 = self._clock()
            t_ns = self._wall_ns()
            end = self._try_deadline(t0 + self.settings.timeout * (self.settings.retries + 1))
            tx = bytearray((self._padding() + b"\r" if self._faulted else b"") + stop)
            self._write(bytes(tx))
            sends, next_send = 1, t0 + interval
            rx = bytearray()
            while True:
                chunk = self._read_chunk(3)
                rx += chunk
                if any(line == b"s" for line in self._framer.feed(chunk)):
                    self._finish_line(rx, end)  # its \n too: nothing of it left unread
                    break
                now = self._clock()
                if now >= end and (not port.in_waiting or now >= end + self.settings.timeout):
                    self._faulted = True
                    self.stats.timeouts += 1
                    self._suspect.add("S")
                    self._emit("S", bytes(tx), bytes(rx), t_ns, t0, sends - 1, False)
                    raise LinkTimeoutError(
                        f"{self.url}: no reply to S after {sends} S sent in "
                        f"{now - t0:.2f} s"
                    )
                if now >= next_send:  # no s yet: the padding first (a cut command may eat S)
                    again = self._padding() + b"\r" + stop
                    self._write(again)
                    tx += again
                    sends, next_send = sends + 1, now + interval
        except LinkError:
            raise  # (a LinkTimeoutError is an OSError too: not a port failure)
        except (serial.SerialException, OSError) as err:
            if self._in_handshake:
                raise
            if not self.settings.auto_reconnect:
                raise LinkError(f"{self.url}: port failed: {_reason(err)}") from err
            self.reconnect()  # its handshake stops the robot (and confirms it)
            return
        self._lines.clear()
        self._framer.clear()
        self._account("S")
        self._faulted = False
        self._binary_safe = True  # the parser is idle after a line (later S lines: markers)
        if sends == 1:  # Karn: a round trip only from a reply that can be told apart
            if estimator is None:
                estimator = self.stats.rtt["S"] = RttEstimator()
            estimator.add(self._clock() - t0 - (len(tx) + len(rx)) * _BYTE_S, len(rx))
        else:
            self.stats.retries += sends - 1
            self._suspect.add("S")  # the other S's replies may still come
        self.stats.transactions += 1
        self._emit("S", bytes(tx), bytes(rx), t_ns, t0, sends - 1, True)

    def _commanded(self, command: str, speeds: tuple[int, int]) -> None:
        """Send D or S and note when the wheels took the new speeds (for reply validation)."""
        with self._lock:
            either = self._checker.either(speeds)
            t0 = self._clock()
            try:
                if command == "D":
                    self.request("D", *speeds)
                else:
                    self.request("S")
            except BaseException:
                self._checker.note_speeds(t0, self._clock(), either)  # may or may not have run
                raise
            self._checker.note_speeds(t0, self._clock(), speeds)

    def read_speeds(self) -> Speeds:
        """E: the last commanded speeds as the firmware remembers them."""
        reply = self.request("E")
        assert isinstance(reply, Speeds)
        return reply

    def version(self) -> FirmwareInfo:
        """V: ask the firmware version again."""
        reply = self.request("V")
        assert isinstance(reply, Version)
        return reply.info

    def read_proximity(self) -> Proximity:
        """N: the eight IR proximity values."""
        reply = self.request("N")
        assert isinstance(reply, Proximity)
        return reply

    def read_accelerometer(self) -> Accelerometer:
        """A: accelerometer counts x, y, z."""
        reply = self.request("A")
        assert isinstance(reply, Accelerometer)
        return reply

    def read_selector(self) -> int:
        """C: selector position 0–15."""
        reply = self.request("C")
        assert isinstance(reply, Selector)
        return reply.position

    def calibrate(self) -> Calibration:
        """K: calibrate the IR sensors (keep the robot unobstructed; takes about a second)."""
        reply = self.request("K")
        assert isinstance(reply, Calibration)
        return reply

    def zero_steps(self) -> None:
        """P,0,0: zero the step counters; the unwrapped counters restart at 0 too."""
        with self._lock:
            t0 = self._clock()
            self.request("P", 0, 0)
            t1 = self._clock()
            self._checker.zeroed(t0, t1)

    def read_steps(self) -> OdometerReading:
        """Q (ASCII, or binary −Q with ``binary_steps``): validated, unwrapped step counters."""
        reading: OdometerReading = self._exchange(
            "Q", self._build_steps, judge=self._judge_steps
        )
        return reading

    def _build_steps(self) -> tuple[bytes, str, _Reader]:
        if self.settings.binary_steps and self._binary_safe:
            return _Q_BINARY, "-Q", self._binary_reader(4)
        return _Q_ASCII, "Q", self._ascii_reader("Q", 1)

    @property
    def last_reading(self) -> OdometerReading | None:
        """The last accepted odometer reading."""
        return self._checker.last_reading

    # ------------------------------------------------------------------ odometry

    def _judge_steps(
        self, outcome: _Outcome, t_attempt: float, t_first: float, t_rx: float
    ) -> _Outcome:
        """Judge a step-counter reply by the :class:`CounterChecker` (the reader's outcome
        becomes the accepted reading, or a rejection)."""
        reply = outcome.reply
        if isinstance(reply, bytes):
            try:
                reply = codec.decode_binary_steps(reply)
            except ProtocolError as err:
                return _Outcome(_Status.GARBAGE, outcome.rx, detail=_short(err))
            low16 = True
        else:
            low16 = False
        assert isinstance(reply, StepCounters)
        verdict = self._checker.judge(reply.left, reply.right, low16=low16, t_from=t_attempt,
                                      t_to=t_rx, t_earliest=t_first - self.settings.timeout)
        self.stats.resets_detected = self._checker.resets
        self.stats.discontinuities = self._checker.discontinuities
        if verdict.reading is not None:
            return _Outcome(_Status.OK, outcome.rx, verdict.reading)
        status = _Status.UNCONFIRMED if verdict.unconfirmed else _Status.REJECTED
        return _Outcome(status, outcome.rx, detail=verdict.reason)

    def _note_reset(self, reason: str) -> None:
        self._checker.note_reset(reason, booting=self._in_handshake)
        self.stats.resets_detected = self._checker.resets


def _bytes_still_due(
    pending: bytes, after_cr: bool, letter: bytes, fields: int, next_line_min: int
) -> int:
    """A lower bound on the reply bytes still to come, so one read can ask for all of them.

    ``pending`` is the unterminated line received so far, ``after_cr`` whether the last byte was
    a ``\r`` (its ``\n`` is still due), ``letter`` the expected reply letter, ``fields`` how many
    comma-separated values its line has (0: unknown), ``next_line_min`` the shortest line that
    is still expected when nothing of it has arrived. Exact for the shortest well-formed reply
    and never more than any well-formed reply has; a read asking for more than a malformed
    reply sends merely waits out the port timeout, and the reply is then rejected as usual.
    """
    if not pending:
        return next_line_min + after_cr
    need = 2  # the \r\n that ends the line
    if fields and pending[:1] == letter:
        need += 2 * max(0, fields - pending.count(b","))  # ",v" per value not yet started
        if pending[-1:] == b",":
            need += 1  # the value after that comma has no digit yet
    return need


def _looks_like_reply(line: bytes) -> bool:
    """A well-formed reply to some command: lowercase letter, then nothing or a comma."""
    return len(line) >= 1 and 0x61 <= line[0] <= 0x7A and line[1:2] in (b"", b",")


def _short(err: Exception) -> str:
    return str(err).splitlines()[0][:80]
