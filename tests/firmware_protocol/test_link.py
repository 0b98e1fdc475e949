"""EpuckLink against a tiny scripted fake port: handshake, retries, resync, invariants, reconnect.

The fake replays canned firmware replies (strings from docs/protocol.md) on a fake clock:
reads that find nothing advance the clock by the port timeout, so timeouts cost no real time.
"""

from __future__ import annotations

import itertools
import os
import pty
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.codec import emergency_stop_bytes, padding
from firmware_protocol.errors import (
    LinkError,
    LinkLostError,
    LinkTimeoutError,
    NotAnEpuckError,
    PortError,
    ProtocolError,
)
from firmware_protocol.link import EpuckLink, ResetEvent, Transaction
from tests.helpers.clock import FakeClock

V_LINES = {
    "btcom113": b"v,Version 1.1.3 September 2006\r\n",
    "btcom": b"v,Version 2.0.0 January 2008\r\n",
    "asercom": b"v,Version 1.2.2 August 2008 GCtronic\r\nHW version: 13\r\n",
    "webots": b"v,Version 1.5.3 November 2016 (Webots)\r\nHW version: 13\r\n",
    "epuck2": b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n",
}
BANNER = (
    b"\x0c\x07WELCOME to the SerCom protocol on e-Puck\r\n"
    b'the EPFL education robot type "H" for help\r\n'
)



Override = bytes | Callable[[bytes], bytes] | None


@dataclass
class FakeEpuck:
    """A scripted e-puck: a minimal firmware parser plus per-command overrides.

    ``overrides[letter]`` is a list consumed one per received command: bytes to send instead of
    the normal reply, ``None`` to drop the reply, or a function of the normal reply.
    """

    clock: FakeClock
    firmware: str = "asercom"
    left_counter: float = 0.0
    right_counter: float = 0.0
    speeds: tuple[int, int] = (0, 0)
    overrides: dict[str, list[Override]] = field(default_factory=dict)
    received: list[bytes] = field(default_factory=list)
    replies_outstanding: int = 0
    violations: list[str] = field(default_factory=list)
    silent: bool = False
    drop_binary: int = 0
    reply_to_everything: bytes | None = None
    _t: float = 0.0
    _line: bytearray = field(default_factory=bytearray)
    _binary: bytearray | None = None

    def __post_init__(self) -> None:
        self._t = self.clock.now

    @property
    def limit(self) -> int:
        return 1100 if self.firmware == "epuck2" else 1000

    def advance(self) -> None:
        dt = self.clock.now - self._t
        self._t = self.clock.now
        self.left_counter += self.speeds[0] * dt
        self.right_counter += self.speeds[1] * dt

    def counters(self) -> tuple[int, int]:
        self.advance()
        left, right = int(self.left_counter), int(self.right_counter)
        if self.firmware != "epuck2":  # int16 wrap on e-puck1 (§2 Q)
            left = (left + 32768) % 65536 - 32768
            right = (right + 32768) % 65536 - 32768
        return left, right

    def override(self, letter: str, *items: Override) -> None:
        self.overrides.setdefault(letter, []).extend(items)

    def receive(self, data: bytes) -> bytes:
        """Bytes from the host → bytes of reply (immediately available)."""
        out = bytearray()
        for byte in data:
            if self._binary is not None:
                if byte == 0:
                    out += self._binary_reply(bytes(self._binary))
                    self._binary = None
                else:
                    self._binary.append(byte)
                continue
            if not self._line and byte >= 0x80:
                self._binary = bytearray()
                self._binary.append(byte)
                continue
            if byte in (0x0D, 0x0A):
                if self._line:
                    out += self._ascii(bytes(self._line))
                    self._line.clear()
                continue
            if byte == 0 and not self._line:
                continue
            self._line.append(byte)
        return bytes(out)

    def _binary_reply(self, seq: bytes) -> bytes:
        self.received.append(seq)
        if self.drop_binary:
            self.drop_binary -= 1
            return b""
        if seq == b"\xaf":  # −'Q'
            left, right = self.counters()
            left = (left + 32768) % 65536 - 32768
            right = (right + 32768) % 65536 - 32768
            return left.to_bytes(2, "little", signed=True) + right.to_bytes(
                2, "little", signed=True
            )
        return b""

    def _ascii(self, line: bytes) -> bytes:
        self.received.append(line)
        if self.silent:
            return b""
        if self.reply_to_everything is not None:
            return self.reply_to_everything
        letter = chr(line[0]).upper()
        normal = self._normal(letter, line)
        queue = self.overrides.get(letter)
        if queue:
            item = queue.pop(0)
            if item is None:
                return b""
            if callable(item):
                return item(normal)
            return item
        return normal

    def _normal(self, letter: str, line: bytes) -> bytes:
        fields = line.decode("latin-1").split(",")[1:]
        if letter == "V":
            return V_LINES[self.firmware]
        if letter == "D":
            self.advance()
            left, right = (int(x) for x in fields)
            self.speeds = (
                max(-self.limit, min(self.limit, left)),
                max(-self.limit, min(self.limit, right)),
            )
            return b"d\r\n"
        if letter == "S":
            self.advance()
            self.speeds = (0, 0)
            return b"s\r\n"
        if letter == "P":
            self.advance()
            self.left_counter, self.right_counter = (float(x) for x in fields)
            return b"p\r\n"
        if letter == "Q":
            left, right = self.counters()
            return f"q,{left},{right}\r\n".encode()
        if letter == "E":
            return f"e,{self.speeds[0]},{self.speeds[1]}\r\n".encode()
        if letter == "N":
            return b"n,313,113,391,178,127,198,108,666\r\n"
        if letter == "A":
            return b"a,1892,2206,2800\r\n"
        if letter == "C":
            return b"c,3\r\n"
        if letter == "K":
            return (
                b"k, Starting calibration - Remove any object in sensors range\r\n"
                b"k, Calibration finished\r\n"
            )
        return b"z,Command not found\r\n"

    def reset(self) -> bytes:
        """Robot reset: counters and speeds back to 0, banner printed."""
        self.advance()
        self.left_counter = self.right_counter = 0.0
        self.speeds = (0, 0)
        return BANNER


