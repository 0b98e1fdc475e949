"""Third-party clients' byte sequences replayed against the simulator, with the replies the
real firmware gives. The bytes are written out by hand from each client's source (named in
each test); the replies from the firmware sources (GCtronic's ``Asercom.c``/``main_c.c``, the
e-puck2 ``Asercom2.c``, the Webots ``firmware.c``). Everything runs on an injected clock."""

from __future__ import annotations

import struct

from firmware_protocol.constants import BANNER
from firmware_protocol.simulator import APP_START_S, CAPTURE_S, SimOptions, SimulatedEpuck
from tests.helpers.clock import FakeClock


def robot(dialect: str = "epuck1", **changes: object) -> tuple[SimulatedEpuck, FakeClock]:
    clock = FakeClock(50.0)
    options = SimOptions.instant(sensor_noise=0.0, **changes)
    return SimulatedEpuck(dialect, clock=clock, seed=5, options=options), clock


V_ASERCOM1 = b"v,Version 1.2.2 August 2008 GCtronic\r\nHW version: FFF7\r\n"
V_ASERCOM2 = b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n"
V_WEBOTS = b"v,Version 1.5.3 November 2016 (Webots)\r\nHW version: FFF7\r\n"


# ------------------------------------------------------------------ GCtronic ePuck.py


def test_epuck_py_start_up_reset_and_clean() -> None:
    """gctronic/epuck_driver src/epuck/ePuck.py, ePuck.connect(): reset() sends "R\\n" and
    reads until 2 "\\n" (DIC_MSG "R": 2) with a 0.5 s socket timeout, resending on a timeout;
    then clean_recv_buffer() sends "v\\n" and reads until the line is quiet.

    The firmware: "r\\r\\n", RESET(); the bootloader waits ~1 s, so the first read times out
    with one line and ePuck.py sends "R\\n" again: the bootloader takes its "R" and starts the
    firmware, which prints "Selector pos 3\\r\\n" and the banner; the "\\n" is buffered and read
    as a leading terminator before the "v\\n"."""
    sim, clock = robot(boot_s=1.0)
    sim.write(b"R\n")
    assert sim.read() == b"r\r\n"  # one line of the two ePuck.py waits for
    clock.advance(0.5)  # settimeout(0.5): the recv raises, send_and_receive retries
    assert sim.read() == b""
    sim.write(b"R\n")
    assert sim.read() == b"Selector pos 3\r\n"
    clock.advance(APP_START_S)
    assert sim.read() == BANNER  # two "\n" counted: reset() returns
    sim.write(b"v\n")
    assert sim.read() == V_ASERCOM1
    assert sim.commanded_speeds == (0, 0) and sim.step_counters == (0, 0)


def test_epuck_py_step_sends_d_without_terminator_then_one_packet_per_sensor() -> None:
    """ePuck.py step(): _write_actuators packs ('D', l, r) as struct '<bhh' (no 0x00), then
    _read_sensors sends '>bb' (−letter, 0) for each enabled sensor and reads its size: the
    first sensor's 0x00 also ends the D. Proximity ('N', 16), motor position ('Q', 4), motor
    speed ('E', 4)."""
    sim, clock = robot()
    sim.write(b"\xbc\xc8\x00\x38\xff")  # −'D', 200, −200
    assert sim.read() == b""  # the firmware waits for the next command byte
    sim.write(b"\xb2\x00")  # −'N', 0
    proximity = sim.read()
    assert len(proximity) == 16 and all(v < 100 for v in struct.unpack("<8H", proximity))
    assert sim.commanded_speeds == (200, -200)
    clock.advance(1.0)
    sim.write(b"\xaf\x00")  # −'Q', 0
    assert struct.unpack("<hh", sim.read()) == sim.step_counters
    assert sim.step_counters[0] > 150 and sim.step_counters[1] < -150
    sim.write(b"\xbb\x00")  # −'E', 0: ePuck.py decodes '@HH', the firmware sends int16 LE
    assert sim.read() == struct.pack("<hh", 200, -200)


