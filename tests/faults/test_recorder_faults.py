"""The recorder when the disk fails it: write errors become one reported error, never a hang or
a crash of the caller's thread; the file it writes is locked against a second writer."""

from __future__ import annotations

import errno
import fcntl
from pathlib import Path

import pytest

from epuck_hil import messages
from epuck_hil.logs.recorder import Recorder, RecorderError


def _fault(i: int) -> bytes:
    return messages.encode(messages.Fault(source="test", kind="k", detail="x" * 200, t_ns=i))


def test_a_write_error_is_reported_once_and_close_raises_it(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    """ENOSPC in the middle of recording: ``on_error`` is told once, later messages are
    dropped without raising into the bus thread, ``close`` raises :class:`RecorderError`."""
    errors: list[str] = []
    recorder = Recorder(tmp_path / "a.mcap", on_error=errors.append, flush_interval=3600)
    real_write = recorder._file.write

    def full(data: bytes) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recorder._file, "write", full)
    for i in range(2000):  # enough to fill chunks and reach the file
        recorder.record_message("fault", _fault(i), i)
    recorder.flush()
    assert len(errors) == 1 and "no space left on the device" in errors[0], errors
    assert str(tmp_path / "a.mcap") in errors[0]
    monkeypatch.setattr(recorder._file, "write", real_write)
    with pytest.raises(RecorderError, match="no space left"):
        recorder.close()
    recorder.close()  # idempotent, quiet the second time
    assert recorder.closed


def test_the_log_being_written_is_locked(tmp_path: Path) -> None:
    """An exclusive ``flock`` on the file while it is written (readers test it), released by
    ``close``; a second recorder on the same file is refused in one line."""
    path = tmp_path / "b.mcap"
    recorder = Recorder(path, flush_interval=3600)
    with open(path, "rb") as reader:
        with pytest.raises(BlockingIOError):
            fcntl.flock(reader.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        with pytest.raises(RecorderError, match="locked by another process"):
            Recorder(path, flush_interval=3600)
        assert path.stat().st_size > 0  # the refused second writer did not truncate it
        recorder.close()
        fcntl.flock(reader.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
