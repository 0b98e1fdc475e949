"""Simulated e-puck: golden replies written by hand from docs/protocol.md and the firmware
sources, parser corners, kinematics, faults. Every test runs on an injected clock; nothing
sleeps."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.constants import BANNER, EPUCK1, EPUCK2
from firmware_protocol.simulator import (
    APP_START_S,
    CAPTURE_S,
    SimArena,
    SimOptions,
    SimulatedEpuck,
    c_sscanf_ints,
    parse_sim_query,
)
from tests.helpers.clock import FakeClock


def make(dialect: str = "epuck1", *, seed: int = 0, **changes):
    clock = FakeClock(100.0)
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
    sim, clock = make("epuck2", transport="usb")
    sizes = {b"\xf8": 103, b"\xb3": 8, b"\xb2": 16, b"\xaf": 4, b"\x9f": 6, b"\xbf": 12}
    for command, size in sizes.items():
        assert len(tx(sim, command + b"\x00")) == size
    # −0x09 set all actuators + −0x08 get all sensors: the canonical 22-byte packet
    packet = b"\xf7" + bytes([0]) + struct.pack("<hh", 300, 300) + bytes(14) + b"\xf8\x00"
    assert len(packet) == 22
    assert tx(sim, packet) == b""  # AS2 sleeps 10 ms after −0x09 on USB
    clock.advance(0.011)
    assert len(sim.read()) == 103
    assert sim.commanded_speeds == (300, 300)
    clock.advance(1.0)
    reply = tx(sim, b"\xf8\x00")
    assert struct.unpack_from("<hh", reply, 79) == sim.step_counters
    # Asercom2.c case 0x9: the USB read, the 10 ms sleep, then e_set_speed_left
    assert sim.step_counters[0] == math.floor(1.001 * EPUCK2.quantise(300))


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


SELECTOR = b"Selector pos 3\r\n"


def test_reset_epuck1_replies_r_then_boots_through_the_bootloader() -> None:
    """Asercom.c case 'R': "r\r\n" then RESET(); the tiny bootloader (tinybld_ds6014A_…
    uart1_….s, Receive) listens ~1 s for its 0xC1 and, hearing nothing, starts the firmware;
    DemoGCtronic-complete main_c.c prints "Selector pos %d\r\n" before run_asercom's banner."""
    sim, clock = make(boot_s=1.0)
    tx(sim, b"D,500,500\r")
    clock.advance(1.0)
    assert tx(sim, b"R\r") == b"r\r\n"
    assert sim.step_counters == (0, 0) and sim.actual_speeds == (0.0, 0.0)
    clock.advance(0.99)
    assert sim.read() == b""
    clock.advance(0.02)
    assert sim.read() == SELECTOR
    clock.advance(APP_START_S)
    assert sim.read() == BANNER
    assert tx(sim, b"E\r") == b"e,0,0\r\n"
    assert tx(sim, b"Q\r") == b"q,0,0\r\n"
    assert any(kind == "reset" for _, kind, _ in sim.events)


def test_bootloader_eats_the_first_byte_and_the_rest_is_executed_after_the_banner() -> None:
    """tinybld Receive: the first byte (not 0xC1) is taken and the bootloader exits at once;
    the firmware's e_init_uart1 then buffers what follows (e_uart1_rx_char.s), and the main
    loop runs it after the banner."""
    sim, clock = make(boot_s=1.0)
    assert tx(sim, b"R\r") == b"r\r\n"
    clock.advance(0.3)
    assert tx(sim, b"V\rD,100,100\r") == SELECTOR  # "V" eaten: the bootloader exits
    clock.advance(APP_START_S)
    assert sim.read() == BANNER + b"d\r\n"  # the lone "\r" is a leading terminator
    assert sim.commanded_speeds == (100, 100)
    clock.advance(0.2)
    assert sim.read() == b""  # V was never executed


@pytest.mark.parametrize("firmware", ["btcom", "webots"])
def test_reset_without_the_selector_line_on_btcom_and_webots(firmware: str) -> None:
    """BTcom.c and the Webots firmware.c are their own main(): no "Selector pos" line."""
    sim, clock = make(boot_s=0.5, firmware=firmware)
    assert tx(sim, b"R\r") == b"r\r\n"
    clock.advance(0.5 + APP_START_S + 0.01)
    assert sim.read() == BANNER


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
    assert sim.read() == SELECTOR + BANNER
    assert sim.step_counters == (0, 0)


