"""Property-based tests: random bytes into every parser of the daemon's inputs; no exception
escapes but the documented ones.

What ``tests/firmware_protocol`` already covers (framer + ``parse_reply``, binary decoders, random
streams into ``SimulatedEpuck``, random ``Q`` replies) is not repeated. Here:

* the link's whole request path (handshake, every operation, ASCII and binary) against a port
  whose replies, from a real simulated e-puck, are randomly replaced, cut, padded, dropped and
  garbled: only ``LinkError`` subclasses escape (and ``ProtocolError`` only for "command not
  found", as documented), within a bounded (fake) time, and the link is usable again afterwards;
* the simulator with its reset/disconnect faults under random streams;
* bus payloads (``messages.decode``), demonstration files, arena files, MCAP logs and simulator
  URL queries from random bytes: only ``MessageError``, ``DemoFormatError``, ``ArenaFormatError``,
  ``LogError`` and ``ValueError`` respectively.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from epuck_hil import messages
from epuck_hil.logs.reader import LogError, open_log
from epuck_hil.logs.recorder import Recorder
from firmware_protocol.errors import LinkError, ProtocolError
from firmware_protocol.link import EpuckLink
from firmware_protocol.simulator import SimOptions, SimulatedEpuck, parse_sim_query
from learner.arena import arena_from_dict, load_arena
from learner.demos import load_demonstration
from learner.errors import ArenaFormatError, DemoFormatError
from tests.helpers.clock import FakeClock

pytestmark = pytest.mark.timeout(120)

FIXTURE_OK = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
"""Each example overwrites the same file in ``tmp_path``: sharing the fixture is intended."""

BYTE_TIME_S = 10 / 115200
"""Each byte on the fake wire costs this much fake time (a streaming device cannot freeze time)."""



class MangledPort:
    """A pyserial-like port on a :class:`SimulatedEpuck` whose replies are mangled.

    Each chunk the simulator produces is transformed by the next action of ``actions`` (cycled):
    ``keep``, ``drop``, ``replace`` (by ``noise``), ``append``/``prepend`` noise, ``cut`` (first
    half), ``flip`` (xor one byte), ``stream`` (noise even when the robot said nothing).
    """

    def __init__(self, sim: SimulatedEpuck, clock: FakeClock, timeout: float,
                 actions: list[tuple[str, bytes]]) -> None:
        self.sim = sim
        self.clock = clock
        self.timeout = timeout
        self.actions = actions or [("keep", b"")]
        self.index = 0
        self.buffer = bytearray()
        self.closed = False

    def _next(self) -> tuple[str, bytes]:
        action = self.actions[self.index % len(self.actions)]
        self.index += 1
        return action

    def _pull(self) -> None:
        chunk = self.sim.read()
        kind, noise = self._next() if chunk or self.index % 7 == 0 else ("keep", b"")
        if kind == "stream" and not chunk:
            chunk = noise
        elif not chunk:
            return
        elif kind == "drop":
            chunk = b""
        elif kind == "replace":
            chunk = noise
        elif kind == "append":
            chunk += noise
        elif kind == "prepend":
            chunk = noise + chunk
        elif kind == "cut":
            chunk = chunk[: len(chunk) // 2]
        elif kind == "flip" and noise:
            i = noise[0] % len(chunk)
            chunk = chunk[:i] + bytes([chunk[i] ^ (noise[-1] | 1)]) + chunk[i + 1:]
        self.buffer += chunk

    @property
    def in_waiting(self) -> int:
        self._pull()
        return len(self.buffer)

    def read(self, size: int = 1) -> bytes:
        self._pull()
        if not self.buffer:
            self.clock.sleep(self.timeout)
            self._pull()
        out = bytes(self.buffer[:size])
        del self.buffer[:size]
        self.clock.sleep(BYTE_TIME_S * len(out))
        return out

    def write(self, data: bytes, /) -> int:
        if self.closed:
            raise OSError("port closed")
        self.clock.sleep(BYTE_TIME_S * len(data))
        return int(self.sim.write(data))

    def reset_input_buffer(self) -> None:
        self.buffer.clear()
        self.sim.reset_input_buffer()

    def close(self) -> None:
        self.closed = True


ACTIONS = st.lists(
    st.tuples(st.sampled_from(["keep", "keep", "keep", "drop", "replace", "append", "prepend",
                               "cut", "flip", "stream"]),
              st.binary(min_size=1, max_size=24)
              | st.sampled_from([b"\r\n", b"z,Command not found\r\n", b"q,1,2\r\n",
                                 b"WELCOME to the SerCom protocol\r\n", b"v,Version 9\r\n",
                                 b"\x00\x00\x00\x00", b"d\r\n", b"n" * 600])),
    min_size=1, max_size=30)


def _documented(err: BaseException) -> bool:
    """The link's documented errors: any LinkError; ProtocolError for 'command not found'."""
    if isinstance(err, LinkError):
        return True
    return isinstance(err, ProtocolError) and b"Command not found" in err.data


