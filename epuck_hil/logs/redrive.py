"""Hardware-in-the-loop re-drive of a run's log, and how far the new run diverges from it.

:func:`redrive_plan` takes the log's ``cmd/wheels`` commands (times relative to the first
command) and its recorded step counters (increments from the first ``link/encoders`` reading:
the daemon's counters are unwrapped and relative to its start); :func:`redrive` sends the
commands to a robot through an open :class:`~firmware_protocol.link.EpuckLink` with the original
timing, polls the step counters at the original link rate, records a new log through a
:class:`RedriveRecorder`, and always stops the robot at the end. :func:`compare` reports how far
the new counters and the odometry computed from them diverge from the recorded ones, per wheel
and as the fitness between the two paths.
"""

from __future__ import annotations

import bisect
import codecs
import itertools
import math
import statistics
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from epuck_hil import messages
from epuck_hil.logs.reader import RunLog
from epuck_hil.logs.replay import ReplayError
from epuck_hil.nodes.controller import Odometry, floor_frame
from epuck_hil.nodes.controller import Pose as OdometryPose
from firmware_protocol.codec import decode_drive_command
from firmware_protocol.constants import DIALECTS, DialectSpec

__all__ = [
    "TIMINGS",
    "CounterSample",
    "Divergence",
    "RedrivePlan",
    "RedriveRecorder",
    "RedriveRun",
    "WheelDivergence",
    "compare",
    "executed_fitness",
    "job_demonstrations",
    "odometry_path",
    "record_job",
    "record_result",
    "redrive",
    "redrive_plan",
]

NS_PER_S = 1_000_000_000
DEFAULT_LINK_RATE_HZ = 20.0
"""Polling rate used when the log has fewer than two step-counter readings."""
DEFAULT_SETTLE_S = 0.5
"""Time the re-drive keeps polling after the last command (the robot comes to rest)."""


# --------------------------------------------------------------------------------- re-drive


@dataclass(frozen=True, slots=True)
class CounterSample:
    """Step counters at ``offset_s`` after the first command: increments from the first reading."""

    offset_s: float
    left: int
    right: int
    slack_s: float = 0.0
    """How much earlier than ``offset_s`` the robot may have read them: the reading is stamped
    when its reply arrived, and a round trip longer than the run's median (the host late to
    read the reply) leaves the moment the robot answered unknown within that excess."""


@dataclass(frozen=True)
class RedrivePlan:
    """What a re-drive needs from a log: the commands, the recorded counters, the link rate."""

    robot: str
    timing: str
    """``wire`` or ``commands``: where the command times come from (see :data:`TIMINGS`)."""
    commands: list[tuple[float, float, float]]
    """(seconds after the first command, left, right) in steps/s, in the order published."""
    recorded: list[CounterSample]
    """Recorded step counters relative to the first reading, times relative to the first command."""
    poll_period_s: float
    dialect: str
    scale: float | None
    start_pose: tuple[float, float, float]
    """Odometry start pose of the recorded execution (the learner's frame), else (0, 0, 0)."""
    job: Any = None
    learned: Any = None
    demonstrations: list[Any] = field(default_factory=list)
    recorded_fitness: float | None = None
    """The recorded ``exec/result`` fitness (executed path vs the demonstration)."""

    @property
    def duration_s(self) -> float:
        """Offset of the last command."""
        return self.commands[-1][0] if self.commands else 0.0


TIMINGS = ("auto", "wire", "commands", "published")
"""Where a re-drive takes its command times from.

* ``wire``: the ``link/wire`` ``D``/``S`` transactions, i.e. the log's wheel commands as the link
  sent them to the robot, and when (the faithful one: it keeps the link node's cycle);
* ``commands``: the ``cmd/wheels`` messages, each applied at the recorded link's next cycle (the
  first ``link/encoders`` reading at or after it: the link node applies the newest command at the
  start of a cycle, and a cycle ends with its reading);
* ``published``: the ``cmd/wheels`` messages at their own ``t_ns`` (no model of the link: the
  recorded link applied each up to a cycle later, which alone moves the final counters ~1 %);
* ``auto``: ``wire`` when the log has those transactions, else ``commands``.
"""


def _cycle_commands(
    commands: list[tuple[int, float, float]], readings_ns: list[int]
) -> list[tuple[int, float, float]]:
    """Move each command to the first reading at or after it; the newest per cycle wins."""
    applied: dict[int, tuple[int, float, float]] = {}
    for t_ns, left, right in commands:
        i = bisect.bisect_left(readings_ns, t_ns)
        t = readings_ns[i] if i < len(readings_ns) else t_ns
        applied[t] = (t, left, right)
    return [applied[t] for t in sorted(applied)]


