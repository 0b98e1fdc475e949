"""One robot's bus: the typed publish/subscribe interface the nodes, recorder and supervisor
use, on a Zenoh session (:class:`Bus`), and a spawnable echo node for tests and benchmarks."""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any, Protocol, Self

import zenoh

from epuck_hil import messages
from epuck_hil.bus.config import MAX_MESSAGE_BYTES, REPLAYED, open_session
from epuck_hil.bus.endpoint import Endpoint
from epuck_hil.messages import Fault, MessageError

log = logging.getLogger(__name__)

class Entity(Protocol):
    """A subscription, liveliness token or queryable: something to undeclare."""

    def undeclare(self) -> None:
        """Stop it."""


class BusInterface(Protocol):
    """What the daemon's nodes, recorder and supervisor use of a bus (one robot's keys)."""

    robot: str
    source: str
    published: Counter[str]
    malformed: int

    @property
    def closed(self) -> bool:
        """True once closed."""

    def key(self, suffix: str) -> str:
        """The full key of a suffix."""

    def publish(self, suffix: str, msg: messages.Message, *, replayed: bool = False) -> bytes:
        """Encode and publish a message; return the bytes."""

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish bytes as they are."""

    def publish_fault(self, kind: str, detail: str) -> None:
        """Publish a fault from this bus's source; never raises."""

    def subscribe(self, suffix_or_glob: str, handler: Callable[[str, bytes], None], *,
                  replayed: bool = False, max_bytes: int = ...) -> Any:
        """Raw subscription: ``handler(full_key, payload)``."""

    def subscribe_typed(self, suffix: str, handler: Callable[[Any], None], *,
                        replayed: bool = False,
                        on_malformed: Callable[[bytes, MessageError], None] | None = None
                        ) -> Any:
        """Decoded subscription; malformed payloads are counted and faulted."""

    def declare_liveliness(self, name: str) -> Any:
        """Declare ``alive/<name>``."""

    def watch_liveliness(self, name: str, on_change: Callable[[bool], None]) -> Any:
        """Follow ``alive/<name>`` (present tokens reported at once)."""

    def watch_liveliness_all(self, on_change: Callable[[str, bool], None]) -> Any:
        """Follow every ``alive/*`` token of the robot."""

    def drain(self, timeout: float = 5.0, name: str = "recorder") -> bool:
        """Wait until the recorder has what this bus published."""

    def serve_drain(self, name: str = "recorder",
                    wait_for: Callable[[dict[str, int], float], bool] | None = None,
                    timeout: float = 5.0) -> Any:
        """Answer :meth:`drain` calls."""

    def close(self) -> None:
        """Undeclare everything; idempotent."""



RawHandler = Callable[[str, bytes], None]
"""A raw subscriber: ``handler(key, payload_bytes)``."""


