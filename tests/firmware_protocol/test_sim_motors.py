"""The e-puck1 motors' agenda and power-save cycle (GCtronic e-puck library ``e_motors.c``,
``e_agenda.c``), alone and inside the simulator, on an injected clock."""

from __future__ import annotations

import random

import pytest

from firmware_protocol.sim_motors import AgendaMotor
from firmware_protocol.simulator import SimOptions, SimulatedEpuck, parse_sim_query
from tests.helpers.clock import FakeClock


def steps_at(motor: AgendaMotor, ticks: list[int]) -> list[int]:
    return [motor.advanced(tick).steps for tick in ticks]


# ------------------------------------------------------------------ the agenda alone


def test_steps_every_period_from_rest() -> None:
    """e_set_speed_left(v): cycle 10000/v ticks; _T2Interrupt fires once the counter reaches it."""
    motor = AgendaMotor().with_speed(50, 0)
    assert steps_at(motor, [199, 200, 399, 400, 10_000]) == [0, 1, 1, 2, 50]
    fast = AgendaMotor().with_speed(700, 0)  # 10000 // 700 = 14 ticks
    assert steps_at(fast, [13, 14, 28, 14_000]) == [0, 1, 2, 1000]
    backwards = AgendaMotor().with_speed(-2000, 0)  # clamped to -1000: 10 ticks
    assert backwards.speed == -1000 and steps_at(backwards, [10, 10_000]) == [-1, -1000]


def test_d_while_the_coils_are_on_delays_the_step_by_the_period_minus_15_ticks() -> None:
    """run_left_motor (POWERSAVE): after a step the coils stay on 10000/TRESHV = 15 ticks, then
    the cycle is 10000/|v| - 15. e_set_speed_left sets the cycle back to 10000/|v| and
    e_agenda.c's e_set_agenda_cycle keeps the counter, so the coils-off call comes 185 ticks
    late at 50 steps/s, and the step with it."""
    motor = AgendaMotor().with_speed(50, 0)
    assert motor.advanced(200).steps == 1  # step at tick 200, coils on until 215
    rearmed = motor.with_speed(50, 205)
    assert rearmed.next_step_tick() == 205 + (200 - 5) + 185  # 18.5 ms later than 400
    assert motor.next_step_tick() == 200
    assert motor.advanced(200).next_step_tick() == 400


def test_d_while_the_coils_are_off_delays_the_step_by_15_ticks() -> None:
    """The off phase's cycle is 10000/|v| - 15; e_set_speed_left makes it 10000/|v|: 1.5 ms."""
    motor = AgendaMotor().with_speed(50, 0).advanced(300)  # off since tick 215
    assert motor.next_step_tick() == 400
    assert motor.with_speed(50, 300).next_step_tick() == 415


def test_no_power_save_at_601_and_above_and_without_it() -> None:
    """MAXV 601: from 601 steps/s there is no off phase; a D changes only the cycle, and the
    counter carries on (e_agenda.c), so the next step comes when the counter reaches it."""
    motor = AgendaMotor().with_speed(700, 0).advanced(7)  # counter 7 of 14
    assert motor.with_speed(700, 7).next_step_tick() == 14
    assert motor.with_speed(1000, 7).next_step_tick() == 10  # counter 7 of 10
    plain = AgendaMotor(power_save=False).with_speed(50, 0)
    assert plain.advanced(205).with_speed(50, 205).next_step_tick() == 400


def test_stopped_agenda_keeps_its_counter() -> None:
    """_T2Interrupt counts only agendas with a cycle > 0; speed 0 sets the cycle to 0."""
    motor = AgendaMotor(power_save=False).with_speed(100, 0).advanced(60)  # counter 60 of 100
    stopped = motor.with_speed(0, 60).advanced(5000)
    assert stopped.steps == 0 and stopped.counter == 60
    assert stopped.with_speed(100, 5000).next_step_tick() == 5040


# ------------------------------------------------------------------ inside the simulator



