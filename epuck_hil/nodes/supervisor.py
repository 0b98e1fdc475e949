"""The supervisor of ``epuck-hil run``: bus hub, recorder, the two node processes, signals.

It opens the one loopback hub session (authenticated: a fresh secret in a 0600 credentials file
that its nodes, ``teach`` and ``replay`` read), records ``epuck/<robot>/**`` to one MCAP file,
starts the link node and the learner node as their own processes (``subprocess``, never fork),
submits the job (job mode) or serves jobs until stopped (serve mode), forwards SIGINT/SIGTERM (the
link node stops the robot), finishes the log and returns the job's exit code.

One stop path: a link node that dies, freezes (no heartbeat) or wedges (its cycle counter stands
still) is killed and the supervisor sends the padded ``S`` on the port itself; a log that cannot
be written stops the run like a signal. Results go to ``results`` (stdout), progress and
diagnostics to ``out`` (stderr).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import logging
import math
import signal
import subprocess
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.bus import (
    Bus,
    BusInterface,
    Credentials,
    Endpoint,
    add_loopback_listener,
    config_from_file,
)
from epuck_hil.jobs import MAX_JOB_POINTS, Job, build_job
from epuck_hil.logs.recorder import Recorder, RecorderError, default_log_path
from epuck_hil.messages import (
    ExecResult,
    Fault,
    Generation,
    Heartbeat,
    LearnerResult,
    LinkStatus,
    Pose,
    WheelCommand,
)
from epuck_hil.nodes.common import PROGRESS_LOST_S, process_stopped, to_stderr, to_stdout
from firmware_protocol import send_emergency_stop
from learner.demos import resample_arc_length

log = logging.getLogger(__name__)

DEFAULT_SERVE_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a serving daemon listens unless ``--listen`` says otherwise (``teach`` connects here)."""

HEARTBEAT_LOST_S = 0.75
"""No ``link/heartbeat`` for this long (it comes every 0.1 s) and the link process is stopped
(``SIGSTOP``, a debugger): it is frozen: the supervisor kills it and stops the robot."""

HEARTBEAT_DEAD_S = 3.0
"""No heartbeat for this long whatever the process's state says (its interpreter stuck): frozen.
Longer than :data:`HEARTBEAT_LOST_S`: a running process on a loaded machine (a compile on the
other core) can miss a second of heartbeats and must not be killed for it."""


PROGRESS_PERIOD_S = 1.0
"""A progress line while driving at most this often."""

LOG_SPLIT_S = 1800.0
"""A log file older than this is finished and a new one started, as soon as no job is running
(serve mode also starts a new file for every job)."""

MAX_KEPT = 64
"""Results, faults and log file names the supervisor keeps in memory (serve mode sees any number
of jobs: everything it holds per job is bounded by this)."""


def _keep(table: OrderedDict[str, Any], key: str, value: Any) -> None:
    """Insert ``key`` as the newest entry and drop the oldest beyond :data:`MAX_KEPT`."""
    table[key] = value
    table.move_to_end(key)
    while len(table) > MAX_KEPT:
        table.popitem(last=False)


@dataclass
class RunConfig:
    """Everything ``epuck-hil run`` was asked to do."""

    port: str = "epucksim://"
    demos: list[str] = field(default_factory=list)
    arena: str | None = None
    mode: str = "improved"
    seed: int = 0
    robot: str = "epuck"
    log_dir: str = "logs"
    scale: float | None = None
    robot_radius_m: float = 0.037
    parameters: dict[str, Any] = field(default_factory=dict)
    rate_hz: float = 20.0
    command_timeout_s: float = 0.5
    max_speed: int | None = None
    drive_now: bool = False
    reconnect_budget_s: float = 20.0
    listen: str | None = None
    zenoh_config: str | None = None
    startup_timeout_s: float = 30.0
    log_split_s: float | None = LOG_SPLIT_S
    quiet: bool = False
    foxglove: str | None = None
    """``HOST:PORT`` for the live Foxglove viewer node (None: no viewer)."""


