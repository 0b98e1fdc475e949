"""Bus: loopback-only configs read back, TCP and unix-socket exchange, faults, liveliness."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from epuck_hil import bus as B
from epuck_hil import messages as m

pytestmark = pytest.mark.timeout(60)

SPAWN = multiprocessing.get_context("spawn")


def _cmd(seq: int = 0) -> m.WheelCommand:
    return m.WheelCommand(t_ns=time.time_ns(), seq=seq, left=100.0, right=-100.0)


def _read(config: object, key: str) -> object:
    return json.loads(config.get_json(key))  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------------- configs


def test_loopback_config_reads_back_as_documented() -> None:
    port = B.free_tcp_port()
    config = B.loopback_config(listen_port=port, connect=[f"tcp/127.0.0.1:{port + 1}"])
    assert _read(config, "mode") == "peer"
    assert _read(config, "scouting/multicast/enabled") is False
    assert _read(config, "scouting/multicast/listen") is False
    assert _read(config, "scouting/gossip/enabled") is False
    assert _read(config, "listen/endpoints") == [f"tcp/127.0.0.1:{port}"]
    assert _read(config, "connect/endpoints") == [f"tcp/127.0.0.1:{port + 1}"]
    assert _read(config, "transport/link/protocols") == ["tcp"]
    assert _read(config, "adminspace/enabled") is False
    assert _read(config, "transport/link/tx/lease") == 1000


def test_connecting_side_listens_nowhere_and_unix_uses_no_ip() -> None:
    config = B.loopback_config(connect=[7447])
    assert _read(config, "listen/endpoints") == []
    assert _read(config, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    unix = B.loopback_config(unix_socket="/tmp/x.sock")
    assert _read(unix, "listen/endpoints") == ["unixsock-stream//tmp/x.sock"]
    assert _read(unix, "transport/link/protocols") == ["unixsock-stream"]


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.2:7447", "udp/127.0.0.1:7447",
     "tls/127.0.0.1:7447", "tcp/127.0.0.1:notaport", "tcp/127.0.0.1:0", "127.0.0.1:7447"],
)
def test_non_loopback_endpoints_are_refused(endpoint: str) -> None:
    with pytest.raises(B.BusConfigError):
        B.loopback_config(connect=[endpoint])


def test_mixed_protocols_are_refused() -> None:
    with pytest.raises(B.BusConfigError):
        B.loopback_config(listen_port=7447, connect=["unixsock-stream//tmp/a.sock"])


@pytest.mark.parametrize(
    ("key", "value"),
    [("scouting/multicast/enabled", "true"), ("scouting/multicast/listen", "true"),
     ("scouting/gossip/enabled", "true"), ("adminspace/enabled", "true"),
     ("mode", '"router"'), ("listen/endpoints", '["tcp/0.0.0.0:7447"]')],
)
def test_a_config_that_breaks_the_rules_is_not_opened(key: str, value: str) -> None:
    config = B.loopback_config()
    config.insert_json5(key, value)
    with pytest.raises(B.BusConfigError):
        B.check_loopback(config)
    with pytest.raises(B.BusConfigError):
        B.open_session(config)


def test_user_config_file_is_loaded_and_announced(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """A ``--zenoh-config`` file is used as given and what it enables is one line on stderr."""
    path = tmp_path / "zenoh.json5"
    doc = B.loopback_document(listen_port=B.free_tcp_port())
    doc["scouting"]["multicast"]["enabled"] = True  # the user's choice: said, not forbidden
    path.write_text(json.dumps(doc))
    config = B.config_from_file(path)
    assert _read(config, "scouting/multicast/enabled") is True
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "multicast ON" in lines[0], lines
    with pytest.raises(B.BusConfigError, match="no such file"):
        B.config_from_file(tmp_path / "missing.json5")


# ----------------------------------------------------------------------------- in-process pair


@pytest.fixture(params=["tcp", "unix"])
def endpoint(request: pytest.FixtureRequest) -> Iterator[B.Endpoint]:
    if request.param == "tcp":
        yield B.Endpoint.tcp()
    else:
        with tempfile.TemporaryDirectory(prefix="ehb") as d:
            yield B.Endpoint.unix(B.unix_socket_path(d))


@pytest.fixture
def pair(endpoint: B.Endpoint) -> Iterator[tuple[B.Bus, B.Bus]]:
    a = B.Bus.open(endpoint.listen_config(), "r1", source="a")
    b = B.Bus.open(endpoint.connect_config(), "r1", source="b")
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _wait(predicate: object, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.005)
    return False


def test_two_sessions_exchange_a_typed_message(pair: tuple[B.Bus, B.Bus]) -> None:
    a, b = pair
    got: list[m.WheelCommand] = []
    b.subscribe_typed("cmd/wheels", got.append)
    assert B.wait_for_subscriber(a.publisher("cmd/wheels"))
    sent = _cmd()
    data = a.publish("cmd/wheels", sent)
    assert data == m.encode(sent)
    assert _wait(lambda: got)
    assert got == [sent]
    assert a.published["cmd/wheels"] == 1


def test_publish_checks_the_key_type(pair: tuple[B.Bus, B.Bus]) -> None:
    a, _ = pair
    with pytest.raises(m.MessageError):
        a.publish("cmd/wheels", m.Pose(t_ns=1, x=0, y=0, theta=0))


def test_malformed_message_becomes_a_fault_and_the_node_keeps_going(
    pair: tuple[B.Bus, B.Bus],
) -> None:
    a, b = pair
    got: list[m.WheelCommand] = []
    faults: list[m.Fault] = []
    b.subscribe_typed("cmd/wheels", got.append)
    a.subscribe_typed("fault", faults.append)
    assert B.wait_for_subscriber(a.publisher("cmd/wheels"))
    assert B.wait_for_subscriber(b.publisher("fault"))
    for bad in (b"{", b'{"t_ns":1}', b"\xff", b'{"t_ns":1,"seq":0,"left":NaN,"right":0}'):
        a.publish_raw("cmd/wheels", bad)
    a.publish("cmd/wheels", _cmd(9))
    assert _wait(lambda: len(faults) == 4 and got)
    assert b.malformed == 4
    assert [g.seq for g in got] == [9]
    assert {f.kind for f in faults} == {"malformed_message"}
    assert all(f.source == "b" and "epuck/r1/cmd/wheels" in f.detail for f in faults)
    assert "left" in faults[3].detail


def test_handler_exception_does_not_kill_the_subscriber(pair: tuple[B.Bus, B.Bus]) -> None:
    a, b = pair
    seen: list[int] = []

    def handler(msg: m.WheelCommand) -> None:
        seen.append(msg.seq)
        raise RuntimeError("boom")

    b.subscribe_typed("cmd/wheels", handler)
    assert B.wait_for_subscriber(a.publisher("cmd/wheels"))
    a.publish("cmd/wheels", _cmd(1))
    a.publish("cmd/wheels", _cmd(2))
    assert _wait(lambda: seen == [1, 2])


def test_liveliness_token_seen_and_its_loss_seen(pair: tuple[B.Bus, B.Bus]) -> None:
    a, b = pair
    changes: list[bool] = []
    named: list[tuple[str, bool]] = []
    b.watch_liveliness("learner", changes.append)
    b.watch_liveliness_all(lambda name, alive: named.append((name, alive)))
    token = a.declare_liveliness("learner")
    assert _wait(lambda: changes == [True])
    token.undeclare()
    assert _wait(lambda: changes == [True, False])
    assert _wait(lambda: named == [("learner", True), ("learner", False)])


def test_close_is_idempotent(endpoint: B.Endpoint) -> None:
    bus = B.Bus.open(endpoint.listen_config(), "r1")
    bus.declare_liveliness("x")
    bus.publisher("fault")
    bus.close()
    bus.close()
    assert bus.closed


def test_drain_waits_until_a_slow_subscriber_has_everything(pair: tuple[B.Bus, B.Bus]) -> None:
    a, b = pair
    got: list[bytes] = []

    def slow(_key: str, data: bytes) -> None:
        time.sleep(0.0002)
        got.append(data)

    b.subscribe("link/encoders", slow)

    def caught_up(published: dict[str, int], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while len(got) < published.get("link/encoders", 0):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    b.serve_drain("recorder", caught_up, timeout=120)  # its own bound on the wait: 5 s by default
    assert B.wait_for_subscriber(a.publisher("link/encoders"))
    # a drain before the queryable's declaration reached ``a`` is False at once (seen at load 4)
    assert _wait(lambda: a.drain(1.0), 30), "the queryable never became known"
    for i in range(2000):
        a.publish_raw("link/encoders", b'{"i":%d}' % i)
    assert a.drain(120)  # only a deadlock guard: a starved subscriber sleeps far longer
    assert len(got) == 2000
    assert not a.drain(0.2, name="nobody")


# ------------------------------------------------------------------------ spawned processes


def test_spawned_processes_exchange_and_liveliness_loss_on_sigkill(endpoint: B.Endpoint) -> None:
    ready, stop = SPAWN.Event(), SPAWN.Event()
    child = SPAWN.Process(
        target=B.echo_node,
        args=(endpoint.locator, "r1", "cmd/wheels", "echo/wheels", ready, stop),
        daemon=True,
    )
    with B.Bus.open(endpoint.listen_config(), "r1", source="test") as bus:
        child.start()
        try:
            alive: list[bool] = []
            echoed: list[bytes] = []
            bus.watch_liveliness("echo", alive.append)
            bus.subscribe("echo/wheels", lambda _k, data: echoed.append(data))
            assert ready.wait(20)
            assert B.wait_for_subscriber(bus.publisher("cmd/wheels"), 10)
            assert _wait(lambda: alive == [True], 10)
            sent = [bus.publish("cmd/wheels", _cmd(i)) for i in range(50)]
            assert _wait(lambda: len(echoed) == 50, 10)
            assert echoed == sent  # nothing dropped, in order, byte for byte
            os.kill(child.pid, signal.SIGKILL)  # type: ignore[arg-type]
            t_kill = time.monotonic()
            child.join(5)
            assert _wait(lambda: alive == [True, False], 5)
            assert time.monotonic() - t_kill < 2.0
        finally:
            if child.is_alive():
                stop.set()
            child.join(10)
            if child.is_alive():
                child.kill()
                child.join(5)


# ---------------------------------------------------------------------- loopback-only sockets


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _inet_sockets(table: str) -> dict[str, str]:
    """inode -> local address (hex) of /proc/net/<table>."""
    out = {}
    with open(f"/proc/net/{table}") as f:
        next(f)
        for line in f:
            cols = line.split()
            out[cols[9]] = cols[1]
    return out


def test_sessions_bind_loopback_only_and_no_udp() -> None:
    endpoint = B.Endpoint.tcp()
    with (
        B.Bus.open(endpoint.listen_config(), "r1") as a,
        B.Bus.open(endpoint.connect_config(), "r1") as b,
    ):
        got: list[object] = []
        b.subscribe_typed("cmd/wheels", got.append)
        assert B.wait_for_subscriber(a.publisher("cmd/wheels"))
        a.publish("cmd/wheels", _cmd())
        assert _wait(lambda: got)
        mine = _socket_inodes(os.getpid())
        tcp = _inet_sockets("tcp")
        for table in ("udp", "udp6", "tcp6"):
            assert not mine & set(_inet_sockets(table)), f"{table} socket opened"
        ours = {inode: addr for inode, addr in tcp.items() if inode in mine}
        assert ours, "no TCP socket found for the sessions"
        for addr in ours.values():
            assert addr.split(":")[0] == "0100007F", f"socket bound to {addr}"


def test_free_tcp_port_is_bindable() -> None:
    import socket

    port = B.free_tcp_port()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))


def test_echo_node_is_picklable_target() -> None:
    # the spawn context pickles the target by reference: it must be a module-level function
    import pickle

    assert pickle.loads(pickle.dumps(B.echo_node)) is B.echo_node
    ev = threading.Event()
    assert not ev.is_set()


# ------------------------------------------------------------- replay marks, sizes, secrets


def test_replayed_messages_reach_only_who_asks_for_them(pair: tuple[B.Bus, B.Bus]) -> None:
    """A message published with ``replayed=True`` carries the attachment ``b"replayed"``: the
    default subscriber never sees it (counted in ``replayed_ignored``), a viewer asking for
    replayed messages does."""
    a, b = pair
    plain: list[m.WheelCommand] = []
    viewer: list[m.WheelCommand] = []
    b.subscribe_typed("cmd/wheels", plain.append)
    b.subscribe_typed("cmd/wheels", viewer.append, replayed=True)
    assert B.wait_for_subscriber(a.publisher("cmd/wheels"))
    time.sleep(0.1)
    a.publish("cmd/wheels", _cmd(1), replayed=True)
    a.publish("cmd/wheels", _cmd(2))
    assert _wait(lambda: len(viewer) == 2 and len(plain) == 1)
    assert [c.seq for c in plain] == [2]
    assert b.replayed_ignored == 1


def test_an_oversized_payload_is_dropped_unread_with_a_fault(pair: tuple[B.Bus, B.Bus]) -> None:
    """Over ``MAX_MESSAGE_BYTES`` a subscriber never decodes it: counted, faulted."""
    a, b = pair
    got: list[bytes] = []
    faults: list[m.Fault] = []
    b.subscribe("job/request", lambda _k, d: got.append(d))
    a.subscribe_typed("fault", faults.append)
    assert B.wait_for_subscriber(a.publisher("job/request"))
    time.sleep(0.1)
    a.publish_raw("job/request", b" " * (B.MAX_MESSAGE_BYTES + 1))
    a.publish_raw("job/request", b"{}")
    assert _wait(lambda: got == [b"{}"] and b.oversized == 1)
    assert _wait(lambda: any(f.kind == "oversized_message" for f in faults))


def test_nobody_listening_is_bus_unreachable_in_one_line() -> None:
    """A client of an endpoint where nothing listens: :class:`BusUnreachableError`, one line
    naming the endpoint and what to start."""
    locator = f"tcp/127.0.0.1:{B.free_tcp_port()}"
    with pytest.raises(B.BusUnreachableError) as caught:
        B.Bus.open(B.Endpoint(locator).client_config(), "r1")
    text = str(caught.value)
    assert "\n" not in text and locator in text and "epuck-hil run --serve" in text


def test_credentials_admit_their_clients_and_no_one_else(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """A hub with fresh credentials: a client config of its endpoint finds the 0600 file and
    joins; without it (another folder) the session is refused, saying why; a file left by a dead
    daemon is ignored; ``remove`` deletes both files."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    endpoint = B.Endpoint.tcp()
    creds = B.Credentials.create(endpoint.locator)
    assert creds.path.parent == tmp_path / "epuck-hil"
    assert creds.path.stat().st_mode & 0o777 == 0o600
    assert creds.dictionary_path.stat().st_mode & 0o777 == 0o600
    assert creds.path.parent.stat().st_mode & 0o777 == 0o700
    with B.Bus.open(endpoint.listen_config(creds), "r1", source="hub"):
        with B.Bus.open(endpoint.client_config(), "r1", source="friend"):
            pass
        other = tmp_path / "other"
        other.mkdir(mode=0o700)
        monkeypatch.setenv("XDG_RUNTIME_DIR", str(other))
        with pytest.raises(B.BusError, match="refused this session"):
            B.Bus.open(endpoint.client_config(), "r1", source="stranger")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    doc = json.loads(creds.path.read_text())
    dead = SPAWN.Process(target=time.sleep, args=(0,))
    dead.start()
    dead.join()
    creds.path.write_text(json.dumps({**doc, "pid": dead.pid}))
    assert B.Credentials.find(endpoint.locator) is None
    creds.remove()
    assert not creds.path.exists() and not creds.dictionary_path.exists()
