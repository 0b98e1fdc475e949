"""An in-memory bus behind the nodes' bus interface, for unit tests.

:class:`epuck_hil.bus.BusInterface` is what a node, the recorder or the supervisor needs of a bus
(publish, subscribe, liveliness, drain); :class:`epuck_hil.bus.Bus` implements it on Zenoh and
:class:`MemoryBus` in one process, as python-can's ``VirtualBus`` stands beside its hardware buses:
every :class:`MemoryBus` on one :class:`MemoryNetwork` sees the others' messages and liveliness
tokens, delivered in publication order on one delivery thread (as Zenoh delivers on its own
threads), so a node's safety rules can be tested without a process or a socket.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

from epuck_hil import messages
from epuck_hil.bus import BusBase

log = logging.getLogger(__name__)


_Subscriber = tuple[str, Callable[[str, bytes, bool], None]]


class MemoryNetwork:
    """The shared medium of :class:`MemoryBus` instances (one per test)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[_Subscriber] = []
        self._tokens: Counter[str] = Counter()
        self._watchers: list[tuple[str, Callable[[str, bool], None]]] = []
        self._drains: dict[str, Callable[[dict[str, int], float], bool] | None] = {}
        self._queue: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._deliver, name="memory-bus", daemon=True)
        self._thread.start()

    def _deliver(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                job()
            except Exception:
                log.exception("memory bus handler failed")

    def settle(self, timeout: float = 5.0) -> bool:
        """Wait until everything published so far has been delivered."""
        done = threading.Event()
        self._queue.put(done.set)
        return done.wait(timeout)

    def stop(self) -> None:
        """End the delivery thread."""
        self._queue.put(None)
        self._thread.join(5.0)

    def put(self, key: str, data: bytes, replayed: bool) -> None:
        """Deliver ``data`` on ``key`` to every matching subscriber, in order."""
        with self._lock:
            targets = [h for pattern, h in self._subscribers if _matches(pattern, key)]
        for handler in targets:
            self._queue.put(lambda h=handler: h(key, data, replayed))  # type: ignore[misc]

    def add_subscriber(self, pattern: str, handler: Callable[[str, bytes, bool], None]) -> Any:
        """Register a subscriber; returns its handle (``undeclare()``)."""
        entry = (pattern, handler)
        with self._lock:
            self._subscribers.append(entry)
        return _Handle(lambda: self._remove(self._subscribers, entry))

    def declare(self, key: str) -> Any:
        """Declare a liveliness token at ``key``."""
        with self._lock:
            self._tokens[key] += 1
            first = self._tokens[key] == 1
        if first:
            self._notify(key, True)
        return _Handle(lambda: self._undeclare(key))

    def _undeclare(self, key: str) -> None:
        with self._lock:
            self._tokens[key] -= 1
            gone = self._tokens[key] <= 0
            if gone:
                del self._tokens[key]
        if gone:
            self._notify(key, False)

    def _notify(self, key: str, alive: bool) -> None:
        with self._lock:
            targets = [h for pattern, h in self._watchers if _matches(pattern, key)]
        for handler in targets:
            self._queue.put(lambda h=handler: h(key, alive))  # type: ignore[misc]

    def watch(self, pattern: str, handler: Callable[[str, bool], None]) -> Any:
        """Follow tokens matching ``pattern``; present ones are reported at once (history)."""
        entry = (pattern, handler)
        with self._lock:
            self._watchers.append(entry)
            present = [k for k in self._tokens if _matches(pattern, k)]
        for key in present:
            self._queue.put(lambda k=key: handler(k, True))  # type: ignore[misc]
        return _Handle(lambda: self._remove(self._watchers, entry))

    def serve_drain(self, key: str, wait_for: Callable[[dict[str, int], float], bool] | None
                    ) -> Any:
        """Register the drain responder of ``key``."""
        with self._lock:
            self._drains[key] = wait_for
        return _Handle(lambda: self._drains.pop(key, None))

    def drain(self, key: str, counts: dict[str, int], timeout: float) -> bool:
        """Ask the drain responder of ``key``; False if there is none or it is behind."""
        if not self.settle(timeout):
            return False
        with self._lock:
            if key not in self._drains:
                return False
            wait_for = self._drains[key]
        return True if wait_for is None else wait_for(counts, timeout)

    def _remove(self, table: list[Any], entry: Any) -> None:
        with self._lock, contextlib.suppress(ValueError):
            table.remove(entry)


class _Handle:
    """An undeclarable handle (idempotent)."""

    def __init__(self, undo: Callable[[], object]) -> None:
        self._undo: Callable[[], object] | None = undo

    def undeclare(self) -> None:
        """Undo the declaration once."""
        undo, self._undo = self._undo, None
        if undo is not None:
            undo()


def _matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for the forms the daemon uses (``*`` one chunk, ``**``
    any number of chunks)."""
    pat, chunks = pattern.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(chunks)
        if pat[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(chunks) + 1))
        if j == len(chunks):
            return False
        return (pat[i] == "*" or pat[i] == chunks[j]) and match(i + 1, j + 1)

    return match(0, 0)


class MemoryBus(BusBase):
    """A :class:`epuck_hil.bus.BusInterface` on a :class:`MemoryNetwork`: same keys, validation,
    replay marking, malformed counting and faults as the Zenoh bus, no process, no socket."""

    def __init__(self, network: MemoryNetwork, robot: str = "epuck", *,
                 source: str = "bus") -> None:
        super().__init__(robot, source)
        self.network = network

    def _keep(self, entity: Any) -> Any:
        with self._lock:
            self._entities.append(entity)
        return entity

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish bytes on ``suffix`` (a closed bus publishes nothing, as a closed session)."""
        if self._closed:
            raise RuntimeError("the bus is closed")
        with self._lock:
            self.published[suffix] += 1
        self.network.put(self.key(suffix), bytes(data), replayed)

    def subscribe(self, suffix_or_glob: str, handler: Callable[[str, bytes], None], *,
                  replayed: bool = False, max_bytes: int = 4 * 1024 * 1024) -> Any:
        """Raw subscription, with the Zenoh bus's replay and size rules."""

        def on_message(key: str, data: bytes, is_replayed: bool) -> None:
            if is_replayed and not replayed:
                with self._lock:
                    self.replayed_ignored += 1
                return
            if len(data) > max_bytes:
                self.publish_fault("oversized_message", f"{key}: {len(data)} bytes: dropped")
                return
            handler(key, data)

        return self._keep(self.network.add_subscriber(self.key(suffix_or_glob), on_message))

    def declare_liveliness(self, name: str) -> Any:
        """Declare ``alive/<name>``."""
        return self._keep(self.network.declare(self.key(f"alive/{name}")))

    def watch_liveliness(self, name: str, on_change: Callable[[bool], None]) -> Any:
        """Follow ``alive/<name>``."""
        return self._keep(self.network.watch(self.key(f"alive/{name}"),
                                             lambda _key, alive: on_change(alive)))

    def watch_liveliness_all(self, on_change: Callable[[str, bool], None]) -> Any:
        """Follow every ``alive/<name>`` of this robot."""
        prefix = self.key("alive") + "/"
        return self._keep(self.network.watch(
            self.key("alive/**"), lambda key, alive: on_change(key[len(prefix):], alive)))

    def drain(self, timeout: float = 5.0, name: str = "recorder") -> bool:
        """Wait until the ``name`` responder has handled what this bus published."""
        with self._lock:
            counts = dict(self.published)
        return self.network.drain(self.key(f"sync/{name}"), counts, timeout)

    def serve_drain(self, name: str = "recorder",
                    wait_for: Callable[[dict[str, int], float], bool] | None = None,
                    timeout: float = 5.0) -> Any:
        """Answer :meth:`drain` for ``name``."""
        return self._keep(self.network.serve_drain(self.key(f"sync/{name}"), wait_for))

    def close(self) -> None:
        """Undeclare everything (tokens go: watchers see them disappear); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = list(self._entities), []
        for entity in reversed(entities):
            entity.undeclare()


class MemoryNetworkBus:
    """:class:`epuck_hil.bus.NetworkBusInterface` on a :class:`MemoryNetwork` (every robot's
    keys), for the tests of ``record`` and ``status``."""

    def __init__(self, network: MemoryNetwork, *, source: str = "network") -> None:
        self.network = network
        self.source = source
        self._entities: list[Any] = []
        self._buses: dict[str, MemoryBus] = {}

    def subscribe_robots(self, handler: Callable[[str, str, bytes], None],
                         robots: Sequence[str] = ()) -> list[Any]:
        """Every message of the robots (all if empty), replayed ones left out."""
        from epuck_hil.bus import robot_key_exprs

        def on_message(key: str, data: bytes, replayed: bool) -> None:
            parts = messages.split_key(key)
            if parts is not None and not replayed:
                handler(parts[0], key, data)

        subs = [self.network.add_subscriber(e, on_message) for e in robot_key_exprs(robots, "**")]
        self._entities += subs
        return subs

    def watch_robots(self, on_change: Callable[[str, str, bool], None],
                     robots: Sequence[str] = ()) -> list[Any]:
        """Every robot's ``alive/<name>`` tokens (present ones at once)."""
        from epuck_hil.bus import robot_key_exprs

        def on_token(key: str, alive: bool) -> None:
            parts = messages.split_key(key)
            if parts is not None:
                on_change(parts[0], parts[1][len("alive/"):], alive)

        subs = [self.network.watch(e, on_token) for e in robot_key_exprs(robots, "alive/**")]
        self._entities += subs
        return subs

    def robot_bus(self, robot: str) -> MemoryBus:
        """The :class:`MemoryBus` of ``robot`` (one per robot, closed with this)."""
        bus = self._buses.get(robot)
        if bus is None:
            bus = self._buses[robot] = MemoryBus(self.network, robot, source=self.source)
        return bus

    def close(self) -> None:
        """Undeclare everything; idempotent."""
        entities, self._entities = self._entities, []
        for bus in self._buses.values():
            bus.close()
        for entity in entities:
            entity.undeclare()
