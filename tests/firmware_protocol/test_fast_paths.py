"""The shortcuts taken for throughput (benchmarks/bench_link.py) give what the general code gives.

Each shortcut (the link's first try when nothing is suspect, the one-line ASCII reader, the
judge's common case, the codec's and the unwrapper's fast paths, the frozen records built in one
step, the simulator's wake-up bound) is checked against the general code or against the
behaviour it must keep: a late, garbled, lost or rejected first reply and a port error on the
first try are still handled as before. No test here times anything.
"""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.codec import LineFramer, Speeds, StepCounters
from firmware_protocol.errors import LinkTimeoutError, ProtocolError
from firmware_protocol.link import (
    _STEP_SLACK,
    OdometerReading,
    Transaction,
    _either,
    _reading,
    _Sample,
    _settled_bounds,
    _settled_range,
    _transaction,
    _within,
)
from firmware_protocol.simulator import SimOptions, SimulatedEpuck
from firmware_protocol.unwrap import CounterUnwrapper, wrap_delta
from tests.firmware_protocol.test_link import BANNER, make_link

# ---------------------------------------------------------------- the link's first try


def test_first_try_late_reply_to_an_earlier_command_is_skipped_in_the_same_chunk() -> None:
    """A whole line of another letter (a late reply) in the first chunk is rejected, and the
    reply behind it is taken: the one-line reader's shortcut leaves it to the general loop."""
    link, rig = make_link()
    with link:
        rig.robot.override("Q", lambda normal: b"e,0,0\r\n" + normal)
        assert link.read_steps().left == 0
        assert link.stats.rejected_replies == 1 and link.stats.retries == 0


def test_first_try_garbled_reply_is_retried_behind_a_cr_then_marked() -> None:
    """A garbled first reply: retried at once behind a bare CR, the next request of that kind
    behind a marker (what the general loop did before the shortcut existed)."""
    link, rig = make_link()
    with link:
        rig.robot.override("Q", b"q,12x,4\r\n")
        assert link.read_steps().left == 0
        assert rig.port.written[-2:] == [b"Q\r", b"\rQ\r"]
        assert [t.ok for t in rig.transactions if t.command == "Q"] == [False, True]
        assert [t.retries for t in rig.transactions if t.command == "Q"] == [0, 1]
        link.read_steps()
        assert rig.port.written[-1] == b"C\rQ\r" and link.stats.syncs == 1


def test_first_try_lost_reply_times_out_and_the_retry_succeeds() -> None:
    link, rig = make_link()
    with link:
        rig.robot.override("D", None)
        link.set_speeds(100, -100)
        assert link.stats.timeouts == 1 and link.stats.retries == 1
        assert link.stats.transactions == 2  # (the stop of the handshake, then this one)
        failed = [t for t in rig.transactions if t.command == "D" and not t.ok]
        assert len(failed) == 1 and failed[0].retries == 0 and failed[0].rx == b""


def test_first_try_banner_line_is_a_reset_not_a_reply() -> None:
    link, rig = make_link()
    with link:
        link.read_steps()
        rig.robot.override("Q", lambda normal: BANNER + normal)
        link.read_steps()
        assert link.stats.resets_detected == 1 and len(rig.resets) == 1


def test_first_try_command_not_found_is_reported() -> None:
    link, rig = make_link()
    with link:
        rig.robot.override("N", *[b"z,Command not found\r\n"] * 4)
        with pytest.raises(ProtocolError):
            link.read_proximity()


def test_first_try_port_error_reconnects() -> None:
    link, rig = make_link()
    with link:
        link.read_steps()
        rig.port.broken = True
        assert link.read_steps().left == 0
        assert link.stats.reconnects == 1
        failed = [t for t in rig.transactions if t.command == "Q" and not t.ok]
        assert failed and failed[-1].rx == b"" and failed[-1].retries == 0


