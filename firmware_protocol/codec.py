"""Pure e-puck protocol codec: command encoders, line framing, reply parsers (docs/protocol.md).

Nothing here does I/O or imports ``serial``: the link and the simulated e-puck sit on top of it.
Every parser either returns a small frozen dataclass or raises :class:`ProtocolError` carrying the
offending bytes; no other exception type escapes from malformed input.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from firmware_protocol.constants import DIALECTS, DialectSpec
from firmware_protocol.errors import ProtocolError

__all__ = [
    "ASCII_COMMANDS",
    "BINARY_COMMANDS",
    "BINARY_REPLY_SIZES",
    "Acceleration",
    "Accelerometer",
    "Ack",
    "Calibration",
    "CommandNotFound",
    "FirmwareInfo",
    "LineFramer",
    "Proximity",
    "Reply",
    "Selector",
    "Speeds",
    "StepCounters",
    "Version",
    "binary_command",
    "binary_reply_size",
    "decode_binary_acceleration",
    "decode_binary_accelerometer",
    "decode_binary_block",
    "decode_binary_proximity",
    "decode_binary_speeds",
    "decode_binary_steps",
    "detect_dialect",
    "emergency_stop_bytes",
    "encode_ascii",
    "encode_binary",
    "encode_binary_query",
    "encode_binary_set_speed",
    "encode_binary_set_steps",
    "encode_body_led",
    "encode_calibrate",
    "encode_front_led",
    "encode_get_accelerometer",
    "encode_get_proximity",
    "encode_get_selector",
    "encode_get_speed",
    "encode_get_steps",
    "encode_led",
    "encode_reset",
    "encode_set_speed",
    "encode_set_steps",
    "encode_sound",
    "encode_stop",
    "encode_version",
    "expected_reply_lines",
    "is_banner_line",
    "is_command_not_found",
    "padding",
    "parse_reply",
]

ASCII_COMMANDS = frozenset("DEPQSRVNACLBFTK")
"""ASCII command letters this codec encodes and whose replies it parses."""

ASCII_TERMINATOR = b"\r"
"""The single terminator byte sent after every ASCII command (§5.1: never ``\\r\\n``)."""

BINARY_TERMINATOR = b"\x00"
"""Byte that ends every binary request sequence and triggers the reply (§3.1)."""

BINARY_COMMANDS: dict[str, int] = {
    "D": 4,
    "P": 4,
    "E": 0,
    "Q": 0,
    "N": 0,
    "A": 0,
    "a": 0,
}
"""Binary command letters supported here → payload length in bytes (§3.2)."""

BINARY_REPLY_SIZES: dict[str, int] = {"D": 0, "P": 0, "E": 4, "Q": 4, "N": 16, "A": 12, "a": 6}
"""Binary command letters → reply length in bytes (identical for every dialect for these)."""

INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
MAX_LINE = 512
"""Longest line the framer buffers before handing it over as (garbage) line."""

_BANNER_MARKERS = (b"WELCOME to the SerCom protocol", b"the EPFL education robot")
_COMMAND_NOT_FOUND_TEXT = "z,Command not found"
_INT_RE = re.compile(r"-?[0-9]{1,11}")
_HW_RE = re.compile(r"HW version: (?:0x|0X)?([0-9A-Fa-f]{1,8})")
_VERSION_RE = re.compile(r"v,Version ([0-9]+)\.([0-9]+)(?:\.([0-9]+))?(?: (.*))?")
_BTCOM_DATE_RE = re.compile(r"[A-Z][a-z]+ [0-9]{4}")  # BTcom's line ends at its date


# --------------------------------------------------------------------------- reply types


@dataclass(frozen=True)
class Ack:
    """A one-letter acknowledgement (``d``, ``p``, ``s``, ``l``, ``b``, ``f``, ``t``, ``r``)."""

    command: str


@dataclass(frozen=True)
class Speeds:
    """Last commanded wheel speeds in steps/s (reply ``e,l,r`` or binary −E)."""

    left: int
    right: int


@dataclass(frozen=True)
class StepCounters:
    """Raw wheel step counters (reply ``q,l,r`` or binary −Q), as the firmware reports them."""

    left: int
    right: int


@dataclass(frozen=True)
class Proximity:
    """The eight IR proximity values (reply ``n,…`` or binary −N); higher is closer."""

    values: tuple[int, ...]


@dataclass(frozen=True)
class Accelerometer:
    """Accelerometer counts per axis (reply ``a,x,y,z`` or binary −a); ~800 counts per g."""

    x: int
    y: int
    z: int


@dataclass(frozen=True)
class Acceleration:
    """Binary −A: acceleration magnitude, orientation (deg) and inclination (deg)."""

    magnitude: float
    orientation: float
    inclination: float


@dataclass(frozen=True)
class Selector:
    """Selector switch position 0–15 (reply ``c,n``)."""

    position: int


@dataclass(frozen=True)
class Calibration:
    """The two ``k,…`` lines of the proximity calibration (K)."""

    lines: tuple[str, str]


@dataclass(frozen=True)
class CommandNotFound:
    """The firmware did not understand the command (``z,Command not found``)."""

    line: str = _COMMAND_NOT_FOUND_TEXT


@dataclass(frozen=True)
class FirmwareInfo:
    """What the V reply says about the firmware: dialect (``epuck1``/``epuck2``) and family."""

    dialect: str
    firmware: str
    version_text: str
    hw_version: str | None
    reply_lines: int
    firmware_version: str = ""

    @property
    def spec(self) -> DialectSpec:
        """The dialect's limits and constants."""
        return DIALECTS[self.dialect]


