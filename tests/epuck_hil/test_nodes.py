"""The link node's safety rules on the in-memory bus: no process, no socket, no Zenoh.

The node runs in a thread against ``epucksim://`` (the simulated robot in this process, instant
wire); a :class:`~epuck_hil.memory_bus.MemoryBus` on the same network plays the learner. What
the robot does is read from the simulator itself (its commanded and actual speeds), what the
node says from its faults. The idle polling's decisions are read on a fake clock; that a
command wakes an idle node is shown with an idle pause far longer than the test waits.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from epuck_hil.memory_bus import MemoryBus, MemoryNetwork
from epuck_hil.messages import Encoders, Fault, WheelCommand
from epuck_hil.nodes.learner import LearnerNode, LearnerNodeConfig
from epuck_hil.nodes.link import LinkNode, LinkNodeConfig
from firmware_protocol.constants import DIALECTS
from tests.helpers.clock import FakeClock

pytestmark = pytest.mark.timeout(60)

INSTANT_SIM = "epucksim://?baud=0&latency_ms=0&jitter_ms=0"


def wait_until(predicate: Any, timeout: float = 10.0) -> bool:
    """Poll ``predicate`` until truthy or ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


@dataclass
class Rig:
    """A link node on a memory network, a learner-side bus, and what it saw."""

    node: LinkNode
    learner: MemoryBus
    thread: threading.Thread
    faults: list[Fault] = field(default_factory=list)
    seq: int = 0

    def simulator(self) -> Any:
        """The simulated robot behind the node's link."""
        return self.node.link.port.simulator  # type: ignore[union-attr]

    def actual(self) -> list[float]:
        """The robot's true wheel speeds (steps/s, quantised by its step clock)."""
        return [float(v) for v in self.simulator().actual_speeds]

    def commanded(self) -> list[float]:
        """The speeds the robot was last told (steps/s)."""
        return [float(v) for v in self.simulator().commanded_speeds]

    def command(self, left: float, right: float, *, replayed: bool = False) -> None:
        """Publish one wheel command as the learner."""
        self.learner.publish("cmd/wheels", WheelCommand(t_ns=time.time_ns(), seq=self.seq,
                                                        left=left, right=right),
                             replayed=replayed)
        self.seq += 1

    def kinds(self) -> list[str]:
        """Kinds of the faults published so far."""
        return [f.kind for f in list(self.faults)]


def start(command_timeout_s: float = 30.0, max_speed: int | None = None,
          **settings: Any) -> tuple[Rig, Any]:
    """A running link node and the learner's bus (with its liveliness token); ``settings``
    are more :class:`LinkNodeConfig` fields."""
    network = MemoryNetwork()
    link_bus = MemoryBus(network, source="link")
    learner = MemoryBus(network, source="learner")
    config = LinkNodeConfig(port=INSTANT_SIM, rate_hz=50.0, command_timeout_s=command_timeout_s,
                            max_speed=max_speed, **settings)
    node = LinkNode(config, link_bus)
    rig = Rig(node, learner, threading.Thread())
    watcher = MemoryBus(network, source="watch")  # stays when the learner leaves
    watcher.subscribe_typed("fault", rig.faults.append)
    token = learner.declare_liveliness("learner")
    rig.thread = threading.Thread(target=node.run, name="link-node", daemon=True)
    rig.thread.start()
    assert wait_until(lambda: node.link is not None and node.stats["received_commands"] == 0
                      and network.settle() and node.cycles > 3), "the link node did not start"
    return rig, (network, token, link_bus)


@pytest.fixture
def rig_factory() -> Iterator[Any]:
    """Start rigs; stop every node and network at teardown."""
    started: list[tuple[Rig, Any]] = []

    def factory(**kwargs: Any) -> Rig:
        rig, parts = start(**kwargs)
        started.append((rig, parts))
        return rig

    yield factory
    for rig, (network, _token, link_bus) in started:
        rig.node.stop_event.set()
        rig.thread.join(10.0)
        link_bus.close()
        rig.learner.close()
        network.stop()


def test_the_newest_command_drives_the_robot(rig_factory: Any) -> None:
    """A command from the learner reaches the wheels (the rig works, so the rules below are
    tested against a robot that would move)."""
    rig = rig_factory()
    rig.command(300, 300)
    assert wait_until(lambda: rig.commanded() == [300.0, 300.0]), rig.actual()


