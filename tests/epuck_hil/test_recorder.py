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
from epuck_hil import foxglove
from epuck_hil import messages as m
from epuck_hil.recorder import PROFILE, Recorder
from epuck_hil.recover import recover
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


def record_at_1khz(path: str, ready: Any, stop_path: str) -> None:
    """Spawn target: record a wheel command every millisecond until killed."""
    rec = Recorder(path, "epuck")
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


def test_sigkill_loses_at_most_a_quarter_second(tmp_path: Path) -> None:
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
    loss_s = (t_kill - max(msg.publish_time for msg in wheels)) / 1e9
    print(f"kill -9 lost the last {loss_s:.3f} s ({len(seqs)} messages kept)")
    assert 0 <= loss_s <= 0.25, f"lost the last {loss_s:.3f} s"
    assert len(seqs) >= 1000
