"""Host side of the e-puck link over any pyserial port (docs/protocol.md §5): the handshake, the
retry state machine, the zero-byte padding that ends a cut-short binary command (the counters'
checks in :mod:`firmware_protocol.counters`, the bytes in :mod:`firmware_protocol.codec`)."""

from __future__ import annotations

import contextlib
import errno
import functools
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum
from types import TracebackType
from typing import Any

import serial

from firmware_protocol import codec
from firmware_protocol.codec import FirmwareInfo, Reply
from firmware_protocol.constants import BAUD, BYTE_TIME_S, DIALECTS, DialectSpec
from firmware_protocol.counters import CounterChecker, OdometerReading, ResetEvent, Speeds
from firmware_protocol.errors import (
    LinkError,
    LinkLostError,
    LinkTimeoutError,
    NotAnEpuckError,
    PortError,
    ProtocolError,
)

__all__ = [
    "EpuckLink", "LinkSettings", "LinkStats", "OdometerReading", "PortFactory", "ResetEvent",
    "RttEstimator", "Transaction", "open_serial_port", "send_emergency_stop",
]

_WELCOME = b"WELCOME to the SerCom protocol"
_MARKER_FIELDS = {"C": 1, "E": 2, "A": 3, "N": 8}
"""Marker commands (harmless queries, tried in order) and the values in their reply."""
_MARKER_REPLY = {  # not after a value byte (a corrupted stale reply "q,123c,4" is no marker)
    c: re.compile(rb"(?<![0-9,\-])" + c.lower().encode()
                  + (rb"," + (rb"[0-9]{1,2}" if c == "C" else rb"-?[0-9]{1,10}")) * n + rb"\r\n")
    for c, n in _MARKER_FIELDS.items()
}
_MARKER_WIRE_BYTES = 3 + 6  # ``\rC\r``, ``c,NN\r\n``
_V_FRAGMENT = re.compile(rb"v,Ver|ersion|HW ver|GCtronic")  # of a garbled e-puck V reply
_RTT_ALPHA, _RTT_BETA = 1.0 / 8.0, 1.0 / 4.0  # RFC 6298's gains
_POWER_SAVE_BELOW = 601  # e-puck1 speeds (steps/s) below which the motors' power save applies
_BINARY = "binary"  # the kind of every binary request (its reply has no letter)
_POLL_S = 0.01  # the port's read timeout

PortFactory = Callable[[str, float], Any]
"""Opens ``url`` with a read timeout (s), returns a pyserial-like port; raises PortError."""


@dataclass(slots=True)
class RttEstimator:
    """Round-trip time of one kind of exchange beyond its wire time (RFC 6298, first tries)."""

    srtt_s: float = 0.0
    rttvar_s: float = 0.0
    samples: int = 0
    rx_bytes: int = 0  # the last reply's length

    def add(self, excess_s: float, rx_bytes: int) -> None:
        """Add one sample: a first try took ``excess_s`` beyond its wire time."""
        if self.samples == 0:
            self.srtt_s, self.rttvar_s = excess_s, abs(excess_s) / 2.0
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
    """What the link had to do to keep the conversation going (``rtt`` per label)."""

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    resyncs: int = 0
    reconnects: int = 0
    rejected_replies: int = 0
    resets_detected: int = 0
    discontinuities: int = 0
    early_timeouts: int = 0  # first tries that ended at the adaptive deadline
    syncs: int = 0  # marker exchanges
    reply_deadline_s: float = 0.0  # the last first try's deadline
    rtt: dict[str, RttEstimator] = field(default_factory=dict)


@dataclass(frozen=True)
class Transaction:
    """One try on the wire; ``command``: the letter, ``-Q``/``-D-Q``, ``handshake``,
    ``resync``, ``sync`` or ``drive``; ``retries``: the try's number within its request."""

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
    RESYNCED = "resynced"  # no marker could be sent: resynced instead, nothing sent


@dataclass(slots=True)
class _Outcome:
    status: _Status
    rx: bytes
    reply: Any = None
    detail: str = ""


_Reader = Callable[[float], _Outcome]  # reads and parses one reply by its deadline
_Build = Callable[[], tuple[bytes, str, _Reader]]  # the next try: bytes, label, reader
_Judge = Callable[[_Outcome, float, float, float], _Outcome]


@dataclass
class _Retry:
    """One request's retry state (:meth:`EpuckLink._exchange`); three budgets: ``attempt``
    (lost replies), ``answered`` (garbled or rejected), ``unconfirmed`` (readings read again)."""

    attempts: int
    pad: bool = False  # the first try goes behind the padding and a CR
    attempt: int = 0
    answered: int = 0
    unconfirmed: int = 0
    number: int = 0  # tries so far
    failures: int = 0  # lost or garbled
    timeouts: int = 0  # lost: each doubles the adaptive deadline (RFC 6298's back-off)
    not_found: int = 0
    unsynced: bool = False  # the next try needs a marker
    needs_marker: bool = False  # the request needed one from the start
    quick: bool = True  # the next try has the adaptive deadline
    free: bool = True  # ending at it is not charged
    confirming: bool = False  # the next try reads the first reading again
    t_first: float | None = None
    problems: list[str] = field(default_factory=list)
    kind: str = ""  # the last try's kind (a letter, or _BINARY),
    heard: bool = False  # whether its marker's reply brought bytes,
    early: bool = False  # whether it had the adaptive deadline

    def more(self) -> bool:
        """True while the three budgets last (one more confirmation: the first reading's)."""
        return max(self.attempt, self.answered, self.unconfirmed - 1) < self.attempts