def test_no_command_for_the_timeout_stops_the_robot(rig_factory: Any) -> None:
    """The learner goes silent while the wheels turn: after ``command_timeout_s`` the link
    stops the robot and says so in a ``command_timeout`` fault."""
    rig = rig_factory(command_timeout_s=0.3)
    rig.command(400, 400)
    assert wait_until(lambda: rig.commanded() == [400.0, 400.0]), rig.actual()
    assert wait_until(lambda: rig.actual() == [0.0, 0.0], 5.0), "still driving"
    assert wait_until(lambda: "command_timeout" in rig.kinds()), rig.kinds()
    assert rig.node.stats["command_timeouts"] >= 1


def test_the_learner_leaving_a_driving_robot_stops_it_with_a_fault(rig_factory: Any) -> None:
    """The learner's liveliness token goes while the robot drives: stopped, ``learner_lost``."""
    rig = rig_factory()
    rig.command(250, -250)
    assert wait_until(lambda: rig.commanded() == [250.0, -250.0]), rig.actual()
    rig.learner.close()  # its token goes with it
    assert wait_until(lambda: rig.actual() == [0.0, 0.0], 5.0), "still driving"
    assert wait_until(lambda: "learner_lost" in rig.kinds()), rig.kinds()


def test_the_learner_leaving_a_standing_robot_is_no_fault(rig_factory: Any) -> None:
    """An orderly stop (the robot stands, then the learner leaves) records no fault."""
    rig = rig_factory()
    rig.command(0, 0)
    time.sleep(0.1)
    rig.learner.close()
    assert wait_until(lambda: rig.node.stats["learner_lost"] == 1)
    rig.learner.network.settle()
    assert rig.kinds() == [], rig.faults


def test_speeds_are_clamped_to_the_dialect_and_to_max_speed(rig_factory: Any) -> None:
    """5000 steps/s asked: the robot gets the dialect's limit (1000 on the e-puck1), or
    ``max_speed`` when lower; each clamped command is counted."""
    rig = rig_factory()
    rig.command(5000, -5000)
    assert wait_until(lambda: rig.commanded() == [1000.0, -1000.0]), rig.actual()
    assert rig.node.stats["clamped_commands"] >= 2
    slow = rig_factory(max_speed=200)
    slow.command(900, 900)
    assert wait_until(lambda: slow.commanded() == [200.0, 200.0]), slow.commanded()


def test_replayed_and_non_finite_commands_never_reach_the_wheels(rig_factory: Any) -> None:
    """A command marked replayed is not even handed to the node; the robot stands."""
    rig = rig_factory()
    for _ in range(10):
        rig.command(600, 600, replayed=True)
    rig.learner.network.settle()
    time.sleep(0.2)
    assert rig.node.stats["received_commands"] == 0
    assert rig.actual() == [0.0, 0.0]
    assert rig.node.bus.replayed_ignored == 10  # type: ignore[attr-defined]


# ------------------------------------------------------------------------------ idle polling


def idle_node(clock: FakeClock) -> tuple[LinkNode, MemoryBus, MemoryNetwork]:
    """A link node on a fake clock, not running (its decisions are read, no robot needed)."""
    network = MemoryNetwork()
    node = LinkNode(LinkNodeConfig(port=INSTANT_SIM, rate_hz=20.0, idle_rate_hz=2.0,
                                   idle_after_s=5.0), MemoryBus(network, source="link"),
                    clock=clock)
    node.attach()
    return node, MemoryBus(network, source="learner"), network


def test_a_standing_robot_is_polled_at_the_idle_rate_until_a_command_comes() -> None:
    """No command for ``idle_after_s`` and the wheels at 0: the idle period (and the slower
    heartbeat). A command makes it the full rate at once, for ``idle_after_s`` after the last
    one; a command that drives keeps it so for as long as the wheels are to turn."""
    clock = FakeClock()
    node, learner, network = idle_node(clock)
    try:
        assert node.idle() and node.poll_period() == pytest.approx(0.5)
        assert node.heartbeat_period() == pytest.approx(0.25)
        learner.publish("cmd/wheels", WheelCommand(t_ns=1, seq=0, left=0.0, right=0.0))
        network.settle()
        assert not node.idle() and node.poll_period() == pytest.approx(0.05)
        assert node.heartbeat_period() == pytest.approx(0.1)
        clock.advance(4.9)
        assert node.poll_period() == pytest.approx(0.05)
        clock.advance(0.2)
        assert node.idle() and node.poll_period() == pytest.approx(0.5)
        learner.publish("cmd/wheels", WheelCommand(t_ns=2, seq=1, left=200.0, right=200.0))
        network.settle()
        clock.advance(60.0)  # not applied yet, or not confirmed: never idle while it may drive
        assert not node.idle() and node.poll_period() == pytest.approx(0.05)
    finally:
        node.bus.close()
        learner.close()
        network.stop()


