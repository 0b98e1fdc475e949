"""Contract suite: the same EpuckLink tests over every transport.

Transports: the ``epucksim://`` URL handler (in process, with ground truth), the pty server (in a
thread, a real ``/dev/pts/N`` through the POSIX serial path), ``python -m epuck_hil sim`` (a
subprocess, if the CLI command exists) and a real robot when ``EPUCK_HIL_PORT`` is set.
Simulated transports run at zero latency so the whole file stays fast.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest

import firmware_protocol  # noqa: F401  (registers epucksim://)
from firmware_protocol import codec
from firmware_protocol.link import EpuckLink, OdometerReading, ResetEvent, Transaction

try:
    from firmware_protocol import pty_server
except ImportError:  # pragma: no cover - the other engineer's module is optional here
    pty_server = None  # type: ignore[assignment]

FAST = {"timeout": 0.03, "drain_s": 0.02, "resync_drain_s": 0.003, "reconnect_delay_s": 0.05}
"""Link timings for zero-latency simulated transports with faults (each drop costs a timeout)."""
CLEAN = {**FAST, "timeout": 0.5}
"""Link timings for zero-latency transports without faults: a long deadline costs nothing there,
and keeps a loaded test machine from causing spurious timeouts."""
INSTANT = "latency_ms=0&jitter_ms=0"
SLACK = 4
"""Steps a reading may differ from ground truth: the link's rate-invariant slack plus rounding."""


@dataclass
class Transport:
    """Where the robot is, and what we know about it."""

    name: str
    url: str
    dialect: str | None
    simulated: bool
    link_options: dict[str, Any]

    def link(self, **kwargs: Any) -> EpuckLink:
        options = dict(self.link_options)
        options.update(kwargs)
        return EpuckLink(self.url, **options)


def sim_url(dialect: str = "epuck1", query: str = "", name: str = "") -> str:
    """An ``epucksim://`` URL with zero latency plus ``query``."""
    parts = [f"dialect={dialect}", INSTANT]
    if query:
        parts.append(query)
    return f"epucksim://{name}?" + "&".join(parts)


def _pty_transport(dialect: str, **options: Any) -> Iterator[str]:
    if pty_server is None:
        pytest.skip("firmware_protocol.pty_server not available")
    from firmware_protocol.simulator import SimOptions

    ready: list[str] = []
    got_path = threading.Event()
    stop = threading.Event()

    def on_ready(path: str) -> None:
        ready.append(path)
        got_path.set()

    thread = threading.Thread(
        target=pty_server.serve,
        kwargs={
            "dialect": dialect,
            "options": SimOptions.instant(**options),
            "on_ready": on_ready,
            "stop": stop,
            "handle_signals": False,
        },
        daemon=True,
    )
    thread.start()
    try:
        assert got_path.wait(5.0), "pty server did not start"
        yield ready[0]
    finally:
        stop.set()
        thread.join(5.0)


def _cli_pty() -> Iterator[str]:
    args = [sys.executable, "-m", "epuck_hil", "sim", "--latency-ms", "0", "--jitter-ms", "0"]
    try:
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    except OSError as err:  # pragma: no cover
        pytest.skip(f"cannot start epuck-hil sim: {err}")
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if not line.startswith("/dev/"):
            proc.kill()
            _, err_text = proc.communicate(timeout=5)
            pytest.skip(f"epuck-hil sim did not announce a pty: {line!r} {err_text[-200:]!r}")
        yield line
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:  # pragma: no cover
                proc.kill()
                proc.wait()


TRANSPORTS = ["sim-epuck1", "sim-epuck2", "sim-btcom", "pty-epuck1", "pty-epuck2", "cli", "robot"]


@pytest.fixture(scope="module")
def served_ptys() -> Iterator[Callable[[str], str]]:
    """Starts each pty transport once per module (a subprocess costs ~0.5 s); yields a getter."""
    started: dict[str, str] = {}
    generators: list[Iterator[str]] = []

    def get(name: str) -> str:
        if name not in started:
            generator = _cli_pty() if name == "cli" else _pty_transport(name[4:])
            started[name] = next(generator)  # may skip
            generators.append(generator)
        return started[name]

    yield get
    for generator in generators:
        for _ in generator:  # runs the cleanup after the yield
            pass


