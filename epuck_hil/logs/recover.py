"""Salvage a killed MCAP log: copy every completed record into a fresh, finished file.

Python's ``mcap`` has no recover. A file whose writer was killed has no summary and no footer, so
its readers return nothing; but its records up to the last completed chunk are intact. We read it
record by record (``StreamReader.records``, CRC-checked) until the first exception and write
schemas, channels, messages and metadata into a new ``Writer`` that we finish properly. A message
that is not the JSON its channel says goes, byte for byte, to a schema-less channel of the same
topic flagged ``epuck_hil.malformed`` (as the recorder files a payload that failed validation), so
the recovered file reads cleanly and nothing is lost.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from epuck_hil.logs.format import CHUNK_SIZE, MALFORMED_METADATA_KEY, PROFILE
from epuck_hil.logs.reader import (
    LogError,
    SequenceGaps,
    check_log_file,
    describe_stop,
    iter_records,
)


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` salvaged; ``stopped`` says why reading ended (None: a clean file)."""

    messages: int
    channels: int
    schemas: int
    metadata: int
    source_complete: bool
    stopped: str | None
    first_log_time: int | None
    last_log_time: int | None
    not_json: int = 0
    """Messages that were not the JSON their channel says (kept on a malformed channel)."""
    missing: int = 0
    """Messages missing between the salvaged ones (sequence gaps, see ``SequenceGaps``)."""

    @property
    def clean(self) -> bool:
        """The source was complete, every message readable and none missing."""
        return self.source_complete and self.not_json == 0 and self.missing == 0


class OutputExistsError(LogError):
    """The output file exists and overwriting it was not asked for."""


def recover(
    source: str | os.PathLike[str], output: str | os.PathLike[str], *, force: bool = False
) -> RecoverReport:
    """Copy every completed record of ``source`` into a finished MCAP file at ``output``.

    Raises :class:`~epuck_hil.logs.reader.LogError` if ``source`` is not an MCAP file at all, or if
    ``output`` is the same file; :class:`OutputExistsError` if ``output`` exists and ``force`` is
    not set.
    """
    src, out = Path(source), Path(output)
    check_log_file(src)
    if out.exists() and out.resolve() == src.resolve():
        raise LogError(f"{out}: the output must not be the log being recovered")
    if out.is_dir():
        raise LogError(f"{out}: is a directory; give the path of the file to write")
    if out.exists() and not force:
        raise OutputExistsError(f"{out}: exists; give another -o, or --force to overwrite it")
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial")
    try:
        report = _copy(src, partial)
        partial.replace(out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return report


def _copy(src: Path, out: Path) -> RecoverReport:
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    malformed_map: dict[int, int] = {}
    gaps = SequenceGaps()
    n_messages = n_metadata = n_not_json = 0
    first: int | None = None
    last: int | None = None
    complete = False
    stopped: str | None = None
    in_summary = False
    with open(out, "wb") as f:
        writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                        enable_data_crcs=True)
        started = False
        try:
            for record in iter_records(src):
                if isinstance(record, Header):
                    if record.profile != PROFILE:
                        raise LogError(f"{src}: MCAP profile {record.profile!r} is not an "
                                       f"epuck-hil log (profile {PROFILE!r})")
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                elif not started:
                    raise LogError(f"{src}: not an MCAP file (no header record)")
                elif isinstance(record, Footer):
                    complete = True
                    break
                elif isinstance(record, DataEnd):
                    in_summary = True  # every message is in; the summary we write ourselves
                elif in_summary:
                    continue
                elif isinstance(record, Schema):
                    if record.id not in schema_map:
                        schema_map[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_map:
                        pending_channels[record.id] = record
                elif isinstance(record, Message):
                    cid = channel_map.get(record.channel_id)
                    if cid is None:
                        channel = pending_channels.get(record.channel_id)
                        if channel is None:
                            continue  # a message whose channel never made it to disk
                        channel_map[record.channel_id] = cid = writer.register_channel(
                            channel.topic,
                            channel.message_encoding,
                            schema_map.get(channel.schema_id, 0),
                            dict(channel.metadata),
                        )
                    channel = pending_channels[record.channel_id]
                    value = _json(record.data) if channel.message_encoding == "json" else None
                    gaps.add(record.channel_id, record.sequence, value)
                    if channel.message_encoding == "json" and value is _NOT_JSON:
                        n_not_json += 1
                        if record.channel_id not in malformed_map:
                            malformed_map[record.channel_id] = writer.register_channel(
                                channel.topic, "application/octet-stream", 0,
                                {MALFORMED_METADATA_KEY: "true"})
                        cid = malformed_map[record.channel_id]
                    writer.add_message(cid, record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    n_messages += 1
                    first = record.log_time if first is None else min(first, record.log_time)
                    last = record.log_time if last is None else max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    n_metadata += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
        except LogError:
            raise
        except Exception as err:  # the first broken record ends the salvage, whatever raised
            stopped = describe_stop(err, n_messages)
        if not started:
            raise LogError(f"{src}: not an MCAP file (no readable header)")
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return RecoverReport(
        messages=n_messages,
        channels=len(channel_map),
        schemas=len(schema_map),
        metadata=n_metadata,
        source_complete=complete,
        stopped=stopped,
        first_log_time=first,
        last_log_time=last,
        not_json=n_not_json,
        missing=gaps.total,
    )


_NOT_JSON = object()


def _json(data: bytes) -> Any:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return _NOT_JSON