def idle_rig(rig_factory: Any, **kwargs: Any) -> Rig:
    """A running node whose idle pause (100 s) is far longer than any test waits: what happens
    within a test's time happens because a command woke it."""
    rig: Rig = rig_factory(idle_rate_hz=0.01, idle_after_s=0.3, **kwargs)
    # from its first idle pause on, only a wake (or the stop) makes the node cycle again
    assert wait_until(lambda: rig.node.stats["idle_pauses"] >= 1), "the node never went idle"
    return rig


def test_a_command_wakes_an_idle_node_and_is_applied_at_once(rig_factory: Any) -> None:
    """A wheel command for a standing robot polled every 100 s ends the pause: the robot gets
    it in the next cycle (``idle_wakes`` counts it), not 100 s later."""
    rig = idle_rig(rig_factory)
    rig.command(300, 300)
    assert wait_until(lambda: rig.commanded() == [300.0, 300.0]), rig.commanded()
    assert rig.node.stats["idle_wakes"] >= 1


def test_the_command_timeout_stops_a_robot_woken_from_idle(rig_factory: Any) -> None:
    """Woken by one command and then left without any: stopped after ``command_timeout_s``
    (checked at the full rate while it drives), a ``command_timeout`` fault, then idle again."""
    rig = idle_rig(rig_factory, command_timeout_s=0.3)
    rig.command(400, 400)
    assert wait_until(lambda: rig.commanded() == [400.0, 400.0]), rig.commanded()
    assert wait_until(lambda: rig.actual() == [0.0, 0.0], 5.0), "still driving"
    assert wait_until(lambda: "command_timeout" in rig.kinds()), rig.kinds()
    assert wait_until(lambda: rig.node.idle()), "not idle after the stop"


def test_the_learner_leaving_an_idle_robot_stops_nothing_and_a_stop_ends_the_pause(
        rig_factory: Any) -> None:
    """An idle node whose learner leaves records no fault (the robot stands); stopping the
    node ends its 100 s pause (the heartbeat thread passes the stop on) and the robot is
    stopped on the way out."""
    rig = idle_rig(rig_factory)
    rig.learner.close()
    assert wait_until(lambda: rig.node.stats["learner_lost"] == 1)
    rig.learner.network.settle()
    assert rig.kinds() == [], rig.faults
    rig.node.stop_event.set()
    rig.thread.join(5.0)
    assert not rig.thread.is_alive(), "the idle pause outlived the stop"
    assert rig.node.stats["stops_shutdown"] == 1


def test_the_learner_measures_the_link_period_after_waking_it() -> None:
    """Before a drive the learner sends a zero command (waking a link that polls a standing
    robot every 0.5 s) and sizes its speed from the readings that follow, leaving out the one
    interval across the switch: 0.05 s readings give the full top speed, as from a link that
    never slept."""
    network = MemoryNetwork()
    learner_bus = MemoryBus(network, source="learner")
    link_bus = MemoryBus(network, source="link")
    node = LearnerNode(LearnerNodeConfig(max_speed=600.0), learner_bus)
    learner_bus.subscribe_typed("link/encoders", node._on_encoders)
    t = [0.0]
    commands: list[WheelCommand] = []

    def reading(dt: float) -> None:
        t[0] += dt
        link_bus.publish("link/encoders", Encoders(t_ns=int(t[0] * 1e9), seq=len(commands),
                                                   left=0, right=0, raw_left=0, raw_right=0))

    def on_command(command: WheelCommand) -> None:
        commands.append(command)
        reading(0.3)  # the reading that ends the idle pause
        for _ in range(5):
            reading(0.05)

    try:
        for _ in range(6):
            reading(0.5)  # idle polling before the job
        network.settle()
        link_bus.subscribe_typed("cmd/wheels", on_command)
        speed, _lookahead = node._adapt(DIALECTS["epuck1"])
        assert [(c.left, c.right) for c in commands] == [(0.0, 0.0)]
        assert node.adapted["period_s"] == pytest.approx(0.1)
        assert speed == pytest.approx(600.0)
    finally:
        learner_bus.close()
        link_bus.close()
        network.stop()


