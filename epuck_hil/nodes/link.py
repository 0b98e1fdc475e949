"""The link node: owns the serial port, applies the newest wheel command, publishes step counters.

It is the only process that talks to the robot, and it carries the safety rules of the design (the
e-puck has no watchdog and keeps driving when the host goes silent): it sends ``S`` on start and
after every (re)connect, on shutdown, on any unhandled error, when no wheel command arrived for
``command_timeout_s`` while the wheels turn, and when the learner's liveliness token disappears
(a fault only when it leaves the robot driving: a learner leaving a standing robot is an orderly
stop). Replayed ``cmd/wheels`` never reach it (the bus leaves them out). ``link/heartbeat`` goes
out every 0.1 s with a counter of control cycles, so the supervisor can tell a frozen or wedged
node and stop the robot from outside (under its local watchdog, ``epuck-hil link``, the
watchdog gets a byte on a pipe at that period and the bus beat comes every 0.5 s).

Idle polling: while the robot stands (stopped and confirmed so, its counters still) and no wheel
command came for ``idle_after_s``, the node polls at ``idle_rate_hz`` instead of ``rate_hz``
(most of a fleet stands most of the time: every poll is a round trip, two messages and their
recording). A wheel command wakes it at once: it is applied in the next cycle, and the node
polls at the full rate again. Every safety rule holds in both modes: a robot that moves is never
idle, so the command timeout and a lost learner are checked at the full rate. While idle the
heartbeat goes out every 0.25 s instead of 0.1 s.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.bus import BusInterface
from epuck_hil.messages import Encoders, Heartbeat, LinkStatus, WheelCommand, Wire
from epuck_hil.nodes.common import PROGRESS_LOST_S, parent_gone
from firmware_protocol.errors import LinkError, LinkLostError, PortError
from firmware_protocol.link import EpuckLink, OdometerReading, ResetEvent, Transaction

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000

RTT_WINDOW = 40
"""Round trips (first attempts that succeeded) the adaptive reply timeout looks at."""

RTT_TIMEOUT_FACTOR = 2.5
"""The adapted per-try timeout is this many times the slowest recent round trip."""

RESYNC_DRAIN_S = 0.1
"""The link's resync drain (twice per resync) before round trips were measured."""

MIN_RESYNC_DRAIN_S = 0.03
"""Lower bound of the adapted resync drain (0.6 × the slowest recent round trip)."""

HEARTBEAT_PERIOD_S = 0.1
"""``link/heartbeat`` period (not idle): the supervisor declares the node frozen after a few
missed ones."""

IDLE_RATE_HZ = 2.0
"""Poll rate of a standing robot that no command addressed for ``idle_after_s``."""

IDLE_AFTER_S = 5.0
"""A robot polled at the full rate stays so this long after the last wheel command or motion
(longer than the learner's measurement of the link's period before a drive)."""

HEARTBEAT_IDLE_PERIOD_S = 0.25
"""``link/heartbeat`` period while idle: still 3 beats inside the watchers' 0.75 s (a node that
stops beating and is stopped), and the beat is back to 0.1 s as soon as a command comes."""

WATCHED_BUS_HEARTBEAT_PERIOD_S = 0.5
"""``link/heartbeat`` period on the bus of a node under its local watchdog (``heartbeat_fd``),
driving or not: the watchdog gets its byte on the pipe every :meth:`LinkNode.heartbeat_period`
as before, and nobody on the bus stops the robot on a missed beat (the learner and ``status``
look 1.5 s back: three beats); without a local watchdog (``run``: its supervisor watches the
bus) every beat goes on the bus."""

STATUS_PERIOD_S = 1.0
"""``link/status`` is repeated this often (and whenever a learner appears): a node that starts
after the link connected learns the dialect without waiting for the next state change."""


