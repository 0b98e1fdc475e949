"""The adaptive per-try reply deadline of EpuckLink and what keeps late replies from being
mistaken for the reply to a later try.

Scripted cases run on the fake port and clock of ``test_link`` (no real time); the simulator
cases use ``epucksim://`` with latency spikes longer than the adaptive deadline, and check every
reading against the simulator's ground truth. Nothing here measures speed.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import pytest

import firmware_protocol  # noqa: F401  (registers epucksim://)
from firmware_protocol.codec import padding
from firmware_protocol.errors import LinkTimeoutError
from firmware_protocol.link import EpuckLink, LinkSettings, RttEstimator, Transaction
from firmware_protocol.simulator import SimOptions, SimulatedEpuck
from tests.firmware_protocol.test_link import (
    FakeClock,
    FakeEpuck,
    FakePort,
    fake_clock_options,
)

SLACK = 4
"""Steps a reading may differ from ground truth: the link's rate-invariant slack plus rounding."""
WIRE_BYTE_S = 10.0 / 115200
FLOOR_S = LinkSettings().deadline_floor_s


class LatePort(FakePort):
    """A fake port whose robot can hold a reply back and deliver it ahead of the next one."""

    def __init__(self, robot: FakeEpuck, timeout: float) -> None:
        super().__init__(robot, timeout)
        self.late = b""

    def write(self, data: bytes) -> int:
        before, late = len(self.rx), self.late
        self.late = b""
        written = super().write(data)  # may hold back this write's reply (sets self.late)
        self.rx[before:before] = late  # on the wire before the reply to this write
        return written


def fake_link(**kwargs: object) -> tuple[EpuckLink, FakeEpuck, FakeClock, list[LatePort]]:
    clock = FakeClock()
    robot = FakeEpuck(clock)
    ports: list[LatePort] = []

    def factory(url: str, timeout: float) -> LatePort:
        port = LatePort(robot, timeout)
        ports.append(port)
        return port

    options = fake_clock_options(clock, factory, **kwargs)
    return EpuckLink("fake://robot", **options), robot, clock, ports  # type: ignore[arg-type]


# ---------------------------------------------------------------- the estimator


def test_estimator_follows_rfc_6298() -> None:
    est = RttEstimator()
    est.add(0.010, 7)
    assert est.srtt_s == pytest.approx(0.010) and est.rttvar_s == pytest.approx(0.005)
    est.add(0.018, 9)
    assert est.rttvar_s == pytest.approx(0.75 * 0.005 + 0.25 * 0.008)
    assert est.srtt_s == pytest.approx(0.875 * 0.010 + 0.125 * 0.018)
    assert est.bound_s == pytest.approx(est.srtt_s + 4 * est.rttvar_s)
    assert est.samples == 2 and est.rx_bytes == 9


def test_configured_timeout_until_sampled_then_clamped() -> None:
    link, _robot, _clock, _ = fake_link()
    with link:
        link.read_steps()
        assert link.stats.reply_deadline_s == 0.2  # no Q sampled before this one
        link.read_steps()
        link.read_steps()
        est = link.stats.rtt["Q"]
        assert est.samples == 3
        # the fake answers at once: the deadline is the floor above the wire time of "Q\r" + reply
        wire = (2 + est.rx_bytes) * WIRE_BYTE_S
        assert link.stats.reply_deadline_s == pytest.approx(wire + FLOOR_S)


def test_deadline_never_exceeds_the_configured_timeout() -> None:
    link, _robot, _clock, _ports = fake_link()
    with link:
        for _ in range(10):
            link.read_steps()
        link.settings.timeout = 0.01  # shorter than the floor: the configured timeout wins
        link.read_steps()
        assert link.stats.reply_deadline_s == 0.01


def test_retried_transactions_are_not_sampled() -> None:
    """Karn's rule: a reply after a retry may belong to an earlier try."""
    link, robot, _clock, _ = fake_link()
    with link:
        link.read_steps()
        samples = link.stats.rtt["Q"].samples
        robot.override("Q", None)  # first try lost, second answered
        link.read_steps()
        assert link.stats.retries == 1
        assert link.stats.rtt["Q"].samples == samples


