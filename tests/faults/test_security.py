"""Security: loopback-only sockets of a serving daemon, the ``--zenoh-config`` examples of
``docs/zenoh-config/`` (TLS, mutual TLS, user/password) loaded and exercised on loopback, and a
hub that refuses clients without credentials.

Every session is opened through ``epuck_hil.bus`` (``config_from_file``, ``Bus.open``); nothing
here builds a Zenoh config or opens a session by itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from epuck_hil.bus import (
    Bus,
    BusConfigError,
    BusError,
    BusRefusedError,
    BusUnreachableError,
    config_from_file,
    describe_config,
    free_tcp_port,
)
from epuck_hil.messages import WheelCommand
from tests.faults.conftest import REPO, run_cli, wait_until
from tests.helpers.daemon import (
    ProcessTracker,
    alive,
    epuck_hil_argv,
    multicast_groups,
    node_pids,
    socket_kinds,
    socket_violations,
)
from tests.helpers.tls import (
    EXAMPLE_FILES,
    EXAMPLE_PASSWORD,
    EXAMPLES,
    example,
    make_test_certs,
    needs_openssl,
)

pytestmark = pytest.mark.timeout(90)

@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test CA with hub and link certificates (as in the recipe), plus a rogue CA and a cert it
    signed (``rogue-link``), in one folder named like the examples' placeholders."""
    return make_test_certs(tmp_path_factory.mktemp("tls"))


_example = example

ALL_EXAMPLES = tuple(sorted(p.name for p in EXAMPLES.glob("*.json5")))
"""Every example config of ``docs/zenoh-config/`` (the four of the helpers and the others)."""


def _get(config: Any, key: str) -> Any:
    try:
        return json.loads(config.get_json(key))
    except Exception:
        return None


class Sink:
    """A subscriber of ``epuck/epuck/cmd/wheels`` on a hub bus."""

    def __init__(self, bus: Bus) -> None:
        self.seqs: list[int] = []
        self._lock = threading.Lock()
        bus.subscribe("cmd/wheels", self._on)

    def _on(self, _key: str, data: bytes) -> None:
        with self._lock:
            self.seqs.append(json.loads(data)["seq"])

    def got(self, seq: int) -> bool:
        with self._lock:
            return seq in self.seqs


def _try_to_drive(config_path: Path, sink: Sink, seq: int, wait_s: float = 1.0) -> str:
    """Open a session from ``config_path`` and publish ``cmd/wheels`` (seq) for ``wait_s``;
    return ``"delivered"``, ``"refused at open"`` or ``"never arrived"``."""
    try:
        bus = Bus.open(config_from_file(config_path), "epuck", source="client", user_config=True)
    except Exception:  # zenoh refuses the session: it could not connect or authenticate
        return "refused at open"
    try:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            with contextlib.suppress(Exception):
                bus.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=seq, left=500.0,
                                                       right=500.0))
            if sink.got(seq):
                return "delivered"
            time.sleep(0.05)
        return "delivered" if sink.got(seq) else "never arrived"
    finally:
        bus.close()


@contextlib.contextmanager
def _hub(config_path: Path) -> Iterator[tuple[Bus, Sink]]:
    bus = Bus.open(config_from_file(config_path), "epuck", source="hub", user_config=True)
    try:
        yield bus, Sink(bus)
    finally:
        bus.close()


# ------------------------------------------------------------------- the example files


