"""Plausibility of the step counters against a timeline of acknowledged speed commands (no
reply carries a checksum, docs/protocol.md §3); unwrapping, resets, continuous totals. No I/O."""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from firmware_protocol.constants import DialectSpec
from firmware_protocol.unwrap import CounterUnwrapper, wrap_delta

__all__ = ["CounterChecker", "OdometerReading", "ResetEvent", "Verdict"]

RATE_TOLERANCE = 1.05  # allowed excess over the quantised speed (host and robot clocks)
STEP_SLACK = 3  # steps of slack (counter phase, e-puck2 microstep rounding)
Speeds = tuple[tuple[int, int], ...]
"""A timeline entry's speeds: the pairs the wheels may have taken (none: unknown)."""


@dataclass(frozen=True)
class OdometerReading:
    """Step counters: unwrapped (monotonic, continuous across wraps and resets) and as reported."""

    left: int
    right: int
    raw_left: int
    raw_right: int
    t_ns: int


@dataclass(frozen=True)
class ResetEvent:
    """The robot was reset (banner seen, or counters back near 0): speeds are 0 again."""

    t_ns: int
    reason: str
    last_reading: OdometerReading | None


@dataclass(frozen=True)
class _Sample:
    """Counters read within [t_from, t_to]; ``t_earliest``: a late reply to an earlier try's."""

    left: int
    right: int
    t_from: float
    t_to: float
    t_earliest: float


@dataclass(frozen=True)
class Verdict:
    """Accepted (``reading``), ``unconfirmed`` (the first one: read again) or rejected."""

    reading: OdometerReading | None
    unconfirmed: bool = False
    reason: str = ""