def test_switched_off_the_deadline_is_the_configured_timeout() -> None:
    link, robot, clock, _ = fake_link(adaptive_deadline=False)
    with link:
        for _ in range(12):
            link.read_steps()
        assert link.stats.reply_deadline_s == 0.2
        robot.override("Q", None)
        t0 = clock.now
        link.read_steps()
        assert clock.now - t0 >= 0.2  # the lost reply cost the whole timeout
        assert link.stats.early_timeouts == 0


def test_lost_reply_costs_the_adaptive_deadline_and_no_retry_budget() -> None:
    link, robot, clock, _ = fake_link(retries=0)
    with link:
        for _ in range(10):
            link.read_steps()
        robot.override("Q", None)  # lost: with retries=0 the early try is still retried
        t0 = clock.now
        link.read_steps()
        assert clock.now - t0 < 0.2  # not the configured timeout (fake clock: no real time)
        assert link.stats.early_timeouts == 1 and link.stats.timeouts == 1
        assert link.stats.retries == 1


def test_a_silent_robot_is_waited_for_as_long_as_without_adaptation() -> None:
    """A reboot (≈1 s of silence) must fall inside one request's tries, adaptive or not."""
    for adaptive in (False, True):
        link, robot, clock, _ = fake_link(adaptive_deadline=adaptive)
        with link:
            for _ in range(10):
                link.read_steps()
            robot.silent = True
            t0 = clock.now
            with pytest.raises(LinkTimeoutError):
                link.read_steps()
            assert clock.now - t0 >= (link.settings.retries + 1) * link.settings.timeout


# ---------------------------------------------------------------- late replies


def _hold_back(port_of: Callable[[], LatePort], robot: FakeEpuck) -> None:
    """Script the Q replies: try 1's comes late (during try 2, taken as its reply), and try 2's
    comes later still, ahead of the reply to the next request."""
    held: list[bytes] = []

    def first(normal: bytes) -> bytes:
        held.append(normal)
        return b""

    def second(normal: bytes) -> bytes:
        port_of().late = normal  # arrives after this request is over
        return held.pop()

    robot.override("Q", first, second)


def test_late_ascii_reply_is_never_read_as_the_next_binary_reply() -> None:
    """-Q lost three times (the first try and its retries behind markers: then a resync), then
    ASCII Q (after the resync's bare \r) late twice: the next request must not read a stale q
    line as its 4 binary bytes (nor as its own reply): a marker exchange proves it is stale."""
    link, robot, _clock, ports = fake_link(binary_steps=True)
    with link:
        link.set_speeds(300, 300)
        for _ in range(10):
            link.read_steps()
        robot.drop_binary = 3  # tries 0-2 (-Q): no reply; then ASCII
        _hold_back(lambda: ports[-1], robot)
        link.read_steps()
        assert link.stats.early_timeouts >= 2 and link.stats.resyncs >= 1
        assert robot.received.count(b"Q") >= 2  # both held-back ASCII tries happened
        syncs = link.stats.syncs
        for _ in range(5):
            reading = link.read_steps()
            truth = robot.counters()
            assert truth[0] - SLACK <= reading.raw_left <= truth[0]
            assert truth[1] - SLACK <= reading.raw_right <= truth[1]
        assert link.stats.syncs == syncs + 1  # a q line may still come: a marker first
        assert link.stats.rejected_replies >= 1  # a stale q line was seen and not used
        assert not robot.violations


def test_late_ascii_reply_is_never_taken_for_the_next_ascii_reply() -> None:
    link, robot, clock, ports = fake_link()
    with link:
        link.set_speeds(300, 300)
        for _ in range(10):
            link.read_steps()
        _hold_back(lambda: ports[-1], robot)
        link.read_steps()
        clock.sleep(1.0)  # the robot drives on: a stale reading would be 300 steps behind
        reading = link.read_steps()
        truth = robot.counters()
        assert truth[0] - SLACK <= reading.raw_left <= truth[0]
        assert link.stats.syncs == 1


def test_a_different_request_needs_no_marker() -> None:
    """A reply of another letter proves the late one has come (the firmware answers in order)."""
    link, robot, _clock, ports = fake_link()
    with link:
        for _ in range(10):
            link.read_steps()
        _hold_back(lambda: ports[-1], robot)
        link.read_steps()
        syncs = link.stats.syncs  # the retry went out behind a marker
        link.set_speeds(100, 100)  # the late q line arrives first and is skipped
        link.read_steps()
        assert link.stats.syncs == syncs


