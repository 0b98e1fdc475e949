"""The MCAP recorder: every message on ``epuck/<robot>/**`` into one crash-safe MCAP file.

One channel per key (topic = the key, message encoding ``json``, schema ``epuck_hil.<Type>``
encoded as ``jsonschema``), log time at receipt, publish time from the payload's ``t_ns`` when it
has one, a per-channel sequence number. Derived Foxglove channels: ``/viz/scene``
(``foxglove.SceneUpdate``: the demonstration, learned and executed paths), ``/viz/pose``
(``foxglove.PoseInFrame``) and ``/viz/log`` (``foxglove.Log``: faults, link state changes,
liveliness). Metadata records named ``epuck_hil`` hold the job, parameters, seed and versions.

Crash safety: 64 KiB chunks, and a thread that calls ``flush()`` every 0.1 s (``flush_interval``;
None: the owner calls :meth:`Recorder.tick` that often, as one thread does for every robot of
:class:`~epuck_hil.logs.network.NetworkRecorder`), so a ``kill -9``
loses at most the last ~0.1 s (what was written survives the process in the page cache), and
``os.fsync`` at most every :data:`FSYNC_INTERVAL_S`, so an OS crash or a power cut loses at most
~1 s; :func:`epuck_hil.logs.recover.recover` salvages such a file.
A clean :meth:`Recorder.close` writes the summary and footer. Writes are serialised by one lock
(Zenoh callbacks run on their own threads); nothing is ever dropped.

Splitting (serve mode): with ``split_jobs`` every job starts a new file when it starts (its request
is the new file's first bus message: a request that comes while another job runs is held until that
job's ``exec/result``, as the learner queues it), and with ``max_file_s`` a file older than that is
closed and a new one started while no job is running. Each file is complete on its own: the run's
metadata, the job's, the last ``link/status`` carried over, and ``previous_log``/``next_log`` names
linking the files of one session. Besides giving every job its own log, this bounds memory: the MCAP
writer keeps one chunk index (~0.6 KiB) per 0.1 s flush until the file is finished, ~20 MiB per
hour. What the recorder keeps across files is bounded too: the newest :data:`PATHS_KEPT` file names
(``paths``; ``files_written`` counts them all), the latched messages and per-key counters.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import errno
import fcntl
import json
import logging
import os
import platform
import re
import threading
import time
import types
import typing
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from importlib import metadata as _importlib_metadata
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

import epuck_hil
from epuck_hil import messages
from epuck_hil.logs.format import (
    CHUNK_SIZE,
    FLUSH_INTERVAL_S,
    FSYNC_INTERVAL_S,
    MALFORMED_METADATA_KEY,
    METADATA_NAME,
    PROFILE,
)
from epuck_hil.messages import MessageError
from epuck_hil.viz import scene as foxglove

log = logging.getLogger(__name__)


PATHS_KEPT = 64
"""Files a recorder remembers in ``paths`` (the newest; a serve-mode daemon writes one per job)."""

_OCTET_STREAM = "application/octet-stream"


_INT = rb"-?(?:0|[1-9][0-9]{0,29})"
_NATURAL = rb"(?:0|[1-9][0-9]{0,29})"
_FLOAT = rb"-?(?:0|[1-9][0-9]{0,19})(?:\.[0-9]{1,30})?(?:[eE][-+]?[0-9]{1,2})?"
_STRING = rb'"(?:[\x20\x21\x23-\x5b\x5d-\x7e]|\\["\\/bfnrt])*"'
_BOOL = rb"(?:true|false)"
_FLOAT_ITEM = (rb"-?(?:0|[1-9][0-9]{0,19})"
               rb"(?:\.[0-9]{1,30}(?:[eE][-+]?[0-9]{1,2})?|[eE][-+]?[0-9]{1,2})")
"""A float as ``json.dumps`` writes one (a fraction or an exponent): it parses as a float, so an
array of them needs no conversion."""


def _float_array(tp: Any) -> bytes | None:
    """The pattern of ``list[float]``, ``list[list[float]]``, … (None for other item types)."""
    (item,) = typing.get_args(tp) or (None,)
    if item is float:
        inner = _FLOAT_ITEM
    elif typing.get_origin(item) is list:
        found = _float_array(item)
        if found is None:
            return None
        inner = found
    else:
        return None
    return rb"\[(?:" + inner + rb"(?:," + inner + rb")*)?\]"


def _same(value: Any) -> Any:
    return value


class CanonicalForm:
    """A fast acceptance test of one flat payload class's bytes as our encoder writes them.

    :func:`epuck_hil.messages.encode` writes every field, in the class's order, compact, with
    plain numbers and ASCII strings. For a class whose fields are all ``int`` (at most a
    ``minimum`` of 0), ``float``, ``bool``, ``str`` or optional ones, the bytes of that shape are
    matched by one regular expression that accepts nothing the validator would refuse: every
    field present once and in order, no unknown field, integers without a fraction, finite
    numbers (at most 20 integer digits and a two-digit exponent), printable-ASCII strings with
    the simple escapes only. Bytes it does not match (another encoder's field order, spaces,
    ``\\u`` escapes, huge numbers, or a malformed payload) go through the full validation, which
    decides. :meth:`of` is None for a class outside that shape.
    """

    def __init__(self, cls: type[Any], pattern: re.Pattern[bytes],
                 converters: list[tuple[str, Callable[[Any], Any]]]) -> None:
        self.cls = cls
        self.pattern = pattern
        self._converters = converters

    @classmethod
    def of(cls, payload: type[Any]) -> CanonicalForm | None:
        """The canonical form of ``payload``'s class, or None if it has none."""
        if getattr(payload, "_check", None) is not None:
            return None
        hints = typing.get_type_hints(payload)
        parts: list[bytes] = []
        converters: list[tuple[str, Callable[[Any], Any]]] = []
        for f in dataclasses.fields(payload):
            tp, meta = hints[f.name], dict(f.metadata)
            optional = False
            args = typing.get_args(tp)
            if typing.get_origin(tp) in (typing.Union, types.UnionType) \
                    and len(args) == 2 and type(None) in args:
                optional, tp = True, next(a for a in args if a is not type(None))
            convert: Callable[[Any], Any]
            if tp is int and meta in ({}, {"minimum": 0}):
                value, convert = (_NATURAL if meta else _INT), int
            elif tp is float and not meta:
                value, convert = _FLOAT, float
            elif tp is bool and not meta:
                value, convert = _BOOL, bool
            elif tp is str and not meta:
                value, convert = _STRING, str
            elif typing.get_origin(tp) is list and not meta \
                    and (array := _float_array(tp)) is not None:
                value, convert = array, _same
            else:
                return None
            if optional:
                value = b"(?:null|" + value + b")"
            name = re.escape(json.dumps(f.name).encode())
            group = b"(" + value + b")" if f.name == "t_ns" else value
            parts.append(name + b":" + group)
            converters.append((f.name, _nullable(convert) if optional else convert))
        pattern = re.compile(rb"\{" + b",".join(parts) + rb"\}")
        return cls(payload, pattern, converters)

    def match(self, data: bytes) -> re.Match[bytes] | None:
        """The match of ``data`` when it is a canonical (hence valid) payload, else None."""
        return self.pattern.fullmatch(data)

    def build(self, data: bytes) -> Any:
        """The message of canonical bytes (:meth:`match` said so): no further checks needed."""
        obj = json.loads(data)
        return self.cls(**{name: convert(obj[name]) for name, convert in self._converters})


