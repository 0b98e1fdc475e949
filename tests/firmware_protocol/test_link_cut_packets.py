"""A binary packet cut short never leaves the robot driving: the link's padded recovery stops it.

The firmware reads a binary command's payload blockingly and then reads on to a 0x00
(docs/protocol.md §3.1), and the simulator follows that loop: after a cut-short packet the next
bytes the host sends complete its payload. Every binary packet the project sends (and the other
binary commands of the codec) is cut at every point, on both dialects, while the robot drives;
then the link recovers (``stop``, ``reconnect``, the next control cycle) or the supervisor's
stop bytes alone are written, and the simulator's ground truth must show the wheels stopped and
the link working again.
"""

from __future__ import annotations

import pytest

import firmware_protocol  # noqa: F401  (registers epucksim://)
from firmware_protocol import codec
from firmware_protocol.codec import emergency_stop_bytes, padding
from firmware_protocol.link import EpuckLink, send_emergency_stop
from firmware_protocol.simulator import SimOptions, SimulatedEpuck
from tests.helpers.clock import FakeClock


class SimPort:
    """A pyserial-like port on a :class:`SimulatedEpuck` sharing the fake clock: a read that
    finds too few bytes moves the clock to the next delivery (at most the port timeout)."""

    def __init__(self, sim: SimulatedEpuck, clock: FakeClock, timeout: float) -> None:
        self.sim = sim
        self.clock = clock
        self.timeout = timeout
        self.buffer = bytearray()
        self.cut_next: int | None = None
        """The next write loses all but its first ``cut_next`` bytes (an uplink loss)."""

    def _pull(self) -> None:
        self.buffer += self.sim.read()

    @property
    def in_waiting(self) -> int:
        self._pull()
        return len(self.buffer)

    def read(self, size: int = 1) -> bytes:
        self._pull()
        end = self.clock.now + self.timeout
        while len(self.buffer) < size:
            due = self.sim.next_delivery_time()
            if due is None or due > end:
                self.clock.now = max(self.clock.now, end)
                self._pull()
                break
            self.clock.now = max(self.clock.now + 1e-6, due)
            self._pull()
        out = bytes(self.buffer[:size])
        del self.buffer[:size]
        return out

    def write(self, data: bytes, /) -> int:
        if self.cut_next is not None:
            data, self.cut_next = data[: self.cut_next], None
        self.sim.write(data)
        return len(data)

    def reset_input_buffer(self) -> None:
        self.buffer.clear()
        self.sim.reset_input_buffer()

    def close(self) -> None:
        pass


def _pair(left: int, right: int) -> bytes:
    return codec.pack_int16_pair(left, right)


PACKETS = {
    # what the link sends: the control cycle and the binary step-counter read
    "-D l r -Q": codec.encode_binary(codec.binary_command("D", _pair(300, -300)),
                                     codec.binary_command("Q")),
    "-Q": codec.encode_binary_query("Q"),
    # the codec's other binary commands
    "-D l r": codec.encode_binary_set_speed(300, -300),
    "-P l r": codec.encode_binary_set_steps(1234, -1234),
    "-N -E -a": codec.encode_binary_query("N", "E", "a"),
}
CASES = [(name, cut) for name, packet in PACKETS.items() for cut in range(1, len(packet))]


def _link(dialect: str, **settings: object) -> tuple[EpuckLink, SimulatedEpuck, FakeClock]:
    clock = FakeClock(50.0)
    sim = SimulatedEpuck(dialect, clock=clock, seed=5,
                         options=SimOptions(latency_ms=10.0, jitter_ms=2.0))

    def factory(url: str, timeout: float) -> SimPort:
        return SimPort(sim, clock, timeout)

    link = EpuckLink("cut://robot", timeout=0.2, retries=3, drain_s=0.05, resync_drain_s=0.02,
                     reconnect_delay_s=0.01, port_factory=factory, clock=clock,
                     sleep=clock.sleep, wall_clock_ns=clock.ns,
                     **{"power_save": "off", **settings})  # (a D every cycle: PACKETS' packet)
    return link, sim, clock


def _driving_then_cut(link: EpuckLink, sim: SimulatedEpuck, name: str, cut: int) -> None:
    link.open()
    link.drive_and_read(500, 500)
    link.drive_and_read(500, 500)
    assert sim.actual_speeds != (0.0, 0.0)
    port = link.port
    assert port is not None
    port.write(PACKETS[name][:cut])


