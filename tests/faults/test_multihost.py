"""The multi-host recipe on loopback: a TLS hub with mutual TLS (the learner node), the link node
under its watchdog next to a simulated robot on a pty, ``record`` and ``teach`` joining with their
own client certificates (the ``docs/zenoh-config/`` examples). A job reaches the goal and its log
is complete; then the link node is SIGKILLed while the robot drives: the watchdog's ``S`` reaches
the robot's wire (the simulator's events), the node is restarted and the next job reaches the
goal, its log complete too; ``status`` and ``teach --robot`` over TLS."""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from epuck_hil.bus import free_tcp_port
from epuck_hil.logs.reader import open_log
from tests.faults.conftest import run_cli
from tests.helpers.daemon import (
    Proc,
    ProcessTracker,
    children_of,
    epuck_hil_argv,
    read_events,
    speeds_at_end,
    wait_for,
)
from tests.helpers.tls import example, make_test_certs, needs_openssl

pytestmark = [needs_openssl, pytest.mark.timeout(420), pytest.mark.xdist_group("daemon")]

ROBOT = "r1"
EDA = ("--generations", "3", "--population", "20")
S_LATENCY_LIMIT_S = 2.0
"""What the test asserts of the watchdog's ``S`` after the kill (the target is 0.5 s; the figure
measured is printed: on a machine at load 4 on 2 cores the test must still hold)."""


def _client_config(directory: Path, port: int, certs: Path, name: str) -> Path:
    """The link example with the certificate of ``name`` (mutual TLS: one per client)."""
    (directory / name).mkdir()
    return example("multihost-tls-link.json5", directory / name, port, certs,
                   edit=lambda t: t.replace("/link.pem", f"/{name}.pem")
                   .replace("/link.key", f"/{name}.key"))


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _teach(tracker: ProcessTracker, config: Path, timeout: float = 240.0) -> Proc:
    proc = tracker.start(epuck_hil_argv("teach", "--zenoh-config", str(config), "--robot", ROBOT,
                                        "--timeout", str(timeout), *EDA))
    proc.start_readers()
    return proc


def _moving_after(events_path: Path, after: float) -> float | None:
    for event in read_events(events_path):
        if (event.get("kind") == "speeds" and event["t"] >= after
                and any(event["detail"]["actual"])):
            return float(event["t"])
    return None


def _stop_after(events_path: Path, after: float) -> dict[str, Any] | None:
    """The first ``S`` on the robot's wire after ``after`` that stopped both wheels."""
    for event in read_events(events_path):
        detail = event.get("detail", {})
        if (event.get("kind") == "speeds" and event["t"] >= after
                and detail.get("source") == "S" and not any(detail["actual"])):
            return event
    return None


def _job_logs(log_dir: Path) -> dict[str, Path]:
    """The finished files of ``log_dir`` that hold a job, by job id."""
    found: dict[str, Path] = {}
    for path in sorted(log_dir.glob("*.mcap")):
        log = open_log(path, allow_incomplete=True)
        if log.complete and log.counts.get(f"epuck/{ROBOT}/job/request"):
            found[log.metadata["job"]] = path
    return found


def _info(path: Path) -> dict[str, Any]:
    result = run_cli("info", "--json", str(path), timeout=60)
    assert result.code == 0, result.stderr
    return json.loads(result.stdout)  # type: ignore[no-any-return]


def _job_id(teach: Proc) -> str:
    assert wait_for(lambda: "submitted job" in teach.stderr or teach.popen.poll() is not None,
                    60.0), teach.stderr
    assert "submitted job" in teach.stderr, teach.stderr
    return teach.stderr.split("submitted job ")[1].split()[0]


