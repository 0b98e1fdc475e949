"""The one reader of epuck-hil MCAP logs (used by ``info``, ``replay``, ``plot`` and ``recover``).

:func:`open_log` reads a log once, record by record with CRC validation (chunk CRCs and the data
section CRC), and keeps only what summarises it: schemas, channels, per-channel counts and time
spans, merged metadata, the last message of each channel, and whether the file is complete. The
messages themselves are read again, streamed, each time they are asked for
(:meth:`RunLog.iter_messages`, :meth:`RunLog.typed`), so memory is bounded by the log's chunk size
and the number of channels, not by its length. Anything wrong with the file is one
:class:`LogError` with a one-line message; a truncated file (a writer that was killed) points to
``epuck-hil recover``, a file a running daemon still writes says so.
"""

from __future__ import annotations

import json
import os
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from epuck_hil import messages
from epuck_hil.logs.format import (
    MALFORMED_METADATA_KEY,
    MCAP_MAGIC,
    METADATA_NAME,
    PROFILE,
    being_written,
)

__all__ = [
    "MCAP_MAGIC",
    "ChannelInfo",
    "LogError",
    "LogMessage",
    "MessageView",
    "RunLog",
    "SequenceGaps",
    "TruncatedLogError",
    "check_log_file",
    "describe_stop",
    "iter_records",
    "open_log",
]


class LogError(Exception):
    """A log that cannot be read; the message is one line naming the file."""


class TruncatedLogError(LogError):
    """A log without its summary and footer (the writer was killed): ``epuck-hil recover`` it."""


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One message of a log: topic (the bus key, or ``/viz/...``), times in ns, its bytes."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    schema_name: str | None
    channel_id: int = 0
    message_encoding: str = "json"

    @property
    def suffix(self) -> str | None:
        """The key suffix (``cmd/wheels``) for a bus key, None for other topics."""
        parts = messages.split_key(self.topic)
        return parts[1] if parts else None

    @property
    def value(self) -> Any:
        """The decoded JSON (None for a channel that is not JSON); raises ``ValueError`` if the
        bytes are not JSON."""
        if self.message_encoding != "json":
            return None
        return json.loads(self.data)

    def decode(self) -> Any:
        """The typed message of :mod:`epuck_hil.messages` (raises ``MessageError`` if invalid)."""
        return messages.decode(self.schema_name or self.topic, self.data)


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """One channel: topic, schema name (None if schema-less), encoding, message count, the log
    times of its first and last message, and how many of its messages are not the JSON it says."""

    id: int
    topic: str
    schema_name: str | None
    message_encoding: str
    count: int
    malformed: bool
    first_log_time: int | None = None
    last_log_time: int | None = None
    not_json: int = 0
    missing: int = 0
    """Messages missing between those of this channel (sequence gaps: :class:`SequenceGaps`)."""

    @property
    def suffix(self) -> str | None:
        """The key suffix for a bus key, None for other topics."""
        parts = messages.split_key(self.topic)
        return parts[1] if parts else None


class MessageView:
    """The messages of a log in file order, streamed from the file on every iteration.

    ``len()`` is known from the first reading; indexing and slicing read the file (for tests and
    small logs: a loop over the view is the way to go through a big one).
    """

    def __init__(self, log: RunLog, channel_ids: Iterable[int] | None = None) -> None:
        self._log = log
        self._ids = None if channel_ids is None else frozenset(channel_ids)

    def __iter__(self) -> Iterator[LogMessage]:
        return self._log.iter_messages(channel_ids=self._ids)

    def __len__(self) -> int:
        if self._ids is None:
            return self._log.message_count
        return sum(ch.count for ch in self._log.channels if ch.id in self._ids)

    def __bool__(self) -> bool:
        return len(self) > 0

    def __getitem__(self, index: Any) -> Any:
        return list(self)[index]