def _wire_commands(log: RunLog, after_ns: int) -> list[tuple[int, float, float]]:
    out = []
    for wire in log.typed("link/wire"):
        if not wire.ok or wire.t_ns < after_ns:
            continue
        tx = codecs.escape_decode(wire.tx.encode("ascii", "backslashreplace"))[0]
        if tx.rstrip(b"\r") == b"S":
            out.append((wire.t_ns, 0.0, 0.0))
        elif (speeds := decode_drive_command(tx)) is not None:  # ASCII D or binary −D −Q
            out.append((wire.t_ns, float(speeds[0]), float(speeds[1])))
    return out


def _stamp_slack(log: RunLog, encoders: Sequence[Any]) -> list[float]:
    """Per reading, its transaction's round trip beyond the median of the run's (seconds; 0 when
    the transaction is not in the log). A reading is stamped when its reply arrived
    (``link/wire``'s ``t_ns`` + ``rtt_ms``)."""
    wires = sorted((w.t_ns / 1e6 + w.rtt_ms, w.rtt_ms / 1000.0)
                   for w in log.typed("link/wire") if w.ok)
    if not wires:
        return [0.0] * len(encoders)
    arrival_ms = np.array([a for a, _ in wires])
    rtt_s = np.array([r for _, r in wires])
    stamps_ms = np.array([e.t_ns / 1e6 for e in encoders])
    after = np.clip(np.searchsorted(arrival_ms, stamps_ms), 0, len(wires) - 1)
    before = np.clip(after - 1, 0, len(wires) - 1)  # the closer of the arrivals around a stamp
    nearest = np.where(np.abs(arrival_ms[before] - stamps_ms)
                       <= np.abs(arrival_ms[after] - stamps_ms), before, after)
    matched = np.abs(arrival_ms[nearest] - stamps_ms) < 1.0  # the reading's own transaction
    if not matched.any():
        return [0.0] * len(encoders)
    median = float(np.median(rtt_s[nearest][matched]))
    return [float(max(0.0, r - median)) if ok else 0.0
            for r, ok in zip(rtt_s[nearest], matched, strict=True)]


def redrive_plan(
    log: RunLog, *, rate_hz: float | None = None, timing: str = "auto"
) -> RedrivePlan:
    """Extract a :class:`RedrivePlan` from a log (raises :class:`ReplayError` if it has no
    wheel commands or no step counters).

    ``timing`` is one of :data:`TIMINGS`; ``plan.timing`` says which was used (``auto`` resolved).
    Command offsets and recorded counter times are relative to the first command as applied.
    """
    if timing not in TIMINGS:
        raise ValueError(f"timing must be one of {', '.join(TIMINGS)}, got {timing!r}")
    wheel_commands = list(log.typed("cmd/wheels"))
    encoders = list(log.typed("link/encoders"))
    if not wheel_commands:
        raise ReplayError(f"{log.path}: no cmd/wheels messages to re-drive")
    if not encoders:
        raise ReplayError(f"{log.path}: no link/encoders messages to compare with")
    commands = [(c.t_ns, float(c.left), float(c.right)) for c in wheel_commands]
    if timing in ("wire", "auto"):
        sent = _wire_commands(log, wheel_commands[0].t_ns)
        if sent:
            commands, timing = sent, "wire"
        elif timing == "wire":
            raise ReplayError(f"{log.path}: no D/S transactions on link/wire to re-drive")
        else:
            timing = "commands"
    if timing == "commands":
        commands = _cycle_commands(commands, sorted(e.t_ns for e in encoders))
    t0 = commands[0][0]
    plan_commands = [((t - t0) / NS_PER_S, left, right) for t, left, right in commands]
    base = encoders[0]
    slack = _stamp_slack(log, encoders)
    recorded = [CounterSample((e.t_ns - t0) / NS_PER_S, e.left - base.left, e.right - base.right,
                              slack_s=s) for e, s in zip(encoders, slack, strict=True)]
    if rate_hz is not None:
        period = 1.0 / rate_hz
    elif len(encoders) >= 2:
        period = statistics.median(
            (b.t_ns - a.t_ns) / NS_PER_S for a, b in itertools.pairwise(encoders))
    else:
        period = 1.0 / DEFAULT_LINK_RATE_HZ
    dialect = log.metadata.get("dialect")
    status = log.last("link/status")
    if dialect is None and status is not None:
        dialect = status.dialect
    job = log.last("job/request")
    learned = log.last("learner/result")
    scale = job.scale if job is not None else _float_or_none(log.metadata.get("scale"))
    start = (0.0, 0.0, 0.0)
    if learned is not None and scale is not None and len(learned.path) >= 2:
        pose = floor_frame(np.asarray(learned.path)[:, :2], scale).start_pose
        start = (pose.x, pose.y, pose.theta)
    demos = job_demonstrations(job) if job is not None else []
    executed = log.last("exec/result")
    return RedrivePlan(
        robot=log.robot or "epuck",
        timing=timing,
        commands=plan_commands,
        recorded=recorded,
        poll_period_s=max(period, 1e-3),
        dialect=dialect if dialect in DIALECTS else "epuck1",
        scale=scale,
        start_pose=start,
        job=job,
        learned=learned,
        demonstrations=demos,
        recorded_fitness=executed.fitness if executed is not None else None,
    )


