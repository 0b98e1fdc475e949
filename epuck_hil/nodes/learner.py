"""The learner node: takes jobs, learns the path, then drives the robot along it.

A job (``job/request``) is learned with :func:`learner.eda.learn`, publishing one
``learner/generation`` per generation and a ``learner/result``. The learned path is mapped to the
floor by the job's ``scale`` (metres per unit), rotated so it starts along the robot's heading, and
executed: each ``link/encoders`` reading updates the odometry (unwrapped step counters and the
dialect's constants), the path follower answers with a ``cmd/wheels`` command, and the pose goes
out on ``exec/pose`` (at most every ``POSE_PERIOD_S``). At the goal the robot is stopped and
``exec/result`` carries the executed path (odometry) scored against the demonstration by the
learner's own fitness.

Jobs run one at a time; a request during a running job is queued (up to ``MAX_QUEUED_JOBS``).
Every request is checked by :func:`epuck_hil.jobs.check_job` first, and every job ends with an
``exec/result``: ``reached``, or ``failed``/``lost``/``aborted``/``cancelled`` with a ``detail``
and null figures. ``job/cancel`` cancels a queued job at once and a running one at its next step
(the robot stopped). Replayed requests never reach it.
"""

from __future__ import annotations

import logging
import math
import queue
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from epuck_hil.bus import BusInterface
from epuck_hil.jobs import Job, check_job, job_id_of, learner_parameters_for
from epuck_hil.messages import (
    Encoders,
    ExecResult,
    Fault,
    Generation,
    Heartbeat,
    JobCancel,
    JobRequest,
    LearnerResult,
    LinkStatus,
    MessageError,
    WheelCommand,
)
from epuck_hil.messages import Pose as PoseMessage
from epuck_hil.nodes.common import parent_gone
from epuck_hil.nodes.controller import ExecutedPath, Odometry, PathFollower, floor_frame
from firmware_protocol.constants import DIALECTS, DialectSpec
from learner import compiled
from learner.demos import Demonstration
from learner.eda import learn
from learner.errors import LearnerError, LearnerInputError
from learner.fitness import fitness as path_fitness

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000


@dataclass
class LearnerNodeConfig:
    """Settings of the learner node (the ``epuck-hil learner`` / ``run`` flags)."""

    once: bool = False
    """Exit after the first job (job mode of ``epuck-hil run``)."""
    max_speed: float = 600.0
    link_wait_s: float = 15.0
    reading_timeout_s: float = 1.5
    """A gap without step counters longer than this (and no reconnect under way) fails the job."""
    request_grace_s: float = 4.0
    """While the link's heartbeat says it is connected, a gap may last this much longer: one
    request with all its retries and resyncs, before the link gives up on it and reports
    ``reconnecting`` (after which the link's reconnect budget decides)."""
    link_lost_grace_s: float = 30.0
    parent_pid: int | None = None
    reset_grace_s: float = 4.0
    """After the link reports a robot reset, wait this long for counters before failing (the
    robot reboots for about a second, then the link may reconnect)."""
    keepalive_s: float = 0.25
    """While no new step counters come (retries on a lossy link), re-run the follower on its
    latency-compensated prediction this often, so the link's command timeout sees commands and
    the robot is not stopped and restarted on every lost reply."""
    nominal_period_s: float = 0.1
    """Control period (one D and one Q) the follower's default gains are tuned for."""
    min_speed_fraction: float = 0.35
    """On a slow link the top speed is scaled by ``nominal_period_s / period``, not below this."""
    quiet: bool = False
    """No progress notice on stderr (the kernel compile)."""


ADAPT_MIN_INTERVALS = 4
"""Step-counter intervals the follower waits for before it sizes its speed to the link."""
ADAPT_WAIT_S = 3.0
"""Longest wait for them (then it goes with what it has, else the nominal period)."""
POSE_PERIOD_S = 0.1
"""``exec/pose`` at most this often (reading time), and the last one: the live view and the
log's trail need no more, and every message costs its receivers; ``exec/result`` has the
executed path of every reading."""
DRIVE_PERIOD_FACTOR = 2.0
"""While driving each cycle is a D and a Q (two round trips); idle it is a Q alone."""


class JobFailed(Exception):
    """A job could not be executed; the message says why."""


class JobAborted(JobFailed):
    """The node was told to stop (signal) or its supervisor is gone: give up the job now."""


class JobCancelled(JobAborted):
    """The job was cancelled on ``job/cancel``."""