def test_first_try_rejected_counters_are_retried_with_their_own_budget() -> None:
    """Counters that moved too fast on the first try are rejected (not a timeout) and the
    request retried; persistent nonsense ends in LinkTimeoutError."""
    link, rig = make_link(retries=1)
    with link:
        link.read_steps()
        rig.robot.override("Q", b"q,9000,9000\r\n")
        assert link.read_steps().left == 0
        assert link.stats.rejected_replies == 1 and link.stats.timeouts == 0
        rig.robot.override("Q", *[b"q,9000,9000\r\n", b"q,-9000,4000\r\n"] * 2)
        with pytest.raises(LinkTimeoutError):
            link.read_steps()


def test_lost_binary_first_reply_is_retried_behind_a_marker() -> None:
    """A binary reply lost on the first try (the shortcut's): the retry goes in one write right
    behind a marker, as the general loop sends it (a binary reply has no letter)."""
    link, rig = make_link(binary_steps=True)
    with link:
        link.read_steps()
        rig.robot.drop_binary = 1
        assert link.read_steps().left == 0
        assert rig.port.written[-2:] == [b"\xaf\x00", b"C\r\xaf\x00"]
        assert link.stats.timeouts == 1 and link.stats.syncs == 1


# ---------------------------------------------------------------- the judge's settled window


@settings(max_examples=400)
@given(
    rate=st.sampled_from([0.0, 1.0, -1.0, 12.5, -12.5, 650.0, -1000.0, 1100.0])
    | st.floats(-1200, 1200),
    core=st.floats(-0.01, 2.0),
    edges=st.floats(0.0, 0.2),
    allowed=st.sampled_from([float(_STEP_SLACK), 17.25, 600.0, 1e5]),
    delta=st.integers(-3000, 3000),
)
def test_settled_range_is_the_within_test_and_the_speed_bound(
    rate: float, core: float, edges: float, allowed: float, delta: int
) -> None:
    """One range per wheel accepts exactly the deltas that the bound of _consistent and
    _within(_settled_bounds(…)) accept (what the judge tested before, per reading)."""
    low, high = _settled_range(rate, core, edges, allowed)
    expected = abs(delta) <= allowed and _within(delta, *_settled_bounds(rate, core, edges))
    assert (low <= delta <= high) == expected


@settings(max_examples=300, deadline=None)
@given(
    speeds=st.tuples(st.integers(-1000, 1000), st.integers(-1000, 1000)) | st.none(),
    since=st.floats(0.0, 0.5),
    gap=st.floats(0.0, 40.0),
    windows=st.tuples(st.floats(0.0, 0.05), st.floats(0.0, 0.05)),
    start=st.tuples(st.integers(-32768, 32767), st.integers(-32768, 32767)),
    delta=st.tuples(st.integers(-40000, 40000), st.integers(-40000, 40000)),
    near=st.tuples(st.integers(-12, 12), st.integers(-12, 12)) | st.none(),
)
def test_plausible_with_a_settled_window_is_the_motion_bounds_test(
    speeds: tuple[int, int] | None,
    since: float,
    gap: float,
    windows: tuple[float, float],
    start: tuple[int, int],
    delta: tuple[int, int],
    near: tuple[int, int] | None,
) -> None:
    """With one settled speed pair (or unknown speeds) since the previous sample, _plausible's
    window gives what the speed bound and _motion_bounds give, wraps and long gaps included."""
    link, _ = make_link()
    with link:
        prev_from = 10.0
        prev = _Sample(start[0], start[1], prev_from, prev_from + windows[0], prev_from)
        t_from = prev.t_to + gap
        if near is not None and speeds is not None:  # about what the speeds drive (both sides
            span = gap + (windows[0] + windows[1]) / 2  # of the bounds, not only far off them)
            delta = tuple(  # type: ignore[assignment]
                round(link._rate(v) * span) + n for v, n in zip(speeds, near, strict=True)
            )
        wrap = lambda v: (v + 32768) % 65536 - 32768  # noqa: E731
        sample = _Sample(
            wrap(start[0] + delta[0]), wrap(start[1] + delta[1]), t_from, t_from + windows[1], 0.0
        )
        link._speed_timeline[:] = [(-1e9, -1e9, None), (prev_from - since - 1, prev_from - since,
                                                         speeds)]  # fmt: skip
        link._window = None
        got = link._plausible(prev, sample)
        d_left = wrap(sample.left - prev.left)
        d_right = wrap(sample.right - prev.right)
        allowed = link._max_steps(prev.t_from, sample.t_to)
        if allowed >= 32768:
            allowed = _STEP_SLACK
        bounds = link._motion_bounds(prev.t_from, prev.t_to, sample.t_from, sample.t_to)
        expected = abs(d_left) <= allowed and abs(d_right) <= allowed
        if expected and bounds is not None:
            expected = _within(d_left, *bounds[0]) and _within(d_right, *bounds[1])
        assert got == expected
        assert link._plausible(prev, sample) == got  # (again, from the kept window)