def job_demonstrations(job: Any) -> list[Any]:
    """The demonstrations of a ``job/request`` as learner objects (built-in names or points);
    empty when one cannot be built (an unknown built-in name in an old log)."""
    from epuck_hil.jobs import JobError, demonstrations_of
    from learner.errors import LearnerInputError

    try:
        return demonstrations_of(job)
    except (JobError, LearnerInputError):  # nothing to draw or score against
        return []


def _float_or_none(text: str | None) -> float | None:
    try:
        return float(text) if text is not None else None
    except ValueError:
        return None


class RedriveRecorder:
    """Writes a re-drive into a :class:`~epuck_hil.logs.recorder.Recorder` as bus messages would be.

    The new log reads like a run: ``link/status``, ``link/wire`` (pass :meth:`wire` as the link's
    ``on_transaction``), ``cmd/wheels``, ``link/encoders``, ``exec/pose`` and ``exec/result``, plus
    the original ``job/request`` and ``learner/result`` so that ``info`` and ``plot`` show the
    same job. Every message is built from :mod:`epuck_hil.messages` and validated.
    """

    def __init__(self, recorder: Any, wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.recorder = recorder
        self.wall_ns = wall_ns
        self._seq: Counter[str] = Counter()

    def record(self, msg: Any, t_ns: int | None = None) -> None:
        """Record one typed message on its key suffix at ``t_ns`` (default: now)."""
        suffix = messages.SUFFIX_OF[type(msg)]
        self.recorder.record_message(suffix, messages.encode(msg),
                                     self.wall_ns() if t_ns is None else t_ns)

    def next_seq(self, suffix: str) -> int:
        """A per-key sequence number (0, 1, …)."""
        value = self._seq[suffix]
        self._seq[suffix] += 1
        return value

    def wire(self, tx: Any) -> None:
        """``on_transaction`` callback of the link: one ``link/wire`` message per transaction."""
        self.record(messages.Wire(t_ns=int(tx.t_ns), tx=repr(bytes(tx.tx))[2:-1],
                                  rx=repr(bytes(tx.rx))[2:-1], rtt_ms=float(tx.rtt_ms),
                                  retries=int(tx.retries), ok=bool(tx.ok)), int(tx.t_ns))

    def status(self, link: Any, state: str) -> None:
        """A ``link/status`` from the link's firmware info and counters."""
        info, stats = getattr(link, "info", None), link.stats
        self.record(messages.LinkStatus(
            connected=state == "connected", port=str(link.url),
            dialect=getattr(info, "dialect", None), firmware=getattr(info, "firmware", None),
            retries=stats.retries, timeouts=stats.timeouts, reconnects=stats.reconnects,
            resyncs=stats.resyncs, transactions=stats.transactions, state=state,
            t_ns=self.wall_ns()))


@dataclass
class RedriveRun:
    """What a re-drive did: the new counters (relative, like :attr:`RedrivePlan.recorded`)."""

    counters: list[CounterSample]
    commands_sent: int
    transactions_sent: int
    started_ns: int
    duration_s: float
    interrupted: bool
    max_command_late_s: float
    """Worst delay of a command against its original offset."""
    poses: list[tuple[float, float, float]] = field(default_factory=list)


def redrive(
    plan: RedrivePlan,
    link: Any,
    *,
    recorder: RedriveRecorder | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    wall_ns: Callable[[], int] = time.time_ns,
    settle_s: float = DEFAULT_SETTLE_S,
    stop: Callable[[], bool] | None = None,
) -> RedriveRun:
    """Send ``plan``'s wheel commands through ``link`` (open) with their original timing.

    The first command goes out at once, command ``k`` at its original offset from the first; when
    several are due only the newest is sent (as the link node does), and an unchanged speed pair is
    not sent again. As in the link node's cycle, a non-zero command and a counter reading share one
    round trip (``drive_and_read``: binary ``−D −Q`` where the dialect allows; a separate ``D``
    then ``Q`` would put every command a round trip late on a Bluetooth link). Between commands
    the step counters are polled every ``plan.poll_period_s``, and for ``settle_s`` after the last
    command. The robot is stopped at the end, also when a link
    error or KeyboardInterrupt ends the drive early (``stop()`` returning True ends it cleanly,
    ``interrupted`` then True).
    """
    should_stop = stop or (lambda: False)
    spec = link.spec
    odometry = Odometry(spec, OdometryPose(*plan.start_pose, 0))
    if recorder is not None:
        recorder.status(link, "connected")
    before = clock()
    first = link.read_steps()
    first_cost = clock() - before
    base = (first.left, first.right)
    transactions = link.stats.transactions
    started_ns = wall_ns()
    t0 = clock()
    counters: list[CounterSample] = []
    poses: list[tuple[float, float, float]] = []

    def poll(reading: Any = None) -> None:
        reading = link.read_steps() if reading is None else reading
        offset = (reading.t_ns - started_ns) / NS_PER_S
        counters.append(CounterSample(offset, reading.left - base[0], reading.right - base[1]))
        pose = odometry.update(reading.left, reading.right, reading.t_ns)
        poses.append((pose.x, pose.y, pose.theta))
        if recorder is not None:
            recorder.record(messages.Encoders(
                t_ns=reading.t_ns, seq=recorder.next_seq("link/encoders"),
                left=reading.left, right=reading.right,
                raw_left=reading.raw_left, raw_right=reading.raw_right), reading.t_ns)
            recorder.record(messages.Pose(t_ns=reading.t_ns, x=pose.x, y=pose.y,
                                          theta=pose.theta), reading.t_ns)

    poll(first)
    applied: tuple[int, int] | None = None
    index = 0
    sent = 0
    worst_late = 0.0
    next_poll = t0 + plan.poll_period_s
    end = t0 + plan.duration_s + settle_s
    interrupted = False
    poll_cost = first_cost  # a poll's round trip, so the first polls do not delay commands either
    postponed = False
    try:
        while True:
            if should_stop():
                interrupted = True
                break
            now = clock()
            due = index
            while due < len(plan.commands) and t0 + plan.commands[due][0] <= now:
                due += 1
            if due > index:
                _offset, left, right = plan.commands[due - 1]
                worst_late = max(worst_late, now - (t0 + plan.commands[index][0]))
                if recorder is not None:  # every command, as a run logs them; the newest is sent
                    for _offset, c_left, c_right in plan.commands[index:due]:
                        recorder.record(messages.WheelCommand(
                            t_ns=wall_ns(), seq=recorder.next_seq("cmd/wheels"),
                            left=c_left, right=c_right))
                index = due
                wanted = (round(left), round(right))
                if wanted != applied:
                    if wanted == (0, 0):
                        link.stop()
                    else:  # as the link node's cycle: the command and a reading in one trip
                        poll(link.drive_and_read(*wanted))
                        next_poll = max(next_poll, clock() + plan.poll_period_s)
                        postponed = False
                    applied = wanted
                    sent += 1
                continue
            command_due = (t0 + plan.commands[index][0] if index < len(plan.commands)
                           else math.inf)
            # a poll takes a round trip: one that would still be in flight when the next command
            # is due is put off until that command went out (once: polls are never starved)
            if now >= next_poll and (postponed or command_due - now >= poll_cost):
                before = clock()
                poll()
                poll_cost = clock() - before
                postponed = False
                next_poll += plan.poll_period_s
                if next_poll < clock():  # overrun: poll again at once, but do not catch up
                    next_poll = clock()
                continue
            if index >= len(plan.commands) and now >= end:
                break
            if now >= next_poll:
                postponed = True
            wake = min(next_poll if now < next_poll else command_due, end, command_due)
            if wake > now:
                sleep(wake - now)
    finally:
        _stop_robot(link)
    poll()  # the counters at rest, after S
    duration = clock() - t0
    if recorder is not None:
        recorder.status(link, "closed")
    return RedriveRun(
        counters=counters,
        commands_sent=sent,
        transactions_sent=link.stats.transactions - transactions,
        started_ns=started_ns,
        duration_s=duration,
        interrupted=interrupted,
        max_command_late_s=worst_late,
        poses=poses,
    )


def _stop_robot(link: Any) -> None:
    """Stop the robot, retrying once; a link that is gone cannot be helped here."""
    for _ in range(2):
        try:
            link.stop()
            return
        except Exception:  # the caller reports the error that ended the drive
            continue


# --------------------------------------------------------------------------------- compare


@dataclass(frozen=True)
class WheelDivergence:
    """One wheel: recorded and re-driven travel (steps) and how far they differ."""

    wheel: str
    recorded_steps: int
    redriven_steps: int
    final_difference: int
    max_difference: int
    recorded_travel: int
    """Total steps the wheel turned in the recorded run (sum of absolute increments)."""
    final_difference_pct: float
    max_difference_pct: float


@dataclass(frozen=True)
class Divergence:
    """How a re-drive compares with the recorded run."""

    wheels: list[WheelDivergence]
    fitness: float
    """learner.fitness.fitness of the re-driven odometry path against the recorded one (metres)."""
    fitness_demo_units: float | None
    """The same in demonstration units (metres / scale), as ``exec/result`` scores; None without
    a scale."""
    mean_distance_m: float
    max_distance_m: float
    final_distance_m: float
    recorded_end: tuple[float, float, float]
    redriven_end: tuple[float, float, float]
    recorded_duration_s: float
    redriven_duration_s: float
    recorded_executed_fitness: float | None = None
    redriven_executed_fitness: float | None = None

    @property
    def max_final_difference_pct(self) -> float:
        """The worse wheel's final difference in % of its recorded travel."""
        return max(w.final_difference_pct for w in self.wheels)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        out = asdict(self)
        out["max_final_difference_pct"] = self.max_final_difference_pct
        return out


def odometry_path(
    samples: Sequence[CounterSample], dialect: DialectSpec,
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Dead-reckoned positions (n, 2) in metres from relative step counters."""
    odometry = Odometry(dialect, OdometryPose(*start_pose, 0))
    points = []
    for s in samples:
        pose = odometry.update(s.left, s.right, round(s.offset_s * NS_PER_S))
        points.append((pose.x, pose.y))
    return np.asarray(points, dtype=float).reshape(-1, 2)


def _travel(values: np.ndarray) -> int:
    return int(np.abs(np.diff(values)).sum()) if len(values) > 1 else 0


def _pct(part: float, whole: float) -> float:
    return 100.0 * abs(part) / whole if whole > 0 else (0.0 if part == 0 else math.inf)


def _moving(points: np.ndarray) -> np.ndarray:
    """Drop repeated positions (a robot standing still): arc-length resampling needs motion."""
    if len(points) < 2:
        return points
    keep = np.concatenate([[True], np.any(np.abs(np.diff(points, axis=0)) > 0, axis=1)])
    return points[keep]


def compare(plan: RedrivePlan, run: RedriveRun) -> Divergence:
    """Per-wheel and path divergence of a re-drive from the recorded run."""
    from learner.fitness import fitness

    spec = DIALECTS[plan.dialect]
    rec = plan.recorded
    new = run.counters
    rec_t = np.array([s.offset_s for s in rec])
    slack = np.array([s.slack_s for s in rec])
    new_t = np.array([s.offset_s for s in new])
    wheels = []
    for name in ("left", "right"):
        rec_v = np.array([getattr(s, name) for s in rec], dtype=float)
        new_v = np.array([getattr(s, name) for s in new], dtype=float)
        # each recorded reading against the re-drive's counters over the moments the robot may
        # have read it (its stamp back to its slack), inside the span both runs cover
        inside = (rec_t >= new_t[0]) & (rec_t <= new_t[-1])
        late = np.interp(rec_t, new_t, new_v)
        early = np.interp(rec_t - slack, new_t, new_v)
        low, high = np.minimum(early, late), np.maximum(early, late)
        diffs = np.maximum(low - rec_v, 0.0) - np.maximum(rec_v - high, 0.0)
        diffs = diffs[inside]
        final = int(new_v[-1] - rec_v[-1])
        max_diff = max(abs(final), int(np.max(np.abs(diffs))) if diffs.size else 0)
        travel = _travel(rec_v)
        wheels.append(WheelDivergence(
            wheel=name, recorded_steps=int(rec_v[-1]), redriven_steps=int(new_v[-1]),
            final_difference=final, max_difference=max_diff, recorded_travel=travel,
            final_difference_pct=_pct(final, travel), max_difference_pct=_pct(max_diff, travel)))
    rec_path = odometry_path(rec, spec, plan.start_pose)
    new_path = odometry_path(new, spec, plan.start_pose)
    rec_moving, new_moving = _moving(rec_path), _moving(new_path)
    if len(rec_moving) >= 2 and len(new_moving) >= 2:
        score = fitness(new_moving, rec_moving)
        score_units = (fitness(new_moving / plan.scale, rec_moving / plan.scale)
                       if plan.scale else None)
        from epuck_hil.nodes.controller import distances_to_path

        distances = distances_to_path(new_moving, rec_moving)
        mean_d, max_d = float(distances.mean()), float(distances.max())
    else:  # one of the two never moved: identical only if neither did
        same = len(rec_moving) < 2 and len(new_moving) < 2
        score = 1.0 if same else 0.0
        score_units = score if plan.scale else None
        mean_d = max_d = float(np.hypot(*(new_path[-1] - rec_path[-1])))
    odo_rec = _end_pose(rec, spec, plan.start_pose)
    odo_new = _end_pose(new, spec, plan.start_pose)
    return Divergence(
        wheels=wheels,
        fitness=float(score),
        fitness_demo_units=None if score_units is None else float(score_units),
        mean_distance_m=mean_d,
        max_distance_m=max_d,
        final_distance_m=float(math.hypot(odo_new[0] - odo_rec[0], odo_new[1] - odo_rec[1])),
        recorded_end=odo_rec,
        redriven_end=odo_new,
        recorded_duration_s=float(rec_t[-1]),
        redriven_duration_s=float(new_t[-1]),
        recorded_executed_fitness=plan.recorded_fitness,
        redriven_executed_fitness=executed_fitness(plan, new_path),
    )


def _end_pose(
    samples: Sequence[CounterSample], spec: DialectSpec, start: tuple[float, float, float]
) -> tuple[float, float, float]:
    odometry = Odometry(spec, OdometryPose(*start, 0))
    for s in samples:
        odometry.update(s.left, s.right, round(s.offset_s * NS_PER_S))
    pose = odometry.pose
    return (pose.x, pose.y, pose.theta)


def executed_fitness(plan: RedrivePlan, path_m: np.ndarray) -> float | None:
    """Fitness of an executed path (metres) against the job's demonstrations, scored as the
    learner node scores ``exec/result``; None when the log lacks the job or the learned path."""
    if plan.learned is None or plan.scale is None or not plan.demonstrations:
        return None
    from learner.fitness import fitness

    moving = _moving(path_m)
    if len(moving) < 2:
        return 0.0
    frame = floor_frame(np.asarray(plan.learned.path)[:, :2], plan.scale)
    units = frame.to_units(moving)
    return float(fitness(units, [d.points[:, :2] for d in plan.demonstrations]))


def record_result(recorder: RedriveRecorder, plan: RedrivePlan, run: RedriveRun,
                  divergence: Divergence) -> None:
    """Write the re-drive's ``exec/result`` (its odometry path scored against the demo)."""
    path = odometry_path(run.counters, DIALECTS[plan.dialect], plan.start_pose)
    target = (floor_frame(np.asarray(plan.learned.path)[:, :2], plan.scale)
              .to_floor(np.asarray(plan.learned.path)[-1:, :2])[0]
              if plan.learned is not None and plan.scale else path[-1])
    recorder.record(messages.ExecResult(
        job=plan.job.job if plan.job is not None else "replay",
        executed_path=path.tolist(),
        fitness=divergence.redriven_executed_fitness or 0.0,
        final_error_m=float(np.hypot(*(path[-1] - target))),
        duration_s=run.duration_s,
        outcome="aborted" if run.interrupted else "reached"))


def record_job(recorder: RedriveRecorder, plan: RedrivePlan) -> None:
    """Copy the original ``job/request`` and ``learner/result`` into the new log."""
    if plan.job is not None:
        recorder.record(plan.job)
    if plan.learned is not None:
        recorder.record(plan.learned)
