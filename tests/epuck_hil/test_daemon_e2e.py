"""End-to-end tests of the daemon: ``epuck-hil run`` as a user starts it, against simulated robots.

Every test starts real processes (``python -m epuck_hil …``), tracks them by pid and kills any
leftover in teardown. EDA sizes are small where learning quality is not the point. The figures the
issue asks for (executed fitness, final error on the floor, stop latency after SIGKILL, recover
loss) are printed with ``-s`` and asserted against the issue's limits.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from epuck_hil import cli, messages
from epuck_hil.bus import free_tcp_port
from learner.demos import builtin_demo
from tests.helpers.daemon import (
    ProcessTracker,
    alive,
    children_of,
    epuck_hil_argv,
    floor_error,
    moving_since,
    multicast_groups,
    node_pids,
    only_log,
    read_events,
    read_log,
    socket_kinds,
    socket_violations,
    speeds_at_end,
    stopped_at,
    wait_for,
)

# the timing-sensitive daemon runs (stop latency, rates) share one xdist worker: two of
# them at once (8 processes on 2 cores) starve the simulator and measure the machine
pytestmark = [pytest.mark.timeout(170), pytest.mark.xdist_group("daemon")]

ROBOT = "epuck"
SMALL_EDA = ("--generations", "12", "--population", "40")
"""Enough learning for an executed fitness ≥ 0.9 on the sine, in a few seconds."""
SHORT_DRIVE = ("--scale", "0.03")
"""The sine 19 cm long instead of 31 cm: a shorter drive where the scale is not the point."""
TINY_EDA = ("--generations", "2", "--population", "20", "--selected", "5")
"""Where learning quality is not the point (kill tests): get to driving fast."""
FOXGLOVE_TOPICS = ("/viz/scene", "/viz/pose", "/viz/log")
GOAL_TOLERANCE_M = 0.01
STOP_LATENCY_S = 0.5
RECOVER_LOSS_S = 0.25


def topic(suffix: str) -> str:
    """The full bus key of a suffix for the default robot."""
    return messages.key(ROBOT, suffix)


# ------------------------------------------------------------------------------------ running


@dataclass
class Watched:
    """A finished ``epuck-hil run`` and what was seen of its processes while it ran."""

    code: int
    stderr: str
    stdout: str
    log_dir: Path
    duration_s: float
    samples: int = 0
    roles: dict[str, int] = field(default_factory=dict)
    violations: list[str] = field(default_factory=list)
    kinds: dict[str, Counter[str]] = field(default_factory=dict)
    new_groups: set[str] = field(default_factory=set)


def run_watched(tracker: ProcessTracker, log_dir: Path, *args: str,
                timeout: float = 120.0) -> Watched:
    """Run ``epuck-hil run --log-dir LOG_DIR ARGS…``, sampling the sockets of the supervisor and
    both nodes every 0.1 s while all three are up; return the outcome."""
    baseline = multicast_groups()
    started = time.monotonic()
    proc = tracker.start(epuck_hil_argv("run", "--log-dir", str(log_dir), *args))
    proc.start_readers()
    watched = Watched(0, "", "", log_dir, 0.0)
    deadline = started + timeout
    while proc.popen.poll() is None and time.monotonic() < deadline:
        roles = tracker.track_children(proc.pid)
        if len(roles) == 2:
            watched.roles = roles
            for role, pid in (("supervisor", proc.pid), *roles.items()):
                if not alive(pid):
                    continue
                watched.violations += socket_violations(pid)
                watched.kinds.setdefault(role, Counter()).update(socket_kinds(pid))
                watched.new_groups |= multicast_groups(pid) - baseline
            watched.samples += 1
        time.sleep(0.1)
    watched.code = proc.wait(max(1.0, deadline - time.monotonic()))
    watched.duration_s = time.monotonic() - started
    watched.stderr, watched.stdout = proc.stderr, proc.stdout
    return watched


def schema_violations(log: Any) -> list[str]:
    """Messages of the log that do not validate against their channel's JSON Schema."""
    validators: dict[str, Any] = {}
    problems = []
    for topic_name, schema_name, schema_data, data, _t in log.messages:
        if not schema_name:
            problems.append(f"{topic_name}: message on a channel without a schema")
            continue
        validator = validators.get(schema_name)
        if validator is None:
            schema = json.loads(schema_data)
            cls = jsonschema.validators.validator_for(schema)
            cls.check_schema(schema)
            validator = validators[schema_name] = cls(schema)
        errors = list(validator.iter_errors(json.loads(data)))
        if errors:
            problems.append(f"{topic_name} ({schema_name}): {errors[0].message}")
    return problems