class FakePort:
    """Scripted stand-in for a pyserial port (read/write/in_waiting/reset_input_buffer/close)."""

    def __init__(self, robot: FakeEpuck, timeout: float, *, stream_garbage: bool = False) -> None:
        self.robot = robot
        self.timeout = timeout
        self.rx = bytearray()
        self.written: list[bytes] = []
        self.closed = False
        self.broken = False
        self.stream_garbage = stream_garbage
        self._io = threading.Lock()

    @property
    def in_waiting(self) -> int:
        self._check()
        return len(self.rx)

    def _check(self) -> None:
        if self.broken:
            raise serial.SerialException("device reports readiness to read but returned no data")

    def write(self, data: bytes) -> int:
        self._check()
        with self._io:
            if self.rx and not self.stream_garbage and not self.robot.silent:
                self.robot.violations.append(f"write {data!r} while {bytes(self.rx)!r} unread")
            self.written.append(bytes(data))
            self.rx += self.robot.receive(bytes(data))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        self._check()
        with self._io:
            if self.stream_garbage:
                self.robot.clock.sleep(0.001)
                return b"\xff\x13garbage"[:size]
            if len(self.rx) < size:
                self.robot.clock.sleep(self.timeout)  # blocked for the port timeout
            data = bytes(self.rx[:size])
            del self.rx[:size]
            return data

    def reset_input_buffer(self) -> None:
        self.rx.clear()

    def close(self) -> None:
        self.closed = True

    def inject(self, data: bytes) -> None:
        """Unsolicited bytes from the robot (banner after a reset, late replies)."""
        self.rx += data


@dataclass
class Rig:
    clock: FakeClock
    robot: FakeEpuck
    ports: list[FakePort]
    transactions: list[Transaction]
    resets: list[ResetEvent]
    unplugged: bool = False

    @property
    def port(self) -> FakePort:
        return self.ports[-1]

    def wire_tx(self) -> bytes:
        return b"".join(b"".join(p.written) for p in self.ports)