def slowdown(
    speed: int, rate_hz: float, *, dialect: str = "epuck1", power_save: bool = True
) -> float:
    """Relative step-count shortfall when ``D,speed,speed`` is re-sent at ``rate_hz`` for 60 s.

    The host's timing is uncorrelated with the wheels' step phase: each D comes at a random
    point of a step period after its slot.
    """
    clock = FakeClock(100.0)
    options = SimOptions.instant(sensor_noise=0.0, power_save=power_save)
    sim = SimulatedEpuck(dialect, clock=clock, seed=1, options=options)
    rng = random.Random(7)
    period_s = 1.0 / rate_hz
    step_s = 1.0 / speed
    start = clock.t
    line = f"D,{speed},{speed}\r".encode()
    for k in range(int(60 * rate_hz)):
        clock.t = start + k * period_s + rng.uniform(0.0, step_s)
        sim.write(line)
        assert sim.read() == b"d\r\n"
    clock.t = start + 60.0 + step_s
    elapsed = clock.t - sim.events[0][0]  # from the first D
    expected = sim.actual_speeds[0] * elapsed
    left, right = sim.step_counters
    assert left == right
    return 1.0 - left / expected


@pytest.mark.parametrize(
    ("speed", "rate_hz", "low", "high"),
    [
        # one D per 500 ticks costs on average 15/20·5 + 5/20·15 = 7.5 ticks at 500 steps/s,
        # 15/200·185 + 185/200·15 = 27.75 ticks at 50 steps/s
        (500, 20, 0.013, 0.018),
        (50, 20, 0.050, 0.059),
        (500, 50, 0.034, 0.041),
        # a D every step period: the delays overlap, less than 27.75/200
        (50, 50, 0.105, 0.140),
        (600, 20, 0.002, 0.006),
    ],
)
def test_re_sent_d_slows_the_e_puck1_below_601_steps_per_s(
    speed: int, rate_hz: float, low: float, high: float
) -> None:
    """Every D calls e_set_speed_left/right (Asercom.c run_asercom, case 'D'), which re-arms
    the power-save cycle: the wheels fall behind the commanded rate."""
    assert low <= slowdown(speed, rate_hz) <= high


@pytest.mark.parametrize(("speed", "rate_hz"), [(601, 50), (1000, 20), (700, 50)])
def test_no_slowdown_from_601_steps_per_s(speed: int, rate_hz: float) -> None:
    """MAXV 601 in e_motors.c: no off phase, nothing to re-arm (at most the last step)."""
    assert abs(slowdown(speed, rate_hz)) < 2.0 / (60 * speed)


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_no_slowdown_without_power_save_or_on_the_e_puck2(dialect: str) -> None:
    """power_save=off is the library without POWERSAVE; the e-puck2's motors.c steps from a
    hardware PWM timer whose power save (a compare channel) does not move the steps."""
    assert abs(slowdown(50, 20, dialect=dialect, power_save=dialect == "epuck2")) < 2.0 / 3000


def test_the_pose_follows_the_delayed_wheels() -> None:
    """The ground-truth pose stands while a re-armed wheel waits, then rolls one step period
    before the delayed step."""
    clock = FakeClock(100.0)
    sim = SimulatedEpuck(clock=clock, options=SimOptions.instant(sensor_noise=0.0))
    step_m = sim.spec.metres_per_step
    sim.write(b"D,50,50\r")
    clock.t = 100.0205  # step at 20 ms; the coils are on until 21.5 ms
    sim.write(b"D,50,50\r")  # next step at 20.5 + 19.5 + 18.5 = 58.5 ms, not 40
    x_at_d = sim.pose[0]
    assert x_at_d == pytest.approx(1.025 * step_m)
    clock.t = 100.0380
    assert sim.pose[0] == pytest.approx(x_at_d)
    assert sim.step_counters == (1, 1)
    clock.t = 100.0585 - 1e-6
    assert sim.step_counters == (1, 1)
    clock.t = 100.0585 + 1e-6
    assert sim.step_counters == (2, 2)
    assert sim.pose[0] == pytest.approx(x_at_d + step_m, rel=1e-3)


def test_power_save_option_from_the_url_query() -> None:
    assert parse_sim_query("power_save=off").options.power_save is False
    assert parse_sim_query("power_save=1").options.power_save is True
    assert SimOptions().power_save is True
    with pytest.raises(ValueError, match="'power_save'"):
        parse_sim_query("power_save=maybe")
