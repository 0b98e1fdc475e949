"""Handshakes, reconnects and stops when replies come late or not at all (on the fake clock).

Late V replies are taken, not drained away; a caller's deadline bounds a reconnect whatever its
handshakes do; ``stop`` gets S to the robot at once even when half the replies are lost. The
figures come from the simulator's ground truth and the fake clock, not from wall-clock timing.
"""

from __future__ import annotations

import pytest

from firmware_protocol.errors import LinkLostError
from firmware_protocol.link import EpuckLink, Transaction
from firmware_protocol.simulator import SimOptions, SimulatedEpuck
from tests.firmware_protocol.test_link import make_link
from tests.firmware_protocol.test_link_cut_packets import FakeClock, SimPort

NODE_SETTINGS = {"timeout": 0.5, "retries": 3, "drain_s": 0.5, "resync_drain_s": 0.1,
                 "reconnect_attempts": 3}
"""The link node's settings (its defaults: 0.5 s per try, 3 retries, the link's drains)."""


def _sim_link(
    dialect: str, options: SimOptions, seed: int, **settings: object
) -> tuple[EpuckLink, SimulatedEpuck, FakeClock, list[Transaction]]:
    clock = FakeClock()
    sim = SimulatedEpuck(dialect, clock=clock, seed=seed, options=options)
    records: list[Transaction] = []
    link = EpuckLink("loss://robot", port_factory=lambda url, t: SimPort(sim, clock, t),
                     clock=clock, sleep=clock.sleep, wall_clock_ns=clock.ns,
                     on_transaction=records.append, **{**NODE_SETTINGS, **settings})  # type: ignore[arg-type]
    return link, sim, clock, records


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(("latency_ms", "jitter_ms"), [(200.0, 100.0), (300.0, 50.0)])
def test_late_version_replies_are_taken_not_drained(
    dialect: str, seed: int, latency_ms: float, jitter_ms: float
) -> None:
    """200–300 ms one-way latency (and 300–350): V's reply often (always) comes after its
    try's 0.5 s; the next try, sent without a drain, takes it, and the robot is an e-puck."""
    options = SimOptions(latency_ms=latency_ms, jitter_ms=jitter_ms)
    link, sim, _, records = _sim_link(dialect, options, seed)
    info = link.open()
    assert info.dialect == dialect
    tries = [t for t in records if t.command == "handshake" and t.tx.endswith(b"V\r")]
    assert tries[-1].ok
    if latency_ms >= 300.0:  # a round trip of at least 0.6 s: the first try's reply is late
        assert not tries[0].ok and len(tries) >= 2
    assert sim.actual_speeds == (0.0, 0.0)
    link.close()


def test_reconnect_honours_the_callers_deadline_when_the_robot_goes_silent() -> None:
    """A robot that answered the handshake goes silent: with a 5 s deadline the reconnect gives
    up within 5 s + one port read, not after its three full attempts."""
    link, rig = make_link(**NODE_SETTINGS)
    link.open()
    rig.robot.silent = True
    t0 = rig.clock.now
    with pytest.raises(LinkLostError):
        link.reconnect(deadline=t0 + 5.0)
    assert t0 + 4.0 <= rig.clock.now <= t0 + 5.0 + 0.5
    rig.robot.silent = False
    link.reconnect()  # and it comes back once the robot answers
    assert link.is_open


def test_reconnect_deadline_bounds_a_handshake_that_answers_v_but_never_s() -> None:
    """The device answers V, never S: each handshake's S would take its retries; the deadline
    still ends the reconnect on time."""
    link, rig = make_link(**NODE_SETTINGS)
    link.open()
    rig.robot.override("S", *[None] * 1000)
    t0 = rig.clock.now
    with pytest.raises(LinkLostError):
        link.reconnect(deadline=t0 + 3.0)
    assert rig.clock.now <= t0 + 3.0 + 0.5
    without = make_link(**NODE_SETTINGS)
    link2, rig2 = without
    link2.open()
    rig2.robot.override("S", *[None] * 1000)
    t1 = rig2.clock.now
    with pytest.raises(LinkLostError):
        link2.reconnect()
    assert rig2.clock.now - t1 > 3.0 + 0.5  # what the deadline saves


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize("seed", range(8))
def test_stop_after_a_fault_reaches_the_robot_within_half_a_second(dialect: str, seed: int) -> None:
    """Half the replies lost: after a control cycle that needed retries, ``stop`` stops the
    wheels (the simulator's speed events) within 0.5 s and is confirmed."""
    options = SimOptions(latency_ms=20.0, jitter_ms=10.0, drop=0.5)
    link, sim, clock, _ = _sim_link(dialect, options, seed, retries=8)
    link.open()
    for _ in range(20):
        timeouts = link.stats.timeouts
        link.drive_and_read(600, 400)
        if link.stats.timeouts > timeouts:
            break
    else:
        pytest.fail("no fault in 20 cycles at 50 % loss")
    assert sim.actual_speeds != (0.0, 0.0)
    t0 = clock.now
    link.stop()
    stops = [t for t, kind, detail in sim.events
             if kind == "speeds" and t >= t0 and detail["actual"] == [0.0, 0.0]]
    assert stops and stops[0] - t0 <= 0.5
    assert sim.actual_speeds == (0.0, 0.0)


def test_stop_on_a_line_that_streams_garbage_gives_up_in_bounded_time() -> None:
    """S re-sent into a line that never stops bringing bytes, none of them ``s``: a timeout
    after the stop's budget (and one more per-try timeout for what keeps coming), not a hang."""
    from firmware_protocol.errors import LinkTimeoutError

    link, rig = make_link(timeout=0.2, retries=3)
    link.open()
    rig.port.stream_garbage = True
    t0 = rig.clock.now
    with pytest.raises(LinkTimeoutError):
        link.stop()
    assert rig.clock.now - t0 <= 0.2 * 4 + 0.2 + 0.05
