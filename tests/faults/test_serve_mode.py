"""A serving daemon as ``teach`` users meet it: jobs queued one at a time with a log each, a
failing job reported at once, cancels (``teach --cancel``, Ctrl-C), no daemon to reach, and
replayed messages that never actuate."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from epuck_hil import messages
from epuck_hil.bus import Bus, Endpoint, free_tcp_port, wait_for_subscriber
from epuck_hil.messages import ExecResult, JobRequest
from tests.faults.conftest import run_cli, wait_until
from tests.helpers.daemon import (
    Proc,
    ProcessTracker,
    epuck_hil_argv,
    node_pids,
    read_log,
    read_session,
)

pytestmark = [pytest.mark.timeout(180), pytest.mark.xdist_group("daemon")]

INSTANT_SIM = "epucksim://?baud=0&latency_ms=0&jitter_ms=0"
EDA = ("--generations", "3", "--population", "20")


def key(suffix: str) -> str:
    """The full bus key of a suffix for the default robot."""
    return messages.key("epuck", suffix)


@dataclass
class Serving:
    """A running ``epuck-hil run --serve`` and its hub endpoint."""

    proc: Proc
    locator: str
    log_dir: Path

    def teach(self, tracker: ProcessTracker, *args: str) -> Proc:
        """Start ``epuck-hil teach --connect <hub> ARGS``."""
        proc = tracker.start(epuck_hil_argv("teach", "--connect", self.locator, *EDA, *args))
        proc.start_readers()
        return proc

    def stop(self) -> None:
        """SIGINT the daemon; it exits 130."""
        self.proc.popen.send_signal(signal.SIGINT)
        assert self.proc.wait(60.0) == 130, self.proc.stderr


@pytest.fixture
def serving(tracker: ProcessTracker, tmp_path: Path) -> Iterator[Serving]:
    """``epuck-hil run --serve`` on a free loopback port with both nodes up."""
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    log_dir = tmp_path / "logs"
    proc = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--log-dir",
                                        str(log_dir), "--port", INSTANT_SIM))
    proc.start_readers()
    assert wait_until(lambda: "serving jobs" in proc.stderr or proc.popen.poll() is not None,
                      40.0), proc.stderr
    assert proc.popen.poll() is None, proc.stderr
    assert wait_until(lambda: len(node_pids(proc.pid)) == 2, 20.0)
    tracker.track_children(proc.pid)
    yield Serving(proc, locator, log_dir)


def job_id_of(teach: Proc) -> str:
    """The job id ``teach`` printed when it submitted."""
    assert wait_until(lambda: "submitted job" in teach.stderr or teach.popen.poll() is not None,
                      30.0), teach.stderr
    return teach.stderr.split("submitted job ")[1].split()[0]


def test_two_overlapping_teach_each_job_has_its_own_log(tracker: ProcessTracker,
                                                       serving: Serving) -> None:
    """A second ``teach`` while the first job runs is queued: both reach the goal (exit 0,
    the result on stdout), and each job's log file holds that job's request and result alone."""
    first = serving.teach(tracker)
    first_id = job_id_of(first)
    second = serving.teach(tracker)
    second_id = job_id_of(second)
    assert first.wait(120.0) == 0, first.stderr
    assert second.wait(120.0) == 0, second.stderr
    for teach in (first, second):
        assert "outcome reached" in teach.stdout, (teach.stdout, teach.stderr)
    serving.stop()
    session = read_session(serving.log_dir)  # one chain of files
    assert session.count(key("exec/result")) == 2
    by_job: dict[str, Path] = {}
    for path in sorted(serving.log_dir.glob("*.mcap")):
        log = read_log(path)
        requests = log.values(key("job/request"))
        results = log.values(key("exec/result"))
        if not requests:
            assert not results, path
            continue
        assert len(requests) == 1 and len(results) == 1, (path, requests, results)
        assert requests[0]["job"] == results[0]["job"], path
        first_bus = next(m for m in log.messages if m[0].startswith("epuck/")
                         and not m[0].endswith("link/status"))
        assert first_bus[0] == key("job/request"), (path, first_bus[0])
        by_job[requests[0]["job"]] = path
    assert set(by_job) == {first_id, second_id}


def test_a_failing_job_ends_teach_at_once_with_the_reason(tracker: ProcessTracker,
                                                         serving: Serving,
                                                         tmp_path: Path) -> None:
    """A job the daemon cannot learn (the goal walled off) fails at once: ``teach`` exits 1
    naming the reason, and the daemon serves on. A job breaking the daemon's rules (generations
    above the cap) is refused by ``teach`` itself in one line, exit 2, with the same message."""
    demo = tmp_path / "demo.csv"
    demo.write_text("0,0\n1,0\n2,0\n3,0\n4,0\n")
    arena = tmp_path / "walled.toml"
    arena.write_text("bounds = [[-1.0, 5.0], [-2.0, 2.0]]\n[[obstacles]]\n"
                     "box = { min = [1.8, -2.5], max = [2.2, 2.5] }\n")
    teach = serving.teach(tracker, "--demo", str(demo), "--arena", str(arena),
                          "--set", "max_iterations=300")
    started = time.monotonic()
    code = teach.wait(90.0)
    took = time.monotonic() - started
    assert code == 1, teach.stderr
    assert "outcome failed (learning failed:" in teach.stdout, (teach.stdout, teach.stderr)
    assert "not reachable" in teach.stderr and "Traceback" not in teach.stderr, teach.stderr
    assert took < 60.0, f"teach took {took:.1f} s to report a failed job"
    refused = run_cli("teach", "--connect", serving.locator, "--generations", "20000",
                      timeout=60.0)
    assert refused.code == 2, refused.stderr
    assert len(refused.stderr_lines) == 1, refused.stderr
    assert "generations: at most 10000 on the daemon, got 20000" in refused.stderr
    assert serving.proc.popen.poll() is None and len(node_pids(serving.proc.pid)) == 2
    serving.stop()


def test_ctrl_c_on_teach_cancels_its_job_and_stops_the_robot(tracker: ProcessTracker,
                                                            serving: Serving) -> None:
    """SIGINT to ``teach`` while its job drives: the job is cancelled on the daemon (outcome
    ``cancelled``, null numbers, the reason), the robot's last command is a stop, exit 130."""
    teach = serving.teach(tracker)
    job = job_id_of(teach)
    poses: list[Any] = []
    with Bus.open(Endpoint(serving.locator).client_config(), "epuck", source="watch") as bus:
        bus.subscribe_typed("exec/pose", poses.append)
        assert wait_until(lambda: len(poses) > 5, 90.0), teach.stderr
    teach.popen.send_signal(signal.SIGINT)
    assert teach.wait(30.0) == 130, teach.stderr
    assert "cancelling job" in teach.stderr
    assert "outcome cancelled" in teach.stdout, teach.stdout
    serving.stop()
    session = read_session(serving.log_dir)
    results = [r for r in session.values(key("exec/result")) if r["job"] == job]
    assert len(results) == 1 and results[0]["outcome"] == "cancelled", results
    assert results[0]["fitness"] is None and "robot stopped" in results[0]["detail"]
    assert session.values(key("cmd/wheels"))[-1]["left"] == 0
    assert session.values(key("cmd/wheels"))[-1]["right"] == 0
    truth = session.summary()["node_reports"]["link"]["sim_truth"]
    assert truth["actual_speeds"] == [0.0, 0.0]


