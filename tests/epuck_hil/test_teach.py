"""``teach`` against a stand-in bus: what it makes of the learner's liveliness token."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from epuck_hil import exitcodes
from epuck_hil.cli import build_parser
from epuck_hil.commands import _common, teach
from epuck_hil.messages import ExecResult, JobRequest


class _Bus:
    """The calls ``teach`` makes of a node bus; ``script(bus, request)`` runs in a thread once
    the job is submitted, as the daemon would answer it."""

    def __init__(self, script: Callable[[_Bus, JobRequest], None]) -> None:
        self.script = script
        self.handlers: dict[str, Callable[[Any], None]] = {}
        self.liveliness: Callable[[bool], None] = lambda up: None
        self.published: list[str] = []

    def subscribe_typed(self, key: str, handler: Callable[[Any], None]) -> None:
        self.handlers[key] = handler

    def watch_liveliness(self, name: str, handler: Callable[[bool], None]) -> None:
        assert name == "learner"
        self.liveliness = handler
        handler(True)

    def publish(self, key: str, msg: Any) -> None:
        self.published.append(key)
        if key == "job/request":
            threading.Thread(target=self.script, args=(self, msg), daemon=True).start()

    def close(self) -> None:
        pass

    def result(self, request: JobRequest) -> None:
        self.handlers["exec/result"](ExecResult(
            job=request.job, executed_path=[[0.0, 0.0]], fitness=0.99, final_error_m=0.001,
            duration_s=1.0, outcome="reached"))


def _teach(monkeypatch: pytest.MonkeyPatch, bus: _Bus) -> int:
    monkeypatch.setattr(_common, "open_node_bus", lambda args, source: bus)
    monkeypatch.setattr(_common, "stop_on_signals", threading.Event)
    args = build_parser().parse_args(["teach", "--connect", "tcp/127.0.0.1:1", "--demo", "sine"])
    return int(teach.run(args))


def test_a_learner_token_that_comes_back_is_no_failure(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A session that missed its lease on a loaded machine drops its tokens until it reconnects:
    the job goes on, and its result is the outcome."""

    def blip(bus: _Bus, request: JobRequest) -> None:
        time.sleep(0.3)
        bus.liveliness(False)
        time.sleep(0.5)  # several of teach's checks see the token gone
        bus.liveliness(True)
        bus.result(request)

    assert _teach(monkeypatch, _Bus(blip)) == exitcodes.OK
    out = capsys.readouterr()
    assert "outcome reached" in out.out and "went away" not in out.err


def test_a_learner_token_gone_for_good_fails_the_job(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(teach, "LEARNER_GONE_S", 0.3)

    def gone(bus: _Bus, request: JobRequest) -> None:
        time.sleep(0.1)
        bus.liveliness(False)

    assert _teach(monkeypatch, _Bus(gone)) == exitcodes.JOB_FAILED
    assert "learner node on tcp/127.0.0.1:1 went away" in capsys.readouterr().err