def test_examples_exist_and_are_documented() -> None:
    """The examples and the README with the openssl recipe, which lists every example and
    every placeholder (the hub certificate's address in ``hub.ext`` too)."""
    for name in EXAMPLE_FILES:
        assert (EXAMPLES / name).is_file(), name
    readme = (EXAMPLES / "README.md").read_text()
    assert "openssl req" in readme and "subjectAltName" in readme
    for name in ALL_EXAMPLES:
        assert name in readme
    placeholders = readme[readme.index("Placeholders to replace"):].split("\n\n")[0]
    assert "`192.0.2.10`" in placeholders and "`hub.ext`" in placeholders
    recipe = (REPO / "docs" / "multihost.md").read_text()
    assert "IP:192.0.2.10" in recipe and "hub.ext" in recipe
    named = set(re.findall(r"(?:multihost|userpass)-[\w-]+\.json5", recipe))
    assert "multihost-acl-hub.json5" in named
    assert all((EXAMPLES / name).is_file() for name in named), named


@pytest.mark.parametrize("name", ALL_EXAMPLES)
def test_example_loads_as_given(name: str) -> None:
    """Each example loads through ``config_from_file`` unchanged (paths are only read at open)."""
    config = config_from_file(EXAMPLES / name, announce=False)
    assert _get(config, "scouting/multicast/enabled") is False
    assert _get(config, "scouting/multicast/listen") is False
    assert _get(config, "scouting/gossip/enabled") is False
    assert _get(config, "adminspace/enabled") is False
    assert _get(config, "transport/link/protocols") == ["tls"]
    assert _get(config, "transport/link/tx/lease") == 1000
    listen = _get(config, "listen/endpoints")
    connect = _get(config, "connect/endpoints")
    assert all(e.startswith("tls/") for e in listen + connect), (listen, connect)
    assert not any(h in e for e in listen for h in ("0.0.0.0", "[::]")), listen
    assert bool(listen) != bool(connect), "a hub listens, a node connects"


@needs_openssl
@pytest.mark.parametrize("name", ALL_EXAMPLES)
def test_example_with_generated_certificates(name: str, certs: Path, tmp_path: Path) -> None:
    """With the placeholders replaced by generated files, the TLS and auth settings read back as
    the README says."""
    dictionary = tmp_path / "credentials.txt"
    dictionary.write_text(f"link:{EXAMPLE_PASSWORD}\n")
    path = _example(name, tmp_path, free_tcp_port(), certs, dictionary)
    config = config_from_file(path)
    tls = _get(config, "transport/link/tls")
    assert Path(tls["root_ca_certificate"]).is_file()
    if name.endswith("hub.json5"):
        assert _get(config, "mode") == "peer"
        assert Path(tls["listen_certificate"]).is_file()
        assert Path(tls["listen_private_key"]).is_file()
    else:
        assert _get(config, "mode") == "client"
        assert tls.get("verify_name_on_connect") is True
    if name.startswith("multihost"):
        assert tls["enable_mtls"] is True
    if name == "multihost-tls-link.json5":
        assert Path(tls["connect_certificate"]).is_file()
        assert Path(tls["connect_private_key"]).is_file()
    if name == "userpass-hub.json5":
        assert _get(config, "transport/auth/usrpwd/dictionary_file") == str(dictionary)
    if name == "userpass-client.json5":
        assert _get(config, "transport/auth/usrpwd/user") == "link"


def test_a_broken_config_file_is_bad_input(tmp_path: Path) -> None:
    """A config file that is not JSON5 is a :class:`BusConfigError` naming the file (exit 2)."""
    bad = tmp_path / "broken.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ }")
    with pytest.raises(BusConfigError, match=r"broken\.json5"):
        config_from_file(bad)