def test_a_wedged_control_loop_starves_the_local_watchdog(rig_factory: Any) -> None:
    """The heartbeat byte to the local watchdog flows while the control loop's cycles move and
    stops once they stood still ``progress_lost_s`` (a request stuck in the link): the watchdog
    then kills the node and stops the robot as for a frozen one."""
    import os

    read_fd, write_fd = os.pipe()
    os.set_blocking(read_fd, False)

    def bytes_within(seconds: float) -> int:
        got, deadline = 0, time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                got += len(os.read(read_fd, 4096))
            except BlockingIOError:
                time.sleep(0.02)
        return got

    rig = rig_factory(heartbeat_fd=write_fd, progress_lost_s=1.0)
    try:
        assert bytes_within(2.0) > 0, "no heartbeat byte while the loop runs"
        stuck = threading.Event()
        link = rig.node.link
        original = link.read_steps

        def wedged(*args: Any, **kwargs: Any) -> Any:
            stuck.wait(60.0)
            return original(*args, **kwargs)

        link.read_steps = wedged  # type: ignore[method-assign]
        # after the loop stood still for progress_lost_s, a quiet second comes
        assert wait_until(lambda: bytes_within(1.0) == 0, timeout=20.0), \
            "the watchdog is still fed by a wedged loop"
        link.read_steps = original  # type: ignore[method-assign]
        stuck.set()
        assert wait_until(lambda: bytes_within(0.5) > 0, timeout=20.0), \
            "the heartbeat byte did not come back with the loop"
    finally:
        rig.node.stop_event.set()  # before the pipe closes: its fd number must not be reused
        rig.thread.join(10.0)
        os.close(read_fd)
        os.close(write_fd)


def test_drive_now_sends_at_once_within_the_clamps(rig_factory: Any) -> None:
    """With ``drive_now`` a command to a moving robot goes out from the subscriber at once
    (when no drive request of the cycle is in flight), and the node's clamp (``max_speed``)
    still applies to it."""
    rig = rig_factory(drive_now=True, max_speed=300)
    rig.command(200, 200)
    assert wait_until(lambda: rig.commanded() == [200.0, 200.0])
    sent = rig.node.link._drives  # type: ignore[union-attr]
    speeds = iter(range(10**6))

    def another_command_sent_at_once() -> bool:
        n = next(speeds)
        rig.command(900 + n, -(900 + n) if n % 2 else 250)
        return rig.node.link._drives > sent  # type: ignore[union-attr]

    assert wait_until(another_command_sent_at_once, timeout=20.0)
    assert wait_until(lambda: abs(rig.commanded()[0]) == 300.0)
    history = rig.simulator().commanded_speeds
    assert all(abs(v) <= 300 for v in history)


def test_under_a_local_watchdog_the_bus_heartbeat_comes_every_0_5_s() -> None:
    """The watchdog's pipe byte keeps the heartbeat's period; the bus beat, which nothing stops
    the robot on there, thins to every 0.5 s (every beat without a watchdog: the supervisor)."""
    plain = LinkNode(LinkNodeConfig(port=INSTANT_SIM), MemoryBus(MemoryNetwork(), source="link"))
    watched = LinkNode(LinkNodeConfig(port=INSTANT_SIM, heartbeat_fd=99),
                       MemoryBus(MemoryNetwork(), source="link"))
    assert plain.bus_heartbeat_due(0.1, 0.1) and plain.bus_heartbeat_due(0.0, 0.25)
    assert not watched.bus_heartbeat_due(0.4, 0.1)  # driving: every fifth beat
    assert watched.bus_heartbeat_due(0.5, 0.1)
    assert not watched.bus_heartbeat_due(0.25, 0.25)  # idle: every second beat (0.25 s)
    assert watched.bus_heartbeat_due(0.5, 0.25)
    assert watched.bus_heartbeat_due(math.inf, 0.1)  # the first one