def test_settled_window_accepts_what_the_speeds_drive_and_nothing_far_off() -> None:
    link, _ = make_link()
    with link:
        prev = _Sample(100, -200, 10.0, 10.01, 10.0)
        link._speed_timeline[:] = [(-1e9, -1e9, None), (9.0, 9.5, (500, -300))]
        rate_l, rate_r = link._rate(500), link._rate(-300)
        sample = _Sample(100 + round(rate_l * 0.2), -200 + round(rate_r * 0.2), 10.2, 10.22, 0.0)
        assert link._plausible(prev, sample)
        window = link._window
        assert window is not None and window[5][0] > 0 > window[5][3]
        for left, right in (
            (sample.left + 40, sample.right),
            (sample.left, sample.right - 40),
            (prev.left - 3, sample.right),
        ):  # too far; too far; backwards
            odd = _Sample(left, right, 10.2, 10.22, 0.0)
            assert not link._plausible(prev, odd)
            assert link._window is window  # same prev, entry and times: the window is kept


# ---------------------------------------------------------------- records built in one step


@given(
    st.integers(-(2**40), 2**40),
    st.integers(-(2**40), 2**40),
    st.integers(-(2**31), 2**31),
    st.integers(-(2**31), 2**31),
    st.integers(0, 2**63),
)
def test_reading_is_the_dataclass(left: int, right: int, rl: int, rr: int, t_ns: int) -> None:
    fast = _reading(left, right, rl, rr, t_ns)
    slow = OdometerReading(left, right, rl, rr, t_ns)
    assert type(fast) is OdometerReading and fast == slow and hash(fast) == hash(slow)
    assert repr(fast) == repr(slow) and dataclasses.asdict(fast) == dataclasses.asdict(slow)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.left = 1  # type: ignore[misc]


def test_transaction_record_is_the_dataclass() -> None:
    fast = _transaction(5, b"Q\r", b"q,0,0\r\n", 1.5, 2, False, "Q")
    slow = Transaction(5, b"Q\r", b"q,0,0\r\n", 1.5, 2, False, "Q")
    assert type(fast) is Transaction and fast == slow and repr(fast) == repr(slow)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.ok = True  # type: ignore[misc]


def test_either_of_one_pair() -> None:
    assert _either((1, 2), (1, 2)) == (1, 2)
    assert _either((1, 2), (3, 4)) == ((1, 2), (3, 4))
    assert _either(((1, 2), (3, 4)), (3, 4)) == ((1, 2), (3, 4))
    assert _either(((1, 2), (3, 4)), (5, 6)) == ((1, 2), (3, 4), (5, 6))
    assert _either(None, (1, 2)) is None


# ---------------------------------------------------------------- codec and unwrapper


_NUMBER = st.one_of(
    st.integers(-(2**33), 2**33).map(str),
    st.sampled_from(["0", "-0", "007", "-32768", "32767", "32768", "2147483648", "99999999999"]),
)