def _operations(link: EpuckLink, left: int, right: int) -> list[tuple[str, object]]:
    return [
        ("read_steps", link.read_steps),
        ("set_speeds", lambda: link.set_speeds(left, right)),
        ("read_steps", link.read_steps),
        ("read_speeds", lambda: link.request("E")),
        ("version", lambda: link.request("V")),
        ("read_proximity", lambda: link.request("N")),
        ("read_accelerometer", lambda: link.request("A")),
        ("read_selector", lambda: link.request("C")),
        ("zero_steps", link.zero_steps),
        ("stop", link.stop),
        ("read_steps", link.read_steps),
    ]


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dialect=st.sampled_from(["epuck1", "epuck2"]),
    binary=st.booleans(),
    actions=ACTIONS,
    speeds=st.tuples(st.integers(-5000, 5000), st.integers(-5000, 5000)),
    seed=st.integers(0, 3),
)
# readings that are never confirmed (a flipped byte in every other reply): the read must end
# within its budget, not confirm for ever
@example(dialect="epuck1", binary=True, actions=[("keep", b"\x00"), ("prepend", b"\t"),
                                                ("flip", b"\x01")], speeds=(0, 0), seed=0)
def test_link_request_path_only_raises_link_errors(dialect: str, binary: bool,
                                                   actions: list[tuple[str, bytes]],
                                                   speeds: tuple[int, int], seed: int) -> None:
    """Handshake and every operation against mangled replies: a result or a documented error,
    each within a bounded fake time; after the mangling stops, the link works again."""
    clock = FakeClock(100.0)
    sim = SimulatedEpuck(dialect, clock=clock, seed=seed, options=SimOptions.instant())
    ports: list[MangledPort] = []

    def factory(url: str, timeout: float) -> MangledPort:
        port = MangledPort(sim, clock, timeout, actions)
        ports.append(port)
        return port

    link = EpuckLink("fuzz://robot", timeout=0.2, retries=2, binary_steps=binary,
                     drain_s=0.05, resync_drain_s=0.02, reconnect_attempts=1,
                     reconnect_delay_s=0.01, port_factory=factory, clock=clock,
                     sleep=clock.sleep, wall_clock_ns=clock.ns, auto_reconnect=True)
    started = clock.now
    try:
        link.open()
    except Exception as err:
        assert _documented(err), f"open(): {type(err).__name__}: {err}"
        assert clock.now - started < 30.0
        event(f"open: {type(err).__name__}")
        return
    event("open: ok")
    for name, op in _operations(link, *speeds):
        t0 = clock.now
        try:
            result = op()  # type: ignore[operator]
        except Exception as err:
            assert _documented(err), f"{name}: {type(err).__name__}: {err}"
            event(f"{name}: {type(err).__name__}")
        else:
            event(f"{name}: ok")
            if name == "read_steps":
                assert isinstance(result.left, int) and isinstance(result.right, int)
        assert clock.now - t0 < 30.0, f"{name} took {clock.now - t0:.1f} s of fake time"
        if link.last_commanded != (0, 0):
            limit = link.spec.speed_limit
            assert all(abs(v) <= limit for v in link.last_commanded), link.last_commanded
    # the wire is clean again: the link recovers (reconnecting if it had to)
    for port in ports:
        port.actions = [("keep", b"")]
    if not link.is_open:
        link.reconnect()
    link.stop()
    link.read_steps()
    link.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dialect=st.sampled_from(["epuck1", "epuck2"]),
    reset_at=st.none() | st.floats(0.0, 2.0),
    disconnect_at=st.none() | st.floats(0.0, 2.0),
    reconnect_after=st.none() | st.floats(0.0, 1.0),
    rx_buffer=st.none() | st.integers(0, 8),
    chunks=st.lists(st.tuples(st.binary(max_size=32) | st.sampled_from(
        [b"D,5000,-5000\r", b"\xe4\x88\x13\x78\xec\x00", b"P,1,1\r", b"R\r", b"\x00" * 8,
         b"Q\r", b"-Q\x00"]), st.floats(0.0, 0.4)), max_size=25),
)
def test_simulator_with_faults_survives_random_streams(dialect: str, reset_at: float | None,
                                                       disconnect_at: float | None,
                                                       reconnect_after: float | None,
                                                       rx_buffer: int | None,
                                                       chunks: list[tuple[bytes, float]]) -> None:
    """Reset and disconnect faults under random input: nothing raises, the robot never drives
    faster than its dialect allows, and the state stays finite."""
    clock = FakeClock(100.0)
    options = SimOptions.instant(reset_at=reset_at, disconnect_at=disconnect_at,
                                 reconnect_after=reconnect_after, rx_buffer=rx_buffer,
                                 boot_s=0.1, calibration_s=0.05)
    sim = SimulatedEpuck(dialect, clock=clock, options=options)
    limit = sim.spec.speed_limit
    for data, dt in chunks:
        sim.write(data)
        clock.sleep(dt)
        assert isinstance(sim.read(), bytes)
        assert all(abs(v) <= limit for v in sim.clamped_speeds)
        assert all(math.isfinite(v) for v in sim.pose)
        _ = sim.connected, sim.next_delivery_time(), sim.step_counters