@pytest.fixture(params=TRANSPORTS)
def transport(
    request: pytest.FixtureRequest, served_ptys: Callable[[str], str]
) -> Iterator[Transport]:
    """Every transport the link must work over."""
    name: str = request.param
    if name.startswith("sim-"):
        variant = name[4:]
        if variant == "btcom":
            yield Transport(name, sim_url("epuck1", "firmware=btcom"), "epuck1", True, CLEAN)
        else:
            yield Transport(name, sim_url(variant, "baud=0"), variant, True, CLEAN)
    elif name.startswith("pty-") or name == "cli":
        dialect = name[4:] if name.startswith("pty-") else "epuck1"
        yield Transport(name, served_ptys(name), dialect, True, CLEAN)
    else:
        port = os.environ.get("EPUCK_HIL_PORT")
        if not port:
            pytest.skip("EPUCK_HIL_PORT not set: no real robot")
        yield Transport(name, port, None, False, {"timeout": 1.0, "retries": 3})


def _truth(link: EpuckLink) -> Any:
    """The simulated robot behind an ``epucksim://`` link, or None."""
    return getattr(link.port, "simulator", None)


# ---------------------------------------------------------------- the contract


def test_handshake_identifies_the_robot(transport: Transport) -> None:
    records: list[Transaction] = []
    with transport.link(on_transaction=records.append) as link:
        info = link.info
        assert info is not None
        if transport.dialect is not None:
            assert info.dialect == transport.dialect
        assert info.version_text.startswith("Version ")
        assert link.spec.speed_limit in (1000, 1100)
        assert link.request("V").info == info
    # single-\r ASCII everywhere: the handshake's padded \rS\r, V\r, S\r, V\r
    sent = [r.tx.lstrip(b"\x00") for r in records if r.command != "resync"]
    assert sent[:3] == [b"\rS\r", b"V\r", b"S\r"]
    assert all(tx.removeprefix(b"\rS").count(b"\r") == 1 and b"\n" not in tx for tx in sent)


def test_drive_count_and_stop(transport: Transport) -> None:
    with transport.link() as link:
        link.zero_steps()
        start = link.read_steps()
        assert abs(start.left) <= SLACK and abs(start.right) <= SLACK
        t0 = time.monotonic()
        link.set_speeds(300, -300)
        time.sleep(0.15)
        link.stop()
        elapsed = time.monotonic() - t0
        moved = link.read_steps()
        assert 0 < moved.left <= 300 * elapsed * 1.05 + SLACK
        assert 0 > moved.right >= -300 * elapsed * 1.05 - SLACK
        assert moved.left >= 300 * 0.15 * 0.5  # at least half of what 150 ms should give
        still = link.read_steps()
        assert (still.left, still.right) == (moved.left, moved.right)
        assert link.request("E") == codec.Speeds(300, -300)  # E is not cleared by S
        truth = _truth(link)
        if truth is not None:
            assert truth.actual_speeds == (0.0, 0.0)
            assert truth.step_counters == (moved.raw_left, moved.raw_right)


def test_sensors(transport: Transport) -> None:
    with transport.link() as link:
        proximity = link.request("N")
        assert len(proximity.values) == 8 and all(0 <= v <= 4095 for v in proximity.values)
        accel = link.request("A")
        assert all(-32768 <= v <= 32767 for v in (accel.x, accel.y, accel.z))
        assert 0 <= link.request("C").position <= 15


def test_speeds_are_clamped_to_the_dialect(transport: Transport) -> None:
    with transport.link() as link:
        link.set_speeds(5000, -5000)
        limit = link.spec.speed_limit
        assert link.last_commanded == (limit, -limit)
        assert link.request("E") == codec.Speeds(limit, -limit)
        link.stop()