def _nullable(convert: Callable[[Any], Any]) -> Callable[[Any], Any]:
    return lambda value: None if value is None else convert(value)


CANONICAL: dict[type[Any], CanonicalForm] = {
    cls: form for cls in messages.KEYS.values() if (form := CanonicalForm.of(cls)) is not None}
"""The payload classes with a :class:`CanonicalForm`."""

RAW_TYPES: frozenset[type[Any]] = frozenset(
    cls for cls in CANONICAL
    if cls not in foxglove.DRAWN_TYPES
    and cls not in (messages.JobRequest, messages.ExecResult, messages.LinkStatus))
"""Canonical payloads written as received, not even parsed (nothing is drawn from them and they
steer no file): only their ``t_ns`` is read, for the publish time."""


class RecorderError(Exception):
    """The log cannot be written (disk full, file-size limit, I/O error); one line, naming the
    file and the reason."""


def _describe_os_error(path: Path, err: OSError) -> str:
    reason = err.strerror or str(err)
    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        reason = "no space left on the device"
    elif err.errno == errno.EFBIG:
        reason = "file too large (file-size limit)"
    elif err.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
        reason = "locked by another process writing it"
    return f"cannot write the log {path}: {reason}"


def package_version(name: str) -> str:
    """Installed version of a distribution, or ``"unknown"``."""
    try:
        return _importlib_metadata.version(name)
    except _importlib_metadata.PackageNotFoundError:
        return "unknown"