# ---------------------------------------------------------------- simulator with latency spikes


def _spiky_url(dialect: str, seed: int, spike: float, extra: str = "") -> str:
    return (
        f"epucksim://?dialect={dialect}&baud=0&latency_ms=0&jitter_ms=0&spike={spike}"
        f"&spike_ms=120&seed={seed}{extra}"
    )


SPIKY = {"timeout": 0.25, "drain_s": 0.02, "resync_drain_s": 0.003, "retries": 4}
"""Spikes of 120 ms: well past the adaptive deadline (wire time + the floor here) and the
resync drains, well short of the timeout."""


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_spiky_latency_drive_and_read_readings_stay_true(dialect: str) -> None:
    with EpuckLink(_spiky_url(dialect, 3, 0.06), **SPIKY) as link:  # type: ignore[arg-type]
        truth = link.port.simulator  # type: ignore[union-attr]
        speeds = [(400, 300), (500, 200), (300, 450)]
        previous = None
        for i in range(300):
            before = truth.step_counters
            reading = link.drive_and_read(*speeds[i % len(speeds)])
            after = truth.step_counters
            assert before[0] - SLACK <= reading.raw_left <= after[0] + SLACK
            assert before[1] - SLACK <= reading.raw_right <= after[1] + SLACK
            if previous is not None:
                assert reading.left >= previous.left - SLACK
            previous = reading
        spikes = sum(1 for _, kind, _ in truth.events if kind == "spike")
        assert spikes > 0 and link.stats.early_timeouts > 0
        assert link.stats.reconnects == 0
        link.stop()
        assert tuple(truth.actual_speeds) == (0.0, 0.0)


@pytest.mark.parametrize("binary_steps", [False, True])
def test_spiky_latency_read_steps_readings_stay_true(binary_steps: bool) -> None:
    """Q after Q: a spike on a retry too leaves a q line on its way after the request; without
    the marker exchange the next request takes it (this case fails within ~40 requests)."""
    url = _spiky_url("epuck1", 5, 0.2, "&drop=0.02&corrupt=0.005")
    with EpuckLink(url, binary_steps=binary_steps, **SPIKY) as link:  # type: ignore[arg-type]
        truth = link.port.simulator  # type: ignore[union-attr]
        link.set_speeds(400, 250)
        for i in range(200):
            if i % 50 == 49:
                link.set_speeds(400 - i, 250 + i)
            before = truth.step_counters
            reading = link.read_steps()
            after = truth.step_counters
            assert before[0] - SLACK <= reading.raw_left <= after[0] + SLACK
            assert before[1] - SLACK <= reading.raw_right <= after[1] + SLACK
        assert link.stats.early_timeouts > 0 and link.stats.syncs > 0
        est = link.stats.rtt["-Q" if binary_steps else "Q"]
        assert est.samples > 0 and math.isfinite(est.bound_s)
        assert 0 < link.stats.reply_deadline_s <= link.settings.timeout
        link.stop()


# ---------------------------------------------------------------- a retried drive_and_read


class _DroppingSim(SimulatedEpuck):
    """The simulator, dropping the next ``drop_next`` replies on request."""

    drop_next = 0

    def _emit(self, data: bytes) -> None:
        if self.drop_next and data:
            self.drop_next -= 1
            self._fw_time += len(data) * self._byte_time  # written, lost on the way
            return
        super()._emit(data)


class _SimPort:
    """A port onto a simulator on the fake clock: a read waits (advances the clock) until the
    bytes are due, at most the port timeout."""

    def __init__(self, sim: SimulatedEpuck, clock: FakeClock, timeout: float) -> None:
        self.sim, self.clock, self.timeout = sim, clock, timeout

    @property
    def in_waiting(self) -> int:
        return self.sim.in_waiting

    def read(self, size: int = 1) -> bytes:
        data = self.sim.read(size)
        if len(data) < size:
            due = self.sim.delivery_time(size - len(data))
            limit = self.clock.now + self.timeout
            self.clock.now = limit if due is None or due > limit else max(due, self.clock.now)
            data += self.sim.read(size - len(data))
        return data

    def write(self, data: bytes) -> int:
        return self.sim.write(data)

    def reset_input_buffer(self) -> None:
        self.sim.reset_input_buffer()

    def close(self) -> None:
        pass


