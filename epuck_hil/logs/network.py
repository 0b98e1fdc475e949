"""The multi-robot recorder of ``epuck-hil record``: one :class:`Recorder` per robot of a network.

A :class:`NetworkRecorder` subscribes once to every robot's keys (``epuck/*/**``, or the named
robots') and their liveliness tokens on a :class:`epuck_hil.bus.NetworkBusInterface`. The first
message of a robot starts that robot's :class:`~epuck_hil.logs.recorder.Recorder` (split per job,
as ``run --serve`` records: ``<log-dir>/<utc>-<robot>.mcap``, one file per robot per job), which
is attached to a :class:`RobotTap`: the per-robot view of the shared subscriptions that
:meth:`Recorder.attach` takes for a bus. So every file holds one robot's keys only, with the
channels, ``/viz`` messages and metadata ``run`` writes (``command: record``), and each robot's
``sync/recorder`` is served for the nodes that drain before they close.

One thread flushes every robot's file every ``flush_interval`` (0.1 s; :meth:`Recorder.tick`),
not a thread per robot: a standing fleet's recorder wakes ten times a second whatever its size.

A write error (disk full) of any robot's file is reported once through ``on_error``; the
recorder of that robot stops writing (what reached its file stays recoverable), the others go on
until :meth:`NetworkRecorder.close`, which finishes every file and raises the first error.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from epuck_hil.bus import NetworkBusInterface
from epuck_hil.logs.format import FLUSH_INTERVAL_S
from epuck_hil.logs.recorder import (
    Recorder,
    RecorderError,
    default_log_path,
)

log = logging.getLogger(__name__)

RawHandler = Callable[[str, bytes], None]
LivelinessHandler = Callable[[str, bool], None]


class _Handle:
    """An undeclarable registration (idempotent)."""

    def __init__(self, undo: Callable[[], None]) -> None:
        self._undo: Callable[[], None] | None = undo

    def undeclare(self) -> None:
        """Remove the registration once."""
        undo, self._undo = self._undo, None
        if undo is not None:
            undo()


class RobotTap:
    """One robot's share of a network recorder's subscriptions, shaped like the part of a
    :class:`epuck_hil.bus.Bus` that :meth:`Recorder.attach` uses (``robot``, ``subscribe("**")``,
    ``watch_liveliness_all``, ``serve_drain``)."""

    def __init__(self, robot: str, owner: NetworkRecorder) -> None:
        self.robot = robot
        self._owner = owner
        self._handlers: list[RawHandler] = []
        self._watchers: list[LivelinessHandler] = []

    def subscribe(self, suffix_or_glob: str, handler: RawHandler, **_options: Any) -> _Handle:
        """Every message of this robot (``"**"`` only: the recorder takes everything)."""
        if suffix_or_glob != "**":
            raise ValueError(f"a robot tap serves '**' only, not {suffix_or_glob!r}")
        self._handlers.append(handler)
        return _Handle(lambda: self._handlers.remove(handler))

    def watch_liveliness_all(self, on_change: LivelinessHandler) -> _Handle:
        """This robot's liveliness tokens; the ones present now are reported at once."""
        self._owner._add_watcher(self, on_change)
        return _Handle(lambda: self._watchers.remove(on_change))

    def serve_drain(self, name: str = "recorder",
                    wait_for: Callable[[dict[str, int], float], bool] | None = None,
                    timeout: float = 5.0) -> Any:
        """Serve ``epuck/<robot>/sync/<name>`` on the network's session."""
        net = self._owner.net
        if net is None:
            raise RuntimeError("the network recorder is not attached")
        return net.robot_bus(self.robot).serve_drain(name, wait_for, timeout)

    def deliver(self, key: str, data: bytes) -> None:
        """Hand one message to the recorder's handler."""
        for handler in list(self._handlers):
            handler(key, data)

    def notify(self, name: str, alive: bool) -> None:
        """Hand one liveliness change to the recorder's watcher (owner's lock held)."""
        for watcher in list(self._watchers):
            try:
                watcher(name, alive)
            except Exception:
                log.exception("liveliness watcher of %s failed", self.robot)