@dataclass
class RunLog:
    """What one reading of a log found: channels, merged metadata, completeness, counts.

    The messages are streamed from the file again on demand (:attr:`messages`, :meth:`typed`).
    """

    path: Path
    profile: str
    library: str
    metadata: dict[str, str]
    channels: list[ChannelInfo]
    complete: bool
    problem: str | None = None
    schemas: dict[str, bytes] = field(default_factory=dict)
    message_count: int = 0
    missing: int = 0
    """Messages missing between the log's messages, all channels (sequence gaps)."""
    being_written: bool = False
    """The writer still holds its lock on the file: a running daemon is writing it."""
    _last: dict[int, tuple[int, LogMessage]] = field(default_factory=dict, repr=False)

    @property
    def messages(self) -> MessageView:
        """Every message in file order (streamed)."""
        return MessageView(self)

    @property
    def counts(self) -> Counter[str]:
        """Messages per topic."""
        out: Counter[str] = Counter()
        for channel in self.channels:
            out[channel.topic] += channel.count
        return out

    @property
    def robot(self) -> str | None:
        """The robot name: from metadata, else from the first bus key."""
        if "robot" in self.metadata:
            return self.metadata["robot"]
        for channel in sorted(self.channels, key=lambda c: c.first_log_time or 0):
            parts = messages.split_key(channel.topic)
            if parts:
                return parts[0]
        return None

    @property
    def start_ns(self) -> int | None:
        """Earliest log time, or None for a log without messages."""
        return min((c.first_log_time for c in self.channels if c.first_log_time is not None),
                   default=None)

    @property
    def end_ns(self) -> int | None:
        """Latest log time, or None for a log without messages."""
        return max((c.last_log_time for c in self.channels if c.last_log_time is not None),
                   default=None)

    @property
    def duration_s(self) -> float:
        """Seconds between the first and the last message (0 when fewer than two)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def channel_ids(self, accept: Callable[[ChannelInfo], bool]) -> frozenset[int]:
        """The ids of the channels ``accept`` says yes to."""
        return frozenset(ch.id for ch in self.channels if accept(ch))

    def iter_messages(self, channel_ids: Iterable[int] | None = None) -> Iterator[LogMessage]:
        """Stream the messages (of ``channel_ids`` only, if given) in file order, up to where the
        first reading stopped."""
        wanted = None if channel_ids is None else frozenset(channel_ids)
        if wanted is not None and not wanted:
            return
        channels = {ch.id: ch for ch in self.channels}
        seen = 0
        try:
            for record in iter_records(self.path):
                if isinstance(record, DataEnd):
                    return
                if not isinstance(record, Message):
                    continue
                seen += 1
                if seen > self.message_count:
                    return  # a file still being written: what the first reading counted
                if wanted is not None and record.channel_id not in wanted:
                    continue
                channel = channels.get(record.channel_id)
                if channel is not None:
                    yield _log_message(record, channel)
        except Exception:  # the first reading recorded why the file ends where it does
            return

    def by_suffix(self, suffix: str) -> list[LogMessage]:
        """Messages of one key suffix (any robot), in file order."""
        return list(self.iter_messages(self.channel_ids(lambda c: c.suffix == suffix)))

    def typed(self, suffix: str) -> Iterator[Any]:
        """The decoded typed messages of one key suffix, streamed (invalid ones skipped)."""
        ids = self.channel_ids(lambda c: c.suffix == suffix and c.schema_name is not None)
        for msg in self.iter_messages(ids):
            try:
                yield msg.decode()
            except messages.MessageError:
                continue

    def last(self, suffix: str) -> Any | None:
        """The last valid typed message of a key suffix, or None."""
        candidates = [self._last[ch.id] for ch in self.channels
                      if ch.suffix == suffix and ch.schema_name is not None and ch.id in self._last]
        if candidates:
            _index, msg = max(candidates, key=lambda item: item[0])
            try:
                return msg.decode()
            except messages.MessageError:
                pass
        result = None
        for result in self.typed(suffix):  # noqa: B007 - we want the last one
            pass
        return result


def check_log_file(path: Path) -> None:
    """Raise :class:`LogError` unless ``path`` is a non-empty file starting with the MCAP magic."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as err:
        raise LogError(f"{path}: cannot read ({err.strerror})") from err
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not an MCAP log")
    if size == 0:
        raise LogError(f"{path}: empty file (0 bytes), not an MCAP log")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as err:
        raise LogError(f"{path}: cannot read ({err.strerror})") from err
    if head != MCAP_MAGIC:
        raise LogError(f"{path}: not an MCAP file (bad magic bytes)")


