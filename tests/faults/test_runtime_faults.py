"""Runtime faults of ``epuck-hil run``: a lossy, slow, dropping or resetting robot link, killed
and signalled processes, and a flood of wheel commands from a stray publisher.

Every case starts the real daemon (``python -m epuck_hil run``) on loopback against a simulated
robot (``epucksim://`` with fault options, or ``epuck-hil sim`` on a pty when the test needs the
robot's ground truth from outside the daemon), tracks every process by pid and kills leftovers in
teardown. Each case checks what happens to the robot, that the log is a finished MCAP file
(read with CRC validation) and the exit code with its message. EDA sizes are tiny: learning
quality is not the point. Figures are printed with ``-s``.
"""

from __future__ import annotations

import codecs
import itertools
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from epuck_hil import messages
from epuck_hil.bus import Bus, Endpoint, free_tcp_port
from firmware_protocol.codec import decode_drive_command
from firmware_protocol.constants import EPUCK1
from learner.demos import builtin_demo
from tests.conftest import PtySim
from tests.faults.conftest import run_cli
from tests.helpers.daemon import (
    LogContents,
    Proc,
    ProcessTracker,
    alive,
    children_of,
    epuck_hil_argv,
    floor_error,
    moving_since,
    node_pids,
    only_log,
    read_events,
    read_log,
    speeds_at_end,
    stopped_at,
    wait_for,
)

# the timing-sensitive daemon runs (stop latency, rates) share one xdist worker: two of
# them at once (8 processes on 2 cores) starve the simulator and measure the machine
pytestmark = [pytest.mark.timeout(150), pytest.mark.xdist_group("daemon")]

ROBOT = "epuck"
EDA = ("--generations", "3", "--population", "20")
"""Small and deterministic (same seed): learning takes well under a second."""
STOP_LATENCY_S = 0.5
GOAL_TOLERANCE_M = 0.01
FOLLOWS_THE_PATH = 0.9
"""Executed fitness of a job that followed its path (the closed-loop runs' bar)."""


def topic(suffix: str) -> str:
    """The full bus key of a suffix for the default robot."""
    return messages.key(ROBOT, suffix)


def report(name: str, **figures: Any) -> None:
    """Print measured figures (visible with ``pytest -s``)."""
    text = "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in figures.items())
    print(f"\n[fault {name}] {text}")


# ---------------------------------------------------------------------------------- running


def run_job(tracker: ProcessTracker, log_dir: Path, port: str, *extra: str,
            timeout: float = 100.0) -> tuple[int, str, LogContents]:
    """``epuck-hil run --demo sine`` on ``port`` to the end: exit code, stderr, finished log."""
    proc = tracker.start(epuck_hil_argv("run", "--port", port, "--log-dir", str(log_dir),
                                        "--demo", "sine", *EDA, *extra))
    proc.start_readers()
    deadline = time.monotonic() + timeout
    while proc.popen.poll() is None and time.monotonic() < deadline:
        tracker.track_children(proc.pid)  # killed by pid in teardown if still alive
        time.sleep(0.2)
    if proc.popen.poll() is None:
        pytest.fail(f"epuck-hil run did not finish in {timeout:.0f} s; stderr:\n{proc.stderr}")
    code = proc.wait(5.0)
    return code, proc.stderr, read_log(only_log(log_dir))  # read_log validates CRCs


def result_of(log: LogContents) -> dict[str, Any]:
    """The job's ``exec/result``."""
    results = log.values(topic("exec/result"))
    assert len(results) == 1, results
    return dict(results[0])


def true_error(log: LogContents) -> float:
    """Distance (m) of the simulated robot's true final position from the goal (epucksim)."""
    truth = log.summary()["node_reports"]["link"]["sim_truth"]
    learned = log.values(topic("learner/result"))[-1]
    job = log.values(topic("job/request"))[-1]
    return floor_error(truth["pose"], learned["path"], job["scale"],
                       list(builtin_demo("sine").points[-1]))