# ------------------------------------------------------------------------- other parsers

JSON_TEXT = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                 max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(suffix=st.sampled_from(sorted(messages.KEYS)),
       payload=st.binary(max_size=64) | JSON_TEXT.map(lambda v: repr(v).encode()))
def test_bus_payloads_only_raise_message_error(suffix: str, payload: bytes) -> None:
    """Any bytes on any catalogue key: a message or a :class:`MessageError`, nothing else."""
    try:
        messages.decode(suffix, payload)
    except messages.MessageError as err:
        assert "\n" not in str(err)


CSV_LIKE = st.lists(
    st.lists(st.sampled_from(["0", "1.5", "-2", "nan", "inf", "1e999", "x", "", " ", "#c",
                              "1,2", "\x00", "\udcff"]) | st.text(max_size=5), max_size=4)
    .map(",".join), max_size=8).map("\n".join)


@settings(max_examples=200, deadline=None, suppress_health_check=FIXTURE_OK)
@given(text=CSV_LIKE | st.text(max_size=60), suffix=st.sampled_from([".csv", ".json", ".txt"]))
def test_demonstration_files_only_raise_demo_format_error(text: str, suffix: str,
                                                          tmp_path: Path) -> None:
    """Random text as a demonstration file: a demonstration or a one-line DemoFormatError."""
    path = tmp_path / f"demo{suffix}"
    path.write_bytes(text.encode("utf-8", errors="surrogateescape"))
    try:
        demo = load_demonstration(path)
    except DemoFormatError as err:
        assert "\n" not in str(err) and "demo" in str(err)
    else:
        assert demo.points.shape[0] >= 2 and math.isfinite(float(demo.points.sum()))


TOML_VALUES = st.recursive(
    st.integers(-10, 10) | st.floats(-10, 10) | st.booleans() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["center", "radius", "min", "max", "circle", "box", "polygon", "x"]),
        inner, max_size=3),
    max_leaves=10)


