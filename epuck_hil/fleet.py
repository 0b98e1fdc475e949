"""``epuck-hil fleet``: many robots on one Zenoh network, from one TOML file.

The fleet file (``docs/fleet.md``) names the bus once (a loopback endpoint, or the user's own
Zenoh config for a LAN hub), every robot (name, port URL, optional dialect and limits) and who may
drive which robot (turned into Zenoh access control). :func:`load_fleet` reads and checks it:
every bad field is one :class:`FleetFileError` line naming the file, the line and the field.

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
import math
import os
import queue
import re
import signal
import sys
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from epuck_hil.nodes.common import to_stderr, to_stdout

if TYPE_CHECKING:
    from epuck_hil.nodes.supervisor import NodeProcess

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""The fleet's hub endpoint unless the file says otherwise (where ``teach`` connects by default)."""

DIALECT_LIMITS = {"epuck1": 1000, "epuck2": 1100}
"""The wheel speed limit of each dialect (steps/s): ``max_speed`` may not exceed it."""

LEARNER_TOP_SPEED = 600
"""The learner's path-follower top speed (its default); a lower ``max_speed`` lowers it too."""

MAX_RATE_HZ = 1000.0
HUB_START_S = 30.0
"""How long the hub may take to listen before the fleet gives up (exit 3)."""

FIRST_BACKOFF_S = 0.5
MAX_BACKOFF_S = 10.0
"""A dead learner (or a link watchdog that ended) is restarted after a back-off doubling from
:data:`FIRST_BACKOFF_S` up to :data:`MAX_BACKOFF_S` (back to the first after a good run)."""

GOOD_RUN_S = 40.0
"""A node that ran this long before it died starts over at :data:`FIRST_BACKOFF_S`."""

ROBOT_KEYS = {"name", "port", "dialect", "max_speed", "command_timeout", "rate",
              "reconnect_budget"}
BUS_KEYS = {"listen", "zenoh_config"}
DRIVER_KEYS = {"user", "common_name", "robots"}
TOP_KEYS = {"log_dir", "bus", "robot", "driver"}


class FleetFileError(ValueError):
    """A fleet file that cannot be used: the message is one line naming file, line and field."""


@dataclass(frozen=True)
class RobotSpec:
    """One ``[[robot]]`` of the fleet file."""

    name: str
    port: str
    dialect: str | None = None
    max_speed: int | None = None
    command_timeout: float = 0.5
    rate: float = 20.0
    reconnect_budget: float = 20.0

    def link_argv(self, endpoint: str) -> list[str]:
        """``epuck-hil link`` arguments of this robot (under its watchdog) joining ``endpoint``."""
        argv = ["link", "--port", self.port, "--robot", self.name, "--rate", repr(self.rate),
                "--command-timeout", repr(self.command_timeout),
                "--reconnect-budget", repr(self.reconnect_budget), "--connect", endpoint]
        if self.max_speed is not None:
            argv += ["--max-speed", str(self.max_speed)]
        return argv

    def learner_argv(self, endpoint: str, parent_pid: int) -> list[str]:
        """``epuck-hil learner`` arguments of this robot joining ``endpoint``."""
        top = LEARNER_TOP_SPEED if self.max_speed is None else min(LEARNER_TOP_SPEED,
                                                                   self.max_speed)
        return ["learner", "--robot", self.name, "--connect", endpoint, "--quiet",
                "--max-speed", str(top), "--parent-pid", str(parent_pid)]


@dataclass(frozen=True)
class DriverSpec:
    """One ``[[driver]]``: a user name or certificate common name and the robots it may drive."""

    subject: str
    kind: str
    """``usernames`` or ``cert_common_names`` (the Zenoh access-control subject it is)."""
    robots: tuple[str, ...]


@dataclass(frozen=True)
class BusSpec:
    """The ``[bus]`` table: a loopback listen endpoint, or the user's Zenoh config file."""

    listen: str = DEFAULT_LISTEN
    zenoh_config: Path | None = None


