"""The supervisor of ``epuck-hil run``: bus hub, recorder, the two node processes, signals.

It opens the one loopback hub session, records ``epuck/<robot>/**`` to one MCAP file, starts the
link node and the learner node as their own processes (``subprocess``, never fork), submits the job
(job mode) or serves jobs until stopped (serve mode), forwards SIGINT/SIGTERM (the link node stops
the robot), finishes the log and returns the job's exit code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.bus import Bus, Endpoint, add_loopback_listener, config_from_file
from epuck_hil.learner_node import MAX_JOB_POINTS, demo_spec
from epuck_hil.messages import ExecResult, Fault, Generation, JobRequest, LearnerResult, LinkStatus
from epuck_hil.recorder import Recorder, default_log_path
from learner.arena import Arena, arena_from_dict
from learner.demos import BUILTIN_DEMOS, Demonstration, resample_arc_length, resolve_demonstration
from learner.errors import ArenaFormatError
from learner.params import LearnerParameters

log = logging.getLogger(__name__)

DEFAULT_SERVE_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a serving daemon listens unless ``--listen`` says otherwise (``teach`` connects here)."""

BUILTIN_SCALE_M = 0.05
"""Metres per unit for the built-in patterns (the sine is 31 cm long on the floor)."""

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
    parameters: dict[str, Any] = field(default_factory=dict)
    rate_hz: float = 20.0
    command_timeout_s: float = 0.5
    max_speed: int | None = None
    reconnect_budget_s: float = 20.0
    listen: str | None = None
    zenoh_config: str | None = None
    startup_timeout_s: float = 30.0
    log_split_s: float | None = LOG_SPLIT_S
    quiet: bool = False


@dataclass
class Job:
    """A validated job ready to submit."""

    request: JobRequest
    demos: list[Demonstration]
    arena: Arena | None


def build_job(
    demos: Sequence[str],
    arena_path: str | None,
    *,
    mode: str,
    seed: int,
    scale: float | None,
    parameters: dict[str, Any],
) -> Job:
    """Load and validate demonstrations, arena and parameters into a :class:`JobRequest`.

    Raises the learner's input errors (exit code 2) before anything is started.
    """
    loaded = [resolve_demonstration(d) for d in demos]
    builtin = [d in BUILTIN_DEMOS and not Path(d).exists() for d in demos]
    arena_doc: dict[str, Any] | None = None
    arena: Arena | None = None
    if arena_path is not None:
        path = Path(arena_path)
        try:
            arena_doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ArenaFormatError(f"{path}: no such file") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ArenaFormatError(f"{path.name}: cannot read arena ({err})") from err
        arena = arena_from_dict(arena_doc, path.name)
        for demo in loaded:
            arena.validate_endpoints(demo.start, demo.goal)
    params = LearnerParameters.from_dict({**parameters, "mode": mode})
    if scale is None:
        scale = BUILTIN_SCALE_M
    request = JobRequest(
        job=uuid.uuid4().hex[:12],
        demonstrations=[demo_spec(d, b) for d, b in zip(loaded, builtin, strict=True)],
        arena=arena_doc,
        parameters={k: v for k, v in params.to_dict().items() if k != "mode"},
        scale=float(scale),
        seed=int(seed),
        mode=mode,
    )
    return Job(request, loaded, arena)