def _driving_link(
    sim_class: type[_DroppingSim], dialect: str = "epuck1", before: bytes = b""
) -> tuple[_DroppingSim, EpuckLink, FakeClock]:
    """A simulator of ``sim_class`` (20 ms latency, no jitter) on a fake clock, a link to it,
    and the clock; ``before``: a command the simulator gets (and answers) before the link opens."""
    clock = FakeClock()
    sim = sim_class(
        dialect, clock=clock, options=SimOptions(latency_ms=20, jitter_ms=0, sensor_noise=0)
    )
    if before:
        sim.write(before)
        clock.sleep(0.1)
        sim.read(64)
    link = EpuckLink(
        "fake://sim", timeout=0.25, drain_s=0.05, resync_drain_s=0.05, clock=clock,
        power_save="off",  # a D every cycle: these tests follow the −D −Q packet's retries
        sleep=clock.sleep, wall_clock_ns=clock.ns,
        port_factory=lambda url, timeout: _SimPort(sim, clock, timeout),
    )
    return sim, link, clock


def _drive_at_800(link: EpuckLink, clock: FakeClock) -> None:
    """20 cycles at 800 steps/s: enough samples for the adaptive deadline."""
    for _ in range(20):
        link.drive_and_read(800, 800)
        clock.sleep(0.01)


def test_retried_drive_and_read_accepts_counters_at_the_new_speeds() -> None:
    """The first try's D was executed but its reply lost: the retry's counters follow the new
    speeds, and must not be judged by the old ones (that rejected true readings until the
    request failed, and the daemon reconnected)."""
    sim, link, clock = _driving_link(_DroppingSim)
    with link:
        _drive_at_800(link, clock)
        sim.drop_next = 1
        reading = link.drive_and_read(100, 100)
        assert link.stats.early_timeouts == 1 and link.stats.retries == 1
        assert link.stats.rejected_replies == 0
        truth = sim.step_counters
        assert truth[0] - SLACK <= reading.raw_left <= truth[0]
        link.stop()


def test_nothing_after_a_resync_begins_a_line_with_zeros() -> None:
    """A resync's bare CR leaves the parser taking the next byte, a zero too, as a line's first
    (§2.2): the write after it goes without the padding, so no ``z,Command not found`` answers
    the link's own zeros and takes the place of a reply."""
    sim, link, clock = _driving_link(_DroppingSim)
    records: list[Transaction] = []
    with link:
        _drive_at_800(link, clock)
        link.on_transaction = records.append
        sim.drop_next = 3
        reading = link.drive_and_read(100, 100)
        resyncs = [t.tx for t in records if t.command == "resync"]
        assert resyncs == [padding("epuck1") + b"\r", b"\r"]
        assert not any(b"Command not found" in t.rx for t in records)
        assert [(t.command, t.ok) for t in records][-1] == ("Q", True)
        truth = sim.step_counters
        assert truth[0] - SLACK <= reading.raw_left <= truth[0]
        link.stop()
        assert tuple(sim.actual_speeds) == (0.0, 0.0)


class _TamperingSim(_DroppingSim):
    """The simulator, reporting ``report_left`` as the left counter in its next counter reply."""

    report_left: int | None = None

    def _emit(self, data: bytes) -> None:
        if self.report_left is not None and data.startswith(b"q,"):
            right = int(data[2:].strip().split(b",")[1])
            data = f"q,{self.report_left},{right}\r\n".encode()
            self.report_left = None
        elif self.report_left is not None and len(data) == 4:  # binary −Q
            right = struct.unpack("<hh", data)[1]
            data = struct.pack("<hh", self.report_left, right)
            self.report_left = None
        super()._emit(data)


def test_after_a_retried_drive_and_read_the_speeds_are_old_or_new_not_unknown() -> None:
    """The retry fell back to ASCII Q, so the first try's D may or may not have run: the wheels
    turn at the old or the new speeds (both forward here), not at unknown ones. A reply one
    step behind the last reading is then impossible and rejected (judged by the physical limit
    alone, as "unknown", it passed)."""
    sim, link, clock = _driving_link(_TamperingSim)
    with link:
        _drive_at_800(link, clock)
        sim.drop_next = 1
        before = link.drive_and_read(100, 100)
        assert link.stats.retries == 1 and link.stats.rejected_replies == 0
        sim.report_left = before.raw_left - 1  # well-formed, one step back
        after = link.read_steps()
        assert link.stats.rejected_replies == 1
        assert after.left >= before.left and after.right >= before.right
        link.stop()