def robot_stopped_at_end(log: LogContents) -> bool:
    """The in-process simulated robot's true wheel speeds were 0 when the link closed."""
    truth = log.summary()["node_reports"]["link"]["sim_truth"]
    return bool(truth is not None and list(truth["actual_speeds"]) == [0, 0])


def sign_changes(log: LogContents) -> int:
    """Sign changes of (right − left) over the job's ``cmd/wheels`` (steering reversals),
    ignoring a dead band of 5 steps/s."""
    signs = []
    for cmd in log.values(topic("cmd/wheels")):
        diff = cmd["right"] - cmd["left"]
        if abs(diff) > 5:
            signs.append(diff > 0)
    return sum(1 for a, b in itertools.pairwise(signs) if a != b)


def states(log: LogContents) -> list[str]:
    """``link/status`` states in order, consecutive repeats collapsed."""
    out: list[str] = []
    for status in log.values(topic("link/status")):
        if not out or out[-1] != status["state"]:
            out.append(status["state"])
    return out


def faults(log: LogContents, kind: str) -> list[dict[str, Any]]:
    """The ``fault`` messages of one kind."""
    return [f for f in log.values(topic("fault")) if f["kind"] == kind]


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One clean job (same seed and EDA sizes as the faulty ones), for comparison."""
    tracker = ProcessTracker()
    try:
        code, stderr, log = run_job(tracker, tmp_path_factory.mktemp("clean"), "epucksim://")
        assert code == 0, stderr
        yield {"fitness": result_of(log)["fitness"], "sign_changes": sign_changes(log),
               "encoders": log.count(topic("link/encoders")), "log": log}
    finally:
        tracker.cleanup()


# ------------------------------------------------------------------------------ the link


def test_dropped_and_corrupted_replies(tracker: ProcessTracker, tmp_path: Path,
                                       clean_run: dict[str, Any]) -> None:
    """5 % of replies dropped, 1 % of bytes corrupted for the whole job: it completes at the goal
    and follows the path (executed fitness ≥ 0.9; how much the faults cost against a clean
    run, ≤ 0.02 over medians, is ``benchmarks/bench_faults.py``: one run's executed fitness
    moves by ±0.02 with the closed loop's timing).

    A lost reply is retried at once after the link's adaptive deadline (binary behind a
    marker, ASCII behind a bare CR), so each fault stalls the readings ~0.1 s."""
    code, stderr, log = run_job(tracker, tmp_path / "logs", "epucksim://?drop=0.05&corrupt=0.01")
    assert code == 0, stderr
    result = result_of(log)
    assert result["outcome"] == "reached"
    assert result["fitness"] >= FOLLOWS_THE_PATH, (
        f"executed fitness {result['fitness']:.3f} (clean {clean_run['fitness']:.3f})")
    assert robot_stopped_at_end(log)
    assert true_error(log) <= GOAL_TOLERANCE_M
    wire = log.values(topic("link/wire"))
    failed = sum(1 for w in wire if not w["ok"])
    assert failed > 0, "no failed transaction: the fault injection did not happen"
    report("drop+corrupt", fitness=result["fitness"], clean=clean_run["fitness"],
           failed_transactions=failed, transactions=len(wire), true_error_m=true_error(log))


def test_bluetooth_latency_and_jitter(tracker: ProcessTracker, tmp_path: Path,
                                      clean_run: dict[str, Any]) -> None:
    """80 ms ± 40 ms latency: the job completes, the follower slows down for the long loop and
    does not oscillate (steering reversals bounded, compared with a clean run)."""
    code, stderr, log = run_job(tracker, tmp_path / "logs",
                                "epucksim://?latency_ms=80&jitter_ms=40")
    assert code == 0, stderr
    result = result_of(log)
    assert result["outcome"] == "reached"
    changes = sign_changes(log)
    assert changes <= max(6, 2 * clean_run["sign_changes"] + 2), (
        f"{changes} steering reversals vs {clean_run['sign_changes']} on a clean run")
    assert result["fitness"] >= clean_run["fitness"] - 0.05, result["fitness"]
    assert robot_stopped_at_end(log)
    assert true_error(log) <= GOAL_TOLERANCE_M
    adapted = log.summary()["node_reports"]["learner"]["adapted"]
    assert adapted["max_speed"] < 600, adapted
    report("latency", fitness=result["fitness"], clean=clean_run["fitness"],
           sign_changes=changes, clean_sign_changes=clean_run["sign_changes"],
           duration_s=result["duration_s"], true_error_m=true_error(log),
           **{f"adapted_{k}": v for k, v in adapted.items()})


def test_disconnect_and_back_after_2s(tracker: ProcessTracker, pty_sim: Any,
                                      tmp_path: Path) -> None:
    """The link drops mid-execution and is back 2 s later (pty simulator, ground truth from its
    events): the robot keeps driving during the outage (as a real one does), the link stops it
    on reconnect, the follower continues from the odometry pose and the job completes; the
    outage shows on ``link/status`` (reconnecting → connected)."""
    sim = pty_sim("--disconnect-at", "2", "--reconnect-after", "2", "--faults-from-motion")
    code, stderr, log = run_job(tracker, tmp_path / "logs", sim.path)
    sim.stop()
    events = read_events(sim.events)
    kinds = [e["kind"] for e in events]
    assert "disconnect" in kinds and "reconnect" in kinds, kinds
    t_disc = next(e["t"] for e in events if e["kind"] == "disconnect")
    t_back = next(e["t"] for e in events if e["kind"] == "reconnect")
    driving = moving_since(events)
    assert driving is not None and driving < t_disc, "the outage was not in the driving phase"
    moving_at_disc = [e for e in events if e["kind"] == "speeds" and e["t"] <= t_disc][-1]
    assert any(moving_at_disc["detail"]["actual"]), "robot not driving when the link dropped"
    assert code == 0, stderr
    result = result_of(log)
    assert result["outcome"] == "reached"
    seen = states(log)
    i = seen.index("reconnecting")
    assert "connected" in seen[i:], seen
    # on reconnect the robot is stopped before it gets any new command
    after = [e for e in events if e["kind"] == "speeds" and e["t"] >= t_back]
    assert after and not any(after[0]["detail"]["actual"]), after[:2]
    # ... within 0.5 s of the link noticing it is back (its S against its connected status)
    status = log.values(topic("link/status"))
    back_ns = next(s["t_ns"] for s in status[status.index(next(
        s for s in status if s["state"] == "reconnecting")):] if s["state"] == "connected")
    stops = [w for w in log.values(topic("link/wire"))
             if w["tx"] == "S\\r" and w["ok"] and w["t_ns"] <= back_ns + 0.5e9]
    assert stops and back_ns - stops[-1]["t_ns"] < 3e9, "no S on reconnect"
    assert speeds_at_end(events) == [0, 0]
    final = events[-1]
    learned = log.values(topic("learner/result"))[-1]
    error = floor_error(final["pose"], learned["path"], log.values(topic("job/request"))[-1]
                        ["scale"], list(builtin_demo("sine").points[-1]))
    assert error <= GOAL_TOLERANCE_M, f"true final error {error * 1000:.1f} mm"
    assert faults(log, "reconnected")
    report("disconnect-2s", outage_s=t_back - t_disc, stopped_after_back_s=after[0]["t"] - t_back,
           fitness=result["fitness"], true_error_m=error, states="→".join(seen))


def test_disconnect_for_good_fails_after_the_budget(tracker: ProcessTracker,
                                                    tmp_path: Path) -> None:
    """The link drops and never comes back: exit 1 after the reconnect budget (3 s), a message
    saying the robot is lost, ``link/status`` ends lost, the log finished."""
    started = time.monotonic()
    code, stderr, log = run_job(tracker, tmp_path / "logs",
                                "epucksim://?disconnect_at=1&faults_from_motion=1",
                                "--reconnect-budget", "3")
    elapsed = time.monotonic() - started
    assert code == 1, stderr
    assert "reconnect budget spent" in stderr and "robot lost" in stderr, stderr
    assert "lost" in states(log)
    lost = faults(log, "link_lost")
    assert lost and "3 s" in lost[-1]["detail"], lost
    results = log.values(topic("exec/result"))
    assert results and results[-1]["outcome"] == "lost", results
    assert log.summary()["exit_code"] == 1
    disc = log.values(topic("link/status"))
    t_rec = next(s["t_ns"] for s in disc if s["state"] == "reconnecting")
    t_lost = next(s["t_ns"] for s in disc if s["state"] == "lost")
    budget_used = (t_lost - t_rec) / 1e9
    assert 3.0 <= budget_used <= 8.0, budget_used
    report("disconnect-for-good", budget_used_s=budget_used, total_s=elapsed)


def test_robot_reset_mid_run(tracker: ProcessTracker, tmp_path: Path) -> None:
    """The robot resets while driving (banner, counters and speeds to 0): the link reports
    ``robot_reset``, keeps the unwrapped counters continuous, the job completes at the goal."""
    code, stderr, log = run_job(tracker, tmp_path / "logs",
                                "epucksim://?reset_at=2&faults_from_motion=1")
    assert code == 0, stderr
    assert faults(log, "robot_reset"), "reset not detected"
    encoders = log.values(topic("link/encoders"))
    raw_drop = [i for i in range(1, len(encoders))
                if encoders[i]["raw_left"] + encoders[i]["raw_right"] + 200
                < encoders[i - 1]["raw_left"] + encoders[i - 1]["raw_right"]]
    assert raw_drop, "the raw counters never went back towards 0"
    i = raw_drop[0]
    before, after = encoders[i - 1], encoders[i]
    for side in ("left", "right"):
        jump = after[side] - before[side]
        assert abs(jump) <= 100, f"unwrapped {side} jumped by {jump} across the reset"
    result = result_of(log)
    assert result["outcome"] == "reached"
    assert robot_stopped_at_end(log)
    blind_m = unseen_motion_m(log, before)
    assert true_error(log) <= GOAL_TOLERANCE_M + blind_m
    report("reset", raw_before=(before["raw_left"], before["raw_right"]),
           raw_after=(after["raw_left"], after["raw_right"]),
           unwrapped=(before["left"], after["left"]), fitness=result["fitness"],
           true_error_m=true_error(log), unseen_motion_m=blind_m)


def unseen_motion_m(log: LogContents, last_before: dict[str, Any]) -> float:
    """How far the wheels can have driven between the last reading before a reset and the reset:
    the counters restart from 0, so those steps are seen by nobody. The reset falls between the
    last reading's request (its counters were sampled after it was sent) and the arrival of the
    first reply that failed; the wheels ran at most at the fastest speed commanded then."""
    wires = log.values(topic("link/wire"))
    t_before = last_before["t_ns"]
    sent = [w for w in wires if w["t_ns"] <= t_before and w["ok"]]
    failed = [w for w in wires if w["t_ns"] > t_before and not w["ok"]]
    assert sent and failed, "no failed transaction after the last reading before the reset"
    start = sent[-1]["t_ns"] / 1e9
    end = failed[0]["t_ns"] / 1e9 + failed[0]["rtt_ms"] / 1e3
    commands = [c for c in log.values(topic("cmd/wheels")) if c["t_ns"] <= failed[0]["t_ns"]]
    fastest = max(abs(v) for c in commands[-3:] for v in (c["left"], c["right"]))
    return fastest * (end - start) * EPUCK1.metres_per_step


# ------------------------------------------------------------------------- processes


def start_driving(tracker: ProcessTracker, sim: PtySim, log_dir: Path,
                  *extra: str) -> tuple[Proc, dict[str, int]]:
    """Start a job on the pty simulator and return once the wheels have turned for a while."""
    proc = tracker.start(epuck_hil_argv("run", "--port", sim.path, "--log-dir", str(log_dir),
                                        "--demo", "sine", *EDA, *extra))
    proc.start_readers()
    moving = wait_for(lambda: moving_since(read_events(sim.events)) or proc.popen.poll(), 60.0,
                      interval=0.05)
    assert moving and proc.popen.poll() is None, f"never drove; stderr:\n{proc.stderr}"
    time.sleep(1.0)
    roles = tracker.track_children(proc.pid)
    assert set(roles) == {"link", "learner"}, roles
    return proc, roles


def test_sigkill_of_the_link_node_emergency_stop(tracker: ProcessTracker, pty_sim: Any,
                                                 tmp_path: Path) -> None:
    """SIGKILL of the link node while driving on a pty: nobody talks to the robot any more, so
    the supervisor opens the port itself and sends ``S`` (robot stopped within 0.5 s); exit 1
    with a message; the log is finished."""
    sim = pty_sim()
    proc, roles = start_driving(tracker, sim, tmp_path / "logs")
    kill_t = time.monotonic()
    os.kill(roles["link"], signal.SIGKILL)
    code = proc.wait(30.0)
    assert code == 1, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "the link node" in line]
    assert len(lines) == 1, proc.stderr
    assert "was killed by SIGKILL before the job finished; emergency stop sent on" in lines[0]
    assert wait_for(lambda: not alive(roles["learner"]), 5.0)
    sim.stop()
    events = read_events(sim.events)
    stop_t = stopped_at(events, kill_t)
    assert stop_t is not None, "the robot never stopped"
    latency = stop_t - kill_t
    assert latency <= STOP_LATENCY_S, f"stopped {latency:.3f} s after the kill"
    assert speeds_at_end(events) == [0, 0]
    log = read_log(only_log(tmp_path / "logs"))
    assert log.summary()["node_exit_codes"]["link"] == -signal.SIGKILL
    assert faults(log, "emergency_stop")
    report("sigkill-link", stop_latency_s=latency)


def info_reads(log_path: Path) -> None:
    """``epuck-hil info --json LOG`` reads the log (exit 0, no traceback)."""
    result = run_cli("info", "--json", str(log_path), timeout=60.0)
    assert result.code == 0 and "Traceback" not in result.stderr, result.stderr


def test_frozen_link_node_is_killed_and_the_robot_stopped(tracker: ProcessTracker,
                                                          pty_sim: Any, tmp_path: Path) -> None:
    """SIGSTOP of the link node while driving on a pty: its heartbeat stops, the supervisor
    notices within 1 s, kills it and sends ``S`` on the port itself; the robot's speeds are 0;
    exit 1 with one line on stderr (``--quiet``); ``info`` reads the log."""
    sim = pty_sim()
    proc, roles = start_driving(tracker, sim, tmp_path / "logs", "--quiet")
    frozen_t = time.monotonic()
    os.kill(roles["link"], signal.SIGSTOP)
    code = proc.wait(30.0)
    assert code == 1, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "the link node sent no heartbeat for" in proc.stderr, proc.stderr
    assert "(frozen): killed it; emergency stop sent on" in proc.stderr, proc.stderr
    detected_s = float(proc.stderr.split("heartbeat for ")[1].split(" s")[0])
    assert detected_s <= 1.0, proc.stderr
    assert wait_for(lambda: not alive(roles["link"]), 5.0)
    sim.stop()
    events = read_events(sim.events)
    stop_t = stopped_at(events, frozen_t)
    assert stop_t is not None, "the robot never stopped"
    assert speeds_at_end(events) == [0, 0]
    latency = stop_t - frozen_t
    assert latency <= 1.0 + STOP_LATENCY_S, f"stopped {latency:.3f} s after the freeze"
    log_path = only_log(tmp_path / "logs")
    log = read_log(log_path)
    assert faults(log, "link_frozen") and faults(log, "emergency_stop")
    info_reads(log_path)
    report("sigstop-link", stop_latency_s=latency, detected_s=detected_s)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_the_supervisor_stops_robot_and_finishes_log(
        tracker: ProcessTracker, pty_sim: Any, tmp_path: Path, signum: int) -> None:
    """SIGTERM / SIGINT of the supervisor while driving: the learner is stopped first (its
    liveliness goes: the link stops the robot at once), then the link (``S`` on shutdown);
    exit 130; the log is finished with the summary's exit code 130."""
    sim = pty_sim()
    proc, roles = start_driving(tracker, sim, tmp_path / "logs")
    sent_t = time.monotonic()
    proc.popen.send_signal(signum)
    code = proc.wait(30.0)
    assert code == 130, proc.stderr
    assert wait_for(lambda: not any(alive(p) for p in roles.values()), 5.0)
    sim.stop()
    events = read_events(sim.events)
    stop_t = stopped_at(events, sent_t)
    assert stop_t is not None and stop_t - sent_t <= STOP_LATENCY_S, (stop_t, sent_t)
    assert speeds_at_end(events) == [0, 0]
    log = read_log(only_log(tmp_path / "logs"))
    assert log.summary()["exit_code"] == 130
    assert "closed" in states(log)
    report(f"{signal.Signals(signum).name}-supervisor", stop_latency_s=stop_t - sent_t)