def iter_records(path: Path) -> Iterator[Any]:
    """Records of a file in order, CRC-checked, including those inside chunks (raises at the end
    of a truncated file)."""
    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True).records


_NOT_JSON = object()


def _json_or_marker(data: bytes) -> Any:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return _NOT_JSON


class SequenceGaps:
    """Messages missing from a log, per channel, from two sequence numbers.

    * the record's own sequence (the recorder numbers each channel's messages 1, 2, … per
      file): a jump means records missing from the file;
    * the payload's ``seq`` (``link/encoders``, ``link/wire``, ``cmd/wheels``, ``fault``: each
      publisher counts its messages; a ``fault``'s per ``source``, since every node publishes
      them): a jump means messages published that never reached the recorder. A ``seq`` that
      goes back is a new publisher (a restarted node), not a gap.
    """

    def __init__(self) -> None:
        self.missing: Counter[int] = Counter()
        self._record: dict[int, int] = {}
        self._payload: dict[tuple[int, str | None], int] = {}

    def add(self, channel_id: int, record_sequence: int, value: Any) -> None:
        """Account for one message of ``channel_id`` (``value``: its decoded JSON, if any)."""
        previous = self._record.get(channel_id)
        if previous is not None and record_sequence > previous + 1:
            self.missing[channel_id] += record_sequence - previous - 1
        self._record[channel_id] = record_sequence
        if not isinstance(value, dict):
            return
        seq = value.get("seq")
        if isinstance(seq, int) and not isinstance(seq, bool):
            source = value.get("source")
            publisher = (channel_id, source if isinstance(source, str) else None)
            before = self._payload.get(publisher)
            if before is not None and seq > before + 1:
                self.missing[channel_id] += seq - before - 1
            self._payload[publisher] = seq

    @property
    def total(self) -> int:
        """Messages missing over every channel."""
        return sum(self.missing.values())