@dataclass
class LinkNodeConfig:
    """Settings of the link node (the ``epuck-hil link`` / ``run`` flags)."""

    port: str = "epucksim://"
    rate_hz: float = 20.0
    command_timeout_s: float = 0.5
    max_speed: int | None = None
    reconnect_budget_s: float = 20.0
    reconnect_backoff_s: tuple[float, float] = (0.2, 2.0)
    learner_name: str = "learner"
    record_wire: bool = True
    link_timeout_s: float = 0.5
    link_retries: int = 3
    parent_pid: int | None = None
    """Exit (stopping the robot) when this process is gone: the supervisor died."""
    heartbeat_fd: int | None = None
    """A pipe to the local watchdog (``epuck-hil link``): one byte per heartbeat, while the
    control loop's cycles move (none once they stood still ``progress_lost_s``)."""
    progress_lost_s: float = PROGRESS_LOST_S
    drive_now: bool = False
    """Send a new command to a moving robot at once (``EpuckLink.drive_now``: one reply-less
    binary packet, also while a request waits for its reply) instead of with the next cycle.
    Off by default: it relaxes the one-transaction-in-flight rule for those packets."""
    adaptive_timeout: bool = True
    """Shorten the per-try reply timeout to a few measured round trips (see
    :meth:`LinkNode.adapt_timeout`): a dropped or corrupted reply then costs one retry of about
    ``RTT_TIMEOUT_FACTOR`` round trips instead of ``link_timeout_s``."""
    idle_rate_hz: float = IDLE_RATE_HZ
    """Poll rate while idle (see the module's "Idle polling"); at least 1/``idle_after_s``
    is sensible, never above ``rate_hz``."""
    idle_after_s: float = IDLE_AFTER_S
    min_link_timeout_s: float = 0.25
    """Lower bound of the adapted per-try timeout. Not lower: the tries of one request
    (``link_retries`` + 1, each with its resync) must outlast a robot's reboot (≈ 1 s), so its
    banner arrives inside a request and the link counts the reset; with a shorter window the
    request fails first, the node reconnects, and ``EpuckLink``'s reconnect handshake swallows
    the banner (reported: the unwrapped counters then restart from 0)."""


