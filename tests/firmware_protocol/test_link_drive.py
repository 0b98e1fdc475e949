"""drive_and_read: wheel speeds and step counters in one binary round trip (−D l r −Q 0x00)."""

from __future__ import annotations

import time

import pytest

import firmware_protocol  # noqa: F401  (registers epucksim://)
from firmware_protocol.counters import RATE_TOLERANCE
from firmware_protocol.link import EpuckLink, Transaction

FAST = {"timeout": 0.03, "drain_s": 0.02, "resync_drain_s": 0.003, "reconnect_delay_s": 0.05}
SLACK = 4


def sim_url(dialect: str, query: str = "") -> str:
    return f"epucksim://?dialect={dialect}&latency_ms=0&jitter_ms=0&baud=0" + (
        f"&{query}" if query else "")


def test_one_packet_per_cycle_with_the_documented_bytes() -> None:
    sent: list[Transaction] = []
    with EpuckLink(sim_url("epuck1"), on_transaction=sent.append, timeout=0.5) as link:
        truth = link.port.simulator  # type: ignore[union-attr]
        link.read_steps()  # the very first reading (confirmed by a second one)
        sent.clear()
        reading = link.drive_and_read(500, -500)
        # −'D' = 0xBC, 500 = f4 01, −500 = 0c fe, −'Q' = 0xAF, terminator 0x00 (docs/protocol.md §3)
        assert [t.tx for t in sent] == [b"\xbc\xf4\x01\x0c\xfe\xaf\x00"]
        assert len(sent[0].rx) == 4
        assert truth.commanded_speeds == (500, -500)
        assert link.last_commanded == (500, -500)
        time.sleep(0.1)
        later = link.drive_and_read(500, -500)
        assert later.left > reading.left and later.right < reading.right
        link.stop()


def test_clamped_to_the_dialect_limit() -> None:
    with EpuckLink(sim_url("epuck2"), timeout=0.5) as link:
        link.drive_and_read(5000, -5000)
        assert link.port.simulator.clamped_speeds == (1100, -1100)  # type: ignore[union-attr]
        link.stop()


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
@pytest.mark.parametrize("faults", ["drop=0.05", "drop=0.05&corrupt=0.01"])
def test_faults_are_retried_and_readings_stay_true(dialect: str, faults: str) -> None:
    """Lost bytes are retried and every reading is the robot's own count. A corrupted byte (no
    reply has a checksum) can only pass within what the wheels could have driven since the
    previous reading: all physics lets the link check, however long the calls take."""
    corrupt = "corrupt" in faults
    with EpuckLink(sim_url(dialect, f"{faults}&seed=11"), retries=8,
                   **FAST) as link:  # type: ignore[arg-type]
        truth = link.port.simulator  # type: ignore[union-attr]
        fastest = link.spec.speed_limit * RATE_TOLERANCE
        speeds = [(400, 300), (500, 200), (300, 450), (0, 0)]
        previous = None
        t_prev = time.monotonic()
        for i in range(400):
            before = truth.step_counters
            t_call = time.monotonic()
            reading = link.drive_and_read(*speeds[i % len(speeds)])
            after = truth.step_counters
            since_previous = time.monotonic() - t_prev
            window = fastest * since_previous if corrupt else 0.0
            for side in (0, 1):
                got = (reading.left, reading.right)[side]
                assert before[side] - SLACK - window <= got <= after[side] + SLACK + window
            if previous is not None:
                allowed = fastest * since_previous + 2 * SLACK
                assert -2 * window <= reading.left - previous.left <= allowed + window
            previous, t_prev = reading, t_call
        assert link.stats.retries > 0 and link.stats.timeouts > 0
        link.stop()
        assert tuple(truth.actual_speeds) == (0.0, 0.0)
        final = link.read_steps()
        assert abs(final.left - truth.step_counters[0]) <= SLACK, "the count drifted"
        assert abs(final.right - truth.step_counters[1]) <= SLACK, "the count drifted"


def test_reset_during_an_outage_keeps_counters_continuous() -> None:
    """The robot resets and boots (1 s of silence) while we retry: the link gives up, reconnects,
    and finds the counters back at 0 with the banner long gone: still a reset, not a jump.
    (An e-puck2: it loses the bytes sent while it boots; an e-puck1's bootloader ends at the
    first byte that is not its own.)"""
    from firmware_protocol.errors import LinkTimeoutError

    resets = []
    with EpuckLink("epucksim://drive-reset?dialect=epuck2&latency_ms=0&jitter_ms=0&baud=0&reset_at=0.6",
                   on_reset=resets.append, auto_reconnect=False, timeout=0.1,
                   resync_drain_s=0.02, drain_s=0.05) as link:
        readings = []
        failed = False
        start = time.monotonic()
        while time.monotonic() - start < 2.5:
            try:
                readings.append(link.drive_and_read(400, 400))
            except LinkTimeoutError:
                failed = True
                link.reconnect()
            time.sleep(0.02)
        assert failed, "the reset did not interrupt the link (test set-up)"
        assert resets and link.stats.resets_detected == 1
        lefts = [r.left for r in readings]
        assert lefts == sorted(lefts), "unwrapped counters went back across the reset"
        assert min(r.raw_left for r in readings[len(readings) // 2:]) < lefts[-1]
        link.stop()


def test_decode_drive_command_reads_both_forms_off_the_wire() -> None:
    from firmware_protocol.codec import decode_drive_command

    assert decode_drive_command(b"D,500,-500\r") == (500, -500)
    assert decode_drive_command(b"\xbc\xf4\x01\x0c\xfe\xaf\x00") == (500, -500)
    assert decode_drive_command(b"Q\r") is None
    assert decode_drive_command(b"D,1x,2\r") is None
    assert decode_drive_command(b"\xbc\x01") is None
