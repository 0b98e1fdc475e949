"""The epucksim:// pyserial URL handler: registration, timeouts, latency, disconnects."""

from __future__ import annotations

import time

import pytest
import serial

import firmware_protocol  # noqa: F401  (registers the handler)
from firmware_protocol.simulator import SimulatedEpuck

INSTANT = "baud=0&latency_ms=0&jitter_ms=0&sensor_noise=0"
V2 = b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n"


def test_serial_for_url_default() -> None:
    port = serial.serial_for_url("epucksim://", timeout=1.0)
    try:
        assert isinstance(port.simulator, SimulatedEpuck)
        assert port.simulator.dialect == "epuck1"
        port.write(b"V\r")
        assert port.read_until(b"\r\n") == b"v,Version 1.2.2 August 2008 GCtronic\r\n"
    finally:
        port.close()


def test_query_selects_dialect_and_options() -> None:
    with serial.serial_for_url(f"epucksim://?dialect=epuck2&seed=3&{INSTANT}", timeout=0.5) as port:
        assert port.simulator.dialect == "epuck2" and port.simulator.seed == 3
        port.write(b"V\r")
        assert port.read(len(V2)) == V2
        port.write(b"D,500,-500\r")
        assert port.readline() == b"d\r\n"
        assert port.simulator.commanded_speeds == (500, -500)
        assert port.in_waiting == 0


def test_bad_query_names_the_field() -> None:
    with pytest.raises(serial.SerialException, match="latency_ms"):
        serial.serial_for_url("epucksim://?latency_ms=soon")
    with pytest.raises(serial.SerialException, match="wobble"):
        serial.serial_for_url("epucksim://?wobble=1")


def test_read_honours_timeout() -> None:
    with serial.serial_for_url(f"epucksim://?{INSTANT}", timeout=0.2) as port:
        port.write(b"E\r")
        start = time.monotonic()
        data = port.read(100)
        elapsed = time.monotonic() - start
        assert data == b"e,0,0\r\n"
        assert 0.18 <= elapsed < 0.5
        port.timeout = 0
        assert port.read(10) == b""


def test_latency_is_felt_and_waited_for() -> None:
    with serial.serial_for_url("epucksim://?latency_ms=40&jitter_ms=0", timeout=1.0) as port:
        start = time.monotonic()
        port.write(b"E\r")
        assert port.read(7) == b"e,0,0\r\n"
        elapsed = time.monotonic() - start
        assert 0.08 <= elapsed < 0.4  # two one-way latencies plus byte time


def test_reset_buffers() -> None:
    with serial.serial_for_url(f"epucksim://?{INSTANT}", timeout=0.1) as port:
        port.write(b"V\r")
        time.sleep(0.01)
        assert port.in_waiting > 0
        port.reset_input_buffer()
        assert port.in_waiting == 0
        port.reset_output_buffer()


def test_disconnect_raises_then_recovers() -> None:
    url = f"epucksim://?{INSTANT}&disconnect_at=0.15&reconnect_after=0.2"
    with serial.serial_for_url(url, timeout=0.1) as port:
        port.write(b"D,500,500\r")
        assert port.readline() == b"d\r\n"
        time.sleep(0.2)
        with pytest.raises(serial.SerialException):
            port.write(b"S\r")
        with pytest.raises(serial.SerialException):
            port.read(1)
        time.sleep(0.2)
        port.write(b"E\r")
        assert port.readline() == b"e,500,500\r\n"  # kept driving meanwhile
        assert port.simulator.actual_speeds == (500.0, 500.0)


def test_named_simulator_survives_reopen() -> None:
    url = f"epucksim://robot-a?{INSTANT}"
    first = serial.serial_for_url(url, timeout=0.2)
    first.write(b"D,100,100\r")
    assert first.readline() == b"d\r\n"
    first.close()
    second = serial.serial_for_url(url, timeout=0.2)
    try:
        assert second.simulator is first.simulator
        second.write(b"E\r")
        assert second.readline() == b"e,100,100\r\n"
    finally:
        second.close()
    other = serial.serial_for_url(f"epucksim://?{INSTANT}")
    assert other.simulator is not first.simulator
    other.close()


def test_closed_port_raises() -> None:
    port = serial.serial_for_url(f"epucksim://?{INSTANT}")
    port.close()
    port.close()  # idempotent
    with pytest.raises(serial.PortNotOpenError):
        port.write(b"V\r")
