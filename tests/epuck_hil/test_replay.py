"""Replay: pacing with an injected clock, bus replay of a real run, hardware-in-the-loop re-drive
against the simulator (virtual time and real time), and ``info`` on real run logs."""

from __future__ import annotations

import codecs
import dataclasses
import json
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from epuck_hil import bus as B
from epuck_hil import cli
from epuck_hil import messages as m
from epuck_hil.logs.reader import open_log
from epuck_hil.logs.recorder import Recorder
from epuck_hil.logs.recover import recover
from epuck_hil.logs.redrive import (
    CounterSample,
    RedriveRecorder,
    RedriveRun,
    compare,
    record_job,
    record_result,
    redrive,
    redrive_plan,
)
from epuck_hil.logs.replay import Replayer, ReplayError, bus_messages, publish_replay, renamed_key
from firmware_protocol.codec import decode_drive_command
from firmware_protocol.errors import LinkError
from firmware_protocol.simulator import SimOptions
from tests.epuck_hil._logs import VirtualClock, real_run_log, run_cli, virtual_link
from tests.epuck_hil.test_recorder import write_sample_log

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="session")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ``epuck-hil run --demo sine --generations 5`` log on the simulator."""
    return real_run_log(tmp_path_factory)


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    path = tmp_path / "sample.mcap"
    write_sample_log(path, n_wheels=50)
    return path


# ---------------------------------------------------------------------------- the Replayer


def test_replayer_keeps_the_spacing_scaled_by_speed(sample: Path) -> None:
    log = open_log(sample)
    clock = VirtualClock()
    items = []
    for item in Replayer(log, speed=2.0, clock=clock, sleep=clock.sleep):
        items.append((clock() - 1000.0, item))
    expected = bus_messages(log)
    assert [i.message for _, i in items] == expected
    first = expected[0].log_time
    for t, item in items:
        assert t == pytest.approx((item.message.log_time - first) / 1e9 / 2.0, abs=1e-9)
        assert item.late_s == pytest.approx(0.0, abs=1e-9)
    span = (expected[-1].log_time - first) / 1e9
    assert span > 2.0  # 50 commands 50 ms apart
    assert clock.slept == pytest.approx(span / 2.0, rel=1e-9)


def test_replayer_speed_zero_never_sleeps(sample: Path) -> None:
    def no_sleep(seconds: float) -> None:
        raise AssertionError(f"slept {seconds}")

    log = open_log(sample)
    items = list(Replayer(log, speed=0, sleep=no_sleep))
    assert len(items) == len(bus_messages(log))
    assert all(i.late_s == 0.0 for i in items)


def test_replayer_loop_topics_and_robot(sample: Path) -> None:
    log = open_log(sample)
    clock = VirtualClock()
    replayer = Replayer(log, speed=1.0, loop=True, loops=3, loop_gap_s=0.5,
                        topics=["cmd/*"], robot="other", clock=clock, sleep=clock.sleep)
    items = list(replayer)
    per_pass = len(bus_messages(log, ["cmd/wheels"]))
    assert per_pass == 51  # the sample's own command and 50 more
    assert len(items) == 3 * per_pass
    assert {i.key for i in items} == {"epuck/other/cmd/wheels"}
    assert [i.loop for i in items[::per_pass]] == [0, 1, 2]
    span = replayer.span_s
    assert clock.slept == pytest.approx(3 * span + 2 * 0.5, rel=1e-9)
    assert replayer.expected_counts() == Counter({"epuck/other/cmd/wheels": per_pass})
    # an endless loop ends when stop() says so
    seen: list[int] = []
    endless = Replayer(log, speed=0, loop=True, stop=lambda: len(seen) >= 500)
    for item in endless:
        seen.append(item.loop)
    assert len(seen) == 500 and max(seen) >= 2


def test_replayer_rejects_bad_input(sample: Path) -> None:
    log = open_log(sample)
    with pytest.raises(ValueError, match="speed"):
        Replayer(log, speed=-1)
    with pytest.raises(ValueError, match="speed"):
        Replayer(log, speed=float("nan"))
    with pytest.raises(ReplayError, match="nothing to replay"):
        Replayer(log, topics=["no/such/*"])
    with pytest.raises(ValueError):
        Replayer(log, robot="a/b")
    assert renamed_key("epuck/epuck/link/wire", "r2") == "epuck/r2/link/wire"
    with pytest.raises(ReplayError):
        renamed_key("/viz/scene", "r2")


# ------------------------------------------------------------------------ bus replay, real run


class Collector:
    """A test subscriber that records every sample and serves ``sync/<name>`` for drain()."""

    def __init__(self, bus: B.Bus, name: str) -> None:
        self.lock = threading.Lock()
        self.received: list[tuple[str, bytes]] = []
        self.counts: Counter[str] = Counter()
        bus.subscribe("**", self.on_sample, replayed=True)  # a viewer: sees replayed messages
        bus.serve_drain(name, self.wait_for)
        bus.declare_liveliness(name)

    def on_sample(self, key: str, data: bytes) -> None:
        parts = m.split_key(key)
        with self.lock:
            self.received.append((key, data))
            self.counts[parts[1] if parts else key] += 1

    def wait_for(self, published: dict[str, int], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if all(self.counts[s] >= n for s, n in published.items()):
                    return True
            time.sleep(0.002)
        return False


def test_speed0_replay_delivers_every_bus_message_in_order(run_log: Path) -> None:
    log = open_log(run_log)
    expected = [(msg.topic, msg.data) for msg in bus_messages(log)]
    per_key = Counter(topic for topic, _ in expected)
    assert per_key == Counter({c.topic: c.count for c in log.channels
                               if m.split_key(c.topic) is not None})
    assert per_key["epuck/epuck/link/encoders"] > 50 and per_key["epuck/epuck/cmd/wheels"] > 50
    endpoint = B.Endpoint.tcp()
    with B.Bus.open(endpoint.listen_config(), "epuck", source="test") as bus:
        collector = Collector(bus, "replay-test")
        result = run_cli("replay", str(run_log), "--speed", "0", "--connect", endpoint.locator,
                         "--wait-for", "replay-test", "--drain", "replay-test", "--json",
                         timeout=60)
        assert result.returncode == 0, result.stderr
        with collector.lock:
            received = list(collector.received)
    report = json.loads(result.stdout)
    assert report["drained"] is True and report["messages"] == len(expected)
    assert Counter(k for k, _ in received) == per_key
    assert received == expected  # every message, byte for byte, in the log's order


def test_publish_replay_under_another_robot_name(run_log: Path) -> None:
    log = open_log(run_log)
    endpoint = B.Endpoint.tcp()
    with B.Bus.open(endpoint.listen_config(), "robot2", source="test") as sub_bus:
        collector = Collector(sub_bus, "sink")
        with B.Bus.open(endpoint.client_config(), "robot2", source="replay") as pub_bus:
            from epuck_hil.logs.replay import wait_for_liveliness

            assert wait_for_liveliness(pub_bus, "sink", 5.0)
            replayer = Replayer(log, speed=0, robot="robot2", topics=["link/*"])
            counts, drained = publish_replay(replayer, pub_bus, drain="sink")
        assert drained is True
        with collector.lock:
            received = list(collector.received)
    expected = [(f"epuck/robot2/{msg.suffix}", msg.data)
                for msg in log.messages if (msg.suffix or "").startswith("link/")]
    assert received == expected
    assert counts == Counter(k for k, _ in expected)


def test_drain_within_asks_again_while_the_queryable_is_unknown() -> None:
    """A drain answers False at once until the subscriber's queryable is known: asked again
    (here known at the third ask) it confirms; never known, it gives up at the timeout."""
    from epuck_hil.logs.replay import drain_within

    now = [0.0]

    class Bus:
        def __init__(self, known_at: int) -> None:
            self.asks, self.known_at = 0, known_at

        def drain(self, timeout: float, name: str = "recorder") -> bool:
            assert name == "sink" and timeout > 0
            self.asks += 1
            return self.asks >= self.known_at

    def sleep(seconds: float) -> None:
        now[0] += seconds

    late = Bus(known_at=3)
    assert drain_within(late, "sink", 10.0, clock=lambda: now[0], sleep=sleep)
    assert late.asks == 3 and now[0] == pytest.approx(0.1)
    never = Bus(known_at=10**9)
    start = now[0]
    assert not drain_within(never, "sink", 2.0, clock=lambda: now[0], sleep=sleep)
    assert now[0] - start == pytest.approx(2.0, abs=0.05)


# ------------------------------------------------------------------------------- re-drive


def _virtual_redrive(run_log: Path, tmp_path: Path, timing: str, seed: int = 0):
    log = open_log(run_log)
    plan = redrive_plan(log, timing=timing)
    clock = VirtualClock()
    # the daemon's default simulator: Bluetooth-like latency (20 ms) and jitter, 115200 baud;
    # the power-save cycle off, as in the recorded run (see real_run_log)
    link, simulator = virtual_link(clock, options=SimOptions(power_save=False), seed=seed)
    link.open()
    out = tmp_path / f"redrive-{timing}-{seed}.mcap"
    started = time.monotonic()
    with Recorder(out, plan.robot, {"command": "replay"}, clock_ns=clock.wall_ns,
                  flush_interval=60.0) as recorder:
        writer = RedriveRecorder(recorder, wall_ns=clock.wall_ns)
        record_job(writer, plan)
        link.on_transaction = writer.wire
        run = redrive(plan, link, recorder=writer, clock=clock, sleep=clock.sleep,
                      wall_ns=clock.wall_ns)
        divergence = compare(plan, run)
        record_result(writer, plan, run, divergence)
    wall = time.monotonic() - started
    return plan, run, divergence, simulator, out, wall


@pytest.mark.parametrize("timing", ["auto", "commands"])
def test_redrive_the_simulator_with_a_simulator_log(
    run_log: Path, tmp_path: Path, timing: str
) -> None:
    """Must show: step counters within 1 % and executed-path fitness ≥ 0.98."""
    plan, run, divergence, simulator, out, wall = _virtual_redrive(run_log, tmp_path, timing)
    assert plan.timing == ("wire" if timing == "auto" else "commands")
    print(f"virtual-time re-drive of a {plan.duration_s:.1f} s run took {wall:.2f} s")
    assert run.duration_s == pytest.approx(plan.duration_s + 0.5, abs=0.3)
    assert not run.interrupted
    for wheel in divergence.wheels:
        assert wheel.recorded_travel > 2000
        assert abs(wheel.final_difference_pct) < 1.0, wheel
    assert divergence.fitness >= 0.98, divergence
    if plan.timing == "wire":  # the link's own D/S times: the whole run agrees, not just the end
        # each command leaves on time (virtual clock): it shares its round trip with a reading,
        # and polls never hold it up (a separate D then Q would put it a round trip late)
        assert run.max_command_late_s < 0.005, run.max_command_late_s
        assert max(w.max_difference_pct for w in divergence.wheels) < 0.5, divergence
        assert divergence.fitness_demo_units is not None
        assert divergence.fitness_demo_units >= 0.99, divergence
        assert divergence.final_distance_m < 0.005
    # the robot is stopped, and the counters it ends with are what we compared
    assert simulator.actual_speeds == (0.0, 0.0)
    # the new log reads like a run
    new = open_log(out)
    assert new.complete
    counts = new.counts
    assert counts["epuck/epuck/cmd/wheels"] == len(plan.commands)
    assert counts["epuck/epuck/link/encoders"] == len(run.counters)
    assert counts["epuck/epuck/exec/result"] == 1 and counts["epuck/epuck/job/request"] == 1
    assert counts["epuck/epuck/link/wire"] >= run.transactions_sent
    last = new.last("link/encoders")
    first = next(new.typed("link/encoders"))
    assert last.left - first.left == run.counters[-1].left
    result = new.last("exec/result")
    assert result.fitness == pytest.approx(divergence.redriven_executed_fitness)


def test_redrive_plan_timings(run_log: Path) -> None:
    log = open_log(run_log)
    commands = list(log.typed("cmd/wheels"))
    published = redrive_plan(log, timing="published")
    assert published.timing == "published" and len(published.commands) == len(commands)
    assert published.commands[0][0] == 0.0
    assert [c[1:] for c in published.commands] == [(c.left, c.right) for c in commands]
    cycle = redrive_plan(log, timing="commands")
    readings = {round((e.t_ns - commands[0].t_ns) / 1e9, 9) for e in log.typed("link/encoders")}
    assert 0 < len(cycle.commands) <= len(commands)
    # each command moved to a cycle of the recorded link (a reading time), newest per cycle
    shift = min(readings_t for readings_t in readings if readings_t >= 0)
    assert all(round(c[0] + shift, 9) in readings for c in cycle.commands)
    wire = redrive_plan(log)
    assert wire.timing == "wire"
    sent = [w for w in log.typed("link/wire") if w.ok and w.t_ns >= commands[0].t_ns
            and (w.tx.startswith("S\\r") or decode_drive_command(
                codecs.escape_decode(w.tx.encode("ascii"))[0]) is not None)]
    assert len(wire.commands) == len(sent) > 10
    with pytest.raises(ValueError):
        redrive_plan(log, timing="sometimes")


def test_redrive_stops_the_robot_when_the_link_fails(run_log: Path) -> None:
    plan = redrive_plan(open_log(run_log))
    clock = VirtualClock()
    link, simulator = virtual_link(clock, options=SimOptions(latency_ms=0, jitter_ms=0, baud=0))
    link.open()
    reads = 0
    real_read = link.read_steps

    def failing_read():
        nonlocal reads
        reads += 1
        if reads == 30:
            raise LinkError("simulated failure")
        return real_read()

    link.read_steps = failing_read  # type: ignore[method-assign]
    with pytest.raises(LinkError, match="simulated failure"):
        redrive(plan, link, clock=clock, sleep=clock.sleep, wall_ns=clock.wall_ns)
    assert simulator.actual_speeds == (0.0, 0.0)


def test_redrive_stop_request_ends_early_with_the_robot_stopped(run_log: Path) -> None:
    plan = redrive_plan(open_log(run_log))
    clock = VirtualClock()
    link, simulator = virtual_link(clock, options=SimOptions(latency_ms=0, jitter_ms=0, baud=0))
    link.open()
    start = clock()
    run = redrive(plan, link, clock=clock, sleep=clock.sleep, wall_ns=clock.wall_ns,
                  stop=lambda: clock() - start > 3.0)
    assert run.interrupted and run.duration_s < 4.0
    assert run.counters[-1].left > 0  # it did drive
    assert simulator.actual_speeds == (0.0, 0.0)


def test_redrive_plan_needs_commands(sample: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    with Recorder(empty, "epuck"):
        pass
    with pytest.raises(ReplayError, match="cmd/wheels"):
        redrive_plan(open_log(empty))
    assert cli.main(["replay", str(empty), "--port", "epucksim://"]) == 2


def test_cli_redrive_in_real_time_on_epucksim(run_log: Path, tmp_path: Path) -> None:
    """End to end: the daemon's simulator re-driven by the CLI in real time. How close it comes
    depends on the machine's load (commands sent late drive further); it is printed, and the
    accuracy is asserted on the virtual clock above."""
    out = tmp_path / "cli-redrive.mcap"
    result = run_cli("replay", str(run_log), "--port", "epucksim://", "-o", str(out), "--json",
                     timeout=90)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    print("real-time re-drive: final difference "
          + ", ".join(f"{w['wheel']} {w['final_difference_pct']:.2f} %" for w in report["wheels"])
          + f", fitness {report['fitness']:.4f}, commands up to "
          f"{report['max_command_late_ms']:.1f} ms late")
    assert report["commands_sent"] > 0 and report["interrupted"] is False
    assert all(w["recorded_travel"] > 0 and w["redriven_steps"] != 0 for w in report["wheels"])
    assert report["timing"] == "wire"
    assert report["new_log"] == str(out) and open_log(out).complete
    text = run_cli("info", str(out), "--json")
    assert text.returncode == 0 and json.loads(text.stdout)["complete"] is True


def test_cli_redrive_sigint_stops_the_robot_and_finishes_the_log(
    run_log: Path, tmp_path: Path
) -> None:
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "epuck_hil", "replay", str(run_log),
                             "--port", "epucksim://", "-o", str(out), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not out.exists() or out.stat().st_size < 4000:  # driving: the log is growing
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(1.0)
        os.kill(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    report = json.loads(stdout)
    assert report["interrupted"] is True
    assert report["duration_s"] < redrive_plan(open_log(run_log)).duration_s
    new = open_log(out)
    assert new.complete
    sent = [w.tx for w in new.typed("link/wire") if w.tx.startswith(("D,", "S"))]
    assert sent and sent[-1].startswith("S")  # the last speed command the robot got: stop
    assert new.last("exec/result").outcome == "aborted"


def test_cli_replay_argument_errors(sample: Path) -> None:
    with pytest.raises(SystemExit) as refused:
        cli.main(["replay", str(sample), "--speed", "-2"])
    assert refused.value.code == 2
    assert cli.main(["replay", str(sample), "--port", "epucksim://", "--speed", "2"]) == 2
    assert cli.main(["replay", str(sample), "--topics", "nothing/*", "--listen",
                     B.Endpoint.tcp().locator]) == 2


# ------------------------------------------------------------------------------ bad logs


def _bad_logs(tmp_path: Path, good: Path) -> dict[str, Path]:
    from mcap.writer import Writer

    zero = tmp_path / "zero.mcap"
    zero.write_bytes(b"")
    text = tmp_path / "text.mcap"
    text.write_text("this is not a log\n")
    cut = tmp_path / "cut.mcap"
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    other = tmp_path / "ros.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros1", library="test")
        writer.finish()
    return {"zero": zero, "text": text, "truncated": cut, "other-profile": other,
            "missing": tmp_path / "missing.mcap"}


@pytest.mark.parametrize("kind", ["zero", "text", "truncated", "other-profile", "missing"])
@pytest.mark.parametrize("extra", [[], ["--port", "epucksim://"]])
def test_replay_bad_log_is_one_line_and_exit_2(
    kind: str, extra: list[str], sample: Path, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = _bad_logs(tmp_path, sample)[kind]
    assert cli.main(["replay", str(path), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err
    # recover is suggested where it can help (a cut file) and only there
    assert ("recover" in err) == (kind == "truncated"), err


BAD_LOG_MESSAGES = {
    "zero": "{path}: empty file (0 bytes), not an MCAP log",
    "text": "{path}: not an MCAP file (bad magic bytes)",
    "missing": "{path}: no such file",
    "other-profile": "{path}: MCAP profile 'ros1' is not an epuck-hil log (expected 'epuck_hil')",
}
"""The exact line of each bad log, after ``epuck-hil COMMAND: ``."""


# --------------------------------------------------------------------- info on real run logs


def test_info_json_on_a_real_finished_and_recovered_log(
    run_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["info", str(run_log), "--json"]) == 0
    finished = json.loads(capsys.readouterr().out)
    assert finished["complete"] is True and finished["needs_recover"] is False
    assert finished["robot"] == "epuck" and finished["dialect"] == "epuck1"
    assert finished["learned"]["generations"] == 5
    assert finished["executed"]["outcome"] == "reached"
    assert finished["seed"] == 0 and finished["parameters"]["generations"] == 5
    log = open_log(run_log)
    assert finished["messages"] == len(log.messages)
    # a killed writer leaves a prefix of the file: cut it, check info says so, recover it
    cut = tmp_path / "killed.mcap"
    data = run_log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    assert cli.main(["info", str(cut), "--json"]) == 0
    killed = json.loads(capsys.readouterr().out)
    assert killed["complete"] is False and killed["needs_recover"] is True
    fixed = tmp_path / "recovered.mcap"
    result = run_cli("recover", str(cut), "-o", str(fixed))
    assert result.returncode == 0, result.stderr
    assert cli.main(["info", str(fixed), "--json"]) == 0
    recovered = json.loads(capsys.readouterr().out)
    assert recovered["complete"] is True and recovered["needs_recover"] is False
    assert 0 < recovered["messages"] < finished["messages"]
    assert recovered["messages"] >= killed["messages"]
    assert recovered["robot"] == "epuck" and recovered["job"] == finished["job"]
    report = recover(cut, tmp_path / "again.mcap")
    assert report.messages == recovered["messages"]


# --------------------------------------------------------------- replay never actuates a robot


def test_every_replayed_message_carries_the_replay_mark(sample: Path) -> None:
    """Each sample ``replay`` publishes has the Zenoh attachment ``b"replayed"``."""
    from epuck_hil.bus import REPLAYED

    endpoint = B.Endpoint.tcp()
    attachments: list[bytes | None] = []
    lock = threading.Lock()

    def on_sample(sample_: object) -> None:
        attachment = getattr(sample_, "attachment", None)
        with lock:
            attachments.append(None if attachment is None else attachment.to_bytes())

    with B.Bus.open(endpoint.listen_config(), "epuck", source="test") as bus:
        collector = Collector(bus, "marks")
        bus.session.declare_subscriber("epuck/epuck/**", on_sample)
        result = run_cli("replay", str(sample), "--speed", "0", "--connect", endpoint.locator,
                         "--wait-for", "marks", "--drain", "marks", timeout=60)
        assert result.returncode == 0, result.stderr
        with collector.lock:
            received = len(collector.received)
    with lock:
        assert len(attachments) == received == len(bus_messages(open_log(sample)))
        assert set(attachments) == {REPLAYED}


def test_replay_with_no_daemon_is_one_line_and_exit_3(sample: Path) -> None:
    locator = f"tcp/127.0.0.1:{B.free_tcp_port()}"
    result = run_cli("replay", str(sample), "--connect", locator, timeout=60)
    assert result.returncode == 3, result.stderr
    assert result.stderr == (
        f"epuck-hil replay: no daemon reachable at {locator}: start `epuck-hil run --serve` "
        "(or pass --connect LOCATOR of a running daemon), or replay with --listen LOCATOR for "
        "viewers that connect to you\n")
    assert result.stdout == ""


def test_replay_into_a_serving_daemon_drives_nothing_and_starts_no_job(
    run_log: Path, tmp_path: Path, tracker: Any, pty_sim: Any
) -> None:
    """The README's default replay, into ``run --serve`` on a simulated e-puck (pty, with its
    events as ground truth): the live link is seen, the log's wheel commands and job request are
    left out (said once on stderr); the wheels never turned and the daemon ran no job."""
    from tests.helpers.daemon import epuck_hil_argv, moving_since, node_pids, read_events, wait_for

    sim = pty_sim()
    logs = tmp_path / "logs"
    locator = f"tcp/127.0.0.1:{B.free_tcp_port()}"
    server = tracker.start(epuck_hil_argv("run", "--serve", "--port", sim.path, "--listen",
                                          locator, "--log-dir", str(logs)))
    server.start_readers()
    assert wait_for(lambda: "link: connected" in server.stderr
                    or server.popen.poll() is not None, 60.0), server.stderr
    assert wait_for(lambda: len(node_pids(server.pid)) == 2, 30.0), server.stderr
    tracker.track_children(server.pid)
    log = open_log(run_log)
    n_wheels = log.counts["epuck/epuck/cmd/wheels"]
    result = run_cli("replay", str(run_log), "--speed", "0", "--connect", locator,
                     "--json", timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stderr == (
        f"epuck-hil replay: a link is alive on epuck/epuck: leaving out {n_wheels} "
        "epuck/epuck/cmd/wheels, 1 epuck/epuck/job/request (--actuate publishes them)\n")
    report = json.loads(result.stdout)
    assert "epuck/epuck/cmd/wheels" not in report["keys"]
    assert "epuck/epuck/job/request" not in report["keys"]
    assert report["keys"]["epuck/epuck/link/encoders"] > 50  # the rest was replayed
    time.sleep(1.0)  # a replayed command would have reached the robot by now
    assert server.popen.poll() is None, server.stderr
    # asked in so many words, replay publishes them (marked) and says what it does; the
    # simulator's events (monotonic times, this machine's clock) tell the two replays apart
    actuate_from = time.monotonic()
    actuate = run_cli("replay", str(run_log), "--speed", "0", "--connect", locator,
                      "--topics", "cmd/wheels", "--actuate", timeout=60)
    assert actuate.returncode == 0, actuate.stderr
    assert actuate.stderr == (
        f"epuck-hil replay: --actuate: publishing {n_wheels} epuck/epuck/cmd/wheels onto "
        "epuck/epuck, where a link is alive (marked as replayed: epuck-hil nodes ignore them, "
        "other subscribers may not)\n")
    server.popen.send_signal(2)
    server.wait(60.0)
    sim.stop()
    events = read_events(sim.events)
    assert events, "the simulator wrote no events"
    moved = moving_since(events)
    assert moved is None or moved >= actuate_from, "the default replay turned the wheels"
    files = sorted(logs.glob("*.mcap"))
    assert len(files) == 1, files  # serve mode starts a file per job: there was none
    daemon_log = open_log(files[0])
    assert daemon_log.complete
    assert daemon_log.last("job/request") is None
    # the only results are the replayed one (the daemon's recorder may keep replayed messages;
    # none is of a job the daemon ran)
    replayed_job = log.last("job/request").job
    assert {r.job for r in daemon_log.typed("exec/result")} <= {replayed_job}


def test_a_missing_port_is_said_once(sample: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The reason of a port that cannot be opened appears once (no doubled ``[Errno 2]``)."""
    assert cli.main(["replay", str(sample), "--port", "/dev/does-not-exist"]) == 3
    err = capsys.readouterr().err
    assert err == "epuck-hil replay: /dev/does-not-exist: cannot open: no such device\n"