def test_faults_from_motion_count_from_the_wheels_first_turn() -> None:
    """With ``faults_from_motion`` the reset comes ``reset_at`` after the first D that turns a
    wheel, however long the robot stood before it."""
    sim, clock = make(reset_at=2.0, boot_s=0.5, faults_from_motion=True)
    tx(sim, b"D,0,0\r")
    clock.advance(10.0)
    assert tx(sim, b"Q\r").startswith(b"q,")  # no reset while it stands
    tx(sim, b"D,500,500\r")
    clock.advance(1.5)
    assert sim.step_counters != (0, 0)
    sim.read()
    clock.advance(1.1)
    assert sim.read() == SELECTOR + BANNER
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


def test_epuck1_rx_ring_overwrites_the_oldest_unread_bytes() -> None:
    """e_uart1_rx_char.s: __U1RXInterrupt stores byte n in _U1RXBuf[n & 0x3f]; e_getchar_uart1
    reads slot _U1RXReadCnt & 0x3f while the counts differ. 70 bytes arriving during K: the last
    8 overwrite slots 0–7, so the reader gets 3 V lines where E lines were, then 28 E, 4 V."""
    flood = b"K\r" + b"E\r" * 31 + b"V\r" * 4
    sim, clock = make(calibration_s=1.0)
    sim.write(flood)
    clock.advance(2.0)
    replies = sim.read()
    assert replies.count(b"v,Version") == 7 and replies.count(b"e,0,0") == 28
    assert any(kind == "rx_overflow" for _, kind, _ in sim.events)
    sim, clock = make(calibration_s=1.0, rx_buffer=0)
    sim.write(flood)
    clock.advance(2.0)
    replies = sim.read()
    assert replies.count(b"v,Version") == 4 and replies.count(b"e,0,0") == 31


def test_epuck2_bluetooth_queue_drops_new_bytes_usb_loses_none() -> None:
    """halconf.h SERIAL_BUFFERS_SIZE 128: the ChibiOS input queue of UART3 (the ESP32) keeps
    the first 128 bytes and drops what arrives while it is full; the USB CDC has flow control."""
    flood = b"K\r" + b"E\r" * 80
    sim, clock = make("epuck2", calibration_s=1.0)
    sim.write(flood)
    clock.advance(2.0)
    assert sim.read().count(b"e,0,0") == 64
    assert any(kind == "rx_overflow" for _, kind, _ in sim.events)
    # iqPutI's Q_FULL made sdIncomingDataI flag SD_OVERRUN_ERROR: the next 0x09 is skipped
    actuators = b"\xf7" + bytes([0]) + struct.pack("<hh", 200, 200) + bytes(14) + b"\x00"
    tx(sim, actuators)
    assert sim.clamped_speeds == (0, 0)
    tx(sim, actuators)
    assert sim.clamped_speeds == (200, 200)
    sim, clock = make("epuck2", calibration_s=1.0, transport="usb")
    sim.write(flood)
    clock.advance(2.0)
    assert sim.read().count(b"e,0,0") == 80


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
    clock = FakeClock(100.0)
    options = SimOptions(
        firmware=firmware, drop=0.05, corrupt=0.002, rx_buffer=0, calibration_s=0.1
    )
    sim = SimulatedEpuck(dialect, clock=clock, seed=seed, options=options)
    for data, dt in chunks:
        sim.write(data)
        clock.advance(dt)
        sim.read()
        _ = sim.in_waiting, sim.next_delivery_time(), sim.step_counters, sim.pose
    # resync (docs/protocol.md §5.2): zeros end any binary payload, \r ends any ASCII line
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


# ------------------------------------------------------------------ firmware differences


