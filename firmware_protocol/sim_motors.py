"""The e-puck1 stepper motors as the firmware drives them: timer-2 agenda, step cycle, power save.

One :class:`AgendaMotor` is one wheel, a pure value: :meth:`AgendaMotor.advanced` gives the
state after more 0.1 ms agenda ticks, :meth:`AgendaMotor.with_speed` what ``e_set_speed_left``
(or ``_right``) leaves. It follows GCtronic's e-puck library:

* ``e_agenda.c`` ``_T2Interrupt``: every tick (10 kHz) each agenda with a cycle > 0 counts one
  more; once ``counter > cycle - 1`` its function runs and the counter goes back to 0.
  ``e_set_agenda_cycle`` changes the cycle only; the counter carries on.
* ``e_motors.c`` ``e_set_speed_left``: clamps to ±1000 and sets the cycle to ``10000 / |v|``
  ticks (0 = stopped: the agenda no longer counts).
* ``e_motors.c`` ``run_left_motor`` with ``POWERSAVE`` (``TRESHV`` 650, ``MAXV`` 601): below
  601 steps/s a step powers the coils and sets the cycle to ``10000 / TRESHV`` = 15 ticks; the
  next call switches the coils off and sets the cycle to the rest of the step period,
  ``10000 / |v| - 15``. Its ``phase_on`` flag is static: a speed change does not touch it.

So a D received while a slow wheel's coils are on sets the cycle back to the whole period with
the counter part-way through the 15 ticks: the coils stay on ``10000 / |v| - 15`` ticks too long
and the next step comes that much late (18.5 ms at 50 steps/s); received while they are off,
the next step comes 15 ticks (1.5 ms) late. At 601 steps/s and above there is no off phase and
a D only changes the cycle.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

TICK_HZ = 10000
"""Agenda tick rate (timer 2 interrupt every 0.1 ms)."""

SPEED_LIMIT = 1000
"""``e_set_speed_left`` clamps to ±1000 steps/s."""

POWERSAVE_MAXV = 601
"""Power save applies below this speed (steps/s)."""

POWERSAVE_ON_TICKS = TICK_HZ // 650
"""Ticks the coils stay powered after a step when power save applies (``10000 / TRESHV``)."""


@dataclass(frozen=True)
class AgendaMotor:
    """One e-puck1 wheel: its agenda entry, the motor's static ``phase_on`` and its step count.

    ``tick`` is the last agenda tick already accounted for; ``counter`` is the agenda's counter
    after it. ``steps`` is the unwrapped step count (the firmware's 16-bit ``nbr_steps`` before
    the wrap).
    """

    power_save: bool = True
    speed: int = 0
    cycle: int = 0
    counter: int = 0
    phase_on: bool = False
    steps: int = 0
    tick: int = 0

    @property
    def period_ticks(self) -> int:
        """Ticks between two steps at the current speed (0 when stopped)."""
        return TICK_HZ // abs(self.speed) if self.speed else 0

    @property
    def _saving(self) -> bool:
        return self.power_save and abs(self.speed) < POWERSAVE_MAXV

    def _fire(self) -> AgendaMotor:
        """One call of ``run_left_motor``: a step, or (power save, coils on) the coils off."""
        if self._saving and self.phase_on:
            return replace(self, phase_on=False, cycle=self.period_ticks - POWERSAVE_ON_TICKS)
        steps = self.steps + (1 if self.speed > 0 else -1)
        if self._saving:
            return replace(self, steps=steps, phase_on=True, cycle=POWERSAVE_ON_TICKS)
        return replace(self, steps=steps)

    def advanced(self, tick: int) -> AgendaMotor:
        """The state once every agenda tick up to ``tick`` has run (itself if ``tick`` is past)."""
        state = self
        while state.tick < tick:
            if state.cycle <= 0:
                return replace(state, tick=tick)  # a stopped agenda does not count
            to_fire = max(state.cycle - state.counter, 1)
            if state.tick + to_fire > tick:
                return replace(state, tick=tick, counter=state.counter + tick - state.tick)
            state = replace(state, tick=state.tick + to_fire, counter=0)._fire()
            # from a call on, the pattern repeats every step period with one step in it
            period = state.period_ticks
            if period and (state.cycle == period or state._saving):
                whole = (tick - state.tick) // period
                if whole:
                    sign = 1 if state.speed > 0 else -1
                    state = replace(
                        state, tick=state.tick + whole * period, steps=state.steps + sign * whole
                    )
        return state

    def with_speed(self, speed: int, tick: int) -> AgendaMotor:
        """``e_set_speed_left(speed)`` between agenda tick ``tick`` and the next one."""
        state = self.advanced(tick)
        clamped = max(-SPEED_LIMIT, min(SPEED_LIMIT, speed))
        cycle = TICK_HZ // abs(clamped) if clamped else 0
        return replace(state, speed=clamped, cycle=cycle)

    def with_steps(self, steps: int, tick: int) -> AgendaMotor:
        """``e_set_steps_left(steps)`` at agenda tick ``tick`` (the agenda carries on)."""
        return replace(self.advanced(tick), steps=steps)

    def next_step_tick(self) -> int | None:
        """Tick of the next step from this state (None when stopped)."""
        state = self
        for _ in range(3):  # at most a coils-off call comes before it
            if state.cycle <= 0:
                return None
            before = state.steps
            state = state.advanced(state.tick + max(state.cycle - state.counter, 1))
            if state.steps != before:
                return state.tick
        return None