def check_job_log(watched: Watched, *, dialect: str) -> dict[str, Any]:
    """The must-show checks on a finished job-mode log; returns figures for the caller."""
    assert watched.code == 0, f"exit code {watched.code}; stderr:\n{watched.stderr}"
    path = only_log(watched.log_dir)
    log = read_log(path)  # make_reader(validate_crcs=True), every message
    # channels: the design's key table and the Foxglove ones
    # a clean run records no fault (an orderly stop is not one) and cancels nothing
    quiet = {topic("fault"), topic("job/cancel")}
    expected = {topic(s) for s in messages.KEYS} - quiet | set(FOXGLOVE_TOPICS)
    assert expected <= log.channels, f"missing channels: {sorted(expected - log.channels)}"
    assert not quiet & log.channels, log.values(topic("fault"))
    for name in expected:
        assert log.count(name) > 0, f"no message on {name}"
    # every JSON message validates against its channel's schema
    problems = schema_violations(log)
    assert not problems, f"{len(problems)} invalid messages, first: {problems[:3]}"
    # the nodes' reports in the metadata equal what the log holds
    summary = log.summary()
    reports = summary["node_reports"]
    assert set(reports) == {"link", "learner"}, reports
    assert summary["node_exit_codes"] == {"learner": 0, "link": 0}, summary
    published: Counter[str] = Counter()
    for report in reports.values():
        assert report is not None, reports
        published.update(report["published"])
        assert report["malformed"] == 0, report
    assert reports["learner"]["published"]["learner/generation"] > 0
    for suffix, node in (("learner/generation", "learner"), ("cmd/wheels", "learner"),
                         ("link/encoders", "link")):
        assert reports[node]["published"][suffix] == log.count(topic(suffix)), (
            f"{suffix}: {node} reports {reports[node]['published'][suffix]}, "
            f"log holds {log.count(topic(suffix))}")
    for suffix, n in published.items():
        assert log.count(topic(suffix)) == n, f"{suffix}: published {n}, logged "\
                                              f"{log.count(topic(suffix))}"
    params = log.values(topic("job/request"))[0]["parameters"]
    assert 0 < log.count(topic("learner/generation")) <= params["generations"]
    status = log.values(topic("link/status"))
    assert {s["dialect"] for s in status if s["connected"]} == {dialect}
    # the executed path, scored against the demonstration
    result = log.values(topic("exec/result"))[-1]
    assert result["outcome"] == "reached", result
    assert result["fitness"] >= 0.9, f"executed fitness {result['fitness']:.3f}"
    assert summary["executed_fitness"] == pytest.approx(result["fitness"])
    # the run prints where the log went and both fitness values
    # results on stdout, progress on stderr; learned after the last generation line
    assert f"log written to {path}" in watched.stdout, watched.stdout
    assert "executed fitness" in watched.stdout and "learned fitness" in watched.stdout
    assert "log written to" not in watched.stderr and "executed fitness" not in watched.stderr
    progress = watched.stderr.splitlines()
    last_generation = max(i for i, line in enumerate(progress) if line.startswith("generation"))
    learned_at = next(i for i, line in enumerate(progress) if line.startswith("learned: fitness"))
    assert learned_at > last_generation, progress
    assert any(line.startswith("driving: ") and "of the path" in line for line in progress)
    return {"log": log, "summary": summary, "result": result}


def check_ground_truth(figures: dict[str, Any], pose: list[float],
                       actual_speeds: list[float], goal: list[float] | None = None) -> float:
    """Within 1 cm of the goal (the sine's, unless given) on the floor, and stopped; returns the
    true final error (m)."""
    log = figures["log"]
    learned = log.values(topic("learner/result"))[-1]
    job = log.values(topic("job/request"))[-1]
    goal = builtin_demo("sine").points[-1] if goal is None else goal
    error = floor_error(pose, learned["path"], job["scale"], list(goal))
    assert list(actual_speeds) == [0, 0], f"robot still driving: {actual_speeds}"
    assert error <= GOAL_TOLERANCE_M, f"robot ended {error * 1000:.1f} mm from the goal"
    return error


