"""``epuck-hil record``: the multi-robot recorder on the in-memory bus (one file per robot per job,
no foreign keys, named robots, drains, write errors) and the command against a serving daemon
(the job's log complete, with the channels ``run`` writes; a full disk; nothing to reach)."""

from __future__ import annotations

import errno
import json
import signal
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pytest

from epuck_hil.bus import free_tcp_port
from epuck_hil.jobs import build_job
from epuck_hil.logs.network import NetworkRecorder
from epuck_hil.logs.reader import open_log
from epuck_hil.logs.recorder import RecorderError
from epuck_hil.memory_bus import MemoryBus, MemoryNetwork, MemoryNetworkBus
from epuck_hil.messages import Encoders, ExecResult, Heartbeat, LinkStatus
from tests.faults.conftest import run_cli, wait_until
from tests.helpers.daemon import Proc, ProcessTracker, epuck_hil_argv, node_pids

INSTANT_SIM = "epucksim://?baud=0&latency_ms=0&jitter_ms=0"
EDA = ("--generations", "3", "--population", "20")


@pytest.fixture
def network() -> Iterator[MemoryNetwork]:
    """A fresh in-memory network."""
    net = MemoryNetwork()
    yield net
    net.stop()


def _status(robot: str) -> LinkStatus:
    return LinkStatus(connected=True, port=f"/dev/{robot}", dialect="epuck1", firmware="asercom",
                      retries=0, timeouts=0, reconnects=0, resyncs=0, transactions=1,
                      state="connected", t_ns=time.time_ns())


def _encoders(bus: MemoryBus, seqs: Iterable[int]) -> None:
    for seq in seqs:
        bus.publish("link/encoders", Encoders(t_ns=time.time_ns(), seq=seq, left=seq, right=seq,
                                              raw_left=seq, raw_right=seq))


def _job(bus: MemoryBus) -> str:
    job = build_job(["sine"], None, mode="improved", seed=3, scale=0.05, parameters={})
    bus.publish("job/request", job.request)
    return job.request.job


def _result(bus: MemoryBus, job: str) -> None:
    bus.publish("exec/result", ExecResult(job=job, executed_path=[], fitness=None,
                                          final_error_m=None, duration_s=0.0,
                                          outcome="cancelled", detail="test"))


def _bus_topics(path: Path) -> set[str]:
    return {c.topic for c in open_log(path).channels if c.topic.startswith("epuck/")}


def test_one_file_per_robot_per_job_and_no_foreign_keys(network: MemoryNetwork,
                                                        tmp_path: Path) -> None:
    """Two robots on one network: each gets its own files (one before its job, one for the job),
    each file holds its robot's keys only, with ``run``'s metadata and ``command: record``, the
    liveliness on ``/viz/log``, complete and without gaps."""
    opened: list[tuple[str, Path]] = []
    recorder = NetworkRecorder(tmp_path, on_open=lambda r, p: opened.append((r, p)))
    net = MemoryNetworkBus(network)
    recorder.attach(net)
    r1, r2 = MemoryBus(network, "r1", source="link"), MemoryBus(network, "r2", source="link")
    r1.declare_liveliness("link")  # before its first message: reported when its file opens
    r1.publish("link/status", _status("r1"))
    r2.publish("link/status", _status("r2"))
    _encoders(r1, range(0, 10))
    _encoders(r2, range(0, 25))
    job = _job(r1)
    _encoders(r1, range(10, 20))
    _result(r1, job)
    assert network.settle()
    paths = recorder.close({"exit_code": 0})
    net.close()
    assert [robot for robot, _ in opened] == ["r1", "r2", "r1"]
    assert len(paths["r1"]) == 2 and len(paths["r2"]) == 1, paths
    assert len({p.name for ps in paths.values() for p in ps}) == 3
    for robot, files in paths.items():
        for path in files:
            assert path.parent == tmp_path and path.name.endswith(f"-{robot}.mcap")
            log = open_log(path)
            assert log.complete and log.missing == 0, path
            assert all(t.startswith(f"epuck/{robot}/") for t in _bus_topics(path)), path
            assert log.metadata["command"] == "record" and log.metadata["robot"] == robot
            assert log.metadata["port"] == f"/dev/{robot}"
            if path == files[-1]:  # the summary goes into the last file, as run writes it
                assert json.loads(log.metadata["summary"])["exit_code"] == 0
    before, during = (open_log(p) for p in paths["r1"])
    assert before.counts["epuck/r1/link/encoders"] == 10 and before.counts["/viz/log"] >= 1
    assert during.metadata["job"] == job and during.metadata["seed"] == "3"
    assert during.counts["epuck/r1/link/encoders"] == 10
    assert during.counts["epuck/r1/job/request"] == 1 == during.counts["epuck/r1/exec/result"]
    assert during.counts["epuck/r1/link/status"] == 1  # carried into the job's file
    assert during.metadata["previous_log"] == paths["r1"][0].name
    assert open_log(paths["r2"][0]).counts["epuck/r2/link/encoders"] == 25