PARENT_CHECK_S = 1.0
"""Between jobs, how often the node looks whether its supervisor is gone (a stop or a job wakes
it at once)."""

STOP_WATCH_S = 5.0
"""The stop watcher's wait, after which it looks whether the node still runs."""

_STOP: Any = object()
"""Put in the job queue when the node is stopped."""

MAX_QUEUED_JOBS = 16
"""Jobs waiting behind the running one; a request beyond them fails at once ("busy")."""

CANCELS_KEPT = 256
"""Cancelled job ids remembered (a cancel may come before its request)."""


class LearnerNode:
    """Runs jobs from ``job/request``; :meth:`run` returns the node's exit code."""

    def __init__(self, config: LearnerNodeConfig, bus: BusInterface,
                 stop_event: threading.Event | None = None) -> None:
        self.config = config
        self.bus = bus
        self.stop_event = stop_event or threading.Event()
        self.jobs: queue.Queue[JobRequest] = queue.Queue()
        self._jobs_lock = threading.Lock()
        self._queued: Counter[str] = Counter()  # job id -> requests of it waiting
        self._cancelled: deque[str] = deque(maxlen=CANCELS_KEPT)
        self._current: str | None = None
        self._status: LinkStatus | None = None
        self._link_gave_up = False
        """A ``lost`` status came (sticky until ``connected``: ``closed`` follows it at once)."""
        self._heartbeat: tuple[float, str] | None = None  # (monotonic time, link state)
        self._reading: Encoders | None = None
        self._reading_cv = threading.Condition()
        self._seq = 0
        self._last_wheels: tuple[int, int] = (0, 0)
        self._reset_until = 0.0
        self._intervals: deque[float] = deque(maxlen=30)
        self._skip_interval = False
        """The next interval straddles the link's switch from its idle poll rate: not kept."""
        self.outcomes: list[str] = []
        self.adapted: dict[str, float] = {}
        """How the follower was adapted to the link for the last job (speed, look-ahead)."""

    # ------------------------------------------------------------------------------ bus side

    def _on_job(self, job: JobRequest) -> None:
        with self._jobs_lock:
            busy = self._queued.total() >= MAX_QUEUED_JOBS
            if not busy:
                self._queued[job.job] += 1
        if busy:
            self.bus.publish("exec/result", ExecResult(
                job=job.job, executed_path=[], fitness=None, final_error_m=None, duration_s=0.0,
                outcome="failed", detail=f"busy: {MAX_QUEUED_JOBS} jobs already queued"))
            return
        self.jobs.put(job)

    def _on_bad_job(self, data: bytes, err: MessageError) -> None:
        """A request that is no job: if it names a job id, fail that job with the reason (a
        waiting ``teach`` learns why at once)."""
        job_id = job_id_of(data)
        if job_id is not None:
            self.bus.publish("exec/result", ExecResult(
                job=job_id, executed_path=[], fitness=None, final_error_m=None, duration_s=0.0,
                outcome="failed", detail=f"bad job: {err}"))

    def _on_cancel(self, cancel: JobCancel) -> None:
        """Cancel a queued job at once (its result says so), a running one at its next step."""
        with self._jobs_lock:
            if cancel.job in self._cancelled:
                return
            self._cancelled.append(cancel.job)
            queued = self._queued[cancel.job] > 0 and cancel.job != self._current
            self._queued.pop(cancel.job, None)
        if queued:
            self.bus.publish("exec/result", ExecResult(
                job=cancel.job, executed_path=[], fitness=None, final_error_m=None,
                duration_s=0.0, outcome="cancelled", detail="cancelled before it started"))

    def _on_heartbeat(self, beat: Heartbeat) -> None:
        with self._reading_cv:
            self._heartbeat = (time.monotonic(), beat.state)
            self._reading_cv.notify_all()

    def _on_status(self, status: LinkStatus) -> None:
        with self._reading_cv:
            self._status = status
            if status.state == "lost":
                self._link_gave_up = True
            elif status.state == "connected":
                self._link_gave_up = False
            self._reading_cv.notify_all()

    def _on_encoders(self, reading: Encoders) -> None:
        with self._reading_cv:
            previous = self._reading
            if previous is not None and reading.t_ns > previous.t_ns:
                if self._skip_interval:
                    self._skip_interval = False
                else:
                    self._intervals.append((reading.t_ns - previous.t_ns) / NS_PER_S)
            self._reading = reading
            self._reading_cv.notify_all()

    def _on_fault(self, fault: Fault) -> None:
        if fault.kind == "robot_reset":
            with self._reading_cv:
                self._reset_until = time.monotonic() + self.config.reset_grace_s
                self._reading_cv.notify_all()

    def _command(self, left: int, right: int) -> None:
        self._last_wheels = (int(left), int(right))
        self.bus.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=self._seq,
                                                    left=float(left), right=float(right)))
        self._seq += 1

    # ------------------------------------------------------------------------------ jobs

    def run(self) -> int:
        """Serve jobs until stopped (or after one job with ``once``); return an exit code."""
        self.bus.subscribe_typed("job/request", self._on_job, on_malformed=self._on_bad_job)
        self.bus.subscribe_typed("job/cancel", self._on_cancel)
        self.bus.subscribe_typed("link/status", self._on_status)
        self.bus.subscribe_typed("link/encoders", self._on_encoders)
        self.bus.subscribe_typed("fault", self._on_fault)
        self.bus.declare_liveliness("learner")
        # Compile (first run after an install, ~15 s) or load the learner's kernels while no
        # job is running; a job that comes first waits for it inside numba.
        threading.Thread(target=_warm_kernels, args=(self.config.quiet,), name="warm-kernels",
                         daemon=True).start()
        code = 0
        running = threading.Event()
        running.set()
        threading.Thread(target=self._wake_on_stop, args=(running,), name="learner-stop",
                         daemon=True).start()
        try:
            code = self._serve()
        finally:
            running.clear()
        return code

    def _wake_on_stop(self, running: threading.Event) -> None:
        """Hand a stop to the job loop at once: it sleeps in the queue, not on a timer."""
        while running.is_set():
            if self.stop_event.wait(STOP_WATCH_S):
                self.jobs.put(_STOP)
                return

    def _serve(self) -> int:
        """The job loop of :meth:`run`."""
        code = 0
        while not self.stop_event.is_set():
            if self.parent_gone():
                break
            try:
                job = self.jobs.get(timeout=PARENT_CHECK_S)
            except queue.Empty:
                continue
            if job is _STOP:
                break
            with self._jobs_lock:
                if self._queued[job.job] <= 0:  # cancelled while queued: already answered
                    self._queued.pop(job.job, None)
                    continue
                self._queued[job.job] -= 1
                if self._queued[job.job] <= 0:
                    del self._queued[job.job]
                self._current = job.job
            try:
                outcome = self.run_job(job)
            except Exception as err:  # a job must not take the node down: fail it, serve on
                log.debug("job %s crashed", job.job, exc_info=True)
                detail = f"internal error: {type(err).__name__}: {err}"
                self.bus.publish_fault("job_crashed", f"job {job.job}: {detail}")
                self._command(0, 0)
                self._publish_exec(job, [], None, None, 0.0, "failed", detail)
                outcome = "failed"
            finally:
                with self._jobs_lock:
                    self._current = None
            self.outcomes.append(outcome)
            code = 0 if outcome == "reached" else 1
            if self.config.once:
                break
        return code

    def parent_gone(self) -> bool:
        """True once the supervisor that started this node (``parent_pid``) is gone."""
        return parent_gone(self.config.parent_pid)

    def _check_abort(self) -> None:
        """Raise :class:`JobAborted` when stopped by a signal or orphaned, or
        :class:`JobCancelled` when the running job was cancelled."""
        if self.stop_event.is_set():
            raise JobAborted("the learner node was stopped")
        if self.parent_gone():
            raise JobAborted("the supervisor is gone")
        with self._jobs_lock:
            cancelled = self._current is not None and self._current in self._cancelled
        if cancelled:
            raise JobCancelled("cancelled on job/cancel")

    def run_job(self, job: JobRequest) -> str:
        """Check, learn and execute one job; return its outcome (``reached``, ``failed``,
        ``lost``, ``aborted``, ``cancelled``); every outcome is published on ``exec/result``."""
        started = time.monotonic()
        try:
            checked: Job = check_job(job)
        except LearnerInputError as err:
            self.bus.publish_fault("bad_job", f"job {job.job}: {err}")
            self._publish_exec(job, [], None, None, 0.0, "failed", f"bad job: {err}")
            return "failed"
        demos, arena = checked.demos, checked.arena
        params = learner_parameters_for(checked)

        from epuck_hil.viz.learning import GenerationDrawer

        drawer = GenerationDrawer()

        def on_generation(snapshot: Any) -> None:
            """Publish one ``learner/generation``, now and then with what a live view draws."""
            self._check_abort()  # an orphaned or stopped node does not finish learning
            stats = snapshot.stats
            self.bus.publish("learner/generation", Generation(
                job=job.job, generation=int(stats.generation),
                best=None if math.isnan(stats.best_so_far) else float(stats.best_so_far),
                mean_selected=float(stats.mean_selected),
                mean_population=float(stats.mean_population),
                area_fraction=float(stats.area_fraction), elapsed_ms=float(stats.elapsed_ms),
                excluded=stats.excluded, **drawer.fields(snapshot)))

        try:
            result = learn(demos, arena, params, seed=job.seed, on_snapshot=on_generation)
        except JobAborted as err:
            outcome = "cancelled" if isinstance(err, JobCancelled) else "aborted"
            if outcome == "aborted":
                self.bus.publish_fault("job_aborted", f"job {job.job}: {err}")
            self._publish_exec(job, [], None, None, time.monotonic() - started, outcome,
                               f"{err} while learning")
            return outcome
        except LearnerError as err:
            self.bus.publish_fault("learning_failed", f"job {job.job}: {err}")
            self._publish_exec(job, [], None, None, time.monotonic() - started, "failed",
                               f"learning failed: {err}")
            return "failed"
        best_path = np.asarray(result.best_path, dtype=float)
        self.bus.publish("learner/result", LearnerResult(
            job=job.job, path=best_path.tolist(), fitness=float(result.best_fitness),
            generations=len(result.history), parameters=result.parameters.to_dict(),
            seed=int(result.seed), mean_distance=float(result.mean_distance)))
        executed = ExecutedPath()
        # the link's heartbeat matters while driving only (a gap in the counters with the link
        # alive is a retried request): no need to decode it ten times a second between drives
        beats = self.bus.subscribe_typed("link/heartbeat", self._on_heartbeat)
        try:
            return self.execute(job, best_path, demos, executed)
        except JobFailed as err:
            self._command(0, 0)
            so_far = executed.points.tolist() if len(executed) else []
            error = self._goal_error(so_far)
            duration = time.monotonic() - started
            if isinstance(err, JobAborted):
                outcome = "cancelled" if isinstance(err, JobCancelled) else "aborted"
                if outcome == "aborted":
                    self.bus.publish_fault("job_aborted", f"job {job.job}: {err}: robot stopped")
                self._publish_exec(job, so_far, None, error, duration, outcome,
                                   f"{err} while driving: robot stopped")
                return outcome
            outcome = "lost" if "lost" in str(err) else "failed"
            self.bus.publish_fault("execution_failed", f"job {job.job}: {err}")
            # the result tells a waiting `teach` (serve mode) and the log that the job is over
            self._publish_exec(job, so_far, None, error, duration, outcome, str(err))
            return outcome
        finally:
            beats.undeclare()

    # ------------------------------------------------------------------------------ driving

    def _wait_link(self) -> tuple[DialectSpec, Encoders]:
        deadline = time.monotonic() + self.config.link_wait_s
        with self._reading_cv:
            while True:
                status, reading = self._status, self._reading
                if status is not None and status.connected and reading is not None:
                    dialect = DIALECTS.get(status.dialect or "")
                    if dialect is None:
                        raise JobFailed(f"unknown dialect {status.dialect!r} on link/status")
                    return dialect, reading
                self._check_abort()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise JobFailed("no connected link with step counters: is the link node up?")
                self._reading_cv.wait(min(remaining, 0.2))

    def _next_reading(self, after_seq: int, after_t_ns: int, *, since: float | None = None,
                      wait_s: float | None = None,
                      deadline_box: list[float] | None = None) -> Encoders | None:
        """The next reading newer than the last; tolerates reconnects and robot resets.

        ``since`` (monotonic) is when the last reading came (the timeout counts from there);
        with ``wait_s`` it returns None after that long without a reading (keepalive), else it
        waits until a reading comes or the job fails. ``deadline_box`` carries the deadline,
        extended while the link reconnects, from one keepalive call to the next.
        """
        now = time.monotonic()
        since = now if since is None else since
        if deadline_box is None:
            deadline_box = [since + self.config.reading_timeout_s]
        give_back = None if wait_s is None else now + wait_s
        with self._reading_cv:
            while True:
                reading = self._reading
                if reading is not None and (reading.t_ns > after_t_ns):
                    return reading
                status = self._status
                if self._link_gave_up:
                    raise JobFailed("robot lost: link gave up reconnecting")
                self._check_abort()
                now = time.monotonic()
                beat = self._heartbeat
                beating = beat is not None and now - beat[0] < self.config.reading_timeout_s
                reconnecting = (status is not None and status.state == "reconnecting") or (
                    beating and beat is not None and beat[1] == "reconnecting")
                if reconnecting:
                    # the link is on it, within its wall-clock budget (it says "lost" when
                    # spent): the first counters come after a handshake
                    deadline_box[0] = max(deadline_box[0], now + self.config.reading_timeout_s)
                elif beating:
                    # alive and retrying one request: wait for it to succeed or give up
                    deadline_box[0] = max(deadline_box[0], min(
                        now + self.config.reading_timeout_s,
                        since + self.config.reading_timeout_s + self.config.request_grace_s))
                deadline_box[0] = max(deadline_box[0], self._reset_until)
                remaining = deadline_box[0] - now
                if remaining <= 0:
                    raise JobFailed(
                        f"robot lost: no step counters for {now - since:.1f} s")
                if give_back is not None and now >= give_back:
                    return None
                limit = remaining if give_back is None else min(remaining, give_back - now)
                self._reading_cv.wait(min(limit, 0.1))

    def _link_offline(self) -> bool:
        """True while the link is reconnecting or the robot reboots (no commands reach it)."""
        status = self._status
        return (status is not None and status.state != "connected") or \
            time.monotonic() < self._reset_until

    def _adapt(self, dialect: DialectSpec) -> tuple[float, float]:
        """Top speed and look-ahead for the link's measured period (the follower adapts).

        The period while driving is about ``DRIVE_PERIOD_FACTOR`` × the mean step-counter
        period of a standing robot polled at the link's full rate, measured before the drive
        (retries of lost replies included): a zero wheel command first wakes a link that polls
        a standing robot at its idle rate, and the interval across that switch is left out.
        On a slow link
        (Bluetooth latency 80 ± 40 ms: ≈ 0.4 s per cycle) pure pursuit at full speed
        over-steers between readings and oscillates: the top speed is scaled by
        ``nominal_period_s / period`` (not below ``min_speed_fraction``) and the look-ahead
        grows to the distance covered in 1.5 periods.
        """
        with self._reading_cv:
            self._intervals.clear()
            self._skip_interval = True
        self._command(0, 0)  # the link polls at its full rate from its next cycle
        deadline = time.monotonic() + ADAPT_WAIT_S
        with self._reading_cv:
            while len(self._intervals) < ADAPT_MIN_INTERVALS and time.monotonic() < deadline:
                self._reading_cv.wait(0.05)
            intervals = [min(i, 1.0) for i in self._intervals]
        # the mean, not the median: on a lossy link the retried readings are what slows the loop
        idle = sum(intervals) / len(intervals) if intervals else self.config.nominal_period_s / 2
        period = max(DRIVE_PERIOD_FACTOR * idle, self.config.nominal_period_s)
        fraction = max(self.config.min_speed_fraction, self.config.nominal_period_s / period)
        speed = self.config.max_speed * fraction
        lookahead = max(0.03, 1.5 * period * speed * dialect.metres_per_step)
        self.adapted = {"period_s": period, "max_speed": speed, "lookahead_m": lookahead}
        return speed, lookahead

    def execute(self, job: JobRequest, path_units: np.ndarray,
                demos: Sequence[Demonstration], executed: ExecutedPath | None = None) -> str:
        """Drive the robot along ``path_units`` (demo units); publish poses, commands, result.

        After an outage (reconnect) or a reset the follower continues from where odometry says
        the robot is (the link keeps the counters continuous); pure pursuit rejoins the path.
        """
        dialect, first = self._wait_link()
        # the robot stands at the path's start, facing along it: the odometry frame has the
        # demonstration's axes (metres), origin at the start (the recorder draws the same frame)
        frame = floor_frame(path_units[:, :2], job.scale)
        path_m = frame.to_floor(path_units[:, :2])
        odometry = Odometry(dialect, frame.start_pose)
        speed, lookahead = self._adapt(dialect)
        follower = PathFollower(path_m, dialect, max_speed_steps=speed, lookahead_m=lookahead,
                                max_latency_s=1.0)
        executed = executed if executed is not None else ExecutedPath()
        self._goal_m = path_m[-1]
        started = time.monotonic()
        reading = first
        # a generous budget: the path at a third of the top speed, plus the approach
        top_speed_m_s = speed * dialect.metres_per_step
        length_m = float(np.linalg.norm(np.diff(path_m, axis=0), axis=1).sum())
        budget_s = 30.0 + 3.0 * length_m / max(top_speed_m_s, 1e-6)
        pose = odometry.update(reading.left, reading.right, reading.t_ns)
        executed.add(pose)
        posed_ns = -POSE_PERIOD_S * NS_PER_S  # reading time of the last exec/pose
        pose_msg: PoseMessage | None = None  # the newest pose not published
        while True:
            follower.observe_counters(reading.left, reading.right, reading.t_ns)
            wheels = follower.command(pose, time.time_ns())
            self._command(wheels.left, wheels.right)
            if wheels.done:
                break
            if time.monotonic() - started > budget_s:
                self._command(0, 0)
                raise JobFailed(f"did not reach the goal within {budget_s:.0f} s")
            received = time.monotonic()
            box = [received + self.config.reading_timeout_s]
            fresh = self._next_reading(reading.seq, reading.t_ns, since=received,
                                       wait_s=self.config.keepalive_s, deadline_box=box)
            while fresh is None:
                if not self._link_offline():
                    # no reading yet (a lost reply being retried): command from the prediction
                    wheels = follower.command(pose, time.time_ns())
                    self._command(wheels.left, wheels.right)
                fresh = self._next_reading(reading.seq, reading.t_ns, since=received,
                                           wait_s=self.config.keepalive_s, deadline_box=box)
            reading = fresh
            pose = odometry.update(reading.left, reading.right, reading.t_ns)
            executed.add(pose)
            share = follower.progress_m / follower.total_length_m \
                if follower.total_length_m > 0 else 0.0
            pose_msg = PoseMessage(t_ns=reading.t_ns, x=pose.x, y=pose.y, theta=pose.theta,
                                   progress=min(1.0, max(0.0, share)))
            if reading.t_ns - posed_ns >= POSE_PERIOD_S * NS_PER_S:
                self.bus.publish("exec/pose", pose_msg)
                posed_ns, pose_msg = reading.t_ns, None
        if pose_msg is not None:  # the last pose goes out whatever its time
            self.bus.publish("exec/pose", pose_msg)
        executed.finish(pose)
        points_m = executed.points
        final_error = float(np.hypot(*(points_m[-1] - path_m[-1])))
        units = executed.to_units(frame)
        score = float(path_fitness(units, [d.points[:, :2] for d in demos])) \
            if len(units) >= 2 else 0.0
        self._publish_exec(job, points_m.tolist(), score, final_error,
                           time.monotonic() - started, "reached")
        return "reached"

    def _goal_error(self, path: list[list[float]]) -> float | None:
        """Distance (m) of the last driven point from the goal, or None if nothing was driven."""
        goal = getattr(self, "_goal_m", None)
        if not path or goal is None:
            return None
        return float(math.dist(path[-1][:2], goal[:2]))

    def _publish_exec(self, job: JobRequest, path: list[list[float]], score: float | None,
                      final_error: float | None, duration: float, outcome: str,
                      detail: str | None = None) -> None:
        self.bus.publish("exec/result", ExecResult(
            job=job.job, executed_path=path, fitness=score, final_error_m=final_error,
            duration_s=duration, outcome=outcome, detail=detail))

    def report(self) -> dict[str, Any]:
        """What this node did, for the supervisor's comparison with the log."""
        return {"node": "learner", "published": dict(self.bus.published),
                "malformed": self.bus.malformed, "outcomes": list(self.outcomes),
                "adapted": dict(self.adapted)}


def _warm_kernels(quiet: bool = False) -> None:
    """Compile or load the learner's numba kernels (:mod:`learner.compiled`), logging the time
    (and saying so on stderr when it takes long, unless ``quiet``)."""
    # Loading them from numba's cache takes well under a second; compiling them (the first run
    # after an install, or with an unwritable cache) takes tens of seconds: worth a word.
    notice = threading.Timer(
        1.5,
        lambda: sys.stderr.write(
            "learner: compiling the planner's kernels (first run after an install, ~30-60 s; "
            "cached afterwards)\n"
        ),
    )
    notice.daemon = True
    if not quiet:
        notice.start()
    try:
        log.info("learner kernels ready in %.1f s", compiled.warm())
    finally:
        notice.cancel()