_NO_DEVICE, _DENIED = "no such device", "permission denied (is the user in the dialout group?)"
_REASONS = {errno.ENOENT: _NO_DEVICE, errno.ENODEV: _NO_DEVICE, errno.ENXIO: _NO_DEVICE,
            errno.EACCES: _DENIED, errno.EPERM: _DENIED, errno.EBUSY: "busy (another program "
            "has it open)", errno.ECONNREFUSED: "connection refused",
            errno.EHOSTUNREACH: "host unreachable"}
_REASONS[errno.EAGAIN] = _REASONS[errno.EBUSY]


def _reason(err: BaseException) -> str:
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    reason = _REASONS.get(getattr(err, "errno", None) or 0)
    return f"{reason} ({text})" if reason else text


def open_serial_port(url: str, timeout: float) -> Any:
    """Open ``url`` at 115200 8N1, exclusively where supported; PortError names the reason."""
    try:
        return serial.serial_for_url(
            url, baudrate=BAUD, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE, timeout=timeout, write_timeout=max(1.0, timeout),
            exclusive=True,
        )
    except (serial.SerialException, OSError, ValueError) as err:
        raise PortError(f"{url}: cannot open: {_reason(err)}") from err


@dataclass
class LinkSettings:
    """Everything that tunes an :class:`EpuckLink` (times in seconds)."""

    timeout: float = 0.5  # per-try reply deadline (the longest)
    retries: int = 3  # tries after lost replies (and as many after garbled or rejected ones)
    expected_dialect: str | None = None  # refuse the other one
    max_speed: int | None = None  # clamp below the dialect's limit
    binary_steps: bool = False  # read_steps uses −Q (16-bit counters)
    drain_s: float = 0.5  # after the handshake's opening bytes
    resync_drain_s: float = 0.1  # each of a resync's two drains
    auto_reconnect: bool = True  # a failed port reconnects instead of raising
    reconnect_attempts: int = 3
    reconnect_delay_s: float = 0.5
    adaptive_deadline: bool = True  # sampled first tries wait wire + SRTT + 4·RTTVAR (RFC 6298),
    deadline_floor_s: float = 0.05  # at least wire time + this
    power_save: str = "rate"  # e-puck1: "rate" (at most power_save_rate_hz Ds a second while a
    power_save_rate_hz: float = 10.0  # wheel is below 601 steps/s) or "off" (a D every cycle)
    drive_interval_s: float = 0.008  # drive_now: at most one packet per this

    def __post_init__(self) -> None:
        if self.expected_dialect is not None and self.expected_dialect not in DIALECTS:
            raise ValueError(f"unknown dialect {self.expected_dialect!r}")
        if self.retries < 0 or self.timeout <= 0:
            raise ValueError("retries must be >= 0 and timeout > 0")
        if self.deadline_floor_s < 0:
            raise ValueError("deadline_floor_s must be >= 0")
        if self.power_save not in ("off", "rate"):
            raise ValueError(f"power_save {self.power_save!r}: off or rate")


def send_emergency_stop(port_url: str, dialect: str | None, *, repeat: int = 3) -> None:
    """Write :func:`codec.emergency_stop_bytes` ``repeat`` times to ``port_url``, no replies
    awaited (the stop of whoever has no link); PortError, or LinkError when writing fails."""
    port = open_serial_port(port_url, 0.05)
    try:
        port.write(codec.emergency_stop_bytes(dialect) * max(1, repeat))
        with contextlib.suppress(AttributeError):
            port.flush()  # (a real port: until the bytes have left)
        time.sleep(0.05)
    except (serial.SerialException, OSError) as err:
        raise LinkError(f"{port_url}: emergency stop failed: {_reason(err)}") from err
    finally:
        with contextlib.suppress(Exception):
            port.close()