def check_sockets(watched: Watched) -> None:
    """Every socket of the three processes on loopback TCP (or unix); no UDP, no multicast."""
    assert watched.samples >= 3, f"only {watched.samples} socket samples taken during the run"
    assert set(watched.kinds) == {"supervisor", "link", "learner"}, watched.kinds
    for role, kinds in watched.kinds.items():
        assert kinds["tcp"] + kinds["tcp6"] + kinds["unix"] > 0, f"{role}: no socket seen {kinds}"
        for table in ("udp", "udp6", "udplite", "udplite6", "raw", "raw6"):
            assert kinds[table] == 0, f"{role}: {kinds[table]} {table} sockets"
    assert not watched.violations, watched.violations[:5]
    assert not watched.new_groups, f"multicast groups joined during the run: {watched.new_groups}"


def report(name: str, **figures: Any) -> None:
    """Print measured figures (visible with ``pytest -s``)."""
    text = "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in figures.items())
    print(f"\n[e2e {name}] {text}")


# -------------------------------------------------------------------------------- must-shows


def test_job_on_the_simulated_robot(tracker: ProcessTracker, tmp_path: Path) -> None:
    """``run --demo sine`` on ``epucksim://`` (20 ms latency): log complete, counts match, fitness
    ≥ 0.9, the true robot within 1 cm of the goal and stopped; sockets loopback only."""
    watched = run_watched(tracker, tmp_path / "logs", "--demo", "sine", *SMALL_EDA)
    figures = check_job_log(watched, dialect="epuck1")
    truth = figures["summary"]["node_reports"]["link"]["sim_truth"]
    assert truth is not None, "the link node's report carries no sim_truth"
    error = check_ground_truth(figures, truth["pose"], truth["actual_speeds"])
    check_sockets(watched)
    report("epucksim", executed_fitness=figures["result"]["fitness"], true_error_m=error,
           odometry_error_m=figures["result"]["final_error_m"], duration_s=watched.duration_s,
           sockets=dict(sum(watched.kinds.values(), Counter())))


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_job_on_the_pty_simulator(tracker: ProcessTracker, pty_sim: Any, tmp_path: Path,
                                  dialect: str) -> None:
    """The same job against ``epuck-hil sim``'s pseudo-terminal; ground truth from its events."""
    sim = pty_sim("--dialect", dialect)
    watched = run_watched(tracker, tmp_path / "logs", "--port", sim.path, "--demo", "sine",
                          *SMALL_EDA, *SHORT_DRIVE)
    figures = check_job_log(watched, dialect=dialect)
    assert sim.stop() == 130
    events = read_events(sim.events)
    final = events[-1]
    assert final["kind"] == "final", final
    assert final["dialect"] == dialect
    error = check_ground_truth(figures, final["pose"], final["actual_speeds"])
    assert speeds_at_end(events) == [0, 0]
    check_sockets(watched)
    report(f"pty-{dialect}", executed_fitness=figures["result"]["fitness"], true_error_m=error,
           duration_s=watched.duration_s)


def test_job_with_the_epuck2_dialect(tracker: ProcessTracker, tmp_path: Path) -> None:
    """The same job on ``epucksim://?dialect=epuck2``."""
    watched = run_watched(tracker, tmp_path / "logs", "--port", "epucksim://?dialect=epuck2",
                          "--demo", "sine", *SMALL_EDA, *SHORT_DRIVE)
    figures = check_job_log(watched, dialect="epuck2")
    truth = figures["summary"]["node_reports"]["link"]["sim_truth"]
    error = check_ground_truth(figures, truth["pose"], truth["actual_speeds"])
    report("epucksim-epuck2", executed_fitness=figures["result"]["fitness"], true_error_m=error)


