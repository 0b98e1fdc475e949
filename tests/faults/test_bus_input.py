"""Bad input on the bus: malformed JSON, wrong schema, wrong types, out-of-range wheel speeds,
unknown job fields, foreign keys.

The link node runs in-process (``LinkNode`` against ``epucksim://`` with instant wire options) on
a loopback hub; a test client publishes the bad payloads. The learner side is tested on a real
``epuck-hil run --serve``. In every case the payload is counted, a ``fault`` is published and the
node keeps running.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from epuck_hil import messages
from epuck_hil.bus import Bus, Endpoint, free_tcp_port, wait_for_subscriber
from epuck_hil.jobs import job_id_of
from epuck_hil.messages import Fault, JobRequest, WheelCommand
from epuck_hil.nodes.link import LinkNode, LinkNodeConfig
from firmware_protocol.codec import decode_drive_command
from firmware_protocol.link import EpuckLink, Transaction
from tests.faults.conftest import Hub, wait_until
from tests.helpers.daemon import ProcessTracker, epuck_hil_argv, node_pids, read_session

pytestmark = pytest.mark.timeout(90)

INSTANT_SIM = "epucksim://?baud=0&latency_ms=0&jitter_ms=0"

BAD_WHEEL_PAYLOADS: dict[str, bytes] = {
    "not-json": b"{left: 100, right: 100",
    "not-utf8": b"\xff\xfe\x00\x01",
    "empty": b"",
    "json-array": b"[100, 100]",
    "json-string": b'"D,1000,1000"',
    "missing-field": b'{"t_ns": 1, "seq": 0, "left": 100}',
    "unknown-field": b'{"t_ns": 1, "seq": 0, "left": 100, "right": 100, "exec": "R"}',
    "text-speed": b'{"t_ns": 1, "seq": 0, "left": "fast", "right": 100}',
    "bool-speed": b'{"t_ns": 1, "seq": 0, "left": true, "right": 100}',
    "null-speed": b'{"t_ns": 1, "seq": 0, "left": null, "right": 100}',
    "nan-speed": b'{"t_ns": 1, "seq": 0, "left": NaN, "right": 100}',
    "inf-speed": b'{"t_ns": 1, "seq": 0, "left": 1e999, "right": 100}',
    "negative-seq": b'{"t_ns": 1, "seq": -1, "left": 100, "right": 100}',
    "float-seq": b'{"t_ns": 1, "seq": 0.5, "left": 100, "right": 100}',
    "deep-nesting": b"[" * 100_000 + b"]" * 100_000,
}
"""Payloads on ``cmd/wheels`` that must be refused (counted as malformed, a fault each)."""

ALLOWED_COMMANDS = {"handshake", "resync", "V", "S", "D", "Q", "-Q", "-D-Q"}
"""What the link node ever sends to the robot."""


@dataclass
class RunningLink:
    """An in-process link node on the hub, with every transaction it made."""

    node: LinkNode
    thread: threading.Thread
    transactions: list[Transaction] = field(default_factory=list)
    faults: list[Fault] = field(default_factory=list)
    result: list[int] = field(default_factory=list)

    def sent(self, letter: str) -> list[bytes]:
        """The bytes of every transaction of ``letter`` sent so far (``"D"``: every transaction
        that set wheel speeds, ASCII ``D`` or the binary ``−D −Q`` packet, as ``D,l,r\\r``)."""
        if letter == "D":
            drives = (decode_drive_command(t.tx) for t in list(self.transactions))
            return [f"D,{d[0]},{d[1]}\r".encode() for d in drives if d is not None]
        return [t.tx for t in list(self.transactions) if t.command == letter]

    def wait_for_d(self, tx: bytes, timeout: float = 5.0) -> bool:
        """Wait until the link set exactly the speeds of ``tx`` (a ``D,l,r\\r`` command)."""
        return wait_until(lambda: tx in self.sent("D"), timeout)


@pytest.fixture
def link(hub: Hub) -> Iterator[tuple[RunningLink, Bus]]:
    """A link node (robot ``epuck``) on ``epucksim://`` and a test client on the same hub that
    holds the learner's liveliness token (so commands are obeyed)."""
    running: RunningLink | None = None

    def factory(url: str, **kwargs: Any) -> EpuckLink:
        forward = kwargs.pop("on_transaction")

        def record(tx: Transaction) -> None:
            assert running is not None
            running.transactions.append(tx)
            forward(tx)

        return EpuckLink(url, on_transaction=record, **kwargs)

    client = hub.client(source="test")
    client.declare_liveliness("learner")
    node_bus = hub.client(source="link")
    config = LinkNodeConfig(port=INSTANT_SIM, rate_hz=50.0, command_timeout_s=30.0)
    node = LinkNode(config, node_bus, link_factory=factory)
    running = RunningLink(node, threading.Thread())
    client.subscribe_typed("fault", running.faults.append)
    running.thread = threading.Thread(target=lambda: running.result.append(node.run()),
                                      name="link-node", daemon=True)
    running.thread.start()
    assert wait_until(lambda: running.sent("Q") and node._learner_alive, 10.0), \
        "link node did not come up"
    try:
        yield running, client
    finally:
        node.stop_event.set()
        running.thread.join(10.0)
        assert not running.thread.is_alive(), "link node did not stop"


