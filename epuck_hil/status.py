"""The network's robots at a glance (``epuck-hil status``): link, rate, dialect, faults, job.

A :class:`StatusBoard` is fed every robot's messages and liveliness tokens (from a
:class:`epuck_hil.bus.NetworkBusInterface`: a ``run --serve`` daemon, a fleet or a multi-host
network alike) and folds them, without I/O, into one :class:`RobotStatus` per robot: its
liveliness tokens, whether its link is up (the ``alive/link`` token and the link's last
``link/heartbeat``/``link/status`` state ``connected``), the link's rate (from the
``link/encoders`` stamps, else from the heartbeats' cycle counter), dialect and port (the last
``link/status``), the faults seen, and the job in progress (a job seen in a request, a
generation or a result that has no ``exec/result`` yet).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any

from epuck_hil import messages
from epuck_hil.bus import NetworkBusInterface

WINDOW_S = 1.5
"""How long ``status`` listens: the heartbeat comes every 0.1 s (0.5 s from a link node under its
local watchdog), a link status on changes and with the heartbeat's state."""

RATE_SAMPLES = 64
"""Stamps kept per robot for the rate (the newest)."""


@dataclass
class RobotStatus:
    """One robot's row."""

    robot: str
    nodes: list[str]
    """Liveliness tokens present (``link``, ``learner``, …)."""
    link_up: bool
    link_state: str | None
    rate_hz: float | None
    dialect: str | None
    port: str | None
    faults: int
    last_fault: str | None
    job: str | None
    job_state: str | None
    """``learning``, ``driving`` or ``queued`` while a job is in progress."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return asdict(self)


@dataclass
class _Robot:
    tokens: dict[str, bool] = field(default_factory=dict)
    state: str | None = None
    status: messages.LinkStatus | None = None
    encoder_stamps: deque[int] = field(default_factory=lambda: deque(maxlen=RATE_SAMPLES))
    beats: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=RATE_SAMPLES))
    faults: int = 0
    last_fault: str | None = None
    jobs: dict[str, str] = field(default_factory=dict)  # job -> state, in order seen
    finished: set[str] = field(default_factory=set)


def _rate(stamps: list[int]) -> float | None:
    if len(stamps) < 2 or stamps[-1] <= stamps[0]:
        return None
    return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)


class StatusBoard:
    """Folds messages and liveliness into :class:`RobotStatus` rows (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}

    def attach(self, net: NetworkBusInterface) -> None:
        """Follow every robot on ``net``."""
        net.watch_robots(self.on_liveliness)
        net.subscribe_robots(self.on_message)

    def on_liveliness(self, robot: str, name: str, alive: bool) -> None:
        """A token of ``robot`` appeared or went."""
        with self._lock:
            self._robots.setdefault(robot, _Robot()).tokens[name] = alive

    def on_message(self, robot: str, key: str, data: bytes) -> None:
        """One message of ``robot`` (full key or suffix); malformed ones only make it known."""
        parts = messages.split_key(key)
        suffix = parts[1] if parts else key
        msg: Any = None
        if suffix in messages.KEYS:
            try:
                msg = messages.decode(suffix, data)
            except messages.MessageError:
                msg = None
        with self._lock:
            entry = self._robots.setdefault(robot, _Robot())  # any message makes it known
            if msg is not None:
                self._fold(entry, msg)

    @staticmethod
    def _fold(entry: _Robot, msg: Any) -> None:
        if isinstance(msg, messages.Encoders):
            entry.encoder_stamps.append(msg.t_ns)
        elif isinstance(msg, messages.Heartbeat):
            if entry.beats and msg.cycles < entry.beats[-1][1]:
                entry.beats.clear()  # a restarted node counts again from 0
            entry.beats.append((msg.t_ns, msg.cycles))
            entry.state = msg.state
        elif isinstance(msg, messages.LinkStatus):
            entry.status = msg
            entry.state = msg.state
        elif isinstance(msg, messages.Fault):
            entry.faults += 1
            entry.last_fault = f"{msg.source}: {msg.kind}: {msg.detail}"
        elif isinstance(msg, messages.JobRequest):
            if msg.job not in entry.finished:
                entry.jobs.setdefault(msg.job, "queued")
        elif isinstance(msg, (messages.Generation, messages.LearnerResult)):
            if msg.job not in entry.finished:
                entry.jobs[msg.job] = ("learning" if isinstance(msg, messages.Generation)
                                       else "driving")
        elif isinstance(msg, messages.ExecResult):
            entry.jobs.pop(msg.job, None)
            entry.finished.add(msg.job)
        elif isinstance(msg, messages.Pose) and msg.progress is not None:
            for job, state in entry.jobs.items():
                if state != "queued":
                    entry.jobs[job] = "driving"

    def rows(self) -> list[RobotStatus]:
        """One row per robot seen, by name."""
        with self._lock:
            return [self._row(name, entry) for name, entry in sorted(self._robots.items())]

    @staticmethod
    def _row(name: str, entry: _Robot) -> RobotStatus:
        nodes = sorted(n for n, up in entry.tokens.items() if up)
        rate = _rate(list(entry.encoder_stamps))
        if rate is None and len(entry.beats) >= 2:
            (t0, c0), (t1, c1) = entry.beats[0], entry.beats[-1]
            rate = (c1 - c0) / ((t1 - t0) / 1e9) if t1 > t0 else None
        running = [(job, state) for job, state in entry.jobs.items() if state != "queued"]
        job, job_state = running[-1] if running else (
            next(iter(entry.jobs.items())) if entry.jobs else (None, None))
        status = entry.status
        return RobotStatus(
            robot=name, nodes=nodes,
            link_up="link" in nodes and entry.state == "connected",
            link_state=entry.state if "link" in nodes else None,
            rate_hz=None if rate is None else round(rate, 2),
            dialect=status.dialect if status else None,
            port=status.port if status else None,
            faults=entry.faults, last_fault=entry.last_fault,
            job=job, job_state=job_state)


def format_table(rows: list[RobotStatus]) -> str:
    """The rows as a plain-text table (``-`` for what is not known)."""
    header = ("robot", "link", "rate Hz", "dialect", "faults", "job", "nodes")
    table = [header]
    for r in rows:
        link = "up" if r.link_up else f"down ({r.link_state})" if r.link_state else "down"
        job = f"{r.job} ({r.job_state})" if r.job else "-"
        table.append((r.robot, link, "-" if r.rate_hz is None else f"{r.rate_hz:.1f}",
                      r.dialect or "-", str(r.faults), job, ",".join(r.nodes) or "-"))
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True))
                     .rstrip() for row in table)
