"""``epuck-hil info`` on finished, recovered, truncated and bad logs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from epuck_hil import cli
from epuck_hil.logs.recover import recover
from tests.epuck_hil.test_recorder import write_sample_log

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    write_sample_log(path, n_wheels=3000)
    return path


def _info_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert cli.main(["info", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_on_a_finished_log(sample: Path, capsys: pytest.CaptureFixture[str]) -> None:
    info = _info_json(sample, capsys)
    assert info["complete"] is True and info["needs_recover"] is False
    assert info["robot"] == "epuck" and info["dialect"] == "epuck1"
    assert info["job"] == "job-1" and info["seed"] == 7
    assert info["parameters"] == {"population": 40}
    assert info["versions"]["mcap"] and info["versions"]["zenoh"]
    channels = {c["topic"]: c for c in info["channels"] if c["schema"]}
    wheels = channels["epuck/epuck/cmd/wheels"]
    assert wheels["count"] == 3001 and wheels["schema"] == "epuck_hil.WheelCommand"
    assert wheels["rate_hz"] == pytest.approx(20.0, rel=0.01)
    assert info["learned"]["fitness"] == pytest.approx(0.93)
    assert info["executed"]["fitness"] == pytest.approx(0.95)
    assert info["executed"]["outcome"] == "reached"
    assert info["fault_count"] == 1 and info["faults"][0]["kind"] == "timeout"
    assert info["duration_s"] == pytest.approx(150.0, rel=0.01)


def test_info_text(sample: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["info", str(sample)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "epuck_hil.WheelCommand" in out
    assert "fitness 0.9300" in out and "fitness 0.9500" in out


def test_info_on_truncated_and_recovered(sample: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(sample.read_bytes()[: sample.stat().st_size * 2 // 3])
    info = _info_json(cut, capsys)
    assert info["complete"] is False and info["needs_recover"] is True
    assert cli.main(["info", str(cut)]) == 0
    assert "epuck-hil recover" in capsys.readouterr().out
    out = tmp_path / "out.mcap"
    report = recover(cut, out)
    info = _info_json(out, capsys)
    assert info["complete"] is True
    assert info["messages"] == report.messages
    assert info["job"] == "job-1"


@pytest.mark.parametrize("content", [b"", b"not an mcap at all", b"\x89MCAP0\r\n"])
def test_info_on_bad_logs_exits_2_with_one_line(tmp_path: Path, content: bytes,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    assert cli.main(["info", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and captured.err.startswith("epuck-hil info: ")


def test_info_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["info", "--help"])
    assert exit_info.value.code == 0
    assert "--json" in capsys.readouterr().out


def test_info_names_the_neighbouring_files_of_a_split_session(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from epuck_hil.logs.recorder import Recorder

    with Recorder(tmp_path / "a.mcap", "epuck") as rec:
        rec.rotate(tmp_path / "b.mcap")
        rec.rotate(tmp_path / "c.mcap")
    middle = _info_json(tmp_path / "b.mcap", capsys)
    assert (middle["previous_log"], middle["next_log"]) == ("a.mcap", "c.mcap")
    assert cli.main(["info", str(tmp_path / "a.mcap")]) == 0
    assert "session    previous -   next b.mcap" in capsys.readouterr().out
    assert _info_json(tmp_path / "c.mcap", capsys)["next_log"] is None


# ------------------------------------------------------------- the exact text of each message


def test_info_on_a_cut_log_names_the_stop_once(sample: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """A file cut anywhere inside a record: one plain reason (no ``EndOfFile: EndOfFile``, no
    ``error: unpack requires…``) and the status line points to recover."""
    from epuck_hil.logs.reader import open_log

    cut = tmp_path / "cut.mcap"
    data = sample.read_bytes()
    for fraction in (0.3, 0.5, 0.5003, 0.7, 0.9):
        cut.write_bytes(data[: int(len(data) * fraction)])
        log = open_log(cut, allow_incomplete=True)
        n = log.message_count
        assert log.problem == f"reading stopped after {n} messages: the file ends inside a record"
        assert cli.main(["info", str(cut)]) == 0
        out = capsys.readouterr().out
        assert (f"status     INCOMPLETE (reading stopped after {n} messages: the file ends "
                f"inside a record): run `epuck-hil recover {cut} -o OUT`") in out.splitlines()


def test_info_on_a_log_a_daemon_is_writing(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """The writer's lock held (as the recorder holds it): ``info`` says the file is being
    written, not INCOMPLETE, and suggests no recover; released, it is INCOMPLETE again."""
    from epuck_hil.logs.format import lock_for_writing

    path = tmp_path / "live.mcap"
    write_sample_log(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a writer mid-file: no footer yet
    with open(path, "rb+") as writer:
        lock_for_writing(writer)
        assert cli.main(["info", str(path)]) == 0
        out = capsys.readouterr().out
        assert ("status     being written by a running daemon (read as far as it goes)"
                in out.splitlines())
        assert "INCOMPLETE" not in out and "recover" not in out
        info = _info_json(path, capsys)
        assert info["being_written"] is True and info["needs_recover"] is False
        assert info["problem"] == "being written by a running daemon"
        assert cli.main(["plot", str(path), "-o", str(tmp_path / "x.png")]) == 2
        assert capsys.readouterr().err == (
            f"epuck-hil plot: {path}: being written by a running daemon: wait until its job is "
            "done (or stop the daemon), then try again\n")
    info = _info_json(path, capsys)
    assert info["being_written"] is False and info["needs_recover"] is True


def test_info_counts_a_message_that_is_not_json(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from tests.epuck_hil.test_recover import log_with_a_non_json_message

    path = log_with_a_non_json_message(tmp_path / "bad.mcap")
    info = _info_json(path, capsys)
    assert info["complete"] is True and info["malformed"] == 1
    wheels = [c for c in info["channels"] if c["topic"] == "epuck/epuck/cmd/wheels"]
    assert wheels[0]["malformed"] is True


def _log_with_gaps(path: Path) -> Path:
    """``link/encoders`` with payload seq 0-9 then 13-19 (3 never arrived), ``cmd/wheels``
    complete."""
    from epuck_hil import messages as m
    from epuck_hil.logs.recorder import Recorder

    t0 = 1_800_000_000_000_000_000
    with Recorder(path, "epuck", clock_ns=lambda: t0) as rec:
        for seq in [*range(10), *range(13, 20)]:
            t = t0 + seq * 50_000_000
            rec.record_message(m.key("epuck", "link/encoders"), m.encode(m.Encoders(
                t_ns=t, seq=seq, left=seq, right=seq, raw_left=seq, raw_right=seq)), t)
            rec.record_message(m.key("epuck", "cmd/wheels"), m.encode(
                m.WheelCommand(t_ns=t, seq=seq if seq < 10 else seq - 3, left=1, right=1)), t)
    return path


def test_info_reports_messages_missing_between_others(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    path = _log_with_gaps(tmp_path / "gaps.mcap")
    info = _info_json(path, capsys)
    assert info["complete"] is True and info["missing"] == 3
    missing = {c["topic"]: c["missing"] for c in info["channels"]}
    assert missing["epuck/epuck/link/encoders"] == 3 and missing["epuck/epuck/cmd/wheels"] == 0
    assert cli.main(["info", str(path)]) == 0
    assert ("status     finished, but 3 message(s) missing (sequence gaps: 3 on "
            "epuck/epuck/link/encoders)") in capsys.readouterr().out.splitlines()


def test_recover_reports_missing_messages_instead_of_complete(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _log_with_gaps(tmp_path / "gaps.mcap")
    out = tmp_path / "out.mcap"
    assert cli.main(["recover", str(path), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.endswith(f"into {out}; the log was finished, but 3 message(s) are missing "
                         "(sequence gaps; `epuck-hil info` names the keys)\n"), text
    assert recover(path, tmp_path / "again.mcap").missing == 3


def test_a_restarted_publisher_is_not_a_gap() -> None:
    from epuck_hil.logs.reader import SequenceGaps

    gaps = SequenceGaps()
    for record, seq in enumerate([0, 1, 2, 0, 1, 5]):
        gaps.add(7, record + 1, {"seq": seq})
    gaps.add(7, 9, {"seq": 6})  # two records missing from the file
    assert gaps.missing[7] == 3 + 2 and gaps.total == 5
