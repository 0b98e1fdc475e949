"""Fixtures shared by every test package: process tracking and the pty simulator."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import Phase, settings

from tests.helpers.daemon import Proc, ProcessTracker, epuck_hil_argv, wait_for

# Hypothesis's explain phase re-runs a failing example under a line tracer; on a loaded machine
# that can outlast any timeout, so the suite runs without it (a failure still shows its example).
settings.register_profile("suite", phases=[p for p in Phase if p is not Phase.explain])
settings.load_profile("suite")


@pytest.fixture
def tracker() -> Iterator[ProcessTracker]:
    """Starts processes for a test and kills, by pid, every one still alive at teardown."""
    t = ProcessTracker()
    try:
        yield t
    finally:
        t.cleanup()


@dataclass
class PtySim:
    """An ``epuck-hil sim`` subprocess: its pty path and its events file."""

    proc: Proc
    path: str
    events: Path

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM the simulator (it writes its final state line) and wait for it."""
        if self.proc.popen.poll() is None:
            self.proc.popen.terminate()
        return self.proc.wait(timeout)


def start_pty_sim(tracker: ProcessTracker, events: Path, *extra: str) -> PtySim:
    """Start ``epuck-hil sim --events EVENTS EXTRA…`` and read its pty path (first stdout line)."""
    proc = tracker.start(epuck_hil_argv("sim", "--events", str(events), *extra))
    proc.start_readers()
    assert wait_for(lambda: proc.stdout_lines or proc.popen.poll() is not None, 20.0)
    assert proc.stdout_lines, f"sim printed no path; stderr: {proc.stderr}"
    path = proc.stdout_lines[0].strip()
    assert path.startswith("/dev/pts/"), path
    return PtySim(proc, path, events)


@pytest.fixture
def pty_sim(tracker: ProcessTracker, tmp_path: Path) -> Iterator[object]:
    """A factory: ``pty_sim(*extra_args)`` starts one simulator on a pty for this test."""
    started: list[PtySim] = []

    def factory(*extra: str) -> PtySim:
        sim = start_pty_sim(tracker, tmp_path / f"events{len(started)}.jsonl", *extra)
        started.append(sim)
        return sim

    yield factory
    for sim in started:
        sim.stop()