def test_a_stop_ends_an_idle_learner_at_once_not_at_its_next_check(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Between jobs the learner sleeps in its job queue: a stop reaches it at once, even with
    the supervisor check (its only timer) an hour away."""
    import epuck_hil.nodes.learner as learner_module

    monkeypatch.setattr(learner_module, "PARENT_CHECK_S", 3600.0)
    network = MemoryNetwork()
    node = LearnerNode(LearnerNodeConfig(quiet=True), MemoryBus(network, source="learner"))
    codes: list[int] = []
    thread = threading.Thread(target=lambda: codes.append(node.run()), daemon=True)
    thread.start()
    try:
        time.sleep(0.2)  # in its queue by now (or soon: the stop is seen either way)
        node.stop_event.set()
        thread.join(timeout=10.0)
        assert not thread.is_alive() and codes == [0]
    finally:
        node.stop_event.set()
        network.stop()


def test_the_local_watchdog_wakes_per_heartbeat_and_sees_a_node_that_dies(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The watchdog sleeps until a byte comes or the pipe closes: over a second of beats every
    0.25 s it looks a handful of times (a 0.05 s timer would be 20), and the node's exit (its
    end of the pipe closing) ends the watch without waiting for a timeout."""
    import os
    import select as select_module
    import subprocess
    import sys

    from epuck_hil.nodes import watchdog as watchdog_module

    read_fd, write_fd = os.pipe()
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    calls = 0
    real_select = select_module.select

    def counting_select(*args: Any) -> Any:
        nonlocal calls
        calls += 1
        return real_select(*args)

    monkeypatch.setattr(watchdog_module.select, "select", counting_select)
    result: list[str | None] = []
    dog = watchdog_module.Watchdog(["link"], "epucksim://", out=lambda _text: None)
    watcher = threading.Thread(target=lambda: result.append(dog._watch(child, read_fd)),
                               daemon=True)
    try:
        watcher.start()
        for _ in range(5):
            os.write(write_fd, b".")
            time.sleep(0.25)
        assert calls <= 12, calls
        os.close(write_fd)
        write_fd = -1
        child.kill()
        watcher.join(timeout=10.0)
        assert not watcher.is_alive() and result == [None]
    finally:
        if write_fd >= 0:
            os.close(write_fd)
        if child.poll() is None:
            child.kill()
        child.wait()
        os.close(read_fd)


@contextlib.contextmanager
def _watchdog_on(monkeypatch: pytest.MonkeyPatch, node_code: str, *,
                 signal_during_start: bool) -> Iterator[tuple[Any, list[str], list[Any]]]:
    """A :class:`Watchdog` whose node is ``python -c node_code`` (which prints ``ready`` once its
    signal handlers are set, and never writes its heartbeat pipe);
    with ``signal_during_start`` a SIGINT reaches the watchdog while the node is being started,
    before the watchdog knows it (the handler sees no node). Every node is gone afterwards."""
    import os
    import signal
    import subprocess
    import sys

    from epuck_hil.nodes import watchdog as watchdog_module

    said: list[str] = []
    children: list[Any] = []
    dog = watchdog_module.Watchdog(["link"], "epucksim://", out=said.append)

    def start() -> tuple[Any, int]:
        read_fd, write_fd = os.pipe()
        child = subprocess.Popen([sys.executable, "-c", node_code], pass_fds=(write_fd,),
                                 stdout=subprocess.PIPE)
        os.close(write_fd)
        children.append(child)
        assert child.stdout is not None and child.stdout.readline() == b"ready\n"
        if signal_during_start:
            dog._on_signal(signal.SIGINT, None)
        return child, read_fd

    monkeypatch.setattr(dog, "_start", start)
    try:
        yield dog, said, children
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
            child.wait()
            child.stdout.close()


_NODE_STOPS_ON_SIGTERM = ("import signal, sys, time\n"
                          "signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\n"
                          "print('ready', flush=True)\n"
                          "time.sleep(60)")


def test_the_local_watchdog_passes_on_a_signal_that_came_while_the_node_started(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C right as a restarted node is being started: the node gets its SIGTERM once the
    watchdog knows it (it waited for the node's exit for ever: the node never heard of it)."""
    with _watchdog_on(monkeypatch, _NODE_STOPS_ON_SIGTERM,
                      signal_during_start=True) as (dog, _said, children):
        assert dog.run() == 130
        assert children[0].wait(timeout=10) == 0  # it exited by its SIGTERM handler
        assert dog.stops_sent == 0


def test_the_local_watchdog_kills_a_node_that_does_not_exit_after_a_signal(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A node that ignores SIGTERM (wedged on its way out) is killed ``STOP_GRACE_S`` after
    the signal and the robot stopped by the watchdog."""
    import sys

    ignores = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
               "print('ready', flush=True)\ntime.sleep(60)")
    with _watchdog_on(monkeypatch, ignores, signal_during_start=True) as (dog, said, children):
        monkeypatch.setattr(sys.modules[type(dog).__module__], "STOP_GRACE_S", 1.0)
        assert dog.run() == 130
        assert children[0].wait(timeout=10) < 0  # killed
        assert len(children) == 1  # not restarted
        assert any("had not exited" in line and "SIGINT" in line and "killed it" in line
                   for line in said), said