def test_webots_j_too_large_falls_back_to_52_by_39_rgb() -> None:
    """Webots firmware.c case 'J': if cam_size > DEFAULT_WIDTH * DEFAULT_HEIGHT (52 × 39, in
    bytes) it sets RGB_565_MODE, 52 × 39 and cam_size = 4056; 'I' prints cam_size."""
    sim, clock = make(firmware="webots")
    assert tx(sim, b"J,1,52,39,8,-1,-1\r") == b"j\r\n"
    assert tx(sim, b"I\r") == b"i,1,52,39,8,4056\r\n"
    sim.write(b"\xb7\x00")
    clock.advance(CAPTURE_S)
    image = sim.read()
    assert len(image) == 3 + 4056 and image[:3] == bytes([1, 52, 39])
    assert tx(sim, b"J,0,40,40,4\r") == b"j\r\n"  # grey 1600 bytes fits
    assert tx(sim, b"I\r") == b"i,0,40,40,4,1600\r\n"
    asercom, _ = make()  # Asercom.c: BUFFER_SIZE 48 × 36 × 2, falls back to 40 × 40
    tx(asercom, b"J,1,52,39,8\r")
    assert tx(asercom, b"I\r") == b"i,1,40,40,8,3200\r\n"


def test_webots_s_zeroes_e_and_turns_body_and_front_off() -> None:
    """Webots firmware.c case 'S': speedr = speedl = 0, e_set_led(8, 0), e_set_body_led(0),
    e_set_front_led(0). Asercom.c case 'S' leaves speedl/speedr and the body/front LEDs."""
    sim, _ = make(firmware="webots")
    tx(sim, b"D,300,-300\r")
    tx(sim, b"B,1\r")
    tx(sim, b"F,1\r")
    tx(sim, b"L,9,1\r")
    assert tx(sim, b"S\r") == b"s\r\n"
    assert tx(sim, b"E\r") == b"e,0,0\r\n"
    assert sim.leds == {"ring": [False] * 8, "body": False, "front": False}
    asercom, _ = make()
    tx(asercom, b"D,300,-300\r")
    tx(asercom, b"B,1\r")
    assert tx(asercom, b"S\r") == b"s\r\n"
    assert tx(asercom, b"E\r") == b"e,300,-300\r\n"
    assert asercom.leds["body"] is True and asercom.actual_speeds == (0.0, 0.0)


def test_webots_t_is_command_not_found() -> None:
    """Webots firmware.c: "case 'T': play sound : Not implemented to save memory" is commented
    out, so T reaches the default: z,Command not found."""
    sim, _ = make(firmware="webots")
    assert tx(sim, b"T,1\r") == b"z,Command not found\r\n"
    assert tx(make()[0], b"T,1\r") == b"t\r\n"


def test_webots_h_has_its_own_text() -> None:
    """Webots firmware.c case 'H': a bare "\\n", then its 21 lines (no "T", "M" listed)."""
    sim, _ = make(firmware="webots")
    text = tx(sim, b"H\r")
    lines = text.split(b"\r\n")
    assert text.startswith(b'\n"A"         Accelerometer\r\n')
    assert b'"T' not in text and b'"M"         Floor sensors\r\n' in text
    assert lines[-2] == b'"V"         Version of SerCom' and len(lines) == 22
    assert text != tx(make(firmware="btcom")[0], b"H\r")


def test_epuck2_all_sensors_accelerometer_is_centred_on_zero() -> None:
    """Asercom2.c case 0x8 reads e_get_acc(), e_acc.c (e-puck2): (v >> 4) - (v >> 6), no
    offset (z ≈ +768 at 1 g); ASCII A and binary −a use e_get_acc_filtered, +2048."""
    sim, _ = make("epuck2")
    assert struct.unpack_from("<3h", tx(sim, b"\xf8\x00"), 0) == (0, 0, 768)
    assert struct.unpack("<3h", tx(sim, b"\x9f\x00")) == (2048, 2048, 2816)
    assert tx(sim, b"A\r") == b"a,2048,2048,2816\r\n"


