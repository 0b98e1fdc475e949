"""Shared helpers of the fault tests: the real CLI in a subprocess (exit code, output, peak RSS),
process tracking by pid, a loopback Zenoh hub, pseudo-terminals."""

from __future__ import annotations

import contextlib
import os
import pty
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from epuck_hil.bus import Bus, Endpoint
from tests.helpers.daemon import limit_file_size

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class CliResult:
    """A finished ``python -m epuck_hil …``."""

    argv: list[str]
    code: int
    stdout: str
    stderr: str
    elapsed_s: float
    maxrss_kb: int
    """Peak resident set size of the child (``wait4`` rusage, kilobytes on Linux)."""

    @property
    def stderr_lines(self) -> list[str]:
        """Non-blank stderr lines."""
        return [line for line in self.stderr.splitlines() if line.strip()]


def run_cli(*args: str, timeout: float = 120.0, cwd: str | os.PathLike[str] | None = None,
            env: dict[str, str] | None = None, file_size_limit: int | None = None) -> CliResult:
    """Run ``sys.executable -m epuck_hil ARGS`` and wait for it with ``os.wait4``.

    Output goes to temporary files (no pipe can fill); on timeout the child's process group is
    killed by pid and the test fails.
    """
    argv = [sys.executable, "-m", "epuck_hil", *args]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        started = time.monotonic()
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                cwd=cwd or REPO, env=env, start_new_session=True,
                                preexec_fn=None if file_size_limit is None
                                else limit_file_size(file_size_limit))
        deadline = started + timeout
        while True:
            pid, status, rusage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                os.wait4(proc.pid, 0)
                proc.returncode = -9
                pytest.fail(f"{' '.join(args)} did not finish within {timeout:.0f} s")
            time.sleep(0.01)
        elapsed = time.monotonic() - started
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return CliResult(argv, proc.returncode, out.read().decode(errors="replace"),
                         err.read().decode(errors="replace"), elapsed, int(rusage.ru_maxrss))


def assert_clean_error(result: CliResult, code: int | tuple[int, ...], *needles: str,
                       one_line: bool = True) -> str:
    """Exit code as expected, no traceback, the error line names every needle; returns it."""
    codes = (code,) if isinstance(code, int) else code
    assert result.code in codes, (
        f"exit code {result.code}, expected {codes}; stderr:\n{result.stderr}")
    assert "Traceback" not in result.stderr, result.stderr
    lines = result.stderr_lines
    assert lines, "no error message on stderr"
    if one_line:
        assert len(lines) == 1, f"expected one line on stderr, got:\n{result.stderr}"
    matching = [line for line in lines if all(n in line for n in needles)]
    assert matching, f"no stderr line names {needles}:\n{result.stderr}"
    return matching[-1]


@dataclass
class Hub:
    """A loopback hub session (peer, listening) and a factory of client buses on it."""

    endpoint: Endpoint
    bus: Bus
    clients: list[Bus]

    def client(self, robot: str = "epuck", source: str = "test") -> Bus:
        """A new client session of the hub (closed at teardown)."""
        bus = Bus.open(self.endpoint.client_config(), robot, source=source)
        self.clients.append(bus)
        return bus


@pytest.fixture
def hub() -> Iterator[Hub]:
    """A Zenoh hub on a free loopback port, for in-process nodes and test publishers."""
    endpoint = Endpoint.tcp()
    bus = Bus.open(endpoint.listen_config(), "epuck", source="hub")
    h = Hub(endpoint, bus, [])
    try:
        yield h
    finally:
        for client in reversed(h.clients):
            client.close()
        bus.close()


@dataclass
class Pty:
    """A pseudo-terminal pair: the test holds ``master``; ``path`` is what the daemon opens."""

    master: int
    slave: int
    path: str


@pytest.fixture
def make_pty() -> Iterator[Callable[[], Pty]]:
    """A factory of pseudo-terminals, all closed at teardown."""
    made: list[Pty] = []

    def factory() -> Pty:
        master, slave = pty.openpty()
        p = Pty(master, slave, os.ttyname(slave))
        made.append(p)
        return p

    yield factory
    for p in made:
        for fd in (p.master, p.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def wait_until(predicate: Callable[[], object], timeout: float, interval: float = 0.02) -> bool:
    """Poll ``predicate`` until truthy or ``timeout``; returns whether it became truthy."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())