class CounterChecker:
    """Judges and unwraps step-counter readings; ``events``: resets not yet reported."""

    def __init__(self, clock: Callable[[], float], wall_clock_ns: Callable[[], int]) -> None:
        self._clock = clock
        self._wall_ns = wall_clock_ns
        self.spec: DialectSpec | None = None
        self.unwrap = (CounterUnwrapper(16), CounterUnwrapper(16))
        self.fresh = True  # no reading yet: the first one is confirmed by a second
        self.rebase_pending = False  # after a reconnect
        self.reset_pending = False  # a banner was seen
        self.last_good: _Sample | None = None
        self.last_reading: OdometerReading | None = None
        self.candidate: _Sample | None = None
        self.events: list[ResetEvent] = []
        self.resets = 0
        self.discontinuities = 0
        self.timeline: list[tuple[float, float, Speeds]] = [(-math.inf, -math.inf, ())]

    def configure(self, spec: DialectSpec, bits: int) -> None:
        """After a handshake: the dialect's limits and the counters' width (totals carried)."""
        if self.spec is None or bits != self.unwrap[0].bits:
            carried = (self.unwrap[0].value, self.unwrap[1].value)
            self.unwrap = (CounterUnwrapper(bits), CounterUnwrapper(bits))
            for unwrapper, value in zip(self.unwrap, carried, strict=True):
                unwrapper.reset(0, unwrapped=value)
            self.last_good = None
        self.spec = spec
        self.candidate = None

    # ------------------------------------------------------------------ the speed timeline

    def either(self, speeds: tuple[int, int]) -> Speeds:
        """The timeline entry of a command that may or may not have run: old or ``speeds``."""
        old = self.timeline[-1][2]
        return tuple(dict.fromkeys((*old, speeds))) if old else ()

    def note_speeds(self, t_from: float, t_to: float, *speeds: tuple[int, int]) -> None:
        """The wheels took one of ``speeds`` (none given: unknown ones) at some time within
        [``t_from``, ``t_to``]."""
        timeline = self.timeline  # in the order the commands were sent (and so ran)
        if t_from >= timeline[-1][0]:
            timeline.append((t_from, t_to, speeds))
        else:  # sent before the last one (``EpuckLink.drive_now`` noted after its request)
            bisect.insort(timeline, (t_from, t_to, speeds), key=lambda entry: entry[0])
        keep_after = self.last_good.t_from if self.last_good is not None else t_from
        while len(timeline) > 2 and timeline[1][1] <= keep_after:  # the last settled one stays
            timeline.pop(0)

    def note_reset(self, reason: str, *, booting: bool = False) -> None:
        """A reset was seen; ``booting``: in a handshake (before any reading: a start-up)."""
        if booting and self.last_good is None:
            return
        self.reset_pending = True
        self.resets += 1
        now = self._clock()
        since = self.last_good.t_from if self.last_good is not None else now
        self.timeline.append((since, now, ((0, 0),)))  # a reset stops the wheels
        self.events.append(ResetEvent(self._wall_ns(), reason, self.last_reading))

    def zeroed(self, t0: float, t1: float) -> None:
        """The counters were set to 0 (``P,0,0`` acknowledged within [t0, t1])."""
        for unwrapper in self.unwrap:
            unwrapper.reset(0, unwrapped=0)
        self.fresh = self.rebase_pending = self.reset_pending = False
        self.last_good = _Sample(0, 0, t0, t1, t0)
        self.candidate = None
        self.last_reading = OdometerReading(0, 0, 0, 0, self._wall_ns())

    # ------------------------------------------------------------------ judging a reading

    def judge(
        self, raw_left: int, raw_right: int, *, low16: bool, t_from: float, t_to: float,
        t_earliest: float,
    ) -> Verdict:
        """Judge counters read within [``t_from``, ``t_to``]; ``low16``: the low 16 bits of
        wider counters (e-puck2 binary), extended from the last full ones."""
        bits, prev, rebase = self.unwrap[0].bits, self.last_good, self.rebase_pending
        if low16 and bits > 16:
            sample = _Sample(raw_left, raw_right, t_from, t_to, t_earliest)
            if not (self.reset_pending and self._near_zero(prev, sample)):  # a reset: near 0
                ref_l = prev.left if prev is not None else (self.unwrap[0].last_raw or 0)
                ref_r = prev.right if prev is not None else (self.unwrap[1].last_raw or 0)
                raw_left = ref_l + wrap_delta(ref_l, raw_left, 16)
                raw_right = ref_r + wrap_delta(ref_r, raw_right, 16)
        sample = _Sample(_to_width(raw_left, bits), _to_width(raw_right, bits),
                         t_from, t_to, t_earliest)
        # the first reading after a (re)connect that the known commands do not predict waits
        # for a second that agrees with it (a corrupted digit can fit the speed limit)
        if ((self.fresh or rebase or prev is None)
                and not (prev is not None and self._plausible(prev, sample))
                and not (self.candidate is not None and self._plausible(self.candidate, sample))):
            self.candidate = sample
            return Verdict(None, unconfirmed=True, reason="first reading")
        if self.fresh:
            for unwrapper, value in zip(self.unwrap, (sample.left, sample.right), strict=True):
                unwrapper.reset(value)
        elif prev is None:  # a new robot (after a reconnect): keep the totals
            self._restart(sample)
        elif rebase:  # a reconnect's first reading (``sample`` confirms it if it needed that)
            first = self.candidate or sample
            if self.reset_pending:  # its banner seen
                self._counted_reset(first, from_banner=True)
            elif (_at_origin(first) and not _at_origin(prev)) or not self._plausible(prev, sample):
                self._jump(prev, first)  # (back at 0: a reset, however wide the bounds)
            self._update(sample)
        elif self.reset_pending and self._near_zero(prev, sample):
            self._counted_reset(sample, from_banner=True)
        elif self._plausible(prev, sample):
            self._update(sample)
        elif self.candidate is not None and self._consistent(self.candidate, sample):
            self._jump(replace(prev, t_from=prev.t_earliest), self.candidate)  # confirmed
            self._update(sample)
        else:
            self.candidate = sample
            return Verdict(None, reason="counters moved too fast")
        self.fresh = self.rebase_pending = self.reset_pending = False
        self.candidate = None
        self.last_good = sample
        reading = OdometerReading(self.unwrap[0].value, self.unwrap[1].value,
                                  raw_left, raw_right, self._wall_ns())
        self.last_reading = reading
        return Verdict(reading)

    def _update(self, sample: _Sample) -> None:
        self.unwrap[0].update(sample.left)
        self.unwrap[1].update(sample.right)

    def _restart(self, sample: _Sample, *, origin: bool = False) -> None:
        """Keep the totals: from the sample on (a gap lost), or from 0 (a counters' restart)."""
        for unwrapper, value in zip(self.unwrap, (sample.left, sample.right), strict=True):
            unwrapper.reset(0 if origin else value, unwrapped=unwrapper.value)
            if origin:
                unwrapper.update(value)

    def _jump(self, prev: _Sample, sample: _Sample) -> None:
        """Counters the commands do not predict, confirmed by a second reading. Both back at 0:
        a reset. Else whichever of moving on from ``prev`` and a restart from 0 (a reset whose
        banner was lost) fits the commands' direction and extent, the wheels maybe stopped at
        any time (an S the host does not know ran); both or neither: the one that needs less
        motion if a restart is possible, else motion the host did not command (the TV remote)
        if physics allows it, else an unknown gap: the totals kept, the gap lost."""
        if _at_origin(sample) and not _at_origin(prev):
            self._counted_reset(sample, from_banner=self.reset_pending)
            return
        go_on = self._plausible(prev, sample, may_stop=True)
        restart = not self._ambiguous(prev, sample) and self._plausible(
            replace(prev, left=0, right=0), sample, may_stop=True)
        if go_on == restart:  # both fit, or neither
            restart = self._reset_explains(prev, sample)
        if restart:
            self._counted_reset(sample, from_banner=self.reset_pending)
        elif go_on or self._consistent(prev, sample):
            self._update(sample)
        else:
            self.discontinuities += 1
            self._restart(sample)

    def _counted_reset(self, sample: _Sample, *, from_banner: bool) -> None:
        """Counters restarted from 0: continue the totals from where they were."""
        if not from_banner:
            self.note_reset("counters")
        self._restart(sample, origin=True)

    # ------------------------------------------------------------------ the bounds

    def _max_steps(self, t_from: float, t_to: float) -> float:
        assert self.spec is not None
        fastest = self.spec.quantise(self.spec.speed_limit) * RATE_TOLERANCE
        return fastest * max(0.0, t_to - t_from) + STEP_SLACK

    def _ambiguous(self, since: _Sample, sample: _Sample) -> bool:
        """True when the robot could have driven half the counter range in between."""
        return self._max_steps(since.t_from, sample.t_to) >= 1 << (self.unwrap[0].bits - 1)

    def _reset_explains(self, prev: _Sample, sample: _Sample) -> bool:
        """A restart from 0 explains the counters (no wrap possible in between), and with less
        motion than moving on from ``prev`` does (or that cannot)."""
        if self._ambiguous(prev, sample) or not self._near_zero(prev, sample):
            return False
        if not self._consistent(prev, sample):
            return True
        bits = self.unwrap[0].bits
        moved = max(abs(wrap_delta(prev.left, sample.left, bits)),
                    abs(wrap_delta(prev.right, sample.right, bits)))
        return max(abs(sample.left), abs(sample.right)) < moved

    def _near_zero(self, since: _Sample | None, sample: _Sample) -> bool:
        t_from = since.t_from if since is not None else sample.t_from
        allowed = self._max_steps(t_from, sample.t_to)
        return abs(sample.left) <= allowed and abs(sample.right) <= allowed

    def _consistent(self, before: _Sample, after: _Sample) -> bool:
        """The counters moved no more than the speed limit allows in between."""
        bits = self.unwrap[0].bits
        allowed = self._max_steps(before.t_from, after.t_to)
        if allowed >= 1 << (bits - 1):  # a wrap cannot be told apart: only "did not move"
            allowed = STEP_SLACK
        return (
            abs(wrap_delta(before.left, after.left, bits)) <= allowed
            and abs(wrap_delta(before.right, after.right, bits)) <= allowed
        )

    def _plausible(self, prev: _Sample, sample: _Sample, *, may_stop: bool = False) -> bool:
        """Moved as the speed commands predict (or, unknown, as physics allows); ``may_stop``:
        or less, the wheels stopped at any time."""
        if not self._consistent(prev, sample):
            return False
        bounds = self._motion_bounds(prev.t_from, prev.t_to, sample.t_from, sample.t_to,
                                     may_stop)
        if bounds is None:
            return True
        d_left = wrap_delta(prev.left, sample.left, self.unwrap[0].bits)
        d_right = wrap_delta(prev.right, sample.right, self.unwrap[0].bits)
        return _within(d_left, *bounds[0]) and _within(d_right, *bounds[1])

    def _motion_bounds(
        self, a0: float, a1: float, b0: float, b1: float, may_stop: bool = False
    ) -> list[tuple[float, float]] | None:
        """Per wheel, the steps possible between samples in [a0, a1] and [b0, b1] (``may_stop``:
        the wheels stopped at any time); None when a speed was unknown."""
        assert self.spec is not None
        rate = self.spec.quantise
        timeline = self.timeline
        points = sorted({a0, a1, b0, b1, *(t for e in timeline for t in e[:2] if a0 < t < b1)})
        low = [0.0, 0.0]
        high = [0.0, 0.0]
        for x, y in itertools.pairwise(points):
            if y <= x:
                continue
            settled: Speeds = ()
            possible: list[Speeds] = []
            for t_from, t_to, entry in timeline:
                if t_to <= x:
                    settled = entry
                elif t_from < y:
                    possible.append(entry)
            possible.append(settled)
            if not all(possible):
                return None
            known = [pair for p in possible for pair in p]
            edge = may_stop or x < a1 or y > b0  # (inside a sample window: may not count)
            for wheel in (0, 1):
                rates = [rate(p[wheel]) for p in known]
                lo, hi = min(rates), max(rates)
                if edge:
                    lo, hi = min(lo, 0.0), max(hi, 0.0)
                low[wheel] += lo * (y - x)
                high[wheel] += hi * (y - x)
        return list(zip(low, high, strict=True))


def _within(delta: int, low: float, high: float) -> bool:
    """``delta`` fits [low, high] up to tolerance and slack, and not one step against the
    direction of every possible speed."""
    margin = max(abs(low), abs(high)) * (RATE_TOLERANCE - 1.0) + STEP_SLACK
    if (delta < 0 and low >= 0.0) or (delta > 0 and high <= 0.0):
        return False
    return low - margin <= delta <= high + margin


def _at_origin(sample: _Sample) -> bool:
    """Both counters within the slack of 0 (what a robot that just reset reports)."""
    return abs(sample.left) <= STEP_SLACK and abs(sample.right) <= STEP_SLACK


def _to_width(value: int, bits: int) -> int:
    """Reduce a counter to a signed ``bits``-wide value (e-puck2 ASCII 32-bit mixed with binary)."""
    full = 1 << bits
    return (value + (full >> 1)) % full - (full >> 1)