def make_link(
    firmware: str = "asercom", *, stream_garbage: bool = False, **kwargs: object
) -> tuple[EpuckLink, Rig]:
    clock = FakeClock(1000.0)
    robot = FakeEpuck(clock, firmware=firmware)
    rig = Rig(clock, robot, [], [], [])

    def factory(url: str, timeout: float) -> FakePort:
        if rig.unplugged:
            raise PortError(f"{url}: cannot open: no such device")
        port = FakePort(robot, timeout, stream_garbage=stream_garbage)
        rig.ports.append(port)
        return port

    options = fake_clock_options(
        clock, factory, reconnect_delay_s=0.1, on_transaction=rig.transactions.append,
        on_reset=rig.resets.append, **kwargs,
    )
    link = EpuckLink("fake://robot", **options)  # type: ignore[arg-type]
    return link, rig


def fake_clock_options(
    clock: FakeClock, factory: Callable[[str, float], Any], **kwargs: object
) -> dict[str, object]:
    """EpuckLink keyword arguments for a port on the fake clock (short drains, 0.2 s timeout,
    3 retries), updated with ``kwargs``."""
    options: dict[str, object] = {
        "timeout": 0.2,
        "retries": 3,
        "drain_s": 0.05,
        "resync_drain_s": 0.02,
        "port_factory": factory,
        "clock": clock,
        "sleep": clock.sleep,
        "wall_clock_ns": clock.ns,
    }
    options.update(kwargs)
    return options


# ---------------------------------------------------------------- handshake


@pytest.mark.parametrize(
    ("firmware", "dialect", "family", "lines"),
    [
        ("btcom113", "epuck1", "btcom", 1),
        ("btcom", "epuck1", "btcom", 1),
        ("asercom", "epuck1", "asercom", 2),
        ("webots", "epuck1", "webots", 2),
        ("epuck2", "epuck2", "asercom", 2),
    ],
)
def test_handshake_detects_dialect(firmware: str, dialect: str, family: str, lines: int) -> None:
    link, rig = make_link(firmware)
    info = link.open()
    assert (info.dialect, info.firmware, info.reply_lines) == (dialect, family, lines)
    # the padding, \r and S first (before anything else: the robot stops), then V\r, then the
    # confirmed S (design safety rule)
    assert rig.port.written[:3] == [emergency_stop_bytes(), b"V\r", b"S\r"]
    assert rig.robot.received == [b"S", b"V", b"S"]
    assert not rig.robot.violations
    assert [t.command for t in rig.transactions][:2] == ["handshake", "handshake"]
    link.close()
    assert rig.port.closed


def test_every_ascii_command_has_one_cr_and_no_lf() -> None:
    link, rig = make_link()
    with link:
        link.set_speeds(100, 100)
        link.read_steps()
        link.zero_steps()
        link.request("V")
        link.request("N")
        link.request("A")
        assert link.request("C").position == 3
        link.request("E")
        link.stop()
    for tx in rig.port.written:
        if tx.startswith(padding()):  # the padded stop: ``\rS\r``
            tx = tx[len(padding()) + 1 :]
        assert tx.endswith(b"\r") and tx.count(b"\r") == 1 and b"\n" not in tx


def test_handshake_skips_stale_bytes_banner_and_late_replies() -> None:
    link, rig = make_link("epuck2")
    rig.robot.override("V", b"q,1,2\r\nz,Command not found\r\n" + BANNER + V_LINES["epuck2"])
    info = link.open()
    assert info.dialect == "epuck2"
    assert info.hw_version == "FFF7"
    assert link.stats.resets_detected == 0  # a banner at connect time is just the robot booting


def test_silent_device_is_not_an_epuck_and_does_not_hang() -> None:
    link, rig = make_link()
    rig.robot.silent = True
    start = rig.clock.now
    with pytest.raises(NotAnEpuckError) as info:
        link.open()
    message = str(info.value)
    assert "fake://robot" in message and "\n" not in message
    assert "no reply" in message
    assert rig.clock.now - start < 3.0
    assert not link.is_open and rig.port.closed


def test_garbage_device_is_not_an_epuck() -> None:
    link, rig = make_link()
    rig.robot.reply_to_everything = b"$GPGGA,123519,4807.038,N\r\n"
    with pytest.raises(NotAnEpuckError, match="fake://robot"):
        link.open()