# ----------------------------------------------------------------------------- the flood


def vm_rss_kb(pid: int) -> int:
    """VmRSS of a process in kB (from /proc/<pid>/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


FLOOD_COUNT = 20_000
"""Wheel commands the stray publisher sends, as fast as it can (a count, not a rate: how fast
depends on the machine)."""
FLOOD_BURST = 1_000
"""Commands per burst of the flood (see the test: the hub's backlog stays one burst)."""
RSS_BOUND_KB = 30_000
"""Growth of the link node's RSS allowed by the flood (it keeps only the newest command)."""


def _drive_command(tx: str) -> tuple[int, int] | None:
    """The wheel speeds a ``link/wire`` transmission (escaped text) set, if any."""
    return decode_drive_command(codecs.escape_decode(tx.encode("ascii"))[0])


def test_flood_of_wheel_commands(tracker: ProcessTracker, tmp_path: Path) -> None:
    """20 000 ``cmd/wheels`` as fast as a stray publisher can send them during a serve-mode
    run: the link keeps reading the step counters meanwhile (readings keep arriving), receives
    every command but applies only the newest (the last D equals the flood's last command, far
    fewer D than commands), its RSS stays within a bound, the command timeout stops the robot
    afterwards, and the recorder logs every one of the flood's messages in a finished log
    after SIGINT. Counts and order only: the flood comes in bursts of 1 000 at full speed, each
    ending in a command of speeds of its own; the next burst starts once the link has driven
    that one (one publisher's messages keep their order), so the hub's backlog stays one burst
    however slow the machine. Zenoh closes a transport whose blocking sends wait 5 s, losing
    what it queued: a backlog of 20 000 on a starved machine would measure the machine."""
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    server = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--log-dir",
                                          str(tmp_path / "logs")))
    server.start_readers()
    assert wait_for(lambda: "serving jobs" in server.stderr or server.popen.poll() is not None,
                    30.0), server.stderr
    assert wait_for(lambda: len(node_pids(server.pid)) == 2, 30.0)
    roles = tracker.track_children(server.pid)
    bus = Bus.open(Endpoint(locator).client_config(), ROBOT, source="stray")
    readings = [0]
    flooding = threading.Event()
    bursts = FLOOD_COUNT // FLOOD_BURST
    ends = [(20 + 4 * b, 20 + 4 * b) for b in range(bursts)]  # the others are 100..399 steps/s
    final = ends[-1]
    driven: set[tuple[int, int]] = set()
    final_sent, stopped_after = threading.Event(), threading.Event()

    def on_reading(_msg: Any) -> None:
        if flooding.is_set():
            readings[0] += 1

    def on_wire(wire: Any) -> None:
        speeds = _drive_command(wire.tx)
        if speeds is not None:
            driven.add(speeds)
            if speeds == final:
                final_sent.set()

    def on_fault(fault: Any) -> None:
        if fault.kind == "command_timeout" and final_sent.is_set():
            stopped_after.set()

    bus.subscribe_typed("link/encoders", on_reading)
    bus.subscribe_typed("link/wire", on_wire)
    bus.subscribe_typed("fault", on_fault)
    try:
        time.sleep(1.0)
        rss_before = vm_rss_kb(roles["link"])
        sup_before = vm_rss_kb(server.pid)
        last = (0, 0)
        flooding.set()
        for n in range(FLOOD_COUNT):
            burst, last_of_burst = divmod(n, FLOOD_BURST)
            left, right = (ends[burst] if last_of_burst == FLOOD_BURST - 1
                           else (100 + n % 300, 100 + (7 * n) % 300))
            bus.publish("cmd/wheels", messages.WheelCommand(
                t_ns=time.time_ns(), seq=n, left=float(left), right=float(right)))
            last = (left, right)
            if last_of_burst == FLOOD_BURST - 1:
                assert wait_for(lambda end=last: end in driven, 60.0), (burst, sorted(driven)[:5])
            elif n % 100 == 99:
                time.sleep(0.01)  # at most ~10 kHz: a flood, not a test of Zenoh's queues
        # the link has read the counters while the flood was on (a few readings at least)
        assert wait_for(lambda: readings[0] >= 5, 30.0), readings
        flooding.clear()
        rss_after = vm_rss_kb(roles["link"])
        sup_after = vm_rss_kb(server.pid)
        # every command reached the hub (one publisher's messages keep their order): the link
        # drove the last one, then its command timeout stopped the robot
        assert wait_for(stopped_after.is_set, 120.0), (final_sent.is_set(), readings)
    finally:
        bus.close()
    server.popen.send_signal(signal.SIGINT)
    assert server.wait(60.0) == 130, server.stderr
    log = read_log(only_log(tmp_path / "logs"))
    assert rss_after - rss_before <= RSS_BOUND_KB, (rss_before, rss_after)
    assert log.count(topic("cmd/wheels")) == FLOOD_COUNT, log.count(topic("cmd/wheels"))
    link_report = log.summary()["node_reports"]["link"]
    stats = link_report["stats"]
    assert stats["received_commands"] == FLOOD_COUNT
    assert stats["applied_commands"] < FLOOD_COUNT / 20, stats
    drives = [d for w in log.values(topic("link/wire"))
              if (d := _drive_command(w["tx"])) is not None]
    assert drives[-1] == last, (drives[-3:], last)
    assert faults(log, "command_timeout"), "the robot was not stopped after the flood"
    report("flood", commands=FLOOD_COUNT, readings_during=readings[0],
           link_rss_kb=(rss_before, rss_after), supervisor_rss_kb=(sup_before, sup_after),
           applied=stats["applied_commands"], logged=log.count(topic("cmd/wheels")))