@settings(max_examples=300)
@given(
    command=st.sampled_from(["Q", "E"]),
    left=_NUMBER,
    right=_NUMBER,
    dialect=st.sampled_from([None, "epuck1", "epuck2", "elsewhere"]),
)
def test_pair_replies_parse_as_the_generic_parser(
    command: str, left: str, right: str, dialect: str | None
) -> None:
    line = f"{command.lower()},{left},{right}".encode()
    try:
        expected: object = codec._parse_reply_generic(command, [line], dialect=dialect)
    except (ProtocolError, ValueError) as err:
        expected = (type(err), str(err))
    try:
        got: object = codec.parse_line(command, line, dialect=dialect)
    except (ProtocolError, ValueError) as err:
        got = (type(err), str(err))
    assert got == expected and type(got) is type(expected)
    if isinstance(got, StepCounters | Speeds):
        assert isinstance(expected, StepCounters | Speeds)
        assert dataclasses.asdict(got) == dataclasses.asdict(expected)


@given(
    letter=st.sampled_from(sorted(codec.ASCII_COMMANDS)),
    args=st.lists(st.integers(-(2**32), 2**32), max_size=4),
)
def test_encode_ascii_shortcuts(letter: str, args: list[int]) -> None:
    in_range = all(codec.INT32_MIN <= a <= codec.INT32_MAX for a in args)
    if not in_range:
        with pytest.raises(ValueError):
            codec.encode_ascii(letter, *args)
        return
    assert codec.encode_ascii(letter, *args) == ",".join([letter, *map(str, args)]).encode() + b"\r"


def test_encode_ascii_still_refuses_non_ints() -> None:
    for bad in ((True, 1), (1, 2.0), ("1", 2)):
        with pytest.raises(ValueError):
            codec.encode_ascii("D", *bad)  # type: ignore[arg-type]


def test_framer_has_partial() -> None:
    framer = LineFramer()
    assert not framer.has_partial
    framer.feed(b"q,1")
    assert framer.has_partial and framer.pending == b"q,1"
    framer.feed(b"\r\n")
    assert not framer.has_partial


@settings(max_examples=200)
@given(
    bits=st.sampled_from([2, 8, 16, 32]),
    readings=st.lists(st.integers(-(2**33), 2**33), min_size=1, max_size=30),
)
def test_unwrapper_update_matches_the_definition(bits: int, readings: list[int]) -> None:
    unwrapper = CounterUnwrapper(bits)
    low, high = -(1 << (bits - 1)), (1 << bits) - 1
    value: int | None = None
    last: int | None = None
    for raw in readings:
        if not low <= raw <= high:
            with pytest.raises(ValueError):
                unwrapper.update(raw)
            continue
        if last is None:
            value = raw - (1 << bits) if raw >= 1 << (bits - 1) else raw
        else:
            assert value is not None
            value += wrap_delta(last, raw, bits)
        last = raw
        assert unwrapper.update(raw) == value == unwrapper.value
        assert unwrapper.last_raw == raw


@settings(max_examples=200)
@given(
    bits=st.sampled_from([2, 8, 16, 32]),
    data=st.data(),
)
def test_unwrapper_advance_is_update_for_signed_in_range_readings(
    bits: int, data: st.DataObject
) -> None:
    """The judge's common case feeds signed in-range ints through ``advance``: same totals and
    state as ``update``, from the first reading on (and after a reset)."""
    half = 1 << (bits - 1)
    readings = data.draw(st.lists(st.integers(-half, half - 1), min_size=1, max_size=30))
    fast, slow = CounterUnwrapper(bits), CounterUnwrapper(bits)
    for i, raw in enumerate(readings):
        if i == len(readings) // 2:
            fast.reset(raw, unwrapped=7)
            slow.reset(raw, unwrapped=7)
        assert fast.advance(raw) == slow.update(raw)
        assert (fast.value, fast.last_raw) == (slow.value, slow.last_raw)


def test_unwrapper_refuses_bools_and_keeps_its_width() -> None:
    unwrapper = CounterUnwrapper(16)
    unwrapper.update(3)
    with pytest.raises(ValueError):
        unwrapper.update(True)
    assert unwrapper.bits == 16
    with pytest.raises(AttributeError):
        unwrapper.bits = 32  # type: ignore[misc]