class _DelayingSim(_DroppingSim):
    """The simulator, delaying its next reply by ``delay_next`` seconds (later replies queue
    behind it), and keeping every 4-byte binary reply it sends in ``binary_replies``."""

    delay_next = 0.0

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.binary_replies: list[bytes] = []

    def _emit(self, data: bytes) -> None:
        if len(data) == 4 and not data.endswith(b"\r\n"):
            self.binary_replies.append(data)
        extra, self.delay_next = (self.delay_next, 0.0) if data else (0.0, self.delay_next)
        self._latency += extra
        try:
            super()._emit(data)
        finally:
            self._latency -= extra


def test_lost_drive_and_read_reply_is_retried_in_binary_behind_a_marker() -> None:
    """No bare \r after a lost −D −Q reply: the retry is the marker and the same binary packet
    in one write (one round trip), the speeds count as sent, and the next cycle is binary
    again."""
    sim, link, clock = _driving_link(_DroppingSim)
    records: list[Transaction] = []
    with link:
        _drive_at_800(link, clock)
        link.on_transaction = records.append
        sim.drop_next = 1
        reading = link.drive_and_read(100, 100)
        assert [(t.command, t.ok) for t in records] == [
            ("-D-Q", False), ("sync", True), ("-D-Q", True)
        ]
        assert records[1].tx + records[2].tx == padding("epuck1") + b"\rC\r" + records[0].tx
        assert link.stats.resyncs == 0 and link.last_commanded == (100, 100)
        truth = sim.step_counters
        assert truth[0] - SLACK <= reading.raw_left <= truth[0]
        records.clear()
        link.drive_and_read(200, 200)
        assert [t.command for t in records] == ["-D-Q"]
        link.stop()


def test_late_binary_reply_ahead_of_the_marker_is_never_taken_for_the_retry() -> None:
    """The first try's reply is late, not lost: it arrives during the retry, ahead of the
    marker's reply. The retry's counters are the 4 bytes after the marker reply (its own
    reply), not the late ones (41 steps older at 800 steps/s)."""
    sim, link, clock = _driving_link(_DelayingSim)
    with link:
        _drive_at_800(link, clock)
        sim.delay_next = 0.03  # past the adaptive deadline, within the retry's
        sent = len(sim.binary_replies)
        reading = link.drive_and_read(800, 800)
        late, fresh = sim.binary_replies[sent:]
        assert link.stats.early_timeouts == 1 and link.stats.syncs == 1
        assert link.stats.rejected_replies == 1  # the late reply, skipped by the marker read
        assert struct.pack("<hh", reading.raw_left, reading.raw_right) == fresh != late
        link.stop()


def test_epuck2_binary_counters_past_16_bits_are_extended_not_wrapped() -> None:
    """e-puck2 answers −Q with the low 16 bits of its 32-bit counters (§2 Q): driving across
    ±32768 with binary drive_and_read, every reading follows the true counters, and an ASCII
    read after it agrees."""
    # counters just inside 16 bits before the link opens
    sim, link, clock = _driving_link(_DroppingSim, "epuck2", b"P,32000,-32000\r")
    with link:
        first = link.read_steps()  # ASCII: the full 32-bit counters
        assert (first.raw_left, first.raw_right) == (32000, -32000)
        lag = 1100 * 0.05  # the reply's 20 ms on the way back, and then some
        for _ in range(40):  # 1100 steps/s for > 1 s: across +32768 and −32768
            reading = link.drive_and_read(1100, -1100)
            truth = sim.step_counters
            assert truth[0] - lag <= reading.raw_left <= truth[0]
            assert truth[1] <= reading.raw_right <= truth[1] + lag
            assert reading.left - first.left == reading.raw_left - 32000
            clock.sleep(0.03)
        assert reading.raw_left > 32768 and reading.raw_right < -32768
        assert link.stats.rejected_replies == 0
        link.stop()
        last = link.read_steps()
        assert (last.raw_left, last.raw_right) == tuple(sim.step_counters)
        assert last.left - first.left == last.raw_left - 32000  # odometry continuous
