"""What the recorder does to cost less per robot: canonical telemetry written as received (and
nothing the validator refuses on a typed channel), one flush thread for a whole network."""

from __future__ import annotations

import json
import random
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from epuck_hil import messages as m
from epuck_hil.logs.network import NetworkRecorder
from epuck_hil.logs.reader import open_log
from epuck_hil.logs.recorder import CANONICAL, RAW_TYPES, Recorder
from epuck_hil.memory_bus import MemoryBus, MemoryNetwork, MemoryNetworkBus
from epuck_hil.messages import (
    Encoders,
    ExecResult,
    Fault,
    Generation,
    Heartbeat,
    LinkStatus,
    Pose,
    WheelCommand,
    Wire,
)

T = 1_700_000_000_123_456_789

SAMPLES = [
    Encoders(t_ns=T, seq=3, left=-12, right=40_000, raw_left=65_524, raw_right=40_000),
    Wire(t_ns=T, tx="\\xff\\x01Q\\r", rx='a "b" \\\\ c', rtt_ms=48.25, retries=0, ok=True, seq=7),
    Wire(t_ns=T, tx="S\\r", rx="", rtt_ms=1e-05, retries=2, ok=False, seq=None),
    WheelCommand(t_ns=T, seq=0, left=-300.5, right=1.5e20),
    Heartbeat(t_ns=T, cycles=12, state="connected"),
    Pose(t_ns=T, x=0.012, y=-3.0, theta=3.14159, progress=None),
    Fault(source="link", kind="command_timeout", detail="no wheel command for 0.50 s", t_ns=T,
          seq=1),
    LinkStatus(connected=True, port="/dev/pts/3", dialect=None, firmware="asercom", retries=0,
               timeouts=1, reconnects=0, resyncs=0, transactions=9, state="connected", t_ns=T),
    Generation(job="j1", generation=4, best=None, mean_selected=0.5, mean_population=0.25,
               area_fraction=0.125, elapsed_ms=12.0, excluded="",
               population=[[[0.0, 1.5], [2.25, -3e-05]], [[1e+16, 0.5]]],
               best_path=[[0.0, 0.0], [1.0, 2.0]], area_outline=None),
    ExecResult(job="j1", executed_path=[[0.0, 0.0], [0.012, -0.5]], fitness=0.97,
               final_error_m=0.004, duration_s=9.5, outcome="reached", detail=None),
]


def test_every_telemetry_key_has_a_canonical_form_our_encoder_matches() -> None:
    """The high-rate keys (the link's and the wheel commands) are written without parsing:
    what our nodes encode matches their form, and the form rebuilds the same message."""
    for cls in (Encoders, Wire, WheelCommand, Heartbeat):
        assert cls in RAW_TYPES
    for msg in SAMPLES:
        form = CANONICAL[type(msg)]
        data = m.encode(msg)
        assert form.match(data) is not None, data
        assert form.build(data) == m.decode(type(msg), data)


def _mutations(data: bytes, rng: random.Random) -> list[bytes]:
    out = []
    alphabet = b'0123456789-+.eE"\\,:{}[] natrufl\x00\xff\x7fxu'
    for _ in range(300):
        b = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b) + 1)
            kind = rng.random()
            if kind < 0.4 and i < len(b):
                b[i] = rng.choice(alphabet)
            elif kind < 0.7:
                b[i:i] = bytes([rng.choice(alphabet)])
            elif i < len(b):
                del b[i]
        out.append(bytes(b))
    return out


def test_an_integer_in_an_array_of_floats_is_left_to_the_validator() -> None:
    """Arrays of floats are taken as parsed only when every item is written as a float."""
    form = CANONICAL[Generation]
    data = m.encode(SAMPLES[-2]).replace(b"[1.0,2.0]", b"[1,2.0]")
    assert form.match(data) is None
    assert m.decode(Generation, data).best_path == [[0.0, 0.0], [1.0, 2.0]]


