"""``epuck-hil fleet``: many robots on one Zenoh network, from one fleet file
(:mod:`epuck_hil.fleet_file`; Zenoh access control from its drivers).

:class:`Fleet` runs it: one hub in its own process (so the robots' work never starves it), one
``epuck-hil link`` per robot (under its local watchdog, which stops the robot and restarts the
node when it dies or freezes), one ``epuck-hil learner`` per robot and one ``epuck-hil record``
for the whole network. SIGINT/SIGTERM stop everything (learners first, then the links, which stop
their robots, then the recorder, which finishes every log, then the hub). SIGHUP re-reads the
file: robots added are started, removed ones stopped, changed ones restarted, the others left
alone; a file that became invalid changes nothing. Every child is started through
:func:`child_main`, which ties it to the fleet's life (``PR_SET_PDEATHSIG``): a fleet killed with
SIGKILL still takes its nodes with it, and each link stops its robot on the way out.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import hashlib
import json
import os
import queue
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from epuck_hil.fleet_file import FleetFileError, FleetSpec, RobotSpec, diff_fleets, load_fleet
from epuck_hil.nodes.common import to_stderr, to_stdout

if TYPE_CHECKING:
    from epuck_hil.nodes.supervisor import NodeProcess

HUB_START_S = 30.0
"""How long the hub may take to listen before the fleet gives up (exit 3)."""

FIRST_BACKOFF_S = 0.5
MAX_BACKOFF_S = 10.0
"""A dead learner (or a link watchdog that ended) is restarted after a back-off doubling from
:data:`FIRST_BACKOFF_S` up to :data:`MAX_BACKOFF_S` (back to the first after a good run)."""

GOOD_RUN_S = 40.0
"""A node that ran this long before it died starts over at :data:`FIRST_BACKOFF_S`."""


# ---------------------------------------------------------------------------- access control


def access_control_section(spec: FleetSpec, internal: Sequence[str] = ()) -> dict[str, Any] | None:
    """The hub's Zenoh ``access_control`` section for the file's drivers (None without drivers).

    ``internal`` are the fleet's own subjects (the loopback user of its nodes), allowed every
    robot. Built by :func:`epuck_hil.acl.access_control`.
    """
    if not spec.drivers:
        return None
    from epuck_hil import acl

    drivers: dict[str, list[str]] = spec.drivers_by_subject()
    for subject in internal:  # robots added by a reload included
        drivers[subject] = [acl.ALL_ROBOTS]
    section: dict[str, Any] = acl.access_control(drivers, subject=spec.drivers[0].kind)
    return section


def _merged_dictionary(config: Any, credentials: Any) -> Path | None:
    """With a user's hub config that authenticates users (``transport/auth/usrpwd``), the
    dictionary the hub reads: the user's lines plus the fleet's own user (0600, next to the
    fleet's credentials), so the fleet's nodes join on loopback under their own name."""
    try:
        named = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    except Exception:  # never set
        return None
    if not isinstance(named, str) or not named:
        return None
    try:
        lines = Path(named).read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise FleetFileError(f"bus.zenoh_config: cannot read its usrpwd dictionary {named}: "
                             f"{err.strerror or err}") from None
    own = f"{credentials.user}:"
    lines = [line for line in lines if not line.startswith(own)]
    merged = Path(credentials.path).with_suffix(".hub-dictionary")
    fd = os.open(merged, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write("\n".join([*lines, f"{credentials.user}:{credentials.password}"]) + "\n")
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(merged)))
    return merged


def hub_config(spec: FleetSpec) -> tuple[Any, str, Any, list[Path]]:
    """The hub's Zenoh config, the loopback locator the fleet's own nodes join it on, the fleet's
    credentials for it (written here, 0600, found by ``teach`` and the nodes; None when the
    user's config authenticates nobody) and extra files to remove on exit.

    Loopback: listens on ``bus.listen``, admitting only sessions with the credentials. Zenoh
    config: the user's file plus a loopback listener for the fleet's nodes (the user's usrpwd
    dictionary gains the fleet's own user). The drivers' access control is applied, the
    fleet's own user allowed every robot.
    """
    from epuck_hil.bus import (
        BUS_USER,
        Credentials,
        Endpoint,
        add_loopback_listener,
        config_from_file,
    )

    section = access_control_section(spec, [BUS_USER])  # before any file is written
    extra: list[Path] = []
    credentials: Credentials | None
    if spec.bus.zenoh_config is not None:
        config = config_from_file(spec.bus.zenoh_config)
        locator = add_loopback_listener(config)
        credentials = Credentials.create(locator)
        try:
            merged = _merged_dictionary(config, credentials)
        except BaseException:
            credentials.remove()
            raise
        if merged is None:  # nobody is authenticated: the nodes join without credentials
            credentials.remove()
            credentials = None
        else:
            extra.append(merged)
    else:
        locator = spec.bus.listen
        credentials = Credentials.create(locator)
        config = Endpoint(locator).listen_config(credentials)
    if section is not None:
        from epuck_hil import acl

        config = acl.apply_access_control(config, section)
    return config, locator, credentials, extra


def run_hub(path: str) -> int:
    """The hub process: open the hub session of the fleet file ``path`` with fresh credentials,
    say where it listens (one JSON line on stdout), and hold it until SIGTERM/SIGINT."""
    from epuck_hil import exitcodes
    from epuck_hil.acl import AccessControlError
    from epuck_hil.bus import BusError, open_session
    from epuck_hil.commands._common import stop_on_signals

    stop = stop_on_signals()
    credentials: Any = None
    extra: list[Path] = []
    try:
        spec = load_fleet(path)
        config, locator, credentials, extra = hub_config(spec)
        session = open_session(config, user_config=spec.bus.zenoh_config is not None)
    except (FleetFileError, BusError, AccessControlError) as err:
        to_stderr(f"epuck-hil fleet: the hub cannot start: {err}")
        if credentials is not None:
            credentials.remove()
        return exitcodes.PORT_ERROR
    try:
        to_stdout(json.dumps({"listening": locator}))
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
        if credentials is not None:
            credentials.remove()
        for file in extra:
            with contextlib.suppress(OSError):
                file.unlink()
    return exitcodes.OK


# ------------------------------------------------------------------------------- child launch

PR_SET_PDEATHSIG = 1

LEARNER_NICE = 5
"""Learners run this much nicer than the fleet's other processes. Learning is CPU-bound
(several robots learning at once fill every core); the hub routes every message, the links
carry the safety rules and the step-counter rate, the recorder must keep up with both: they
win the CPU whenever they need it, and the learners use what is left. Lowering a priority
needs no privilege; the hub and the links keep the fleet's own."""


def child_main(argv: Sequence[str]) -> int:
    """Entry of every fleet child: ``PARENT_PID hub FILE`` or ``PARENT_PID COMMAND ARGS…``.

    The child gets SIGTERM when the fleet process dies (``PR_SET_PDEATHSIG``; an ``epuck-hil
    link`` watchdog passes it to its node, which stops the robot), then runs the hub or the
    ``epuck-hil`` command (a learner :data:`LEARNER_NICE` nicer).
    """
    parent = int(argv[0])
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent:
        return 0  # the fleet died before the signal was armed
    rest = list(argv[1:])
    if rest[:1] == ["hub"]:
        return run_hub(rest[1])
    if rest[:1] == ["learner"]:
        with contextlib.suppress(OSError):
            os.nice(LEARNER_NICE)
    from epuck_hil.cli import main

    return main(rest)


def child_launcher(parent_pid: int) -> list[str]:
    """The argv prefix that starts a fleet child tied to ``parent_pid``."""
    return [sys.executable, "-m", "epuck_hil.fleet", str(parent_pid)]


# ---------------------------------------------------------------------------- pid file, reload


def pid_file(fleet_file: str | os.PathLike[str]) -> Path:
    """Where the fleet running from ``fleet_file`` keeps its pid (in the private runtime dir)."""
    from epuck_hil.bus import runtime_dir

    digest = hashlib.sha256(str(Path(fleet_file).resolve()).encode()).hexdigest()[:16]
    return runtime_dir() / f"fleet-{digest}.pid"


def running_fleet(fleet_file: str | os.PathLike[str]) -> int | None:
    """The pid of the live fleet started from ``fleet_file``, or None."""
    try:
        doc = json.loads(pid_file(fleet_file).read_text(encoding="utf-8"))
        pid = int(doc["pid"])
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return pid if b"fleet" in cmdline else None


def signal_reload(fleet_file: str | os.PathLike[str]) -> int | None:
    """Send SIGHUP to the fleet running from ``fleet_file``; its pid, or None if none runs."""
    pid = running_fleet(fleet_file)
    if pid is not None:
        os.kill(pid, signal.SIGHUP)
    return pid


# ------------------------------------------------------------------------------------ running


@dataclass
class _Robot:
    """One robot's nodes and their restart state."""

    spec: RobotSpec
    link: NodeProcess | None = None
    learner: NodeProcess | None = None
    due: dict[str, float] = field(default_factory=dict)
    """Node name → monotonic time of its restart."""
    backoff: dict[str, float] = field(default_factory=dict)
    started: dict[str, float] = field(default_factory=dict)
    refused: str | None = None
    """Why the robot is kept stopped until the file changes it (a dialect that does not match)."""
    link_up: bool | None = None
    """The link node's liveliness: None until first seen."""
    link_state: str | None = None


class Fleet:
    """Runs a fleet file; :meth:`run` returns the exit code (0 on SIGTERM, 130 on SIGINT)."""

    def __init__(self, spec: FleetSpec, *, log_dir: str | None = None,
                 out: Callable[[str], None] | None = None,
                 results: Callable[[str], None] | None = None) -> None:
        self.spec = spec
        self.log_dir = log_dir or spec.log_dir
        self.out = out or to_stderr
        self.results = results or to_stdout
        self.robots: dict[str, _Robot] = {}
        self.hub: NodeProcess | None = None
        self.recorder: NodeProcess | None = None
        self.endpoint = ""
        self.stopping = False
        self._signal: int | None = None
        self._reload = False
        self._events: queue.SimpleQueue[tuple[str, str, Any]] = queue.SimpleQueue()
        self._session: Any = None
        self._pid = os.getpid()

    # ------------------------------------------------------------------------------ signals

    def _on_signal(self, signum: int, frame: Any) -> None:
        if signum == signal.SIGHUP:
            self._reload = True
        else:
            self._signal = signum

    def _say(self, text: str) -> None:
        self.out(f"epuck-hil fleet: {text}")

    # ------------------------------------------------------------------------------ children

    def _spawn(self, name: str, argv: list[str]) -> NodeProcess:
        from epuck_hil.nodes.supervisor import NodeProcess

        return NodeProcess(name, argv, launcher=child_launcher(self._pid))

    def _start_node(self, robot: _Robot, node: str) -> None:
        spec = robot.spec
        robot.due.pop(node, None)
        robot.started[node] = time.monotonic()
        if node == "link":
            robot.link = self._spawn(f"{spec.name} link", spec.link_argv(self.endpoint))
        else:
            robot.learner = self._spawn(f"{spec.name} learner",
                                        spec.learner_argv(self.endpoint, self._pid))

    def _start_robot(self, spec: RobotSpec) -> None:
        robot = _Robot(spec)
        self.robots[spec.name] = robot
        self._start_node(robot, "link")
        self._start_node(robot, "learner")
        self._say(f"{spec.name}: started on {spec.port}")

    def _stop_robot(self, robot: _Robot, why: str) -> None:
        """Learner first (no more commands), then the link, which stops the robot."""
        robot.due.clear()
        for node in (robot.learner, robot.link):
            if node is not None:
                node.stop(timeout=10.0)
        robot.learner = robot.link = None
        robot.link_up = None
        self._say(f"{robot.spec.name}: stopped ({why})")

    def _check_robot(self, robot: _Robot, now: float) -> None:
        from epuck_hil.nodes.supervisor import describe_exit

        for name in ("learner", "link"):
            node = getattr(robot, name)
            if node is None:
                if name in robot.due and now >= robot.due[name]:
                    self._start_node(robot, name)
                continue
            code = node.poll()
            if code is None:
                continue
            setattr(robot, name, None)
            ran = now - robot.started.get(name, now)
            backoff = FIRST_BACKOFF_S if ran > GOOD_RUN_S else robot.backoff.get(
                name, FIRST_BACKOFF_S)
            robot.backoff[name] = min(MAX_BACKOFF_S, backoff * 2)
            robot.due[name] = now + backoff
            what = "learner node" if name == "learner" else "link node's watchdog"
            self._say(f"{robot.spec.name}: the {what} {describe_exit(code, exited=True)}; "
                      f"restarting it in {backoff:g} s")

    # ------------------------------------------------------------------------------ the bus

    def _open_monitor(self) -> None:
        """A client session on the hub that follows every robot's link (liveliness, status)."""
        import zenoh

        from epuck_hil.bus import Endpoint, open_session

        self._session = open_session(Endpoint(self.endpoint).client_config())

        def on_alive(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr).split("/")
            if len(parts) == 4 and parts[3] == "link":
                self._events.put(("alive", parts[1], sample.kind == zenoh.SampleKind.PUT))

        def on_status(sample: zenoh.Sample) -> None:
            from epuck_hil.messages import LinkStatus, MessageError, decode

            parts = str(sample.key_expr).split("/")
            with contextlib.suppress(MessageError, ValueError):
                self._events.put(("status", parts[1],
                                  decode(LinkStatus, sample.payload.to_bytes())))

        self._session.liveliness().declare_subscriber("epuck/*/alive/*", on_alive, history=True)
        self._session.declare_subscriber("epuck/*/link/status", on_status)

    def _handle_events(self) -> None:
        while True:
            try:
                kind, name, value = self._events.get_nowait()
            except queue.Empty:
                return
            robot = self.robots.get(name)
            if robot is None or self.stopping or robot.link is None:
                continue
            if kind == "alive":
                if not value and robot.link_up:
                    self._say(f"{name}: the link node is gone; its watchdog stops the robot and "
                              "restarts it")
                elif value and robot.link_up is False:
                    self._say(f"{name}: the link node is back")
                robot.link_up = bool(value)
            else:
                self._on_status(robot, value)

    def _on_status(self, robot: _Robot, status: Any) -> None:
        spec = robot.spec
        if status.state != robot.link_state:
            robot.link_state = status.state
            self._say(f"{spec.name}: link {status.state} ({status.port}, "
                      f"{status.dialect or '?'}, {status.firmware or '?'})")
        if spec.dialect and status.dialect and status.dialect != spec.dialect:
            robot.refused = (f"{spec.port} answers as an {status.dialect}, the file says "
                             f"{spec.dialect}")
            self._stop_robot(robot, f"{robot.refused}; fix the file and reload")

    # ------------------------------------------------------------------------------ reload

    def reload(self) -> None:
        """Re-read the file: start added robots, stop removed ones, restart changed ones."""
        try:
            new = load_fleet(self.spec.path)
        except FleetFileError as err:
            self._say(f"reload refused, nothing changed: {err}")
            return
        change = diff_fleets(self.spec, new)
        if new.bus != self.spec.bus or new.drivers != self.spec.drivers:
            self._say("reload: the [bus] and [[driver]] tables take effect when the fleet is "
                      "restarted (the hub keeps the ones it started with)")
        for spec in change.removed:
            robot = self.robots.pop(spec.name, None)
            if robot is not None:
                self._stop_robot(robot, "removed from the file")
        for spec in change.changed:
            robot = self.robots.pop(spec.name, None)
            if robot is not None:
                self._stop_robot(robot, "changed in the file: restarting")
        self.spec = dataclasses.replace(new, bus=self.spec.bus, drivers=self.spec.drivers)
        for spec in (*change.changed, *change.added):
            self._start_robot(spec)
        self._say(f"reloaded {self.spec.path}: {len(change.added)} added, "
                  f"{len(change.removed)} removed, {len(change.changed)} changed, "
                  f"{len(self.robots) - len(change.added) - len(change.changed)} untouched")

    # ------------------------------------------------------------------------------ run

    def run(self) -> int:
        """Start the fleet, keep it running until a signal, stop it as one."""
        from epuck_hil import exitcodes

        handled = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {s: signal.signal(s, self._on_signal) for s in handled}
        pid_path = pid_file(self.spec.path)
        try:
            other = running_fleet(self.spec.path)
            if other is not None and other != self._pid:
                self._say(f"a fleet (pid {other}) already runs from {self.spec.path}; use "
                          "`epuck-hil fleet FILE --reload`")
                return exitcodes.BAD_INPUT
            pid_path.write_text(json.dumps({"pid": self._pid,
                                            "file": str(self.spec.path.resolve())}))
            return self._run()
        finally:
            self._shutdown()
            with contextlib.suppress(OSError):
                if running_fleet(self.spec.path) in (self._pid, None):
                    pid_path.unlink()
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _start_hub(self) -> int | None:
        from epuck_hil import exitcodes

        self.hub = self._spawn("hub", ["hub", str(self.spec.path)])
        deadline = time.monotonic() + HUB_START_S
        while self.hub.report is None:
            code = self.hub.poll()
            if code is not None:
                return code if code > 0 else exitcodes.PORT_ERROR
            if self._signal is not None:
                return exitcodes.INTERRUPTED
            if time.monotonic() > deadline:
                self._say(f"the hub did not listen within {HUB_START_S:.0f} s")
                return exitcodes.PORT_ERROR
            time.sleep(0.02)
        self.endpoint = str(self.hub.report["listening"])
        return None

    def _start_recorder(self) -> None:
        from epuck_hil.cli import COMMANDS

        if "record" not in COMMANDS:
            self._say("this build has no `epuck-hil record`: nothing is logged")
            return
        self.recorder = self._spawn("recorder", ["record", "--log-dir", self.log_dir,
                                                 "--connect", self.endpoint])

    def _run(self) -> int:
        from epuck_hil import exitcodes

        failed = self._start_hub()
        if failed is not None:
            return failed
        where = self.spec.bus.zenoh_config or self.endpoint
        self._say(f"hub on {where} (pid {self.hub.pid if self.hub else '?'}); "
                  f"{len(self.spec.robots)} robots; logs in {self.log_dir}")
        self._open_monitor()
        self._start_recorder()
        for spec in self.spec.robots:
            self._start_robot(spec)
        recorder_backoff = FIRST_BACKOFF_S
        recorder_due: float | None = None
        while self._signal is None:
            if self._reload:
                self._reload = False
                self.reload()
            self._handle_events()
            now = time.monotonic()
            for robot in list(self.robots.values()):
                if robot.refused is None:
                    self._check_robot(robot, now)
            if self.hub is not None and self.hub.poll() is not None:
                from epuck_hil.nodes.supervisor import describe_exit

                self._say(f"the hub {describe_exit(self.hub.poll() or 0, exited=True)}: "
                          "stopping every robot")
                return exitcodes.JOB_FAILED
            if self.recorder is not None and self.recorder.poll() is not None:
                from epuck_hil.nodes.supervisor import describe_exit

                self._say(f"the recorder {describe_exit(self.recorder.poll() or 0, exited=True)}"
                          f"; restarting it in {recorder_backoff:g} s")
                self._print_logs(self.recorder)
                self.recorder = None
                recorder_due = now + recorder_backoff
                recorder_backoff = min(MAX_BACKOFF_S, recorder_backoff * 2)
            if recorder_due is not None and now >= recorder_due:
                recorder_due = None
                self._start_recorder()
            time.sleep(0.1)
        return exitcodes.INTERRUPTED if self._signal == signal.SIGINT else exitcodes.OK

    def _print_logs(self, recorder: NodeProcess) -> None:
        for line in recorder.lines:
            self.results(line)
        recorder.lines.clear()

    def _shutdown(self) -> None:
        """Learners, then links (each stops its robot), then the recorder, then the hub."""
        self.stopping = True
        robots = list(self.robots.values())
        for group in ([r.learner for r in robots], [r.link for r in robots]):
            nodes = [n for n in group if n is not None]
            for node in nodes:
                node.terminate()
            for node in nodes:
                node.stop(timeout=10.0)
        if self.recorder is not None:
            code = self.recorder.stop(timeout=30.0)
            self._print_logs(self.recorder)
            if code not in (0, 130, -signal.SIGTERM):
                self._say(f"the recorder ended with exit code {code}")
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
        if self.hub is not None:
            self.hub.stop(timeout=5.0)
            self._say(f"stopped ({len(robots)} robots)")




def describe_robots(spec: FleetSpec) -> list[str]:
    """One line per robot of a checked file (``--check``)."""
    lines = []
    for r in spec.robots:
        limits = [f"rate {r.rate:g} Hz", f"command timeout {r.command_timeout:g} s"]
        if r.max_speed is not None:
            limits.append(f"max speed {r.max_speed}")
        lines.append(f"{r.name}: {r.port}" + (f" ({r.dialect})" if r.dialect else "")
                     + ", " + ", ".join(limits))
    return lines


def drivers_table(spec: FleetSpec) -> Mapping[str, list[str]]:
    """Who may drive which robot (for ``--check``)."""
    return spec.drivers_by_subject()


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