def _works_again(link: EpuckLink, sim: SimulatedEpuck) -> None:
    first = link.read_steps()
    second = link.drive_and_read(200, 200)
    assert sim.clamped_speeds == (200, 200)
    assert second.left >= first.left
    link.stop()
    assert sim.actual_speeds == (0.0, 0.0)
    assert sim.step_counters[0] - 4 <= link.read_steps().raw_left <= sim.step_counters[0]


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize(("name", "cut"), CASES)
def test_stop_after_a_cut_packet_stops_the_robot(dialect: str, name: str, cut: int) -> None:
    link, sim, _ = _link(dialect)
    _driving_then_cut(link, sim, name, cut)
    link.stop()
    assert sim.actual_speeds == (0.0, 0.0)
    _works_again(link, sim)


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize(("name", "cut"), CASES)
def test_reconnect_after_a_cut_packet_stops_the_robot(dialect: str, name: str, cut: int) -> None:
    """The reopened port's handshake (padding, ``\\rS\\r``, ``V``) stops the robot and knows
    it: a cut ``BC 2C 01`` followed by a bare ``\\r`` and ``V\\r`` would drive it at full speed."""
    link, sim, _ = _link(dialect)
    _driving_then_cut(link, sim, name, cut)
    info = link.reconnect()
    assert info.dialect == dialect
    assert sim.actual_speeds == (0.0, 0.0)
    _works_again(link, sim)


OWN_CUTS = [
    (name, cut) for name in ("-D l r -Q", "-Q") for cut in range(1, len(PACKETS[name]))
]


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize(("name", "cut"), OWN_CUTS)
def test_a_cut_try_is_recovered_by_its_retry(dialect: str, name: str, cut: int) -> None:
    """The link's own packet loses its tail on the way (the link does not know): its reply
    never comes, the retry goes behind the padding and a marker, and the wheels end at the
    speeds the request asked for, not at what the cut packet made of the next bytes."""
    link, sim, _ = _link(dialect, binary_steps=True)
    link.open()
    link.drive_and_read(500, 500)
    link.drive_and_read(500, 500)
    port = link.port
    assert isinstance(port, SimPort)
    port.cut_next = cut
    if name == "-Q":
        link.read_steps()
        assert sim.clamped_speeds == (500, 500)
    else:
        link.drive_and_read(300, -300)  # the packet of PACKETS["-D l r -Q"]
        assert sim.clamped_speeds == (300, -300)
    assert port.cut_next is None and link.stats.syncs >= 1
    link.stop()
    assert sim.actual_speeds == (0.0, 0.0)
    _works_again(link, sim)


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize(("name", "cut"), CASES)
def test_supervisor_stop_bytes_alone_stop_the_robot(dialect: str, name: str, cut: int) -> None:
    """What the supervisor writes when the link node died, with nothing else: stopped, and the
    firmware's parser idle again (a new link's handshake works)."""
    link, sim, clock = _link(dialect)
    _driving_then_cut(link, sim, name, cut)
    port = link.port
    assert port is not None
    port.write(emergency_stop_bytes(dialect))
    clock.sleep(0.1)
    assert sim.actual_speeds == (0.0, 0.0)
    link.close()
    link.open()
    _works_again(link, sim)


def test_without_the_padding_a_cut_packet_drives_at_full_speed() -> None:
    """The failure the padding prevents, on the simulator: ``BC 2C 01`` (−D cut after 2 of its
    4 payload bytes), then a bare ``\\r`` and ``V\\r`` (a handshake without the padding): the
    right wheel takes ``\\r V`` as its speed (clamped to the limit) and the S that follows is
    read as binary and ignored."""
    clock = FakeClock(50.0)
    sim = SimulatedEpuck("epuck1", clock=clock, options=SimOptions.instant())
    sim.write(b"\xbc\x2c\x01" + b"\r" + b"V\r" + b"S\r")
    clock.sleep(0.1)
    assert sim.commanded_speeds == (300, 0x560D)  # right: 22029
    assert abs(sim.actual_speeds[1]) == 1000.0
    sim.write(emergency_stop_bytes("epuck1"))
    clock.sleep(0.1)
    assert sim.actual_speeds == (0.0, 0.0)


@pytest.mark.parametrize(("dialect", "size"), [("epuck1", 36), ("epuck2", 20), (None, 36)])
def test_padding_covers_the_longest_payload_and_a_terminator(
    dialect: str | None, size: int
) -> None:
    assert padding(dialect) == bytes(size)
    assert emergency_stop_bytes(dialect) == bytes(size) + b"\rS\r"


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_send_emergency_stop_stops_a_robot_left_in_a_cut_packet(dialect: str) -> None:
    url = f"epucksim://estop-{dialect}?dialect={dialect}&latency_ms=0&jitter_ms=0&baud=0"
    with EpuckLink(url, timeout=0.3) as link:
        link.drive_and_read(800, 800)
        sim = link.port.simulator  # type: ignore[union-attr]
        assert sim.actual_speeds != (0.0, 0.0)
        link.port.write(PACKETS["-D l r -Q"][:2])  # type: ignore[union-attr]
        send_emergency_stop(url, dialect)
        assert sim.actual_speeds == (0.0, 0.0)