def closed_loop(shape: str, n: int = 160) -> list[tuple[float, float]]:
    """A closed demonstration (start = goal): a circle of radius 1.5 units, or a figure eight
    1.5 × 0.75 units that starts at a lobe's tip and crosses itself at the origin."""
    points = []
    for i in range(n + 1):
        t = 2 * math.pi * i / n
        if shape == "circle":
            points.append((1.5 * math.cos(t) - 1.5, 1.5 * math.sin(t)))
        else:
            points.append((1.5 * math.cos(t), 0.75 * math.sin(2 * t)))
    points[-1] = points[0]
    return points


@pytest.mark.parametrize("shape", ["circle", "figure-eight"])
def test_closed_loop_on_the_simulated_robot(tracker: ProcessTracker, tmp_path: Path,
                                            shape: str) -> None:
    """A closed demonstration driven on ``epucksim://``: executed fitness ≥ 0.9, the true robot
    back within 1 cm of where it started, stopped."""
    points = closed_loop(shape)
    demo = tmp_path / f"{shape}.csv"
    demo.write_text("".join(f"{x:.6f},{y:.6f}\n" for x, y in points))
    watched = run_watched(tracker, tmp_path / "logs", "--demo", str(demo), *SMALL_EDA)
    figures = check_job_log(watched, dialect="epuck1")
    truth = figures["summary"]["node_reports"]["link"]["sim_truth"]
    error = check_ground_truth(figures, truth["pose"], truth["actual_speeds"],
                               goal=list(points[-1]))
    report(f"closed-{shape}", executed_fitness=figures["result"]["fitness"], true_error_m=error)


def _start_and_wait_driving(tracker: ProcessTracker, sim: Any, log_dir: Path,
                            *extra: str) -> tuple[Any, dict[str, int]]:
    """Start a job on the pty simulator and return once the wheels have turned for a while."""
    proc = tracker.start(epuck_hil_argv("run", "--port", sim.path, "--log-dir", str(log_dir),
                                        "--demo", "sine", *TINY_EDA, *extra))
    proc.start_readers()
    moving = wait_for(lambda: moving_since(read_events(sim.events)) or proc.popen.poll(), 90.0,
                      interval=0.05)
    assert moving and proc.popen.poll() is None, f"never drove; stderr:\n{proc.stderr}"
    time.sleep(0.8)  # well inside the ~9 s drive
    roles = tracker.track_children(proc.pid)
    assert set(roles) == {"link", "learner"}, roles
    assert proc.popen.poll() is None
    return proc, roles


def test_sigkill_of_the_learner_stops_the_robot(tracker: ProcessTracker, pty_sim: Any,
                                                tmp_path: Path) -> None:
    """SIGKILL of the learner mid-execution: the robot stops within 0.5 s, the supervisor exits 1
    with a clear message, and the log up to that moment is a finished, readable file."""
    sim = pty_sim()
    proc, roles = _start_and_wait_driving(tracker, sim, tmp_path / "logs")
    kill_ns = time.time_ns()
    kill_t = time.monotonic()
    os.kill(roles["learner"], signal.SIGKILL)
    code = proc.wait(30.0)
    assert code == 1, f"exit code {code}; stderr:\n{proc.stderr}"
    assert "the learner node was killed by SIGKILL before the job finished" in proc.stderr, \
        proc.stderr
    assert wait_for(lambda: not alive(roles["link"]), 5.0), "link node outlived the supervisor"
    sim.stop()
    events = read_events(sim.events)
    stop_t = stopped_at(events, kill_t)
    assert stop_t is not None, "the robot never stopped after the learner was killed"
    latency = stop_t - kill_t
    assert latency <= STOP_LATENCY_S, f"robot stopped {latency:.3f} s after the kill"
    later = [e for e in events if e.get("kind") == "speeds" and e["t"] > stop_t
             and any(e["detail"]["actual"])]
    assert not later, f"the robot drove again after stopping: {later[:2]}"
    # the log: finished (summary, footer), CRCs fine, poses right up to the kill
    log = read_log(only_log(tmp_path / "logs"))
    poses = [m for m in log.messages if m[0] == topic("exec/pose")]
    assert poses, "no exec/pose before the kill"
    gap = (kill_ns - poses[-1][4]) / 1e9
    assert gap < 0.5, f"last exec/pose {gap:.3f} s before the kill"
    summary = log.summary()
    assert summary["exit_code"] == 1
    assert summary["node_exit_codes"]["learner"] == -signal.SIGKILL
    assert not schema_violations(log)
    assert log.count(topic("exec/result")) == 0
    report("sigkill-learner", stop_latency_s=latency, last_pose_before_kill_s=gap)