class NetworkRecorder:
    """Record every robot of a network (or ``robots`` only) into per-robot, per-job logs.

    ``on_open(robot, path)`` is called when a robot's file opens (its first message, then each
    job); ``on_error(text)`` once, at the first write error. ``recorder_options`` go to every
    :class:`Recorder` (tests: ``flush_interval``, ``clock_ns``).
    """

    def __init__(
        self,
        log_dir: str | Path,
        *,
        robots: Sequence[str] = (),
        metadata: Mapping[str, Any] | None = None,
        on_open: Callable[[str, Path], None] | None = None,
        on_error: Callable[[str], None] | None = None,
        recorder_options: Mapping[str, Any] | None = None,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.robots = tuple(dict.fromkeys(robots))
        self.metadata = {"command": "record", **(metadata or {})}
        self.error: str | None = None
        """The first write error (its one line), or None."""
        self._on_open = on_open
        self._on_error = on_error
        self._options = dict(recorder_options or {})
        self._flush_interval = float(self._options.pop("flush_interval", FLUSH_INTERVAL_S))
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        self._lock = threading.RLock()
        self._recorders: dict[str, Recorder] = {}
        self._taps: dict[str, RobotTap] = {}
        self._failed: set[str] = set()  # robots whose first file could not be opened
        self._tokens: dict[str, dict[str, bool]] = {}
        self._subscriptions: list[Any] = []
        self._closed = False
        self._error_lock = threading.Lock()  # on_error comes with a recorder's lock held
        self.net: NetworkBusInterface | None = None

    # --------------------------------------------------------------------------- wiring

    def attach(self, net: NetworkBusInterface) -> None:
        """Subscribe to the robots' messages and liveliness on ``net``."""
        self.net = net
        self._subscriptions += list(net.watch_robots(self._on_liveliness, self.robots))
        self._subscriptions += list(net.subscribe_robots(self._on_message, self.robots))

    def _add_watcher(self, tap: RobotTap, on_change: LivelinessHandler) -> None:
        with self._lock:
            tap._watchers.append(on_change)
            present = [n for n, up in self._tokens.get(tap.robot, {}).items() if up]
            for name in present:
                on_change(name, True)

    def _on_liveliness(self, robot: str, name: str, alive: bool) -> None:
        with self._lock:
            self._tokens.setdefault(robot, {})[name] = alive
            tap = self._taps.get(robot)
            if tap is not None and not self._closed:
                tap.notify(name, alive)

    def _on_message(self, robot: str, key: str, data: bytes) -> None:
        tap = self._taps.get(robot)
        if tap is None:
            tap = self._start(robot)
            if tap is None:
                return
        tap.deliver(key, data)

    def _start(self, robot: str) -> RobotTap | None:
        """The robot's first message: open its recorder and attach it (once)."""
        with self._lock:
            tap = self._taps.get(robot)
            if tap is not None or self._closed or robot in self._failed:
                return tap
            if self.robots and robot not in self.robots:
                return None
            path = default_log_path(self.log_dir, robot)
            try:
                recorder = Recorder(
                    path, robot, self.metadata, split_jobs=True, flush_interval=None,
                    path_factory=lambda: default_log_path(self.log_dir, robot),
                    on_rotate=lambda _old, new: self._opened(robot, new),
                    on_error=self._failed_write, **self._options)
            except (RecorderError, OSError, ValueError) as err:
                self._failed.add(robot)
                self._failed_write(str(err) if isinstance(err, RecorderError)
                                   else f"cannot write the log {path}: {err}")
                return None
            tap = RobotTap(robot, self)
            recorder.attach(tap)
            self._recorders[robot] = recorder
            self._taps[robot] = tap
            if self._flusher is None:
                self._flusher = threading.Thread(target=self._flush_loop, name="mcap-flush",
                                                 daemon=True)
                self._flusher.start()
        self._opened(robot, path)
        return tap

    def _flush_loop(self) -> None:
        """Every robot's periodic flush, from one thread, until :meth:`close`."""
        done: set[str] = set()  # robots whose recorder failed: not flushed again
        while not self._stop.wait(self._flush_interval):
            with self._lock:
                recorders = [(r, rec) for r, rec in self._recorders.items() if r not in done]
            for robot, recorder in recorders:
                if not recorder.tick():
                    done.add(robot)

    def _opened(self, robot: str, path: Path) -> None:
        if self._on_open is not None:
            try:
                self._on_open(robot, path)
            except Exception:
                log.exception("on_open handler failed")

    def _failed_write(self, text: str) -> None:
        with self._error_lock:
            first = self.error is None
            if first:
                self.error = text
        if first and self._on_error is not None:
            try:
                self._on_error(text)
            except Exception:
                log.exception("recorder error handler failed")

    # ---------------------------------------------------------------------------- state

    def recorder(self, robot: str) -> Recorder | None:
        """The recorder of ``robot``, once its first message came."""
        with self._lock:
            return self._recorders.get(robot)

    @property
    def recorded_robots(self) -> list[str]:
        """The robots being recorded, in the order their first message came."""
        with self._lock:
            return list(self._recorders)

    @property
    def paths(self) -> dict[str, list[Path]]:
        """Per robot, the files written (the newest ``PATHS_KEPT`` of each)."""
        with self._lock:
            return {robot: list(rec.paths) for robot, rec in self._recorders.items()}

    def close(self, summary: Mapping[str, Any] | None = None) -> dict[str, list[Path]]:
        """Stop listening, then finish every robot's file (``summary`` in its metadata); returns
        :attr:`paths`. Raises :class:`RecorderError` with the first write error, after every
        file was closed; idempotent."""
        subscriptions, self._subscriptions = self._subscriptions, []
        for sub in subscriptions:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with self._lock:
            self._closed = True
            recorders = list(self._recorders.values())
            flusher = self._flusher
        self._stop.set()
        if flusher is not None and flusher is not threading.current_thread():
            flusher.join(timeout=2.0)
        for recorder in recorders:
            try:
                if summary is not None:
                    recorder.add_metadata({"summary": {**summary,
                                                       "recorded": dict(recorder.counts)}})
                recorder.close()
            except RecorderError as err:
                self._failed_write(str(err))
        if self.error is not None:
            raise RecorderError(self.error)
        return self.paths
