"""The epucksim:// pyserial URL handler: registration, timeouts, latency, disconnects."""

from __future__ import annotations

import time
from collections.abc import Callable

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
        assert 0.18 <= elapsed < 5.0  # waited the timeout, not for 100 bytes (5 s: load-proof)
        port.timeout = 0
        assert port.read(10) == b""


def test_latency_is_felt_and_waited_for() -> None:
    with serial.serial_for_url("epucksim://?latency_ms=40&jitter_ms=0", timeout=1.0) as port:
        start = time.monotonic()
        port.write(b"E\r")
        assert port.read(7) == b"e,0,0\r\n"
        elapsed = time.monotonic() - start
        assert elapsed >= 0.08  # two one-way latencies plus byte time (no upper bound: load)


def test_reset_buffers() -> None:
    with serial.serial_for_url(f"epucksim://?{INSTANT}", timeout=0.1) as port:
        port.write(b"V\r")
        time.sleep(0.01)
        assert port.in_waiting > 0
        port.reset_input_buffer()
        assert port.in_waiting == 0
        port.reset_output_buffer()


def test_disconnect_raises_then_recovers() -> None:
    # a 2 s outage, waited for by polling: no sleep decides whether it has begun or ended
    url = f"epucksim://?{INSTANT}&disconnect_at=0.05&reconnect_after=2.0"
    with serial.serial_for_url(url, timeout=0.1) as port:
        port.write(b"D,500,500\r")
        assert port.readline() == b"d\r\n"
        assert _poll(lambda: not _connected(port)), "never disconnected"
        with pytest.raises(serial.SerialException):
            port.write(b"S\r")
        with pytest.raises(serial.SerialException):
            port.read(1)
        assert _poll(lambda: _connected(port)), "never reconnected"
        port.write(b"E\r")
        assert port.readline() == b"e,500,500\r\n"  # kept driving meanwhile
        assert port.simulator.actual_speeds == (500.0, 500.0)


def _connected(port: serial.SerialBase) -> bool:
    """True unless ``in_waiting`` raises (the simulated link is down)."""
    try:
        port.in_waiting  # noqa: B018  (the property raises while the link is down)
    except serial.SerialException:
        return False
    return True


def _poll(done: Callable[[], bool], timeout: float = 30.0) -> bool:
    """Call ``done`` every 10 ms until it is true (True) or ``timeout`` passed (False)."""
    end = time.monotonic() + timeout
    while not done():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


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


WIRE = "baud=115200&latency_ms=0&jitter_ms=0&sensor_noise=0"
V1 = b"v,Version 1.2.2 August 2008 GCtronic\r\nHW version: FFF7\r\n"


@pytest.mark.parametrize(("dialect", "version"), [("epuck1", V1), ("epuck2", V2)])
def test_read_returns_no_byte_before_its_wire_time(dialect: str, version: bytes) -> None:
    byte = 10 / 115200
    exchanges = [(b"V\r", version), (b"Q\r", b"q,0,0\r\n"), (b"\xaf\x00", bytes(4)),
                 (b"D,0,0\r", b"d\r\n")]
    with serial.serial_for_url(f"epucksim://?dialect={dialect}&{WIRE}", timeout=1.0) as port:
        for request, reply in exchanges:
            sent = time.monotonic()
            port.write(request)
            first = port.read(1)
            t_first = time.monotonic()
            rest = port.read(len(reply) - 1)  # the rest in one call
            t_rest = time.monotonic()
            assert first + rest == reply and port.in_waiting == 0
            # causality, not speed: a byte is readable only after it and all before it were sent
            assert t_first - sent >= (len(request) + 1) * byte - 1e-6
            assert t_rest - sent >= (len(request) + len(reply)) * byte - 1e-6


def test_read_takes_everything_that_has_arrived_in_one_call() -> None:
    with serial.serial_for_url(f"epucksim://?{WIRE}", timeout=1.0) as port:
        port.write(b"V\r")
        time.sleep(0.05)  # far more than the 39 byte times of request and reply
        assert port.in_waiting == len(V1)
        port.timeout = 0
        assert port.read(1000) == V1
        assert port.read(1000) == b""
        assert port.read(0) == b""


def test_a_read_waiting_in_another_thread_gets_the_reply_to_a_later_write() -> None:
    import threading

    with serial.serial_for_url(f"epucksim://?{WIRE}", timeout=5.0) as port:
        got: list[bytes] = []
        reader = threading.Thread(target=lambda: got.append(port.read(7)))
        reader.start()
        port.write(b"E\r")
        reader.join(10.0)
        assert got == [b"e,0,0\r\n"]


def test_close_ends_a_read_waiting_in_another_thread() -> None:
    import threading

    port = serial.serial_for_url(f"epucksim://?{INSTANT}", timeout=None)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(port.read(1)))
    reader.start()
    port.close()
    reader.join(10.0)
    assert got == [b""]