@dataclass(frozen=True)
class FleetSpec:
    """A whole fleet file, checked."""

    path: Path
    bus: BusSpec = field(default_factory=BusSpec)
    robots: tuple[RobotSpec, ...] = ()
    drivers: tuple[DriverSpec, ...] = ()
    log_dir: str = "logs"

    def robot(self, name: str) -> RobotSpec | None:
        """The robot called ``name``, or None."""
        return next((r for r in self.robots if r.name == name), None)

    def drivers_by_subject(self) -> dict[str, list[str]]:
        """``{subject: [robot, …]}`` for :func:`epuck_hil.acl.access_control`."""
        table: dict[str, list[str]] = {}
        for driver in self.drivers:
            table.setdefault(driver.subject, [])
            table[driver.subject] += [r for r in driver.robots if r not in table[driver.subject]]
        return table


# ------------------------------------------------------------------------------------ parsing


class _Where:
    """Finds the line of a table or key in the file's text, for the error lines."""

    def __init__(self, path: Path, text: str) -> None:
        self.name = path.name if path.parent == Path() else str(path)
        self.lines = text.splitlines()

    def line(self, table: str | None, index: int = 0, key: str | None = None) -> int | None:
        """Line number of ``key`` in the ``index``-th ``[table]``/``[[table]]`` (None: top level),
        of the table header without ``key``; None when not found."""
        current: tuple[str | None, int] = (None, 0)
        seen: dict[str, int] = {}
        header_line = None
        key_re = re.compile(rf"^\s*[\"']?{re.escape(key)}[\"']?\s*=") if key else None
        for number, raw in enumerate(self.lines, 1):
            text = raw.split("#", 1)[0].strip()
            if text.startswith("["):
                name = text.strip("[] ")
                seen[name] = seen.get(name, -1) + 1
                current = (name, seen[name])
                if current == (table, index):
                    header_line = number
                    if key_re is None:
                        return number
                continue
            if current == (table, index) and key_re is not None and key_re.match(text):
                return number
        return header_line

    def fail(self, what: str, table: str | None = None, index: int = 0,
             key: str | None = None) -> FleetFileError:
        """The one-line error ``FILE line N: what``."""
        number = self.line(table, index, key)
        at = f" line {number}" if number is not None else ""
        return FleetFileError(f"{self.name}{at}: {what}")