def test_named_robots_only_and_drain(network: MemoryNetwork, tmp_path: Path) -> None:
    """With ``robots`` only those are recorded; a node's drain is answered by its robot's
    recorder once it has everything (and by nobody for a robot not recorded)."""
    recorder = NetworkRecorder(tmp_path, robots=["r2"])
    net = MemoryNetworkBus(network)
    recorder.attach(net)
    r1, r2 = MemoryBus(network, "r1"), MemoryBus(network, "r2")
    _encoders(r1, range(5))
    _encoders(r2, range(5))
    r2.publish("link/heartbeat", Heartbeat(t_ns=1, cycles=3, state="connected"))
    assert r2.drain(timeout=5.0)
    assert not r1.drain(timeout=0.2)
    paths = recorder.close()
    net.close()
    assert list(paths) == ["r2"] and recorder.recorded_robots == ["r2"]
    assert open_log(paths["r2"][0]).counts["epuck/r2/link/heartbeat"] == 1


def test_a_write_error_is_reported_once_and_the_other_logs_are_finished(
        network: MemoryNetwork, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ENOSPC on one robot's file: ``on_error`` once, ``close`` raises it after finishing the
    other robot's file (complete), and what reached the failed file stays there."""
    errors: list[str] = []
    recorder = NetworkRecorder(tmp_path, on_error=errors.append,
                               recorder_options={"flush_interval": 3600})
    net = MemoryNetworkBus(network)
    recorder.attach(net)
    r1, r2 = MemoryBus(network, "r1"), MemoryBus(network, "r2")
    _encoders(r1, range(1))
    _encoders(r2, range(1))
    assert network.settle()
    failing = recorder.recorder("r1")
    assert failing is not None

    def full(data: Any) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(failing._file, "write", full)
    _encoders(r1, range(1, 3000))  # enough to fill a chunk
    _encoders(r2, range(1, 50))
    assert network.settle()
    failing.flush()
    assert len(errors) == 1 and "no space left on the device" in errors[0], errors
    with pytest.raises(RecorderError, match="no space left"):
        recorder.close()
    net.close()
    good = open_log(recorder.paths["r2"][0])
    assert good.complete and good.counts["epuck/r2/link/encoders"] == 50


# ------------------------------------------------------------------------------ the command


def serve_daemon(tracker: ProcessTracker, log_dir: Path) -> tuple[Proc, str]:
    """``epuck-hil run --serve`` on a free loopback port, both nodes up: (process, locator)."""
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--log-dir",
                                        str(log_dir), "--port", INSTANT_SIM))
    proc.start_readers()
    assert wait_until(lambda: "serving jobs" in proc.stderr or proc.popen.poll() is not None,
                      60.0), proc.stderr
    assert proc.popen.poll() is None, proc.stderr
    assert wait_until(lambda: len(node_pids(proc.pid)) == 2, 30.0)
    tracker.track_children(proc.pid)
    return proc, locator


def _job_log(log_dir: Path) -> Path:
    """The one file of ``log_dir`` holding a job request."""
    found = [p for p in sorted(log_dir.glob("*.mcap"))
             if open_log(p).counts.get("epuck/epuck/job/request")]
    assert len(found) == 1, sorted(log_dir.glob("*"))
    return found[0]


