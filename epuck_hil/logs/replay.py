"""Bus replay of a run's log: republish its bus messages with their timing.

:class:`Replayer` is an iterator over the log's bus messages (topics ``epuck/<robot>/…``, file
order) that waits until each one is due: the original spacing divided by ``speed`` (``speed=0``:
no waiting at all). Clock and sleep are injected, so tests never sleep. :func:`publish_replay`
puts what it yields on a :class:`~epuck_hil.bus.Bus` (optionally under another robot name),
every message with the Zenoh attachment ``b"replayed"`` (nodes never act on such a message),
and, when a subscriber serves ``sync/<name>``, waits until it has everything before the session
is closed (closing a session drops whatever is still queued). :func:`live_links` tells which
robots have a live link, so that the CLI leaves their :data:`ACTUATING` keys out unless asked.
The other use of a recorded run, re-driving a robot, is :mod:`epuck_hil.logs.redrive`.
"""

from __future__ import annotations

import contextlib
import fnmatch
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from epuck_hil import messages
from epuck_hil.logs.reader import LogMessage, RunLog

__all__ = [
    "ACTUATING",
    "ReplayError",
    "ReplayItem",
    "Replayer",
    "actuating_keys",
    "bus_messages",
    "drain_within",
    "live_links",
    "publish_replay",
    "renamed_key",
    "wait_for_liveliness",
]

NS_PER_S = 1_000_000_000


class ReplayError(Exception):
    """A log that cannot be replayed the way asked (no bus messages, no wheel commands…)."""


# ------------------------------------------------------------------------------ bus replay


ACTUATING = ("cmd/wheels", "job/request")
"""Key suffixes that move a robot or start a job: left out of a replay onto a robot whose link is
alive unless asked for (``--actuate``)."""


def _topic_matches(topic: str, suffix: str | None, globs: Sequence[str] | None) -> bool:
    if suffix is None:
        return False
    if not globs:
        return True
    return any(fnmatch.fnmatchcase(suffix, g) or fnmatch.fnmatchcase(topic, g) for g in globs)


def _matches(msg: LogMessage, globs: Sequence[str] | None) -> bool:
    return _topic_matches(msg.topic, msg.suffix, globs)


def bus_messages(log: RunLog, topics: Sequence[str] | None = None) -> list[LogMessage]:
    """The log's bus messages (topics ``epuck/<robot>/…``; ``/viz/*`` is left out), file order.

    ``topics`` are shell-style globs matched against the key suffix (``link/*``, ``cmd/wheels``)
    or the whole topic (``epuck/*/exec/**``); without them every bus message is kept. Payloads that
    failed validation when recorded are kept too: a replay shows the run as it was.
    """
    ids = log.channel_ids(lambda c: _topic_matches(c.topic, c.suffix, topics))
    return list(log.iter_messages(ids))


def renamed_key(topic: str, robot: str | None) -> str:
    """``epuck/<old>/<suffix>`` → ``epuck/<robot>/<suffix>`` (unchanged when ``robot`` is None)."""
    parts = messages.split_key(topic)
    if parts is None:
        raise ReplayError(f"{topic!r} is not a bus key epuck/<robot>/<suffix>")
    if robot is None:
        return topic
    return messages.key(robot, parts[1])


@dataclass(frozen=True, slots=True)
class ReplayItem:
    """One message to publish now: the log message, the key to publish it on, when it was."""

    message: LogMessage
    key: str
    offset_s: float
    """Seconds after the first replayed message, in the original run."""
    loop: int
    """Pass number (0 for the first)."""
    late_s: float
    """How late it is yielded against its (scaled) due time; 0 when on time or ``speed=0``."""