# ------------------------------------------------------------------ e-puck2 C++ library


def test_cpp_library_clear_communication_then_the_f7_f8_cycle() -> None:
    """e-puck2/e-puck2_cpp_remote_library epuck2.cpp: clearCommunication() writes "\\r"
    (1 byte), reads for 200 ms, writes "V\\r" (2 bytes) and reads 55 bytes; commThread()
    writes the 22-byte output_buffer (0xF7, 19 actuator bytes with setSpeed at [2..5], 0xF8,
    0x00) and reads 103 bytes.

    Asercom2.c: 0x9 reads 19 bytes from SD3 (no sleep over Bluetooth), 0x8 answers 103 bytes:
    acc from e_get_acc() centred on zero, steps at [79], selector 3 at [89]."""
    sim, clock = robot("epuck2")
    sim.write(b"\r")
    clock.advance(0.25)
    assert sim.read() == b""  # a lone terminator: the firmware waits for a line
    sim.write(b"V\r")
    assert sim.read() == V_ASERCOM2 and len(V_ASERCOM2) == 55
    output = bytearray(22)
    output[0], output[20], output[21] = 0xF7, 0xF8, 0x00
    output[2:6] = struct.pack("<hh", 300, -300)  # setSpeed(300, -300)
    output[6] = 0x10  # setLed(4, 1): body LED (bit 4 of payload byte 5)
    sim.write(bytes(output))
    first = sim.read()
    assert len(first) == 103
    assert struct.unpack_from("<3h", first, 0) == (0, 0, 768)
    assert first[89] == 3
    assert sim.leds["body"] is True and sim.clamped_speeds == (300, -300)
    clock.advance(0.5)
    sim.write(bytes(output))
    second = sim.read()
    assert len(second) == 103
    assert struct.unpack_from("<hh", second, 79) == sim.step_counters
    assert sim.step_counters[0] > 100 and sim.step_counters[1] < -100


# ------------------------------------------------------------------ Webots remote control


def test_webots_plugin_initialize_camera_and_step() -> None:
    """cyberbotics/webots projects/robots/gctronic/e-puck/plugins/remote_controls/
    e-puck_bluetooth: Communication::initialize writes "V\\n" (2 bytes), drains, then talk()s
    "V\\n" (Serial::talk writes strlen + 1 bytes: with the NUL), readLine()s the HW line and
    talk()s "S\\n"; Wrapper::initializeCamera talk()s Camera::generateInitialisationCommand,
    "J,1,52,39,8,-1,-1\\n"; EPuckOutputPacket::apply builds −'D' + 2 shorts (rad/s / 0.00628),
    then −'a', −'N', −'O', −'Q', −'I' and 0x00, expecting 6 + 16 + 16 + 4 + 3 + 2·52·39 =
    4101 bytes.

    Webots firmware.c: a NUL while idle is ignored; J falls back to 52 × 39 RGB (4056 bytes)."""
    sim, clock = robot(firmware="webots")
    sim.write(b"V\n")
    clock.advance(1.0)  # Serial::drain
    assert sim.read() == V_WEBOTS
    sim.write(b"V\n\x00")
    assert sim.read() == V_WEBOTS  # talk() checks 'v', then readLine() takes the HW line
    sim.write(b"S\n\x00")
    assert sim.read() == b"s\r\n"
    sim.write(b"J,1,52,39,8,-1,-1\n\x00")
    assert sim.read() == b"j\r\n"
    speed = round(1.0 / 0.00628)  # 1 rad/s → 159 steps/s
    packet = b"\xbc" + struct.pack("<hh", speed, speed) + b"\x9f\xb2\xb1\xaf\xb7\x00"
    sim.write(packet)
    clock.advance(CAPTURE_S)
    reply = sim.read()
    assert len(reply) == 4101
    assert reply[6 + 16 + 16 + 4 : 6 + 16 + 16 + 4 + 3] == bytes([1, 52, 39])
    assert sim.commanded_speeds == (speed, speed)
