"""The viewer node against a serving daemon on the simulator: a Foxglove WebSocket client receives
``/viz/scene`` and the step counters during a job, then the job's log is played back with a seek;
the viewer's sockets are loopback only."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

import pytest

from epuck_hil import messages as m
from epuck_hil.bus import free_tcp_port
from epuck_hil.viz import scene as viz
from epuck_hil.viz.viewer import NICE_INCREMENT
from tests.epuck_hil.test_viewer import PLAY, FoxgloveClient
from tests.helpers.daemon import (
    ProcessTracker,
    _read_table,
    _socket_inodes,
    children_of,
    cmdline,
    epuck_hil_argv,
    multicast_groups,
    node_pids,
    read_log,
    socket_kinds,
    socket_violations,
    wait_for,
)

pytestmark = [pytest.mark.timeout(170), pytest.mark.xdist_group("daemon")]

ROBOT = "epuck"
SMALL_EDA = ("--generations", "12", "--population", "40")
SHORT_DRIVE = ("--scale", "0.03")
ENCODERS = m.key(ROBOT, "link/encoders")
GENERATION = m.key(ROBOT, "learner/generation")


def listening_addresses(pid: int) -> list[str]:
    """``/proc/<pid>/net/tcp{,6}`` local addresses of the process's listening sockets."""
    inodes = _socket_inodes(pid)
    found = []
    for table in ("tcp", "tcp6"):
        for inode, (local, _remote, state) in _read_table(pid, table).items():
            if inode in inodes and state == "0A":  # TCP_LISTEN
                found.append(local)
    return found


def assert_loopback_only(pid: int, port: int, baseline: set[str], samples: int = 10) -> None:
    """Over ``samples`` looks 0.1 s apart, as the daemon's sockets are checked: the process
    listens on 127.0.0.1:``port`` alone, every socket is TCP on loopback (or unix), none is UDP
    or raw, and it joins no multicast group."""
    for _ in range(samples):  # a count of looks, not a duration
        assert listening_addresses(pid) == [f"0100007F:{port:04X}"]
        assert not socket_violations(pid)
        kinds = socket_kinds(pid)
        assert kinds.get("tcp", 0) + kinds.get("tcp6", 0) > 0, kinds
        for table in ("udp", "udp6", "udplite", "udplite6", "raw", "raw6"):
            assert kinds.get(table, 0) == 0, f"{table} socket(s): {kinds}"
        assert not multicast_groups(pid) - baseline
        time.sleep(0.1)


def thread_niceness(pid: int) -> list[int]:
    """The niceness of each thread of ``pid`` (field 19 of ``/proc/<pid>/task/*/stat``)."""
    found = []
    for stat in Path(f"/proc/{pid}/task").glob("*/stat"):
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            found.append(int(stat.read_text().rsplit(")", 1)[1].split()[16]))
    return found


def assert_yields(pid: int) -> None:
    """Every thread of the viewer (its Zenoh and SDK threads too) runs ``NICE_INCREMENT``
    below this process's priority."""
    expected = min(19, os.nice(0) + NICE_INCREMENT)
    niceness = thread_niceness(pid)
    assert len(niceness) > 2 and set(niceness) == {expected}, niceness


def viewer_child(supervisor_pid: int) -> int | None:
    """The ``view`` node a supervisor started (``run --foxglove``), if there is one yet."""
    for child in children_of(supervisor_pid):
        argv = cmdline(child)
        if "epuck_hil" in argv and argv[argv.index("epuck_hil") + 1:][:1] == ["view"]:
            return child
    return None


def _connect(port: int, proc_stderr: object, timeout: float = 30.0) -> FoxgloveClient:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return FoxgloveClient(f"ws://127.0.0.1:{port}")
        except OSError:
            if time.monotonic() > deadline:
                raise AssertionError(f"no viewer on port {port}: {proc_stderr}") from None
            time.sleep(0.2)


def _wait_viewer(tracker: ProcessTracker, argv: list[str], port: int) -> tuple[object, int]:
    proc = tracker.start(epuck_hil_argv(*argv))
    proc.start_readers()
    assert wait_for(lambda: f":{port}" in proc.stderr or proc.popen.poll() is not None, 60.0), \
        proc.stderr
    assert proc.popen.poll() is None, proc.stderr
    return proc, proc.pid