# ------------------------------------------------------------------------------ disk full

LOG_LIMIT_BYTES = 96 * 1024
"""File-size limit of the disk-full runs: the log reaches it while the robot drives."""


def test_disk_full_while_driving_stops_the_robot_and_exits_1(
        tracker: ProcessTracker, pty_sim: Any, tmp_path: Path) -> None:
    """The log cannot grow (``RLIMIT_FSIZE``: writes fail as on a full disk) while the robot
    drives on a pty: the recorder reports it, the run stops the robot and exits 1 with one line,
    in bounded time (no hang); what reached the disk is recovered and ``info`` reads it."""
    sim = pty_sim()
    log_dir = tmp_path / "logs"
    proc = tracker.start(epuck_hil_argv("run", "--port", sim.path, "--log-dir", str(log_dir),
                                        "--demo", "sine", *EDA, "--quiet"),
                         file_size_limit=LOG_LIMIT_BYTES)
    proc.start_readers()
    code = proc.wait(60.0)
    assert code == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "cannot write the log" in lines[0] and "file too large" in lines[0], lines
    assert "robot stopped" in lines[0], lines
    sim.stop()
    events = read_events(sim.events)
    assert moving_since(events) is not None, "the robot never drove: the limit came too early"
    assert speeds_at_end(events) == [0, 0]
    log_path = only_log(log_dir)
    recovered = tmp_path / "recovered.mcap"
    result = run_cli("recover", str(log_path), "-o", str(recovered), timeout=60.0)
    assert result.code == 0, result.stderr
    info_reads(recovered)