@pytest.mark.parametrize("kind", sorted(BAD_LOG_MESSAGES))
def test_bad_log_messages_exact(kind: str, sample: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    path = _bad_logs(tmp_path, sample)[kind]
    for command in (["replay", str(path)], ["plot", str(path), "-o", str(tmp_path / "o.png")]):
        assert cli.main(command) == 2
        expected = BAD_LOG_MESSAGES[kind].format(path=path)
        assert capsys.readouterr().err == f"epuck-hil {command[0]}: {expected}\n"


def test_a_reading_whose_reply_came_late_is_compared_over_when_it_may_have_been_read(
        run_log: Path) -> None:
    """A reading is stamped when its reply arrives; a round trip 80 ms over the run's median (the
    host late to read the reply) leaves the moment the robot answered unknown within those 80 ms.
    The comparison takes the re-drive's counters over that window: the same counters stamped
    late are no divergence, and counters outside the window still are."""
    plan = redrive_plan(open_log(run_log))
    assert all(s.slack_s >= 0.0 for s in plan.recorded)
    speed = 500.0  # steps/s, both wheels, for 2 s
    samples = [CounterSample(t, round(speed * t), round(speed * t)) for t in
               [0.05 * i for i in range(41)]]
    run = RedriveRun(counters=samples, commands_sent=1, transactions_sent=41, started_ns=0,
                     duration_s=2.0, interrupted=False, max_command_late_s=0.0)
    read_at, stamped = 1.0, 1.08  # the robot answered at 1.0 s, the host read the reply at 1.08 s
    late = CounterSample(stamped, round(speed * read_at), round(speed * read_at), slack_s=0.08)
    recorded = [s for s in samples if s.offset_s < read_at - 1e-9] + [late] + [
        s for s in samples if s.offset_s > stamped + 1e-9]
    synthetic = dataclasses.replace(plan, recorded=recorded)
    worst = max(w.max_difference for w in compare(synthetic, run).wheels)
    assert worst <= 1, worst
    unslacked = dataclasses.replace(late, slack_s=0.0)
    recorded[recorded.index(late)] = unslacked
    worst = max(w.max_difference for w in compare(synthetic, run).wheels)
    assert worst >= 0.08 * speed - 1, worst  # without the window: 40 steps "behind"
    too_early = dataclasses.replace(late, left=late.left - 30, right=late.right - 30)
    recorded[recorded.index(unslacked)] = too_early
    worst = max(w.max_difference for w in compare(synthetic, run).wheels)
    assert worst >= 29, worst  # outside even the window: still a divergence