def test_garbled_version_replies_have_a_budget_of_their_own() -> None:
    """A lossy, noisy link loses one V reply and garbles eight (1 % of bytes corrupted garbles
    ~43 % of an e-puck1's 56-byte V reply): a garbled V reply shows a robot is there, so it
    costs a third of a try and uses none of the tries for lost replies; the tenth try opens."""
    link, rig = make_link()
    garbled = b"v,Ve\xa8sion 1.2.2 August 2008 GCtronic\r\nHW version: FFF7\r\n"
    rig.robot.override("V", garbled, None, *[garbled] * 7)
    info = link.open()
    assert info.dialect == "epuck1"
    assert sum(tx.endswith(b"V\r") for tx in rig.port.written) == 10


def test_garbage_that_is_no_version_reply_has_the_plain_budget() -> None:
    """A device that answers V with lines of its own (a GPS) is given up after ``retries`` + 1
    tries, as before."""
    link, rig = make_link()
    rig.robot.reply_to_everything = b"$GPGGA,123519,4807.038,N\r\n"
    with pytest.raises(NotAnEpuckError, match="garbage to V after 4 attempts"):
        link.open()


def test_a_late_version_replys_second_line_is_skipped_like_any_late_reply() -> None:
    """A V try's reply comes late, after the next request went out: its second line (``HW
    version: …``, no reply letter) is the end of a late reply, not garbage in the S reply."""
    link, rig = make_link("epuck2")
    with link:
        rig.robot.override("S", lambda normal: V_LINES["epuck2"] + normal)
        n_before = len(rig.transactions)
        link.stop()
        tries = [t for t in rig.transactions[n_before:] if t.command == "S"]
        assert [t.ok for t in tries] == [True]


def test_streaming_garbage_device_is_bounded_in_time() -> None:
    link, rig = make_link(stream_garbage=True)
    start = rig.clock.now
    with pytest.raises(NotAnEpuckError) as info:
        link.open()
    assert "fake://robot" in str(info.value)
    assert rig.clock.now - start < 5.0


def test_wrong_dialect_is_refused() -> None:
    link, _ = make_link("asercom", expected_dialect="epuck2")
    with pytest.raises(NotAnEpuckError, match="expected an epuck2"):
        link.open()


def test_handshake_survives_a_lost_first_command() -> None:
    link, rig = make_link()
    rig.robot.override("V", None)  # "the first talk always fail" (§5.2 WBR)
    assert link.open().firmware == "asercom"
    assert rig.robot.received.count(b"V") == 2


# ---------------------------------------------------------------- real port opening


def test_missing_device_raises_port_error_naming_the_port() -> None:
    link = EpuckLink("/dev/does-not-exist-epuck", timeout=0.1)
    with pytest.raises(PortError) as info:
        link.open()
    assert not isinstance(info.value, NotAnEpuckError)
    assert "/dev/does-not-exist-epuck" in str(info.value)
    assert "no such device" in str(info.value)


def test_unknown_url_scheme_raises_port_error() -> None:
    with pytest.raises(PortError, match="nosuch://x"):
        EpuckLink("nosuch://x", timeout=0.1).open()


def test_busy_pty_raises_port_error() -> None:
    master, slave = pty.openpty()
    path = os.ttyname(slave)
    try:
        first = serial.serial_for_url(path, exclusive=True, timeout=0)
        try:
            with pytest.raises(PortError) as info:
                EpuckLink(path, timeout=0.1).open()
            assert path in str(info.value) and "busy" in str(info.value)
        finally:
            first.close()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_permission_denied_raises_port_error(tmp_path: object) -> None:
    master, slave = pty.openpty()
    path = os.ttyname(slave)
    try:
        os.chmod(path, 0)
        with pytest.raises(PortError, match="permission denied"):
            EpuckLink(path, timeout=0.1).open()
    finally:
        os.close(master)
        os.close(slave)


def test_silent_pty_is_not_an_epuck() -> None:
    master, slave = pty.openpty()
    path = os.ttyname(slave)
    try:
        link = EpuckLink(path, timeout=0.05, retries=1, drain_s=0.02, resync_drain_s=0.01)
        with pytest.raises(NotAnEpuckError, match=path):
            link.open()
    finally:
        os.close(master)
        os.close(slave)


# ---------------------------------------------------------------- operations