class BusBase:
    """What every bus does the same way on top of its transport's ``publish_raw`` and
    ``subscribe`` (python-can's ``BusABC``): keys, validated publishing, faults, decoded
    subscriptions, the context manager, and the state they share."""

    def __init__(self, robot: str, source: str) -> None:
        messages.key(robot, "x")  # validates the robot name
        self.robot = robot
        self.source = source
        self.published: Counter[str] = Counter()
        self.malformed = 0
        self.replayed_ignored = 0
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._closed = False

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish bytes as they are (the transport's part)."""
        raise NotImplementedError

    def subscribe(self, suffix_or_glob: str, handler: Callable[[str, bytes], None], *,
                  replayed: bool = False, max_bytes: int = 0) -> Any:
        """Raw subscription (the transport's part)."""
        raise NotImplementedError

    def close(self) -> None:
        """Undeclare everything; idempotent (the transport's part)."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def key(self, suffix: str) -> str:
        """The full key of a suffix for this robot."""
        return messages.key(self.robot, suffix)

    def publish(self, suffix: str, msg: messages.Message, *, replayed: bool = False) -> bytes:
        """Encode ``msg`` (validated) and publish it on ``suffix``; return the bytes sent."""
        expected = messages.KEYS.get(suffix)
        if expected is not None and type(msg) is not expected:
            raise MessageError(type(msg).__name__, "", f"{suffix} carries {expected.__name__}")
        data = messages.encode(msg)
        self.publish_raw(suffix, data, replayed=replayed)
        return data

    def publish_fault(self, kind: str, detail: str) -> None:
        """Publish a :class:`Fault` from this bus's ``source``; never raises."""
        try:
            self.publish("fault", Fault(source=self.source, kind=kind, detail=detail,
                                        t_ns=time.time_ns(), seq=self.published["fault"]))
        except Exception:  # a closed session must not turn a fault into a crash
            log.exception("could not publish fault %s: %s", kind, detail)

    def subscribe_typed(
        self, suffix: str, handler: Callable[[Any], None], *, replayed: bool = False,
        on_malformed: Callable[[bytes, MessageError], None] | None = None,
    ) -> Any:
        """Subscribe to ``suffix`` (or a glob of catalogue keys) and hand over decoded messages.

        A payload that fails to decode increments ``malformed`` and is published as a ``fault``
        (kind ``malformed_message``); the handler never sees it (``on_malformed(payload,
        error)`` does, if given) and the node keeps running.
        """

        def on_raw(full_key: str, data: bytes) -> None:
            parts = messages.split_key(full_key)
            key_suffix = parts[1] if parts else full_key
            try:
                msg = messages.decode(key_suffix, data)
            except MessageError as err:
                with self._lock:
                    self.malformed += 1
                log.warning("malformed message on %s: %s", full_key, err)
                self.publish_fault("malformed_message", f"{full_key}: {err}")
                if on_malformed is not None:
                    on_malformed(data, err)
                return
            handler(msg)

        return self.subscribe(suffix, on_raw, replayed=replayed)


class Bus(BusBase):
    """A Zenoh session seen by one robot: keys are ``epuck/<robot>/<suffix>``.

    Everything published goes through declared publishers with ``CongestionControl.BLOCK`` (never
    dropped: what is published must reach the log). ``published`` counts messages per suffix and
    ``malformed`` counts payloads that failed to decode in :meth:`subscribe_typed`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = "epuck",
        *,
        source: str = "bus",
        owns_session: bool = True,
    ) -> None:
        super().__init__(robot, source)
        self.session = session
        self.oversized = 0
        self._owns_session = owns_session
        self._publishers: dict[str, zenoh.Publisher] = {}

    @classmethod
    def open(
        cls,
        config: zenoh.Config,
        robot: str = "epuck",
        *,
        source: str = "bus",
        user_config: bool = False,
    ) -> Bus:
        """Open a session from ``config`` (see :func:`open_session`) and wrap it."""
        return cls(open_session(config, user_config=user_config), robot, source=source)

    def publisher(self, suffix: str) -> zenoh.Publisher:
        """The (cached) publisher of ``suffix``, declared with ``CongestionControl.BLOCK``."""
        with self._lock:
            pub = self._publishers.get(suffix)
            if pub is None:
                pub = self.session.declare_publisher(
                    self.key(suffix),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                self._publishers[suffix] = pub
            return pub

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish already-encoded bytes on ``suffix`` (marked :data:`REPLAYED` if ``replayed``)."""
        if replayed:
            self.publisher(suffix).put(data, attachment=REPLAYED)
        else:
            self.publisher(suffix).put(data)
        with self._lock:
            self.published[suffix] += 1

    def subscribe(self, suffix_or_glob: str, handler: RawHandler, *, replayed: bool = False,
                  max_bytes: int = MAX_MESSAGE_BYTES) -> zenoh.Subscriber[None]:
        """Subscribe to ``epuck/<robot>/<suffix_or_glob>`` with a plain callback (no drops).

        ``handler(key, payload)`` runs on a Zenoh thread; an exception in it is logged, not raised.
        Messages marked :data:`REPLAYED` reach it only with ``replayed=True`` (a viewer's choice:
        nothing that actuates asks for them); a payload over ``max_bytes`` never does (counted
        in ``oversized`` and reported as a ``fault``, before it is copied).
        """

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if not replayed and is_replayed(sample):
                with self._lock:
                    self.replayed_ignored += 1
                return
            size = len(sample.payload)
            if size > max_bytes:
                with self._lock:
                    self.oversized += 1
                self.publish_fault("oversized_message", f"{sample.key_expr}: {size} bytes, at "
                                                        f"most {max_bytes} taken: dropped")
                return
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber of %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(self.key(suffix_or_glob), on_sample)
        with self._lock:
            self._entities.append(sub)
        return sub

    def declare_liveliness(self, name: str) -> zenoh.LivelinessToken:
        """Declare the liveliness token ``epuck/<robot>/alive/<name>``."""
        token = self.session.liveliness().declare_token(self.key(f"alive/{name}"))
        with self._lock:
            self._entities.append(token)
        return token

    def watch_liveliness(
        self, name: str, on_change: Callable[[bool], None]
    ) -> zenoh.Subscriber[None]:
        """Call ``on_change(True)`` when ``alive/<name>`` appears (also if already present) and
        ``on_change(False)`` when it disappears."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                on_change(sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher of %s failed", name)

        sub = self.session.liveliness().declare_subscriber(
            self.key(f"alive/{name}"), on_sample, history=True
        )
        with self._lock:
            self._entities.append(sub)
        return sub

    def watch_liveliness_all(
        self, on_change: Callable[[str, bool], None]
    ) -> zenoh.Subscriber[None]:
        """Call ``on_change(name, alive)`` for every ``alive/<name>`` token of this robot."""
        prefix = self.key("alive") + "/"

        def on_sample(sample: zenoh.Sample) -> None:
            key_text = str(sample.key_expr)
            name = key_text[len(prefix):] if key_text.startswith(prefix) else key_text
            try:
                on_change(name, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher of %s failed", key_text)

        sub = self.session.liveliness().declare_subscriber(
            self.key("alive/**"), on_sample, history=True
        )
        with self._lock:
            self._entities.append(sub)
        return sub

    def drain(self, timeout: float = 5.0, name: str = "recorder") -> bool:
        """Wait until ``name`` (the recorder) has handled everything this bus published so far.

        Closing a session drops whatever is still queued (measured: a session closed right after
        50 000 puts delivered 17 596 of them to a slow subscriber). The query carries this bus's
        per-suffix ``published`` counts; the ``epuck/<robot>/sync/<name>`` queryable (see
        :meth:`serve_drain`) replies once its own counts have caught up. Returns False when
        nobody confirmed within ``timeout``, and at once while no such queryable is known to
        this session (its declaration takes a moment to arrive after either side connects).
        Call it before :meth:`close` in every node.
        """
        with self._lock:
            counts = dict(self.published)
        payload = json.dumps({"source": self.source, "published": counts}).encode()
        replies = self.session.get(self.key(f"sync/{name}"), payload=payload, timeout=timeout)
        return any(reply.ok is not None for reply in replies)

    def serve_drain(
        self,
        name: str = "recorder",
        wait_for: Callable[[dict[str, int], float], bool] | None = None,
        timeout: float = 5.0,
    ) -> Any:
        """Declare the ``sync/<name>`` queryable that :meth:`drain` waits for.

        ``wait_for(published_counts, timeout)`` (the recorder's) blocks until those counts have
        been handled and returns whether they were; without it the reply only proves the puts
        reached this process.
        """

        def on_query(query: Any) -> None:
            try:
                counts: dict[str, int] = {}
                if query.payload is not None:
                    counts = json.loads(query.payload.to_bytes() or b"{}").get("published", {})
                if wait_for is not None and not wait_for(counts, timeout):
                    return  # no reply: the caller's drain() reports False
                query.reply(self.key(f"sync/{name}"), b"{}")
            except Exception:
                log.exception("drain query failed")

        queryable = self.session.declare_queryable(self.key(f"sync/{name}"), on_query)
        with self._lock:
            self._entities.append(queryable)
        return queryable

    def close(self) -> None:
        """Undeclare everything and close the session (if this bus owns it); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = list(self._entities) + list(self._publishers.values())
            self._entities.clear()
            self._publishers.clear()
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()


def is_replayed(sample: zenoh.Sample) -> bool:
    """True if ``sample`` carries the :data:`REPLAYED` attachment."""
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == REPLAYED


@contextlib.contextmanager
def open_bus(
    config: zenoh.Config, robot: str = "epuck", *, source: str = "bus", user_config: bool = False
) -> Iterator[Bus]:
    """Context manager: a :class:`Bus` on a fresh session, always closed on exit."""
    bus = Bus.open(config, robot, source=source, user_config=user_config)
    try:
        yield bus
    finally:
        bus.close()


# ---------------------------------------------------------------------- spawnable test endpoint


def wait_for_subscriber(publisher: zenoh.Publisher, timeout: float = 5.0) -> bool:
    """Wait until a publisher has a matching subscriber (connections take a few ms to settle)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = publisher.matching_status
        if getattr(status, "matching", status) is True:
            return True
        time.sleep(0.005)
    return False


def echo_node(
    locator: str,
    robot: str,
    in_suffix: str,
    out_suffix: str,
    ready: Any,
    stop: Any,
    listen: bool = False,
) -> None:
    """Spawn target for tests and benchmarks: republish every payload of ``in_suffix`` unchanged on
    ``out_suffix`` until ``stop`` (an Event) is set. ``ready`` (an Event) is set once subscribed.

    Connects to ``locator`` (or listens on it with ``listen=True``); the session is closed on exit.
    """
    endpoint = Endpoint(locator)
    config = endpoint.listen_config() if listen else endpoint.connect_config()
    with open_bus(config, robot, source="echo") as bus:
        pub = bus.publisher(out_suffix)

        def on_raw(_key: str, data: bytes) -> None:
            pub.put(data)

        bus.subscribe(in_suffix, on_raw)
        bus.declare_liveliness("echo")
        ready.set()
        while not stop.is_set():  # poll: a waiter killed inside Event.wait deadlocks set()
            time.sleep(0.02)