@pytest.mark.parametrize("command", [b"\xf7" + bytes(19), b"\xf1\x01", b"\xf0\x01", b"\xef\x01"])
def test_epuck2_10_ms_sleep_only_on_usb(command: bytes) -> None:
    """Asercom2.c cases 0x9, 0xF, 0x10, 0x11: chThdSleepMilliseconds(10) is in the USB branch;
    over Bluetooth (use_bt) the payload is read from SD3 with no sleep."""
    bluetooth, _ = make("epuck2")
    usb, clock = make("epuck2", transport="usb")
    request = command + b"\xf8\x00"
    assert len(tx(bluetooth, request)) in (103, 104)
    assert tx(usb, request) == b""
    clock.advance(0.0101)
    assert len(usb.read()) in (103, 104)


def test_epuck2_usb_reports_selector_8() -> None:
    """main.c: asercom v2 runs on selector 3 (Bluetooth) or 8 (USB); C and byte 89 of the 0x08
    packet read the selector pins."""
    usb, _ = make("epuck2", transport="usb")
    assert tx(usb, b"C\r") == b"c,8\r\n"
    assert tx(usb, b"\xf8\x00")[89] == 8
    bluetooth, _ = make("epuck2")
    assert tx(bluetooth, b"C\r") == b"c,3\r\n"
    assert tx(bluetooth, b"\xf8\x00")[89] == 3
    with pytest.raises(ValueError, match="transport"):
        make(transport="usb")


def test_epuck2_d_wraps_to_16_bits_before_the_clamp() -> None:
    """Asercom2.c case 'D': sscanf into 32-bit ints, e_motors.c (e-puck2) e_set_speed_left
    passes (int16_t)motor_speed to motors.c, which clamps to ±1100: 40000 → −25536 → −1100."""
    sim, _ = make("epuck2")
    assert tx(sim, b"D,40000,1200\r") == b"d\r\n"
    assert sim.clamped_speeds == (-1100, 1100)
    assert tx(sim, b"E\r") == b"e,40000,1200\r\n"


def test_epuck2_binary_values_are_built_unsigned() -> None:
    """Asercom2.c cases 'D', 'P' and 0x9: (unsigned char) c1 + ((unsigned int) c2 << 8) into a
    32-bit int: −500 becomes 65036 (E reports it, P sets the 32-bit counters to it, the
    motors get it back as (int16_t) −500). On the e-puck1 int is 16 bits: −500 stays −500."""
    sim, _ = make("epuck2")
    tx(sim, b"\xbc" + struct.pack("<hh", -500, 300) + b"\x00")
    assert tx(sim, b"E\r") == b"e,65036,300\r\n"
    assert sim.clamped_speeds == (-500, 300)
    tx(sim, b"D,0,0\r")
    tx(sim, b"\xb0" + struct.pack("<hh", -500, 7) + b"\x00")
    assert tx(sim, b"Q\r") == b"q,65036,7\r\n"
    assert tx(sim, b"\xaf\x00") == struct.pack("<hh", -500, 7)
    packet = b"\xf7" + bytes([0x04]) + struct.pack("<hh", -2, -3) + bytes(14) + b"\x00"
    tx(sim, packet)
    assert tx(sim, b"Q\r") == b"q,65534,65533\r\n"
    epuck1, _ = make()
    tx(epuck1, b"\xbc" + struct.pack("<hh", -500, 300) + b"\x00")
    assert tx(epuck1, b"E\r") == b"e,-500,300\r\n"


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_binary_command_cut_short_takes_the_next_bytes_until_a_nul(dialect: str) -> None:
    """Asercom.c / Asercom2.c case 'D': while (e_getchar_uart1(&c1) == 0); for each payload
    byte, then while (e_getchar_uart1(&c) == 0) until c == 0. A −D cut after 2 payload bytes
    takes a handshake's "\\r" and "V" as the right speed (0x560D = 22029 → full speed), reads
    "\\r", "S", "\\r" as (ignored) binary commands, and stops only after a 0x00 and "\\rS\\r"."""
    sim, _ = make(dialect)
    limit = 1000 if dialect == "epuck1" else 1100
    assert tx(sim, b"\xbc\x2c\x01") == b""
    assert tx(sim, b"\rV\r") == b""
    assert sim.clamped_speeds == (300, limit)
    assert tx(sim, b"S\r") == b""  # still inside the binary sequence
    assert sim.clamped_speeds == (300, limit)
    assert tx(sim, bytes(8) + b"\rS\r") == b"s\r\n"
    assert sim.clamped_speeds == (0, 0)