@pytest.mark.parametrize(
    ("firmware", "max_speed", "request_speeds", "sent"),
    [
        ("asercom", None, (5000, -5000), b"D,1000,-1000\r"),
        ("epuck2", None, (5000, -5000), b"D,1100,-1100\r"),
        ("epuck2", 300, (5000, -200), b"D,300,-200\r"),
        ("btcom", None, (123.4, -0.6), b"D,123,-1\r"),
    ],
)
def test_set_speeds_is_clamped(
    firmware: str, max_speed: int | None, request_speeds: tuple[float, float], sent: bytes
) -> None:
    link, rig = make_link(firmware, max_speed=max_speed)
    with link:
        link.set_speeds(*request_speeds)
        assert rig.port.written[-1] == sent
        assert link.last_commanded == tuple(int(x) for x in sent[2:-1].split(b","))


def test_read_steps_unwraps_16_bit_counters() -> None:
    link, rig = make_link("asercom")
    with link:
        rig.robot.left_counter = 32000.0
        rig.robot.right_counter = -32000.0
        first = link.read_steps()
        assert (first.left, first.right) == (32000, -32000)
        link.set_speeds(1000, -1000)
        readings = []
        for _ in range(20):
            rig.clock.sleep(0.2)  # 200 steps per reading
            readings.append(link.read_steps())
        last = readings[-1]
        assert last.left > 32767 and last.right < -32768  # beyond int16: unwrapped
        assert -32768 <= last.raw_left <= 32767
        assert all(b.left >= a.left for a, b in itertools.pairwise(readings))
        assert abs(last.left - (32000 + 20 * 200)) <= 2
        assert link.stats.rejected_replies == 0


def test_epuck2_ascii_counters_are_32_bit() -> None:
    link, rig = make_link("epuck2")
    with link:
        rig.robot.left_counter = 40000.0
        rig.robot.right_counter = 70000.0
        reading = link.read_steps()
        assert (reading.left, reading.right) == (40000, 70000)
        assert (reading.raw_left, reading.raw_right) == (40000, 70000)


def test_zero_steps_rebases() -> None:
    link, rig = make_link()
    with link:
        rig.robot.left_counter = 5000.0
        assert link.read_steps().left == 5000
        link.zero_steps()
        assert rig.port.written[-1] == b"P,0,0\r"
        reading = link.read_steps()
        assert (reading.left, reading.right, reading.raw_left) == (0, 0, 0)


def test_calibrate_reads_two_lines() -> None:
    link, _ = make_link()
    with link:
        assert link.request("K").lines[1] == "k, Calibration finished"


def test_binary_q_is_used_when_safe_and_ascii_after_resync() -> None:
    """A lost binary reply is retried in binary right behind a marker (no bare \r was sent);
    the third loss in a row resyncs, and after the resync's bare \r the next byte starts an
    ASCII line (§5.1), so the retry after it is ASCII."""
    link, rig = make_link("epuck2", binary_steps=True)
    with link:
        rig.robot.left_counter = 70000.0  # e-puck2 binary Q: low 16 bits only
        reading = link.read_steps()
        assert rig.port.written[-1] == b"\xaf\x00"
        assert reading.raw_left == 70000 - 65536
        rig.robot.drop_binary = 1
        once = link.read_steps()
        marked = padding("epuck2") + b"\rC\r\xaf\x00"  # padded: the lost try may have been cut
        assert rig.port.written[-2:] == [b"\xaf\x00", marked]
        assert once.left == reading.left and link.stats.resyncs == 0
        rig.robot.drop_binary = 3
        again = link.read_steps()
        resync = padding("epuck2") + b"\r"
        assert rig.port.written[-5:] == [b"\xaf\x00", marked, marked, resync, b"Q\r"]
        assert again.left == reading.left  # ASCII 32-bit value reduced to the same 16-bit base
        link.read_steps()
        assert rig.port.written[-1] == b"\xaf\x00"
        assert link.stats.timeouts == 4 and link.stats.resyncs == 1


# ---------------------------------------------------------------- faults