# ---------------------------------------------------------------- the simulator's wake-up bound


class _Clock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


_REQUESTS = [b"V\r", b"Q\r", b"D,300,-200\r", b"N\r", b"\xaf\x00", b"\xbc\x10\x00\x0d\x00\xaf\x00",
             b"\r", b"zz\r", b"E\rQ\r", b"B,1", b"\xcc\x00"]  # fmt: skip


@settings(max_examples=150, deadline=None)
@given(
    writes=st.lists(
        st.tuples(st.sampled_from(_REQUESTS), st.floats(0.0, 0.002)), min_size=1, max_size=5
    ),
    dialect=st.sampled_from(["epuck1", "epuck2"]),
    latency=st.sampled_from([0.0, 3.0]),
    count=st.integers(1, 40),
    lead=st.sampled_from([0.0, 150e-6, 1e-3]),
)
def test_wake_time_is_never_after_the_awaited_bytes(
    writes: list[tuple[bytes, float]], dialect: str, latency: float, count: int, lead: float
) -> None:
    """Waking at ``wake_time(count, lead)`` never comes after the ``count``-th awaited byte is
    readable (nor, with nothing queued, before the firmware may start writing): an adapter
    that sleeps until then misses nothing. Checked against a twin stepped in small increments."""

    def build() -> tuple[SimulatedEpuck, _Clock]:
        clock = _Clock()
        options = SimOptions(latency_ms=latency, jitter_ms=0.0, sensor_noise=0.0)
        return SimulatedEpuck(dialect, clock=clock, options=options), clock

    sim, clock = build()
    twin, twin_clock = build()
    t = 0.0
    for data, gap in writes:
        t += gap
        for s, c in ((sim, clock), (twin, twin_clock)):
            c.t = t
            s.write(data)
    wake, queued = sim.wake_time(count, lead)
    _, was_queued = sim.wait_target(count)
    assert queued == was_queued
    if wake is None:
        assert sim.wait_target(count) == (None, False)
        return
    if not queued:
        first, _ = sim.wait_target(count)
        assert first is not None and wake >= first - 1e-12
    # step the twin until `count` bytes have arrived (or well past the wake time)
    got = 0
    while got < count and twin_clock.t < wake + 0.05:
        twin_clock.t += 2e-6
        got += len(twin.read())
    if got >= count:
        assert twin_clock.t >= wake - 1e-12, (twin_clock.t, wake)


def test_wake_time_with_nothing_queued_is_a_lead_before_the_reply_can_be_in() -> None:
    clock = _Clock()
    options = SimOptions(latency_ms=0.0, jitter_ms=0.0, sensor_noise=0.0)
    sim = SimulatedEpuck(clock=clock, options=options)
    byte = 10 / 115200
    sim.write(b"Q\r")  # the firmware may write once the \r is in, at 2 byte times
    assert sim.wake_time(7) == (pytest.approx(9 * byte), False)
    assert sim.wake_time(7, 100e-6) == (pytest.approx(9 * byte - 100e-6), False)
    assert sim.wake_time(7, 1.0) == (pytest.approx(2 * byte), False)  # never before the \r
    clock.t = 2 * byte
    due, queued = sim.wake_time(7, 1.0)  # queued: the due time itself, whatever the lead
    assert queued and due is not None and due == pytest.approx(9 * byte)
    clock.t = due
    assert sim.read() == b"q,0,0\r\n"
    assert sim.wake_time(1) == (None, False)


def test_wake_time_stops_at_a_scheduled_link_loss() -> None:
    clock = _Clock()
    options = SimOptions(latency_ms=0.0, jitter_ms=0.0, sensor_noise=0.0, disconnect_at=0.0005)
    sim = SimulatedEpuck(clock=clock, options=options)
    sim.write(b"N\r")
    wake, queued = sim.wake_time(60)
    assert not queued and wake == pytest.approx(0.0005)