def _wheels(left: float, right: float, seq: int = 0) -> WheelCommand:
    return WheelCommand(t_ns=time.time_ns(), seq=seq, left=left, right=right)


def test_malformed_wheel_commands_are_counted_faulted_and_survived(
        link: tuple[RunningLink, Bus]) -> None:
    """Every bad payload on ``cmd/wheels`` is counted in ``malformed``, published as a
    ``malformed_message`` fault from the link, never reaches the wheels; the node keeps going."""
    running, client = link
    pub = client.publisher("cmd/wheels")
    for data in BAD_WHEEL_PAYLOADS.values():
        pub.put(data)
    n = len(BAD_WHEEL_PAYLOADS)
    assert wait_until(lambda: running.node.bus.malformed >= n, 10.0), running.node.bus.malformed
    assert wait_until(lambda: sum(f.kind == "malformed_message" for f in running.faults) >= n,
                      5.0), running.faults
    assert running.node.bus.malformed == n
    assert {f.source for f in running.faults if f.kind == "malformed_message"} == {"link"}
    details = " ".join(f.detail for f in running.faults)
    assert "WheelCommand.left" in details and "unknown field" in details
    assert running.node.stats["received_commands"] == 0
    assert not [tx for tx in running.sent("D")], "a refused payload moved the wheels"
    # still alive and obeying
    client.publish("cmd/wheels", _wheels(120, -80))
    assert running.wait_for_d(b"D,120,-80\r"), running.sent("D")
    assert running.thread.is_alive()


@pytest.mark.parametrize(("left", "right", "sent"), [
    (5000.0, -5000.0, b"D,1000,-1000\r"),
    (1e12, 3.0, b"D,1000,3\r"),
    (-1001.0, 1000.4, b"D,-1000,1000\r"),
])
def test_out_of_range_wheel_speeds_are_clamped_and_counted(
        link: tuple[RunningLink, Bus], left: float, right: float, sent: bytes) -> None:
    """Speeds beyond the e-puck1's ±1000 steps/s are clamped (never sent as asked) and counted
    in ``clamped_commands``."""
    running, client = link
    client.publish("cmd/wheels", _wheels(left, right))
    assert running.wait_for_d(sent), running.sent("D")
    assert running.node.stats["clamped_commands"] >= 1
    for tx in running.sent("D"):
        _, a, b = tx.rstrip(b"\r").split(b",")
        assert abs(int(a)) <= 1000 and abs(int(b)) <= 1000, tx


