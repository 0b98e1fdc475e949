"""Log reader: finished logs, and one clear error line for every kind of bad file."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.writer import Writer

from epuck_hil import messages as m
from epuck_hil.logs.reader import LogError, TruncatedLogError, open_log
from epuck_hil.logs.recorder import Recorder
from tests.epuck_hil.test_recorder import write_sample_log

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    write_sample_log(path, n_wheels=2000)
    return path


def test_reads_a_finished_log(sample: Path) -> None:
    log = open_log(sample)
    assert log.complete and log.problem is None
    assert log.profile == "epuck_hil"
    assert log.robot == "epuck"
    assert log.metadata["job"] == "job-1"
    assert log.counts["epuck/epuck/cmd/wheels"] == 2001
    assert sum(log.counts.values()) == len(log.messages)
    wheels = log.by_suffix("cmd/wheels")
    assert wheels[1].value == {"t_ns": wheels[1].publish_time, "seq": 0, "left": 0, "right": 0}
    assert log.last("learner/result").fitness == pytest.approx(0.93)
    assert log.duration_s == pytest.approx((20_000_000 + 1999 * 50_000_000) / 1e9)
    assert "epuck_hil.WheelCommand" in log.schemas


def _one_line(err: pytest.ExceptionInfo[LogError]) -> str:
    text = str(err.value)
    assert "\n" not in text
    return text


def test_zero_bytes(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    with pytest.raises(LogError) as err:
        open_log(path)
    assert "empty" in _one_line(err) and str(path) in str(err.value)


def test_not_mcap(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("x,y\n0,0\n1,1\n")
    with pytest.raises(LogError) as err:
        open_log(path)
    assert "not an MCAP file" in _one_line(err)


def test_missing_and_directory(tmp_path: Path) -> None:
    with pytest.raises(LogError) as err:
        open_log(tmp_path / "nope.mcap")
    assert "no such file" in _one_line(err)
    with pytest.raises(LogError) as err:
        open_log(tmp_path)
    assert "directory" in _one_line(err)


@pytest.mark.parametrize("fraction", [0.02, 0.3, 0.6, 0.97])
def test_truncated_points_to_recover(sample: Path, tmp_path: Path, fraction: float) -> None:
    data = sample.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(TruncatedLogError) as err:
        open_log(cut)
    assert "epuck-hil recover" in _one_line(err)
    partial = open_log(cut, allow_incomplete=True)
    assert not partial.complete and partial.problem
    assert len(partial.messages) <= len(open_log(sample).messages)


def test_magic_only(tmp_path: Path) -> None:
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(LogError):
        open_log(path)


def test_other_profile(tmp_path: Path) -> None:
    path = tmp_path / "ros.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="test")
        writer.finish()
    with pytest.raises(LogError) as err:
        open_log(path)
    assert "profile 'ros2'" in _one_line(err)


def test_corrupt_chunk_fails_the_crc(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_sample_log(path, n_wheels=10)
    from epuck_hil.logs import recorder

    # an uncompressed log, so that flipping one byte of a message is a CRC error, not a zstd one
    uncompressed = tmp_path / "plain.mcap"
    with recorder.Recorder(uncompressed, "epuck", compression="none") as rec:
        for i in range(20):
            rec.record_message("fault", b'{"source":"s","kind":"k","detail":"d%d","t_ns":1}' % i)
    data = bytearray(uncompressed.read_bytes())
    at = data.index(b'"detail":"d7"')
    data[at + 10] ^= 0x01
    uncompressed.write_bytes(bytes(data))
    with pytest.raises(LogError) as err:
        open_log(uncompressed)
    assert "CRC" in _one_line(err)


def _wheels_log(path: Path, n: int) -> Path:
    t0 = 1_800_000_000_000_000_000
    with Recorder(path, "epuck", clock_ns=lambda: t0, flush_interval=60.0) as rec:
        for i in range(n):
            t = t0 + i * 1_000_000
            rec.record_message(m.key("epuck", "cmd/wheels"), m.encode(
                m.WheelCommand(t_ns=t, seq=i, left=float(i % 500), right=-1.0)), t)
    return path


def _peak_reading(path: Path) -> tuple[int, int]:
    """Peak Python allocations (bytes) of info's summary, and of a replay pass, over ``path``."""
    import tracemalloc

    from epuck_hil.commands.info import summarise
    from epuck_hil.logs.replay import Replayer

    tracemalloc.start()
    try:
        summarise(open_log(path))
        _, info_peak = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        count = sum(1 for _ in Replayer(open_log(path), speed=0))
        _, replay_peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count > 0
    return info_peak, replay_peak


def test_reading_a_log_does_not_grow_with_its_length(tmp_path: Path) -> None:
    """``info``'s summary and a replay pass stream the file: four times the messages, about the
    same peak memory (bounded by the chunk size, not by the log)."""
    from epuck_hil.logs.format import CHUNK_SIZE

    small = _peak_reading(_wheels_log(tmp_path / "small.mcap", 5_000))
    large_path = _wheels_log(tmp_path / "large.mcap", 20_000)
    large = _peak_reading(large_path)
    payload = sum(len(msg.data) for msg in open_log(large_path).messages)
    assert payload > 15 * CHUNK_SIZE  # the log is many chunks long
    for small_peak, large_peak in zip(small, large, strict=True):
        assert large_peak < 1.3 * small_peak + 64 * 1024, (small, large)
        assert large_peak < 20 * CHUNK_SIZE, (small, large)