def _number(value: Any, *, integer: bool = False) -> float | None:
    """``value`` as a finite number (a whole number with ``integer``), None if it is not one."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if integer and not isinstance(value, int):
        return None
    return float(value) if math.isfinite(value) else None


def _check_endpoint(where: _Where, listen: Any) -> str:
    from epuck_hil.bus import BusConfigError, loopback_document

    if not isinstance(listen, str):
        raise where.fail(f"bus.listen: {listen!r} is not a string", "bus", key="listen")
    try:
        loopback_document(connect=[listen])
    except BusConfigError as err:
        raise where.fail(f"bus.listen: {err}", "bus", key="listen") from None
    return listen


def _parse_bus(where: _Where, table: Any, base: Path) -> BusSpec:
    if table is None:
        return BusSpec()
    if not isinstance(table, dict):
        raise where.fail("bus: must be a table ([bus])", None, key="bus")
    for key in table:
        if key not in BUS_KEYS:
            raise where.fail(f"bus.{key}: unknown field (known: {', '.join(sorted(BUS_KEYS))})",
                             "bus", key=key)
    if "listen" in table and "zenoh_config" in table:
        raise where.fail("bus: give listen or zenoh_config, not both", "bus", key="zenoh_config")
    if "zenoh_config" in table:
        value = table["zenoh_config"]
        if not isinstance(value, str) or not value.strip():
            raise where.fail(f"bus.zenoh_config: {value!r} is not a file name", "bus",
                             key="zenoh_config")
        config_path = (base / value).expanduser()
        if not config_path.is_file():
            raise where.fail(f"bus.zenoh_config: {config_path}: no such file", "bus",
                             key="zenoh_config")
        from epuck_hil.bus import BusConfigError, config_from_file

        try:
            config_from_file(config_path)
        except BusConfigError as err:
            raise where.fail(f"bus.zenoh_config: {err}", "bus", key="zenoh_config") from None
        return BusSpec(zenoh_config=config_path)
    return BusSpec(listen=_check_endpoint(where, table.get("listen", DEFAULT_LISTEN)))


def _parse_robot(where: _Where, index: int, table: Any) -> RobotSpec:
    from epuck_hil.commands._common import ROBOT_NAME_RE

    label = f"robot[{index + 1}]"
    if not isinstance(table, dict):
        raise where.fail(f"{label}: must be a table ([[robot]])", "robot", index)

    def fail(key: str | None, what: str) -> FleetFileError:
        name = table.get("name")
        who = f"{label} ({name})" if isinstance(name, str) else label
        return where.fail(f"{who}{'.' + key if key else ''}: {what}", "robot", index, key)

    for key in table:
        if key not in ROBOT_KEYS:
            raise fail(key, f"unknown field (known: {', '.join(sorted(ROBOT_KEYS))})")
    for key in ("name", "port"):
        if key not in table:
            raise fail(None, f"no {key}")
    name, port = table["name"], table["port"]
    if not isinstance(name, str) or not ROBOT_NAME_RE.match(name):
        raise fail("name", f"{name!r}: a robot name is 1-64 letters, digits, '_', '.' or '-'")
    if not isinstance(port, str) or not port.strip():
        raise fail("port", f"{port!r} is not a port URL (/dev/rfcomm0, epucksim://, …)")
    dialect = table.get("dialect")
    if dialect is not None and dialect not in DIALECT_LIMITS:
        raise fail("dialect", f"{dialect!r}: one of {', '.join(DIALECT_LIMITS)}")
    values: dict[str, Any] = {}
    max_speed = table.get("max_speed")
    if max_speed is not None:
        limit = DIALECT_LIMITS.get(dialect or "epuck2", 1100)
        number = _number(max_speed, integer=True)
        if number is None or not 0 < number <= limit:
            raise fail("max_speed", f"{max_speed!r}: a whole number of steps/s from 1 to {limit}")
        values["max_speed"] = int(number)
    for key, low, high in (("command_timeout", 0.0, 60.0), ("rate", 0.0, MAX_RATE_HZ),
                           ("reconnect_budget", -1.0, 3600.0)):
        if key not in table:
            continue
        number = _number(table[key])
        if number is None or not low < number <= high:
            bound = "> 0" if low == 0 else ">= 0"
            raise fail(key, f"{table[key]!r}: a number {bound} and at most {high:g}")
        values[key] = number
    return RobotSpec(name=name, port=port, dialect=dialect, **values)


def _parse_driver(where: _Where, index: int, table: Any, robots: Sequence[str]) -> DriverSpec:
    label = f"driver[{index + 1}]"
    if not isinstance(table, dict):
        raise where.fail(f"{label}: must be a table ([[driver]])", "driver", index)
    for key in table:
        if key not in DRIVER_KEYS:
            raise where.fail(f"{label}.{key}: unknown field (known: "
                             f"{', '.join(sorted(DRIVER_KEYS))})", "driver", index, key)
    named = [k for k in ("user", "common_name") if k in table]
    if len(named) != 1:
        raise where.fail(f"{label}: give a user or a common_name (one of them)", "driver", index)
    subject = table[named[0]]
    if not isinstance(subject, str) or not subject.strip():
        raise where.fail(f"{label}.{named[0]}: {subject!r} is not a name", "driver", index,
                         named[0])
    chosen = table.get("robots")
    if not isinstance(chosen, list) or not chosen or not all(isinstance(r, str) for r in chosen):
        raise where.fail(f"{label}.robots: a list of robot names", "driver", index, "robots")
    for robot in chosen:
        if robot not in robots:
            raise where.fail(f"{label}.robots: {robot!r} is no robot of this file", "driver",
                             index, "robots")
    kind = "usernames" if named[0] == "user" else "cert_common_names"
    return DriverSpec(subject=subject, kind=kind, robots=tuple(dict.fromkeys(chosen)))


def parse_fleet(text: str, path: str | os.PathLike[str] = "fleet.toml") -> FleetSpec:
    """Check the text of a fleet file; raise :class:`FleetFileError` (one line) if it is bad."""
    file_path = Path(path)
    where = _Where(file_path, text)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        message = str(err)
        found = re.search(r"\(at line (\d+), column \d+\)", message)
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", message)
        at = f" line {found.group(1)}" if found else ""
        raise FleetFileError(f"{where.name}{at}: not valid TOML: {reason}") from None
    for key in doc:
        if key not in TOP_KEYS:
            raise where.fail(f"{key}: unknown field (known: {', '.join(sorted(TOP_KEYS))})",
                             None, key=key)
    bus = _parse_bus(where, doc.get("bus"), file_path.parent)
    robot_tables = doc.get("robot", [])
    if not isinstance(robot_tables, list):
        raise where.fail("robot: write each robot as a [[robot]] table", None, key="robot")
    robots: list[RobotSpec] = []
    for index, table in enumerate(robot_tables):
        robot = _parse_robot(where, index, table)
        if any(r.name == robot.name for r in robots):
            raise where.fail(f"robot[{index + 1}].name: {robot.name!r} is named twice", "robot",
                             index, "name")
        if not robot.port.startswith("epucksim://") and any(r.port == robot.port
                                                            for r in robots):
            raise where.fail(f"robot[{index + 1}] ({robot.name}).port: {robot.port} is the "
                             "port of another robot", "robot", index, "port")
        robots.append(robot)
    driver_tables = doc.get("driver", [])
    if not isinstance(driver_tables, list):
        raise where.fail("driver: write each driver as a [[driver]] table", None, key="driver")
    names = [r.name for r in robots]
    drivers = [_parse_driver(where, i, t, names) for i, t in enumerate(driver_tables)]
    if drivers and bus.zenoh_config is None:
        raise where.fail("driver[1]: access control needs bus.zenoh_config (a hub that "
                         "authenticates users); on the loopback bus every process shares the "
                         "fleet's one credentials file", "driver", 0)
    if any(d.kind != "usernames" for d in drivers):
        index = next(i for i, d in enumerate(drivers) if d.kind != "usernames")
        raise where.fail(f"driver[{index + 1}].common_name: the fleet's own nodes join its hub "
                         "under a user name, so drivers are users too (transport/auth/usrpwd); "
                         "certificate names are for links and learners started on their own "
                         "hosts", "driver", index, "common_name")
    log_dir = doc.get("log_dir", "logs")
    if not isinstance(log_dir, str) or not log_dir.strip():
        raise where.fail(f"log_dir: {log_dir!r} is not a folder name", None, key="log_dir")
    return FleetSpec(path=file_path, bus=bus, robots=tuple(robots), drivers=tuple(drivers),
                     log_dir=log_dir)


def load_fleet(path: str | os.PathLike[str]) -> FleetSpec:
    """Read and check a fleet file (:func:`parse_fleet`); an unreadable file is one line too."""
    file_path = Path(path)
    try:
        text = file_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise FleetFileError(f"{file_path}: cannot read the fleet file: {reason}") from None
    return parse_fleet(text, file_path)


@dataclass(frozen=True)
class FleetChange:
    """What a reload does: robots to start, to stop, and to restart."""

    added: tuple[RobotSpec, ...] = ()
    removed: tuple[RobotSpec, ...] = ()
    changed: tuple[RobotSpec, ...] = ()
    """The new specs of robots whose port, dialect or limits changed."""


def diff_fleets(old: FleetSpec, new: FleetSpec) -> FleetChange:
    """The robots added, removed and changed from ``old`` to ``new`` (by name)."""
    before = {r.name: r for r in old.robots}
    after = {r.name: r for r in new.robots}
    return FleetChange(
        added=tuple(r for n, r in after.items() if n not in before),
        removed=tuple(r for n, r in before.items() if n not in after),
        changed=tuple(r for n, r in after.items() if n in before and before[n] != r))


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