class NodeProcess:
    """One node started as ``python -m epuck_hil <node> …``; its last stdout line is its report."""

    def __init__(self, name: str, argv: list[str]) -> None:
        self.name = name
        self.argv = argv
        # own session: a Ctrl-C on the terminal reaches the supervisor only, which forwards it
        self.process = subprocess.Popen(
            [sys.executable, "-m", "epuck_hil", *argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            start_new_session=True,
        )
        self.report: dict[str, Any] | None = None
        self._reader = threading.Thread(target=self._read_reports, daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        """The node's process id."""
        return self.process.pid

    def _read_reports(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            with contextlib.suppress(ValueError):
                self.report = json.loads(line)

    def poll(self) -> int | None:
        """The exit code, or None while running."""
        return self.process.poll()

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
    """Runs one ``epuck-hil run``; :meth:`run` returns the process exit code."""

    def __init__(self, config: RunConfig, *, out: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.out = out or _to_stderr
        self.stop_requested = threading.Event()
        self.signal_received: int | None = None
        self._lock = threading.Lock()
        self._alive: dict[str, bool] = {}
        # bounded: a serve-mode daemon sees any number of jobs and faults
        self._results: OrderedDict[str, ExecResult] = OrderedDict()
        self._learned: OrderedDict[str, LearnerResult] = OrderedDict()
        self._status: LinkStatus | None = None
        self._faults: deque[Fault] = deque(maxlen=MAX_KEPT)
        self._fault_count = 0
        self.log_path: Path | None = None
        # the newest MAX_KEPT files only (serve mode writes one per job); log_count counts all
        self.log_paths: list[Path] = []
        self.log_count = 0
        self.nodes: dict[str, NodeProcess] = {}
        self.summary: dict[str, Any] = {}
        self._estopped = False
        self._bus: Bus | None = None

    # -------------------------------------------------------------------------- bus handlers

    def _on_liveliness(self, name: str, alive: bool) -> None:
        with self._lock:
            self._alive[name] = alive

    def _on_exec(self, msg: ExecResult) -> None:
        with self._lock:  # the outcome and figures only: a serve-mode daemon sees many jobs
            _keep(self._results, msg.job, dataclasses.replace(msg, executed_path=[]))

    def _on_learned(self, msg: LearnerResult) -> None:
        with self._lock:  # the fitness is all we use: neither the path nor the parameters
            _keep(self._learned, msg.job, dataclasses.replace(msg, path=[], parameters={}))
        if not self.config.quiet:
            self.out(f"learned: fitness {msg.fitness:.3f} after {msg.generations} generations")

    def _on_generation(self, msg: Generation) -> None:
        if not self.config.quiet:
            self.out(f"generation {msg.generation:3d}: best {msg.best:.3f}  selected "
                     f"{msg.mean_selected:.3f}  population {msg.mean_population:.3f}  area "
                     f"{msg.area_fraction:.1%}  {msg.elapsed_ms:.0f} ms")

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
            finished = bool(self._results) and self.config.demos != []
        # a job-mode learner leaves once its job is done: the link stopping the robot then is
        # the safety rule doing its job, not news (it is still in the log)
        if finished and msg.kind == "learner_lost":
            return
        if not self.config.quiet:
            self.out(f"fault from {msg.source}: {msg.kind}: {msg.detail}")

    def _on_rotate(self, old: Path, new: Path) -> None:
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
        learner = ["learner", *common]
        if c.demos:
            learner.append("--once")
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
                                 f"{_describe_exit(code, exited=True)} during start-up")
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

    def _wait_job(self, job_id: str) -> int:
        """Wait for the job's ``exec/result``, a node's death, or a signal."""
        while True:
            if self.stop_requested.is_set():
                return exitcodes.INTERRUPTED
            with self._lock:
                result = self._results.get(job_id)
            if result is not None:
                return self._outcome_code(result)
            for name, node in self.nodes.items():
                code = node.poll()
                if code is not None:
                    if name == "link":
                        self.emergency_stop(code)
                    # the other node may still publish the job's result (the learner says
                    # "lost" once it sees the link give up): give it a moment
                    grace = time.monotonic() + (2.0 if name == "link" else 0.3)
                    while result is None and time.monotonic() < grace:
                        time.sleep(0.05)
                        with self._lock:
                            result = self._results.get(job_id)
                    if result is not None and result.outcome == "reached":
                        return exitcodes.OK  # it finished just before the node exited
                    self.out(f"epuck-hil run: the {name} node died "
                             f"({_describe_exit(code)}) before the job finished"
                             + (" (the link node stops the robot when the learner's "
                                "liveliness token goes)" if name == "learner" else "")
                             + self._fault_detail(("link_lost",), prefix="; "))
                    return exitcodes.JOB_FAILED
            time.sleep(0.05)

    def _outcome_code(self, result: ExecResult) -> int:
        """0 when the robot reached the goal; else 1, with a line saying why."""
        if result.outcome == "reached":
            return exitcodes.OK
        why = self._fault_detail(("link_lost", "execution_failed", "learning_failed", "bad_job"),
                                 prefix=": ")
        self.out(f"epuck-hil run: the job failed (outcome {result.outcome}){why}")
        return exitcodes.JOB_FAILED

    def _fault_detail(self, kinds: Sequence[str], *, prefix: str) -> str:
        """The detail of the last fault of one of ``kinds`` (``prefix`` + text), or ``""``."""
        with self._lock:
            details = [f.detail for f in self._faults if f.kind in kinds]
        return f"{prefix}{details[-1]}" if details else ""

    def emergency_stop(self, link_code: int) -> bool:
        """The link node died without stopping the robot: open the port ourselves and send ``S``.

        Only for a real device or a pty (``/dev/…``, ``socket://``…): an in-process
        ``epucksim://`` robot died with the link node's process. A link node that exited by
        itself (code ≥ 0) stopped the robot on its way out (or could not reach it). The link
        speaks binary as well as ASCII, and may have died half-way through a binary packet:
        :func:`firmware_protocol.send_emergency_stop` writes zero bytes that complete any such
        packet, then ``\\rS\\r``, three times. Returns True if the bytes were written.
        """
        port = self.config.port
        if link_code >= 0 or port.startswith("epucksim://") or self._estopped:
            return False
        self._estopped = True
        from firmware_protocol import send_emergency_stop

        dialect = self._status.dialect if self._status is not None else None
        try:
            send_emergency_stop(port, dialect)
        except Exception as err:  # any failure: say so, the robot may still be driving
            self.out(f"epuck-hil run: the link node {_describe_exit(link_code, exited=True)}; "
                     f"emergency stop on {port} failed: {err}")
            return False
        self.out(f"epuck-hil run: the link node {_describe_exit(link_code, exited=True)}; "
                 f"emergency stop sent on {port}")
        if self._bus is not None:
            self._bus.publish_fault("emergency_stop", f"link node died: S sent on {port}")
        return True

    def _serve(self) -> int:
        while not self.stop_requested.is_set():
            for name, node in self.nodes.items():
                code = node.poll()
                if code is not None:
                    if name == "link":
                        self.emergency_stop(code)
                    self.out(f"epuck-hil run: the {name} node exited "
                             f"({_describe_exit(code)}); stopping"
                             + self._fault_detail(("link_lost",), prefix=": "))
                    return exitcodes.JOB_FAILED
            time.sleep(0.1)
        return exitcodes.INTERRUPTED

    def run(self) -> int:
        """Run the daemon (job mode with demonstrations, serve mode without)."""
        import os

        c = self.config
        job = None
        if c.demos:
            job = build_job(c.demos, c.arena, mode=c.mode, seed=c.seed, scale=c.scale,
                            parameters=c.parameters)
        if c.zenoh_config:
            hub_config = config_from_file(c.zenoh_config)
            endpoint = add_loopback_listener(hub_config)
        else:
            locator = c.listen or (Endpoint.tcp().locator if job else DEFAULT_SERVE_ENDPOINT)
            endpoint = locator
            hub_config = Endpoint(locator).listen_config()
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self.log_path = default_log_path(c.log_dir, c.robot)
        bus = Bus.open(hub_config, c.robot, source="supervisor",
                       user_config=c.zenoh_config is not None)
        self._bus = bus
        metadata: dict[str, Any] = {"port": c.port, "mode": c.mode, "seed": c.seed,
                                    "command": "run"}
        if job is not None:
            metadata.update(job=job.request.job, demonstrations=c.demos,
                            parameters=job.request.parameters, scale=job.request.scale)
        split = c.log_split_s if c.log_split_s and c.log_split_s > 0 else None
        recorder = Recorder(self.log_path, c.robot, metadata, split_jobs=job is None,
                            max_file_s=split, on_rotate=self._on_rotate,
                            path_factory=lambda: default_log_path(c.log_dir, c.robot))
        self.log_paths = [self.log_path]
        self.log_count = 1
        code = exitcodes.JOB_FAILED
        try:
            recorder.attach(bus)
            if job is not None:
                first = job.demos[0].points[:, :2]
                if len(first) > MAX_JOB_POINTS:  # the scene needs no more than the bus gets
                    first = resample_arc_length(first, MAX_JOB_POINTS)
                recorder.set_demonstration(first.tolist(), scale=job.request.scale)
            bus.subscribe_typed("exec/result", self._on_exec)
            bus.subscribe_typed("learner/result", self._on_learned)
            bus.subscribe_typed("learner/generation", self._on_generation)
            bus.subscribe_typed("link/status", self._on_status)
            bus.subscribe_typed("fault", self._on_fault)
            bus.watch_liveliness_all(self._on_liveliness)
            link_argv, learner_argv = self._node_argv(endpoint, os.getpid())
            self.nodes["link"] = NodeProcess("link", link_argv)
            self.nodes["learner"] = NodeProcess("learner", learner_argv)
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
            for s, handler in previous.items():
                signal.signal(s, handler)
        return code

    def _shutdown(self, bus: Bus, recorder: Recorder, code: int, job: Job | None) -> int:
        # learner first (no more commands), then the link, which stops the robot on its way out
        exit_codes = {}
        with self._lock:
            finished = job is not None and job.request.job in self._results
        for name in ("learner", "link"):
            node = self.nodes.get(name)
            if node is not None:
                # a --once learner that published its result is on its way out: let it finish
                # (a SIGTERM during interpreter shutdown would kill it with the default action)
                grace = 5.0 if name == "learner" and finished else 0.0
                exit_codes[name] = node.stop(grace=grace)
        if exit_codes.get("link") == exitcodes.PORT_ERROR and code != exitcodes.INTERRUPTED:
            code = exitcodes.PORT_ERROR
        time.sleep(0.3)  # the last messages of the nodes reach the recorder
        reports = {name: node.report for name, node in self.nodes.items()}
        with self._lock:
            result = self._results.get(job.request.job) if job else None
            learned = self._learned.get(job.request.job) if job else None
            faults = self._fault_count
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
        recorder.add_metadata({"summary": self.summary})
        recorder.close()
        bus.close()
        if self.signal_received is not None:
            code = exitcodes.INTERRUPTED
            self.summary["exit_code"] = code
        self.out(f"epuck-hil run: log written to {self.log_path}")
        if learned is not None:
            self.out(f"epuck-hil run: learned fitness {learned.fitness:.3f}")
        if result is not None:
            self.out(f"epuck-hil run: executed fitness {result.fitness:.3f}, final error "
                     f"{result.final_error_m * 1000:.1f} mm, outcome {result.outcome}")
        return code


def _to_stderr(text: str) -> None:
    """Progress and outcome lines go to stderr (stdout stays free for machine output)."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _describe_exit(code: int, *, exited: bool = False) -> str:
    """``killed by SIGKILL`` for a signal death, else ``exit code N`` (``exited with code N``)."""
    if code < 0:
        with contextlib.suppress(ValueError):
            name = signal.Signals(-code).name
            return f"was killed by {name}" if exited else f"killed by {name}"
    return f"exited with code {code}" if exited else f"exit code {code}"