def test_garbage_reply_is_retried_at_once_then_resynced() -> None:
    """A garbled ASCII reply is retried at once behind a bare CR in the same write (no drains);
    the third in a row resyncs with drains. The next request of that kind goes out behind a
    marker (a late reply of it may still come)."""
    link, rig = make_link()
    with link:
        rig.robot.override("Q", b"q,1\xff34,1029\r\n")
        reading = link.read_steps()
        assert (reading.left, reading.right) == (0, 0)
        assert link.stats.retries == 1 and link.stats.resyncs == 1
        resync = padding("epuck1") + b"\r"
        # the garbled reply, its retry behind the padding and a CR, the confirming read of the
        # link's very first reading
        assert rig.port.written[-3:] == [b"Q\r", resync + b"Q\r", b"Q\r"]
        assert [t.ok for t in rig.transactions if t.command == "Q"] == [False, False, True]
        assert any(t.command == "resync" and t.tx == resync for t in rig.transactions)
        link.read_steps()
        assert rig.port.written[-1] == padding("epuck1") + b"\rC\rQ\r" and link.stats.syncs == 1
        rig.robot.override("Q", *[b"q,1\xff34,1029\r\n"] * 3)
        reading = link.read_steps()
        assert (reading.left, reading.right) == (0, 0)
        retry = resync + b"Q\r"
        assert rig.port.written[-5:] == [b"Q\r", retry, retry, resync, b"Q\r"]
        assert link.stats.retries == 4 and link.stats.resyncs == 4


def test_garbled_and_lost_replies_have_a_budget_each() -> None:
    """``retries`` bounds the tries after lost replies; garbled ones (the robot is answering)
    have a budget of the same size: a garbled then a lost reply with retries=1 still succeed,
    two garbled ones do not."""
    link, rig = make_link(retries=1)
    with link:
        rig.robot.override("Q", b"q,1\xff34,1029\r\n", None)
        assert link.read_steps().left == 0
        assert link.stats.retries == 2 and link.stats.timeouts == 1
        rig.robot.override("Q", b"q,1\xff34,1029\r\n", b"q,1\xff34,1029\r\n")
        with pytest.raises(LinkTimeoutError):
            link.read_steps()


def test_dropped_reply_times_out_then_retries() -> None:
    link, rig = make_link()
    with link:
        rig.robot.override("D", None)
        link.set_speeds(200, 200)
        assert link.stats.timeouts == 1 and link.stats.retries == 1
        assert rig.robot.received.count(b"D,200,200") == 2
        failed = [t for t in rig.transactions if t.command == "D" and not t.ok]
        assert failed and failed[0].rtt_ms >= 200.0  # waited for the deadline (fake time)


def test_late_reply_to_an_earlier_command_is_skipped() -> None:
    link, rig = make_link()
    with link:
        rig.robot.override("Q", lambda normal: b"d\r\n" + normal)
        reading = link.read_steps()
        assert reading.left == 0
        assert link.stats.rejected_replies == 1
        assert link.stats.retries == 0


def test_truncated_reply_times_out() -> None:
    link, rig = make_link()
    with link:
        rig.robot.override("Q", b"q,10")
        link.read_steps()
        assert link.stats.timeouts == 1


def test_counters_faster_than_speed_limit_are_rejected() -> None:
    link, rig = make_link()
    with link:
        link.set_speeds(500, 500)
        rig.clock.sleep(0.1)
        good = link.read_steps()
        # a corrupted-but-well-formed reply: 1000 steps in no time at all
        rig.robot.override(
            "Q", lambda normal: f"q,{good.raw_left + 1000},{good.raw_right}\r\n".encode()
        )
        reading = link.read_steps()
        assert abs(reading.left - good.left) <= 3
        assert link.stats.rejected_replies == 1 and link.stats.retries == 1
        assert link.stats.resets_detected == 0


@pytest.mark.parametrize("speeds", [(500, 300), (0, 0)])
def test_counters_going_against_every_possible_speed_are_rejected(
    speeds: tuple[int, int],
) -> None:
    """A well-formed reply one step behind the last reading while the wheels can only have
    turned forward (or stood still): within the step slack, but impossible (a CI run once got
    96 then 95 from a corrupted reply)."""
    link, rig = make_link()
    with link:
        link.set_speeds(*speeds)
        rig.clock.sleep(0.1)
        good = link.read_steps()
        rig.robot.override(
            "Q", lambda normal: f"q,{good.raw_left - 1},{good.raw_right}\r\n".encode()
        )
        reading = link.read_steps()
        assert reading.left >= good.left and reading.right >= good.right
        assert link.stats.rejected_replies == 1 and link.stats.retries == 1