class Replayer:
    """Iterator over a log's bus messages at their original pace scaled by ``speed``.

    The message ``k`` of a pass is due ``(log_time_k − log_time_0) / speed`` seconds after the
    pass started; the iterator calls ``sleep`` until then (``speed=0``: never sleeps). With
    ``loop`` the log is replayed again and again (``loops`` passes, None = forever), each pass
    starting ``loop_gap_s / speed`` after the previous one's last message. ``stop()`` returning
    True ends the iteration before the next message. ``robot`` renames every key to that robot;
    messages whose (renamed) key is in ``exclude`` are left out. A :class:`RunLog` is streamed
    from its file on every pass (memory does not grow with the log).
    """

    def __init__(
        self,
        log: RunLog | Sequence[LogMessage],
        *,
        speed: float = 1.0,
        loop: bool = False,
        loops: int | None = None,
        loop_gap_s: float = 1.0,
        topics: Sequence[str] | None = None,
        robot: str | None = None,
        exclude: Collection[str] = (),
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        stop: Callable[[], bool] | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed must be a finite number ≥ 0, got {speed!r}")
        if robot is not None:
            messages.key(robot, "x")  # validates the name
        self.robot = robot
        excluded = frozenset(exclude)
        self._log: RunLog | None = None
        self._list: list[LogMessage] = []
        counts: Counter[str] = Counter()
        times: list[int] = []
        if isinstance(log, RunLog):
            self._log = log
            chosen = [c for c in log.channels if c.count
                      and _topic_matches(c.topic, c.suffix, topics)
                      and renamed_key(c.topic, robot) not in excluded]
            self._ids = frozenset(c.id for c in chosen)
            for c in chosen:
                counts[renamed_key(c.topic, robot)] += c.count
                times += [t for t in (c.first_log_time, c.last_log_time) if t is not None]
        else:
            self._list = [m for m in log if _matches(m, topics)
                          and renamed_key(m.topic, robot) not in excluded]
            self._ids = frozenset()
            counts.update(renamed_key(m.topic, robot) for m in self._list)
            times = [m.log_time for m in self._list]
        if not counts:
            raise ReplayError("nothing to replay: the log has no bus messages"
                              + (f" matching {', '.join(topics)}" if topics else ""))
        self._counts = counts
        self._span_ns = max(times) - min(times) if times else 0
        self.speed = float(speed)
        self.passes = None if loop and loops is None else (max(1, loops) if loop and loops else 1)
        self.loop_gap_s = loop_gap_s
        self._clock = clock
        self._sleep = sleep
        self._stop = stop or (lambda: False)
        self.max_late_s = 0.0
        """The latest any message was yielded against its due time (a measure of overload)."""

    @property
    def span_s(self) -> float:
        """Seconds from the first to the last replayed message in the original run."""
        return self._span_ns / NS_PER_S

    def expected_counts(self) -> Counter[str]:
        """Messages per published key in one pass."""
        return Counter(self._counts)

    def _one_pass(self) -> Iterator[tuple[LogMessage, str]]:
        source: Iterable[LogMessage] = (self._log.iter_messages(self._ids)
                                        if self._log is not None else self._list)
        for msg in source:
            yield msg, renamed_key(msg.topic, self.robot)

    def __iter__(self) -> Iterator[ReplayItem]:
        start = self._clock()
        first: int | None = None
        n = 0
        while self.passes is None or n < self.passes:
            last_due = start
            for msg, key in self._one_pass():
                if self._stop():
                    return
                if first is None:
                    first = msg.log_time
                offset = (msg.log_time - first) / NS_PER_S
                late = 0.0
                if self.speed > 0:
                    due = start + max(0.0, offset) / self.speed
                    last_due = max(last_due, due)
                    wait = due - self._clock()
                    if wait > 0:
                        self._sleep(wait)
                    late = max(0.0, self._clock() - due)
                    self.max_late_s = max(self.max_late_s, late)
                yield ReplayItem(msg, key, offset, n, late)
            n += 1
            if self.speed > 0:
                start = last_due + self.loop_gap_s / self.speed
                wait = start - self._clock()
                if (self.passes is None or n < self.passes) and wait > 0 and not self._stop():
                    self._sleep(wait)
            else:
                start = self._clock()


def wait_for_liveliness(bus: Any, name: str, timeout: float) -> bool:
    """Wait until the token ``epuck/<robot>/alive/<name>`` exists on ``bus``; False on timeout."""
    seen = threading.Event()

    def on_change(alive: bool) -> None:
        if alive:
            seen.set()

    sub = bus.watch_liveliness(name, on_change)
    try:
        return seen.wait(timeout)
    finally:
        with contextlib.suppress(Exception):
            sub.undeclare()


def live_links(bus: Any, robots: Iterable[str], timeout: float = 2.0) -> list[str]:
    """The robots among ``robots`` whose link is alive on ``bus``'s network (their
    ``epuck/<robot>/alive/link`` liveliness token exists), asked with one liveliness query each."""
    alive = []
    for robot in sorted(set(robots)):
        replies = bus.session.liveliness().get(messages.key(robot, "alive/link"),
                                               timeout=timeout)
        if any(getattr(reply, "ok", None) is not None for reply in replies):
            alive.append(robot)
    return alive


def actuating_keys(replayer_keys: Iterable[str], robots: Collection[str]) -> list[str]:
    """The keys among ``replayer_keys`` that would move one of ``robots`` or start a job on it."""
    out = []
    for key in replayer_keys:
        parts = messages.split_key(key)
        if parts is not None and parts[0] in robots and parts[1] in ACTUATING:
            out.append(key)
    return out


def drain_within(bus: Any, name: str, timeout: float, *, poll_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> bool:
    """``bus.drain(name=name)`` asked again until it confirms or ``timeout`` has passed: a
    drain answers False at once while the ``sync/<name>`` queryable is not yet known to the
    session (its declaration arrives a moment after either side connects)."""
    deadline = clock() + timeout
    while not bus.drain(max(deadline - clock(), poll_s), name=name):
        if clock() + poll_s >= deadline:
            return False
        sleep(poll_s)
    return True


def publish_replay(
    replayer: Replayer,
    bus: Any,
    *,
    drain: str | None = None,
    drain_timeout: float = 10.0,
    on_item: Callable[[ReplayItem], None] | None = None,
) -> tuple[Counter[str], bool | None]:
    """Publish what ``replayer`` yields on ``bus``'s session, every message marked as replayed;
    return (counts per key, drained).

    Keys of other robots than ``bus.robot`` go out through extra :class:`~epuck_hil.bus.Bus`
    wrappers on the same session. With ``drain`` set, waits (per robot) until the subscriber that
    serves ``epuck/<robot>/sync/<drain>`` confirms it has every message: ``drained`` is True when
    every robot confirmed, False when one did not, None when not asked.
    """
    from epuck_hil.bus import Bus

    buses: dict[str, Any] = {bus.robot: bus}
    counts: Counter[str] = Counter()
    try:
        for item in replayer:
            robot, suffix = messages.split_key(item.key) or (bus.robot, item.key)
            target = buses.get(robot)
            if target is None:
                target = buses[robot] = Bus(bus.session, robot, source="replay",
                                            owns_session=False)
            target.publish_raw(suffix, item.message.data, replayed=True)
            counts[item.key] += 1
            if on_item is not None:
                on_item(item)
        drained: bool | None = None
        if drain is not None:
            drained = all(drain_within(b, drain, drain_timeout) for b in buses.values())
    finally:
        for robot, extra in buses.items():
            if robot != bus.robot:
                extra.close()
    return counts, drained