def test_kill9_of_the_supervisor_leaves_a_recoverable_log(tracker: ProcessTracker,
                                                          pty_sim: Any, tmp_path: Path) -> None:
    """``kill -9`` of the supervisor: the orphaned nodes stop the robot and exit by themselves,
    and ``epuck-hil recover`` restores all but the last ≤ 0.25 s of messages."""
    sim = pty_sim()
    proc, roles = _start_and_wait_driving(tracker, sim, tmp_path / "logs")
    kill_ns = time.time_ns()
    kill_t = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(10.0) == -signal.SIGKILL
    gone = wait_for(lambda: not any(alive(p) for p in roles.values()), 8.0, interval=0.05)
    exit_s = time.monotonic() - kill_t
    assert gone, f"orphaned nodes still running after 8 s: " \
                 f"{[r for r, p in roles.items() if alive(p)]}"
    sim.stop()
    events = read_events(sim.events)
    stop_t = stopped_at(events, kill_t)
    assert stop_t is not None, "the orphaned link node did not stop the robot"
    assert speeds_at_end(events) == [0, 0]
    stop_latency = stop_t - kill_t
    assert stop_latency <= STOP_LATENCY_S, f"robot stopped {stop_latency:.3f} s after the kill"
    # the killed log is not finished; recover salvages it
    killed = only_log(tmp_path / "logs")
    out = tmp_path / "recovered.mcap"
    recovered = subprocess.run(epuck_hil_argv("recover", str(killed), "-o", str(out)),
                               capture_output=True, text=True, timeout=60)
    assert recovered.returncode == 0, recovered.stderr
    log = read_log(out)
    assert log.messages, "nothing recovered"
    last = max(m[4] for m in log.messages)
    loss = (kill_ns - last) / 1e9
    assert loss <= RECOVER_LOSS_S, f"recovered log ends {loss:.3f} s before the kill"
    assert log.count(topic("exec/pose")) > 0 and log.count(topic("learner/generation")) > 0
    assert not schema_violations(log)
    report("kill9-supervisor", recover_loss_s=loss, robot_stop_latency_s=stop_latency,
           nodes_gone_after_s=exit_s, recovered_messages=len(log.messages))


# ------------------------------------------------------------------------------- the CLI


def test_run_without_arguments_runs_the_sine_job(tracker: ProcessTracker,
                                                 tmp_path: Path) -> None:
    """``epuck-hil run`` (only ``--log-dir``) runs the sine job on the simulated robot."""
    watched = run_watched(tracker, tmp_path / "logs", timeout=150.0)
    figures = check_job_log(watched, dialect="epuck1")
    job = figures["log"].values(topic("job/request"))[0]
    assert [d["name"] for d in job["demonstrations"]] == ["sine"]
    assert figures["log"].metadata.get("port") == "epucksim://"
    report("no-arguments", executed_fitness=figures["result"]["fitness"],
           learned_fitness=figures["summary"]["learned_fitness"], duration_s=watched.duration_s)