def test_the_canonical_forms_accept_nothing_the_validator_refuses() -> None:
    """Random edits of canonical bytes: whatever a form still matches, the full validation
    accepts too, as the same message (so a typed channel never holds an invalid payload)."""
    rng = random.Random(18)
    matched = 0
    for msg in SAMPLES:
        cls = type(msg)
        form = CANONICAL[cls]
        for data in _mutations(m.encode(msg), rng):
            if form.match(data) is None:
                continue
            matched += 1
            assert form.build(data) == m.decode(cls, data), data
    assert matched > 50  # the edits that keep the shape (a digit for a digit) were tried


def test_foreign_bytes_are_still_validated(tmp_path: Path) -> None:
    """A payload in another encoder's shape (spaces, fields reordered) is validated and kept on
    the typed channel; a malformed one on a raw key still goes to the malformed channel."""
    path = tmp_path / "run.mcap"
    reordered = json.dumps({"seq": 1, "t_ns": T, "left": 1, "right": 2, "raw_left": 1,
                            "raw_right": 2}).encode()
    with Recorder(path, "epuck") as rec:
        rec.record_message("link/encoders", m.encode(SAMPLES[0]))
        rec.record_message("link/encoders", reordered)
        rec.record_message("link/encoders", b'{"t_ns":1,"seq":-1,"left":1,"right":2,'
                                            b'"raw_left":1,"raw_right":2}')
        rec.record_message("link/heartbeat", b'{"t_ns":1,"cycles":2,"state":"x","more":1}')
        rec.record_message("cmd/wheels", b'{"t_ns":1,"seq":0,"left":NaN,"right":0}')
        assert rec.malformed == 3
    log = open_log(path)
    typed = Counter(c.topic for c in log.channels if c.schema_name and not c.malformed
                    for _ in range(c.count))
    assert typed["epuck/epuck/link/encoders"] == 2
    assert sum(c.count for c in log.channels if c.malformed) == 3
    times = [msg.publish_time for msg in log.iter_messages()
             if msg.topic == "epuck/epuck/link/encoders"]
    assert times[0] == T  # the canonical one's publish time is its t_ns, as before


def test_one_flush_thread_for_every_robot_and_files_are_flushed(tmp_path: Path) -> None:
    """A network recorder of three robots runs one flush thread (not one per robot), and it
    still puts each robot's messages on disk without a close."""
    network = MemoryNetwork()
    recorder = NetworkRecorder(tmp_path, recorder_options={"flush_interval": 0.05})
    net = MemoryNetworkBus(network)
    recorder.attach(net)
    buses = [MemoryBus(network, f"r{i}", source="link") for i in range(3)]
    try:
        for bus in buses:
            bus.publish("link/heartbeat", Heartbeat(t_ns=time.time_ns(), cycles=1,
                                                    state="connected"))
        deadline = time.monotonic() + 30
        while len(recorder.recorded_robots) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(recorder.recorded_robots) == 3
        flushers = [t for t in threading.enumerate() if t.name == "mcap-flush" and t.is_alive()]
        assert len(flushers) == 1

        def on_disk(robot: str) -> bool:
            rec = recorder.recorder(robot)
            assert rec is not None
            try:
                log = open_log(rec.path, allow_incomplete=True)
            except Exception:
                return False
            return any(msg.topic.endswith("link/heartbeat") for msg in log.iter_messages())

        while not all(on_disk(f"r{i}") for i in range(3)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(on_disk(f"r{i}") for i in range(3))
    finally:
        recorder.close()
        net.close()
        network.stop()
    assert not any(t.name == "mcap-flush" and t.is_alive() for t in threading.enumerate())


@pytest.mark.parametrize("cls", sorted(set(m.KEYS.values()) - set(CANONICAL),
                                       key=lambda c: c.__name__))
def test_nested_payloads_have_no_canonical_form(cls: type) -> None:
    """Requests and learned results (their free-form parameters): always fully validated."""
    assert cls not in RAW_TYPES
