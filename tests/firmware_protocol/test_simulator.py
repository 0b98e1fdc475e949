"""Simulated e-puck: golden replies written by hand from docs/epuck-protocol.md, parser corners,
kinematics, faults. Every test runs on an injected clock; nothing sleeps."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.constants import BANNER, EPUCK1, EPUCK2
from firmware_protocol.simulator import (
    SimArena,
    SimOptions,
    SimulatedEpuck,
    c_sscanf_ints,
    parse_sim_query,
)


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def make(dialect: str = "epuck1", *, seed: int = 0, **changes):
    clock = FakeClock()
    options = SimOptions.instant(sensor_noise=0.0, **changes)
    return SimulatedEpuck(dialect, clock=clock, seed=seed, options=options), clock


def tx(sim: SimulatedEpuck, data: bytes) -> bytes:
    sim.write(data)
    return sim.read()


V1 = b"v,Version 1.2.2 August 2008 GCtronic\r\nHW version: FFF7\r\n"
V2 = b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n"


# ------------------------------------------------------------------ golden sessions


@pytest.mark.parametrize(
    ("dialect", "version", "fast_clamp"),
    [("epuck1", V1, 1000), ("epuck2", V2, 1100)],
)
def test_golden_session(dialect: str, version: bytes, fast_clamp: int) -> None:
    sim, clock = make(dialect)
    assert tx(sim, b"V\r") == version
    assert tx(sim, b"D,500,-500\r") == b"d\r\n"
    assert tx(sim, b"E\r") == b"e,500,-500\r\n"
    clock.advance(1.0)
    assert tx(sim, b"Q\r") == b"q,500,-500\r\n"
    assert tx(sim, b"D,5000,0\r") == b"d\r\n"
    assert sim.clamped_speeds == (fast_clamp, 0)
    clock.advance(0.5)
    assert tx(sim, b"S\r") == b"s\r\n"
    # E: last commanded, unclamped, not cleared by S
    assert tx(sim, b"E\r") == b"e,5000,0\r\n"
    assert sim.commanded_speeds == (5000, 0)
    assert sim.actual_speeds == (0.0, 0.0)
    expected_left = 500 + math.floor(
        0.5 * (EPUCK1 if dialect == "epuck1" else EPUCK2).quantise(5000)
    )
    assert tx(sim, b"Q\r") == f"q,{expected_left},-500\r\n".encode()
    assert tx(sim, b"P,0,0\r") == b"p\r\n"
    clock.advance(1.0)
    assert tx(sim, b"Q\r") == b"q,0,0\r\n"
    assert tx(sim, b"X\r") == b"z,Command not found\r\n"


def test_btcom_and_webots_versions_and_x() -> None:
    sim, _ = make(firmware="btcom")
    assert tx(sim, b"V\r") == b"v,Version 2.0.0 January 2008\r\n"
    assert tx(sim, b"X,3\r") == b"x,111\r\n"
    assert tx(sim, b"P,0,0\r") == b"p\r\n"
    assert tx(sim, b"X\r") == b"x,\r\n"  # BTcom's X reuses the P variable
    sim, _ = make(firmware="webots")
    assert tx(sim, b"V\r") == b"v,Version 1.5.3 November 2016 (Webots)\r\nHW version: FFF7\r\n"
    assert tx(sim, b"X,2\r") == b"x,11\r\n"


def test_epuck2_rejects_epuck1_firmwares() -> None:
    with pytest.raises(ValueError, match="firmware"):
        make("epuck2", firmware="btcom")


def test_misc_ascii_replies() -> None:
    sim, _ = make()
    assert tx(sim, b"C\r") == b"c,3\r\n"
    assert tx(sim, b"I\r") == b"i,1,40,40,8,3200\r\n"
    assert tx(sim, b"J,0,20,20,4\r") == b"j\r\n"
    assert tx(sim, b"I\r") == b"i,0,20,20,4,400\r\n"
    assert tx(sim, b"J,1,100,100,1\r") == b"j\r\n"  # too big for the buffer: back to defaults
    assert tx(sim, b"I\r") == b"i,1,40,40,1,3200\r\n"
    assert tx(sim, b"L,8,1\r") == b"l\r\n"
    assert sim.leds["ring"] == [True] * 8
    assert tx(sim, b"B,1\r") == b"b\r\n"
    assert tx(sim, b"F,1\r") == b"f\r\n"
    assert tx(sim, b"S\r") == b"s\r\n"
    assert sim.leds == {"ring": [False] * 8, "body": True, "front": True}  # S: ring only
    assert tx(sim, b"T,1\r") == b"t\r\n"
    assert tx(sim, b"t\r") == b"t\r\n"  # lowercase t is upper-cased to T
    assert tx(sim, b"N\r") == b"n,0,0,0,0,0,0,0,0\r\n"
    assert tx(sim, b"O\r") == b"o,3520,3568,3772,3749,3862,3784,3766,3451\r\n"
    assert tx(sim, b"G\r") == b"g IR check : 0x0, address : 0x0, data : 0x0\r\n"
    assert tx(sim, b"W,1,2,3\r") == b"w\r\n"
    assert tx(sim, b"Y,4,5\r") == b"y,4,5\r\ny,0\r\n"
    assert tx(sim, b"?\r") == b"z,Command not found\r\n"
    help_text = tx(sim, b"H\r")
    assert help_text.startswith(b'\n"A"') and help_text.endswith(b"\r\n")


def test_k_two_lines_with_busy_period() -> None:
    sim, clock = make(calibration_s=1.0)
    assert tx(sim, b"K\r") == b"k, Starting calibration - Remove any object in sensors range\r\n"
    clock.advance(0.5)
    assert tx(sim, b"V\r") == b""  # still calibrating: V waits in the RX buffer
    clock.advance(0.6)
    assert sim.read() == b"k, Calibration finished\r\n" + V1


# ------------------------------------------------------------------ parser corner cases


def test_leading_terminators_are_skipped() -> None:
    sim, _ = make()
    assert tx(sim, b"\r\n\r\n\nV\r") == V1
    assert tx(sim, b"\x00\x00V\n") == V1  # idle NULs ignored, \n also terminates


def test_lowercase_accepted() -> None:
    sim, _ = make()
    assert tx(sim, b"d,100,-100\r") == b"d\r\n"
    assert tx(sim, b"e\r") == b"e,100,-100\r\n"
    assert tx(sim, b"v\r") == V1


def test_b_and_g_exempt_on_asercom_only() -> None:
    sim, _ = make()
    assert tx(sim, b"b\r") == b"b,2300 (53%)\r\n"
    assert tx(sim, b"g\r") == b"g,0,0,0\r\n"
    assert tx(sim, b"B,0\r") == b"b\r\n"
    sim, _ = make(firmware="btcom")
    assert tx(sim, b"b\r") == b"b\r\n"  # upper-cased to B (body LED)
    assert tx(sim, b"g\r") == b"g IR check : 0x0, address : 0x0, data : 0x0\r\n"
    sim, _ = make("epuck2")
    assert tx(sim, b"b\r") == b"b,3195 (63%)\r\n"


def test_sscanf_failures_leave_values_unchanged_and_still_reply() -> None:
    sim, _ = make()
    assert tx(sim, b"D,100,200\r") == b"d\r\n"
    assert tx(sim, b"D 1 2\r") == b"d\r\n"
    assert tx(sim, b"E\r") == b"e,100,200\r\n"
    assert tx(sim, b"D,300\r") == b"d\r\n"
    assert tx(sim, b"E\r") == b"e,300,200\r\n"
    assert tx(sim, b"D,abc,5\r") == b"d\r\n"
    assert tx(sim, b"E\r") == b"e,300,200\r\n"
    assert tx(sim, b"D, 50, -60\r") == b"d\r\n"  # %d skips spaces
    assert tx(sim, b"E\r") == b"e,50,-60\r\n"
    assert sim.clamped_speeds == (50, -60)


def test_c_sscanf_ints() -> None:
    assert c_sscanf_ints(b"D,1,2\r", "D,%d,%d\r") == [1, 2]
    assert c_sscanf_ints(b"D,+7,-\r", "D,%d,%d\r") == [7]
    assert c_sscanf_ints(b"D,\t 9,3", "D,%d,%d") == [9, 3]
    assert c_sscanf_ints(b"D,1\x00,2", "D,%d,%d") == [1]
    assert c_sscanf_ints(b"X", "D,%d") == []


def test_int16_parse_wrap_on_epuck1() -> None:
    sim, _ = make()
    assert tx(sim, b"D,70000,-1\r") == b"d\r\n"
    assert tx(sim, b"E\r") == b"e,4464,-1\r\n"  # 70000 in a 16-bit int
    sim, _ = make("epuck2")
    tx(sim, b"D,70000,-1\r")
    assert tx(sim, b"E\r") == b"e,70000,-1\r\n"


def test_crlf_then_binary_is_swallowed() -> None:
    sim, _ = make()
    assert tx(sim, b"S\r\n") == b"s\r\n"
    assert tx(sim, b"\xb2\x00") == b""  # −'N', 0 became the start of an ASCII line
    assert tx(sim, b"\r") == b"z,Command not found\r\n"
    assert tx(sim, b"\xb2\x00") == struct.pack("<8H", *[0] * 8)  # now in sync again


def test_binary_reply_only_after_nul_as_one_block() -> None:
    sim, clock = make()
    tx(sim, b"D,500,-500\r")
    clock.advance(1.0)
    assert tx(sim, b"\xaf") == b""  # −'Q'
    assert tx(sim, b"\xbb") == b""  # −'E'
    assert tx(sim, b"\xb1") == b""  # −'O'
    reply = tx(sim, b"\x00")
    assert reply == (
        struct.pack("<hh", 500, -500)
        + struct.pack("<hh", 500, -500)
        + struct.pack("<8H", 3520, 3568, 3772, 3749, 3862, 3784, 3766, 3451)
    )


def test_unknown_binary_and_ascii_inside_binary_are_silent() -> None:
    sim, _ = make()
    assert tx(sim, b"\x80\x00") == b""
    assert tx(sim, b"\xff\x00") == b""  # −1: no such command on e-puck1
    assert tx(sim, b"\xf8\x00") == b""  # −0x08 exists only on e-puck2
    assert tx(sim, b"\xb2V\r\x00") == bytes(16)  # 'V', '\r' consumed as ignored commands
    sim2, _ = make("epuck2")
    assert len(tx(sim2, b"\xf8\x00")) == 103


def test_binary_set_payload_may_contain_nul() -> None:
    sim, _ = make()
    assert tx(sim, b"\xbc" + struct.pack("<hh", 256, 0) + b"\x00") == b""
    assert tx(sim, b"E\r") == b"e,256,0\r\n"
    assert sim.actual_speeds == (10000 / 39, 0.0)
    assert tx(sim, b"\xb0" + struct.pack("<hh", 0, 7) + b"\x00") == b""  # −'P'
    assert sim.step_counters == (0, 7)


def test_binary_epuck2_sizes_and_counters() -> None:
    sim, clock = make("epuck2")
    sizes = {b"\xf8": 103, b"\xb3": 8, b"\xb2": 16, b"\xaf": 4, b"\x9f": 6, b"\xbf": 12}
    for command, size in sizes.items():
        assert len(tx(sim, command + b"\x00")) == size
    # −0x09 set all actuators + −0x08 get all sensors: the canonical 22-byte packet
    packet = b"\xf7" + bytes([0]) + struct.pack("<hh", 300, 300) + bytes(14) + b"\xf8\x00"
    assert len(packet) == 22
    assert tx(sim, packet) == b""  # AS2 sleeps 10 ms after −0x09
    clock.advance(0.011)
    assert len(sim.read()) == 103
    assert sim.commanded_speeds == (300, 300)
    clock.advance(1.0)
    reply = tx(sim, b"\xf8\x00")
    assert struct.unpack_from("<hh", reply, 79) == sim.step_counters
    assert sim.step_counters[0] == math.floor(1.011 * EPUCK2.quantise(300))


def test_epuck1_binary_u_sends_mic_buffer_ahead() -> None:
    sim, _ = make()
    reply = tx(sim, b"\xaf\xab\x00")  # −'Q', −'U'
    assert len(reply) == 600 + 4 + 1


# ------------------------------------------------------------------ kinematics


@pytest.mark.parametrize(
    ("dialect", "command", "expected_rates"),
    [
        ("epuck1", b"D,700,300\r", (10000 / 14, 10000 / 33)),
        ("epuck1", b"D,2000,-2000\r", (1000.0, -1000.0)),
        ("epuck2", b"D,5000,-5000\r", (50000 / 45, -50000 / 45)),
        ("epuck2", b"D,700,-300\r", (50000 / 71, -50000 / 166)),
    ],
)
def test_counters_advance_at_clamped_quantised_rate(dialect, command, expected_rates) -> None:
    sim, clock = make(dialect)
    tx(sim, command)
    assert sim.actual_speeds == pytest.approx(expected_rates)
    for _ in range(30):  # many lazy readings must not drift
        clock.advance(0.1)
        assert sim.step_counters is not None
    left, right = sim.step_counters
    assert abs(left - 3.0 * expected_rates[0]) < 1.0
    assert abs(right - 3.0 * expected_rates[1]) < 1.0
    assert left == int(3.0 * expected_rates[0] + 1e-6)
    assert right == math.copysign(int(3.0 * abs(expected_rates[1]) + 1e-6), expected_rates[1])


def test_keeps_driving_when_silent_and_int16_wrap() -> None:
    sim, clock = make()
    tx(sim, b"D,500,-500\r")
    clock.advance(100.0)
    assert sim.step_counters == (50000, -50000)
    assert tx(sim, b"Q\r") == b"q,-15536,15536\r\n"
    assert tx(sim, b"\xaf\x00") == struct.pack("<hh", -15536, 15536)


def test_epuck2_ascii_counters_are_32_bit_binary_16_bit() -> None:
    sim, clock = make("epuck2")
    tx(sim, b"D,500,-500\r")
    clock.advance(100.0)
    assert tx(sim, b"Q\r") == b"q,50000,-50000\r\n"
    assert tx(sim, b"\xaf\x00") == struct.pack("<hh", -15536, 15536)


def test_p_sets_counters_without_moving() -> None:
    sim, clock = make()
    pose = sim.pose
    assert tx(sim, b"P,1000,-1000\r") == b"p\r\n"
    clock.advance(1.0)
    assert sim.step_counters == (1000, -1000)
    assert sim.pose == pose
    assert tx(sim, b"Q\r") == b"q,1000,-1000\r\n"


def test_pose_straight_and_spin() -> None:
    sim, clock = make(power_save=False)  # the power-save delays: test_sim_motors.py
    tx(sim, b"D,500,500\r")
    clock.advance(2.0)
    x, y, theta = sim.pose
    assert x == pytest.approx(1000 * EPUCK1.metres_per_step)
    assert y == pytest.approx(0.0, abs=1e-12) and theta == pytest.approx(0.0, abs=1e-12)
    tx(sim, b"D,-250,250\r")
    clock.advance(0.5)
    expected = 2 * 125 * EPUCK1.metres_per_step / EPUCK1.axle_m
    assert sim.pose[2] == pytest.approx(expected)
    assert sim.pose[0] == pytest.approx(x)


def test_remote_key_drives_and_shows_in_e() -> None:
    sim, _ = make()
    sim.press_remote_key(2)
    assert tx(sim, b"E\r") == b"e,600,600\r\n"
    assert sim.events[-1][1] == "speeds"


# ------------------------------------------------------------------ R and resets


def test_reset_epuck1_replies_r_then_banner() -> None:
    sim, clock = make(boot_s=1.0)
    tx(sim, b"D,500,500\r")
    clock.advance(1.0)
    assert tx(sim, b"R\r") == b"r\r\n"
    assert tx(sim, b"V\r") == b""  # lost while the MCU boots
    clock.advance(0.5)
    assert sim.read() == b""
    clock.advance(0.6)
    assert sim.read() == BANNER
    assert sim.step_counters == (0, 0) and sim.actual_speeds == (0.0, 0.0)
    assert tx(sim, b"E\r") == b"e,0,0\r\n"
    assert tx(sim, b"Q\r") == b"q,0,0\r\n"
    assert any(kind == "reset" for _, kind, _ in sim.events)


def test_reset_epuck2_is_silent_noop() -> None:
    sim, clock = make("epuck2")
    tx(sim, b"D,500,500\r")
    assert tx(sim, b"R\r") == b""
    clock.advance(1.0)
    assert sim.read() == b""
    assert sim.step_counters == (500, 500)
    assert tx(sim, b"E\r") == b"e,500,500\r\n"


def test_reset_at_hardware_reset() -> None:
    sim, clock = make(reset_at=2.0, boot_s=0.5)
    tx(sim, b"D,500,500\r")
    clock.advance(2.6)
    assert sim.read() == BANNER
    assert sim.step_counters == (0, 0)


# ------------------------------------------------------------------ wire and faults


def test_latency_and_byte_time() -> None:
    clock = FakeClock(0.0)
    opts = SimOptions(latency_ms=20.0, jitter_ms=0.0, sensor_noise=0.0)
    sim = SimulatedEpuck(clock=clock, options=opts)
    byte = 10 / 115200
    sim.write(b"V\r")
    assert sim.read() == b""
    first = 0.02 + 2 * byte + byte + 0.02  # in: latency + 2 bytes; out: 1 byte + latency
    clock.t = first - 1e-6
    assert sim.in_waiting == 0
    assert sim.next_delivery_time() == pytest.approx(first)
    clock.t = first + (len(V1) - 1) * byte + 1e-9
    assert sim.in_waiting == len(V1)
    assert sim.read(5) == V1[:5]
    assert sim.read() == V1[5:]
    assert sim.next_delivery_time() is None


def test_each_reply_byte_is_readable_exactly_at_its_wire_time() -> None:
    clock = FakeClock(0.0)
    opts = SimOptions(latency_ms=0.0, jitter_ms=0.0, sensor_noise=0.0)
    sim = SimulatedEpuck(clock=clock, options=opts)
    byte = 10 / 115200
    sim.write(b"V\r")
    # nothing queued yet: "V" only starts a line; the firmware may write once the \r is in
    assert sim.wait_target(len(V1)) == (pytest.approx(2 * byte), False)
    assert sim.bytes_in_flight == 0
    clock.t = 2 * byte  # the \r is in: the whole reply is queued, byte i due at (3 + i) bytes
    due = [(3 + i) * byte for i in range(len(V1))]
    assert sim.bytes_in_flight == len(V1) and sim.in_waiting == 0
    target, queued = sim.wait_target(len(V1))
    assert queued and target == pytest.approx(due[-1])
    assert sim.wait_target(5)[0] == pytest.approx(due[4])
    assert sim.wait_target(10_000)[0] == pytest.approx(due[-1])  # never past the last queued byte
    got = b""
    for i in (0, 1, 7, 20, len(V1) - 1):
        clock.t = due[i] - 1e-9
        assert len(got) + sim.in_waiting == i  # byte i not readable before its wire time
        clock.t = due[i]
        got += sim.read()  # everything that has arrived by now, in one call
        assert got == V1[: i + 1]
    assert sim.read() == b"" and sim.bytes_in_flight == 0
    assert sim.wait_target(1) == (None, False)


_REQUESTS = [b"V\r", b"Q\r", b"D,300,-200\r", b"N\r", b"\xaf\x00", b"\xbc\x10\x00\x0d\x00\xaf\x00",
             b"\r", b"\n", b"\x00", b"zz\r", b"\xcc\x00", b"E\rQ\r", b"B,1"]


@settings(max_examples=100, deadline=None)
@given(
    writes=st.lists(st.tuples(st.sampled_from(_REQUESTS), st.floats(0.0, 0.002)), min_size=1,
                    max_size=6),
    dialect=st.sampled_from(["epuck1", "epuck2"]),
    latency=st.sampled_from([0.0, 3.0]),
)
def test_waking_at_wait_target_is_never_late_and_reads_the_same_stream(
    writes: list[tuple[bytes, float]], dialect: str, latency: float
) -> None:
    """An adapter that sleeps until ``wait_target`` (skipping the simulator's steps between)
    never wakes after a reply byte was due, and reads the same bytes as one that steps the
    clock in small increments."""
    def build() -> tuple[SimulatedEpuck, FakeClock]:
        clock = FakeClock(0.0)
        opts = SimOptions(latency_ms=latency, jitter_ms=0.0, sensor_noise=0.0)
        return SimulatedEpuck(dialect, clock=clock, options=opts), clock

    fine, fine_clock = build()
    jump, jump_clock = build()
    end = 0.0
    for data, gap in writes:
        end += gap
        for sim, clock in ((fine, fine_clock), (jump, jump_clock)):
            clock.t = max(clock.t, end)
            sim.write(data)
    horizon = end + 0.03
    stepped = b""
    while fine_clock.t < horizon:
        fine_clock.t += 2e-5
        stepped += fine.read()
    woken = b""
    while True:
        target, queued = jump.wait_target(1)
        if target is None or target > horizon:
            break
        jump_clock.t = max(jump_clock.t, target)
        if not queued:
            due, now_queued = jump.wait_target(1)
            if now_queued:  # the firmware wrote meanwhile: its first byte is not due yet
                assert due is not None and due >= jump_clock.t - 1e-12
        woken += jump.read()
    assert woken == stepped


def test_reading_in_small_pieces_gives_the_same_stream() -> None:
    # two camera frames (> 4096 bytes in flight) plus a line, read in odd-sized pieces
    request = b"\xb7\x00\xb7\x00E\r"
    whole, clock = make()
    whole.write(request)
    clock.advance(1.0)  # past both captures
    expected = whole.read()
    assert len(expected) > 2 * 3200 and expected.endswith(b"e,0,0\r\n")
    sim, clock = make()
    sim.write(request)
    clock.advance(1.0)
    pieces = []
    while chunk := sim.read(333):
        pieces.append(chunk)
    assert b"".join(pieces) == expected
    assert max(len(p) for p in pieces) == 333


def test_disconnect_and_reconnect_keep_driving() -> None:
    sim, clock = make(disconnect_at=1.0, reconnect_after=1.0)
    tx(sim, b"D,500,500\r")
    clock.advance(1.5)
    assert not sim.connected
    assert tx(sim, b"S\r") == b""  # lost: the robot keeps going
    clock.advance(1.0)
    assert sim.connected
    assert sim.step_counters == (1250, 1250)
    assert tx(sim, b"E\r") == b"e,500,500\r\n"
    kinds = [kind for _, kind, _ in sim.events]
    assert "disconnect" in kinds and "reconnect" in kinds


def _faulty_run(seed: int, **changes) -> list[bytes]:
    sim, clock = make(seed=seed, **changes)
    out = []
    for _ in range(60):
        out.append(tx(sim, b"V\r"))
        clock.advance(0.01)
    return out


def test_drop_and_corrupt_are_deterministic_with_seed() -> None:
    a = _faulty_run(3, drop=0.3, corrupt=0.02)
    assert a == _faulty_run(3, drop=0.3, corrupt=0.02)
    assert a != _faulty_run(4, drop=0.3, corrupt=0.02)
    assert 5 < a.count(b"") < 40
    assert any(r and r != V1 for r in a)  # some corrupted


def test_jitter_deterministic_and_ordered() -> None:
    def run(seed: int) -> list[float]:
        clock = FakeClock(0.0)
        sim = SimulatedEpuck(clock=clock, seed=seed, options=SimOptions(jitter_ms=10.0))
        times = []
        for _ in range(10):
            sim.write(b"E\r")
            clock.advance(0.001)
        while (t := sim.next_delivery_time()) is not None:
            clock.t = max(clock.t, t)
            if sim.read(1):
                times.append(clock.t)
        return times

    times = run(1)
    assert times == run(1) and times == sorted(times) and len(times) == 10 * len(b"e,0,0\r\n")


def test_rx_ring_overflows_while_busy_on_epuck1() -> None:
    flood = b"K\r" + b"V\r" * 35
    sim, clock = make(calibration_s=1.0)
    sim.write(flood)
    clock.advance(2.0)
    replies = sim.read().count(b"v,Version")
    assert replies < 35
    assert any(kind == "rx_overflow" for _, kind, _ in sim.events)
    sim, clock = make(calibration_s=1.0, rx_buffer=0)
    sim.write(flood)
    clock.advance(2.0)
    assert sim.read().count(b"v,Version") == 35
    sim, clock = make("epuck2", calibration_s=1.0)  # e-puck2 default: unlimited
    sim.write(flood)
    clock.advance(2.0)
    assert sim.read().count(b"v,Version") == 35


def test_proximity_rises_near_walls() -> None:
    arena = SimArena(((-0.5, 0.045), (-0.5, 0.5)))
    sim, _ = make(arena=arena)
    prox = sim.proximity()
    assert prox[0] > 500 and prox[7] > 500
    assert prox[3] < 50 and prox[4] < 50
    assert all(0 <= v <= 4095 for v in prox)
    reply = tx(sim, b"N\r")
    assert reply.startswith(b"n,") and [int(v) for v in reply[2:-2].split(b",")] == prox


# ------------------------------------------------------------------ options


def test_options_from_query() -> None:
    opts = SimOptions.from_query(
        "latency_ms=5&jitter_ms=0&drop=0.05&corrupt=0.01&disconnect_at=3&reconnect_after=none"
        "&rx_buffer=0&firmware=webots&arena=-1,1,-1,1;0.5,0,0.1&start_pose=0.1,0.2,0.3"
    )
    assert opts.latency_ms == 5.0 and opts.drop == 0.05 and opts.disconnect_at == 3.0
    assert opts.reconnect_after is None and opts.rx_buffer == 0 and opts.firmware == "webots"
    assert opts.arena is not None and opts.arena.circles[0].radius == 0.1
    assert opts.start_pose == (0.1, 0.2, 0.3)
    assert SimOptions.from_query("") == SimOptions()
    config = parse_sim_query("dialect=epuck2&seed=3&baud=0")
    assert (config.dialect, config.seed, config.options.baud) == ("epuck2", 3, 0)


@pytest.mark.parametrize(
    ("query", "field"),
    [
        ("bogus=1", "bogus"),
        ("drop=lots", "drop"),
        ("drop=1.5", "drop"),
        ("latency_ms=-1", "latency_ms"),
        ("firmware=linux", "firmware"),
        ("baud=fast", "baud"),
        ("start_pose=1,2", "start_pose"),
        ("arena=1,2", "arena"),
    ],
)
def test_options_from_query_errors_name_the_field(query: str, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SimOptions.from_query(query)


def test_parse_sim_query_bad_dialect() -> None:
    with pytest.raises(ValueError, match="dialect"):
        parse_sim_query("dialect=epuck3")


# ------------------------------------------------------------------ robustness

_FIRMWARE_CASES = [
    ("epuck1", "asercom"),
    ("epuck1", "btcom"),
    ("epuck1", "webots"),
    ("epuck2", "asercom"),
]


@settings(max_examples=150, deadline=None)
@given(
    case=st.sampled_from(_FIRMWARE_CASES),
    chunks=st.lists(
        st.tuples(
            st.binary(max_size=40)
            | st.sampled_from([b"D,100,-100\r", b"\xbc\x10\x00\xf0\xff\x00", b"R\r", b"K\r"]),
            st.floats(min_value=0.0, max_value=0.5),
        ),
        max_size=25,
    ),
    seed=st.integers(0, 5),
)
def test_random_byte_streams_never_raise(case, chunks, seed) -> None:
    dialect, firmware = case
    clock = FakeClock()
    options = SimOptions(
        firmware=firmware, drop=0.05, corrupt=0.002, rx_buffer=0, calibration_s=0.1
    )
    sim = SimulatedEpuck(dialect, clock=clock, seed=seed, options=options)
    for data, dt in chunks:
        sim.write(data)
        clock.advance(dt)
        sim.read()
        _ = sim.in_waiting, sim.next_delivery_time(), sim.step_counters, sim.pose
    # resync (protocol doc §5.2): zeros end any binary payload, \r ends any ASCII line
    clock.advance(5.0)
    sim.write(bytes(64) + b"\r")
    clock.advance(5.0)
    sim.read()
    for _ in range(5):
        sim.write(b"V\r")
        clock.advance(1.0)
        if b"v,Version" in sim.read():
            break
    else:  # losing five replies in a row to drop/corrupt is vanishingly rare
        pytest.fail("no V reply after resync")


def test_event_log_is_bounded_and_counts_what_it_dropped(monkeypatch: pytest.MonkeyPatch) -> None:
    """A simulated robot served for days keeps at most EVENT_LOG_MAX events, the newest ones."""
    import firmware_protocol.simulator as simulator

    monkeypatch.setattr(simulator, "EVENT_LOG_MAX", 50)
    sim, clock = make()
    for i in range(200):
        tx(sim, f"D,{100 + i},0\r".encode())  # one "speeds" event each
        clock.advance(0.01)
    assert len(sim.events) <= 50
    speeds = [e for e in sim.events if e[1] == "speeds"]
    assert speeds[-1][2]["commanded"] == [299, 0], "the newest event is kept"
    assert sim.events_dropped + len(sim.events) >= 200
    assert sim.events_dropped > 0