@needs_openssl
def test_mutual_tls_examples_admit_the_link_and_refuse_strangers(certs: Path,
                                                                 tmp_path: Path) -> None:
    """Hub and link from the examples (on loopback): the link's wheel command arrives; a client
    with no certificate, or one signed by another CA, cannot open a session or publish."""
    port = free_tcp_port()
    hub = _example("multihost-tls-hub.json5", tmp_path, port, certs)
    good = _example("multihost-tls-link.json5", tmp_path, port, certs)
    (tmp_path / "nocert").mkdir()
    no_cert = _example("multihost-tls-link.json5", tmp_path / "nocert", port, certs,
                       edit=lambda t: "\n".join(
                           line for line in t.splitlines()
                           if "connect_certificate" not in line
                           and "connect_private_key" not in line))
    (tmp_path / "rogue").mkdir()
    rogue = _example("multihost-tls-link.json5", tmp_path / "rogue", port, certs,
                     edit=lambda t: t.replace("/link.pem", "/rogue-link.pem")
                     .replace("/link.key", "/rogue-link.key"))
    assert "rogue-link.pem" in rogue.read_text()
    with _hub(hub) as (_bus, sink):
        assert _try_to_drive(good, sink, seq=1, wait_s=5.0) == "delivered"
        for path, seq in ((no_cert, 2), (rogue, 3)):
            outcome = _try_to_drive(path, sink, seq=seq)
            assert outcome != "delivered", path
        time.sleep(0.2)
        assert sink.seqs and set(sink.seqs) == {1}


@needs_openssl
def test_userpass_examples_over_tls(certs: Path, tmp_path: Path) -> None:
    """userpass-hub/userpass-client (TLS + user/password): the right password drives; a wrong
    one does not."""
    port = free_tcp_port()
    dictionary = tmp_path / "credentials.txt"
    dictionary.write_text(f"link:{EXAMPLE_PASSWORD}\nlearner:other-password\n")
    dictionary.chmod(0o600)
    hub = _example("userpass-hub.json5", tmp_path, port, certs, dictionary)
    good = _example("userpass-client.json5", tmp_path, port, certs)
    (tmp_path / "wrong").mkdir()
    wrong = _example("userpass-client.json5", tmp_path / "wrong", port, certs,
                     edit=lambda t: t.replace(EXAMPLE_PASSWORD, "guess"))
    with _hub(hub) as (_bus, sink):
        assert _try_to_drive(good, sink, seq=1, wait_s=5.0) == "delivered"
        assert _try_to_drive(wrong, sink, seq=2) != "delivered"
        time.sleep(0.2)
        assert set(sink.seqs) == {1}


# ----------------------------------------------------------------- user/password, plain tcp


def _doc(mode: str, port: int, *, listen: bool, auth: dict[str, Any] | None) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False, "listen": False},
                     "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"] if listen else []},
        "connect": {"endpoints": [] if listen else [f"tcp/127.0.0.1:{port}"]},
        "transport": {"link": {"protocols": ["tcp"], "tx": {"lease": 1000}}},
    }
    if auth is not None:
        doc["transport"]["auth"] = {"usrpwd": auth}
    return doc


def test_a_client_without_the_credentials_cannot_publish_wheel_commands(tmp_path: Path) -> None:
    """A loopback hub with ``transport/auth/usrpwd`` and a dictionary file: a client with the
    right credentials delivers ``cmd/wheels``; no credentials, a wrong password, an unknown user
    (client or peer mode) are refused at open or never delivered within a second."""
    port = free_tcp_port()
    dictionary = tmp_path / "dictionary.txt"
    dictionary.write_text("link:correct-horse\nlearner:battery-staple\n")
    dictionary.chmod(0o600)

    def write(name: str, doc: dict[str, Any]) -> Path:
        path = tmp_path / f"{name}.json5"
        path.write_text(json.dumps(doc))
        return path

    hub = write("hub", _doc("peer", port, listen=True,
                            auth={"dictionary_file": str(dictionary)}))
    good = write("good", _doc("client", port, listen=False,
                              auth={"user": "link", "password": "correct-horse"}))
    strangers = {
        "no credentials": write("none", _doc("client", port, listen=False, auth=None)),
        "wrong password": write("wrong", _doc("client", port, listen=False,
                                              auth={"user": "link", "password": "guess"})),
        "unknown user": write("eve", _doc("client", port, listen=False,
                                          auth={"user": "eve", "password": "correct-horse"})),
        "peer, no credentials": write("peer", _doc("peer", port, listen=False, auth=None)),
        "other user's password": write("swap", _doc("client", port, listen=False, auth={
            "user": "link", "password": "battery-staple"})),
    }
    with _hub(hub) as (_bus, sink):
        assert _try_to_drive(good, sink, seq=0, wait_s=5.0) == "delivered"
        outcomes = {name: _try_to_drive(path, sink, seq=i + 1)
                    for i, (name, path) in enumerate(strangers.items())}
        time.sleep(0.2)
        assert not [n for n, o in outcomes.items() if o == "delivered"], outcomes
        assert set(sink.seqs) == {0}
    print(f"\n[faults auth] {outcomes}")