def test_clean_run_needs_no_retries(transport: Transport) -> None:
    """Nothing on a clean line makes the link retry. (The adaptive deadline is off: it retries
    early on purpose when a reply is late, as it is from a simulator starved of CPU.)"""
    if not transport.simulated:
        pytest.skip("a real Bluetooth link may legitimately retry")
    with transport.link(adaptive_deadline=False) as link:
        for i in range(100):
            link.set_speeds(100 + i, 100)
            link.read_steps()
        link.stop()
        assert link.stats.retries == 0 and link.stats.rejected_replies == 0
        assert link.stats.transactions == 1 + 201


# ---------------------------------------------------------------- fault injection


def _fault_run(link: EpuckLink, transactions: int) -> list[OdometerReading]:
    """Alternate D and Q; every D must be confirmed, every reading within invariants."""
    truth = _truth(link)
    readings: list[OdometerReading] = []
    speeds = [(400, 300), (500, 200), (300, 450)]
    t_prev = time.monotonic()
    for i in range(transactions // 2):
        wanted = speeds[i % len(speeds)]
        link.set_speeds(*wanted)  # raises if not confirmed within the retries
        if truth is not None:
            assert truth.commanded_speeds == wanted
        before = truth.step_counters if truth is not None else None
        t_call = time.monotonic()  # the reading was sampled after this
        reading = link.read_steps()
        t_now = time.monotonic()
        if truth is not None:
            after = truth.step_counters
            assert before[0] - SLACK <= reading.raw_left <= after[0] + SLACK
            assert before[1] - SLACK <= reading.raw_right <= after[1] + SLACK
        if readings:
            # ASCII replies carry no checksum: a corrupted last digit that stays within the
            # rate invariant's slack is undetectable, so consecutive readings may step back by up
            # to SLACK (each is within SLACK of the truth, asserted above)
            allowed = 1000 * 1.05 * (t_now - t_prev) + 2 * SLACK
            assert -SLACK <= reading.left - readings[-1].left <= allowed
            assert -SLACK <= reading.right - readings[-1].right <= allowed
        t_prev = t_call
        readings.append(reading)
    link.stop()
    return readings


@pytest.mark.parametrize(("dialect", "transactions"), [("epuck1", 1000), ("epuck2", 400)])
def test_thousand_transactions_with_drops_and_corruption(dialect: str, transactions: int) -> None:
    url = sim_url(dialect, "baud=0&drop=0.05&corrupt=0.01&seed=7")
    with EpuckLink(url, retries=8, **FAST) as link:  # type: ignore[arg-type]
        truth = _truth(link)
        readings = _fault_run(link, transactions)
        stats = link.stats
        assert len(readings) == transactions // 2
        assert stats.retries > 0 and stats.timeouts > 0 and stats.resyncs > 0
        faults = sum(1 for _, kind, _ in truth.events if kind in ("drop", "corrupt"))
        assert 0 < stats.timeouts <= faults + 20  # + scheduler hiccups on a loaded machine
        assert stats.reconnects == 0 and stats.resets_detected == 0
        assert stats.transactions == 1 + transactions + 1  # the S of the handshake, the final S


def test_faulty_pty_run() -> None:
    for path in _pty_transport("epuck1", drop=0.05, corrupt=0.01):
        with EpuckLink(path, retries=8, **FAST) as link:  # type: ignore[arg-type]
            readings = _fault_run(link, 300)
            assert len(readings) == 150
            assert link.stats.retries > 0


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_reconnect_after_the_link_drops(dialect: str) -> None:
    """The robot drives on through a 0.5 s outage (as a real one does) until the reconnect's
    handshake stops it: the counters after it are the robot's, not a reset's (no banner, and
    continuity explains them with less motion than a restart from 0 would)."""
    url = sim_url(dialect, "baud=0&disconnect_at=0.3&reconnect_after=0.5&faults_from_motion=1",
                  name=f"contract-drop-{dialect}")
    settings = {**FAST, "drain_s": 0.5}  # the handshake's drain as it is on a robot
    with EpuckLink(url, reconnect_attempts=20, **settings) as link:  # type: ignore[arg-type]
        truth = _truth(link)
        readings = []
        after = 0  # readings since the reconnect
        deadline = time.monotonic() + 30.0
        while after < 10:
            assert time.monotonic() < deadline, "no reconnect (test set-up)"
            readings.append(link.drive_and_read(600, 500))  # (retried across the reconnect)
            after += link.stats.reconnects > 0
            time.sleep(0.005)
        lefts = [r.left for r in readings]
        assert lefts == sorted(lefts)  # continuous: no jump back after the reconnect
        link.stop()
        final = link.read_steps()
        assert link.stats.resets_detected == 0
        assert link.stats.rejected_replies == 0  # no true reading taken for a corrupted one
        assert abs(final.left - truth.step_counters[0]) <= SLACK, (final, truth.step_counters)
        assert abs(final.right - truth.step_counters[1]) <= SLACK, (final, truth.step_counters)


@pytest.mark.parametrize("trigger", ["R", "reset_at"])
def test_robot_reset_keeps_odometry_continuous(trigger: str) -> None:
    query = "baud=0&boot_s=0.05" + ("&reset_at=0.4&faults_from_motion=1"
                                    if trigger == "reset_at" else "")
    url = sim_url("epuck1", query, name=f"contract-reset-{trigger}")
    resets: list[ResetEvent] = []
    with EpuckLink(url, on_reset=resets.append, **FAST) as link:  # type: ignore[arg-type]
        truth = _truth(link)
        link.set_speeds(300, 300)
        readings = []
        start = time.monotonic()
        after = 0  # readings since the reset was reported (the loop ends 40 after it)
        while after < 40 and time.monotonic() < start + 30.0:
            if trigger == "R" and time.monotonic() > start + 0.3 and not resets:
                link.request("R")  # e-puck1: replies r, then resets and prints the banner
            readings.append(link.read_steps())
            after += bool(resets)
            if resets and link.last_commanded == (300, 300):
                link.set_speeds(300, 301)  # the daemon re-sends its command after a reset
            time.sleep(0.005)
        assert link.stats.resets_detected == 1
        assert len(resets) == 1 and resets[0].last_reading is not None
        lefts = [r.left for r in readings]
        assert lefts == sorted(lefts)
        assert readings[-1].raw_left < readings[-1].left  # counters restarted, total did not
        assert truth.step_counters[0] == readings[-1].raw_left or truth.actual_speeds[0] > 0
        link.stop()


def test_tv_remote_moving_the_robot_is_followed() -> None:
    """The IR remote changes speeds behind the host's back (§2 G): readings are confirmed."""
    with EpuckLink(sim_url("epuck1", "baud=0"), **CLEAN) as link:  # type: ignore[arg-type]
        truth = _truth(link)
        link.set_speeds(100, 100)
        link.read_steps()
        truth.press_remote_key(2)  # key 2: forward at 600 steps/s
        time.sleep(0.05)
        for _ in range(20):
            before = truth.step_counters[0]
            reading = link.read_steps()
            assert before - SLACK <= reading.raw_left <= truth.step_counters[0] + SLACK
            time.sleep(0.002)
        assert truth.actual_speeds[0] > 500  # it really was the remote driving
        assert link.stats.discontinuities == 0 and link.stats.resets_detected == 0
        link.stop()


def test_binary_steps_against_the_simulator() -> None:
    records: list[Transaction] = []
    url = sim_url("epuck2", "baud=0&drop=0.05&corrupt=0.01&seed=3")
    with EpuckLink(
        url, binary_steps=True, retries=8, on_transaction=records.append, **FAST
    ) as link:  # type: ignore[arg-type]
        readings = _fault_run(link, 400)
    assert any(r.command == "-Q" and r.ok for r in records)
    assert len(readings) == 200


@pytest.mark.parametrize("make", [lambda: sim_url("epuck1", "baud=115200")])
def test_byte_timed_simulator(make: Callable[[], str]) -> None:
    with EpuckLink(make(), **CLEAN) as link:  # type: ignore[arg-type]
        for _ in range(50):
            link.read_steps()
        assert link.stats.retries == 0