class EpuckLink:
    """Request/response link to one e-puck (one transaction in flight): a padded handshake that
    stops the robot and detects the dialect, then requests (:meth:`_exchange`) with deadlines,
    retries, markers, resyncs and validation; a failed port reconnects (``auto_reconnect``)."""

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
        self.on_transaction, self.on_reset = on_transaction, on_reset
        self._port_factory: PortFactory = port_factory or open_serial_port
        self._clock, self._wall_ns, self._sleep = clock, wall_clock_ns, sleep
        self._lock = threading.RLock()  # one request at a time
        self._wlock = threading.Lock()  # one write at a time (drive_now writes during requests)
        self._port: Any = None
        self._framer = codec.LineFramer()
        self._lines: deque[bytes] = deque()
        self._pushback = b""  # read after a marker's reply: the start of the next reply
        self._banner_tail = b""
        self._info: FirmwareInfo | None = None
        self._spec: DialectSpec | None = None
        self._in_handshake = False
        self._deadline: float | None = None  # the caller's bound on a handshake (link clock)
        self._binary_safe = False  # the firmware's parser is known idle: binary may go
        # a resync's bare CR was the last byte sent: the parser takes the next byte, a zero too,
        # as a line's first (§2.2), so the next write goes without the padding
        self._line_start = False
        # kinds (a letter, or _BINARY) of tries whose reply never came or came garbled and may
        # still be on its way; emptied once a reply no such try can send has come
        self._suspect: set[str] = set()
        self._faulted = True  # a try failed since the last valid reply: a stop goes padded
        self._last_drive = self._last_drive_now = -math.inf  # when speeds were last sent
        self._connected_at = -math.inf  # when the last handshake ended
        self._setting = False  # a D or S request is in flight
        self._drives = 0  # drive_now packets sent
        self._drive_times: list[tuple[float, tuple[int, int]]] = []  # ... not yet in the checker
        self._checker = CounterChecker(clock, wall_clock_ns)
        self.stats = LinkStats()
        self.last_commanded: tuple[int, int] = (0, 0)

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
    def port(self) -> Any:
        """The underlying port object (e.g. ``port.simulator`` for ``epucksim://``)."""
        return self._port

    @property
    def last_reading(self) -> OdometerReading | None:
        """The last accepted odometer reading."""
        return self._checker.last_reading

    # ------------------------------------------------------------------ lifecycle

    def open(self, *, deadline: float | None = None) -> FirmwareInfo:
        """Open the port and do the handshake; ``deadline`` (link clock) bounds all of it."""
        with self._lock:
            if self._port is not None:
                assert self._info is not None
                return self._info
            info = self._connect(deadline)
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
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def reconnect(self, *, deadline: float | None = None) -> FirmwareInfo:
        """Close, reopen and handshake again (``reconnect_attempts`` tries, none started after
        ``deadline``), odometry re-based; LinkLostError when every attempt failed."""
        end = math.inf if deadline is None else deadline
        with self._lock:
            error: Exception | None = None
            info: FirmwareInfo | None = None
            attempt = 0
            for attempt in range(max(1, self.settings.reconnect_attempts)):
                self._close_port()
                delay = min(self.settings.reconnect_delay_s, end - self._clock())
                if attempt and delay > 0:
                    self._sleep(delay)
                if self._clock() >= end:
                    break
                self._checker.rebase_pending = True
                try:
                    info = self._connect(deadline)
                except LinkError as err:
                    error = err
                    continue
                self.stats.reconnects += 1
                break
            if info is None:
                raise LinkLostError(
                    f"{self.url}: robot unreachable after {attempt + 1} reconnect "
                    f"attempt{'s' if attempt else ''}: {error or 'deadline passed'}"
                ) from error
        self._flush_events()
        return info

    def _connect(self, deadline: float | None) -> FirmwareInfo:
        """Open the port and handshake (padded: zeros, ``\\r`` and ``S\\r``, a drain, ``V\\r``
        until a version reply, then S confirmed), all by ``deadline``; closed if it fails."""
        self._port = self._port_factory(self.url, min(_POLL_S, self.settings.timeout))
        self._deadline, self._in_handshake = deadline, True
        try:
            info = self._hello()
            expected = self.settings.expected_dialect
            if expected is not None and info.dialect != expected:
                raise NotAnEpuckError(f"{self.url}: expected an {expected} but the firmware is "
                                      f"{info.version_text!r} ({info.dialect})")
            self._info, self._spec = info, DIALECTS[info.dialect]
            bits = 16 if self.settings.binary_steps else self._spec.ascii_counter_bits
            self._checker.configure(self._spec, bits)
            self._binary_safe = not self._suspect  # a late V line may follow: no binary yet
            try:
                self.stop()
            except LinkError as err:
                raise NotAnEpuckError(f"{self.url}: no reply to S after V: {err}") from err
            self._connected_at = self._clock()
            return info
        except (serial.SerialException, OSError) as err:
            self._close_port()
            raise PortError(f"{self.url}: port failed during handshake: {_reason(err)}") from err
        except BaseException:
            self._close_port()
            raise
        finally:
            self._deadline, self._in_handshake = None, False

    def _flush_events(self) -> None:
        """Call ``on_reset`` for queued events, outside any read in progress; the checker's
        counts into ``stats``."""
        self.stats.resets_detected = self._checker.resets
        self.stats.discontinuities = self._checker.discontinuities
        while self._checker.events:
            event = self._checker.events.pop(0)
            if self.on_reset is not None:
                self.on_reset(event)

    def _close_port(self) -> None:
        with self._wlock:
            port, self._port, self._binary_safe = self._port, None, False
            self._line_start = False  # what reached the robot of the last write is unknown
        self._clear_lines()
        self._suspect.clear()
        if port is not None:
            with contextlib.suppress(Exception):  # closing a dead port must not raise
                port.close()

    def _hello(self) -> FirmwareInfo:
        """The opening bytes (the wheels may stop from their write on, also when the handshake
        fails: in the checker's timeline), a drain, then the V tries (:meth:`_version`)."""
        port = self._require_port()
        with contextlib.suppress(serial.SerialException, OSError):
            if port.in_waiting:
                self._read_chunk()  # notes a banner waiting there (a reset) before it goes
        with contextlib.suppress(AttributeError, NotImplementedError):
            port.reset_input_buffer()
        self._clear_lines()
        t0, t_ns = self._clock(), self._wall_ns()
        opening = self._padding() + b"\r" + codec.encode_stop()
        try:
            self._write(opening)
            self._emit("handshake", opening, self._drain(self.settings.drain_s), t_ns, t0, 0, True)
            self._clear_lines()
            self._suspect.clear()
            return self._version()
        finally:
            self._checker.note_speeds(t0, self._clock(), *self._checker.either((0, 0)))

    def _version(self) -> FirmwareInfo:
        """The V tries: ``retries`` + 1 for lost replies, as many for garbage, and three times as
        many for a V reply garbled on the way (a robot is there; 1 % of bytes corrupted garbles
        43 % of an e-puck1's); a late V reply is taken by a later try (those go without drains,
        behind the padding and a CR, and keep what came of the reply)."""
        received, problem, attempts, lost, garbled = bytearray(), "no reply", 0, 0, 0
        first: list[bytes] = []  # the reply's first line, once read (kept across tries)
        budget = self.settings.retries + 1
        while lost < budget and garbled < 3 * budget:  # (garbled in thirds of a try)
            if self._past_deadline():
                problem = "deadline passed"
                break
            attempts += 1
            tx = (self._padding() + b"\r" if attempts > 1 else b"") + codec.encode_version()
            t0, t_ns = self._clock(), self._wall_ns()
            self._write(tx)
            deadline = self._try_deadline(t0 + self.settings.timeout)
            parse = functools.partial(self._version_line, deadline=deadline, first=first)
            outcome = self._read(deadline, parse)
            received += outcome.rx
            ok = outcome.status is _Status.OK
            self._emit("handshake", tx, outcome.rx, t_ns, t0, attempts - 1, ok)
            if ok:
                self._faulted = False
                return outcome.reply  # type: ignore[no-any-return]
            self._suspect.add("V")  # its reply may still come, during a later try
            problem = outcome.detail or "no reply"
            if outcome.status is _Status.GARBAGE:
                garbled += 1 if _V_FRAGMENT.search(outcome.rx) else 3
                first.clear()
            else:
                lost += 1
        got = f"; got {bytes(received[:48])!r}" + ("…" if len(received) > 48 else "")
        raise NotAnEpuckError(
            f"{self.url} does not answer like an e-puck ({problem} to V after {attempts} "
            f"attempt{'s' if attempts != 1 else ''}{got if received else ''})"
        )

    def _version_line(self, rx: bytearray, deadline: float, first: list[bytes]) -> _Outcome | None:
        """Parse the lines that came of a V reply; ``first`` keeps its first line."""
        while self._lines:
            line = self._lines.popleft()
            if codec.is_banner_line(line) or codec.is_command_not_found(line):
                continue
            try:
                if line.startswith(b"v,"):  # (a second one, an earlier try's: start again)
                    first[:] = [line]
                    info = codec.detect_dialect(first)
                    if info.reply_lines > 1:
                        continue
                elif not first:
                    if _looks_like_reply(line):
                        continue  # a late reply to something else, or an earlier V's end
                    return _Outcome(_Status.GARBAGE, bytes(rx), detail="garbage")
                else:
                    info = codec.detect_dialect([first[0], line])
            except ProtocolError as err:
                return _Outcome(_Status.GARBAGE, bytes(rx), detail=_short(err))
            return self._finish_line(rx, deadline, _Status.OK, info)
        return None

    # ------------------------------------------------------------------ transport

    def _padding(self) -> bytes:
        """:func:`codec.padding` of the connected dialect (else the expected one, else both);
        nothing right after a resync (its zeros would begin a line: ``z,Command not found``)."""
        if self._line_start:
            return b""
        spec = self._spec
        return codec.padding(spec.name if spec is not None else self.settings.expected_dialect)

    def _past_deadline(self) -> bool:
        return self._deadline is not None and self._clock() >= self._deadline

    def _try_deadline(self, deadline: float) -> float:
        return deadline if self._deadline is None else min(deadline, self._deadline)

    def _require_port(self) -> Any:
        if self._port is None:
            raise LinkError(f"{self.url}: link is not open")
        return self._port

    def _write(self, data: bytes, *, idle: bool = True) -> None:
        """Write ``data``; ``idle``: it leaves the firmware's parser ready for binary."""
        with self._wlock:
            self._require_port().write(data)
            self._binary_safe = self._binary_safe and idle
            self._line_start = False

    def _waiting(self) -> bool:
        return bool(self._pushback) or bool(self._require_port().in_waiting)

    def _read_chunk(self, want: int = 0) -> bytes:
        """``want`` bytes (blocking ≤ _POLL_S), else what is waiting or at least one byte;
        notes every banner, also one split across reads."""
        if self._pushback:
            data, self._pushback = self._pushback, b""
            return data
        port = self._require_port()
        data = bytes(port.read(want if want > 0 else max(port.in_waiting, 1)))
        if data:
            seen = self._banner_tail + data
            if _WELCOME in seen:
                self._checker.note_reset("banner", booting=self._in_handshake)
                seen = seen[seen.rindex(_WELCOME) + len(_WELCOME) :]
            self._banner_tail = seen[1 - len(_WELCOME) :]
        return data

    def _read(
        self, deadline: float, parse: Callable[[bytearray], _Outcome | None], *, size: int = 0,
        lines: bool = True,
    ) -> _Outcome:
        """Read until ``parse`` (given what came) returns an outcome, or TIMEOUT at the
        deadline (bytes waiting by then still count); ``size``: a binary reply's (read exactly);
        ``lines``: into the line framer."""
        rx = bytearray()
        final = False
        while (outcome := parse(rx)) is None:
            want = size - len(rx)
            if self._clock() >= deadline:
                if final or not self._waiting():
                    return _Outcome(_Status.TIMEOUT, bytes(rx))
                final, want = True, 0
            chunk = self._read_chunk(want)
            rx += chunk
            if lines:
                self._lines.extend(self._framer.feed(chunk))
        return outcome

    def _clear_lines(self) -> None:
        self._framer.clear()
        self._lines.clear()
        self._pushback = b""

    def _finish_line(self, rx: bytearray, deadline: float, status: _Status, reply: Any) -> _Outcome:
        """The outcome, once the ``\\n`` of a last line that ended in ``\\r`` is read too (so
        nothing of the reply is still arriving when the next request goes out)."""
        if rx[-1:] == b"\r" and self._clock() < deadline:
            chunk = self._read_chunk()
            rx += chunk
            self._lines.extend(self._framer.feed(chunk))
        return _Outcome(status, bytes(rx), reply)

    def _drain(self, duration: float) -> bytes:
        """Read and keep everything that arrives during ``duration`` seconds."""
        received = bytearray()
        end = self._try_deadline(self._clock() + duration)
        port = self._require_port()
        while (remaining := end - self._clock()) > 0:
            if port.in_waiting:
                received += self._read_chunk()
            else:  # poll: a blocking read could overshoot a short drain by the port timeout
                self._sleep(min(remaining, 0.001))
        return bytes(received)

    def _resync(self, duration: float) -> None:
        """Drain, send the padding and a bare ``\\r`` (ending any cut-short binary command and
        half-received line), drain again; binary is unsafe after it (§5.1)."""
        t0, t_ns = self._clock(), self._wall_ns()
        rx = self._drain(duration)
        tx = self._padding() + b"\r"
        self._write(tx, idle=False)
        self._line_start = True
        rx += self._drain(duration)
        self._clear_lines()
        self.stats.resyncs += 1
        self._emit("resync", tx, rx, t_ns, t0, 0, True)

    def _discard_stale(self) -> None:
        """Before a request: drop leftover lines and bytes (late replies); note banners."""
        self._pushback = b""
        if self._require_port().in_waiting:
            self._read_chunk()
        self._clear_lines()

    def _emit(
        self, command: str, tx: bytes, rx: bytes, t_ns: int, t0: float, attempt: int, ok: bool
    ) -> None:
        if self.on_transaction is not None:
            rtt_ms = (self._clock() - t0) * 1000.0
            self.on_transaction(Transaction(t_ns, tx, rx, rtt_ms, attempt, ok, command))

    # ------------------------------------------------------------------ the retry state machine

    def _exchange(
        self, command: str, build: _Build, *, judge: _Judge | None = None, pad: bool = False
    ) -> Any:
        """One request: tries (:meth:`_try`) until a valid reply, each failure moving the
        :class:`_Retry` state on (:meth:`_after_try`); port failures reconnect."""
        try:
            with self._lock:
                self._require_port()
                state = _Retry(self.settings.retries + 1, pad)
                while state.more() and not self._past_deadline():
                    try:
                        outcome = self._try(state, build, judge)
                        if outcome.status is not _Status.OK:
                            self._after_try(state, outcome)  # (its resync reads the port)
                            continue
                    except (serial.SerialException, OSError) as err:
                        self._on_port_error(state, err)
                        continue
                    self.stats.transactions += 1
                    self._faulted = False
                    return outcome.reply
                self.stats.transactions += 1
                if state.not_found == state.attempts:
                    raise ProtocolError(f"{self.url}: firmware does not know {command}",
                                        b"z,Command not found")
                raise LinkTimeoutError(
                    f"{self.url}: no valid reply to {command} after {state.number} attempts "
                    f"({', '.join(state.problems)})"
                )
        finally:
            self._flush_events()

    def _try(self, state: _Retry, build: _Build, judge: _Judge | None) -> _Outcome:
        """One try: written behind a marker, or the padding and a CR, or alone, as ``state``
        says; its reply read by the try's deadline, judged and recorded."""
        if state.number and not state.confirming:
            self.stats.retries += 1
        tx, label, reader = build()
        kind = state.kind = _BINARY if label[0] == "-" else label
        if state.number == 0:  # a late reply to an earlier request could pass for its own
            state.unsynced = state.needs_marker = kind in self._suspect
        marked = bool(self._suspect) and (state.unsynced or kind == _BINARY)
        padded = (state.failures % 3 or state.pad) and kind != _BINARY and not state.confirming
        state.pad = state.confirming = state.heard = False
        t0, t_ns = self._clock(), self._wall_ns()
        state.t_first = t0 if state.t_first is None else state.t_first
        wire = len(tx) + (_MARKER_WIRE_BYTES + len(self._padding()) if marked else 0)
        deadline = self._try_deadline(t0 + self._deadline_s(state, label, wire))
        try:
            if marked:
                synced, state.heard = self._sync(deadline, tx)
                if synced is not _Status.OK:
                    return _Outcome(synced, b"", detail="no marker reply")
                state.unsynced = state.needs_marker = False
            else:
                self._discard_stale()
                resync = self._padding() + b"\r" if padded else b""  # in the same write, no drains
                self._write(resync + tx)
                if padded:
                    self.stats.resyncs += 1
                    self._emit("resync", resync, b"", t_ns, t0, 0, True)
            outcome = reader(deadline)
        except (serial.SerialException, OSError):
            self._emit(label, tx, b"", t_ns, t0, state.number, False)
            raise
        if outcome.status is _Status.OK:
            if state.number == 0 and not marked:  # Karn: first tries only
                estimator = self.stats.rtt.setdefault(label, RttEstimator())
                rx_bytes = len(outcome.rx)
                estimator.add(self._clock() - t0 - (len(tx) + rx_bytes) * BYTE_TIME_S, rx_bytes)
            if judge is not None:
                outcome = judge(outcome, t0, state.t_first, self._clock())
            if self._suspect and kind not in self._suspect:
                # the firmware answers in order: earlier tries' replies have come or are lost
                self._suspect.clear()
        ok = outcome.status is _Status.OK
        self._emit(label, tx, outcome.rx, t_ns, t0, state.number, ok)
        if ok and kind != _BINARY:
            self._binary_safe = True  # the firmware's parser is idle again
        return outcome

    def _deadline_s(self, state: _Retry, label: str, wire_bytes: int) -> float:
        """A try's reply deadline: wire time + SRTT + 4·RTTVAR within [wire +
        ``deadline_floor_s``, ``timeout``] once sampled and while ``state`` allows it, doubled
        for every reply of the request that did not come in time (late replies come in runs)."""
        deadline_s = self.settings.timeout
        estimator = self.stats.rtt.get(label)
        if state.quick and self.settings.adaptive_deadline and estimator is not None:
            wire = (wire_bytes + estimator.rx_bytes) * BYTE_TIME_S
            bound_s = max(self.settings.deadline_floor_s, estimator.bound_s)
            deadline_s = min(deadline_s, wire + bound_s * 2**state.timeouts)
        if state.quick and state.number == 0:
            self.stats.reply_deadline_s = deadline_s
        state.early = deadline_s < self.settings.timeout
        return deadline_s

    def _after_try(self, state: _Retry, outcome: _Outcome) -> None:
        """After a try without a valid reply. Lost or garbled: retried at once (binary behind a
        marker, ASCII behind the padding and a CR), the first retry adaptive and free, later ones
        adaptive while the robot talks; every third failure in a row, or while silent, resyncs."""
        status = outcome.status
        if status in (_Status.TIMEOUT, _Status.GARBAGE, _Status.RESYNCED):
            self._faulted = True
        state.number += 1
        state.problems.append(outcome.detail or status.value)
        if status is _Status.RESYNCED:  # nothing was sent: not a try of the retries
            state.quick = state.free = False
            return
        if status is _Status.TIMEOUT:
            self.stats.timeouts += 1
            state.timeouts += 1
            self.stats.early_timeouts += state.early
            state.attempt += not (state.early and state.free)  # an early end may be free
        elif status in (_Status.GARBAGE, _Status.REJECTED):
            self.stats.rejected_replies += 1
            state.answered += 1
        elif status is _Status.UNCONFIRMED:
            state.unconfirmed += 1
            state.confirming = True
        else:
            state.not_found += 1
            state.attempt += 1
        if status in (_Status.TIMEOUT, _Status.GARBAGE):
            self._suspect.add(state.kind)
            state.failures += 1
            failures, heard = state.failures, state.heard or bool(outcome.rx)
            if failures % 3 == 0 or (failures > 1 and not heard):
                self._resync(self.settings.resync_drain_s)
                state.quick, state.free, state.unsynced = heard, False, state.needs_marker
            else:
                state.quick, state.free = failures == 1 or heard, failures == 1
                state.unsynced = state.unsynced or state.kind == _BINARY
            return
        state.quick = state.free = False

    def _on_port_error(self, state: _Retry, err: BaseException) -> None:
        """The port failed during a try: reconnect (its handshake stops the robot), or raise."""
        self._faulted = True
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

    def _sync(self, deadline: float, request: bytes) -> tuple[_Status, bool]:
        """A marker (a query no unaccounted try's reply can pass for: once it came, every earlier
        reply came or is lost), ``request`` behind it in one write: OK, TIMEOUT or RESYNCED (all
        markers suspect: resynced, ``request`` not sent); and whether any bytes came."""
        letter = next((c for c in _MARKER_FIELDS if c not in self._suspect), None)
        if letter is None:  # drain for as long as a reply may be late
            self._resync(max(self.settings.drain_s, self.settings.timeout))
            self._suspect.clear()
            return _Status.RESYNCED, False
        t0, t_ns = self._clock(), self._wall_ns()
        self._discard_stale()
        # a binary try may have been cut (the padding), an ASCII line too (the CR)
        tx = self._padding() + b"\r" + codec.encode_ascii(letter)
        self._write(tx + request)
        pattern = _MARKER_REPLY[letter]

        def parse(rx: bytearray) -> _Outcome | None:
            match = pattern.search(rx)
            return None if match is None else _Outcome(_Status.OK, bytes(rx), match)

        outcome = self._read(deadline, parse, lines=False)
        rx, match = outcome.rx, outcome.reply
        stale = rx[: match.start()] if match else rx
        self.stats.rejected_replies += stale.count(b"\n") or bool(stale)
        self._emit("sync", tx, rx[: match.end()] if match else rx, t_ns, t0, 0, bool(match))
        if match is None:
            self._suspect.add(letter)
            return _Status.TIMEOUT, bool(rx)
        self._clear_lines()
        self._pushback = rx[match.end() :]  # the start of the request's reply
        self.stats.syncs += 1
        self._suspect.clear()
        return _Status.OK, True

    def _ascii_reader(self, command: str, n_lines: int) -> _Reader:
        """The ``n_lines``-line reply to ``command`` (:meth:`_ascii_lines`)."""
        dialect = self._info.dialect if self._info is not None else None
        return lambda deadline: self._read(deadline, functools.partial(
            self._ascii_lines, command, n_lines, dialect, deadline, []))

    def _ascii_lines(
        self, command: str, n_lines: int, dialect: str | None, deadline: float,
        got: list[bytes], rx: bytearray,
    ) -> _Outcome | None:
        """Parse the lines that came of a reply to ``command`` (``got``: its lines so far):
        banner lines and late replies to other commands are skipped, the last line read to its
        end."""
        letter = command.lower().encode()
        while self._lines:
            line = self._lines.popleft()
            if codec.is_banner_line(line):
                continue
            if not got and codec.is_command_not_found(line):
                return self._finish_line(rx, deadline, _Status.NOT_FOUND, codec.CommandNotFound())
            if not got and (line[:1] != letter or line[1:2] not in (b"", b",")):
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
                return self._finish_line(rx, deadline, _Status.OK, reply)
        return None

    def _binary_reader(self, size: int) -> _Reader:
        """A fixed-size binary reply: exactly ``size`` bytes by the deadline."""

        def parse(rx: bytearray) -> _Outcome | None:
            if len(rx) < size:
                return None
            if len(rx) > size or _WELCOME in rx:
                return _Outcome(_Status.GARBAGE, bytes(rx), detail="binary reply too long")
            return _Outcome(_Status.OK, bytes(rx), bytes(rx))

        return lambda deadline: self._read(deadline, parse, size=size, lines=False)

    # ------------------------------------------------------------------ requests

    def request(self, command: str, *args: int, pad: bool = False) -> Reply:
        """Send one ASCII command and return its validated reply (retried, resynced; ``pad``:
        behind the padding and a CR). LinkTimeoutError when no valid reply came within the
        retries, ProtocolError when every try was answered ``z,Command not found``."""
        tx = codec.encode_ascii(command, *args)
        reader = self._ascii_reader(command, codec.expected_reply_lines(command, self._info))
        reply: Reply = self._exchange(command, lambda: (tx, command, reader), pad=pad)
        return reply

    def _clamp_speeds(self, left: float, right: float) -> tuple[int, int]:
        """Wheel speeds as integers within the dialect's limit and ``max_speed``."""
        limit = self.spec.speed_limit
        if self.settings.max_speed is not None:
            limit = min(limit, abs(int(self.settings.max_speed)))
        return (int(max(-limit, min(limit, round(left)))),
                int(max(-limit, min(limit, round(right)))))

    def _speeds_change(self, speeds: tuple[int, int]) -> tuple[float, Speeds]:
        """Before a request that sets ``speeds``: drive_now's packets into the checker's
        timeline; the request's start and what the wheels took if it fails (old or new)."""
        now = self._clock()
        self._note_drives(now, now + self.settings.timeout)
        return self._clock(), self._checker.either(speeds)

    def _took(self, t0: float, *speeds: tuple[int, int]) -> None:
        """The wheels took one of ``speeds`` since ``t0``, or since the last handshake if later
        (its S stopped whatever tries before it did)."""
        self._checker.note_speeds(max(t0, self._connected_at), self._clock(), *speeds)

    def _commanded(self, command: str, speeds: tuple[int, int], pad: bool = False) -> None:
        """D or S; the wheels took ``speeds`` within the request (or kept the old ones)."""
        with self._lock:
            t0, took = self._speeds_change(speeds)
            self._setting = True
            try:
                self.request(command, *(speeds if command == "D" else ()), pad=pad)
                self.last_commanded = speeds
                took = (speeds,)
            finally:
                self._setting = False
                self._took(t0, *took)

    def set_speeds(self, left: float, right: float) -> None:
        """D: set wheel speeds in steps/s, clamped to the dialect's limit and ``max_speed``."""
        self._commanded("D", self._clamp_speeds(left, right))

    def stop(self) -> None:
        """S: both motors to 0, confirmed by ``s``; after a fault behind the padding and a CR
        (whatever state the fault left the firmware's parser in), and so every retry."""
        self._commanded("S", (0, 0), pad=self._faulted)

    def drive_and_read(self, left: float, right: float) -> OdometerReading:
        """Set the wheel speeds and read the step counters in one round trip (``−D l r −Q``).

        Retried behind a marker; after a resync (binary unsafe) as an ASCII ``Q``, the speeds old
        or new. With binary unsafe from the start: ASCII ``D`` then ``Q``."""
        clamped = self._clamp_speeds(left, right)
        with self._lock:
            if self._keeps_speeds(clamped):
                return self._read_steps(binary=True)
            self._last_drive = self._clock()
            if not self._binary_safe:
                self._commanded("D", clamped)
                return self.read_steps()
            packet = codec.encode_binary(codec.binary_command("D", codec.pack_int16_pair(*clamped)),
                                         codec.binary_command("Q"))
            drives, label = self._drives, ""
            t0, either = self._speeds_change(clamped)

            def build() -> tuple[bytes, str, _Reader]:
                nonlocal label
                if label:  # a retry: the lost try's D may have run: old or new speeds
                    self._took(t0, *either)
                if self._binary_safe and self._drives == drives:  # (else keep drive_now's)
                    label = "-D-Q"
                    return packet, label, self._binary_reader(4)
                tx, label, reader = self._steps_try(binary=True)
                return tx, label, reader

            took = either
            try:
                reading: OdometerReading = self._exchange("-D-Q", build, judge=self._judge_steps)
                if label == "-D-Q":
                    took = (clamped,)
                    if self._drives == drives:
                        self.last_commanded = clamped
            finally:
                self._took(t0, *took)
            return reading

    def drive_now(self, left: float, right: float) -> bool:
        """Send new speeds to a moving robot at once (``−D l r``, no reply), also while a request
        waits; False (the next ``drive_and_read`` carries them) unless the parser is known idle,
        no D or S request is in flight, the robot moves and keeps moving, ``drive_interval_s``
        passed and the power save allows it. A ``drive_and_read`` retried then keeps them."""
        with self._wlock:
            if (self._port is None or self._spec is None or self._in_handshake or self._setting
                    or not self._binary_safe or self.last_commanded == (0, 0)):
                return False
            clamped = self._clamp_speeds(left, right)
            t0 = self._clock()
            if (clamped == self.last_commanded or 0 in clamped or self._keeps_speeds(clamped)
                    or t0 - self._last_drive_now < self.settings.drive_interval_s):
                return False
            tx = codec.encode_binary_set_speed(*clamped)
            t_ns = self._wall_ns()
            try:
                self._port.write(tx)
            except (serial.SerialException, OSError):
                return False  # the control cycle finds the port failed
            self._line_start = False
            self._drive_times.append((t0, clamped))
            self._drives += 1
            self.last_commanded = clamped
            self._last_drive = self._last_drive_now = t0
        self._emit("drive", tx, b"", t_ns, t0, 0, True)
        return True

    def _keeps_speeds(self, wanted: tuple[int, int]) -> bool:
        """The power save holds the speeds: an e-puck1, a wheel below 601 steps/s, no start or
        stop, a D sent less than 1 / ``power_save_rate_hz`` ago."""
        sent = self.last_commanded
        if self.settings.power_save == "off" or self._spec is None or self._spec.name != "epuck1":
            return False
        if wanted == sent or 0 in wanted or 0 in sent or not self._binary_safe:
            return False
        if min(abs(v) for v in (*wanted, *sent)) >= _POWER_SAVE_BELOW:
            return False
        return self._clock() - self._last_drive < 1.0 / self.settings.power_save_rate_hz

    def read_steps(self) -> OdometerReading:
        """Q (ASCII, or binary −Q with ``binary_steps``): validated, unwrapped step counters."""
        return self._read_steps(binary=self.settings.binary_steps)

    def _read_steps(self, *, binary: bool) -> OdometerReading:
        reading: OdometerReading = self._exchange("Q", lambda: self._steps_try(binary),
                                                  judge=self._judge_steps)
        return reading

    def _steps_try(self, binary: bool) -> tuple[bytes, str, _Reader]:
        """A try of a step-counter read: binary −Q while allowed and safe, else ASCII Q."""
        if binary and self._binary_safe:
            return codec.encode_binary_query("Q"), "-Q", self._binary_reader(4)
        return codec.encode_get_steps(), "Q", self._ascii_reader("Q", 1)

    def zero_steps(self) -> None:
        """P,0,0: zero the step counters; the unwrapped counters restart at 0 too."""
        with self._lock:
            t0 = self._clock()
            self.request("P", 0, 0)
            self._checker.zeroed(t0, self._clock())

    def _judge_steps(
        self, outcome: _Outcome, t_attempt: float, t_first: float, t_rx: float
    ) -> _Outcome:
        """A step-counter reply judged by the :class:`CounterChecker`."""
        reply, low16 = outcome.reply, isinstance(outcome.reply, bytes)
        if low16:
            try:
                reply = codec.decode_binary_steps(reply)
            except ProtocolError as err:
                return _Outcome(_Status.GARBAGE, outcome.rx, detail=_short(err))
        assert isinstance(reply, codec.StepCounters)
        self._note_drives(t_attempt, t_rx)
        verdict = self._checker.judge(reply.left, reply.right, low16=low16, t_from=t_attempt,
                                      t_to=t_rx, t_earliest=t_first - self.settings.timeout)
        if verdict.reading is not None:
            return _Outcome(_Status.OK, outcome.rx, verdict.reading)
        status = _Status.UNCONFIRMED if verdict.unconfirmed else _Status.REJECTED
        return _Outcome(status, outcome.rx, detail=verdict.reason)

    def _note_drives(self, before: float, ran_by: float) -> None:
        """drive_now's speeds sent before ``before`` ran by ``ran_by`` (the firmware runs its
        input in order): into the checker's timeline, from this thread."""
        with self._wlock:
            done = [d for d in self._drive_times if d[0] <= before]
            self._drive_times = [d for d in self._drive_times if d[0] > before]
        for t_sent, speeds in done:
            self._checker.note_speeds(t_sent, ran_by, speeds)


def _looks_like_reply(line: bytes) -> bool:
    """A well-formed reply to some command (lowercase letter, then nothing or a comma), or the
    second line of a V reply."""
    return ((len(line) >= 1 and 0x61 <= line[0] <= 0x7A and line[1:2] in (b"", b","))
            or line.startswith(b"HW version"))


def _short(err: Exception) -> str:
    return str(err).splitlines()[0][:80]
