"""The epuck-hil MCAP log format: the constants and the file lock its writer and readers share.

The writer (:mod:`epuck_hil.logs.recorder`), the reader (:mod:`epuck_hil.logs.reader`) and the
salvager (:mod:`epuck_hil.logs.recover`) import these names from here and nowhere else.

A log being written is locked: the writer holds an exclusive ``fcntl.flock`` on the file for as
long as it writes it (:func:`lock_for_writing`); a reader that cannot take a shared lock without
waiting (:func:`being_written`) knows a running daemon is still writing it, so a missing footer
means "not finished yet", not "the writer was killed".
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from typing import IO

PROFILE = "epuck_hil"
"""MCAP header profile of our logs (the reader refuses others)."""

METADATA_NAME = "epuck_hil"
"""Name of the metadata records."""

CHUNK_SIZE = 64 * 1024
"""Chunk size: small enough that a chunk is never more than a fraction of a second of traffic."""

FLUSH_INTERVAL_S = 0.1
"""Period of the writer's flush: what a ``kill -9`` loses, with margin under 0.25 s."""

FSYNC_INTERVAL_S = 1.0
"""Shortest time between two ``os.fsync`` of a file by the flush thread (the summary at close
is always synced): what an OS crash or a power cut loses. A kill -9 needs no fsync (the page
cache keeps what was written). Each fsync costs 0.1–0.4 ms of CPU: every 0.1 s on each of a
fleet's eight files, idle or not, that was 80 a second."""

MALFORMED_METADATA_KEY = "epuck_hil.malformed"
"""Channel metadata flag of a channel holding payloads that failed validation."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The eight bytes every MCAP file starts and ends with."""


def lock_for_writing(file: IO[bytes]) -> None:
    """Take the writer's exclusive lock on an open log file (released when the file is closed).

    Raises ``BlockingIOError`` if another process holds a lock on it.
    """
    fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


def being_written(path: str | os.PathLike[str]) -> bool:
    """True when a writer holds its lock on ``path`` (a running daemon is still writing it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    else:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