def test_multihost_recipe_records_and_survives_a_killed_link_node(
        tracker: ProcessTracker, pty_sim: Any, tmp_path: Path) -> None:
    """The recipe end to end, then SIGKILL of the link node while driving (see the module)."""
    (tmp_path / "tls").mkdir()
    certs = make_test_certs(tmp_path / "tls", nodes=("hub", "link", "record", "teach"))
    port = free_tcp_port()
    hub = example("multihost-tls-hub.json5", tmp_path, port, certs)
    link_config = example("multihost-tls-link.json5", tmp_path, port, certs)
    record_config = _client_config(tmp_path, port, certs, "record")
    teach_config = _client_config(tmp_path, port, certs, "teach")
    log_dir = tmp_path / "logs"
    sim = pty_sim()

    learner = tracker.start(epuck_hil_argv("learner", "--zenoh-config", str(hub),
                                           "--robot", ROBOT))
    learner.start_readers()
    # the hub listens before its clients connect (they do not retry)
    assert wait_for(lambda: _listening(port) or learner.popen.poll() is not None, 90.0)
    assert learner.popen.poll() is None, learner.stderr
    record = tracker.start(epuck_hil_argv("record", "--zenoh-config", str(record_config),
                                          "--log-dir", str(log_dir)))
    record.start_readers()
    link = tracker.start(epuck_hil_argv("link", "--zenoh-config", str(link_config),
                                        "--port", sim.path, "--robot", ROBOT))
    link.start_readers()
    assert wait_for(lambda: f"recording {ROBOT} to" in record.stderr
                    or record.popen.poll() is not None, 90.0), (record.stderr, link.stderr,
                                                                learner.stderr)
    assert record.popen.poll() is None, record.stderr

    # a job over mutual TLS, recorded by a recorder that is not the hub
    first = _teach(tracker, teach_config)
    first_id = _job_id(first)
    assert first.wait(300.0) == 0, (first.stderr, learner.stderr, link.stderr)
    assert "outcome reached" in first.stdout, first.stdout

    # the next job: SIGKILL the link node (the watchdog's child) while the robot drives
    node = wait_for(lambda: children_of(link.pid), 10.0)
    assert len(node) == 1, node
    node_pid = node[0]
    tracker.track(node_pid)
    submitted = time.monotonic()
    second = _teach(tracker, teach_config)
    _job_id(second)
    assert wait_for(lambda: _moving_after(sim.events, submitted), 240.0), second.stderr
    time.sleep(0.5)  # driving, commands flowing
    killed = time.monotonic()
    os.kill(node_pid, signal.SIGKILL)
    stop = wait_for(lambda: _stop_after(sim.events, killed), 15.0)
    assert stop is not None, (link.stderr, read_events(sim.events)[-5:])
    latency_s = stop["t"] - killed
    print(f"\n[multihost] S on the wire {latency_s * 1000:.0f} ms after SIGKILL of the link node "
          f"(target 500 ms, asserted < {S_LATENCY_LIMIT_S * 1000:.0f} ms)")
    assert latency_s < S_LATENCY_LIMIT_S, latency_s
    assert wait_for(lambda: "emergency stop sent on" in link.stderr, 10.0), link.stderr
    assert wait_for(lambda: [c for c in children_of(link.pid) if c != node_pid], 30.0), \
        link.stderr
    tracker.track_children(link.pid)
    assert "restarting the link node" in link.stderr, link.stderr
    assert second.wait(300.0) in (0, 1), second.stderr  # it may fail: its robot was lost

    # status over TLS sees the restarted node up: the robot, its link, both nodes
    rows: list[dict[str, Any]] = []

    def link_up() -> bool:
        status = run_cli("status", "--zenoh-config", str(teach_config), "--json", timeout=60)
        assert status.code == 0, status.stderr
        rows[:] = json.loads(status.stdout)
        return bool(rows) and bool(rows[0]["link_up"])

    assert wait_for(link_up, 120.0, interval=0.5), (rows, link.stderr)
    (row,) = rows
    assert row["robot"] == ROBOT and row["nodes"] == ["learner", "link"], row
    assert row["dialect"] == "epuck1" and row["rate_hz"], row

    # the restarted node drives the next job to the goal
    third = _teach(tracker, teach_config)
    third_id = _job_id(third)
    assert third.wait(300.0) == 0, (third.stderr, learner.stderr, link.stderr)
    assert "outcome reached" in third.stdout, third.stdout

    # teach for a robot without a learner says which robots have one
    stranger = run_cli("teach", "--zenoh-config", str(teach_config), "--robot", "r2", *EDA,
                       timeout=90)
    assert stranger.code == 1, stranger.stderr
    assert stranger.stderr_lines[-1] == (  # after the config's summary line, if any
        f"epuck-hil teach: no learner node for robot r2 on {teach_config} (learners serve "
        f"{ROBOT}: pick one with --robot NAME)"), stranger.stderr
    assert "Traceback" not in stranger.stderr

    record.popen.send_signal(signal.SIGTERM)
    assert record.wait(60.0) == 0, record.stderr
    assert "Traceback" not in record.stderr, record.stderr
    logs = _job_logs(log_dir)
    for job in (first_id, third_id):
        assert job in logs, (job, sorted(log_dir.glob("*")))
        info = _info(logs[job])
        assert info["complete"] and info["missing"] == 0, info
        assert info["robot"] == ROBOT and info["executed"]["outcome"] == "reached", info
        assert all(c["topic"].startswith((f"epuck/{ROBOT}/", "/viz/"))
                   for c in info["channels"]), info["channels"]

    link.popen.send_signal(signal.SIGINT)
    assert link.wait(60.0) == 130, link.stderr
    learner.popen.send_signal(signal.SIGINT)
    learner.wait(60.0)
    sim.stop()
    assert speeds_at_end(read_events(sim.events)) == [0, 0]