def test_max_speed_clamps_below_the_dialect_limit(hub: Hub) -> None:
    """``--max-speed 300``: a command of 900 steps/s is sent as 300."""
    client = hub.client()
    client.declare_liveliness("learner")
    seen: list[Transaction] = []

    def factory(url: str, **kwargs: Any) -> EpuckLink:
        forward = kwargs.pop("on_transaction")
        return EpuckLink(url, on_transaction=lambda tx: (seen.append(tx), forward(tx)), **kwargs)

    node = LinkNode(LinkNodeConfig(port=INSTANT_SIM, rate_hz=50.0, command_timeout_s=30.0,
                                   max_speed=300), hub.client(source="link"),
                    link_factory=factory)
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: node._learner_alive and any(t.command == "Q" for t in seen), 10)
        client.publish("cmd/wheels", _wheels(900, -900))
        assert wait_until(lambda: any(decode_drive_command(t.tx) == (300, -300)
                                      for t in list(seen)), 5.0), [t.tx for t in seen]
    finally:
        node.stop_event.set()
        thread.join(10.0)
    assert node.sim_truth is not None and node.sim_truth["actual_speeds"] == [0.0, 0.0]


def test_other_robots_commands_and_other_keys_are_never_executed(
        link: tuple[RunningLink, Bus], hub: Hub) -> None:
    """Only ``epuck/epuck/cmd/wheels`` moves robot ``epuck``: a command for ``epuck/other``, raw
    firmware commands on made-up keys, job requests and link messages published by a stranger do
    not reach the robot; the link only ever sends its own handshake, S, D and Q."""
    running, client = link
    other = Bus(client.session, "other", source="stranger", owns_session=False)
    other.publish("cmd/wheels", _wheels(777, 777))
    for suffix in ("cmd/raw", "cmd/serial", "cmd/wheels/extra", "link/command", "exec"):
        client.publish_raw(suffix, b"R\r")
        client.publish_raw(suffix, b"L,8,1\r")
        client.publish_raw(suffix, json.dumps({"command": "P,0,0"}).encode())
    client.publish_raw("link/wire", json.dumps({"t_ns": 1, "tx": "R\\r", "rx": "", "rtt_ms": 0,
                                                "retries": 0, "ok": True}).encode())
    client.publish_raw("link/status", b'{"connected": false}')
    # a marker command on our own key, after all of the above
    client.publish("cmd/wheels", _wheels(11, 22))
    assert running.wait_for_d(b"D,11,22\r"), running.sent("D")
    time.sleep(0.3)
    assert b"D,777,777\r" not in running.sent("D")
    commands = {t.command for t in list(running.transactions)}
    assert commands <= ALLOWED_COMMANDS, commands
    assert running.node.stats["received_commands"] == 1
    assert running.node.bus.malformed == 0  # other keys are not even subscribed


# ---------------------------------------------------------------------- serve-mode learner


@dataclass
class Serving:
    """A running ``epuck-hil run --serve`` and its hub endpoint."""

    proc: Any
    locator: str
    log_dir: Path


@pytest.fixture
def serving(tracker: ProcessTracker, tmp_path: Path) -> Iterator[Serving]:
    """``epuck-hil run --serve --listen tcp/127.0.0.1:<free>`` with both nodes up."""
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    log_dir = tmp_path / "logs"
    proc = tracker.start(epuck_hil_argv("run", "--serve", "--listen", locator, "--log-dir",
                                        str(log_dir), "--port", INSTANT_SIM))
    proc.start_readers()
    assert wait_until(lambda: "serving jobs" in proc.stderr or proc.popen.poll() is not None,
                      40.0), proc.stderr
    assert proc.popen.poll() is None, proc.stderr
    assert wait_until(lambda: len(node_pids(proc.pid)) == 2, 20.0)
    tracker.track_children(proc.pid)
    yield Serving(proc, locator, log_dir)


