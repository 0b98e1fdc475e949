"""Tests of the step-counter unwrapper (§4: 16-bit counters wrap at ±32768 after ~4 m)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.counters import CounterChecker, OdometerReading
from firmware_protocol.unwrap import CounterUnwrapper, wrap_delta


def test_first_reading_is_the_start_value() -> None:
    unwrapper = CounterUnwrapper(16)
    assert unwrapper.last_raw is None
    assert unwrapper.update(1034) == 1034
    assert unwrapper.update(-5) == -5


def test_forward_wrap_keeps_counting() -> None:
    unwrapper = CounterUnwrapper(16)
    unwrapper.update(32000)
    assert unwrapper.update(32767) == 32767
    assert unwrapper.update(-32768) == 32768  # int16 wrap
    assert unwrapper.update(-32000) == 33536


def test_backward_wrap() -> None:
    unwrapper = CounterUnwrapper(16)
    unwrapper.update(-32000)
    assert unwrapper.update(32000) == -33536


def test_unsigned_and_signed_readings_agree() -> None:
    signed, unsigned = CounterUnwrapper(16), CounterUnwrapper(16)
    for raw in (100, 30000, -30000, -1, 5):
        assert signed.update(raw) == unsigned.update(raw & 0xFFFF)


def test_jump_of_more_than_half_is_a_wrap() -> None:
    unwrapper = CounterUnwrapper(16)
    unwrapper.update(0)
    assert unwrapper.update(32767) == 32767  # just under half: forward
    unwrapper = CounterUnwrapper(16)
    unwrapper.update(0)
    assert unwrapper.update(-32767) == -32767


def test_32_bit_counters_of_epuck2() -> None:
    unwrapper = CounterUnwrapper(32)
    unwrapper.update(40000)
    assert unwrapper.update(70000) == 70000  # no 16-bit wrap
    unwrapper.update(2**31 - 10)
    assert unwrapper.update(-(2**31) + 5) == 2**31 + 5


def test_reset_after_p_and_after_robot_reset() -> None:
    unwrapper = CounterUnwrapper(16)
    unwrapper.update(20000)
    unwrapper.reset(0)  # P,0,0
    assert unwrapper.value == 0
    assert unwrapper.update(10) == 10
    unwrapper.reset(0, unwrapped=unwrapper.value)  # robot reset: counters back to 0, keep total
    assert unwrapper.update(7) == 17


def test_bad_readings_raise_value_error() -> None:
    unwrapper = CounterUnwrapper(16)
    with pytest.raises(ValueError):
        unwrapper.update(70000)
    with pytest.raises(ValueError):
        unwrapper.update(1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        CounterUnwrapper(1)


@settings(max_examples=300, deadline=None)
@given(st.integers(-30000, 30000), st.lists(st.integers(-1000, 1000), max_size=200))
def test_unwrapped_equals_true_position(start: int, moves: list[int]) -> None:
    """Whatever the path, as long as each step between readings is < half range."""
    unwrapper = CounterUnwrapper(16)
    position = start
    unwrapper.update(start)
    for move in moves:
        position += move * 32
        raw = (position + 32768) % 65536 - 32768  # what an int16 firmware counter shows
        assert unwrapper.update(raw) == position


@given(st.integers(-(2**20), 2**20), st.integers(-(2**20), 2**20))
def test_wrap_delta_is_the_smallest_difference(a: int, b: int) -> None:
    delta = wrap_delta(a, b, 16)
    assert -32768 <= delta < 32768
    assert (a + delta - b) % 65536 == 0


def _reconnected(
    speeds: tuple[int, int], prev: tuple[int, int], t_prev: float, stop: tuple[float, float], *,
    timeline: tuple[tuple[float, float, tuple[int, int]], ...] = (),
) -> CounterChecker:
    """An e-puck1's checker zeroed at 0 s, driving at ``speeds`` from then, ``prev`` read at
    ``t_prev`` (further ``timeline`` entries after it), then a reconnect whose S is acknowledged
    within ``stop``."""
    from firmware_protocol.constants import EPUCK1

    now = stop[1] + 1.0
    checker = CounterChecker(lambda: now, lambda: int(now * 1e9))
    checker.configure(EPUCK1, 16)
    checker.zeroed(0.0, 0.0)
    checker.note_speeds(0.0, 0.0, speeds)
    assert checker.judge(*prev, low16=False, t_from=t_prev, t_to=t_prev, t_earliest=t_prev).reading
    for t_from, t_to, pair in timeline:
        checker.note_speeds(t_from, t_to, pair)
    checker.rebase_pending = True
    checker.note_speeds(*stop, (0, 0))
    return checker


def _readings(checker: CounterChecker, counters: tuple[int, int],
              times: tuple[float, ...]) -> list[OdometerReading]:
    """The readings accepted of ``counters`` read at each of ``times`` (10 ms windows)."""
    verdicts = [checker.judge(*counters, low16=False, t_from=t, t_to=t + 0.01, t_earliest=t)
                for t in times]
    return [v.reading for v in verdicts if v.reading is not None]


def test_after_a_reconnect_the_robots_count_wins_over_the_known_commands() -> None:
    """The robot stopped during an outage earlier than the commands the link knows of predict
    (an ``S`` whose acknowledgement was lost): the counters moved less, but as physics allows,
    so the motion is kept, not lost as an unknown gap."""
    from firmware_protocol.constants import EPUCK1
    from firmware_protocol.counters import CounterChecker

    now = [0.0]
    checker = CounterChecker(lambda: now[0], lambda: int(now[0] * 1e9))
    checker.configure(EPUCK1, 16)
    checker.zeroed(0.0, 0.0)
    checker.note_speeds(0.0, 0.0, (1000, 1000))
    first = checker.judge(5000, 5000, low16=False, t_from=5.0, t_to=5.0, t_earliest=5.0).reading
    assert first is not None and first.left == 5000
    checker.rebase_pending = True  # the link reconnected; its S is acknowledged at 6.0 s
    checker.note_speeds(6.0, 6.0, (0, 0))
    first_after = checker.judge(5200, 5200, low16=False, t_from=6.05, t_to=6.05, t_earliest=6.05)
    assert first_after.unconfirmed  # not what the commands predict: read again
    after = checker.judge(5200, 5200, low16=False, t_from=6.1, t_to=6.1, t_earliest=6.1).reading
    assert after is not None and (after.left, after.right) == (5200, 5200)
    assert checker.discontinuities == 0


def test_after_a_reconnect_counters_that_continuity_explains_are_no_reset() -> None:
    """The robot drove on through an outage: 956 steps before it, 2001 after the reconnect (no
    banner). Both a reset (then 2001 steps from 0) and continuity (1045 steps on) fit the speed
    limit; continuity needs less motion, so the total is 2001, not 956 + 2001."""
    # reconnected at 4.5 s; the handshake's S stopped it earlier
    checker = _reconnected((500, 500), (956, 956), 1.9, (4.5, 4.55))
    reading = _readings(checker, (2001, 2001), (4.6, 4.65))[0]
    assert (reading.left, reading.right) == (2001, 2001)
    assert checker.resets == 0 and checker.discontinuities == 0


def test_after_a_reconnect_counters_of_a_robot_that_stopped_early_are_kept() -> None:
    """Driving back at (−550, −520), the robot stopped 1.2 s into an outage (an S the checker
    does not know of); the reconnect's S is known at 5.5 s. It moved less than the commands
    predict but in their direction: kept, not a reset (which would need 340 steps from 0
    against 660 moved, but the wrong way for the right wheel)."""
    checker = _reconnected((500, 200), (1000, 400), 2.0, (5.4, 5.5),
                           timeline=((2.01, 2.02, (-550, -520)),))
    reading = _readings(checker, (340, -224), (5.6, 5.65))[0]
    assert (reading.left, reading.right) == (340, -224)
    assert checker.resets == 0 and checker.discontinuities == 0


def test_after_a_reconnect_a_reset_whose_banner_was_lost_is_found_by_direction() -> None:
    """Driving forward at (500, 300), read at (500, 300); after an outage the counters are
    (400, 240), the banner lost. Moving on would mean driving back, against every command; a
    restart from 0 and 400 steps forward fits them (e-puck1: commands buffered during the boot
    run after it), although it needs more motion: a reset, the totals (900, 540)."""
    checker = _reconnected((500, 300), (500, 300), 1.0, (4.9, 5.0))
    reading = _readings(checker, (400, 240), (5.1, 5.15))[0]
    assert (reading.left, reading.right) == (900, 540)
    assert checker.resets == 1 and checker.discontinuities == 0


def test_after_a_reconnect_counters_back_at_0_are_a_reset_however_wide_the_bounds() -> None:
    """A drive whose reply was lost leaves the speeds unknown between two commands for 2 s, so
    the bounds after the reconnect allow a return to (0, 0); both counters exactly back at 0
    (not at 0 before) are a reset all the same, the totals kept."""
    from firmware_protocol.constants import EPUCK2
    from firmware_protocol.counters import CounterChecker

    checker = CounterChecker(lambda: 4.0, lambda: 4_000_000_000)
    checker.configure(EPUCK2, 32)
    checker.zeroed(0.0, 0.0)
    checker.note_speeds(0.0, 0.0, (-900, 700))
    assert checker.judge(-900, 700, low16=False, t_from=1.0, t_to=1.0, t_earliest=1.0).reading
    checker.note_speeds(1.0, 3.0, (-900, 700), (700, -600))  # old or new: its reply was lost
    checker.rebase_pending = True
    checker.note_speeds(3.4, 3.5, (0, 0))
    verdict = checker.judge(0, 0, low16=False, t_from=3.6, t_to=3.61, t_earliest=3.6)
    reading = verdict.reading or checker.judge(0, 0, low16=False, t_from=3.65, t_to=3.66,
                                               t_earliest=3.65).reading
    assert reading is not None and (reading.left, reading.right) == (-900, 700)
    assert checker.resets == 1


def test_after_a_reconnect_a_corrupted_first_reading_is_not_kept() -> None:
    """After a 3 s outage, a first reading with a corrupted digit (8000 against a true 5000, the
    wheels stopped) fits the speed limit but not the known commands: it waits for a second
    reading, which does not agree, and the true count is kept (no gap lost, no offset)."""
    # stopped at 4.9 s; reconnected, its S acknowledged at 8.0 s
    checker = _reconnected((1000, 1000), (5000, 5000), 5.0, (8.0, 8.0),
                           timeline=((4.9, 4.9, (0, 0)),))
    assert not _readings(checker, (8000, 5000), (8.05,))
    readings = _readings(checker, (5000, 5000), (8.1, 8.15, 8.2))
    assert readings and all((r.left, r.right) == (5000, 5000) for r in readings)
    assert checker.discontinuities == 0


def test_the_first_reading_is_confirmed_against_the_known_commands() -> None:
    """The first two readings after a connect agree within the speed limit but not with the
    handshake's acknowledged S (a corrupted 41 against a true 0 within an 87 ms try): not
    confirmed; the true counters are."""
    from firmware_protocol.constants import EPUCK1
    from firmware_protocol.counters import CounterChecker

    checker = CounterChecker(lambda: 1.0, lambda: 1_000_000_000)
    checker.configure(EPUCK1, 16)
    checker.note_speeds(0.0, 0.01, (0, 0))  # the handshake's S, acknowledged by 0.01 s
    first = checker.judge(0, 0, low16=False, t_from=0.02, t_to=0.03, t_earliest=0.02)
    assert first.unconfirmed
    corrupted = checker.judge(41, 0, low16=False, t_from=0.03, t_to=0.117, t_earliest=0.03)
    assert corrupted.reading is None
    verdicts = [checker.judge(0, 0, low16=False, t_from=t, t_to=t + 0.01, t_earliest=t)
                for t in (0.12, 0.14)]
    accepted = [v.reading for v in verdicts if v.reading is not None]
    assert accepted and (accepted[0].raw_left, accepted[0].raw_right) == (0, 0)
