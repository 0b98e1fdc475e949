"""The one reader of epuck-hil MCAP logs (used by ``info``, ``replay``, ``plot`` and ``recover``).

:func:`open_log` reads a whole log record by record with CRC validation (chunk CRCs and the data
section CRC), decodes every JSON message and returns a :class:`RunLog`. Anything wrong with the file
is one :class:`LogError` with a one-line message; a truncated file (a writer that was killed) points
to ``epuck-hil recover``.
"""

from __future__ import annotations

import json
import os
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from epuck_hil import messages
from epuck_hil.recorder import MALFORMED_METADATA_KEY, METADATA_NAME, PROFILE

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The eight bytes every MCAP file starts and ends with."""


class LogError(Exception):
    """A log that cannot be read; the message is one line naming the file."""


class TruncatedLogError(LogError):
    """A log without its summary and footer (the writer was killed): ``epuck-hil recover`` it."""


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One message of a log: topic (the bus key, or ``/viz/...``), times in ns, the decoded JSON."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    value: Any
    schema_name: str | None
    channel_id: int = 0

    @property
    def suffix(self) -> str | None:
        """The key suffix (``cmd/wheels``) for a bus key, None for other topics."""
        parts = messages.split_key(self.topic)
        return parts[1] if parts else None

    def decode(self) -> Any:
        """The typed message of :mod:`epuck_hil.messages` (raises ``MessageError`` if invalid)."""
        return messages.decode(self.schema_name or self.topic, self.data)


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """One channel: topic, schema name (None if schema-less), encoding, message count."""

    id: int
    topic: str
    schema_name: str | None
    message_encoding: str
    count: int
    malformed: bool


@dataclass
class RunLog:
    """Everything in one log: messages in file order, merged metadata, channels, completeness."""

    path: Path
    profile: str
    library: str
    messages: list[LogMessage]
    metadata: dict[str, str]
    channels: list[ChannelInfo]
    complete: bool
    problem: str | None = None
    schemas: dict[str, bytes] = field(default_factory=dict)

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
        for msg in self.messages:
            parts = messages.split_key(msg.topic)
            if parts:
                return parts[0]
        return None

    @property
    def start_ns(self) -> int | None:
        """Earliest log time, or None for a log without messages."""
        return min((m.log_time for m in self.messages), default=None)

    @property
    def end_ns(self) -> int | None:
        """Latest log time, or None for a log without messages."""
        return max((m.log_time for m in self.messages), default=None)

    @property
    def duration_s(self) -> float:
        """Seconds between the first and the last message (0 when fewer than two)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def by_suffix(self, suffix: str) -> list[LogMessage]:
        """Messages of one key suffix (any robot), in file order."""
        return [m for m in self.messages if m.suffix == suffix]

    def typed(self, suffix: str) -> Iterator[Any]:
        """The decoded typed messages of one key suffix (invalid ones skipped)."""
        for msg in self.by_suffix(suffix):
            if msg.schema_name is None:
                continue
            try:
                yield msg.decode()
            except messages.MessageError:
                continue

    def last(self, suffix: str) -> Any | None:
        """The last valid typed message of a key suffix, or None."""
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
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise LogError(f"{path}: not an MCAP file (bad magic bytes)")


def iter_records(path: Path) -> Iterator[Any]:
    """Records of a file in order, CRC-checked, including those inside chunks (raises at the end
    of a truncated file)."""
    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True).records


def open_log(path: str | os.PathLike[str], *, allow_incomplete: bool = False) -> RunLog:
    """Read a whole epuck-hil log.

    Raises :class:`LogError` for a missing, empty, non-MCAP or corrupt file and for an MCAP file of
    another profile; :class:`TruncatedLogError` for a file without its footer unless
    ``allow_incomplete`` (then ``complete`` is False and ``problem`` says what stopped reading).
    """
    path = Path(path)
    check_log_file(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: Counter[int] = Counter()
    msgs: list[LogMessage] = []
    metadata: dict[str, str] = {}
    header: Header | None = None
    complete = False
    problem: str | None = None
    in_summary = False
    try:
        for record in iter_records(path):
            if isinstance(record, Header):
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
            elif isinstance(record, Metadata):
                if record.name == METADATA_NAME:
                    metadata.update(record.metadata)
            elif isinstance(record, Message):
                msgs.append(_log_message(path, record, channels, schemas))
                counts[record.channel_id] += 1
    except LogError:
        raise
    except CRCValidationError as err:
        problem = f"CRC mismatch ({err}) after {len(msgs)} messages"
        if not allow_incomplete:
            raise LogError(
                f"{path}: corrupt: {problem}; salvage what is before it with "
                f"`epuck-hil recover {path} -o OUT`"
            ) from err
    except InvalidMagic as err:
        raise LogError(f"{path}: not an MCAP file ({err})") from err
    except (McapError, struct.error, ValueError, EOFError, RuntimeError, OSError) as err:
        problem = describe_stop(err, len(msgs))
    except Exception as err:  # decompression libraries raise their own classes
        problem = describe_stop(err, len(msgs))
    if header is None:
        raise LogError(f"{path}: not an MCAP file (no header record)")
    if not complete:
        problem = problem or "no footer"
        if not allow_incomplete:
            raise TruncatedLogError(
                f"{path}: truncated or unfinished log ({problem}): the writer did not finish it; "
                f"salvage it with `epuck-hil recover {path} -o OUT`"
            )
    channel_infos = []
    for cid, channel in channels.items():
        schema = schemas.get(channel.schema_id)
        channel_infos.append(
            ChannelInfo(
                id=cid,
                topic=channel.topic,
                schema_name=schema.name if schema else None,
                message_encoding=channel.message_encoding,
                count=counts[cid],
                malformed=channel.metadata.get(MALFORMED_METADATA_KEY) == "true",
            )
        )
    return RunLog(
        path=path,
        profile=header.profile,
        library=header.library,
        messages=msgs,
        metadata=metadata,
        channels=channel_infos,
        complete=complete,
        problem=problem,
        schemas={s.name: s.data for s in schemas.values()},
    )


def describe_stop(err: BaseException, n_messages: int) -> str:
    """One line on why record-by-record reading stopped."""
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    return f"reading stopped after {n_messages} messages: {type(err).__name__}: {text}"


def _log_message(
    path: Path, record: Message, channels: dict[int, Channel], schemas: dict[int, Schema]
) -> LogMessage:
    channel = channels.get(record.channel_id)
    if channel is None:
        raise LogError(f"{path}: message on unknown channel {record.channel_id}")
    schema = schemas.get(channel.schema_id)
    value: Any = None
    if channel.message_encoding == "json":
        try:
            value = json.loads(record.data)
        except (ValueError, UnicodeDecodeError) as err:
            raise LogError(
                f"{path}: message on {channel.topic} at {record.log_time} is not JSON: {err}"
            ) from err
    return LogMessage(
        topic=channel.topic,
        log_time=record.log_time,
        publish_time=record.publish_time,
        sequence=record.sequence,
        data=bytes(record.data),
        value=value,
        schema_name=schema.name if schema else None,
        channel_id=record.channel_id,
    )