# -------------------------------------------------------------------- serve-mode sockets


def _listening(pid: int) -> list[str]:
    """Local addresses of the TCP sockets of ``pid`` in LISTEN state."""
    inodes = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(int(target[8:-1]))
    found = []
    for table in ("tcp", "tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
                parts = line.split()
                if len(parts) > 9 and parts[3] == "0A" and int(parts[9]) in inodes:
                    found.append(parts[1])
    return found


@pytest.mark.timeout(120)
def test_serving_daemon_binds_loopback_only(tracker: ProcessTracker, tmp_path: Path) -> None:
    """``run --serve --listen tcp/127.0.0.1:P``: over 20 samples 0.1 s apart, every socket of the
    supervisor and both nodes is TCP on loopback (or unix), none is UDP or raw, no multicast group
    is joined, and the only listener is the hub's on 127.0.0.1:P."""
    baseline = multicast_groups()
    port = free_tcp_port()
    proc = tracker.start(epuck_hil_argv("run", "--serve", "--listen", f"tcp/127.0.0.1:{port}",
                                        "--log-dir", str(tmp_path / "logs")))
    proc.start_readers()
    assert wait_until(lambda: "serving jobs" in proc.stderr or proc.popen.poll() is not None,
                      40.0), proc.stderr
    assert wait_until(lambda: len(node_pids(proc.pid)) == 2, 20.0), proc.stderr
    roles = {"supervisor": proc.pid, **tracker.track_children(proc.pid)}
    assert wait_until(lambda: "link: connected" in proc.stderr, 20.0), proc.stderr
    violations: list[str] = []
    kinds: dict[str, Any] = {}
    listeners: dict[str, set[str]] = {}
    groups: set[str] = set()
    samples = 0
    while samples < 20:  # a count of looks, not a duration: a loaded machine takes longer
        for role, pid in roles.items():
            assert alive(pid), f"{role} died: {proc.stderr}"
            violations += socket_violations(pid)
            kinds.setdefault(role, {})
            for table, n in socket_kinds(pid).items():
                kinds[role][table] = max(kinds[role].get(table, 0), n)
            listeners.setdefault(role, set()).update(_listening(pid))
            groups |= multicast_groups(pid) - baseline
        samples += 1
        time.sleep(0.1)
    proc.popen.send_signal(signal.SIGINT)
    assert proc.wait(40.0) == 130, proc.stderr
    assert not violations, violations[:5]
    for role, k in kinds.items():
        assert k.get("tcp", 0) + k.get("tcp6", 0) > 0, (role, k)
        for table in ("udp", "udp6", "udplite", "udplite6", "raw", "raw6"):
            assert k.get(table, 0) == 0, f"{role}: {table} socket(s): {k}"
    assert not groups, f"multicast memberships appeared: {groups}"
    assert listeners["supervisor"] == {f"0100007F:{port:04X}"}, listeners
    assert not listeners["link"] and not listeners["learner"], listeners


# ---------------------------------------------------------------------- known problems


@pytest.mark.timeout(150)
def test_run_with_a_user_zenoh_config_starts_its_nodes(tmp_path: Path) -> None:
    """``run --zenoh-config HUB --demo sine`` with a loopback hub config completes the job."""
    port = free_tcp_port()
    hub = tmp_path / "hub.json5"
    hub.write_text(json.dumps(_doc("peer", port, listen=True, auth=None)))
    result = run_cli("run", "--zenoh-config", str(hub), "--demo", "sine", "--generations", "2",
                     "--population", "20", "--selected", "5", "--log-dir", str(tmp_path / "logs"),
                     "--quiet", timeout=140)
    assert result.code == 0, result.stderr
    assert "Traceback" not in result.stderr


# ------------------------------------------------------ operating messages: start and refusals


def _summary(path: Path) -> str:
    return describe_config(config_from_file(path, announce=False))


def test_the_loaded_config_is_one_line_on_stderr(capsys: pytest.CaptureFixture[str],
                                                 tmp_path: Path) -> None:
    """``config_from_file`` prints what the file enables as one line on stderr (mode, endpoints,
    protocols, multicast, gossip, TLS and mutual TLS, user/password, access control)."""
    config_from_file(EXAMPLES / "multihost-tls-hub.json5")
    assert capsys.readouterr().err == (
        f"epuck-hil: zenoh config {EXAMPLES / 'multihost-tls-hub.json5'}: mode peer, listen "
        "tls/192.0.2.10:7447, connect none, protocols tls, multicast off, gossip off, TLS on, "
        "mutual, no user/password, access control off\n")
    assert _summary(EXAMPLES / "multihost-tls-link.json5") == (
        "mode client, listen none, connect tls/192.0.2.10:7447, protocols tls, multicast off, "
        "gossip off, TLS on, mutual, no user/password, access control off")
    assert _summary(EXAMPLES / "userpass-hub.json5") == (
        "mode peer, listen tls/192.0.2.10:7447, connect none, protocols tls, multicast off, "
        "gossip off, TLS on, server certificate only, user/password from "
        "/etc/epuck-hil/credentials.txt, access control off")
    assert _summary(EXAMPLES / "userpass-client.json5") == (
        "mode client, listen none, connect tls/192.0.2.10:7447, protocols tls, multicast off, "
        "gossip off, TLS on, no client certificate, user/password as 'link', access control off")
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    assert _summary(bare) == (
        "mode client, listen none, connect tcp/127.0.0.1:7447, protocols all (default), "
        "multicast ON (unset: on by default), gossip ON (unset: on by default), TLS off, "
        "no user/password, access control off")


def test_a_broken_config_names_line_and_column(tmp_path: Path) -> None:
    """A JSON5 syntax error and an unknown field: the file, then where and what, one line, no
    build path of the Zenoh library."""
    bad = tmp_path / "broken.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ }")
    with pytest.raises(BusConfigError) as caught:
        config_from_file(bad)
    assert str(caught.value) == (f"{bad}: cannot load zenoh config: line 1 column 40: expected "
                                 "array, boolean, null, number, object, or string")
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ mode: 'peer', colour: 'blue' }")
    with pytest.raises(BusConfigError) as caught:
        config_from_file(unknown)
    text = str(caught.value)
    assert re.match(re.escape(f"{unknown}: cannot load zenoh config: line 1 column ")
                    + r"\d+: unknown field `colour`, expected one of `id`", text), text
    assert ".rs:" not in text and "\n" not in text