def _job(**changes: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {"job": "bad", "demonstrations": [{"name": "sine"}], "arena": None,
                           "parameters": {"generations": 1, "population": 10, "selected": 5},
                           "scale": 0.05, "seed": 0, "mode": "improved"}
    doc.update(changes)
    return doc


BAD_JOB_PAYLOADS: dict[str, bytes] = {
    "not-json": b"{job: 1",
    "wrong-schema": json.dumps({"t_ns": 1, "seq": 0, "left": 1, "right": 1}).encode(),
    "unknown-field": json.dumps(_job(shell="rm -rf /")).encode(),
    "wrong-type": json.dumps(_job(scale="big")).encode(),
    "zero-scale": json.dumps(_job(scale=0)).encode(),
    "bad-mode": json.dumps(_job(mode="turbo")).encode(),
    "no-demos": json.dumps(_job(demonstrations=[])).encode(),
    "nan-point": json.dumps(_job(demonstrations=[{"points": [[0, 0], [float("nan"), 1]]}])
                            ).encode(),
}
"""Payloads on ``job/request`` that never become a job (malformed: counted, faulted)."""

NAMED_BAD_PAYLOADS: dict[str, bytes] = {
    "negative-seed": json.dumps(_job(job="n1", seed=-1)).encode(),
    "nan-scale": json.dumps(_job(job="n2", scale=float("nan"))).encode(),
}
"""Malformed requests that still name a job id: that job fails at once with the reason."""

BAD_JOBS: dict[str, JobRequest] = {
    "unknown-parameter": messages.from_dict("job/request", _job(
        job="p1", parameters={"generations": 1, "population": 10, "selected": 5, "warp": 9})),
    "one-point-demo": messages.from_dict("job/request", _job(
        job="p2", demonstrations=[{"points": [[0, 0]]}])),
    "unknown-builtin": messages.from_dict("job/request", _job(
        job="p3", demonstrations=[{"name": "figure-eight"}])),
    "huge-bounds": messages.from_dict("job/request", _job(
        job="p4", arena={"bounds": [[-1e308, 1e308], [-1e308, 1e308]]})),
    "huge-scale": messages.from_dict("job/request", _job(job="p5", scale=1e300)),
    "generations-1e7": messages.from_dict("job/request", _job(
        job="p6", parameters={"generations": 10**7, "population": 10, "selected": 5})),
}
"""Well-formed requests the learner must refuse as jobs (``bad_job`` fault, failed result)."""


@pytest.mark.timeout(150)
def test_serving_daemon_survives_bad_job_requests(serving: Serving) -> None:
    """Malformed job requests are counted by the learner node and faulted; well-formed but bad
    jobs fail with a ``bad_job`` fault and a ``failed`` exec/result; the daemon keeps serving
    (both nodes alive), and SIGINT still ends it with 130 and a finished log."""
    faults: list[Fault] = []
    results: list[Any] = []
    with Bus.open(Endpoint(serving.locator).client_config(), "epuck", source="stranger") as bus:
        bus.subscribe_typed("fault", faults.append)
        bus.subscribe_typed("exec/result", results.append)
        learner_up = threading.Event()
        bus.watch_liveliness("learner", lambda alive: alive and learner_up.set())
        assert learner_up.wait(20.0), "no learner liveliness on the hub"
        pub = bus.publisher("job/request")
        assert wait_for_subscriber(pub, 10.0)
        time.sleep(0.5)  # our own subscriptions reach the hub
        for data in BAD_JOB_PAYLOADS.values():
            pub.put(data)
        n = len(BAD_JOB_PAYLOADS)
        assert wait_until(lambda: sum(f.kind == "malformed_message" and f.source == "learner"
                                      for f in faults) >= n, 10.0), faults
        for data in NAMED_BAD_PAYLOADS.values():
            pub.put(data)
        for job in BAD_JOBS.values():
            bus.publish("job/request", job)
        # every malformed request that names a job id fails that job (the "bad" ones above too)
        named_bad = sum(job_id_of(d) is not None for d in BAD_JOB_PAYLOADS.values())
        expected = len(BAD_JOBS) + len(NAMED_BAD_PAYLOADS) + named_bad
        assert wait_until(lambda: len(results) >= expected, 30.0), (results, faults)
        bad_job = [f for f in faults if f.kind == "bad_job"]
        assert {r.job for r in results} == \
            {j.job for j in BAD_JOBS.values()} | {"n1", "n2", "bad"}
        assert {r.outcome for r in results} == {"failed"}
        assert all(r.fitness is None and r.final_error_m is None for r in results), results
        assert len(bad_job) == len(BAD_JOBS), faults
        text = " ".join(f.detail for f in bad_job)
        assert "warp" in text and "figure-eight" in text and "one point" in text
        reasons = {r.job: r.detail or "" for r in results}
        assert "seed" in reasons["n1"] and "below the minimum" in reasons["n1"], reasons
        assert "scale" in reasons["n2"], reasons
        assert "beyond" in reasons["p4"] and "scale" in reasons["p5"], reasons
        assert "generations: at most 10000" in reasons["p6"], reasons
        # a 43 MB request is refused by the hub's transport before it is reassembled; 5 MB
        # is dropped unread by every subscriber (an oversized_message fault)
        rss_before = _rss_kb(serving.proc.pid)
        pub.put(b" " * (43 * 1024 * 1024))
        pub.put(b" " * (5 * 1024 * 1024))
        assert wait_until(lambda: any(f.kind == "oversized_message" for f in faults), 20.0)
        assert _rss_kb(serving.proc.pid) - rss_before < 100_000, "the supervisor took it in"
        assert serving.proc.popen.poll() is None, serving.proc.stderr
        assert len(node_pids(serving.proc.pid)) == 2
    serving.proc.popen.send_signal(signal.SIGINT)
    assert serving.proc.wait(40.0) == 130, serving.proc.stderr
    log = read_session(serving.log_dir)  # one file per valid job request, chained
    learner = log.summary()["node_reports"]["learner"]
    named = len(NAMED_BAD_PAYLOADS)
    assert learner["malformed"] == len(BAD_JOB_PAYLOADS) + named, learner
    assert learner["outcomes"] == ["failed"] * len(BAD_JOBS), learner
    # the recorder kept the malformed payloads too (on a schema-less channel), nothing lost
    assert log.count(messages.key("epuck", "job/request")) == \
        len(BAD_JOB_PAYLOADS) + named + len(BAD_JOBS)


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def test_without_a_learner_stray_commands_are_not_obeyed(hub: Hub) -> None:
    """While no learner holds its liveliness token, wheel commands from anyone on the bus are
    received but not applied: the robot stays stopped."""
    stranger = hub.client(source="stranger")
    seen: list[Transaction] = []

    def factory(url: str, **kwargs: Any) -> EpuckLink:
        forward = kwargs.pop("on_transaction")
        return EpuckLink(url, on_transaction=lambda tx: (seen.append(tx), forward(tx)), **kwargs)

    node = LinkNode(LinkNodeConfig(port=INSTANT_SIM, rate_hz=50.0, command_timeout_s=30.0),
                    hub.client(source="link"), link_factory=factory)
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: any(t.command == "Q" for t in list(seen)), 10.0)
        for i in range(20):
            stranger.publish("cmd/wheels", _wheels(600, 600, seq=i))
            time.sleep(0.02)
        assert wait_until(lambda: node.stats["received_commands"] >= 20, 5.0)
        time.sleep(0.2)
    finally:
        node.stop_event.set()
        thread.join(10.0)
    assert not [t.tx for t in seen if decode_drive_command(t.tx) is not None]
    assert node.sim_truth is not None and node.sim_truth["actual_speeds"] == [0.0, 0.0]