def open_log(path: str | os.PathLike[str], *, allow_incomplete: bool = False) -> RunLog:
    """Read an epuck-hil log once and summarise it (see the module docstring).

    Raises :class:`LogError` for a missing, empty, non-MCAP or corrupt file and for an MCAP file of
    another profile; :class:`TruncatedLogError` for a file without its footer unless
    ``allow_incomplete`` (then ``complete`` is False and ``problem`` says what stopped reading).
    A file a running daemon is still writing has ``being_written`` set and ``problem`` saying so.
    """
    path = Path(path)
    check_log_file(path)
    writing = being_written(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: Counter[int] = Counter()
    not_json: Counter[int] = Counter()
    first: dict[int, int] = {}
    last_time: dict[int, int] = {}
    last: dict[int, tuple[int, LogMessage]] = {}
    gaps = SequenceGaps()
    metadata: dict[str, str] = {}
    header: Header | None = None
    complete = False
    problem: str | None = None
    in_summary = False
    n = 0
    try:
        for record in iter_records(path):
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise LogError(f"{path}: message on unknown channel {record.channel_id}")
                cid = record.channel_id
                counts[cid] += 1
                first.setdefault(cid, record.log_time)
                last_time[cid] = record.log_time
                value = (_json_or_marker(record.data) if channel.message_encoding == "json"
                         else None)
                if value is _NOT_JSON:
                    not_json[cid] += 1
                else:
                    schema = schemas.get(channel.schema_id)
                    last[cid] = (n, _log_message(record, _info(channel, schema)))
                gaps.add(cid, record.sequence, value)
                n += 1
            elif isinstance(record, Header):
                header = record
                if record.profile != PROFILE:
                    raise LogError(
                        f"{path}: MCAP profile {record.profile!r} is not an epuck-hil log "
                        f"(expected {PROFILE!r})"
                    )
            elif isinstance(record, DataEnd):
                in_summary = True
            elif isinstance(record, Footer):
                complete = True
            elif in_summary:
                continue  # the summary repeats schemas and channels
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                metadata.update(record.metadata)
    except LogError:
        raise
    except CRCValidationError as err:
        problem = f"CRC mismatch ({err}) after {n} messages"
        if not allow_incomplete and not writing:
            raise LogError(
                f"{path}: corrupt: {problem}; salvage what is before it with "
                f"`epuck-hil recover {path} -o OUT`"
            ) from err
    except InvalidMagic as err:
        raise LogError(f"{path}: not an MCAP file ({err})") from err
    except (McapError, struct.error, ValueError, EOFError, RuntimeError, OSError) as err:
        problem = describe_stop(err, n)
    except Exception as err:  # decompression libraries raise their own classes
        problem = describe_stop(err, n)
    if header is None:
        raise LogError(f"{path}: not an MCAP file (no header record)")
    if not complete:
        if writing:
            problem = "being written by a running daemon"
        problem = problem or "no footer"
        if not allow_incomplete:
            if writing:
                raise LogError(f"{path}: being written by a running daemon: wait until its job "
                               "is done (or stop the daemon), then try again")
            raise TruncatedLogError(
                f"{path}: truncated or unfinished log ({problem}): the writer did not finish it; "
                f"salvage it with `epuck-hil recover {path} -o OUT`"
            )
    channel_infos = []
    for cid, channel in channels.items():
        info = _info(channel, schemas.get(channel.schema_id))
        channel_infos.append(ChannelInfo(
            id=cid, topic=info.topic, schema_name=info.schema_name,
            message_encoding=info.message_encoding, count=counts[cid],
            malformed=info.malformed or not_json[cid] > 0,
            first_log_time=first.get(cid), last_log_time=last_time.get(cid),
            not_json=not_json[cid], missing=gaps.missing[cid]))
    return RunLog(
        path=path,
        profile=header.profile,
        library=header.library,
        metadata=metadata,
        channels=channel_infos,
        complete=complete,
        problem=problem,
        schemas={s.name: s.data for s in schemas.values()},
        message_count=n,
        missing=gaps.total,
        being_written=writing and not complete,
        _last=last,
    )


ENDS_INSIDE_A_RECORD = "the file ends inside a record"
"""Why reading a cut file stops (mcap's ``EndOfFile``, or ``struct.error`` on a cut header)."""


def describe_stop(err: BaseException, n_messages: int) -> str:
    """One line on why record-by-record reading stopped (each part said once)."""
    name = type(err).__name__
    text = str(err).splitlines()[0].strip() if str(err).strip() else ""
    if name == "EndOfFile" or isinstance(err, (struct.error, EOFError)):
        reason = ENDS_INSIDE_A_RECORD
    else:
        reason = name if not text or text == name else f"{name}: {text}"
    return f"reading stopped after {n_messages} messages: {reason}"


def _info(channel: Channel, schema: Schema | None) -> ChannelInfo:
    return ChannelInfo(
        id=channel.id, topic=channel.topic, schema_name=schema.name if schema else None,
        message_encoding=channel.message_encoding, count=0,
        malformed=channel.metadata.get(MALFORMED_METADATA_KEY) == "true")


def _log_message(record: Message, channel: ChannelInfo) -> LogMessage:
    return LogMessage(
        topic=channel.topic,
        log_time=record.log_time,
        publish_time=record.publish_time,
        sequence=record.sequence,
        data=bytes(record.data),
        schema_name=channel.schema_name,
        channel_id=record.channel_id,
        message_encoding=channel.message_encoding,
    )
