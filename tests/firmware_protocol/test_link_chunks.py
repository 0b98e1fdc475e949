"""The link's read strategy on ports that hand replies over in arbitrary pieces.

The link asks a port for exactly the rest of a binary reply, and for what is waiting (at least
one byte) of an ASCII one. These tests run it against a scripted port that delivers bytes
in random chunks or one at a time, with blocking (pyserial-like) or short (socket-like) reads, on
a fake clock: results, resync and reset detection must not depend on the chunking, and a
well-formed reply must never make a read wait for the port timeout (asking for more than the
reply has).
"""

from __future__ import annotations

import random
from collections import deque
from collections.abc import Callable

import pytest

from firmware_protocol.link import EpuckLink
from tests.firmware_protocol.test_link import BANNER, FakeClock, FakeEpuck, fake_clock_options

BYTE_S = 10 / 115200


class ChunkPort:
    """A pyserial-like port whose far end is a :class:`FakeEpuck` and whose bytes arrive in chunks.

    Every reply is cut into ``chunk()``-byte pieces that arrive one after the other at the byte
    rate of 115200 baud on the fake clock. ``read(size)`` waits (advancing the clock) until
    ``size`` bytes have arrived (pyserial), or with ``short_reads`` until at least one has (like a
    socket), at most the port timeout; a read that runs into its timeout is counted in
    ``over_asks``. Writing while reply bytes are unread or still arriving is a violation.
    """

    def __init__(
        self,
        robot: FakeEpuck,
        timeout: float,
        chunk: Callable[[], int],
        *,
        short_reads: bool = False,
    ) -> None:
        self.robot = robot
        self.clock = robot.clock
        self.timeout = timeout
        self.chunk = chunk
        self.short_reads = short_reads
        self.arrived = bytearray()
        self.in_flight: deque[tuple[float, bytes]] = deque()
        self._last = 0.0
        self.over_asks = 0
        self.read_sizes: list[int] = []

    def _queue(self, data: bytes) -> None:
        t = max(self.clock.now, self._last)
        i = 0
        while i < len(data):
            piece = data[i : i + max(1, self.chunk())]
            i += len(piece)
            t += len(piece) * BYTE_S
            self.in_flight.append((t, piece))
        self._last = t

    def _release(self) -> None:
        while self.in_flight and self.in_flight[0][0] <= self.clock.now:
            self.arrived += self.in_flight.popleft()[1]

    @property
    def in_waiting(self) -> int:
        self._release()
        return len(self.arrived)

    def write(self, data: bytes) -> int:
        self._release()
        if self.arrived or self.in_flight:
            unread = bytes(self.arrived) + b"".join(piece for _, piece in self.in_flight)
            self.robot.violations.append(f"write {data!r} while {unread!r} unread")
        self._queue(self.robot.receive(bytes(data)))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        self.read_sizes.append(size)
        self._release()
        deadline = self.clock.now + self.timeout
        wanted = 1 if self.short_reads else size
        while len(self.arrived) < wanted:
            if not self.in_flight or self.in_flight[0][0] > deadline:
                self.over_asks += 1
                self.clock.now = max(self.clock.now, deadline)
                break
            self.clock.now = max(self.clock.now, self.in_flight[0][0])
            self._release()
        data = bytes(self.arrived[:size])
        del self.arrived[:size]
        return data

    def reset_input_buffer(self) -> None:
        self._release()
        self.arrived.clear()

    def close(self) -> None:
        pass

    def inject(self, data: bytes) -> None:
        """Unsolicited bytes from the robot (late replies, a banner), arriving from now on."""
        self._queue(data)


CHUNKINGS = ["bytes", "random", "random-short", "bytes-short"]


def make_chunk_link(
    chunking: str, firmware: str = "asercom", *, seed: int = 0, **kwargs: object
) -> tuple[EpuckLink, FakeEpuck, list[ChunkPort]]:
    clock = FakeClock()
    robot = FakeEpuck(clock, firmware=firmware)
    rng = random.Random(seed)
    chunk = (lambda: 1) if chunking.startswith("bytes") else (lambda: rng.randint(1, 9))
    ports: list[ChunkPort] = []

    def factory(url: str, timeout: float) -> ChunkPort:
        port = ChunkPort(robot, timeout, chunk, short_reads=chunking.endswith("short"))
        ports.append(port)
        return port

    options = fake_clock_options(clock, factory, **kwargs)
    link = EpuckLink("chunks://robot", **options)  # type: ignore[arg-type]
    return link, robot, ports


