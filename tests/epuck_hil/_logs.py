"""Test fixtures for the log tools: one real daemon run per session, and a simulated robot on a
virtual clock (so a re-drive of a 10 s run takes a fraction of a second and never sleeps)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import warnings
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol.link import EpuckLink
from firmware_protocol.simulator import SimOptions, SimulatedEpuck

REPO = Path(__file__).resolve().parents[2]
EPUCK_HIL = [sys.executable, "-m", "epuck_hil"]

_RUN_LOCK = threading.Lock()
_RUN_LOG: Path | None = None
_RUN_FAILURE: str | None = None


def run_cli(*args: str, timeout: float = 120.0, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    """Run ``python -m epuck_hil ARGS`` in a subprocess (killed by pid on timeout)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with subprocess.Popen([*EPUCK_HIL, *args], cwd=REPO, env=env, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            raise AssertionError(f"epuck-hil {' '.join(args)} timed out:\n{err}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def real_run_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The log of ``epuck-hil run --demo sine --generations 5`` on the simulator (made once per
    session; ``EPUCK_HIL_TEST_RUN_LOG`` names such a log to use instead)."""
    global _RUN_LOG, _RUN_FAILURE
    given = os.environ.get("EPUCK_HIL_TEST_RUN_LOG")
    if given:  # a log made earlier by the same command (saves the 15 s run while developing)
        return Path(given)
    with _RUN_LOCK:
        if _RUN_FAILURE is not None:
            raise AssertionError(_RUN_FAILURE)
        if _RUN_LOG is None or not _RUN_LOG.exists():
            failures = []
            for _attempt in range(2):  # the daemon's own tests judge its flakes; we need a log
                log_dir = tmp_path_factory.mktemp("real-run")
                # the e-puck1 power-save cycle off: with it, each wheel's steps depend on
                # where in its step period every D lands (0.1 ms ticks), which no log holds,
                # so a re-drive of the log could not be held to 0.5 %
                result = run_cli("run", "--demo", "sine", "--generations", "5",
                                 "--port", "epucksim://?power_save=off",
                                 "--log-dir", str(log_dir), "--quiet", timeout=150)
                logs = sorted(log_dir.glob("*.mcap"))
                if result.returncode == 0 and len(logs) == 1:
                    _RUN_LOG = logs[0]
                    break
                failures.append(f"exit {result.returncode}: {result.stderr.strip()}")
                warnings.warn(f"epuck-hil run failed, retrying: {failures[-1]}", stacklevel=2)
            else:
                _RUN_FAILURE = "epuck-hil run failed twice:\n" + "\n".join(failures)
                raise AssertionError(_RUN_FAILURE)
        assert _RUN_LOG is not None
        return _RUN_LOG


# ------------------------------------------------------------------------------ virtual time


class VirtualClock:
    """A monotonic clock that only moves when told to (``sleep`` advances it)."""

    def __init__(self, start: float = 1000.0, wall_ns: int = 1_800_000_000_000_000_000) -> None:
        self.now = start
        self._start = start
        self._wall0 = wall_ns
        self.slept = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        """Advance the clock by ``seconds`` (never backwards)."""
        if seconds > 0:
            self.now += seconds
            self.slept += seconds

    def advance_to(self, t: float) -> None:
        """Move the clock forward to ``t``."""
        self.now = max(self.now, t)

    def wall_ns(self) -> int:
        """Wall-clock nanoseconds consistent with the virtual clock."""
        return self._wall0 + round((self.now - self._start) * 1e9)


class VirtualSimPort:
    """A pyserial-like port on a :class:`SimulatedEpuck` whose clock is a :class:`VirtualClock`.

    ``read`` waits, in virtual time, for the simulator's next delivery or the port timeout.
    """

    def __init__(self, simulator: SimulatedEpuck, clock: VirtualClock, timeout: float) -> None:
        self.simulator = simulator
        self.clock = clock
        self.timeout = timeout

    @property
    def in_waiting(self) -> int:
        return int(self.simulator.in_waiting)

    def read(self, size: int = 1) -> bytes:
        deadline = self.clock() + self.timeout
        data = bytearray(self.simulator.read(size))
        while len(data) < size:
            wake = self.simulator.next_delivery_time()
            if wake is None or wake > deadline:
                self.clock.advance_to(deadline)
                data += self.simulator.read(size - len(data))
                break
            self.clock.advance_to(wake)
            data += self.simulator.read(size - len(data))
        return bytes(data)

    def write(self, data: bytes, /) -> int:
        return int(self.simulator.write(data))

    def reset_input_buffer(self) -> None:
        self.simulator.reset_input_buffer()

    def close(self) -> None:
        pass


def virtual_link(
    clock: VirtualClock, *, dialect: str = "epuck1", seed: int = 0,
    options: SimOptions | None = None, **link_kwargs: Any,
) -> tuple[EpuckLink, SimulatedEpuck]:
    """An :class:`EpuckLink` to a simulated e-puck living on ``clock`` (not opened yet)."""
    simulator = SimulatedEpuck(dialect, clock=clock, seed=seed, options=options or SimOptions())

    def factory(url: str, timeout: float) -> VirtualSimPort:
        return VirtualSimPort(simulator, clock, timeout)

    link_kwargs.setdefault("power_save", "off")  # a re-drive sends every recorded D
    link = EpuckLink("epucksim://virtual", port_factory=factory, clock=clock,
                     wall_clock_ns=clock.wall_ns, sleep=clock.sleep, **link_kwargs)
    return link, simulator