def default_log_path(log_dir: str | os.PathLike[str], robot: str = "epuck") -> Path:
    """``<log_dir>/<utc-time>-<robot>.mcap`` (e.g. ``logs/20250101T120000Z-epuck.mcap``)."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(log_dir) / f"{stamp}-{robot}.mcap"


def _metadata_value(value: Any) -> str:
    if isinstance(value, str):
        return value
    return json.dumps(value, separators=(",", ":"), sort_keys=True, default=str)


class Recorder:
    """Write every bus message of one robot into one MCAP file.

    Use :meth:`attach` to subscribe to a :class:`epuck_hil.bus.Bus`, or :meth:`record_message`
    directly (tests, replay). ``counts`` holds messages written per topic (``/viz/*`` included);
    ``malformed`` counts payloads that failed validation (recorded on a schema-less channel).
    ``counts`` is per file; ``paths`` lists the files written, oldest first: every one up to
    :data:`PATHS_KEPT`, then the newest :data:`PATHS_KEPT` (``files_written`` counts them all; see
    the module's "Splitting" for ``split_jobs``, ``max_file_s``, ``path_factory`` and
    ``on_rotate``).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        robot: str = "epuck",
        metadata: Mapping[str, Any] | None = None,
        *,
        chunk_size: int = CHUNK_SIZE,
        flush_interval: float | None = FLUSH_INTERVAL_S,
        compression: str = "zstd",
        clock_ns: Callable[[], int] = time.time_ns,
        split_jobs: bool = False,
        max_file_s: float | None = None,
        path_factory: Callable[[], Path] | None = None,
        on_rotate: Callable[[Path, Path], None] | None = None,
        on_error: Callable[[str], None] | None = None,
    ) -> None:
        messages.key(robot, "x")  # validates the robot name
        if max_file_s is not None and max_file_s <= 0:
            raise ValueError("max_file_s must be positive (or None: never split by age)")
        self.path = Path(path)
        self.paths: list[Path] = []
        self.files_written = 0
        self.robot = robot
        self.counts: Counter[str] = Counter()
        self.malformed = 0
        self._received: Counter[str] = Counter()  # per key, valid or not, over all files
        self.metadata: dict[str, str] = {}
        self._clock_ns = clock_ns
        self._lock = threading.RLock()
        self._prefix = f"{messages.KEY_ROOT}/{robot}/"
        self._closed = False
        self._subscriptions: list[Any] = []
        self._chunk_size = chunk_size
        self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                             "none": CompressionType.NONE}[compression]
        self._split_jobs = split_jobs
        self._max_file_s = max_file_s
        self._path_factory = path_factory or (lambda: default_log_path(self.path.parent, robot))
        self._on_rotate = on_rotate
        self._on_error = on_error
        self.error: str | None = None
        """Set once a write failed (the message of :class:`RecorderError`); nothing is written
        after it, :meth:`close` raises it, and ``on_error`` was called with it."""
        self._job_open: str | None = None  # the job in progress (between request and result)
        # requests that came while a job ran (the learner queues them), with their result if
        # it came before their turn; bounded like the learner's memory of jobs
        self._queued_jobs: OrderedDict[str, list[tuple[str, bytes]]] = OrderedDict()
        self._latched: dict[str, bytes] = {}  # key -> last payload, repeated in each new file
        self._viz = foxglove.VizListener()  # the /viz channels, carried across files
        self._base_metadata: dict[str, Any] = {
            "robot": robot,
            "epuck_hil_version": epuck_hil.__version__,
            "zenoh_version": package_version("eclipse-zenoh"),
            "mcap_version": package_version("mcap"),
            "python_version": platform.python_version(),
        }
        self._base_metadata.update({k: v for k, v in (metadata or {}).items() if v is not None})
        try:
            self._open_file(self.path, {})
            self._writer.flush()
            self._file.flush()
        except OSError as err:  # disk full at start: no empty file left claiming to be a log
            self._discard_file()
            raise RecorderError(_describe_os_error(self.path, err)) from err
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if flush_interval is not None:
            self._flusher = threading.Thread(
                target=self._flush_loop, args=(flush_interval,), name="mcap-flush", daemon=True
            )
            self._flusher.start()

    # ------------------------------------------------------------------------------ lifecycle

    def _open_file(self, path: Path, extra: Mapping[str, Any]) -> None:
        """Start a new MCAP file at ``path`` with fresh per-file state (lock held or init)."""
        self.path = path
        self.paths.append(path)
        self.files_written += 1
        del self.paths[:-PATHS_KEPT]  # a serve-mode daemon writes one file per job
        self.counts = Counter()
        self.metadata = {}
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequences: Counter[int] = Counter()
        self._opened_mono = time.monotonic()
        self._synced_mono = -float("inf")  # the first flush syncs
        self._unsynced = False  # written out since the last fsync
        self._dirty = True  # written since the last flush (a flush with nothing new is skipped)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
        self._file: IO[bytes] = os.fdopen(fd, "wb")  # closed in _finish_file()
        # readers (info, plot, recover) test this lock to tell a log being written; truncate
        # only once it is ours
        self._locked = False
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._locked = True
        self._file.truncate(0)
        self._writer = Writer(self._file, chunk_size=self._chunk_size,
                              compression=self._compression, enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library=f"epuck-hil/{epuck_hil.__version__}")
        started = {"started_utc": _dt.datetime.now(_dt.UTC).isoformat()}
        self.add_metadata({**self._base_metadata, **started, **extra})

    def _write_held(self) -> None:
        """Requests still queued at close (their job never started) go into the last file:
        nothing received is dropped (lock held)."""
        now = self._clock_ns()
        for held in self._queued_jobs.values():
            for key, data in held:
                cls = messages.KEYS[key[len(self._prefix):]]
                self._write(key, messages.schema_name(cls), data, now, now)
        self._queued_jobs.clear()

    def _discard_file(self) -> None:
        """Close and delete a file whose start could not be written (lock held or init)."""
        file = getattr(self, "_file", None)
        if file is not None:
            with contextlib.suppress(OSError):
                file.close()
        if getattr(self, "_locked", False):  # never another writer's file
            with contextlib.suppress(OSError):
                self.path.unlink()

    def _fail(self, err: OSError) -> None:
        """A write failed: stop writing, remember why, tell ``on_error`` once (lock held)."""
        if self.error is not None:
            return
        self.error = _describe_os_error(self.path, err)
        log.debug("%s", self.error)  # on_error (the supervisor) says it, once
        if self._on_error is not None:
            try:
                self._on_error(self.error)
            except Exception:
                log.exception("recorder error handler failed")

    def _finish_file(self) -> None:
        """Summary, footer, fsync and close of the current file (lock held)."""
        try:
            self._writer.finish()
            self._file.flush()
            with contextlib.suppress(OSError):
                os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def rotate(self, path: Path | None = None, metadata: Mapping[str, Any] | None = None) -> Path:
        """Finish the current file and continue in a new one (``path_factory()`` by default).

        The finished file gets ``next_log`` and the new one ``previous_log`` (file names), the
        run's metadata plus ``metadata``, and the latched messages (the last ``link/status``).
        Returns the new file's path. Messages arriving meanwhile wait for the lock; none is lost.
        A path among ``paths`` (the newest :data:`PATHS_KEPT` files) raises :class:`ValueError`.
        """
        with self._lock:
            if self._closed:
                raise ValueError("the recorder is closed")
            if self.error is not None:
                raise RecorderError(self.error)
            try:
                old, new = self._switch_locked(Path(path) if path is not None else None,
                                               metadata or {}, self._clock_ns())
            except OSError as err:
                self._fail(err)
                raise RecorderError(self.error) from err
        if self._on_rotate is not None:
            self._on_rotate(old, new)
        return new

    def _maybe_split_by_age(self) -> None:
        """Start a new file when the current one is older than ``max_file_s`` and no job runs."""
        if self._max_file_s is None:
            return
        with self._lock:
            due = (not self._closed and self.error is None and self._job_open is None
                   and time.monotonic() - self._opened_mono >= self._max_file_s)
        if due:
            self.rotate()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def attach(self, bus: Any) -> None:
        """Subscribe to ``epuck/<robot>/**`` and the liveliness tokens on a :class:`Bus`.

        The subscription uses a plain callback (runs on Zenoh's thread, never drops). Also serves
        ``sync/recorder`` so that nodes can :meth:`~epuck_hil.bus.Bus.drain` before closing.
        """
        if bus.robot != self.robot:
            raise ValueError(f"bus robot {bus.robot!r} is not the recorder's {self.robot!r}")
        self._subscriptions.append(bus.subscribe("**", self._on_bus_message))
        self._subscriptions.append(bus.watch_liveliness_all(self._on_liveliness))
        # a node calls bus.drain() before closing its session: the reply proves we have it all
        self._subscriptions.append(bus.serve_drain("recorder", self.wait_for_counts))

    def _on_bus_message(self, key: str, data: bytes) -> None:
        self.record_message(key, data, self._clock_ns())

    def _on_liveliness(self, name: str, alive: bool) -> None:
        now = self._clock_ns()
        with self._lock:
            if not self._closed and self.error is None:
                try:
                    self._write_derived(self._viz.on_liveliness(name, alive, now))
                except OSError as err:
                    self._fail(err)

    def wait_for_counts(self, published: Mapping[str, int], timeout: float = 5.0) -> bool:
        """Block until at least ``published[suffix]`` messages of each key suffix are recorded."""
        deadline = time.monotonic() + timeout
        keys = {messages.key(self.robot, suffix): n for suffix, n in published.items()}
        while True:
            with self._lock:
                behind = any(self._received[k] < n for k, n in keys.items())
            if not behind:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)

    def flush(self) -> None:
        """Finish the chunk in progress and write it out, and ``fsync`` the file unless it was
        synced less than :data:`FSYNC_INTERVAL_S` ago (nothing to do when nothing was written
        since the last flush and fsync)."""
        with self._lock:
            if self._closed or self.error is not None:
                return
            if self._dirty:
                self._dirty = False
                self._unsynced = True
                try:
                    self._writer.flush()
                    self._file.flush()
                except OSError as err:
                    self._fail(err)
                    return
            now = time.monotonic()
            if not self._unsynced or now - self._synced_mono < FSYNC_INTERVAL_S:
                return
            self._unsynced = False
            self._synced_mono = now
            fd = self._file.fileno()
        try:  # fsync outside the lock: writers keep going
            os.fsync(fd)
        except OSError as err:
            if err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EIO):
                with self._lock:
                    self._fail(err)

    def tick(self) -> bool:
        """The periodic work (:meth:`flush`, and a split by age when due); False once it should
        not be called again (a write failed, or the file is gone)."""
        try:
            self.flush()
            self._maybe_split_by_age()
        except RecorderError:
            return False  # on_error was told
        except Exception:  # the file may be gone; keep the daemon alive, say so once
            log.exception("periodic MCAP flush failed")
            return False
        return True

    def _flush_loop(self, interval: float) -> None:
        while not self._stop.wait(interval):
            if not self.tick():
                return

    def close(self) -> None:
        """Stop the flush thread, write the summary and footer, fsync and close; idempotent.

        Raises :class:`RecorderError` when the log could not be written (then or before); the
        file is closed all the same, and what reached the disk is recoverable.
        """
        self._stop.set()
        if self._flusher is not None and threading.current_thread() is not self._flusher:
            self._flusher.join(timeout=2.0)
        for sub in self._subscriptions:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subscriptions.clear()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self.error is None:
                try:
                    self._write_held()
                    self._finish_file()
                except OSError as err:
                    self._fail(err)
            else:
                with contextlib.suppress(OSError):
                    self._file.close()
            error = self.error
        if error is not None:
            raise RecorderError(error)

    # ------------------------------------------------------------------------------ metadata

    def add_metadata(self, values: Mapping[str, Any]) -> None:
        """Merge ``values`` into the run's metadata and write an ``epuck_hil`` metadata record.

        Readers merge the records in file order (later values win). Non-string values are stored
        as JSON.
        """
        update = {k: _metadata_value(v) for k, v in values.items() if v is not None}
        with self._lock:
            if self._closed or not update or self.error is not None:
                return
            self.metadata.update(update)
            self._dirty = True
            try:
                self._writer.add_metadata(METADATA_NAME, dict(self.metadata))
            except OSError as err:
                self._fail(err)

    def _fill_metadata(self, values: Mapping[str, Any]) -> None:
        missing = {k: v for k, v in values.items() if v is not None and k not in self.metadata}
        if missing:
            self.add_metadata(missing)

    # ---------------------------------------------------------------------------- channels

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._writer.register_schema(name, encoding, data)
        return sid

    def _channel_id(self, topic: str, kind: str) -> int:
        """Channel of ``topic`` for ``kind``: a schema name, ``"unknown"`` or ``"malformed"``."""
        cid = self._channels.get((topic, kind))
        if cid is not None:
            return cid
        if kind in foxglove.SCHEMAS:
            sid = self._schema_id(kind, "jsonschema", foxglove.schema_bytes(kind))
            cid = self._writer.register_channel(topic, "json", sid)
        elif kind in messages.SCHEMAS:
            sid = self._schema_id(kind, "jsonschema", messages.schema_bytes(kind))
            cid = self._writer.register_channel(topic, "json", sid)
        elif kind == "malformed":
            cid = self._writer.register_channel(topic, _OCTET_STREAM, 0,
                                                {MALFORMED_METADATA_KEY: "true"})
        else:  # a key outside the catalogue: kept, schema-less
            cid = self._writer.register_channel(topic, "json", 0)
        self._channels[(topic, kind)] = cid
        return cid

    def _write(self, topic: str, kind: str, data: bytes, log_time: int, publish_time: int) -> None:
        cid = self._channel_id(topic, kind)
        self._sequences[cid] += 1
        self._writer.add_message(cid, log_time, data, publish_time,
                                 self._sequences[cid] & 0xFFFFFFFF)
        self._dirty = True
        self.counts[topic] += 1

    def _write_derived(self, derived: Sequence[foxglove.VizMessage]) -> None:
        for item in derived:
            self._write(item.topic, item.schema_name, item.data, item.log_time_ns,
                        item.publish_time_ns)

    # ----------------------------------------------------------------------------- recording

    def record_message(self, key: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Record one bus payload received on ``key`` (full key or suffix) at ``log_time_ns``.

        Valid payloads go on the key's typed channel; payloads that fail validation go on a
        schema-less channel of the same topic (flagged ``epuck_hil.malformed``) and are counted in
        ``malformed``. Messages arriving after :meth:`close` are ignored.
        """
        log_time = self._clock_ns() if log_time_ns is None else int(log_time_ns)
        if not key.startswith(self._prefix):
            key = messages.key(self.robot, key)
        rotated: tuple[Path, Path] | None = None
        with self._lock:
            self._received[key] += 1
            if self._closed or self.error is not None:
                return
            try:
                rotated = self._record_locked(key, data, log_time)
            except OSError as err:
                self._fail(err)
                return
        if rotated is not None and self._on_rotate is not None:
            self._on_rotate(*rotated)

    def _record_locked(self, key: str, data: bytes, log_time: int) -> tuple[Path, Path] | None:
        """Record one payload (lock held); returns (old, new) when a job request began a file."""
        suffix = key[len(self._prefix):]
        cls = messages.KEYS.get(suffix)
        rotated: tuple[Path, Path] | None = None
        if cls is None:
            kind = "unknown"
            try:
                messages.parse_json(data)
            except Exception:
                kind = "malformed"
            self._write(key, kind, data, log_time, log_time)
            return None
        form = CANONICAL.get(cls)
        canonical = form.match(data) if form is not None else None
        if canonical is not None and cls in RAW_TYPES:
            stamp = int(canonical.group(1)) if canonical.re.groups else -1
            self._write(key, messages.schema_name(cls), data, log_time,
                        stamp if stamp >= 0 else log_time)
            return None
        try:
            msg: Any = form.build(data) if canonical is not None and form is not None \
                else messages.decode(cls, data)
        except MessageError as err:
            self.malformed += 1
            self._write(key, "malformed", data, log_time, log_time)
            self._write_derived(self._viz.on_malformed(key, str(err), log_time))
            return None
        closed_job = False
        if isinstance(msg, messages.JobRequest):
            if (self._split_jobs and self._job_open is not None and msg.job != self._job_open
                    and len(self._queued_jobs) < PATHS_KEPT):
                # queued behind the running job: it starts its own file when its turn comes
                self._queued_jobs[msg.job] = [(key, bytes(data))]
                return None
            if self._split_jobs:  # the job clears the scene: nothing to carry into its file
                rotated = self._switch_locked(None, {}, log_time, carry_scene=False)
            self._job_open = msg.job
        elif isinstance(msg, messages.ExecResult):
            queued = self._queued_jobs.get(msg.job)
            if queued is not None:  # cancelled (or failed) before its turn: kept for its file
                queued.append((key, bytes(data)))
                return None
            if msg.job == self._job_open:
                self._job_open = None
                closed_job = True
        elif isinstance(msg, messages.LinkStatus):
            self._latched[key] = bytes(data)
        t_ns = messages.publish_time_ns(msg)
        publish_time = t_ns if t_ns is not None and t_ns >= 0 else log_time
        self._write(key, messages.schema_name(cls), data, log_time, publish_time)
        self._derive(msg, log_time, publish_time)
        while closed_job and self._queued_jobs and self._job_open is None:
            _job, held = self._queued_jobs.popitem(last=False)
            for held_key, held_data in held:
                rotated = self._record_locked(held_key, held_data, log_time) or rotated
        return rotated

    def _switch_locked(self, new: Path | None, metadata: Mapping[str, Any],
                       log_time: int, *, carry_scene: bool = True) -> tuple[Path, Path]:
        """Finish the current file, open ``new`` (or the next from ``path_factory``) with the
        chaining metadata, the latched messages and the scene (lock held); returns (old, new)."""
        old = self.path
        new = new if new is not None else self._path_factory()
        if new in self.paths:  # the newest PATHS_KEPT (path_factory() names are time stamps)
            raise ValueError(f"{new}: already written by this recorder")
        self.add_metadata({"next_log": new.name})
        self._finish_file()
        self._open_file(new, {"previous_log": old.name, **metadata})
        for latched_key, latched in self._latched.items():
            self._record_locked(latched_key, latched, log_time)
        if carry_scene and self._viz.scene.entities:
            self._write_derived([self._viz.snapshot(log_time)])
        return old, new

    def _derive(self, msg: Any, log_time: int, publish_time: int) -> None:
        """Metadata and the Foxglove messages derived from one recorded message (lock held)."""
        if isinstance(msg, messages.LinkStatus):
            self._fill_metadata({"dialect": msg.dialect, "port": msg.port,
                                 "firmware": msg.firmware})
        elif isinstance(msg, messages.JobRequest):
            # the job's own values win over the daemon's defaults (serve mode: one file per job)
            self.add_metadata({"job": msg.job, "parameters": msg.parameters, "seed": msg.seed,
                               "mode": msg.mode, "scale": msg.scale})
        elif isinstance(msg, messages.LearnerResult):
            self._fill_metadata({"job": msg.job, "parameters": msg.parameters, "seed": msg.seed})
        self._write_derived(self._viz.on_message(msg, log_time, publish_time))

    # --------------------------------------------------------------------------------- scene

    def set_demonstration(
        self,
        points: Sequence[Sequence[float]],
        *,
        scale: float | None = None,
        origin: Sequence[float] | None = None,
    ) -> None:
        """Give the recorder the demonstration to draw (demonstration units).

        Demonstration and learned path are drawn on the floor as ``(p - origin) * scale`` metres:
        ``scale`` defaults to the job's ``scale`` (else 1), ``origin`` to the first demonstration
        point, matching an odometry frame that starts at the demonstration's start.
        """
        with self._lock:
            if self._closed or self.error is not None:
                return
            try:
                self._write_derived(self._viz.set_demonstration(points, self._clock_ns(),
                                                                scale=scale, origin=origin))
            except OSError as err:
                self._fail(err)