@pytest.mark.parametrize("chunking", CHUNKINGS)
@pytest.mark.parametrize("firmware", ["btcom113", "asercom", "webots", "epuck2"])
def test_every_reply_is_read_whole_without_waiting_for_the_timeout(
    chunking: str, firmware: str
) -> None:
    link, robot, ports = make_chunk_link(chunking, firmware, seed=len(firmware))
    info = link.open()
    assert info.dialect == ("epuck2" if firmware == "epuck2" else "epuck1")
    port = ports[-1]
    assert port.over_asks == 0 and robot.violations == []  # the handshake too
    link.set_speeds(700, -350)
    readings = []
    for _ in range(25):
        robot.clock.sleep(0.37)  # counters of varying length and sign
        readings.append(link.read_steps())
    assert readings[-1].left == int(robot.left_counter)  # as the robot counted when asked
    assert link.request("N").values == (313, 113, 391, 178, 127, 198, 108, 666)
    assert link.request("A").x == 1892
    assert link.request("C").position == 3
    assert link.request("E").left == 700
    link.stop()
    assert robot.violations == []
    assert port.over_asks == 0  # no read asked for more than a reply held
    assert link.stats.retries == link.stats.resyncs == link.stats.rejected_replies == 0
    lefts = [r.left for r in readings]
    rights = [r.right for r in readings]
    assert lefts == sorted(lefts) and lefts[-1] > 25 * 0.37 * 700 * 0.95
    assert rights == sorted(rights, reverse=True) and rights[-1] < -25 * 0.37 * 350 * 0.95


@pytest.mark.parametrize("chunking", CHUNKINGS)
def test_binary_replies_are_read_in_exactly_their_length(chunking: str) -> None:
    link, robot, ports = make_chunk_link(chunking, binary_steps=True, seed=7)
    link.open()
    port = ports[-1]
    link.set_speeds(400, 400)
    for _ in range(10):
        robot.clock.sleep(0.21)
        reading = link.read_steps()
    assert reading.left == int(robot.left_counter)
    assert robot.received.count(b"\xaf") == 11  # (the first reading is read twice)
    assert port.over_asks == 0 and robot.violations == []
    if not chunking.endswith("short"):
        assert port.read_sizes.count(4) >= 11  # one read of the whole reply per request


@pytest.mark.parametrize("chunking", CHUNKINGS)
def test_late_reply_and_garbage_are_survived_in_any_chunking(chunking: str) -> None:
    link, robot, ports = make_chunk_link(chunking, seed=3)
    link.open()
    ports[-1].inject(b"d\r\n")  # a late acknowledgement ahead of the next reply
    assert link.read_steps().left == 0
    robot.override("Q", b"q,12\r\n", b"\xff\xfe\x13garbage\r\n", b"q,1,2,3,4\r\n")
    reading = link.read_steps()  # three bad replies, then the real one
    assert (reading.raw_left, reading.raw_right) == (0, 0)
    assert link.stats.rejected_replies >= 3
    assert link.stats.resyncs >= 1  # retried at once twice, then a resync
    assert link.read_steps().left == 0


@pytest.mark.parametrize("chunking", CHUNKINGS)
def test_banner_split_across_chunks_is_a_reset(chunking: str) -> None:
    resets = []
    link, robot, ports = make_chunk_link(chunking, seed=11, on_reset=resets.append)
    link.open()
    link.set_speeds(500, 500)
    robot.clock.sleep(1.0)
    before = link.read_steps()
    robot.reset()
    ports[-1].inject(BANNER)
    robot.clock.sleep(0.5)
    after = link.read_steps()
    assert link.stats.resets_detected == 1 and len(resets) == 1
    assert after.left >= before.left  # odometry continues across the reset


@pytest.mark.parametrize("chunking", ["bytes", "random"])
def test_truncated_reply_times_out_then_retries(chunking: str) -> None:
    link, robot, _ = make_chunk_link(chunking, seed=5)
    link.open()
    robot.override("Q", b"q,5")  # never terminated
    assert link.read_steps().left == 0
    assert link.stats.timeouts == 1 and link.stats.retries == 1


@pytest.mark.parametrize("chunking", ["bytes", "random"])
def test_rejected_first_reply_reads_its_newline_before_the_retry(chunking: str) -> None:
    link, robot, ports = make_chunk_link(chunking, seed=17)
    link.open()
    link.read_steps()
    robot.override("Q", b"q,9000,9000\r\n")  # moved faster than any speed allows
    assert link.read_steps().left == 0
    assert link.stats.rejected_replies == 1
    assert robot.violations == [] and ports[-1].over_asks == 0


def test_reply_lines_ending_in_a_bare_cr_still_read() -> None:
    """A device that ends its lines with \r alone: each reply costs one port read timeout
    (waiting for a \n that does not come), and the reading is taken."""
    link, robot, ports = make_chunk_link("random", seed=19)
    link.open()
    link.read_steps()
    over_asks = ports[-1].over_asks
    robot.override("Q", b"q,0,0\r", b"q,0,0\r")
    assert link.read_steps().left == 0
    assert link.read_steps().left == 0
    assert link.stats.retries == link.stats.rejected_replies == 0
    # per reply: one read asks for the \n that does not come
    assert robot.violations == [] and ports[-1].over_asks - over_asks == 2