@dataclass(frozen=True)
class Version:
    """Reply to V: the raw lines and what they identify."""

    lines: tuple[str, ...]
    info: FirmwareInfo


Reply = (
    Ack
    | Speeds
    | StepCounters
    | Proximity
    | Accelerometer
    | Acceleration
    | Selector
    | Calibration
    | CommandNotFound
    | Version
)
"""Every parsed reply type."""


# --------------------------------------------------------------------------- encoders


def _check_int(value: object, low: int, high: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{what} must be an int, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{what} {value} outside [{low}, {high}]")
    return value


def encode_ascii(letter: str, *args: int) -> bytes:
    """Encode one ASCII command: ``letter[,arg…]`` and exactly one ``\\r`` terminator.

    Raises ValueError for an unknown letter or a non-integer argument.
    """
    if letter not in ASCII_COMMANDS:
        raise ValueError(f"unsupported ASCII command {letter!r}")
    parts = [letter]
    for arg in args:
        parts.append(str(_check_int(arg, INT32_MIN, INT32_MAX, f"{letter} argument")))
    return ",".join(parts).encode("ascii") + ASCII_TERMINATOR


def encode_set_speed(left: int, right: int) -> bytes:
    """``D,left,right\\r``: set wheel speeds in steps/s (the firmware clamps them)."""
    return encode_ascii("D", left, right)


def encode_get_speed() -> bytes:
    """``E\\r``: read back the last commanded speeds."""
    return encode_ascii("E")


def encode_set_steps(left: int, right: int) -> bytes:
    """``P,left,right\\r``: set the step counters (does not move the wheels)."""
    return encode_ascii("P", left, right)


def encode_get_steps() -> bytes:
    """``Q\\r``: read the step counters."""
    return encode_ascii("Q")


def encode_stop() -> bytes:
    """``S\\r``: motors to 0 and ring LEDs off."""
    return encode_ascii("S")


def encode_reset() -> bytes:
    """``R\\r``: reset the MCU (e-puck1; a silent no-op on e-puck2)."""
    return encode_ascii("R")


def encode_version() -> bytes:
    """``V\\r``: firmware version (one or two reply lines)."""
    return encode_ascii("V")


def encode_get_proximity() -> bytes:
    """``N\\r``: the eight IR proximity values."""
    return encode_ascii("N")


def encode_get_accelerometer() -> bytes:
    """``A\\r``: accelerometer x, y, z."""
    return encode_ascii("A")


def encode_get_selector() -> bytes:
    """``C\\r``: selector position."""
    return encode_ascii("C")


def encode_led(number: int, state: int) -> bytes:
    """``L,n,s\\r``: ring LED n (0–7; ≥8 = all ring LEDs), s 0 off / 1 on / 2 toggle."""
    return encode_ascii("L", _check_int(number, 0, 255, "LED"), _check_int(state, 0, 2, "state"))


def encode_body_led(state: int) -> bytes:
    """``B,s\\r``: body (green) LED, s 0 off / 1 on / 2 toggle."""
    return encode_ascii("B", _check_int(state, 0, 2, "state"))


def encode_front_led(state: int) -> bytes:
    """``F,s\\r``: front (red) LED, s 0 off / 1 on / 2 toggle."""
    return encode_ascii("F", _check_int(state, 0, 2, "state"))


def encode_sound(number: int) -> bytes:
    """``T,n\\r``: play built-in sound n (1–5), any other n stops sound."""
    return encode_ascii("T", number)


def encode_calibrate() -> bytes:
    """``K\\r``: calibrate the IR sensors (two reply lines, blocks the firmware ~1 s)."""
    return encode_ascii("K")


def binary_command(letter: str, payload: bytes = b"") -> bytes:
    """One binary command: the negative command byte (−letter) followed by its payload."""
    if letter not in BINARY_COMMANDS:
        raise ValueError(f"unsupported binary command {letter!r}")
    if len(payload) != BINARY_COMMANDS[letter]:
        raise ValueError(f"binary {letter} needs {BINARY_COMMANDS[letter]} payload bytes")
    return bytes([(-ord(letter)) & 0xFF]) + payload


def encode_binary(*commands: bytes) -> bytes:
    """Concatenate binary commands (from :func:`binary_command`) and append the 0x00 terminator."""
    return b"".join(commands) + BINARY_TERMINATOR


def pack_int16_pair(left: int, right: int) -> bytes:
    """Two signed 16-bit little-endian integers: the payload of binary D and P."""
    return struct.pack(
        "<hh",
        _check_int(left, INT16_MIN, INT16_MAX, "left"),
        _check_int(right, INT16_MIN, INT16_MAX, "right"),
    )


def encode_binary_set_speed(left: int, right: int) -> bytes:
    """Binary −D with two little-endian int16 speeds, 0x00-terminated."""
    return encode_binary(binary_command("D", pack_int16_pair(left, right)))


def encode_binary_set_steps(left: int, right: int) -> bytes:
    """Binary −P with two little-endian int16 counter values, 0x00-terminated."""
    return encode_binary(binary_command("P", pack_int16_pair(left, right)))


def encode_binary_query(*letters: str) -> bytes:
    """Binary request for one or more sensor blocks (E, Q, N, A, a), 0x00-terminated."""
    if not letters:
        raise ValueError("at least one binary query letter is needed")
    return encode_binary(*(binary_command(letter) for letter in letters))


def padding(dialect: str | None = None) -> bytes:
    """Zero bytes that bring the firmware back to its idle loop from any cut-short binary command.

    The firmware reads a binary command's payload blockingly, whatever the bytes, then reads on
    to a 0x00 (§3.1): after a command cut short (a lost byte, a partial write) the next bytes
    sent would complete its payload (an ``\r`` and ``V`` as wheel speeds: full speed). As many
    zeros as the dialect's longest payload complete any payload, one more ends the sequence; a
    0x00 received while idle is ignored (§1.2). ``dialect`` None: the longest of both.
    """
    if dialect is None:
        longest = max(spec.longest_binary_payload for spec in DIALECTS.values())
    else:
        try:
            longest = DIALECTS[dialect].longest_binary_payload
        except KeyError as err:
            raise ValueError(f"unknown dialect {dialect!r}") from err
    return bytes(longest + 1)


def emergency_stop_bytes(dialect: str | None = None) -> bytes:
    """:func:`padding`, then ``\rS\r``: stops the robot from whatever state its parser is in.

    The ``\r`` ends a half-received ASCII line (which then runs, and is answered or refused);
    ``S`` sets both motors to 0 (§2).
    """
    return padding(dialect) + ASCII_TERMINATOR + encode_stop()


def decode_drive_command(tx: bytes) -> tuple[int, int] | None:
    """The wheel speeds a host transmission sets: ASCII ``D,l,r`` or a binary packet starting
    with ``−D l r``; None for anything else (used to read commanded speeds off a recorded wire)."""
    if tx.startswith(b"D,"):
        fields = tx[2:].rstrip(b"\r\n").split(b",")
        if len(fields) == 2 and all(re.fullmatch(rb"-?[0-9]{1,6}", f) for f in fields):
            return int(fields[0]), int(fields[1])
        return None
    if len(tx) >= 5 and tx[0] == (-ord("D")) & 0xFF:
        left, right = struct.unpack("<hh", tx[1:5])
        return int(left), int(right)
    return None


def binary_reply_size(*letters: str) -> int:
    """Total reply length in bytes of a binary request made of these command letters."""
    try:
        return sum(BINARY_REPLY_SIZES[letter] for letter in letters)
    except KeyError as err:
        raise ValueError(f"unsupported binary command {err.args[0]!r}") from err


# --------------------------------------------------------------------------- framing


def is_banner_line(line: bytes) -> bool:
    """True if the line is part of the start-up banner (the robot has just reset, §1.3)."""
    return any(marker in line for marker in _BANNER_MARKERS)


def is_command_not_found(line: bytes) -> bool:
    """True if the line is ``z,Command not found``."""
    return line.rstrip(b"\r\n") == _COMMAND_NOT_FOUND_TEXT.encode()


class LineFramer:
    """Incremental splitter of the robot's byte stream into reply lines.

    Lines end with ``\\r\\n``; a bare ``\\n`` or a bare ``\\r`` (ELIB saw ``r\\r`` directly followed
    by the banner) also ends a line, and the ``\\n`` right after a ``\\r`` is swallowed even if it
    arrives in a later chunk. Empty lines are dropped. Lines are returned without terminator and
    may be garbage: parsing decides. A line longer than ``max_line`` bytes is handed over in pieces
    so a device that streams without terminators cannot grow memory.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self._buffer = bytearray()
        self._after_cr = False
        self._max_line = max_line

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return the lines they completed (possibly none).

        Works a run of line bytes at a time (``find`` for the next terminator), with the result
        of a byte-by-byte reading: a terminator ends the line if one is buffered, a ``\n`` right
        after a ``\r`` is swallowed, a line reaching ``max_line`` bytes is handed over.
        """
        if not isinstance(data, bytes | bytearray):
            data = bytes(data)
        lines: list[bytes] = []
        end = len(data)
        if not end:
            return lines
        start = 0
        if self._after_cr:
            self._after_cr = False
            if data[0] == 0x0A:
                start = 1
        buffer = self._buffer
        max_line = self._max_line
        while start < end:
            cr = data.find(b"\r", start)
            lf = data.find(b"\n", start)
            stop = end if cr < 0 and lf < 0 else (lf if cr < 0 else cr if lf < 0 else min(cr, lf))
            while start < stop:  # the line bytes up to the terminator, max_line at a time
                take = min(stop - start, max_line - len(buffer))
                buffer += data[start : start + take]
                start += take
                if len(buffer) >= max_line:
                    lines.append(bytes(buffer))
                    buffer.clear()
            if stop == end:
                break
            if buffer:
                lines.append(bytes(buffer))
                buffer.clear()
            start = stop + 1
            if data[stop] == 0x0D:
                if start == end:
                    self._after_cr = True
                elif data[start] == 0x0A:
                    start += 1
        return lines

    @property
    def pending(self) -> bytes:
        """Bytes of the line not yet terminated."""
        return bytes(self._buffer)

    @property
    def has_partial(self) -> bool:
        """True while a line is partly received (``pending`` is not empty), without a copy."""
        return bool(self._buffer)

    def clear(self) -> bytes:
        """Forget the partial line (returned) and the pending ``\\r``."""
        self._after_cr = False
        if not self._buffer:
            return b""
        pending = bytes(self._buffer)
        self._buffer.clear()
        return pending


# --------------------------------------------------------------------------- ASCII parsers


def _text(line: bytes) -> str:
    """Decode one reply line as printable ASCII or raise ProtocolError."""
    if not isinstance(line, bytes | bytearray):
        raise ProtocolError("reply line is not bytes", repr(line).encode("ascii", "replace"))
    stripped = bytes(line).rstrip(b"\r\n")
    if any(b < 0x20 or b > 0x7E for b in stripped):
        raise ProtocolError("non-printable byte in reply", bytes(line))
    return stripped.decode("ascii")


def _ints(text: str, line: bytes, count: int, low: int, high: int) -> tuple[int, ...]:
    """The ``count`` comma-separated integers after the reply letter, range-checked."""
    fields = text.split(",")[1:]
    if len(fields) != count:
        raise ProtocolError(f"expected {count} values, got {len(fields)}", bytes(line))
    values = []
    for field in fields:
        if not _INT_RE.fullmatch(field):
            raise ProtocolError(f"{field!r} is not an integer", bytes(line))
        value = int(field)
        if not low <= value <= high:
            raise ProtocolError(f"value {value} outside [{low}, {high}]", bytes(line))
        values.append(value)
    return tuple(values)


def _signed_range(dialect: str | None) -> tuple[int, int]:
    """Range of ASCII counters and speeds: int16 on e-puck1, int32 on e-puck2 or unknown."""
    if dialect is None:
        return INT32_MIN, INT32_MAX
    try:
        bits = DIALECTS[dialect].ascii_counter_bits
    except KeyError as err:
        raise ValueError(f"unknown dialect {dialect!r}") from err
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def _split_lines(data: bytes) -> list[bytes]:
    framer = LineFramer(max_line=1 << 30)
    lines = framer.feed(data)
    if framer.pending:
        lines.append(framer.pending)
    return lines


def expected_reply_lines(command: str, info: FirmwareInfo | None = None) -> int:
    """How many reply lines an ASCII command produces (K 2, V 1 or 2, others 1)."""
    if command == "K":
        return 2
    if command == "V":
        return info.reply_lines if info is not None else 2
    return 1


_ACKS = frozenset("DPSLBFTR")
def parse_reply(
    command: str, lines: Sequence[bytes] | bytes, *, dialect: str | None = None
) -> Reply:
    """Parse the ASCII reply to ``command`` (the upper-case letter that was sent).

    ``lines`` are the reply lines without terminators (as from :class:`LineFramer`), or the raw
    reply bytes. ``dialect`` (``epuck1``/``epuck2``) selects the counter and speed ranges
    (int16 / int32); None accepts int32. ``z,Command not found`` gives :class:`CommandNotFound`.
    Anything else that is not the expected reply raises :class:`ProtocolError`.
    """
    if isinstance(lines, bytes | bytearray):
        lines = _split_lines(bytes(lines))
    lines = list(lines)
    raw = b"\r\n".join(bytes(x) if isinstance(x, bytes | bytearray) else b"?" for x in lines)
    if command not in ASCII_COMMANDS:
        raise ValueError(f"unsupported ASCII command {command!r}")
    if not lines:
        raise ProtocolError(f"empty reply to {command}", raw)
    first = _text(lines[0])
    if first == _COMMAND_NOT_FOUND_TEXT:
        if len(lines) != 1:
            raise ProtocolError("extra lines after z,Command not found", raw)
        return CommandNotFound(first)
    if command == "V":
        info = detect_dialect(lines)
        return Version(tuple(_text(x) for x in lines), info)
    if command == "K":
        if len(lines) != 2:
            raise ProtocolError(f"K expects 2 lines, got {len(lines)}", raw)
        texts = (first, _text(lines[1]))
        if not all(t.startswith("k,") for t in texts):
            raise ProtocolError("K reply lines must start with 'k,'", raw)
        return Calibration(texts)
    if len(lines) != 1:
        raise ProtocolError(f"{command} expects 1 line, got {len(lines)}", raw)
    line = bytes(lines[0])
    letter = command.lower()
    if command in _ACKS:
        if first != letter:
            raise ProtocolError(f"expected {letter!r} acknowledgement", line)
        return Ack(letter)
    if first.split(",", 1)[0] != letter:
        raise ProtocolError(f"expected a reply starting {letter!r},", line)
    low, high = _signed_range(dialect)
    if command == "Q":
        left, right = _ints(first, line, 2, low, high)
        return StepCounters(left, right)
    if command == "E":
        left, right = _ints(first, line, 2, low, high)
        return Speeds(left, right)
    if command == "N":
        return Proximity(_ints(first, line, 8, 0, 0xFFFF))
    if command == "A":
        x, y, z = _ints(first, line, 3, INT16_MIN, INT16_MAX)
        return Accelerometer(x, y, z)
    # command == "C"
    (position,) = _ints(first, line, 1, 0, 15)
    return Selector(position)


def detect_dialect(version_lines: Sequence[bytes]) -> FirmwareInfo:
    """Identify the firmware from its V reply (§2.1): first line alone, or both lines.

    BTcom 1.1.3 / 2.0 answer one line; asercom 1.2.2, Webots 1.5.3 and asercom 2 add a
    ``HW version: <hex>`` line. With only the first line the result has ``hw_version=None`` and
    ``reply_lines`` says whether a second line is still to come.
    """
    lines = list(version_lines)
    raw = b"\r\n".join(bytes(x) if isinstance(x, bytes | bytearray) else b"?" for x in lines)
    if not 1 <= len(lines) <= 2:
        raise ProtocolError(f"V reply must be 1 or 2 lines, got {len(lines)}", raw)
    first = _text(lines[0])
    match = _VERSION_RE.fullmatch(first)
    if match is None:
        raise ProtocolError("not an e-puck version line", bytes(lines[0]))
    major, minor, patch, rest = match.groups()
    rest = rest or ""
    firmware_version = f"{major}.{minor}" + (f".{patch}" if patch is not None else "")
    if "(Webots)" in rest:
        dialect, firmware, reply_lines = "epuck1", "webots", 2
    elif "GCtronic" in rest and major == "1":
        dialect, firmware, reply_lines = "epuck1", "asercom", 2
    elif "GCtronic" in rest and major == "2":
        dialect, firmware, reply_lines = "epuck2", "asercom", 2
    elif major in ("1", "2") and _BTCOM_DATE_RE.fullmatch(rest):  # (a corrupted vendor: none)
        dialect, firmware, reply_lines = "epuck1", "btcom", 1
    else:
        raise ProtocolError("unknown e-puck firmware version", bytes(lines[0]))
    hw_version: str | None = None
    if len(lines) == 2:
        if reply_lines == 1:
            raise ProtocolError(f"{firmware} answers V with one line", raw)
        hw_match = _HW_RE.fullmatch(_text(lines[1]))
        if hw_match is None:
            raise ProtocolError("second V line is not 'HW version: <hex>'", bytes(lines[1]))
        hw_version = hw_match.group(1).upper()
    return FirmwareInfo(
        dialect=dialect,
        firmware=firmware,
        version_text=first[2:],
        hw_version=hw_version,
        reply_lines=reply_lines,
        firmware_version=firmware_version,
    )


# --------------------------------------------------------------------------- binary decoders


def _unpack(fmt: str, data: bytes, what: str) -> tuple[int | float, ...]:
    if not isinstance(data, bytes | bytearray):
        raise ProtocolError(
            f"binary {what} reply is not bytes", repr(data).encode("ascii", "replace")
        )
    size = struct.calcsize(fmt)
    if len(data) != size:
        raise ProtocolError(
            f"binary {what} reply must be {size} bytes, got {len(data)}", bytes(data)
        )
    return struct.unpack(fmt, data)


def decode_binary_steps(data: bytes) -> StepCounters:
    """Binary −Q reply: 4 bytes, two little-endian int16 step counters."""
    left, right = _unpack("<hh", data, "-Q")
    return StepCounters(int(left), int(right))


def decode_binary_speeds(data: bytes) -> Speeds:
    """Binary −E reply: 4 bytes, two little-endian int16 commanded speeds."""
    left, right = _unpack("<hh", data, "-E")
    return Speeds(int(left), int(right))


def decode_binary_proximity(data: bytes) -> Proximity:
    """Binary −N reply: 16 bytes, eight little-endian uint16 proximity values."""
    return Proximity(tuple(int(v) for v in _unpack("<8H", data, "-N")))


def decode_binary_accelerometer(data: bytes) -> Accelerometer:
    """Binary −a reply: 6 bytes, three little-endian int16 accelerometer axes."""
    x, y, z = _unpack("<3h", data, "-a")
    return Accelerometer(int(x), int(y), int(z))


def decode_binary_acceleration(data: bytes) -> Acceleration:
    """Binary −A reply: 12 bytes, three LE float32 (magnitude, orientation, inclination)."""
    values = tuple(float(v) for v in _unpack("<3f", data, "-A"))
    if not all(math.isfinite(v) for v in values):
        raise ProtocolError("non-finite float in -A reply", bytes(data))
    return Acceleration(*values)


_BINARY_DECODERS: dict[str, Callable[[bytes], Reply]] = {
    "Q": decode_binary_steps,
    "E": decode_binary_speeds,
    "N": decode_binary_proximity,
    "a": decode_binary_accelerometer,
    "A": decode_binary_acceleration,
}


def decode_binary_block(letters: Iterable[str], data: bytes) -> list[Reply]:
    """Split the concatenated reply of a multi-command binary request into its replies.

    Set-commands (D, P) contribute no bytes and no reply entry.
    """
    letters = list(letters)
    size = binary_reply_size(*letters)
    if not isinstance(data, bytes | bytearray) or len(data) != size:
        length = len(data) if isinstance(data, bytes | bytearray) else -1
        raise ProtocolError(f"binary reply must be {size} bytes, got {length}", bytes(data or b""))
    replies: list[Reply] = []
    offset = 0
    for letter in letters:
        width = BINARY_REPLY_SIZES[letter]
        if width:
            replies.append(_BINARY_DECODERS[letter](bytes(data[offset : offset + width])))
            offset += width
    return replies