@dataclass
class _CommandSlot:
    """The newest wheel command, written by the bus thread and read by the control loop."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    left: float = 0.0
    right: float = 0.0
    received: float = -math.inf
    """When it came (the node's clock, seconds)."""
    seq: int = -1
    fresh: bool = False


class LinkNode:
    """The control loop of the link process; :meth:`run` returns the node's exit code."""

    def __init__(
        self,
        config: LinkNodeConfig,
        bus: BusInterface,
        *,
        link_factory: Callable[..., EpuckLink] = EpuckLink,
        stop_event: threading.Event | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.bus = bus
        self.link_factory = link_factory
        self.stop_event = stop_event or threading.Event()
        self._clock = clock
        self._wake = threading.Event()
        """Set by a wheel command or a learner's coming or going: ends an idle pause."""
        self._active_until = -math.inf
        """The node polls at the full rate until then (the node's clock), and while the robot
        moves."""
        self._last_counts: tuple[int, int] | None = None
        self._attached = False
        self.link: EpuckLink | None = None
        self.firmware: Any = None
        self.dialect: Any = None
        self.stats: Counter[str] = Counter()
        self._slot = _CommandSlot()
        self._learner_alive = False
        self._learner_seen = False
        self._applied: tuple[int, int] | None = (0, 0)
        """Speeds last sent to the robot; None when unknown (after a link error)."""
        self._seq = 0
        self._state = "connecting"
        self._status_due = False
        self._status_sent = 0.0
        self._reset_seen = False
        self._rtts: deque[float] = deque(maxlen=RTT_WINDOW)
        self.sim_truth: dict[str, Any] | None = None
        self.cycles = 0
        """Grows with every control cycle, transaction and reconnect attempt (the heartbeat's
        progress counter: a node whose heartbeat flows but whose cycles stand still is wedged)."""

    # ------------------------------------------------------------------------------ bus side

    def _on_command(self, msg: WheelCommand) -> None:
        if not (math.isfinite(msg.left) and math.isfinite(msg.right)):
            self.stats["rejected_commands"] += 1
            return
        now = self._clock()
        with self._slot.lock:
            self._slot.left = msg.left
            self._slot.right = msg.right
            self._slot.seq = msg.seq
            self._slot.received = now
            self._slot.fresh = True
        self.stats["received_commands"] += 1
        self._active_until = now + self.config.idle_after_s
        self._wake.set()
        link = self.link
        if (self.config.drive_now and link is not None and self._learner_alive
                and self._state == "connected"):
            with contextlib.suppress(LinkError):  # not sent: the next cycle carries it
                link.drive_now(self._clamp(msg.left), self._clamp(msg.right))

    def _on_learner_liveliness(self, alive: bool) -> None:
        self._learner_alive = alive
        if alive:
            self._learner_seen = True
            # a learner that just came up missed the last link/status: repeat it next cycle
            self._status_due = True
            self._wake.set()
            return
        # stop at once from this thread's point of view: the control loop sends S next cycle
        with self._slot.lock:
            driving = self._slot.left != 0 or self._slot.right != 0
            # its last word was a stop the loop may not have sent yet: an orderly end
            told_to_stop = self._slot.seq >= 0 and not driving
            self._slot.left = self._slot.right = 0.0
            self._slot.fresh = False
        driving = driving or (self._applied != (0, 0) and not told_to_stop)
        self.stats["learner_lost"] += 1
        self._wake.set()
        # a learner that leaves a standing robot is an orderly stop (its liveliness change
        # is in the log), one that leaves it driving is a fault
        if driving:
            self.bus.publish_fault("learner_lost", "learner liveliness lost: robot stopped")

    def _on_transaction(self, tx: Transaction) -> None:
        self.cycles += 1
        if tx.ok and tx.retries == 0 and tx.command in ("D", "S", "Q", "-Q"):
            self._rtts.append(float(tx.rtt_ms) / 1000.0)
            self.adapt_timeout()
        if not self.config.record_wire:
            return
        self.bus.publish(
            "link/wire",
            Wire(
                t_ns=tx.t_ns,
                tx=_escape(tx.tx),
                rx=_escape(tx.rx),
                rtt_ms=float(tx.rtt_ms),
                retries=int(tx.retries),
                ok=bool(tx.ok),
                seq=self.bus.published["link/wire"],
            ),
        )

    def adapt_timeout(self) -> float:
        """Set the link's per-try reply timeout from the recent round trips; return it.

        ``RTT_TIMEOUT_FACTOR`` × the slowest of the last ``RTT_WINDOW`` good round trips, within
        [``min_link_timeout_s``, ``link_timeout_s``]; the resync drain likewise. With 20 ms
        Bluetooth latency (RTT ≈ 45 ms) a lost reply costs ≈ 0.25 s + 0.06 s of resync drain
        instead of 0.5 s + 0.2 s, so the learner keeps
        getting step counters well inside the command timeout; with 80 ± 40 ms (RTT up to
        ≈ 250 ms) it stays at ``link_timeout_s``.
        """
        cfg = self.config
        timeout, drain = cfg.link_timeout_s, RESYNC_DRAIN_S
        if cfg.adaptive_timeout and len(self._rtts) >= 5:
            slowest = max(self._rtts)
            timeout = min(cfg.link_timeout_s,
                          max(cfg.min_link_timeout_s, RTT_TIMEOUT_FACTOR * slowest))
            drain = min(RESYNC_DRAIN_S, max(MIN_RESYNC_DRAIN_S, 0.6 * slowest))
        if self.link is not None:
            self.link.settings.timeout = timeout
            self.link.settings.resync_drain_s = drain
        return timeout

    def _drop_command(self) -> None:
        """Forget the newest command: after an outage or a reset it is stale (the robot is
        stopped, and only a command sent after it may move it again)."""
        with self._slot.lock:
            self._slot.left = self._slot.right = 0.0
            self._slot.fresh = False
            self._slot.received = -math.inf

    def publish_status(self, state: str) -> None:
        """Publish ``link/status`` with the link's counters."""
        self._state = state
        self._status_due = False
        self._status_sent = time.monotonic()
        link_stats = self.link.stats if self.link is not None else None
        self.bus.publish(
            "link/status",
            LinkStatus(
                connected=state == "connected",
                port=self.config.port,
                dialect=getattr(self.firmware, "dialect", None),
                firmware=getattr(self.firmware, "firmware", None),
                retries=int(getattr(link_stats, "retries", 0)),
                timeouts=int(getattr(link_stats, "timeouts", 0)),
                reconnects=int(getattr(link_stats, "reconnects", 0)),
                resyncs=int(getattr(link_stats, "resyncs", 0)),
                transactions=int(getattr(link_stats, "transactions", 0)),
                state=state,
                t_ns=time.time_ns(),
            ),
        )

    # ------------------------------------------------------------------------------ robot side

    def _desired_speeds(self, now: float) -> tuple[int, int]:
        """The speeds to apply this cycle: the newest command unless a safety rule says stop."""
        with self._slot.lock:
            left, right, received = self._slot.left, self._slot.right, self._slot.received
        if not self._learner_alive:
            return (0, 0)
        turning = left != 0 or right != 0
        if turning and now - received > self.config.command_timeout_s:
            with self._slot.lock:
                if self._slot.received == received:
                    self._slot.left = self._slot.right = 0.0
            self.stats["command_timeouts"] += 1
            self.bus.publish_fault(
                "command_timeout",
                f"no wheel command for {self.config.command_timeout_s:.2f} s: robot stopped",
            )
            return (0, 0)
        return self._clamp(left), self._clamp(right)

    def _clamp(self, speed: float) -> int:
        limit = self.dialect.speed_limit if self.dialect is not None else 1000
        if self.config.max_speed is not None:
            limit = min(limit, int(self.config.max_speed))
        value = round(speed)
        if abs(value) > limit:
            self.stats["clamped_commands"] += 1
            value = max(-limit, min(limit, value))
        return value

    def _connect(self) -> None:
        self.link = self.link_factory(
            _stable_sim_url(self.config.port),
            timeout=self.config.link_timeout_s,
            retries=self.config.link_retries,
            on_transaction=self._on_transaction,
            on_reset=self._on_reset,
            max_speed=self.config.max_speed,
            auto_reconnect=False,  # the node reconnects itself, within its budget, and says so
        )
        self.firmware = self.link.open()
        self.dialect = self.link.spec
        self._stop_robot("start")
        self.publish_status("connected")

    def _stop_robot(self, why: str) -> bool:
        """Send ``S`` (best effort); True if the robot confirmed."""
        if self.link is None:
            return False
        try:
            self.link.stop()
        except LinkError as err:
            log.warning("stop on %s failed: %s", why, err)
            return False
        self._applied = (0, 0)
        self.stats[f"stops_{why}"] += 1
        return True

    def _reconnect(self, err: Exception) -> None:
        """Reconnect with backoff within the budget; raises the last error when it is spent."""
        assert self.link is not None
        self.bus.publish_fault("link_error", f"{type(err).__name__}: {err}: reconnecting "
                                             f"(budget {self.config.reconnect_budget_s:g} s)")
        self.publish_status("reconnecting")
        self._rtts.clear()
        self.adapt_timeout()  # back to the full timeout for the handshakes
        deadline = time.monotonic() + self.config.reconnect_budget_s
        delay, max_delay = self.config.reconnect_backoff_s
        last: Exception = err
        while time.monotonic() < deadline and not self.stop_event.is_set():
            self.cycles += 1
            try:
                self._reconnect_once(deadline)
            except LinkError as again:
                last = again
                self.stop_event.wait(min(delay, max(0.0, deadline - time.monotonic())))
                delay = min(max_delay, delay * 2)
                continue
            self.firmware = self.link.info
            self._rtts.clear()
            self.adapt_timeout()
            self._drop_command()
            self._stop_robot("reconnect")
            self.stats["reconnects"] += 1
            self.publish_status("connected")
            self.bus.publish_fault("reconnected", "link back: robot stopped, commands resume")
            return
        self.publish_status("lost")
        raise LinkLostError(f"no robot on {self.config.port} for "
                            f"{self.config.reconnect_budget_s:g} s (reconnect budget spent): "
                            f"{last}") from last

    def _reconnect_once(self, deadline: float) -> None:
        """One reconnect attempt, bounded by the budget's wall-clock ``deadline`` (monotonic), so a
        slow handshake cannot outlast the budget."""
        assert self.link is not None
        self.link.reconnect(deadline=deadline)

    def _on_reset(self, event: ResetEvent) -> None:
        """The robot reset (banner, counters back to 0): the link keeps counters continuous."""
        self.stats["resets_seen"] += 1
        self._reset_seen = True
        self.bus.publish_fault("robot_reset", f"robot reset detected ({event.reason}): "
                                              "counters re-based, robot stopped")

    def _publish_reading(self, reading: OdometerReading) -> None:
        """Publish one step-counter reading on ``link/encoders`` (after a reset: stop first)."""
        if self._reset_seen:
            self._reset_seen = False
            self._drop_command()
            self._stop_robot("reset")  # a reset robot is stopped; make our state agree
        self.bus.publish(
            "link/encoders",
            Encoders(
                t_ns=reading.t_ns,
                seq=self._seq,
                left=reading.left,
                right=reading.right,
                raw_left=reading.raw_left,
                raw_right=reading.raw_right,
            ),
        )
        self._seq += 1

    def _needs_apply(self, desired: tuple[int, int]) -> bool:
        """True if ``desired`` would change what the wheels do.

        The firmware turns a commanded speed into a whole number of step-clock ticks per step
        (``DialectSpec.quantise``): commands with the same actual step rates on both wheels drive
        the robot identically, so re-sending ``D`` for them only costs a round trip (and the
        step-counter rate with it). Counted in ``stats["skipped_commands"]``.
        """
        applied = self._applied
        if applied is None:
            return True
        if desired == applied:
            return False
        if self.dialect is None:
            return True
        q = self.dialect.quantise
        if desired != (0, 0) and all(q(d) == q(a) for d, a in zip(desired, applied, strict=True)):
            self.stats["skipped_commands"] += 1
            return False
        return True

    def _cycle(self) -> None:
        assert self.link is not None
        desired = self._desired_speeds(self._clock())
        apply = self._needs_apply(desired)
        if apply and desired != (0, 0):
            # one round trip per cycle: binary −D l r −Q in one packet (ASCII D + Q would be two)
            reading = self.link.drive_and_read(*desired)
        else:
            if apply:
                self.link.stop()  # stopping is always the explicit S
            reading = self.link.read_steps()
        if apply:
            # after a retry that fell back to ASCII Q the speeds are unknown: send them next cycle
            confirmed = desired == (0, 0) or self.link.last_commanded == desired
            self._applied = desired if confirmed else None
            self.stats["applied_commands"] += 1
        counts = (reading.left, reading.right)
        if counts != self._last_counts:  # the wheels turned (or the first reading)
            self._last_counts = counts
            self._active_until = max(self._active_until, self._clock() + self.config.idle_after_s)
        self._publish_reading(reading)
        if self._status_due or time.monotonic() - self._status_sent >= STATUS_PERIOD_S:
            self.publish_status(self._state)

    def idle(self, now: float | None = None) -> bool:
        """True while the robot stands and nothing asks for the full poll rate: the wheels were
        last set to 0 (and the robot confirmed it), no command is pending, the counters have
        not moved and no command came for ``idle_after_s`` (see the module's "Idle polling")."""
        now = self._clock() if now is None else now
        with self._slot.lock:
            pending = self._slot.left != 0 or self._slot.right != 0
        return self._applied == (0, 0) and not pending and now >= self._active_until

    def poll_period(self, now: float | None = None) -> float:
        """Seconds from one control cycle to the next: ``1 / rate_hz``, or ``1 / idle_rate_hz``
        while :meth:`idle`."""
        fast = 1.0 / self.config.rate_hz
        if not self.idle(now):
            return fast
        return max(fast, 1.0 / self.config.idle_rate_hz)

    def _pause(self, delay: float, *, wakeable: bool) -> bool:
        """Wait ``delay`` s for the next cycle, or less when stopped; when ``wakeable`` (idle) a
        wheel command or a learner's change ends it too (and a stop, which the heartbeat thread
        passes on within its period). True if a command or learner so woke it."""
        if not wakeable:
            self.stop_event.wait(delay)
            return False
        self.stats["idle_pauses"] += 1
        return self._wake.wait(delay) and not self.stop_event.is_set()

    def heartbeat_period(self, now: float | None = None) -> float:
        """:data:`HEARTBEAT_PERIOD_S`, or :data:`HEARTBEAT_IDLE_PERIOD_S` while :meth:`idle`."""
        return HEARTBEAT_IDLE_PERIOD_S if self.idle(now) else HEARTBEAT_PERIOD_S

    def bus_heartbeat_due(self, since_last_s: float, period_s: float) -> bool:
        """Whether this beat also goes on the bus, ``since_last_s`` after the last one there,
        beating every ``period_s``: always without a local watchdog, else once
        :data:`WATCHED_BUS_HEARTBEAT_PERIOD_S` is (within half a beat) reached."""
        if self.config.heartbeat_fd is None:
            return True
        return since_last_s + period_s / 2 >= WATCHED_BUS_HEARTBEAT_PERIOD_S

    def _heartbeat_loop(self, done: threading.Event) -> None:
        """Beat every :meth:`heartbeat_period` until ``done``: a byte to the local watchdog, and
        ``link/heartbeat`` when :meth:`bus_heartbeat_due`; pass a stop on to an idle control
        loop (its pause waits for a wake only)."""
        cycles, moved_at = self.cycles, time.monotonic()
        on_bus = -math.inf
        while not done.wait(period := self.heartbeat_period()):
            if self.stop_event.is_set():
                self._wake.set()
            now = time.monotonic()
            if self.cycles != cycles:
                cycles, moved_at = self.cycles, now
            # a wedged control loop (its cycles standing still) starves the local watchdog,
            # which then kills the node and stops the robot like for a frozen one
            moving = now - moved_at < self.config.progress_lost_s
            if self.config.heartbeat_fd is not None and moving:
                with contextlib.suppress(OSError):  # the watchdog is gone: nobody to tell
                    os.write(self.config.heartbeat_fd, b".")
            if not self.bus_heartbeat_due(now - on_bus, period):
                continue
            on_bus = now
            try:
                self.bus.publish("link/heartbeat", Heartbeat(t_ns=time.time_ns(),
                                                             cycles=self.cycles,
                                                             state=self._state))
            except Exception:  # a closed session at shutdown
                return

    def attach(self) -> None:
        """Subscribe to ``cmd/wheels`` and follow the learner's liveliness (once; :meth:`run`
        does it)."""
        if self._attached:
            return
        self._attached = True
        self.bus.subscribe_typed("cmd/wheels", self._on_command)
        self.bus.watch_liveliness(self.config.learner_name, self._on_learner_liveliness)

    def run(self) -> int:
        """Connect, run the control loop until stopped, stop the robot; return an exit code."""
        self.attach()
        self.publish_status("connecting")
        try:
            self._connect()
        except PortError as err:
            self.bus.publish_fault("port_error", str(err))
            self.publish_status("closed")
            raise
        self.bus.declare_liveliness("link")
        beating = threading.Event()
        heart = threading.Thread(target=self._heartbeat_loop, args=(beating,),
                                 name="link-heartbeat", daemon=True)
        heart.start()
        next_t = self._clock()
        code = exitcodes.OK
        try:
            while not self.stop_event.is_set():
                self.cycles += 1
                self._wake.clear()  # what comes from here on is seen by this cycle or wakes
                if parent_gone(self.config.parent_pid):
                    self.bus.publish_fault("supervisor_lost", "supervisor gone: robot stopped")
                    code = exitcodes.JOB_FAILED
                    break
                try:
                    self._cycle()
                except LinkError as err:
                    self._applied = None  # unknown: re-apply after the reconnect
                    self._reconnect(err)
                now = self._clock()
                idle = self.idle(now)
                next_t += self.poll_period(now)
                delay = next_t - now
                if delay <= 0:
                    self.stats["overruns"] += 1
                    next_t = now
                elif self._pause(delay, wakeable=idle):
                    self.stats["idle_wakes"] += 1
                    next_t = self._clock()  # a command for a standing robot goes out now
        except LinkError as err:
            self.bus.publish_fault("link_lost", f"robot unreachable: {err}")
            code = exitcodes.JOB_FAILED
        finally:
            self._shutdown()
            beating.set()
            heart.join(timeout=1.0)
            # the last heartbeat says "closed": the supervisor leaves a node on its way out alone
            with contextlib.suppress(Exception):
                self.bus.publish("link/heartbeat", Heartbeat(t_ns=time.time_ns(),
                                                             cycles=self.cycles, state="closed"))
        return code

    def _shutdown(self) -> None:
        stopped = self._stop_robot("shutdown")
        if not stopped:
            self.bus.publish_fault("stop_failed", "could not confirm the robot stopped")
        self.sim_truth = _simulator_truth(self.link)
        with contextlib.suppress(Exception):
            self.publish_status("closed")
        if self.link is not None:
            self.link.close()

    def report(self) -> dict[str, Any]:
        """What this node did, for the supervisor's comparison with the log."""
        return {
            "node": "link",
            "published": dict(self.bus.published),
            "malformed": self.bus.malformed,
            "stats": dict(self.stats),
            "sim_truth": self.sim_truth,
        }


def _stable_sim_url(url: str) -> str:
    """Give a nameless ``epucksim://`` a name, so a reconnect finds the same simulated robot."""
    prefix = "epucksim://"
    if url.startswith(prefix) and url[len(prefix):].split("?", 1)[0] == "":
        return f"{prefix}link-{os.getpid()}{url[len(prefix):]}"
    return url


def _escape(data: bytes) -> str:
    """Bytes as escaped text: printable ASCII as is, the rest as ``\\xNN``/``\\r``/``\\n``."""
    return repr(bytes(data))[2:-1]


def _simulator_truth(link: EpuckLink | None) -> dict[str, Any] | None:
    """Ground truth of a simulated robot behind the link (``epucksim://``), else None."""
    simulator = getattr(getattr(link, "port", None), "simulator", None) if link else None
    if simulator is None:
        return None
    x, y, theta = simulator.pose
    left, right = simulator.actual_speeds
    return {
        "pose": [float(x), float(y), float(theta)],
        "actual_speeds": [float(left), float(right)],
        "commanded_speeds": [float(v) for v in simulator.commanded_speeds],
        "step_counters": [int(v) for v in simulator.step_counters],
    }