class NodeProcess:
    """One node started as ``python -m epuck_hil <node> …``; its last stdout line is its report."""

    def __init__(self, name: str, argv: list[str], *,
                 launcher: Sequence[str] | None = None) -> None:
        self.name = name
        self.argv = argv
        # own session: a Ctrl-C on the terminal reaches the supervisor only, which forwards it
        self.process = subprocess.Popen(
            [*(launcher or (sys.executable, "-m", "epuck_hil")), *argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            start_new_session=True,
        )
        self.report: dict[str, Any] | None = None
        self.lines: deque[str] = deque(maxlen=MAX_KEPT)
        """The newest stdout lines that are not a JSON report (a ``record`` child's paths)."""
        self._reader = threading.Thread(target=self._read_reports, daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        """The node's process id."""
        return self.process.pid

    def _read_reports(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            try:
                report = json.loads(line)
            except ValueError:
                report = None
            if isinstance(report, dict):
                self.report = report
            elif line.strip():
                self.lines.append(line.decode(errors="replace").rstrip("\n"))

    def poll(self) -> int | None:
        """The exit code, or None while running."""
        return self.process.poll()

    def terminate(self) -> None:
        """Send SIGTERM if it still runs, without waiting (stop several nodes at once)."""
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(signal.SIGTERM)

    def stop(self, timeout: float = 8.0, grace: float = 0.0) -> int:
        """Wait ``grace`` s for the node to exit by itself, then SIGTERM, wait, then SIGKILL if
        needed; return the exit code."""
        if grace > 0:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(grace)
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._reader.join(timeout=2.0)
        return int(self.process.returncode)


class Supervisor:
    """Runs one ``epuck-hil run``; :meth:`run` returns the process exit code.

    ``out`` takes progress and diagnostics (stderr by default), ``results`` the final lines
    (stdout by default).
    """

    def __init__(self, config: RunConfig, *, out: Callable[[str], None] | None = None,
                 results: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.out = out or to_stderr
        self.results = results or to_stdout
        self.stop_requested = threading.Event()
        self.signal_received: int | None = None
        self._lock = threading.Lock()
        self._alive: dict[str, bool] = {}
        self._lost_at: dict[str, float] = {}
        # bounded: a serve-mode daemon sees any number of jobs and faults
        self._results: OrderedDict[str, ExecResult] = OrderedDict()
        self._learned: OrderedDict[str, LearnerResult] = OrderedDict()
        self._generations: OrderedDict[str, int] = OrderedDict()
        self._driven_m: OrderedDict[str, float] = OrderedDict()
        self._pending_learned: OrderedDict[str, LearnerResult] = OrderedDict()
        self._status: LinkStatus | None = None
        self._faults: deque[Fault] = deque(maxlen=MAX_KEPT)
        self._fault_count = 0
        self._heartbeat_at: float | None = None
        self._heartbeat_state = ""
        self._cycles = -1
        self._cycles_at = 0.0
        self._speed = 0.0
        self._progress_at = 0.0
        self._record_error: str | None = None
        self.log_path: Path | None = None
        # the newest MAX_KEPT files only (serve mode writes one per job); log_count counts all
        self.log_paths: list[Path] = []
        self.log_count = 0
        self.nodes: dict[str, NodeProcess] = {}
        self.viewer: NodeProcess | None = None  # not a node the job depends on
        self._watcher: Any = None  # the hub's bus.WatcherLink for the viewer
        self.summary: dict[str, Any] = {}
        self._estopped = False
        self._bus: Bus | None = None

    # -------------------------------------------------------------------------- bus handlers

    def _on_liveliness(self, name: str, alive: bool) -> None:
        with self._lock:
            self._alive[name] = alive
            if alive:
                self._lost_at.pop(name, None)
            else:
                self._lost_at.setdefault(name, time.monotonic())

    def _on_heartbeat(self, msg: Heartbeat) -> None:
        now = time.monotonic()
        with self._lock:
            self._heartbeat_at = now
            self._heartbeat_state = msg.state
            if msg.cycles != self._cycles:
                self._cycles, self._cycles_at = msg.cycles, now

    def _on_exec(self, msg: ExecResult) -> None:
        self._flush_learned(msg.job)
        with self._lock:  # the outcome and figures only: a serve-mode daemon sees many jobs
            _keep(self._results, msg.job, dataclasses.replace(msg, executed_path=[]))
            _keep(self._driven_m, msg.job, path_length_m(msg.executed_path))

    def _on_learned(self, msg: LearnerResult) -> None:
        with self._lock:  # the fitness is all we use: neither the path nor the parameters
            slim = dataclasses.replace(msg, path=[], parameters={})
            _keep(self._learned, msg.job, slim)
            behind = self._generations.get(msg.job, 0) < msg.generations
            if behind:  # its generation lines are still on their way: print it after them
                _keep(self._pending_learned, msg.job, slim)
        if not behind:
            self._print_learned(slim)

    def _print_learned(self, msg: LearnerResult) -> None:
        if not self.config.quiet:
            self.out(f"learned: fitness {msg.fitness:.3f} after {msg.generations} generations")

    def _flush_learned(self, job: str) -> None:
        with self._lock:
            pending = self._pending_learned.pop(job, None)
        if pending is not None:
            self._print_learned(pending)

    def _on_generation(self, msg: Generation) -> None:
        if not self.config.quiet:
            self.out(describe_generation(msg))
        with self._lock:
            _keep(self._generations, msg.job, self._generations.get(msg.job, 0) + 1)
            pending = self._pending_learned.get(msg.job)
            due = pending is not None and self._generations[msg.job] >= pending.generations
        if due:
            self._flush_learned(msg.job)

    def _on_wheels(self, msg: WheelCommand) -> None:
        self._speed = (abs(msg.left) + abs(msg.right)) / 2

    def _on_pose(self, msg: Pose) -> None:
        now = time.monotonic()
        if msg.progress is None or self.config.quiet or now - self._progress_at < PROGRESS_PERIOD_S:
            return
        self._progress_at = now
        state = self._status.state if self._status is not None else "?"
        self.out(f"driving: {msg.progress:.0%} of the path, {self._speed:.0f} steps/s, "
                 f"link {state}")

    def _on_status(self, msg: LinkStatus) -> None:
        previous = self._status
        self._status = msg
        if not self.config.quiet and (previous is None or previous.state != msg.state):
            self.out(f"link: {msg.state} ({msg.port}, {msg.dialect or '?'}, "
                     f"{msg.firmware or '?'})")

    def _on_fault(self, msg: Fault) -> None:
        with self._lock:
            self._faults.append(msg)
            self._fault_count += 1
        if not self.config.quiet:
            self.out(f"fault from {msg.source}: {msg.kind}: {msg.detail}")

    def _on_record_error(self, text: str) -> None:
        """The recorder cannot write (disk full, I/O error): stop the run."""
        with self._lock:
            if self._record_error is None:
                self._record_error = text
        self.stop_requested.set()

    def on_rotate(self, old: Path, new: Path) -> None:
        """The recorder started a new file (serve mode: a job began): follow it, say so."""
        with self._lock:
            self.log_path = new
            self.log_paths.append(new)
            self.log_count += 1
            del self.log_paths[:-MAX_KEPT]
        if not self.config.quiet:
            self.out(f"epuck-hil run: log {old} finished; recording to {new}")

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.signal_received = signum
        self.stop_requested.set()

    def attach(self, bus: BusInterface) -> None:
        """Follow the run on ``bus``: results, progress, link state and heartbeat, faults and
        liveliness (replayed messages are not the run's own: the bus leaves them out)."""
        bus.subscribe_typed("exec/result", self._on_exec)
        bus.subscribe_typed("learner/result", self._on_learned)
        bus.subscribe_typed("learner/generation", self._on_generation)
        bus.subscribe_typed("link/status", self._on_status)
        bus.subscribe_typed("link/heartbeat", self._on_heartbeat)
        bus.subscribe_typed("cmd/wheels", self._on_wheels)
        bus.subscribe_typed("exec/pose", self._on_pose)
        bus.subscribe_typed("fault", self._on_fault)
        bus.watch_liveliness_all(self._on_liveliness)

    # ------------------------------------------------------------------------------ running

    def _node_argv(self, endpoint: str, parent_pid: int) -> tuple[list[str], list[str]]:
        c = self.config
        # the nodes always join the hub as loopback clients (with --zenoh-config the hub adds
        # a loopback listener for them next to the user's endpoints)
        common = ["--robot", c.robot, "--report", "--parent-pid", str(parent_pid),
                  "--connect", endpoint]
        link = ["link", "--port", c.port, "--rate", str(c.rate_hz),
                "--command-timeout", str(c.command_timeout_s),
                "--reconnect-budget", str(c.reconnect_budget_s), *common]
        if c.max_speed is not None:
            link += ["--max-speed", str(c.max_speed)]
        if c.drive_now:
            link.append("--drive-now")
        learner = ["learner", *common]
        if c.demos:
            learner.append("--once")
        if c.quiet:
            learner.append("--quiet")
        return link, learner

    def _wait_alive(self, names: Sequence[str], timeout: float) -> int | None:
        """Wait for the nodes' liveliness; an exit code if one died or we were stopped."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.stop_requested.is_set():
                return exitcodes.INTERRUPTED
            for name, node in self.nodes.items():
                code = node.poll()
                if code is not None:
                    if name == "link" and code == exitcodes.PORT_ERROR:
                        self.out(f"epuck-hil run: the port {self.config.port} cannot be opened "
                                 f"or does not answer as an e-puck{self._port_detail()}")
                    else:
                        self.out(f"epuck-hil run: the {name} node "
                                 f"{describe_exit(code, exited=True)} during start-up")
                    return code if code in (exitcodes.BAD_INPUT, exitcodes.PORT_ERROR) \
                        else exitcodes.JOB_FAILED
            with self._lock:
                if all(self._alive.get(n) for n in names):
                    return None
            time.sleep(0.05)
        self.out(f"epuck-hil run: nodes not up within {timeout:.0f} s")
        return exitcodes.JOB_FAILED

    def _port_detail(self) -> str:
        """The link node's ``port_error`` fault text, if it reached us (``: …``)."""
        with self._lock:
            details = [f.detail for f in self._faults if f.kind == "port_error"]
        return f": {details[-1]}" if details else ""

    def link_trouble(self) -> str | None:
        """Why the running link node must be stopped from outside, or None while it is healthy.

        Frozen: no heartbeat for :data:`HEARTBEAT_LOST_S`, or its liveliness token gone for as
        long while the process runs; wedged: the heartbeat's cycle counter standing still for
        :data:`PROGRESS_LOST_S`. A node on its way out (state ``closed``) is left alone.
        """
        node = self.nodes.get("link")
        if node is None or node.poll() is not None:
            return None
        now = time.monotonic()
        with self._lock:
            beat, state, cycles_at = self._heartbeat_at, self._heartbeat_state, self._cycles_at
            lost_at = self._lost_at.get("link")
        if state in ("closed", "lost"):
            return None
        if beat is not None and now - beat > HEARTBEAT_LOST_S:
            stopped = process_stopped(node.pid)
            if stopped or now - beat > HEARTBEAT_DEAD_S:
                return (f"sent no heartbeat for {now - beat:.1f} s"
                        + (" and is stopped" if stopped else "") + " (frozen)")
        if lost_at is not None and now - lost_at > HEARTBEAT_LOST_S:
            return f"lost its liveliness token {now - lost_at:.1f} s ago (frozen)"
        if beat is not None and now - cycles_at > PROGRESS_LOST_S:
            return f"made no progress for {now - cycles_at:.0f} s (wedged)"
        return None

    def _fail_link(self, why: str) -> int:
        """Kill a frozen or wedged link node, stop the robot from here, say so in one line."""
        node = self.nodes["link"]
        with contextlib.suppress(ProcessLookupError):
            node.process.kill()  # SIGKILL also ends a stopped (SIGSTOP) process
        with contextlib.suppress(subprocess.TimeoutExpired):
            node.process.wait(1.0)  # its exit releases the port's lock
        stop = self.emergency_stop(-signal.SIGKILL)
        line = f"the link node {why}: killed it; {stop}"
        self.out(f"epuck-hil run: {line}")
        if self._bus is not None:
            self._bus.publish_fault("link_frozen", line)
        return exitcodes.JOB_FAILED

    def _check_nodes(self, job_id: str | None) -> int | None:
        """One look at the nodes and the recorder: an exit code once the run must end."""
        with self._lock:
            record_error = self._record_error
        if record_error is not None:
            self.out(f"epuck-hil run: {record_error}; robot stopped")
            return exitcodes.JOB_FAILED
        trouble = self.link_trouble()
        if trouble is not None:
            return self._fail_link(trouble)
        for name, node in self.nodes.items():
            code = node.poll()
            if code is None:
                continue
            stop = self.emergency_stop(code) if name == "link" else ""
            if job_id is not None:
                # the other node may still publish the job's result (the learner says "lost"
                # once it sees the link give up): give it a moment
                result = self._await_result(job_id, 2.0 if name == "link" else 0.3)
                if result is not None and result.outcome == "reached":
                    return exitcodes.OK  # it finished just before the node exited
            when = "before the job finished" if job_id is not None else "; stopping"
            why = ("the link node stops the robot when the learner's liveliness token goes"
                   if name == "learner" else stop)
            detail = self._fault_detail(("link_lost",), prefix="; ")
            self.out(f"epuck-hil run: the {name} node {describe_exit(code, exited=True)} {when}"
                     + (f"; {why}" if why else "") + detail)
            return exitcodes.JOB_FAILED
        return None

    def _await_result(self, job_id: str, grace_s: float) -> ExecResult | None:
        deadline = time.monotonic() + grace_s
        while True:
            with self._lock:
                result = self._results.get(job_id)
            if result is not None or time.monotonic() >= deadline:
                return result
            time.sleep(0.05)

    def _wait_job(self, job_id: str) -> int:
        """Wait for the job's ``exec/result``, a node's failure, or a signal."""
        while True:
            code = self._check_nodes(job_id)
            if code is not None:
                return code
            if self.stop_requested.is_set():
                return exitcodes.INTERRUPTED
            with self._lock:
                result = self._results.get(job_id)
            if result is not None:
                return self._outcome_code(result)
            time.sleep(0.05)

    def _outcome_code(self, result: ExecResult) -> int:
        """0 when the robot reached the goal; else 1, with a line saying why."""
        if result.outcome == "reached":
            return exitcodes.OK
        why = f": {result.detail}" if result.detail else self._fault_detail(
            ("link_lost", "execution_failed", "learning_failed", "bad_job"), prefix=": ")
        self.out(f"epuck-hil run: the job failed (outcome {result.outcome}){why}")
        return exitcodes.JOB_FAILED

    def _fault_detail(self, kinds: Sequence[str], *, prefix: str) -> str:
        """The detail of the last fault of one of ``kinds`` (``prefix`` + text), or ``""``."""
        with self._lock:
            details = [f.detail for f in self._faults if f.kind in kinds]
        return f"{prefix}{details[-1]}" if details else ""

    def emergency_stop(self, link_code: int) -> str:
        """The link node died without stopping the robot: open the port ourselves and send ``S``
        (with the zero padding that completes a binary command cut short, repeated, no reply
        awaited: :func:`send_emergency_stop`).

        Only for a real device or a pty (``/dev/…``, ``socket://``…): an in-process
        ``epucksim://`` robot died with the link node's process. A link node that exited by
        itself (code ≥ 0) stopped the robot on its way out (or could not reach it). Returns what
        was done, for the supervisor's one line.
        """
        port = self.config.port
        if port.startswith("epucksim://"):
            return "the simulated robot ended with it"
        if link_code >= 0:
            return ""
        if self._estopped:
            return f"emergency stop already sent on {port}"
        self._estopped = True
        dialect = self._status.dialect if self._status is not None else None
        try:
            send_emergency_stop(port, dialect)
        except Exception as err:  # any failure: say so, the robot may still be driving
            return f"emergency stop FAILED, cannot write to {port}: {err}"
        if self._bus is not None:
            self._bus.publish_fault("emergency_stop", f"link node gone: S sent on {port}")
        return f"emergency stop sent on {port}"

    def _serve(self) -> int:
        while not self.stop_requested.is_set():
            code = self._check_nodes(None)
            if code is not None:
                return code
            time.sleep(0.05)
        with self._lock:
            record_error = self._record_error
        if record_error is not None:
            self.out(f"epuck-hil run: {record_error}; robot stopped")
            return exitcodes.JOB_FAILED
        return exitcodes.INTERRUPTED

    def run(self) -> int:
        """Run the daemon (job mode with demonstrations, serve mode without)."""
        import os

        c = self.config
        job = None
        if c.demos:
            job = build_job(c.demos, c.arena, mode=c.mode, seed=c.seed, scale=c.scale,
                            parameters=c.parameters, robot_radius_m=c.robot_radius_m)
        locator = None
        if c.zenoh_config:
            hub_config = config_from_file(c.zenoh_config)
            endpoint = add_loopback_listener(hub_config)
        else:
            locator = c.listen or (Endpoint.tcp().locator if job else DEFAULT_SERVE_ENDPOINT)
            endpoint = locator
            hub_config = Endpoint(locator).listen_config()
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            return self._run(job, hub_config, endpoint, locator, os.getpid())
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _run(self, job: Job | None, hub_config: Any, endpoint: str, locator: str | None,
             pid: int) -> int:
        c = self.config
        self.log_path = default_log_path(c.log_dir, c.robot)
        metadata: dict[str, Any] = {"port": c.port, "mode": c.mode, "seed": c.seed,
                                    "command": "run"}
        if job is not None:
            metadata.update(job=job.request.job, demonstrations=c.demos,
                            parameters=job.request.parameters, scale=job.request.scale)
        split = c.log_split_s if c.log_split_s and c.log_split_s > 0 else None
        try:
            recorder = Recorder(self.log_path, c.robot, metadata, split_jobs=job is None,
                                max_file_s=split, on_rotate=self.on_rotate,
                                on_error=self._on_record_error,
                                path_factory=lambda: default_log_path(c.log_dir, c.robot))
        except RecorderError as err:
            self.out(f"epuck-hil run: {err}")
            return exitcodes.JOB_FAILED
        credentials = None
        try:
            if locator is not None:
                # the hub takes only sessions that show this secret: its own nodes, and teach
                # or replay of the same user (they read the file); nobody else on the machine
                credentials = Credentials.create(locator)
                if c.foxglove is not None:  # the viewer's own link, control-rate keys thinned
                    from epuck_hil.viz.viewer import watcher_link

                    self._watcher = watcher_link(locator)
                hub_config = Endpoint(locator).listen_config(credentials, self._watcher)
            bus = Bus.open(hub_config, c.robot, source="supervisor",
                           user_config=c.zenoh_config is not None)
        except BaseException:
            with contextlib.suppress(RecorderError):
                recorder.close()
            if credentials is not None:
                credentials.remove()
            raise
        if credentials is not None and not c.quiet:
            self.out(f"epuck-hil run: bus credentials in {credentials.path} (0600; teach and "
                     "replay read them)")
        try:
            return self._serve_with(job, bus, recorder, endpoint, pid)
        finally:
            if credentials is not None:
                credentials.remove()

    def _serve_with(self, job: Job | None, bus: Bus, recorder: Recorder, endpoint: str,
                    pid: int) -> int:
        c = self.config
        self._bus = bus
        self.log_paths = [recorder.path]
        self.log_count = 1
        code = exitcodes.JOB_FAILED
        try:
            recorder.attach(bus)
            if job is not None:
                first = job.demos[0].points[:, :2]
                if len(first) > MAX_JOB_POINTS:  # the scene needs no more than the bus gets
                    first = resample_arc_length(first, MAX_JOB_POINTS)
                recorder.set_demonstration(first.tolist(), scale=job.request.scale)
            self.attach(bus)
            link_argv, learner_argv = self._node_argv(endpoint, pid)
            self.nodes["link"] = NodeProcess("link", link_argv)
            self.nodes["learner"] = NodeProcess("learner", learner_argv)
            if c.foxglove is not None:
                from epuck_hil.viz.viewer import viewer_argv

                self.viewer = NodeProcess("viewer", viewer_argv(
                    endpoint, c.robot, c.foxglove, pid,
                    via=self._watcher.locator if self._watcher is not None else None))
                if not c.quiet:
                    self.out(f"epuck-hil run: Foxglove viewer on ws://{c.foxglove} "
                             "(layout: docs/foxglove-layout.json)")
            if not c.quiet:
                self.out(f"epuck-hil run: recording to {self.log_path}")
                if job is None:
                    self.out(f"epuck-hil run: serving jobs on {endpoint or c.zenoh_config} "
                             "(epuck-hil teach --demo …); Ctrl-C to stop")
            started = self._wait_alive(["link", "learner"], c.startup_timeout_s)
            if started is not None:
                code = started
            elif job is None:
                code = self._serve()
            else:
                time.sleep(0.3)  # let the learner's subscription settle on the hub
                bus.publish("job/request", job.request)
                code = self._wait_job(job.request.job)
        finally:
            code = self._shutdown(bus, recorder, code, job)
        return code

    def _shutdown(self, bus: Bus, recorder: Recorder, code: int, job: Job | None) -> int:
        # learner first (no more commands), then the link, which stops the robot on its way out
        exit_codes = {}
        with self._lock:
            finished = job is not None and job.request.job in self._results
        try:
            for name in ("learner", "link"):
                node = self.nodes.get(name)
                if node is not None:
                    # a --once learner that published its result is on its way out: let it
                    # finish (a SIGTERM during interpreter shutdown would kill it)
                    grace = 5.0 if name == "learner" and finished else 0.0
                    exit_codes[name] = node.stop(grace=grace)
            if self.viewer is not None:
                exit_codes["viewer"] = self.viewer.stop()
            if exit_codes.get("link") == exitcodes.PORT_ERROR and code != exitcodes.INTERRUPTED:
                code = exitcodes.PORT_ERROR
            time.sleep(0.3)  # the last messages of the nodes reach the recorder
            if job is not None:
                self._flush_learned(job.request.job)
            reports = {name: node.report for name, node in self.nodes.items()}
            with self._lock:
                result = self._results.get(job.request.job) if job else None
                learned = self._learned.get(job.request.job) if job else None
                driven_m = self._driven_m.get(job.request.job, 0.0) if job else 0.0
                faults = self._fault_count
                record_error = self._record_error
            self.summary = {
                "exit_code": code,
                "log": str(self.log_path),
                "logs": [str(p) for p in self.log_paths],  # the newest MAX_KEPT of log_count
                "log_count": self.log_count,
                "learned_fitness": learned.fitness if learned else None,
                "executed_fitness": result.fitness if result else None,
                "final_error_m": result.final_error_m if result else None,
                "outcome": result.outcome if result else None,
                "node_exit_codes": exit_codes,
                "node_reports": reports,
                "faults": faults,
                "recorded": dict(recorder.counts),
            }
            try:
                recorder.add_metadata({"summary": self.summary})
                recorder.close()
            except RecorderError as err:
                if record_error is None:
                    self.out(f"epuck-hil run: {err}")
                record_error = str(err)
        finally:
            bus.close()  # always: the Zenoh threads would keep the process alive
        if record_error is not None:
            code = exitcodes.JOB_FAILED
        if self.signal_received is not None and record_error is None:
            code = exitcodes.INTERRUPTED
        self.summary["exit_code"] = code
        if record_error is None:
            self.results(f"epuck-hil run: log written to {self.log_path}")
        if learned is not None:
            self.results(f"epuck-hil run: learned fitness {learned.fitness:.3f}")
        if result is not None:
            self.results("epuck-hil run: " + describe_result(result, driven_m))
        return code


def path_length_m(points: Sequence[Sequence[float]]) -> float:
    """Length of a polyline (metres for an executed path)."""
    return float(sum(math.dist(a[:2], b[:2]) for a, b in itertools.pairwise(points)))


def describe_generation(msg: Generation) -> str:
    """The progress line of one generation: the fitness of the path returned so far, and why
    the generation's fittest path is not that one when it is not."""
    best = "none yet" if msg.best is None else f"{msg.best:.3f}"
    note = f" ({msg.excluded}: not returned)" if msg.excluded else ""
    return (f"generation {msg.generation:3d}: best {best}{note}  selected "
            f"{msg.mean_selected:.3f}  population {msg.mean_population:.3f}  area "
            f"{msg.area_fraction:.1%}  {msg.elapsed_ms:.0f} ms")


def describe_result(result: ExecResult, driven_m: float | None = None) -> str:
    """One line of what a job's execution did: the figures when it reached the goal, else the
    outcome, its reason and what was driven (no made-up numbers)."""
    if result.fitness is not None and result.final_error_m is not None:
        return (f"executed fitness {result.fitness:.3f}, final error "
                f"{result.final_error_m * 1000:.1f} mm, outcome {result.outcome}")
    if driven_m is None:
        driven_m = path_length_m(result.executed_path)
    driven = (f"drove {driven_m:.2f} m in {result.duration_s:.1f} s" if driven_m > 0
              else f"nothing driven ({result.duration_s:.1f} s)")
    reason = f" ({result.detail})" if result.detail else ""
    return f"outcome {result.outcome}{reason}: {driven}"




def describe_exit(code: int, *, exited: bool = False) -> str:
    """How a process ended: ``killed by SIGKILL`` for a signal death, else ``exit code N``
    (``was killed by …`` / ``exited with code N`` with ``exited``)."""
    if code < 0:
        with contextlib.suppress(ValueError):
            name = signal.Signals(-code).name
            return f"was killed by {name}" if exited else f"killed by {name}"
    return f"exited with code {code}" if exited else f"exit code {code}"
