"""``epuck-hil sim`` on a real pseudo-terminal: the must-show session byte for byte, per dialect."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest

from firmware_protocol.constants import DIALECTS
from firmware_protocol.pty_server import serve
from firmware_protocol.simulator import SimOptions

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX pty")

VERSION = {
    "epuck1": b"v,Version 1.2.2 August 2008 GCtronic\r\nHW version: FFF7\r\n",
    "epuck2": b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n",
}


def transact(
    fd: int, command: bytes, expected_len: int | None = None, quiet: float = 0.15
) -> bytes:
    """Write one command; read until ``expected_len`` bytes or until the line is quiet."""
    os.write(fd, command)
    data = b""
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        if expected_len is not None and len(data) >= expected_len:
            break
        ready, _, _ = select.select([fd], [], [], quiet if expected_len is None else 0.05)
        if ready:
            data += os.read(fd, 4096)
        elif expected_len is None and data.endswith(b"\r\n"):
            break
    return data


class SimProcess:
    def __init__(self, *args: str, events: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "epuck_hil", "sim", *args, "--events", str(events)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.path = self.proc.stdout.readline().strip()

    def stop(self) -> int:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
        try:
            return self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(5)


def open_raw(path: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    return fd


def parse_q(reply: bytes) -> tuple[int, int]:
    assert reply.startswith(b"q,") and reply.endswith(b"\r\n"), reply
    left, right = reply[2:-2].split(b",")
    return int(left), int(right)


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_must_show_session(dialect: str, tmp_path: Path) -> None:
    spec = DIALECTS[dialect]
    events_path = tmp_path / "events.jsonl"
    sim = SimProcess(
        "--dialect", dialect, "--latency-ms", "0", "--jitter-ms", "0", events=events_path
    )
    try:
        assert sim.path.startswith("/dev/pts/"), sim.path
        fd = open_raw(sim.path)
        try:
            assert transact(fd, b"V\r", len(VERSION[dialect])) == VERSION[dialect]
            t_d_sent = time.monotonic()
            assert transact(fd, b"D,500,-500\r", 3) == b"d\r\n"
            t_d_done = time.monotonic()
            assert transact(fd, b"E\r") == b"e,500,-500\r\n"
            time.sleep(0.2)
            t_q1_sent = time.monotonic()
            q1 = parse_q(transact(fd, b"Q\r"))
            t_q1_done = time.monotonic()
            rate = spec.quantise(500)
            assert rate * (t_q1_sent - t_d_done) - 1 <= q1[0] <= rate * (t_q1_done - t_d_sent) + 1
            assert q1[1] == -q1[0] or abs(q1[1] + q1[0]) <= 1
            time.sleep(0.2)
            t_q2_sent = time.monotonic()
            q2 = parse_q(transact(fd, b"Q\r"))
            t_q2_done = time.monotonic()
            # counters keep advancing at the quantised rate between two readings
            delta = q2[0] - q1[0]
            assert rate * (t_q2_sent - t_q1_done) - 1 <= delta <= rate * (t_q2_done - t_q1_sent) + 1
            assert transact(fd, b"D,5000,0\r", 3) == b"d\r\n"
            time.sleep(0.2)
            assert transact(fd, b"S\r", 3) == b"s\r\n"
            assert transact(fd, b"E\r") == b"e,5000,0\r\n"
            assert transact(fd, b"P,0,0\r", 3) == b"p\r\n"
            assert transact(fd, b"Q\r") == b"q,0,0\r\n"
            assert transact(fd, b"X\r") == b"z,Command not found\r\n"
        finally:
            os.close(fd)
    finally:
        assert sim.stop() == 130
    lines = [json.loads(line) for line in events_path.read_text().splitlines()]
    final = lines[-1]
    assert final["kind"] == "final" and final["dialect"] == dialect
    assert final["step_counters"] == [0, 0] and final["actual_speeds"] == [0.0, 0.0]
    assert final["commanded_speeds"] == [5000, 0]
    speeds = [e for e in lines if e.get("kind") == "speeds"]
    assert [e["detail"]["commanded"] for e in speeds] == [[500, -500], [5000, 0], [5000, 0]]
    fast, stop = speeds[1], speeds[2]
    assert fast["detail"]["clamped"] == [spec.speed_limit, 0]
    # between the clamped D and S the left counter advanced at the clamped, quantised rate
    fast_rate = spec.quantise(5000)
    elapsed = stop["t"] - fast["t"]
    advanced = stop["detail"]["step_counters"][0] - fast["detail"]["step_counters"][0]
    assert abs(advanced - fast_rate * elapsed) <= 1.0
    assert stop["detail"]["step_counters"][1] == fast["detail"]["step_counters"][1]
    # and the first D ran at 500 until the second
    first = speeds[0]
    advanced = fast["detail"]["step_counters"][0] - first["detail"]["step_counters"][0]
    assert abs(advanced - rate * (fast["t"] - first["t"])) <= 1.0


def test_btcom_x_on_pty(tmp_path: Path) -> None:
    sim = SimProcess(
        "--firmware", "btcom", "--latency-ms", "0", "--baud", "0", events=tmp_path / "e"
    )
    try:
        fd = open_raw(sim.path)
        try:
            assert transact(fd, b"V\r") == b"v,Version 2.0.0 January 2008\r\n"
            assert transact(fd, b"P,0,0\r") == b"p\r\n"
            assert transact(fd, b"X\r") == b"x,\r\n"
            assert transact(fd, b"X,4\r") == b"x,1111\r\n"
        finally:
            os.close(fd)
    finally:
        assert sim.stop() == 130


def test_bad_option_exit_code() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "epuck_hil", "sim", "--drop", "2"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "drop" in proc.stderr


def test_sim_help() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "epuck_hil", "sim", "--help"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 0
    for flag in (
        "--dialect", "--latency-ms", "--drop", "--disconnect-at", "--events", "--baud",
        "--power-save", "--no-power-save", "--transport",
    ):
        assert flag in proc.stdout


def test_transport_usb_only_on_the_epuck2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "epuck_hil", "sim", "--transport", "usb"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "--transport usb" in proc.stderr


def test_transport_and_power_save_options_reach_the_simulator(tmp_path: Path) -> None:
    sim = SimProcess(
        "--dialect", "epuck2", "--transport", "usb", "--no-power-save", "--latency-ms", "0",
        "--jitter-ms", "0", events=tmp_path / "events.jsonl",
    )
    try:
        fd = open_raw(sim.path)
        try:
            assert transact(fd, b"C\r") == b"c,8\r\n"  # the e-puck2's selector over USB
        finally:
            os.close(fd)
    finally:
        assert sim.stop() == 130


def test_serve_in_process_with_stop_event(tmp_path: Path) -> None:
    stop = threading.Event()
    paths: list[str] = []
    ready = threading.Event()

    def on_ready(path: str) -> None:
        paths.append(path)
        ready.set()

    events = tmp_path / "events.jsonl"
    thread = threading.Thread(
        target=serve,
        kwargs={
            "options": SimOptions.instant(),
            "events_path": events,
            "on_ready": on_ready,
            "stop": stop,
            "handle_signals": False,
        },
    )
    thread.start()
    try:
        assert ready.wait(5)
        fd = open_raw(paths[0])
        try:
            assert transact(fd, b"D,100,100\r") == b"d\r\n"
            # binary request, answered as one block after the 0x00
            assert len(transact(fd, b"\xaf\xbb\x00", 8)) == 8
        finally:
            os.close(fd)
    finally:
        stop.set()
        thread.join(5)
    assert not thread.is_alive()
    lines = events.read_text().splitlines()
    assert json.loads(lines[0])["kind"] == "speeds"
    assert json.loads(lines[-1])["kind"] == "final"