def test_persistent_garbage_gives_link_timeout() -> None:
    link, rig = make_link(retries=2)
    with link:
        rig.robot.override("E", b"garbage\r\n", b"garbage\r\n", b"garbage\r\n")
        start = rig.clock.now
        with pytest.raises(LinkTimeoutError, match="fake://robot"):
            link.request("E")
        assert link.stats.retries == 2
        assert rig.clock.now - start < 2.0


def test_command_not_found_is_retried_then_reported() -> None:
    link, rig = make_link()
    with link:
        rig.robot.override("N", b"z,Command not found\r\n")
        assert link.request("N").values[7] == 666
        rig.robot.override("C", *[b"z,Command not found\r\n"] * 4)
        with pytest.raises(ProtocolError, match="does not know C"):
            link.request("C")


# ---------------------------------------------------------------- resets


def test_banner_means_reset_and_odometry_stays_continuous() -> None:
    link, rig = make_link()
    with link:
        rig.robot.left_counter = rig.robot.right_counter = 10000.0
        before = link.read_steps()
        rig.port.inject(rig.robot.reset())
        rig.clock.sleep(0.1)
        rig.robot.left_counter = 50.0  # a few steps since the reset (wheels moved again)
        after = link.read_steps()
        assert link.stats.resets_detected == 1
        assert len(rig.resets) == 1 and rig.resets[0].reason == "banner"
        assert rig.resets[0].last_reading == before
        assert after.raw_left == 50
        assert after.left == before.left + 50  # continuous across the reset
        assert after.right == before.right
        assert link.stats.discontinuities == 0 and link.stats.rejected_replies == 0


def test_counters_back_to_zero_without_banner_are_a_reset() -> None:
    link, rig = make_link()
    with link:
        rig.robot.left_counter = rig.robot.right_counter = 20000.0
        before = link.read_steps()
        rig.robot.reset()  # banner lost (e.g. Bluetooth was down during the boot)
        after = link.read_steps()
        assert link.stats.resets_detected == 1
        assert rig.resets and rig.resets[0].reason == "counters"
        assert after.left == before.left and after.raw_left == 0
        assert link.stats.rejected_replies == 1  # the first low reading waited for confirmation


# ---------------------------------------------------------------- reconnect


def test_port_loss_reconnects_and_keeps_odometry() -> None:
    link, rig = make_link()
    with link:
        rig.robot.left_counter = 1234.0
        before = link.read_steps()
        rig.port.broken = True
        after = link.read_steps()
        assert link.stats.reconnects == 1
        assert len(rig.ports) == 2 and rig.ports[0].closed
        # handshake again: the padded S first, V, then the confirmed S
        assert rig.port.written[:3] == [emergency_stop_bytes(), b"V\r", b"S\r"]
        assert after.left == before.left


def test_a_failed_handshakes_stop_is_known_to_the_counter_checks() -> None:
    """The port fails while the robot drives; the reconnect's first handshake gets no V reply,
    but its opening S stopped the wheels; the second one works. The counters then are what the
    known commands predict: taken at the first read, no reset, the robot's own count."""
    link, rig = make_link()
    with link:
        link.set_speeds(500, 500)
        rig.clock.sleep(1.0)
        before = link.read_steps()
        rig.port.broken = True
        rig.robot.override("V", *[None] * 4)  # the first handshake's four V tries: no reply
        n_before = len(rig.transactions)
        after = link.read_steps()
        assert link.stats.reconnects == 1 and len(rig.ports) == 3
        reads = [t for t in rig.transactions[n_before:] if t.command == "Q" and t.ok]
        assert len(reads) == 1, reads  # not a first reading to confirm: the commands predict it
        assert link.stats.resets_detected == 0 and link.stats.discontinuities == 0
        assert before.left == after.left == rig.robot.counters()[0]  # stopped at the first S


def test_explicit_reconnect_rebases_after_a_long_outage() -> None:
    link, rig = make_link()
    with link:
        link.set_speeds(1000, 1000)
        rig.clock.sleep(0.5)
        before = link.read_steps()
        rig.port.broken = True
        rig.clock.sleep(60.0)  # robot drove on for a minute: 60000 steps, ambiguous in int16
        link.reconnect()
        after = link.read_steps()
        assert after.left == before.left  # re-based, no wrap-induced jump backwards
        assert link.stats.discontinuities == 1
        assert link.stats.reconnects == 1