def test_disk_full_at_start_is_one_line_and_leaves_no_file(tracker: ProcessTracker,
                                                           tmp_path: Path) -> None:
    """Not one byte of the log can be written: one line naming the file, exit 1, and no
    0-byte file left behind claiming to be a log. (Output through pipes: the limit applies to
    every file the process writes.)"""
    log_dir = tmp_path / "logs"
    proc = tracker.start(epuck_hil_argv("run", "--demo", "sine", *EDA, "--log-dir",
                                        str(log_dir)), file_size_limit=0)
    proc.start_readers()
    assert proc.wait(60.0) == 1, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "cannot write the log" in proc.stderr and str(log_dir) in proc.stderr
    assert list(log_dir.glob("*.mcap")) == []


# ----------------------------------------------------------------- the link's own watchdog


def test_link_watchdog_stops_a_frozen_node_and_restarts_it(tracker: ProcessTracker,
                                                           pty_sim: Any) -> None:
    """``epuck-hil link`` on its own (no supervisor): its watchdog, which holds no bus, sees the
    node freeze (SIGSTOP) while a stray learner drives the robot, kills it, sends ``S`` on the
    port (the robot's speeds 0, from the simulator's events), restarts it, and SIGINT ends all
    with 130."""
    from epuck_hil.bus import Credentials

    sim = pty_sim()
    hub_endpoint = Endpoint.tcp()
    hub = Bus.open(hub_endpoint.listen_config(), ROBOT, source="hub")
    try:
        link = tracker.start(epuck_hil_argv("link", "--port", sim.path, "--connect",
                                            hub_endpoint.locator, "--command-timeout", "30"))
        link.start_readers()
        assert Credentials.find(hub_endpoint.locator) is None
        learner = Bus.open(hub_endpoint.client_config(), ROBOT, source="learner")
        learner.declare_liveliness("learner")
        linked = threading.Event()
        learner.watch_liveliness("link", lambda up: up and linked.set())
        assert linked.wait(30.0), link.stderr
        node = wait_for(lambda: [c for c in children_of(link.pid)], 10.0)[0]
        tracker.track(node)
        learner.publish("cmd/wheels", messages.WheelCommand(t_ns=time.time_ns(), seq=0,
                                                            left=300.0, right=300.0))
        assert wait_for(lambda: moving_since(read_events(sim.events)), 30.0), link.stderr
        time.sleep(1.0)  # driving, heartbeats flowing
        frozen_t = time.monotonic()
        os.kill(node, signal.SIGSTOP)
        assert wait_for(lambda: "emergency stop sent on" in link.stderr, 10.0), link.stderr
        stop_t = stopped_at(read_events(sim.events), frozen_t)
        assert stop_t is not None and stop_t - frozen_t <= 1.0 + STOP_LATENCY_S, stop_t
        assert "(frozen): killed it" in link.stderr
        detected_s = float(link.stderr.split("heartbeat for ")[1].split(" s")[0])
        assert detected_s <= 1.0, link.stderr
        assert wait_for(lambda: "restarting the link node" in link.stderr, 5.0), link.stderr
        assert wait_for(lambda: [c for c in children_of(link.pid) if c != node], 20.0)
        tracker.track_children(link.pid)
        learner.close()
        link.popen.send_signal(signal.SIGINT)
        assert link.wait(30.0) == 130, link.stderr
        assert "Traceback" not in link.stderr, link.stderr
    finally:
        hub.close()
    sim.stop()
    assert speeds_at_end(read_events(sim.events)) == [0, 0]
    report("watchdog-sigstop", stop_latency_s=stop_t - frozen_t, detected_s=detected_s)
