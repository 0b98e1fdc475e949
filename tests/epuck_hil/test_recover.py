"""Recover: a cut or killed log becomes a finished one holding every completed chunk."""

from __future__ import annotations

from pathlib import Path

import pytest

from epuck_hil import cli
from epuck_hil.logs.reader import LogError, open_log
from epuck_hil.logs.recover import recover
from tests.epuck_hil.test_recorder import (
    assert_every_message_validates,
    read_all,
    write_sample_log,
)

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    write_sample_log(path, n_wheels=2000)
    return path


def test_recover_a_finished_log_keeps_everything(sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    report = recover(sample, out)
    original, recovered = open_log(sample), open_log(out)
    assert report.source_complete and report.stopped is None
    assert report.messages == len(original.messages) == len(recovered.messages)
    assert [(m.topic, m.log_time, m.publish_time, m.data) for m in recovered.messages] == [
        (m.topic, m.log_time, m.publish_time, m.data) for m in original.messages
    ]
    assert recovered.metadata == original.metadata
    assert recovered.complete


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9, 0.999])
def test_recover_a_cut_log(sample: Path, tmp_path: Path, fraction: float) -> None:
    data = sample.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    out = tmp_path / "out.mcap"
    report = recover(cut, out)
    assert not report.source_complete and report.stopped
    recovered = open_log(out)  # a finished file: reads with CRC checks, no error
    assert recovered.complete and len(recovered.messages) == report.messages
    assert recovered.metadata["job"] == "job-1"
    original = open_log(sample).messages
    assert [m.data for m in recovered.messages] == [m.data for m in original[: report.messages]]
    msgs, *_ = read_all(out)
    assert assert_every_message_validates(msgs) == len(msgs)
    if fraction >= 0.5:
        assert report.messages > 0
    if fraction > 0.99:  # cut inside the summary: every message is still there
        assert report.messages == len(original)


def test_recover_refuses_bad_input(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError):
        recover(empty, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
    text = tmp_path / "text.mcap"
    text.write_text("hello")
    with pytest.raises(LogError):
        recover(text, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_recover_refuses_to_overwrite_its_input(sample: Path) -> None:
    with pytest.raises(LogError):
        recover(sample, sample)


def test_cli_recover(sample: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(sample.read_bytes()[: sample.stat().st_size // 2])
    out = tmp_path / "out.mcap"
    assert cli.main(["recover", str(cut), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    n = len(open_log(out).messages)
    assert f"recovered {n} messages" in printed
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert cli.main(["recover", str(empty), "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "empty" in err


def test_cli_recover_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["recover", "--help"])
    assert exit_info.value.code == 0
    assert "-o OUT" in capsys.readouterr().out


def log_with_a_non_json_message(path: Path) -> Path:
    """A finished log of ours whose ``cmd/wheels`` channel holds one message that is not JSON."""
    from mcap.writer import Writer

    from epuck_hil import messages
    from epuck_hil.logs.format import PROFILE

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile=PROFILE, library="test")
        sid = writer.register_schema("epuck_hil.WheelCommand", "jsonschema",
                                     messages.schema_bytes("epuck_hil.WheelCommand"))
        cid = writer.register_channel("epuck/epuck/cmd/wheels", "json", sid)
        good = messages.encode(messages.WheelCommand(t_ns=1, seq=0, left=1.0, right=1.0))
        writer.add_message(cid, 1, good, 1)
        writer.add_message(cid, 2, b"\xff not json", 2)
        writer.add_message(cid, 3, good, 3)
        writer.finish()
    return path


def test_recover_output_that_exists_is_refused_unless_forced(
        sample: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "precious.mcap"
    out.write_bytes(b"keep me")
    assert cli.main(["recover", str(sample), "-o", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"epuck-hil recover: {out}: exists; give another -o, or --force to overwrite it\n")
    assert out.read_bytes() == b"keep me"
    assert cli.main(["recover", str(sample), "-o", str(out), "--force"]) == 0
    assert open_log(out).complete
    assert str(out) in capsys.readouterr().out


def test_recover_keeps_a_non_json_message_apart(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A complete log with a message that is not JSON: not "already complete"; the copy keeps
    the bytes on a malformed channel and reads cleanly."""
    source = log_with_a_non_json_message(tmp_path / "bad.mcap")
    out = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(source), "-o", str(out)]) == 0
    assert capsys.readouterr().out == (
        f"recovered 3 messages on 1 channels spanning 0.000 s into {out}; the log was "
        "complete, but 1 message(s) were not JSON: kept on a malformed channel\n")
    fixed = open_log(out)
    by_topic = {(c.topic, c.message_encoding): c for c in fixed.channels}
    assert by_topic[("epuck/epuck/cmd/wheels", "json")].count == 2
    assert by_topic[("epuck/epuck/cmd/wheels", "application/octet-stream")].count == 1
    assert all(c.not_json == 0 for c in fixed.channels)
    assert [m.data for m in fixed.messages][1] == b"\xff not json"
