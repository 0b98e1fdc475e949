"""Per-robot access control (``epuck_hil.acl``): the section's shape, its example file, and hubs
on loopback that enforce it: with user/password (two users, u1 → r1, u2 → r2) and with
certificate common names over mutual TLS, a client admitted for r1 cannot move r2, checked on
r2's side (a stand-in subscriber, and a real link node on the simulator: r2's own events),
while it drives r1 and everything else keeps working (subscriptions, link keys, liveliness).

Every session is opened through ``epuck_hil.bus`` (``config_from_file``, ``Bus.open``).
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from epuck_hil import acl
from epuck_hil.bus import Bus, config_from_file, free_tcp_port
from epuck_hil.messages import Fault, WheelCommand
from tests.helpers.daemon import ProcessTracker, epuck_hil_argv, read_events
from tests.helpers.tls import EXAMPLES, example, make_test_certs, needs_openssl

pytestmark = pytest.mark.timeout(120)

DRIVERS = {"u1": ["r1"], "u2": ["r2"]}


def _read(config: Any, key: str) -> Any:
    try:
        return json.loads(config.get_json(key))
    except Exception:
        return None


# ------------------------------------------------------------------------- the section itself


def test_section_grants_drive_keys_per_subject() -> None:
    """Default deny; everyone may watch and publish the non-drive catalogue keys; each grantee
    is allowed exactly the drive keys of its robots, on what the hub receives."""
    section = acl.access_control(DRIVERS)
    assert section["enabled"] is True and section["default_permission"] == "deny"
    rules = {r["id"]: r for r in section["rules"]}
    subjects = {s["id"]: s for s in section["subjects"]}
    assert subjects[acl.ANYONE] == {"id": acl.ANYONE}
    publish = rules["everyone-publishes"]["key_exprs"]
    assert publish == ["epuck/*/exec/**", "epuck/*/fault/**", "epuck/*/learner/**",
                       "epuck/*/link/**"]
    assert not any("cmd" in k or "job" in k or k == "**" for k in publish)
    granted: dict[str, list[str]] = {}
    for policy in section["policies"]:
        for sid in policy["subjects"]:
            if sid == acl.ANYONE:
                continue
            (name,) = subjects[sid]["usernames"]
            for rid in policy["rules"]:
                rule = rules[rid]
                assert rule["permission"] == "allow" and rule["flows"] == ["ingress"]
                assert rule["messages"] == ["put", "delete"]
                granted.setdefault(name, []).extend(rule["key_exprs"])
    assert granted == {
        "u1": ["epuck/r1/cmd/wheels", "epuck/r1/job/cancel", "epuck/r1/job/request"],
        "u2": ["epuck/r2/cmd/wheels", "epuck/r2/job/cancel", "epuck/r2/job/request"]}


def test_certificate_names_every_robot_and_refusals() -> None:
    """``subject="cert_common_names"`` names certificates; ``"*"`` grants every robot; a
    subject granted nothing gets no rule; bad kinds and names raise AccessControlError."""
    section = acl.access_control({"ops": "*", "idle": []}, subject="cert_common_names")
    assert [s for s in section["subjects"] if s["id"] != acl.ANYONE] == [
        {"id": "grantee-1", "cert_common_names": ["ops"]}]
    assert section["rules"][-1]["key_exprs"] == [
        "epuck/*/cmd/wheels", "epuck/*/job/cancel", "epuck/*/job/request"]
    with pytest.raises(acl.AccessControlError, match="subject kind"):
        acl.access_control(DRIVERS, subject="interfaces")
    with pytest.raises(acl.AccessControlError, match="one key chunk"):
        acl.access_control({"u1": ["r1/cmd"]})
    with pytest.raises(acl.AccessControlError, match="non-empty"):
        acl.access_control({"": ["r1"]})
    config = config_from_file(EXAMPLES / "userpass-hub.json5", announce=False)
    with pytest.raises(acl.AccessControlError, match=r"refused by Zenoh: .*unknown field"):
        acl.apply_access_control(config, {"enabled": True, "bogus": 1})


def test_example_file_is_what_the_function_builds(capsys: pytest.CaptureFixture[str]) -> None:
    """``docs/zenoh-config/multihost-acl-hub.json5`` loads, says "access control on" in its
    start line, and its section is ``access_control`` of its two operators."""
    config = config_from_file(EXAMPLES / "multihost-acl-hub.json5")
    line = capsys.readouterr().err.strip()
    assert "TLS on, mutual" in line and "access control on (3 subjects, default deny)" in line
    built = acl.apply_access_control(
        config_from_file(EXAMPLES / "multihost-tls-hub.json5", announce=False),
        acl.access_control({"operator-a": ["r1"], "operator-b": ["r2"]},
                           subject="cert_common_names"))
    assert _read(config, "access_control") == _read(built, "access_control")


def test_generator_prints_the_section(capsys: pytest.CaptureFixture[str]) -> None:
    """``python -m epuck_hil.acl u1=r1 u2=r2`` prints the same section as JSON."""
    assert acl.main(["u1=r1", "u2=r2"]) == 0
    assert json.loads(capsys.readouterr().out) == {"access_control": acl.access_control(DRIVERS)}
    with pytest.raises(SystemExit):
        acl.main(["u1"])


# ------------------------------------------------------------------------------- enforcement


class Watcher:
    """Everything a bus receives on ``epuck/<robot>/**``, by full key."""

    def __init__(self, bus: Bus) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()
        bus.subscribe("**", self._on)

    def _on(self, key: str, _data: bytes) -> None:
        with self._lock:
            self.keys.append(key)

    def count(self, key: str) -> int:
        with self._lock:
            return self.keys.count(key)


def _wait(predicate: Callable[[], object], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def _write(path: Path, doc: dict[str, Any]) -> Path:
    path.write_text(json.dumps(doc))
    return path


def _tcp_doc(mode: str, port: int, *, listen: bool, auth: dict[str, str]) -> dict[str, Any]:
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False, "listen": False},
                     "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"] if listen else []},
        "connect": {"endpoints": [] if listen else [f"tcp/127.0.0.1:{port}"]},
        "transport": {"link": {"protocols": ["tcp"], "tx": {"lease": 1000}},
                      "auth": {"usrpwd": auth}},
    }


@contextlib.contextmanager
def _session(path: Path, robot: str, source: str,
             section: dict[str, Any] | None = None) -> Iterator[Bus]:
    config = config_from_file(path, announce=False)
    if section is not None:
        acl.apply_access_control(config, section)
    bus = Bus.open(config, robot, source=source, user_config=True)
    try:
        yield bus
    finally:
        bus.close()


def _drive(bus: Bus, watcher: Watcher, key: str, *, until: bool, seconds: float) -> int:
    """Publish wheel commands on ``bus`` (its robot's ``cmd/wheels``) every 50 ms for
    ``seconds`` (or until ``key`` arrives when ``until``); return how many reached ``watcher``."""
    deadline = time.monotonic() + seconds
    seq = 0
    while time.monotonic() < deadline and not (until and watcher.count(key)):
        bus.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=seq, left=400.0,
                                               right=400.0))
        seq += 1
        time.sleep(0.05)
    return watcher.count(key)


def _check_enforcement(hub_path: Path, section: dict[str, Any], clients: dict[str, Path],
                       link_path: Path) -> None:
    """u1 (clients["u1"]) drives r1 but not r2, whichever key form it uses; u2 drives r2;
    u1's subscriptions, liveliness and link-key puts still work."""
    with _session(hub_path, "r2", "hub", section), \
            _session(link_path, "r2", "link-r2") as link_r2, \
            _session(link_path, "r1", "link-r1") as link_r1:
        on_r2, on_r1 = Watcher(link_r2), Watcher(link_r1)
        link_r2.declare_liveliness("link")
        with _session(clients["u1"], "r1", "u1") as u1_r1:
            seen: list[str] = []
            u1_r1.session.liveliness().declare_subscriber(
                "epuck/*/alive/**", lambda s: seen.append(str(s.key_expr)), history=True)
            faults: list[Fault] = []
            u1_r1.subscribe_typed("fault", faults.append)
            assert _drive(u1_r1, on_r1, "epuck/r1/cmd/wheels", until=True, seconds=10.0), \
                "u1 could not drive its own robot r1"
            u1_r2 = Bus(u1_r1.session, "r2", source="u1", owns_session=False)
            drove = _drive(u1_r2, on_r2, "epuck/r2/cmd/wheels", until=False, seconds=1.5)
            for key in ("epuck/*/cmd/wheels", "epuck/**", "epuck/r2/cmd/**",
                        "epuck/r2/job/request", "epuck/r2/job/cancel"):
                u1_r1.session.put(key, b"{}")
            u1_r2.publish_fault("test", "u1 may publish r2's other keys")
            link_r1.publish_fault("test", "r1's link reaches u1")
            assert _wait(lambda: on_r2.count("epuck/r2/fault") == 1, 10.0), on_r2.keys
            assert _wait(lambda: any(f.detail == "r1's link reaches u1" for f in faults), 10.0)
            assert _wait(lambda: "epuck/r2/alive/link" in seen, 10.0), seen
            time.sleep(0.3)
            assert drove == 0, f"{drove} wheel commands of u1 reached r2"
            assert [k for k in on_r2.keys if "/cmd/" in k or "/job/" in k or "*" in k] == []
        with _session(clients["u2"], "r2", "u2") as u2:
            assert _drive(u2, on_r2, "epuck/r2/cmd/wheels", until=True, seconds=10.0), \
                "u2 could not drive r2: the checks above prove nothing"


def test_user_names_drive_only_their_robots(tmp_path: Path) -> None:
    """user/password hub on loopback tcp with ``access_control(DRIVERS)``."""
    port = free_tcp_port()
    dictionary = tmp_path / "dictionary.txt"
    dictionary.write_text("u1:pw-one\nu2:pw-two\nlink:pw-link\n")
    dictionary.chmod(0o600)
    hub = _write(tmp_path / "hub.json5", _tcp_doc("peer", port, listen=True,
                                                  auth={"dictionary_file": str(dictionary)}))
    clients = {u: _write(tmp_path / f"{u}.json5", _tcp_doc(
        "client", port, listen=False, auth={"user": u, "password": pw}))
        for u, pw in (("u1", "pw-one"), ("u2", "pw-two"))}
    link = _write(tmp_path / "link.json5", _tcp_doc("client", port, listen=False,
                                                    auth={"user": "link", "password": "pw-link"}))
    _check_enforcement(hub, acl.access_control(DRIVERS), clients, link)


@needs_openssl
def test_certificate_common_names_drive_only_their_robots(tmp_path: Path) -> None:
    """Mutual-TLS hub of the examples with ``access_control(DRIVERS,
    subject="cert_common_names")``: the clients show certificates of common names u1, u2."""
    (tmp_path / "tls").mkdir()
    certs = make_test_certs(tmp_path / "tls", nodes=("hub", "link", "u1", "u2"))
    port = free_tcp_port()
    hub = example("multihost-tls-hub.json5", tmp_path, port, certs)
    link = example("multihost-tls-link.json5", tmp_path, port, certs)
    clients = {}
    for user in ("u1", "u2"):
        (tmp_path / user).mkdir()
        clients[user] = example("multihost-tls-link.json5", tmp_path / user, port, certs,
                                edit=lambda t, u=user: t.replace("/link.pem", f"/{u}.pem")
                                .replace("/link.key", f"/{u}.key"))
    _check_enforcement(hub, acl.access_control(DRIVERS, subject="cert_common_names"), clients,
                       link)


@pytest.mark.timeout(150)
def test_a_real_link_node_of_r2_never_moves_for_u1(tracker: ProcessTracker, pty_sim: Any,
                                                   tmp_path: Path) -> None:
    """``epuck-hil link --robot r2`` (under its watchdog) on a pty simulator, joined to the ACL
    hub as user ``link``: u1 holds a learner token for r2 and sends it wheel commands for 2 s;
    the robot's own events show no motion; then u2 does the same and the robot moves."""
    port = free_tcp_port()
    dictionary = tmp_path / "dictionary.txt"
    dictionary.write_text("u1:pw-one\nu2:pw-two\nlink:pw-link\n")
    dictionary.chmod(0o600)
    hub = _write(tmp_path / "hub.json5", _tcp_doc("peer", port, listen=True,
                                                  auth={"dictionary_file": str(dictionary)}))
    link_cfg = _write(tmp_path / "link.json5", _tcp_doc(
        "client", port, listen=False, auth={"user": "link", "password": "pw-link"}))
    clients = {u: _write(tmp_path / f"{u}.json5", _tcp_doc(
        "client", port, listen=False, auth={"user": u, "password": pw}))
        for u, pw in (("u1", "pw-one"), ("u2", "pw-two"))}
    sim = pty_sim()
    with _session(hub, "r2", "hub", acl.access_control(DRIVERS)) as hub_bus:
        statuses: list[str] = []
        hub_bus.subscribe("link/status", lambda _k, d: statuses.append(json.loads(d)["state"]))
        link = tracker.start(epuck_hil_argv("link", "--zenoh-config", str(link_cfg), "--port",
                                            sim.path, "--robot", "r2"))
        link.start_readers()
        assert _wait(lambda: "connected" in statuses or link.popen.poll() is not None, 60.0), \
            link.stderr
        with _session(clients["u1"], "r2", "u1") as u1:
            u1.declare_liveliness("learner")  # tokens are not drive keys: allowed
            time.sleep(0.5)
            for seq in range(40):
                u1.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=seq,
                                                      left=600.0, right=600.0))
                time.sleep(0.05)
        time.sleep(1.0)
        before = read_events(sim.events)
        with _session(clients["u2"], "r2", "u2") as u2:
            u2.declare_liveliness("learner")
            time.sleep(0.5)

            def moved() -> bool:
                u2.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=0, left=600.0,
                                                      right=600.0))
                return any(e.get("kind") == "speeds" and any(e["detail"]["actual"])
                           for e in read_events(sim.events))

            assert _wait(moved, 20.0), "u2 could not drive r2: the check below proves nothing"
        link.popen.terminate()
        assert link.wait(30.0) in (0, 130), link.stderr
    moving = [e for e in before if e.get("kind") == "speeds" and any(e["detail"]["actual"])]
    assert not moving, f"r2 moved for u1: {moving[:3]}"
    assert "Traceback" not in link.stderr, link.stderr
