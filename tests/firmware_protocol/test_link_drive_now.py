"""drive_now: new speeds on the wire at once, while a request waits for its reply.

A port on the simulator and a fake clock; ``drive_now`` is called from inside the port's read
(where the link node's bus thread would call it while the control cycle waits for its reply).
"""

from __future__ import annotations

from collections.abc import Callable

import pytest

from firmware_protocol import codec
from firmware_protocol.link import EpuckLink, Transaction
from firmware_protocol.simulator import SimOptions, SimulatedEpuck
from tests.firmware_protocol.test_link_cut_packets import SimPort
from tests.helpers.clock import FakeClock


class HookPort(SimPort):
    """A :class:`SimPort` that runs ``during_read`` once, at the next read."""

    during_read: Callable[[], None] | None = None
    drop_next_reply = False

    def read(self, size: int = 1) -> bytes:
        hook, self.during_read = self.during_read, None
        if hook is not None:
            hook()
        data = super().read(size)
        if self.drop_next_reply and data:
            self.drop_next_reply = False
            self.buffer.clear()
            self.sim.read()  # (what else is on its way of this reply)
            return b""
        return data


def _link(dialect: str, records: list[Transaction]) -> tuple[EpuckLink, SimulatedEpuck, HookPort]:
    clock = FakeClock(50.0)
    sim = SimulatedEpuck(dialect, clock=clock, seed=3,
                         options=SimOptions(latency_ms=10.0, jitter_ms=0.0))
    ports: list[HookPort] = []

    def factory(url: str, timeout: float) -> HookPort:
        ports.append(HookPort(sim, clock, timeout))
        return ports[-1]

    link = EpuckLink("hook://robot", timeout=0.2, drain_s=0.05, resync_drain_s=0.02,
                     port_factory=factory, clock=clock, sleep=clock.sleep,
                     wall_clock_ns=clock.ns, on_transaction=records.append, power_save="off")
    link.open()
    return link, sim, ports[-1]


@pytest.mark.parametrize("dialect", ["epuck1", "epuck2"])
def test_speeds_go_out_during_a_cycle_and_readings_stay_true(dialect: str) -> None:
    records: list[Transaction] = []
    link, sim, port = _link(dialect, records)
    link.drive_and_read(300, 300)
    sent: list[bool] = []
    for i in range(1, 31):
        speeds = (300 + 10 * i, 300 - 5 * i)
        port.during_read = lambda s=speeds: sent.append(link.drive_now(*s))  # type: ignore[misc]
        reading = link.drive_and_read(300, 300)  # the cycle's own (older) speeds go first
        assert sim.step_counters[0] - 20 <= reading.raw_left <= sim.step_counters[0]  # (20 ms)
        assert sim.clamped_speeds == speeds and link.last_commanded == speeds
    port.during_read = lambda: sent.append(link.drive_now(700, 100))
    link.read_steps()
    assert sim.clamped_speeds == (700, 100) and link.last_commanded == (700, 100)
    assert all(sent) and len(sent) == 31
    drives = [r.tx for r in records if r.command == "drive"]
    assert drives[-1] == codec.encode_binary_set_speed(700, 100)
    assert link.stats.rejected_replies == link.stats.retries == 0
    link.stop()
    assert sim.actual_speeds == (0.0, 0.0)


def test_a_retry_after_drive_now_keeps_the_newer_speeds() -> None:
    """The reply of the cycle in flight is lost: its retry reads the counters without sending
    its own, older, speeds again."""
    records: list[Transaction] = []
    link, sim, port = _link("epuck1", records)
    link.drive_and_read(300, 300)
    link.drive_and_read(300, 300)

    def newer() -> None:
        assert link.drive_now(500, 200)
        port.drop_next_reply = True

    port.during_read = newer
    link.drive_and_read(400, 400)
    assert sim.clamped_speeds == (500, 200) and link.last_commanded == (500, 200)
    assert link.stats.timeouts == 1
    assert [r.command for r in records if r.command in ("-D-Q", "-Q")][-1] == "-Q"
    link.drive_and_read(500, 200)
    assert link.stats.rejected_replies == 0
    link.stop()


def test_not_sent_to_a_standing_robot_nor_during_a_stop_nor_after_a_resync() -> None:
    records: list[Transaction] = []
    link, sim, port = _link("epuck2", records)
    assert not link.drive_now(300, 300)  # standing: the control cycle starts it
    link.drive_and_read(300, 300)
    sent: list[bool] = []
    port.during_read = lambda: sent.append(link.drive_now(500, 500))
    link.stop()
    assert sent == [False] and sim.actual_speeds == (0.0, 0.0)
    link.drive_and_read(300, 300)
    assert not link.drive_now(300, 300)  # nothing new
    assert not link.drive_now(0, 300)  # a wheel stopped: through the cycle
    link._resync(0.01)  # (binary is unsafe after a bare CR)
    assert not link.drive_now(500, 500) and sim.clamped_speeds == (300, 300)
    link.read_steps()  # an ASCII reply: the parser is idle again
    assert link.drive_now(500, 500)
    assert not link.drive_now(520, 520)  # a flood: one packet per drive_interval_s at most
    link.read_steps()
    assert sim.clamped_speeds == (500, 500)
    link.stop()