@pytest.mark.timeout(240)
@pytest.mark.xdist_group("daemon")
def test_record_against_a_serving_daemon(tracker: ProcessTracker, tmp_path: Path) -> None:
    """``record`` beside a ``run --serve`` daemon: ``teach`` reaches the goal; on SIGTERM the
    recorder exits 0 printing its files; the job's file is complete for ``info``, holds the
    job and the channels of the daemon's own log of it; a second ``record`` whose files may
    not grow past 40 kB (a full disk) ends with one line, exit 1, its file recoverable."""
    daemon, locator = serve_daemon(tracker, tmp_path / "daemon")
    record = tracker.start(epuck_hil_argv("record", "--connect", locator, "--log-dir",
                                          str(tmp_path / "rec")))
    record.start_readers()
    full = tracker.start(epuck_hil_argv("record", "--connect", locator, "--log-dir",
                                        str(tmp_path / "full")), file_size_limit=40_000)
    full.start_readers()
    assert wait_until(lambda: "recording epuck to" in record.stderr, 30.0), record.stderr
    teach = tracker.start(epuck_hil_argv("teach", "--connect", locator, *EDA))
    teach.start_readers()
    assert teach.wait(180.0) == 0, teach.stderr
    assert "outcome reached" in teach.stdout
    record.popen.send_signal(signal.SIGTERM)
    assert record.wait(30.0) == 0, record.stderr
    printed = [Path(line.strip()) for line in record.stdout_lines if line.strip()]
    assert printed and all(p.exists() for p in printed), record.stdout
    assert set(printed) == set((tmp_path / "rec").glob("*.mcap"))
    mine = _job_log(tmp_path / "rec")
    info = run_cli("info", "--json", str(mine), timeout=60)
    summary = json.loads(info.stdout)
    assert summary["complete"] and summary["missing"] == 0, summary
    assert summary["executed"]["outcome"] == "reached" and summary["robot"] == "epuck"
    assert open_log(mine).metadata["command"] == "record"
    daemon.popen.send_signal(signal.SIGINT)
    assert daemon.wait(60.0) == 130, daemon.stderr
    theirs = _job_log(tmp_path / "daemon")
    assert open_log(theirs).metadata["job"] == open_log(mine).metadata["job"]
    topics = {c.topic for c in open_log(mine).channels}
    assert topics == {c.topic for c in open_log(theirs).channels}
    assert full.wait(60.0) == 1, full.stderr
    last = full.stderr.strip().splitlines()[-1]
    assert "cannot write the log" in last and "file too large" in last, full.stderr
    assert "Traceback" not in full.stderr
    assert [line for line in full.stdout_lines if line.strip()], full.stdout


def test_record_with_nothing_to_reach_is_one_line_exit_3(tmp_path: Path) -> None:
    """No hub at the endpoint: one line naming it, exit 3."""
    where = f"tcp/127.0.0.1:{free_tcp_port()}"
    result = run_cli("record", "--connect", where, "--log-dir", str(tmp_path), timeout=60)
    assert result.code == 3, result.stderr
    assert result.stderr_lines == [
        f"epuck-hil record: nothing reachable at {where}: start the hub first (`epuck-hil run "
        "--serve`, `epuck-hil fleet FILE`, or the multi-host hub), or give its endpoint with "
        "--connect / --zenoh-config"], result.stderr
    assert not list(tmp_path.iterdir())



def test_info_and_recover_name_the_messages_that_never_reached_the_log(
        network: MemoryNetwork, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A recording with messages removed on their way (the publisher counted them, the recorder
    never got them): 2 encoders, 3 wire transactions and 1 fault of the link (the learner's
    faults, counted apart, all there) are reported as missing per key by ``info`` and
    ``recover``, not as complete; restarted counters are no gap."""
    from epuck_hil import cli
    from epuck_hil.messages import Wire

    recorder = NetworkRecorder(tmp_path / "logs")
    net = MemoryNetworkBus(network)
    recorder.attach(net)
    link, learner = MemoryBus(network, "r1", source="link"), MemoryBus(network, "r1",
                                                                        source="learner")

    def lost(bus: MemoryBus, suffix: str) -> None:  # counted by its publisher, never delivered
        bus.published[suffix] += 1

    _encoders(link, [*range(0, 4), *range(6, 10), *range(0, 3)])  # 4, 5 lost; then a restart
    for i in range(10):
        if i in (2, 3, 7):
            lost(link, "link/wire")
            continue
        link.publish("link/wire", Wire(t_ns=i, tx="Q\\r", rx="q,1,2\\r\\n", rtt_ms=1.0,
                                       retries=0, ok=True, seq=link.published["link/wire"]))
    link.publish_fault("timeout", "one")
    lost(link, "fault")
    link.publish_fault("timeout", "three")
    for _ in range(3):
        learner.publish_fault("bad_job", "kept")
    assert network.settle()
    (path,) = recorder.close()["r1"]
    net.close()
    assert cli.main(["info", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] is True and info["missing"] == 6, info
    missing = {c["topic"]: c["missing"] for c in info["channels"] if c["missing"]}
    assert missing == {"epuck/r1/link/encoders": 2, "epuck/r1/link/wire": 3,
                       "epuck/r1/fault": 1}, missing
    assert cli.main(["info", str(path)]) == 0
    assert ("status     finished, but 6 message(s) missing (sequence gaps: 2 on "
            "epuck/r1/link/encoders, 3 on epuck/r1/link/wire, 1 on epuck/r1/fault)"
            ) in capsys.readouterr().out.splitlines()
    out = tmp_path / "out.mcap"
    assert cli.main(["recover", str(path), "-o", str(out)]) == 0
    assert "but 6 message(s) are missing" in capsys.readouterr().out