@settings(max_examples=300, deadline=None)
@given(doc=st.dictionaries(st.sampled_from(["bounds", "obstacles", "walls"]), TOML_VALUES,
                           max_size=3))
def test_arena_documents_only_raise_arena_format_error(doc: dict[str, object]) -> None:
    """Random arena documents: an arena or a one-line ArenaFormatError."""
    try:
        arena_from_dict(doc, "fuzz.toml")
    except ArenaFormatError as err:
        assert "\n" not in str(err) and "fuzz.toml" in str(err)


@settings(max_examples=150, deadline=None, suppress_health_check=FIXTURE_OK)
@given(text=st.text(max_size=80))
def test_arena_files_only_raise_arena_format_error(text: str, tmp_path: Path) -> None:
    """Random text as an arena file (most of it not TOML)."""
    path = tmp_path / "fuzz.toml"
    path.write_bytes(text.encode("utf-8", errors="surrogateescape"))
    try:
        load_arena(path)
    except ArenaFormatError as err:
        assert "fuzz.toml" in str(err)
    except tomllib.TOMLDecodeError as err:  # pragma: no cover - must be wrapped
        pytest.fail(f"TOML error escaped: {err}")


@pytest.fixture(scope="module")
def sample_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The bytes of a small finished epuck-hil log."""
    path = tmp_path_factory.mktemp("log") / "sample.mcap"
    t0 = 1_800_000_000_000_000_000
    with Recorder(path, "epuck", {"job": "j"}, clock_ns=lambda: t0, chunk_size=512) as rec:
        for i in range(60):
            t = t0 + i * 50_000_000
            rec.record_message(messages.key("epuck", "cmd/wheels"), messages.encode(
                messages.WheelCommand(t_ns=t, seq=i, left=float(i), right=-float(i))), t)
    return path.read_bytes()


@settings(max_examples=150, deadline=None, suppress_health_check=FIXTURE_OK)
@given(data=st.data())
def test_mangled_logs_only_raise_log_error(sample_log: bytes, tmp_path: Path,
                                           data: st.DataObject) -> None:
    """A real log cut, overwritten or replaced by noise: a log (possibly incomplete) or one
    :class:`LogError` line, for both strict and ``allow_incomplete`` reads."""
    kind = data.draw(st.sampled_from(["cut", "overwrite", "noise", "insert"]))
    blob = bytearray(sample_log)
    if kind == "cut":
        blob = blob[: data.draw(st.integers(0, len(blob)))]
    elif kind == "overwrite":
        at = data.draw(st.integers(0, len(blob) - 1))
        patch = data.draw(st.binary(min_size=1, max_size=16))
        blob[at:at + len(patch)] = patch
    elif kind == "insert":
        at = data.draw(st.integers(0, len(blob)))
        blob[at:at] = data.draw(st.binary(min_size=1, max_size=16))
    else:
        blob = bytearray(data.draw(st.sampled_from([b"", b"\x89MCAP0\r\n"])) +
                         data.draw(st.binary(max_size=64)))
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(bytes(blob))
    for allow in (False, True):
        try:
            log = open_log(path, allow_incomplete=allow)
        except LogError as err:
            assert "\n" not in str(err) and "fuzz.mcap" in str(err)
        else:
            assert allow or log.complete


@settings(max_examples=300, deadline=None)
@given(query=st.text(max_size=40) | st.lists(st.tuples(
    st.sampled_from(SimOptions.field_names() + ("dialect", "seed", "name", "bogus")),
    st.text(max_size=8) | st.sampled_from(["-1", "nan", "inf", "0", "1e9", "2.5"])),
    max_size=4).map(lambda pairs: "&".join(f"{k}={v}" for k, v in pairs)))
def test_simulator_url_queries_only_raise_value_error(query: str) -> None:
    """``epucksim://?QUERY``: options or a ValueError naming the problem."""
    try:
        parse_sim_query(query)
    except ValueError as err:
        assert str(err)