def test_teach_cancel_of_a_queued_job(tracker: ProcessTracker, serving: Serving) -> None:
    """``teach --cancel JOB`` on a job waiting behind another: it is answered ``cancelled`` at
    once, never runs, and the running job is untouched. (The running job learns long enough
    that the second one is still waiting however slowly the clients start.)"""
    first = serving.teach(tracker, "--generations", "10000")
    first_id = job_id_of(first)
    second = serving.teach(tracker)
    second_id = job_id_of(second)
    cancel = run_cli("teach", "--connect", serving.locator, "--cancel", second_id, timeout=60.0)
    assert cancel.code == 1, cancel.stderr
    assert "outcome cancelled (cancelled before it started)" in cancel.stdout, cancel.stdout
    assert second.wait(30.0) == 1, second.stderr
    assert first.popen.poll() is None, first.stderr  # still running
    stop_first = run_cli("teach", "--connect", serving.locator, "--cancel", first_id,
                         timeout=60.0)
    assert stop_first.code == 1, stop_first.stderr
    assert first.wait(60.0) == 1, first.stderr
    assert "outcome cancelled" in first.stdout, first.stdout
    serving.stop()


def test_teach_with_no_daemon_is_one_line_exit_3() -> None:
    """Nothing listens on the endpoint: one line naming it and what to do, exit 3."""
    port = free_tcp_port()
    result = run_cli("teach", "--connect", f"tcp/127.0.0.1:{port}", timeout=60.0)
    assert result.code == 3, result.stderr
    assert len(result.stderr_lines) == 1, result.stderr
    assert f"tcp/127.0.0.1:{port}" in result.stderr
    assert "epuck-hil run --serve" in result.stderr


def test_replayed_messages_never_actuate(tracker: ProcessTracker, serving: Serving) -> None:
    """Messages marked replayed (``cmd/wheels``, ``job/request``) on a serving daemon's keys:
    no wheel command reaches the wire, no job runs, the recorder does not take them in, and the
    daemon does not start a second log."""
    with Bus.open(Endpoint(serving.locator).client_config(), "epuck", source="replay") as bus:
        # a learner token, so that commands would be obeyed if they were not marked
        bus.declare_liveliness("learner")
        pub = bus.publisher("cmd/wheels")
        assert wait_for_subscriber(pub, 10.0)
        time.sleep(0.5)
        for i in range(50):
            bus.publish("cmd/wheels", messages.WheelCommand(t_ns=time.time_ns(), seq=i,
                                                            left=500.0, right=500.0),
                        replayed=True)
            time.sleep(0.01)
        request = messages.from_dict(JobRequest, {
            "job": "replayed1", "demonstrations": [{"name": "sine"}], "arena": None,
            "parameters": {"generations": 1, "population": 10, "selected": 5},
            "scale": 0.05, "seed": 0, "mode": "improved"})
        results: list[ExecResult] = []
        bus.subscribe_typed("exec/result", results.append)
        bus.publish("job/request", request, replayed=True)
        time.sleep(3.0)
        assert results == []
    serving.stop()
    logs = sorted(serving.log_dir.glob("*.mcap"))
    assert len(logs) == 1, logs
    log = read_log(logs[0])
    assert log.count(key("cmd/wheels")) == 0 and log.count(key("job/request")) == 0
    truth = log.summary()["node_reports"]["link"]
    assert truth["stats"].get("received_commands", 0) == 0, truth["stats"]
    wire = [w["tx"] for w in log.values(key("link/wire"))]
    assert not [tx for tx in wire if "500" in tx], wire[:5]


