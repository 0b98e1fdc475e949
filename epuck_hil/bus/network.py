"""The whole network's bus: every robot's keys and liveliness on one session (for ``record``
and ``status``)."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any, Protocol, Self

import zenoh

from epuck_hil import messages
from epuck_hil.bus.config import MAX_MESSAGE_BYTES, open_session
from epuck_hil.bus.session import Bus, BusInterface, is_replayed

log = logging.getLogger(__name__)

RobotHandler = Callable[[str, str, bytes], None]
"""A subscriber of every robot: ``handler(robot, full_key, payload_bytes)``."""

RobotLivelinessHandler = Callable[[str, str, bool], None]
"""A liveliness watcher of every robot: ``handler(robot, token_name, alive)``."""


class NetworkBusInterface(Protocol):
    """What ``record`` and ``status`` use of a bus: every robot's keys, not one prefix."""

    def subscribe_robots(self, handler: RobotHandler, robots: Sequence[str] = ()) -> Any:
        """Every message on ``epuck/<robot>/**`` of ``robots`` (every robot if empty)."""

    def watch_robots(self, on_change: RobotLivelinessHandler,
                     robots: Sequence[str] = ()) -> Any:
        """Every ``epuck/<robot>/alive/<name>`` token (present ones reported at once)."""

    def robot_bus(self, robot: str) -> BusInterface:
        """A per-robot bus on the same session (closed with this one)."""

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""


def robot_key_exprs(robots: Sequence[str], suffix: str) -> list[str]:
    """``epuck/*/<suffix>``, or ``epuck/<robot>/<suffix>`` for each of ``robots``."""
    if not robots:
        return [f"{messages.KEY_ROOT}/*/{suffix}"]
    return [messages.key(robot, suffix) for robot in dict.fromkeys(robots)]


class NetworkBus:
    """A Zenoh session seen across robots: subscriptions and liveliness on ``epuck/*/…``.

    Delivery rules are those of :meth:`Bus.subscribe`: messages marked :data:`REPLAYED` are left
    out, payloads over :data:`MAX_MESSAGE_BYTES` are counted in ``oversized`` and dropped unread.
    :meth:`robot_bus` gives a :class:`Bus` of one robot on the same session (to serve that
    robot's ``sync/recorder`` or publish its faults).
    """

    def __init__(self, session: zenoh.Session, *, source: str = "network",
                 owns_session: bool = True) -> None:
        self.session = session
        self.source = source
        self.oversized = 0
        self.replayed_ignored = 0
        self._owns_session = owns_session
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._robot_buses: dict[str, Bus] = {}
        self._closed = False

    @classmethod
    def open(cls, config: zenoh.Config, *, source: str = "network",
             user_config: bool = False) -> NetworkBus:
        """Open a session from ``config`` (see :func:`open_session`) and wrap it."""
        return cls(open_session(config, user_config=user_config), source=source)

    def subscribe_robots(self, handler: RobotHandler, robots: Sequence[str] = ()) -> list[Any]:
        """Subscribe to ``epuck/*/**`` (or the named robots' keys); ``handler(robot, key,
        payload)`` runs on a Zenoh thread, an exception in it is logged."""

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if is_replayed(sample):
                with self._lock:
                    self.replayed_ignored += 1
                return
            key_text = str(sample.key_expr)
            parts = messages.split_key(key_text)
            if parts is None:
                return
            if len(sample.payload) > MAX_MESSAGE_BYTES:
                with self._lock:
                    self.oversized += 1
                log.warning("%s: %d bytes, at most %d taken: dropped", key_text,
                            len(sample.payload), MAX_MESSAGE_BYTES)
                return
            try:
                handler(parts[0], key_text, sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber of %s failed", key_text)

        subs = [self.session.declare_subscriber(expr, on_sample)
                for expr in robot_key_exprs(robots, "**")]
        with self._lock:
            self._entities.extend(subs)
        return subs

    def watch_robots(self, on_change: RobotLivelinessHandler,
                     robots: Sequence[str] = ()) -> list[Any]:
        """Follow every ``epuck/<robot>/alive/<name>`` token (those present reported at once)."""

        def on_sample(sample: zenoh.Sample) -> None:
            key_text = str(sample.key_expr)
            parts = messages.split_key(key_text)
            if parts is None or not parts[1].startswith("alive/"):
                return
            try:
                on_change(parts[0], parts[1][len("alive/"):],
                          sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher of %s failed", key_text)

        subs = [self.session.liveliness().declare_subscriber(expr, on_sample, history=True)
                for expr in robot_key_exprs(robots, "alive/**")]
        with self._lock:
            self._entities.extend(subs)
        return subs

    def robot_bus(self, robot: str) -> Bus:
        """The :class:`Bus` of ``robot`` on this session (one per robot, closed with this)."""
        with self._lock:
            bus = self._robot_buses.get(robot)
            if bus is None:
                bus = self._robot_buses[robot] = Bus(self.session, robot, source=self.source,
                                                     owns_session=False)
            return bus

    def close(self) -> None:
        """Undeclare everything and close the session (if this owns it); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = list(self._entities), []
            buses = list(self._robot_buses.values())
        for bus in buses:
            bus.close()
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
