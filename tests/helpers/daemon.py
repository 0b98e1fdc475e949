"""Start, watch and clean up daemon processes; read their logs; compare with ground truth.

Everything here is for the end-to-end tests of ``epuck-hil run``: processes are started with
``sys.executable -m epuck_hil`` and tracked by pid so the tests' teardown can kill every leftover
(including nodes orphaned by a killed supervisor) by pid, never by name.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from epuck_hil.nodes.controller import initial_heading

SRC_ROOT = Path(__file__).resolve().parents[2]


def epuck_hil_argv(*args: str) -> list[str]:
    """The argv of ``python -m epuck_hil ARGS`` with this interpreter."""
    return [sys.executable, "-m", "epuck_hil", *args]


# ----------------------------------------------------------------------------- processes


def children_of(pid: int) -> list[int]:
    """Direct children of ``pid`` (from ``/proc/<pid>/task/*/children``)."""
    found: list[int] = []
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                text = Path(f"/proc/{pid}/task/{task}/children").read_text()
                found += [int(p) for p in text.split()]
    return found


def cmdline(pid: int) -> list[str]:
    """The process's argv, or [] if it is gone."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [part.decode(errors="replace") for part in raw.split(b"\0") if part]


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def node_pids(supervisor_pid: int) -> dict[str, int]:
    """The supervisor's node children by role: ``{"link": pid, "learner": pid}`` (those found)."""
    roles: dict[str, int] = {}
    for child in children_of(supervisor_pid):
        argv = cmdline(child)
        if "epuck_hil" in argv:
            rest = argv[argv.index("epuck_hil") + 1 :]
            if rest and rest[0] in ("link", "learner"):
                roles[rest[0]] = child
    return roles


def wait_for(predicate: Any, timeout: float, interval: float = 0.02) -> Any:
    """Poll ``predicate()`` until truthy (returned) or ``timeout`` (returns the last value)."""
    deadline = time.monotonic() + timeout
    value = predicate()
    while not value and time.monotonic() < deadline:
        time.sleep(interval)
        value = predicate()
    return value


@dataclass
class Proc:
    """A started process with its output collected by threads (so pipes never fill)."""

    popen: subprocess.Popen[bytes]
    stdout_lines: list[str] = field(default_factory=list)
    stderr_lines: list[str] = field(default_factory=list)
    _threads: list[threading.Thread] = field(default_factory=list)

    @property
    def pid(self) -> int:
        """The process id."""
        return self.popen.pid

    def start_readers(self) -> None:
        """Collect stdout and stderr lines in the background."""
        for stream, sink in ((self.popen.stdout, self.stdout_lines),
                             (self.popen.stderr, self.stderr_lines)):
            if stream is None:
                continue
            thread = threading.Thread(target=_pump, args=(stream, sink), daemon=True)
            thread.start()
            self._threads.append(thread)

    def wait(self, timeout: float) -> int:
        """Wait for the exit code and for the output readers to finish; a process still running
        after ``timeout`` fails the test with what it wrote on stderr."""
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"pid {self.popen.pid} still running after {timeout:g} s; "
                                 f"its stderr:\n{self.stderr[-4000:]}") from None
        for thread in self._threads:
            thread.join(timeout=5.0)
        return code

    @property
    def stderr(self) -> str:
        """Everything the process wrote on stderr so far."""
        return "".join(self.stderr_lines)

    @property
    def stdout(self) -> str:
        """Everything the process wrote on stdout so far."""
        return "".join(self.stdout_lines)


def limit_file_size(limit_bytes: int) -> Any:
    """A ``preexec_fn`` that caps the files the child writes at ``limit_bytes`` (``EFBIG`` past
    it, ``SIGXFSZ`` ignored): a full disk without root or a tmpfs."""

    def preexec() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return preexec


def _pump(stream: Any, sink: list[str]) -> None:
    for raw in iter(stream.readline, b""):
        sink.append(raw.decode(errors="replace"))
    stream.close()


class ProcessTracker:
    """Starts processes and kills, in teardown, every tracked pid (and its children) still alive."""

    def __init__(self) -> None:
        self.procs: list[Proc] = []
        self.pids: set[int] = set()

    def start(self, argv: list[str], *, env: dict[str, str] | None = None,
              stdout: bool = True, file_size_limit: int | None = None) -> Proc:
        """Start ``argv`` with stdout/stderr captured; the process is tracked.

        ``file_size_limit`` (bytes) sets ``RLIMIT_FSIZE`` with ``SIGXFSZ`` ignored: a write past
        it fails with ``EFBIG``, as a full disk fails with ``ENOSPC``.
        """
        popen = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if stdout else None,
            stderr=subprocess.PIPE, env=env, cwd=SRC_ROOT,
            preexec_fn=None if file_size_limit is None else limit_file_size(file_size_limit))
        proc = Proc(popen)
        self.procs.append(proc)
        self.pids.add(popen.pid)
        return proc

    def track(self, pid: int) -> None:
        """Also kill ``pid`` in teardown if it is still alive then."""
        self.pids.add(pid)

    def track_children(self, pid: int) -> dict[str, int]:
        """Track the node children of a supervisor; return them by role."""
        roles = node_pids(pid)
        self.pids.update(roles.values())
        return roles

    def cleanup(self) -> list[int]:
        """SIGKILL every tracked process (and children) still alive; return those killed."""
        for pid in list(self.pids):
            self.pids.update(children_of(pid))
        killed = []
        for pid in sorted(self.pids):
            argv = cmdline(pid)
            if alive(pid) and any("epuck_hil" in a for a in argv):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
        for proc in self.procs:
            with contextlib.suppress(Exception):
                proc.popen.wait(5.0)
            for stream in (proc.popen.stdout, proc.popen.stderr):
                with contextlib.suppress(Exception):
                    if stream is not None:
                        stream.close()
        return killed


# ---------------------------------------------------------------------------------- sockets

_TABLES = ("tcp", "tcp6", "udp", "udp6", "udplite", "udplite6", "raw", "raw6")
_LOOPBACK_V4 = "0100007F"  # 127.0.0.1 in /proc/net/tcp's byte order
_LOOPBACK_V6 = {"00000000000000000000000001000000",      # ::1
                "0000000000000000FFFF00000100007F"}      # ::ffff:127.0.0.1


def _socket_inodes(pid: int) -> set[int]:
    inodes: set[int] = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(int(target[8:-1]))
    return inodes


def _read_table(pid: int, name: str) -> dict[int, tuple[str, str, str]]:
    """inode → (local address, remote address, state) of one ``/proc/<pid>/net`` table."""
    rows: dict[int, tuple[str, str, str]] = {}
    try:
        lines = Path(f"/proc/{pid}/net/{name}").read_text().splitlines()[1:]
    except OSError:
        return rows
    for line in lines:
        parts = line.split()
        if len(parts) < 10:
            continue
        rows[int(parts[9])] = (parts[1], parts[2], parts[3])
    return rows


def _loopback(address: str) -> bool:
    host = address.partition(":")[0]
    return host == _LOOPBACK_V4 or host in _LOOPBACK_V6


def socket_violations(pid: int) -> list[str]:
    """Sockets of ``pid`` that break the loopback-only rule (any UDP/raw; TCP not on loopback)."""
    inodes = _socket_inodes(pid)
    problems = []
    for table in _TABLES:
        for inode, (local, remote, _state) in _read_table(pid, table).items():
            if inode not in inodes:
                continue
            if not table.startswith("tcp"):
                problems.append(f"pid {pid}: {table} socket {local} (inode {inode})")
            elif not _loopback(local) or not (_loopback(remote) or remote.startswith(
                    ("00000000:", "00000000000000000000000000000000:"))):
                problems.append(f"pid {pid}: tcp socket {local} -> {remote} (inode {inode})")
    return problems


def socket_kinds(pid: int) -> Counter[str]:
    """How many of ``pid``'s sockets are in each ``/proc/<pid>/net`` table (and unix)."""
    inodes = _socket_inodes(pid)
    kinds: Counter[str] = Counter()
    for table in (*_TABLES, "unix", "netlink"):
        rows = _read_table(pid, table) if table != "unix" else _unix_inodes(pid)
        kinds[table] += len(inodes & set(rows))
    return kinds


def _unix_inodes(pid: int) -> dict[int, tuple[str, str, str]]:
    rows: dict[int, tuple[str, str, str]] = {}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/net/unix").read_text().splitlines()[1:]:
            parts = line.split()
            if len(parts) >= 7:
                rows[int(parts[6])] = ("", "", "")
    return rows


def multicast_groups(pid: int | str = "self") -> set[str]:
    """Multicast memberships visible in the pid's network namespace (igmp and igmp6)."""
    groups: set[str] = set()
    device = ""
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/net/igmp").read_text().splitlines()[1:]:
            if not line.startswith(("\t", " ")):
                device = line.split()[1]
            else:
                groups.add(f"igmp {device} {line.split()[0]}")
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/net/igmp6").read_text().splitlines():
            parts = line.split()
            if len(parts) >= 3:
                groups.add(f"igmp6 {parts[1]} {parts[2]}")
    return groups


# -------------------------------------------------------------------------------------- logs


@dataclass
class LogContents:
    """A whole MCAP log read with CRC validation."""

    path: Path
    messages: list[tuple[str, str | None, bytes, bytes, int]]
    """(topic, schema name, schema data, message data, log time ns) in log-time order."""
    metadata: dict[str, str]
    channels: set[str]

    def count(self, topic: str) -> int:
        """Messages on ``topic``."""
        return sum(1 for m in self.messages if m[0] == topic)

    def values(self, topic: str) -> list[Any]:
        """The decoded JSON of every message on ``topic``."""
        return [json.loads(m[3]) for m in self.messages if m[0] == topic]

    def summary(self) -> dict[str, Any]:
        """The supervisor's summary metadata record."""
        return dict(json.loads(self.metadata["summary"]))


def read_log(path: str | os.PathLike[str]) -> LogContents:
    """Read every message of a finished log with ``make_reader(validate_crcs=True)``."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None, f"{path}: no summary (not a finished log)"
        channels = {ch.topic for ch in summary.channels.values()}
        msgs = []
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            msgs.append((channel.topic, schema.name if schema else None,
                         schema.data if schema else b"", message.data, message.log_time))
        metadata: dict[str, str] = {}
        for record in reader.iter_metadata():
            metadata.update(record.metadata)
    return LogContents(Path(path), msgs, metadata, channels)


def read_session(directory: str | os.PathLike[str]) -> LogContents:
    """Every log of one daemon session in ``directory`` (a serve-mode daemon starts a file per
    job), checked to be one chain (``previous_log``/``next_log``) and merged: messages in order,
    the last file's metadata (it holds the summary), the union of the channels."""
    logs = [read_log(p) for p in sorted(Path(directory).glob("*.mcap"))]
    assert logs, f"no log in {directory}"
    for before, after in itertools.pairwise(logs):
        assert before.metadata.get("next_log") == after.path.name, (before.path, after.path)
        assert after.metadata.get("previous_log") == before.path.name, (before.path, after.path)
    messages = [m for log in logs for m in log.messages]
    channels = set().union(*(log.channels for log in logs))
    return LogContents(logs[-1].path, messages, logs[-1].metadata, channels)


def only_log(directory: str | os.PathLike[str]) -> Path:
    """The single ``*.mcap`` file in ``directory``."""
    logs = sorted(Path(directory).glob("*.mcap"))
    assert len(logs) == 1, f"expected one log in {directory}, found {logs}"
    return logs[0]


# ------------------------------------------------------------------------------ ground truth


def floor_error(sim_pose: list[float], learned_path_units: list[list[float]], scale: float,
                goal_units: list[float]) -> float:
    """Distance (m) between the simulated robot's true final position and the goal on the floor.

    The simulator's frame starts at (0, 0, 0); the odometry frame has the demonstration's axes
    with the robot at (0, 0) facing the path's initial heading θ0: rotate the true position by θ0.
    """
    path = np.asarray(learned_path_units, dtype=float)[:, :2]
    floor_path = (path - path[0]) * scale
    theta0 = initial_heading(floor_path)
    x, y = float(sim_pose[0]), float(sim_pose[1])
    c, s = math.cos(theta0), math.sin(theta0)
    true_floor = np.array([c * x - s * y, s * x + c * y])
    goal = (np.asarray(goal_units, dtype=float)[:2] - path[0]) * scale
    return float(np.linalg.norm(true_floor - goal))


def read_events(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The JSON lines of an ``epuck-hil sim --events`` file (a partial last line is skipped)."""
    events = []
    with contextlib.suppress(FileNotFoundError):
        for line in Path(path).read_text().splitlines():
            with contextlib.suppress(ValueError):
                events.append(json.loads(line))
    return events


def moving_since(events: list[dict[str, Any]]) -> float | None:
    """Monotonic time of the first speed event with non-zero actual speeds, if any."""
    for event in events:
        if event.get("kind") == "speeds" and any(event["detail"]["actual"]):
            return float(event["t"])
    return None


def stopped_at(events: list[dict[str, Any]], after: float) -> float | None:
    """Monotonic time of the first speed event after ``after`` with both actual speeds 0."""
    for event in events:
        if (event.get("kind") == "speeds" and event["t"] >= after
                and not any(event["detail"]["actual"])):
            return float(event["t"])
    return None


def speeds_at_end(events: list[dict[str, Any]]) -> list[float] | None:
    """Actual speeds of the last speed event (None if the wheels never changed)."""
    speeds = [e for e in events if e.get("kind") == "speeds"]
    return list(speeds[-1]["detail"]["actual"]) if speeds else None
