"""Recorder: MCAP via record_message and via Zenoh, schemas, Foxglove channels, crash safety."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import signal
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader

from epuck_hil import bus as B
from epuck_hil import messages as m
from epuck_hil.logs import recorder as recorder_module
from epuck_hil.logs.recorder import FSYNC_INTERVAL_S, PROFILE, Recorder
from epuck_hil.logs.recover import recover
from epuck_hil.viz import scene as foxglove
from tests.epuck_hil.test_messages import SAMPLES

pytestmark = pytest.mark.timeout(60)

SPAWN = multiprocessing.get_context("spawn")


def write_sample_log(path: Path, n_wheels: int = 50, robot: str = "epuck") -> Counter[str]:
    """A finished log with every message type, a demonstration and ``n_wheels`` wheel commands."""
    t0 = 1_800_000_000_000_000_000
    with Recorder(path, robot, {"job": "job-1", "parameters": {"population": 40}, "seed": 7,
                                "port": "epucksim://"}, clock_ns=lambda: t0) as rec:
        rec.set_demonstration([[0, 0], [1, 1], [2, 0]], scale=0.05)
        for i, (suffix, msg) in enumerate(SAMPLES.items()):
            rec.record_message(m.key(robot, suffix), m.encode(msg), t0 + i * 1_000_000)
        for i in range(n_wheels):
            t = t0 + 20_000_000 + i * 50_000_000
            rec.record_message(m.key(robot, "cmd/wheels"),
                               m.encode(m.WheelCommand(t_ns=t, seq=i, left=i, right=-i)), t)
        return Counter(rec.counts)


def read_all(path: Path) -> tuple[list[tuple[Any, Any, Any]], Any, list[Any], Any]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        msgs = list(reader.iter_messages(log_time_order=False))
        summary = reader.get_summary()
        metadata = list(reader.iter_metadata())
        header = reader.get_header()
    return msgs, summary, metadata, header


def assert_every_message_validates(msgs: list[tuple[Any, Any, Any]]) -> int:
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    checked = 0
    for schema, channel, message in msgs:
        if schema is None:
            continue
        assert schema.encoding == "jsonschema"
        assert channel.message_encoding == "json"
        if schema.id not in validators:
            doc = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(doc)
            validators[schema.id] = jsonschema.Draft202012Validator(doc)
        validators[schema.id].validate(json.loads(message.data))
        checked += 1
    return checked


def test_record_message_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    counts = write_sample_log(path)
    msgs, summary, metadata, header = read_all(path)
    assert header.profile == PROFILE
    assert assert_every_message_validates(msgs) == len(msgs)
    file_counts = Counter(channel.topic for _, channel, _ in msgs)
    assert file_counts == counts
    assert file_counts["epuck/epuck/cmd/wheels"] == 51
    for suffix in SAMPLES:
        assert file_counts[f"epuck/epuck/{suffix}"] >= 1
    assert {foxglove.SCENE_TOPIC, foxglove.POSE_TOPIC, foxglove.LOG_TOPIC} <= set(file_counts)
    assert summary.statistics.message_count == len(msgs)
    names = {channel.topic: schema.name for schema, channel, _ in msgs}
    assert names["epuck/epuck/cmd/wheels"] == "epuck_hil.WheelCommand"
    assert names["/viz/scene"] == "foxglove.SceneUpdate"
    assert names["/viz/pose"] == "foxglove.PoseInFrame"
    assert names["/viz/log"] == "foxglove.Log"
    # publish time from t_ns, log time as given, per-channel sequence numbers
    wheels = [msg for _, ch, msg in msgs if ch.topic == "epuck/epuck/cmd/wheels"]
    for msg in wheels:
        assert msg.publish_time == json.loads(msg.data)["t_ns"]
    assert [msg.sequence for msg in wheels] == list(range(1, 52))
    result = next(msg for _, ch, msg in msgs if ch.topic == "epuck/epuck/learner/result")
    assert result.publish_time == result.log_time
    # metadata: job, parameters, seed, versions, robot, dialect (from link/status), port
    merged: dict[str, str] = {}
    for record in metadata:
        assert record.name == "epuck_hil"
        merged.update(record.metadata)
    assert merged["job"] == "job-1" and merged["seed"] == "7"
    assert json.loads(merged["parameters"]) == {"population": 40}
    assert merged["robot"] == "epuck" and merged["dialect"] == "epuck1"
    assert merged["port"] == "epucksim://"
    for key in ("epuck_hil_version", "zenoh_version", "mcap_version"):
        assert merged[key] and merged[key] != "unknown"


def test_scene_holds_demonstration_learned_and_executed_paths(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_sample_log(path)
    msgs, *_ = read_all(path)
    scenes = [json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/viz/scene"]
    last = {e["id"]: e for e in scenes[-1]["entities"]}
    assert set(last) == {"demonstration", "learned_path", "executed_path"}
    demo = last["demonstration"]["lines"][0]
    assert demo["type"] == foxglove.LINE_STRIP
    assert [(p["x"], p["y"]) for p in demo["points"]] == [(0, 0), (0.05, 0.05), (0.1, 0)]
    executed = last["executed_path"]["lines"][0]["points"]
    assert [(p["x"], p["y"]) for p in executed] == [(0.0, 0.0), (0.3, 0.1)]
    pose = next(json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/viz/pose")
    assert pose["frame_id"] == "odom"
    assert pose["pose"]["orientation"]["z"] == pytest.approx(0.99978, abs=1e-4)  # sin(3.1/2)


def _draw_long_paths(path: str) -> list[str]:
    """In a fresh process: a job on the built-in sine (1 000 points) and a 3 000-point executed
    path through a recorder; the numba kernels loaded or compiled by then."""
    import numba

    robot, t0 = "epuck", 1_800_000_000_000_000_000
    executed = [[i * 1e-4, 0.01 * (i % 7)] for i in range(3000)]
    with Recorder(Path(path), robot, {}, clock_ns=lambda: t0) as rec:
        rec.record_message(m.key(robot, "job/request"), m.encode(SAMPLES["job/request"]), t0)
        result = dataclasses.replace(SAMPLES["exec/result"], executed_path=executed)
        rec.record_message(m.key(robot, "exec/result"), m.encode(result), t0 + 1)
    import learner.compiled as compiled

    return [name for name, f in vars(compiled).items()
            if isinstance(f, numba.core.registry.CPUDispatcher) and f.signatures]


def test_drawing_loads_no_kernel_in_the_recorder(tmp_path: Path) -> None:
    """A recorder draws in its bus callbacks: a long demonstration or executed path is drawn
    with every k-th point, so nothing there loads (or, on a fresh install, compiles) a kernel
    (seconds, on a busy machine more: the hub drops a session that takes nothing for 5 s)."""
    path = tmp_path / "run.mcap"
    with SPAWN.Pool(1) as pool:
        loaded = pool.apply(_draw_long_paths, (str(path),))
    assert loaded == []
    msgs, *_ = read_all(path)
    scenes = [json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/viz/scene"]
    last = {e["id"]: e for e in scenes[-1]["entities"]}
    for name, n_points, end in (("demonstration", 1000, None), ("executed_path", 3000, 0.2999)):
        points = last[name]["lines"][0]["points"]
        assert 2 <= len(points) <= foxglove.DRAWN_POINTS < n_points
        if end is not None:
            assert points[-1]["x"] == pytest.approx(end)
            assert points[0]["x"] == 0.0


def test_link_status_changes_and_faults_go_to_viz_log(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    status = SAMPLES["link/status"]
    with Recorder(path, "epuck") as rec:
        for state, connected in [("connected", True), ("connected", True), ("lost", False),
                                 ("lost", False), ("connected", True)]:
            msg = dataclasses.replace(status, state=state, connected=connected)
            rec.record_message("link/status", m.encode(msg))
        rec.record_message("fault", m.encode(SAMPLES["fault"]))
    msgs, *_ = read_all(path)
    logs = [json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/viz/log"]
    assert [entry["level"] for entry in logs] == [foxglove.INFO, foxglove.WARNING, foxglove.INFO,
                                                  foxglove.ERROR]
    assert logs[-1]["name"] == "link" and "timeout" in logs[-1]["message"]


def test_malformed_and_unknown_payloads_are_kept_apart(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with Recorder(path, "epuck") as rec:
        rec.record_message("cmd/wheels", b'{"left":1}')
        rec.record_message("cmd/wheels", b"\xff")
        rec.record_message("custom/key", b'{"anything":1}')
        rec.record_message("custom/raw", b"\x00\x01")
        rec.record_message("cmd/wheels", m.encode(SAMPLES["cmd/wheels"]))
        assert rec.malformed == 2
    msgs, *_ = read_all(path)
    assert assert_every_message_validates(msgs) == 3  # the good command, two /viz/log warnings
    malformed = Counter(ch.topic for _, ch, _ in msgs if ch.metadata.get("epuck_hil.malformed"))
    # invalid catalogue payloads, and a foreign key whose payload is not even JSON
    assert malformed == {"epuck/epuck/cmd/wheels": 2, "epuck/epuck/custom/raw": 1}
    topics = Counter(ch.topic for _, ch, _ in msgs)
    assert topics["epuck/epuck/custom/key"] == 1 and topics["epuck/epuck/custom/raw"] == 1


def test_concurrent_writers_lose_nothing(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    per_thread = 2000
    with Recorder(path, "epuck", flush_interval=0.01) as rec:
        def work(k: int) -> None:
            for i in range(per_thread):
                msg = m.Encoders(t_ns=time.time_ns(), seq=k * per_thread + i, left=i, right=i,
                                 raw_left=i, raw_right=i)
                rec.record_message("link/encoders", m.encode(msg))

        threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    msgs, *_ = read_all(path)
    seqs = sorted(json.loads(msg.data)["seq"] for _, ch, msg in msgs
                  if ch.topic == "epuck/epuck/link/encoders")
    assert seqs == list(range(4 * per_thread))


def test_close_is_idempotent_and_late_messages_are_ignored(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "run.mcap", "epuck")
    rec.record_message("fault", m.encode(SAMPLES["fault"]))
    rec.close()
    rec.close()
    rec.record_message("fault", m.encode(SAMPLES["fault"]))
    rec.flush()
    msgs, *_ = read_all(tmp_path / "run.mcap")
    assert Counter(ch.topic for _, ch, _ in msgs)["epuck/epuck/fault"] == 1


def test_timed_flush_puts_messages_on_disk_without_close(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    rec = Recorder(path, "epuck", flush_interval=0.05)
    try:
        rec.record_message("exec/pose", m.encode(SAMPLES["exec/pose"]))
        time.sleep(0.3)
        copy = tmp_path / "copy.mcap"
        copy.write_bytes(path.read_bytes())  # what a kill -9 now would leave
        report = recover(copy, tmp_path / "out.mcap")
        assert report.messages == 2  # the pose and its /viz/pose
    finally:
        rec.close()


def test_record_via_zenoh(tmp_path: Path) -> None:
    endpoint = B.Endpoint.tcp()
    path = tmp_path / "run.mcap"
    with (
        B.Bus.open(endpoint.listen_config(), "r7", source="supervisor") as sup,
        B.Bus.open(endpoint.connect_config(), "r7", source="node") as node,
    ):
        rec = Recorder(path, "r7", {"job": "z"})
        try:
            rec.attach(sup)
            assert B.wait_for_subscriber(node.publisher("cmd/wheels"))
            token = node.declare_liveliness("learner")
            for i in range(500):
                node.publish("cmd/wheels", m.WheelCommand(t_ns=time.time_ns(), seq=i, left=i,
                                                          right=0))
            for suffix, msg in SAMPLES.items():
                node.publish(suffix, msg)
            assert node.drain(10)  # the recorder confirms it has every message
            assert rec.counts["epuck/r7/cmd/wheels"] == 501
            token.undeclare()
            time.sleep(0.1)
        finally:
            rec.close()
        published = node.published
    msgs, *_ = read_all(path)
    file_counts = Counter(ch.topic for _, ch, _ in msgs)
    for suffix, count in published.items():
        assert file_counts[f"epuck/r7/{suffix}"] == count, suffix
    assert file_counts["epuck/r7/cmd/wheels"] == 501
    assert assert_every_message_validates(msgs) == len(msgs)
    seqs = [json.loads(msg.data)["seq"] for _, ch, msg in msgs
            if ch.topic == "epuck/r7/cmd/wheels"]
    assert seqs[:500] == list(range(500))
    logs = [json.loads(msg.data)["message"] for _, ch, msg in msgs if ch.topic == "/viz/log"]
    assert any("learner is alive" in text for text in logs)
    assert any("learner lost" in text for text in logs)


# ------------------------------------------------------------------------------ crash safety


class NotingRecorder(Recorder):
    """A recorder that writes, after each flush, how many wheel commands that flush covered
    (into ``note_path``, so the test knows what must survive a kill without timing anything)."""

    def __init__(self, path: str, note_path: str) -> None:
        self._note = os.open(note_path, os.O_WRONLY | os.O_CREAT, 0o600)
        super().__init__(path, "epuck")

    def flush(self) -> None:
        with self._lock:
            covered = self.counts["epuck/epuck/cmd/wheels"]
        super().flush()
        os.pwrite(self._note, f"{covered:20d}".encode(), 0)


def record_at_1khz(path: str, ready: Any, stop_path: str) -> None:
    """Spawn target: record a wheel command every millisecond until killed."""
    rec = NotingRecorder(path, path + ".flushed")
    period = 0.001
    next_t = time.monotonic()
    i = 0
    while not os.path.exists(stop_path):
        msg = m.WheelCommand(t_ns=time.time_ns(), seq=i, left=i % 1000, right=0)
        rec.record_message("cmd/wheels", m.encode(msg))
        i += 1
        if i == 200:
            ready.set()
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    rec.close()


def test_sigkill_loses_nothing_that_was_flushed(tmp_path: Path) -> None:
    """Every message a completed flush covered survives ``kill -9`` (the time lost, ~0.1 s on a
    quiet machine, is printed: it is the flush thread's period plus the machine's delays)."""
    path = tmp_path / "killed.mcap"
    ready = SPAWN.Event()
    child = SPAWN.Process(target=record_at_1khz,
                          args=(str(path), ready, str(tmp_path / "stop")), daemon=True)
    child.start()
    try:
        assert ready.wait(30)
        time.sleep(1.2)
        t_kill = time.time_ns()
        os.kill(child.pid, signal.SIGKILL)  # type: ignore[arg-type]
        child.join(10)
    finally:
        if child.is_alive():
            child.kill()
            child.join(5)
    assert child.exitcode == -signal.SIGKILL
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - no footer, no reading
        list(make_reader(f).iter_messages())
    report = recover(path, tmp_path / "recovered.mcap")
    assert not report.source_complete
    msgs, *_ = read_all(tmp_path / "recovered.mcap")
    wheels = [msg for _, ch, msg in msgs if ch.topic == "epuck/epuck/cmd/wheels"]
    assert len(wheels) == report.messages
    seqs = [json.loads(msg.data)["seq"] for msg in wheels]
    assert seqs == list(range(len(seqs)))  # a prefix, no holes
    flushed = int(Path(str(path) + ".flushed").read_bytes() or b"0")
    loss_s = (t_kill - max(msg.publish_time for msg in wheels)) / 1e9
    print(f"kill -9 lost the last {loss_s:.3f} s ({len(seqs)} messages kept, "
          f"{flushed} covered by the last completed flush)")
    assert flushed >= 200  # the child flushed at least once after it said it was ready
    assert len(seqs) >= flushed


# ------------------------------------------------------------------------------ splitting


def _metadata_of(path: Path) -> dict[str, str]:
    merged: dict[str, str] = {}
    for record in read_all(path)[2]:
        merged.update(record.metadata)
    return merged


def _topics(path: Path) -> list[str]:
    return [channel.topic for _, channel, _ in sorted(read_all(path)[0],
                                                      key=lambda r: r[2].log_time)]


def test_split_jobs_gives_every_job_its_own_complete_file(tmp_path: Path) -> None:
    """Serve mode: each job request starts a file holding that job (and the latched link state)."""
    names = iter(tmp_path / f"{i}.mcap" for i in range(1, 10))
    rotations: list[tuple[Path, Path]] = []
    robot = "epuck"
    clock = iter(range(1_800_000_000_000_000_000, 1_900_000_000_000_000_000, 1_000_000))
    with Recorder(tmp_path / "0.mcap", robot, {"command": "run", "seed": 0}, split_jobs=True,
                  path_factory=lambda: next(names),
                  on_rotate=lambda a, b: rotations.append((a, b)),
                  clock_ns=lambda: next(clock)) as rec:
        rec.record_message(m.key(robot, "link/status"), m.encode(SAMPLES["link/status"]))
        for job in ("job-a", "job-b"):
            request = dataclasses.replace(SAMPLES["job/request"], job=job, seed=42)
            rec.record_message(m.key(robot, "job/request"), m.encode(request))
            for i in range(3):
                rec.record_message(m.key(robot, "cmd/wheels"),
                                   m.encode(m.WheelCommand(t_ns=i, seq=i, left=i, right=i)))
            result = dataclasses.replace(SAMPLES["exec/result"], job=job)
            rec.record_message(m.key(robot, "exec/result"), m.encode(result))
        paths = list(rec.paths)
    assert paths == [tmp_path / "0.mcap", tmp_path / "1.mcap", tmp_path / "2.mcap"]
    assert rotations == [(paths[0], paths[1]), (paths[1], paths[2])]
    key = f"epuck/{robot}/"
    assert _topics(paths[0]) == [key + "link/status", "/viz/log"]
    for path, job in zip(paths[1:], ("job-a", "job-b"), strict=True):
        topics = _topics(path)  # every file is finished (summary, CRCs) and stands alone
        assert topics[0] == key + "link/status", "the link state is carried into each file"
        assert topics.count(key + "job/request") == 1 and topics.count(key + "exec/result") == 1
        assert topics.count(key + "cmd/wheels") == 3
        meta = _metadata_of(path)
        assert meta["job"] == job and meta["seed"] == "42", "the job's values win"
        assert meta["previous_log"] == paths[paths.index(path) - 1].name
        assert meta["command"] == "run" and meta["robot"] == robot
    assert _metadata_of(paths[0])["next_log"] == "1.mcap"
    assert "next_log" not in _metadata_of(paths[2])


def test_split_by_age_waits_for_the_running_job(tmp_path: Path) -> None:
    """A file older than max_file_s is split only between jobs, never in the middle of one."""
    names = iter(tmp_path / f"{i}.mcap" for i in range(1, 10))
    with Recorder(tmp_path / "0.mcap", "epuck", max_file_s=0.3, flush_interval=0.05,
                  path_factory=lambda: next(names)) as rec:
        rec.record_message("job/request", m.encode(SAMPLES["job/request"]))
        time.sleep(0.8)
        assert rec.paths == [tmp_path / "0.mcap"], "split while a job was running"
        rec.record_message("exec/result", m.encode(SAMPLES["exec/result"]))  # same job id
        deadline = time.monotonic() + 10.0
        while len(rec.paths) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(rec.paths) >= 2, "no split after the job ended"
        rec.record_message("cmd/wheels", m.encode(m.WheelCommand(t_ns=1, seq=1, left=1, right=1)))
        paths = list(rec.paths)
    first = _topics(paths[0])
    assert "epuck/epuck/job/request" in first and "epuck/epuck/exec/result" in first
    assert "epuck/epuck/cmd/wheels" in _topics(paths[-1])
    for path in paths:
        read_all(path)  # finished and CRC-valid


def test_split_under_concurrent_writers_loses_nothing(tmp_path: Path) -> None:
    """Messages from other threads during a split wait for it: the files together hold all."""
    names = iter(tmp_path / f"{i}.mcap" for i in range(1, 100))
    per_thread = 400

    def writer(rec: Recorder, tid: int) -> None:
        for i in range(per_thread):
            rec.record_message("cmd/wheels", m.encode(m.WheelCommand(t_ns=i, seq=i, left=tid,
                                                                     right=i)))

    with Recorder(tmp_path / "0.mcap", "epuck", split_jobs=True,
                  path_factory=lambda: next(names)) as rec:
        threads = [threading.Thread(target=writer, args=(rec, t)) for t in range(3)]
        for t in threads:
            t.start()
        for j in range(10):  # each job ends (its exec/result) before the next one starts
            job = dataclasses.replace(SAMPLES["job/request"], job=f"j{j}")
            rec.record_message("job/request", m.encode(job))
            time.sleep(0.005)
            done = dataclasses.replace(SAMPLES["exec/result"], job=f"j{j}")
            rec.record_message("exec/result", m.encode(done))
        for t in threads:
            t.join()
        paths = list(rec.paths)
    assert len(paths) == 11
    seen: Counter[tuple[float, float]] = Counter()
    for path in paths:
        for _, channel, message in read_all(path)[0]:
            if channel.topic.endswith("cmd/wheels"):
                body = json.loads(message.data)
                seen[(body["left"], body["right"])] += 1
    assert sum(seen.values()) == 3 * per_thread and max(seen.values()) == 1


def test_rotate_refuses_a_path_already_written(tmp_path: Path) -> None:
    with Recorder(tmp_path / "a.mcap", "epuck") as rec:
        with pytest.raises(ValueError, match="already written"):
            rec.rotate(tmp_path / "a.mcap")
        assert rec.rotate(tmp_path / "b.mcap") == tmp_path / "b.mcap"
    assert [p.name for p in rec.paths] == ["a.mcap", "b.mcap"]
    assert _metadata_of(tmp_path / "a.mcap")["next_log"] == "b.mcap"


def test_flush_writes_every_time_and_fsyncs_at_most_once_per_interval(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A flush writes the chunk out (what a kill -9 keeps); the fsync (what a power cut keeps)
    comes at most every FSYNC_INTERVAL_S, and also for a file nothing was written to since."""
    synced: list[int] = []
    monkeypatch.setattr(recorder_module.os, "fsync", synced.append)
    now = [1000.0]
    monkeypatch.setattr(recorder_module.time, "monotonic", lambda: now[0])
    path = tmp_path / "a.mcap"
    beat = m.encode(m.Heartbeat(t_ns=1, cycles=1, state="connected"))
    with Recorder(path, flush_interval=3600) as rec:
        rec.record_message("link/heartbeat", beat)
        rec.flush()
        assert len(synced) == 1
        size = path.stat().st_size
        rec.record_message("link/heartbeat", beat)
        rec.flush()
        assert path.stat().st_size > size  # written out at once…
        assert len(synced) == 1  # …synced later
        now[0] += FSYNC_INTERVAL_S
        rec.flush()
        assert len(synced) == 2  # nothing new, but the last write was not synced yet
        now[0] += FSYNC_INTERVAL_S
        rec.flush()
        assert len(synced) == 2