@pytest.mark.parametrize("auto_reconnect", [True, False])
def test_port_failing_during_a_resync_reconnects_or_is_a_link_error(auto_reconnect: bool) -> None:
    """The robot stops answering; the port fails while the link resyncs after the second lost
    reply (Bluetooth gone): a reconnect, or a LinkError for the caller that reconnects itself
    (the link node), never the port's own exception."""
    link, rig = make_link(auto_reconnect=auto_reconnect)
    with link:
        link.read_steps()
        rig.robot.silent = True

        def on_transaction(transaction: Transaction) -> None:
            rig.transactions.append(transaction)
            if transaction.command == "Q" and not transaction.ok and transaction.retries == 1:
                rig.port.broken = True  # before the resync that follows this try

        link.on_transaction = on_transaction
        if auto_reconnect:
            rig.robot.silent = False  # (only the new port's robot answers)
            rig.robot.override("Q", None, None)
            link.read_steps()
            assert link.stats.reconnects == 1
        else:
            with pytest.raises(LinkError, match="port failed"):
                link.read_steps()


def test_reconnect_budget_spent_raises_link_lost() -> None:
    link, rig = make_link(reconnect_attempts=3)
    link.open()
    rig.port.broken = True
    rig.unplugged = True
    start = rig.clock.now
    with pytest.raises(LinkLostError, match="fake://robot"):
        link.read_steps()
    assert rig.clock.now - start == pytest.approx(0.2, abs=0.01)  # two delays between 3 tries
    assert not link.is_open


def test_without_auto_reconnect_port_loss_is_a_link_error() -> None:
    link, rig = make_link(auto_reconnect=False)
    with link:
        rig.port.broken = True
        with pytest.raises(LinkError) as info:
            link.stop()
        assert not isinstance(info.value, LinkLostError)


# ---------------------------------------------------------------- one transaction in flight


def test_concurrent_callers_never_overlap_transactions() -> None:
    link, rig = make_link()
    errors: list[BaseException] = []
    with link:

        def worker(action: Callable[[], object]) -> None:
            try:
                for _ in range(200):
                    action()
            except BaseException as err:  # pragma: no cover - reported below
                errors.append(err)

        threads = [
            threading.Thread(target=worker, args=(link.read_steps,)),
            threading.Thread(target=worker, args=(lambda: link.set_speeds(10, 10),)),
            threading.Thread(target=worker, args=(lambda: link.request("N"),)),
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=20)
    assert not errors
    assert not rig.robot.violations
    assert link.stats.transactions == 600 + 1  # + the S of the handshake
    assert link.stats.retries == 0


def test_transaction_records() -> None:
    link, rig = make_link()
    with link:
        link.read_steps()  # the very first reading is read twice (confirmed by the second)
        assert [t.ok for t in rig.transactions if t.command == "Q"] == [False, True]
        link.read_steps()
    record = rig.transactions[-1]
    assert record.command == "Q" and record.ok and record.retries == 0
    assert record.tx == b"Q\r" and record.rx == b"q,0,0\r\n"
    assert record.rtt_ms >= 0 and record.t_ns > 0


def test_reconnect_retries_until_the_port_is_back() -> None:
    link, rig = make_link(reconnect_attempts=5)
    unplugged_at = float("inf")

    def sleep_and_replug(seconds: float) -> None:
        rig.clock.sleep(seconds)
        if rig.clock.now - unplugged_at >= 0.25:
            rig.unplugged = False

    link._sleep = sleep_and_replug  # type: ignore[assignment]
    with link:
        rig.robot.left_counter = 77.0
        link.read_steps()
        rig.port.broken = True
        rig.unplugged = True
        unplugged_at = rig.clock.now
        reading = link.read_steps()
        assert reading.left == 77
        assert link.stats.reconnects == 1
        assert len(rig.ports) == 2  # failed attempts never got a port


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=24), min_size=4, max_size=4))
def test_arbitrary_replies_give_a_valid_reading_or_a_link_error(replies: list[bytes]) -> None:
    link, rig = make_link(retries=3)
    with link:
        rig.robot.override("Q", *replies)
        try:
            reading = link.read_steps()
        except (LinkTimeoutError, ProtocolError):
            pass
        else:
            assert (reading.raw_left, reading.raw_right) == (0, 0)  # the robot is at 0
        # the link is still usable afterwards
        assert link.read_steps().left == 0
