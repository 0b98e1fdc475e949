"""``epuck-hil status``: the board's rules on the in-memory bus (tokens, link state, rate, dialect,
faults, the job in progress, a restarted link) and the command against a serving daemon."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from epuck_hil.bus import free_tcp_port
from epuck_hil.jobs import build_job
from epuck_hil.memory_bus import MemoryBus, MemoryNetwork, MemoryNetworkBus
from epuck_hil.messages import (
    Encoders,
    ExecResult,
    Fault,
    Generation,
    Heartbeat,
    LinkStatus,
    Pose,
)
from epuck_hil.status import StatusBoard, format_table
from tests.epuck_hil.test_record import serve_daemon
from tests.faults.conftest import run_cli, wait_until
from tests.helpers.daemon import ProcessTracker

S = 1_000_000_000


@pytest.fixture
def network() -> Iterator[MemoryNetwork]:
    """A fresh in-memory network."""
    net = MemoryNetwork()
    yield net
    net.stop()


def _status(state: str, dialect: str = "epuck2") -> LinkStatus:
    return LinkStatus(connected=state == "connected", port="/dev/rfcomm0", dialect=dialect,
                      firmware="asercom2", retries=0, timeouts=0, reconnects=0, resyncs=0,
                      transactions=3, state=state, t_ns=1)


def _board(network: MemoryNetwork) -> StatusBoard:
    board = StatusBoard()
    board.attach(MemoryNetworkBus(network))
    return board


def test_rows_from_tokens_status_encoders_and_faults(network: MemoryNetwork) -> None:
    """Robot a: link up at 20 Hz (encoder stamps 50 ms apart), epuck2, one fault; robot b:
    only a learner token: link down, nothing known; rows sorted by name."""
    board = _board(network)
    a, b = MemoryBus(network, "a"), MemoryBus(network, "b")
    b.declare_liveliness("learner")
    a.declare_liveliness("link")
    a.publish("link/status", _status("connected"))
    for i in range(11):
        a.publish("link/encoders", Encoders(t_ns=i * S // 20, seq=i, left=i, right=i,
                                            raw_left=i, raw_right=i))
    a.publish("fault", Fault(source="link", kind="timeout", detail="no reply", t_ns=1))
    assert network.settle()
    rows = board.rows()
    assert [r.robot for r in rows] == ["a", "b"]
    ra, rb = rows
    assert ra.link_up and ra.link_state == "connected" and ra.rate_hz == 20.0
    assert ra.dialect == "epuck2" and ra.port == "/dev/rfcomm0" and ra.nodes == ["link"]
    assert ra.faults == 1 and ra.last_fault == "link: timeout: no reply"
    assert ra.job is None
    assert not rb.link_up and rb.rate_hz is None and rb.dialect is None
    assert rb.nodes == ["learner"] and rb.link_state is None
    table = format_table(rows).splitlines()
    assert table[0].split() == ["robot", "link", "rate", "Hz", "dialect", "faults", "job", "nodes"]
    assert table[1].split() == ["a", "up", "20.0", "epuck2", "1", "-", "link"]
    assert table[2].split() == ["b", "down", "-", "-", "0", "-", "learner"]


def test_rate_from_heartbeats_a_restart_and_a_lost_link(network: MemoryNetwork) -> None:
    """Without encoders the rate comes from the heartbeat's cycle counter (a restarted node's
    counter starting again is not a negative rate); the link is down once its state is not
    ``connected`` or its token is gone."""
    board = _board(network)
    a = MemoryBus(network, "a")
    token = a.declare_liveliness("link")
    for i in range(5):  # 20 cycles a second
        a.publish("link/heartbeat", Heartbeat(t_ns=i * S // 10, cycles=100 + 2 * i,
                                              state="connected"))
    for i in range(3):  # restarted: counting from 0 again
        a.publish("link/heartbeat", Heartbeat(t_ns=S + i * S // 10, cycles=i, state="connected"))
    assert network.settle()
    (row,) = board.rows()
    assert row.link_up and row.rate_hz == 10.0
    a.publish("link/heartbeat", Heartbeat(t_ns=2 * S, cycles=3, state="reconnecting"))
    assert network.settle()
    (row,) = board.rows()
    assert not row.link_up and row.link_state == "reconnecting"
    assert "down (reconnecting)" in format_table(board.rows())
    token.undeclare()
    assert network.settle()
    (row,) = board.rows()
    assert not row.link_up and row.nodes == [] and row.link_state is None


def test_the_job_in_progress(network: MemoryNetwork) -> None:
    """A request is queued, a generation makes it learning, a pose with progress driving, its
    result ends it (a late generation of a finished job does not bring it back)."""
    board = _board(network)
    a = MemoryBus(network, "a")
    job = build_job(["sine"], None, mode="improved", seed=1, scale=0.05, parameters={})
    jid = job.request.job

    def state() -> tuple[str | None, str | None]:
        assert network.settle()
        (row,) = board.rows()
        return row.job, row.job_state

    a.publish("job/request", job.request)
    assert state() == (jid, "queued")
    gen = Generation(job=jid, generation=1, best=0.9, mean_selected=0.8, mean_population=0.5,
                     area_fraction=0.1, elapsed_ms=3.0)
    a.publish("learner/generation", gen)
    assert state() == (jid, "learning")
    a.publish("exec/pose", Pose(t_ns=1, x=0.0, y=0.0, theta=0.0, progress=0.5))
    assert state() == (jid, "driving")
    a.publish("exec/result", ExecResult(job=jid, executed_path=[], fitness=0.9,
                                        final_error_m=0.01, duration_s=3.0, outcome="reached"))
    assert state() == (None, None)
    a.publish("learner/generation", gen)
    assert state() == (None, None)


def test_malformed_and_foreign_messages_are_ignored(network: MemoryNetwork) -> None:
    """A payload that is not the key's message and a key outside the catalogue change nothing
    but make the robot known."""
    board = _board(network)
    a = MemoryBus(network, "a")
    a.publish_raw("link/status", b'{"connected": "yes"}')
    a.publish_raw("custom/thing", b"{}")
    assert network.settle()
    (row,) = board.rows()
    assert row.robot == "a" and row.dialect is None and not row.link_up


@pytest.mark.timeout(180)
@pytest.mark.xdist_group("daemon")
def test_status_of_a_serving_daemon(tracker: ProcessTracker, tmp_path: Path) -> None:
    """Against ``run --serve``: one row, robot ``epuck``, link up, its dialect, a rate, both
    nodes; the text table has the same row; exit 0. Nothing listening: exit 3."""
    proc, locator = serve_daemon(tracker, tmp_path)
    assert wait_until(lambda: "link: connected" in proc.stderr, 30.0), proc.stderr
    result = run_cli("status", "--connect", locator, "--json", timeout=60)
    assert result.code == 0, result.stderr
    (row,) = json.loads(result.stdout)
    assert row["robot"] == "epuck" and row["link_up"] is True, row
    assert row["dialect"] == "epuck1" and row["nodes"] == ["learner", "link"]
    assert row["rate_hz"] is not None and row["rate_hz"] > 0 and row["job"] is None
    text = run_cli("status", "--connect", locator, timeout=60)
    assert text.code == 0 and text.stdout.splitlines()[1].split()[:2] == ["epuck", "up"]
    proc.popen.terminate()
    proc.wait(60.0)
    gone = run_cli("status", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", timeout=60)
    assert gone.code == 3 and len(gone.stderr_lines) == 1, gone.stderr