def test_live_viewer_during_a_job_then_the_log_with_a_seek(tracker: ProcessTracker,
                                                          tmp_path: Path) -> None:
    baseline = multicast_groups()
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    daemon = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--log-dir",
                                          str(tmp_path / "logs")))
    daemon.start_readers()
    assert wait_for(lambda: "serving jobs" in daemon.stderr or daemon.popen.poll() is not None,
                    60.0), daemon.stderr
    assert wait_for(lambda: len(node_pids(daemon.pid)) == 2, 30.0)
    tracker.track_children(daemon.pid)

    # the live viewer, a node of its own, loopback by default
    port = free_tcp_port()
    viewer, viewer_pid = _wait_viewer(
        tracker, ["view", "--connect", locator, "--foxglove", f":{port}"], port)
    client = _connect(port, viewer)
    try:
        assert client.subprotocol == "foxglove.sdk.v1"
        assert_loopback_only(viewer_pid, port, baseline)
        assert_yields(viewer_pid)
        assert client.wait_for(lambda c: {viz.SCENE_TOPIC, ENCODERS} <= set(c.topics()), 10.0)
        client.subscribe([viz.SCENE_TOPIC, ENCODERS, viz.POSE_TOPIC, viz.LOG_TOPIC, GENERATION])
        time.sleep(0.3)
        teach = tracker.start(epuck_hil_argv("teach", "--connect", locator, "--demo", "sine",
                                             *SMALL_EDA, *SHORT_DRIVE))
        teach.start_readers()
        assert client.wait_for(lambda c: c.of(ENCODERS) and len(c.of(viz.SCENE_TOPIC)) >= 3
                               and c.of(viz.POSE_TOPIC), 120.0), teach.stderr
        assert teach.wait(120.0) == 0, teach.stderr
        client.poll(1.0)
        for received in client.received:
            client.validate(received)
        ids = {e["id"] for r in client.of(viz.SCENE_TOPIC) for e in r.value["entities"]}
        assert {"demonstration", "learned_path", "executed_path"} <= ids
        # the learning drawn while it happens, from the generations that carry it
        assert {"population", "best_path", "distribution_area"} <= ids
        drawn = [r.value for r in client.of(GENERATION) if r.value.get("population")]
        assert drawn and all(g["area_outline"] for g in drawn)
        assert client.of(GENERATION)
        assert any(i.startswith("executed_path/") for i in ids), "the path grows while driving"
        assert any("reached" in r.value["message"] for r in client.of(viz.LOG_TOPIC))
    finally:
        client.close()
    viewer.popen.send_signal(signal.SIGINT)
    assert viewer.wait(15.0) == 130, viewer.stderr
    assert "received" in viewer.stdout, viewer.stdout
    daemon.popen.send_signal(signal.SIGINT)
    assert daemon.wait(30.0) == 130, daemon.stderr

    # the job's log, played back with Foxglove's controls
    job_log = max((tmp_path / "logs").glob("*.mcap"), key=lambda p: p.stat().st_size)
    contents = read_log(job_log)
    times = [t for topic, *_rest, t in contents.messages if topic == ENCODERS]
    start, end = contents.messages[0][4], contents.messages[-1][4]
    port = free_tcp_port()
    player, player_pid = _wait_viewer(tracker, ["view", "--log", str(job_log),
                                                "--foxglove", f"127.0.0.1:{port}"], port)
    client = _connect(port, player)
    try:
        assert_loopback_only(player_pid, port, baseline)
        assert client.wait_for(lambda c: {viz.SCENE_TOPIC, ENCODERS} <= set(c.topics()), 10.0)
        assert client.server_info["dataStartTime"] == viz.timestamp(start)
        client.subscribe([viz.SCENE_TOPIC, ENCODERS])
        time.sleep(0.3)
        poses = [t for topic, *_rest, t in contents.messages if topic == m.key(ROBOT, "exec/pose")]
        seek = poses[len(poses) // 2]  # half-way through the drive
        client.playback(PLAY, speed=2.0, seek_ns=seek, request_id="seek")
        assert client.wait_for(lambda c: c.of(viz.SCENE_TOPIC) and len(c.of(ENCODERS)) >= 5,
                               30.0), player.stderr
        scene = client.of(viz.SCENE_TOPIC)[0]
        assert scene.log_time == seek
        expected = viz.SceneState()  # the log's scene updates before the seek, folded
        for topic, _name, _schema, data, t in contents.messages:
            if topic == viz.SCENE_TOPIC and t < seek:
                expected.apply(json.loads(data))
        assert scene.value == json.loads(viz.encode(expected.snapshot()))
        assert "learned_path" in {e["id"] for e in scene.value["entities"]}
        assert min(r.log_time for r in client.of(ENCODERS)) >= seek
        assert [r.log_time for r in client.of(ENCODERS)[:5]] == [t for t in times
                                                                  if t >= seek][:5]
        for received in client.received:
            client.validate(received)
        assert start <= seek <= end
    finally:
        client.close()
    player.popen.send_signal(signal.SIGINT)
    assert player.wait(15.0) == 130, player.stderr


def _has_option(command: str, option: str) -> bool:
    from epuck_hil import cli

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return option in sub.choices[command].format_help()  # type: ignore[attr-defined]


@pytest.mark.skipif(not _has_option("run", "--foxglove"), reason="run --foxglove not wired")
def test_run_foxglove_then_replay_foxglove(tracker: ProcessTracker, tmp_path: Path) -> None:
    """``run --foxglove`` starts the viewer as one more node, loopback only, on the hub's
    watcher link (its own unix socket: the step counters arrive downsampled); ``replay LOG
    --foxglove`` plays the log with a seek, loopback only."""
    baseline = multicast_groups()
    port = free_tcp_port()
    run = tracker.start(epuck_hil_argv("run", "--demo", "sine", "--foxglove", f":{port}",
                                       "--log-dir", str(tmp_path / "logs"), *SMALL_EDA,
                                       *SHORT_DRIVE))
    run.start_readers()
    client = _connect(port, run, 60.0)
    try:
        assert client.wait_for(lambda c: ENCODERS in c.topics(), 10.0)
        tracker.track_children(run.pid)
        node = viewer_child(run.pid)
        assert node is not None
        tracker.pids.add(node)
        argv = cmdline(node)  # on the hub's watcher link, where the control-rate keys thin out
        assert argv[argv.index("--via") + 1].startswith("unixsock-stream/"), argv
        client.subscribe([viz.SCENE_TOPIC, ENCODERS])
        assert_loopback_only(node, port, baseline)
        assert_yields(node)
        assert client.wait_for(lambda c: c.of(ENCODERS) and c.of(viz.SCENE_TOPIC), 120.0), \
            run.stderr
        for received in client.received:
            client.validate(received)
    finally:
        client.close()
    assert run.wait(150.0) == 0, run.stderr
    (log,) = (tmp_path / "logs").glob("*.mcap")
    poses = [t for topic, *_rest, t in read_log(log).messages
             if topic == m.key(ROBOT, "exec/pose")]
    port = free_tcp_port()
    replay = tracker.start(epuck_hil_argv("replay", str(log), "--foxglove", f":{port}"))
    replay.start_readers()
    client = _connect(port, replay)
    try:
        assert_loopback_only(replay.pid, port, baseline)
        assert client.wait_for(lambda c: ENCODERS in c.topics(), 10.0)
        client.subscribe([viz.SCENE_TOPIC, ENCODERS])
        time.sleep(0.3)
        seek = poses[len(poses) // 2]
        client.playback(PLAY, speed=2.0, seek_ns=seek)
        assert client.wait_for(lambda c: c.of(viz.SCENE_TOPIC) and c.of(ENCODERS), 30.0)
        assert client.of(viz.SCENE_TOPIC)[0].log_time == seek
        assert min(r.log_time for r in client.of(ENCODERS)) >= seek
        for received in client.received:
            client.validate(received)
    finally:
        client.close()
    replay.popen.send_signal(signal.SIGINT)
    assert replay.wait(15.0) == 130, replay.stderr
