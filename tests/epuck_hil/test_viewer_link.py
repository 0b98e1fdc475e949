"""The hub's watcher link for the viewer: a listener of the other protocol on which the
control-rate keys leave the hub downsampled, while every node's link gets every message."""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from epuck_hil import bus as B
from epuck_hil import messages as m
from epuck_hil.viz.viewer import DOWNSAMPLED_HZ, RELAYED_KEYS, viewer_argv, watcher_link

pytestmark = pytest.mark.timeout(60)

ROBOT = "r1"


def _read(config: object, key: str) -> object:
    return json.loads(config.get_json(key))  # type: ignore[attr-defined]


def test_the_downsampled_keys_are_relayed_keys_of_the_catalogue() -> None:
    """Only keys the scene is not drawn from are thinned, and only known ones."""
    assert set(DOWNSAMPLED_HZ) <= set(RELAYED_KEYS)
    assert "exec/pose" not in DOWNSAMPLED_HZ
    assert all(0 < hz <= 30 for hz in DOWNSAMPLED_HZ.values())


def test_a_watcher_link_takes_the_other_protocol_loopback_only(
        monkeypatch: pytest.MonkeyPatch) -> None:
    runtime = Path(tempfile.mkdtemp(prefix="ehw", dir="/tmp"))  # short: a socket path's limit
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    tcp_hub = B.Endpoint.tcp()
    link = watcher_link(tcp_hub.locator)
    assert link.locator.startswith(f"{B.UNIX}/{runtime / 'epuck-hil'}/")
    config = tcp_hub.listen_config(None, link)
    assert _read(config, "listen/endpoints") == [tcp_hub.locator, link.locator]
    assert _read(config, "transport/link/protocols") == sorted([B.TCP, B.UNIX])
    (item,) = _read(config, "downsampling")  # type: ignore[misc]
    assert item["link_protocols"] == [B.UNIX] and item["flows"] == ["egress"]
    assert {r["key_expr"] for r in item["rules"]} == {f"epuck/*/{k}" for k in DOWNSAMPLED_HZ}
    unix_hub = B.Endpoint.unix(B.unix_socket_path(runtime))
    assert watcher_link(unix_hub.locator).locator.startswith("tcp/127.0.0.1:")
    assert viewer_argv(tcp_hub.locator, ROBOT, via=link.locator)[-2:] == ["--via", link.locator]
    shutil.rmtree(runtime)


def test_a_watcher_link_on_a_node_protocol_is_refused() -> None:
    """The node links are never downsampled: a watcher of the hub's own protocol is refused,
    and so is a config whose downsampling is not a watcher link's egress."""
    hub = B.Endpoint.tcp()
    same = B.WatcherLink(B.Endpoint.tcp().locator, (("cmd/wheels", 10.0),))
    with pytest.raises(B.BusConfigError, match="protocol of its own"):
        hub.listen_config(None, same)
    with pytest.raises(B.BusConfigError, match="loopback"):
        hub.listen_config(None, B.WatcherLink("tcp/0.0.0.0:7447", (("cmd/wheels", 10.0),)))
    config = B.loopback_config(listen_port=B.free_tcp_port(), unix_socket=None)
    config.insert_json5("downsampling", json.dumps([{
        "flows": ["ingress", "egress"], "link_protocols": ["tcp"], "messages": ["put"],
        "rules": [{"key_expr": "epuck/*/cmd/wheels", "freq": 1.0}]}]))
    with pytest.raises(B.BusConfigError, match="downsampling"):
        B.check_loopback(config)


def test_the_watcher_gets_the_control_rate_keys_thinned_the_node_gets_all(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Through an authenticated hub: a node client on tcp receives every wheel command and
    status; a client on the watcher link (the hub's credentials) every status but at most the
    rule's rate of wheel commands, counted against the time they took to arrive."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    hub = B.Endpoint.tcp()
    creds = B.Credentials.create(hub.locator)
    with tempfile.TemporaryDirectory(prefix="ehw", dir="/tmp") as d:
        rate = 0.5  # one per 2 s: the puts below take far less on any machine
        link = B.WatcherLink(B.watcher_locator(hub.locator, d), (("cmd/wheels", rate),))
        n = 20
        got: dict[str, Counter[str]] = {"node": Counter(), "watcher": Counter()}
        last = {"t": 0.0}
        lock = threading.Lock()

        def counter(name: str):  # type: ignore[no-untyped-def]
            def on(key: str, _data: bytes) -> None:
                with lock:
                    got[name][key.rsplit("/", 2)[-2] + "/" + key.rsplit("/", 1)[-1]] += 1
                    last["t"] = time.monotonic()
            return on

        try:
            with B.Bus.open(hub.listen_config(creds, link), ROBOT, source="hub") as hub_bus, \
                    B.Bus.open(hub.client_config(), ROBOT, source="node") as node, \
                    B.Bus.open(B.Endpoint(link.locator).client_config(hub=hub.locator), ROBOT,
                               source="watcher") as watcher:
                for bus, name in ((node, "node"), (watcher, "watcher")):
                    bus.subscribe("cmd/wheels", counter(name))
                    bus.subscribe("link/status", counter(name))
                time.sleep(0.5)
                publisher = hub_bus.publisher("cmd/wheels")
                assert B.wait_for_subscriber(publisher)
                start = time.monotonic()
                for i in range(n):
                    hub_bus.publish("cmd/wheels", m.WheelCommand(t_ns=time.time_ns(), seq=i,
                                                                 left=1.0, right=1.0))
                    hub_bus.publish_raw("link/status", b"{}")  # raw subscribers: no decoding
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline:
                    with lock:
                        if got["node"]["cmd/wheels"] == n and got["watcher"]["link/status"] == n:
                            break
                    time.sleep(0.02)
                with lock:
                    span = last["t"] - start
                    counts = {k: dict(v) for k, v in got.items()}
        finally:
            creds.remove()
    assert counts["node"] == {"cmd/wheels": n, "link/status": n}
    assert counts["watcher"]["link/status"] == n
    assert 1 <= counts["watcher"]["cmd/wheels"] <= 1 + span * rate + 1 < n