def _refusal(path: Path) -> BusError:
    """The error of opening a session from ``path`` (it must fail)."""
    try:
        bus = Bus.open(config_from_file(path, announce=False), "epuck", source="test",
                       user_config=True)
    except BusError as err:
        text = str(err)
        assert "\n" not in text and ".rs:" not in text and "Unable to connect" not in text, text
        return err
    bus.close()
    pytest.fail(f"{path.name} opened a session")


@pytest.fixture(scope="module")
def tls_hubs(certs: Path, tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[dict[str, Any]]:
    """A mutual-TLS hub of the examples on 127.0.0.1 and 127.0.0.2 (its certificate names only
    127.0.0.1 and localhost), and a TLS + user/password hub."""
    folder = tmp_path_factory.mktemp("hubs")
    mtls, userpass = free_tcp_port(), free_tcp_port()
    dictionary = folder / "credentials.txt"
    dictionary.write_text(f"link:{EXAMPLE_PASSWORD}\n")
    dictionary.chmod(0o600)
    hub = _example("multihost-tls-hub.json5", folder, mtls, certs, edit=lambda t: t.replace(
        f'["tls/127.0.0.1:{mtls}"]', f'["tls/127.0.0.1:{mtls}", "tls/127.0.0.2:{mtls}"]'))
    (folder / "up").mkdir()
    up = _example("userpass-hub.json5", folder / "up", userpass, certs, dictionary)
    with _hub(hub), _hub(up):
        yield {"mtls": mtls, "userpass": userpass, "folder": folder}


@needs_openssl
def test_refusals_say_what_was_tried_and_why(tls_hubs: dict[str, Any], certs: Path,
                                             tmp_path: Path) -> None:
    """One refusal per likely cause, each with its exact text: nothing listening (unreachable),
    the hub's certificate from an unknown CA, the hub's certificate not naming the host, no
    client certificate for a mutual-TLS hub, a client certificate the hub does not trust, a
    wrong password, plain tcp against a TLS hub (refused); an unreadable CA file is bad
    input."""
    mtls, userpass = tls_hubs["mtls"], tls_hubs["userpass"]
    prefix = "cannot join the Zenoh network: "

    def client(name: str, port: int, edit: Callable[[str], str] | None = None,
               example_name: str = "multihost-tls-link.json5") -> Path:
        (tmp_path / name).mkdir()
        return _example(example_name, tmp_path / name, port, certs, edit=edit)

    down = free_tcp_port()
    err = _refusal(client("down", down))
    assert type(err) is BusUnreachableError
    assert str(err) == f"{prefix}nothing listens at tls/127.0.0.1:{down} (connection refused)"

    cases: dict[str, tuple[Path, str]] = {
        "unknown CA": (client("ca", mtls, lambda t: t.replace("/ca.pem", "/rogue-ca.pem")),
                       f"tls/127.0.0.1:{mtls}: the hub's certificate is not trusted: unable to "
                       f"get local issuer certificate (unknown CA: is it signed by "
                       f"root_ca_certificate {certs}/rogue-ca.pem?)"),
        "wrong host name": (
            client("name", mtls, lambda t: t.replace("tls/127.0.0.1:", "tls/127.0.0.2:")),
            f"tls/127.0.0.2:{mtls}: the hub's certificate is not valid for 127.0.0.2 (wrong "
            "host name: the address the nodes connect to must be in the hub certificate's "
            "subjectAltName)"),
        "no client certificate": (
            client("nocert", mtls, lambda t: "\n".join(
                line for line in t.splitlines() if "connect_certificate" not in line
                and "connect_private_key" not in line)),
            f"tls/127.0.0.1:{mtls}: the hub requires a client certificate (mutual TLS): set "
            "transport/link/tls/connect_certificate and connect_private_key"),
        "wrong password": (
            client("pw", userpass, lambda t: t.replace(EXAMPLE_PASSWORD, "guess"),
                   "userpass-client.json5"),
            f"tls/127.0.0.1:{userpass}: the hub refused user 'link' (wrong password, or a "
            "user its dictionary_file does not list)"),
        "plain tcp against TLS": (
            client("tcp", userpass, lambda t: t.replace('"tls/', '"tcp/')
                   .replace('protocols: ["tls"]', 'protocols: ["tcp"]'),
                   "userpass-client.json5"),
            f"tcp/127.0.0.1:{userpass}: the hub speaks TLS there, not plain tcp: connect to "
            f"tls/127.0.0.1:{userpass} with a root_ca_certificate"),
    }
    for name, (path, expected) in cases.items():
        err = _refusal(path)
        assert type(err) is BusRefusedError, (name, err)
        assert str(err) == prefix + expected, name

    rogue = client("rogue", mtls, lambda t: t.replace("/link.pem", "/rogue-link.pem")
                   .replace("/link.key", "/rogue-link.key"))
    err = _refusal(rogue)
    assert type(err) is BusRefusedError
    assert re.fullmatch(
        re.escape(f"{prefix}tls/127.0.0.1:{mtls}: the hub refused this node's certificate "
                  f"{certs}/rogue-link.pem (") + r"[^()]*alert[^()]*"
        + re.escape(": not signed by the hub's root_ca_certificate?)"), str(err)), str(err)

    missing = client("missing", mtls, lambda t: t.replace("/ca.pem", "/no-such-ca.pem"))
    err = _refusal(missing)
    assert type(err) is BusConfigError
    assert str(err) == ("zenoh config transport/link/tls/root_ca_certificate: cannot read "
                        f"{certs}/no-such-ca.pem")


def test_access_control_without_authentication_is_bad_input(tmp_path: Path) -> None:
    """A hub whose access control names users it cannot authenticate is refused at open."""
    from epuck_hil.acl import access_control, apply_access_control

    hub = tmp_path / "hub.json5"
    hub.write_text(json.dumps(_doc("peer", free_tcp_port(), listen=True, auth=None)))
    config = apply_access_control(config_from_file(hub, announce=False),
                                  access_control({"u1": ["r1"]}))
    with pytest.raises(BusConfigError) as caught:
        Bus.open(config, "r1", user_config=True)
    assert str(caught.value) == (
        "zenoh config access_control names the users u1 but transport/auth/usrpwd has no "
        "dictionary_file: no session could log in as them")


@pytest.mark.timeout(90)
def test_a_node_refused_by_the_hub_exits_3_saying_why(tmp_path: Path) -> None:
    """``link --zenoh-config`` with wrong credentials, then with no hub at all: the config's
    line, then one line naming the endpoint and the cause; exit 3, no traceback."""
    port = free_tcp_port()
    dictionary = tmp_path / "dictionary.txt"
    dictionary.write_text("link:correct-horse\n")
    hub = tmp_path / "hub.json5"
    hub.write_text(json.dumps(_doc("peer", port, listen=True,
                                   auth={"dictionary_file": str(dictionary)})))
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(json.dumps(_doc("client", port, listen=False,
                                     auth={"user": "link", "password": "guess"})))
    summary = f"epuck-hil: zenoh config {wrong}: {describe_config(config_from_file(wrong))}"
    with _hub(hub):
        result = run_cli("link", "--zenoh-config", str(wrong), "--port", "epucksim://",
                         timeout=60)
    assert result.code == 3, result.stderr
    assert result.stderr_lines == [
        summary, f"epuck-hil link: cannot join the Zenoh network: tcp/127.0.0.1:{port}: the hub "
                 "refused user 'link' (wrong password, or a user its dictionary_file does not "
                 "list)"], result.stderr
    result = run_cli("link", "--zenoh-config", str(wrong), "--port", "epucksim://", timeout=60)
    assert result.code == 3, result.stderr
    assert result.stderr_lines == [
        summary, f"epuck-hil link: cannot join the Zenoh network: nothing listens at "
                 f"tcp/127.0.0.1:{port} (connection refused)"], result.stderr


# --------------------------------------------------------------- the daemon's own bus secret


def _stranger_configs(locator: str) -> dict[str, Any]:
    """Sessions a stranger's process on the machine could try: the plain loopback client and
    peer configs of ``epuck_hil.bus`` without the daemon's credentials, and a guessed password."""
    from epuck_hil.bus import BUS_USER, loopback_config

    guessed = loopback_config(connect=[locator], mode="client")
    guessed.insert_json5("transport/auth/usrpwd",
                         json.dumps({"user": BUS_USER, "password": "guess"}))
    return {"client, no credentials": loopback_config(connect=[locator], mode="client"),
            "peer, no credentials": loopback_config(connect=[locator]),
            "client, guessed password": guessed}


@pytest.mark.timeout(150)
def test_a_stranger_without_the_credentials_cannot_drive_or_forge(
        tracker: ProcessTracker, pty_sim: Any, tmp_path: Path) -> None:
    """A serving daemon on the pty simulator writes its credentials file (0600, in a 0700
    folder) and prints its path; a process without it cannot open a session on the hub (so it
    can neither declare ``alive/learner`` and publish ``cmd/wheels`` — the robot never moves,
    by the simulator's own events — nor forge an ``exec/result`` for a running ``teach``, which
    ends with the real result); a client of the same user with the file joins."""
    from epuck_hil.bus import BusError, Credentials, Endpoint
    from epuck_hil.messages import ExecResult

    sim = pty_sim()
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--port",
                                        sim.path, "--log-dir", str(tmp_path / "logs")))
    proc.start_readers()
    assert wait_until(lambda: "serving jobs" in proc.stderr or proc.popen.poll() is not None,
                      40.0), proc.stderr
    tracker.track_children(proc.pid)
    creds = Credentials.find(locator)
    assert creds is not None and f"bus credentials in {creds.path}" in proc.stderr
    assert creds.path.stat().st_mode & 0o777 == 0o600
    assert creds.path.parent.stat().st_mode & 0o777 == 0o700
    refused = {}
    for name, config in _stranger_configs(locator).items():
        try:
            stranger = Bus.open(config, "epuck", source="stranger")
        except BusError as err:
            refused[name] = str(err)
            continue
        # a peer session opens even when its connection is refused: it must reach nobody
        with stranger:
            stranger.declare_liveliness("learner")
            for i in range(50):
                stranger.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=i,
                                                            left=800.0, right=800.0))
                time.sleep(0.02)
    assert {"client, no credentials", "client, guessed password"} <= set(refused), refused
    assert all("refused this session" in text for text in refused.values()), refused
    time.sleep(0.5)
    teach_started = time.monotonic()
    teach = tracker.start(epuck_hil_argv("teach", "--connect", locator, "--generations", "3",
                                         "--population", "20"))
    teach.start_readers()
    assert wait_until(lambda: "submitted job" in teach.stderr or teach.popen.poll() is not None,
                      30.0), teach.stderr
    job = teach.stderr.split("submitted job ")[1].split()[0]
    forged = ExecResult(job=job, executed_path=[], fitness=1.0, final_error_m=0.0,
                        duration_s=0.1, outcome="reached")
    for config in _stranger_configs(locator).values():
        with contextlib.suppress(BusError), Bus.open(config, "epuck") as stranger:
            stranger.publish("exec/result", forged)
    assert teach.wait(120.0) == 0, teach.stderr
    assert "executed fitness 1.000, final error 0.0 mm" not in teach.stdout, teach.stdout
    with Bus.open(Endpoint(locator).client_config(), "epuck", source="friend"):
        pass  # the same user's client, with the file, joins
    proc.popen.send_signal(signal.SIGINT)
    assert proc.wait(40.0) == 130, proc.stderr
    assert not creds.path.exists(), "the credentials file outlived the daemon"
    sim.stop()
    from tests.helpers.daemon import read_events

    events = read_events(sim.events)
    moved_before_teach = [e for e in events if e.get("kind") == "speeds"
                          and any(e["detail"]["actual"]) and e["t"] < teach_started]
    assert not moved_before_teach, moved_before_teach[:3]
    assert any(e.get("kind") == "speeds" and any(e["detail"]["actual"]) for e in events), \
        "teach's job never drove: the check above proves nothing"
    print(f"\n[faults daemon auth] refused: {sorted(refused)}")
