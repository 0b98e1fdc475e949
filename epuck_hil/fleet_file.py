"""The fleet file (``docs/fleet.md``): the bus once (a loopback endpoint, or the user's own
Zenoh config for a LAN hub), every robot (name, port URL, optional dialect and limits) and who may
drive which robot. :func:`load_fleet` reads and checks it: every bad field is one
:class:`FleetFileError` line naming the file, the line and the field. :func:`diff_fleets` says what
a reload changes."""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""The fleet's hub endpoint unless the file says otherwise (where ``teach`` connects by default)."""

DIALECT_LIMITS = {"epuck1": 1000, "epuck2": 1100}
"""The wheel speed limit of each dialect (steps/s): ``max_speed`` may not exceed it."""

LEARNER_TOP_SPEED = 600
"""The learner's path-follower top speed (its default); a lower ``max_speed`` lowers it too."""

MAX_RATE_HZ = 1000.0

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