def test_missing_demo_file_exits_2_and_starts_nothing(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """``--demo /nonexistent.csv``: exit 2, one line on stderr, no process, no log."""
    done = subprocess.run(epuck_hil_argv("run", "--demo", "/nonexistent.csv", "--log-dir",
                                         str(tmp_path / "logs")),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "/nonexistent.csv" in lines[0], done.stderr
    assert not (tmp_path / "logs").exists()

    def no_process(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError(f"a process was started: {args}")

    monkeypatch.setattr(subprocess, "Popen", no_process)
    assert cli.main(["run", "--demo", "/nonexistent.csv", "--log-dir",
                     str(tmp_path / "logs2")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_missing_port_exits_3(tracker: ProcessTracker, tmp_path: Path) -> None:
    """``--port /dev/does-not-exist``: exit 3 with a message naming the port; nothing left over."""
    proc = tracker.start(epuck_hil_argv("run", "--port", "/dev/does-not-exist", "--log-dir",
                                        str(tmp_path / "logs"), *TINY_EDA))
    proc.start_readers()
    seen: set[int] = set()
    deadline = time.monotonic() + 60
    while proc.popen.poll() is None and time.monotonic() < deadline:
        seen.update(children_of(proc.pid))
        tracker.pids.update(seen)
        time.sleep(0.05)
    code = proc.wait(5.0)
    assert code == 3, f"exit code {code}; stderr:\n{proc.stderr}"
    last = proc.stderr.strip().splitlines()
    assert any("/dev/does-not-exist" in line and "cannot be opened" in line for line in last), \
        proc.stderr
    assert not [p for p in seen if alive(p)], "node processes left running"
    read_log(only_log(tmp_path / "logs"))  # a finished log even so


def test_serve_mode_teach_and_sigint(tracker: ProcessTracker, tmp_path: Path) -> None:
    """``run --serve`` + ``teach`` completes a job (exit 0) in a log of its own; SIGINT then exits
    130 with every log finished."""
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    server = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--log-dir",
                                          str(tmp_path / "logs")))
    server.start_readers()
    assert wait_for(lambda: "serving jobs" in server.stderr or server.popen.poll() is not None,
                    30.0), server.stderr
    assert wait_for(lambda: len(node_pids(server.pid)) == 2, 30.0)
    tracker.track_children(server.pid)
    teach = tracker.start(epuck_hil_argv("teach", "--connect", locator, "--demo", "sine",
                                         *SMALL_EDA, *SHORT_DRIVE))
    teach.start_readers()
    code = teach.wait(120.0)
    assert code == 0, f"teach exit code {code}; stderr:\n{teach.stderr}"
    assert "executed fitness" in teach.stdout
    assert server.popen.poll() is None, "the serving daemon exited after one job"
    roles = tracker.track_children(server.pid)
    server.popen.send_signal(signal.SIGINT)
    assert server.wait(30.0) == 130, server.stderr
    assert wait_for(lambda: not any(alive(p) for p in roles.values()), 5.0)
    # one file for the start-up, one for the job (each finished on its own, linked by name)
    start, job_log = (read_log(p) for p in sorted((tmp_path / "logs").glob("*.mcap")))
    assert not start.values(topic("job/request")) and start.values(topic("link/status"))
    assert start.metadata["next_log"] == job_log.path.name
    assert job_log.metadata["previous_log"] == start.path.name
    (request,) = job_log.values(topic("job/request"))
    assert job_log.metadata["job"] == request["job"]
    assert job_log.values(topic("link/status")), "the link state is carried into the job's log"
    result = job_log.values(topic("exec/result"))
    assert len(result) == 1 and result[0]["outcome"] == "reached", result
    assert result[0]["fitness"] >= 0.9
    summary = job_log.summary()
    assert summary["exit_code"] == 130
    assert summary["logs"] == [str(start.path), str(job_log.path)]
    assert f"recording to {job_log.path}" in server.stderr


def test_every_command_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    """``epuck-hil COMMAND --help`` works for every command (and the entry point itself)."""
    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command")
    names = sorted(subparsers.choices)  # type: ignore[union-attr]
    assert {"run", "teach", "learn", "sim", "link", "learner", "recover", "info"} <= set(names)
    for name in names:
        with pytest.raises(SystemExit) as exit_info:
            cli.main([name, "--help"])
        assert exit_info.value.code == 0, name
        assert "usage:" in capsys.readouterr().out, name
    done = subprocess.run(epuck_hil_argv("--help"), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and all(n in done.stdout for n in names), done


def test_socket_probe_sees_udp_and_wildcard_binds() -> None:
    """The socket check is not vacuous: it flags a UDP socket and a TCP socket on 0.0.0.0."""
    import socket

    pid = os.getpid()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as loop:
        loop.bind(("127.0.0.1", 0))
        loop.listen()
        assert socket_violations(pid) == []
        assert socket_kinds(pid)["tcp"] >= 1
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            udp.bind(("127.0.0.1", 0))
            assert any("udp socket" in v for v in socket_violations(pid))
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as wild:
            wild.bind(("0.0.0.0", 0))
            wild.listen()
            assert any("tcp socket 00000000" in v for v in socket_violations(pid))
