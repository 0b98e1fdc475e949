"""Bad input through the real CLI: demonstration and arena files, huge files, ports.

Every case runs ``python -m epuck_hil learn|run …`` in a subprocess and checks the contract of
DESIGN.md: a clear one-line error naming the file/line/field, exit code 2 (bad input) or 3 (port),
no traceback, and nothing written half-way (no log in ``--log-dir`` for a run refused at
validation, no PNG or JSON for a refused ``learn``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import serial
from mcap.writer import Writer as McapWriter

from epuck_hil import cli, messages
from epuck_hil.logs.reader import open_log
from epuck_hil.logs.recorder import Recorder
from firmware_protocol import link as link_module
from firmware_protocol.errors import NotAnEpuckError, PortError
from firmware_protocol.link import EpuckLink
from tests.faults.conftest import CliResult, Pty, assert_clean_error, run_cli

pytestmark = pytest.mark.timeout(120)

TINY = ("--generations", "1", "--population", "10", "--selected", "5")
"""Learner sizes where only the input handling matters."""

# (file name, content, words the error line must contain)
DEMO_CASES: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "csv-empty": ("empty.csv", "", ("empty.csv", "no points")),
    "csv-comments-only": ("comments.csv", "# nothing\n\n# here\n", ("comments.csv", "no points")),
    "csv-header-only": ("header.csv", "x,y\n", ("header.csv", "no points")),
    "csv-one-point": ("one.csv", "1.0,2.0\n", ("one.csv", "one point")),
    "csv-same-point": ("same.csv", "1,2\n1,2\n1,2\n", ("same.csv", "same point")),
    "csv-tiny-span": ("tiny.csv", "0,0\n1e-320,0\n", ("tiny.csv", "too little for a path")),
    "csv-nan": ("nan.csv", "0,0\n1,nan\n2,2\n", ("nan.csv", "line 2", "not finite")),
    "csv-inf": ("inf.csv", "x,y\n0,0\n1,1\n2,-inf\n", ("inf.csv", "line 4", "not finite")),
    "csv-text": ("text.csv", "0,0\n1,1\n2,abc\n", ("text.csv", "line 3", "'abc'", "not a number")),
    "csv-empty-field": ("field.csv", "0,0\n1,\n", ("field.csv", "line 2", "empty field")),
    "csv-mixed-dims": ("mixed.csv", "0,0\n1,1\n2,2,2\n", ("mixed.csv", "line 3", "3 values")),
    "csv-one-column": ("col.csv", "0\n1\n2\n", ("col.csv", "at least 2 coordinates")),
    "csv-binary": ("bin.csv", "\udcff\udcfe\x00garbage", ("bin.csv", "cannot read")),
    "json-malformed": ("bad.json", '{"points": [[0, 0], [1, 1]', ("bad.json", "not valid JSON")),
    "json-no-points": ("nop.json", '{"path": [[0, 0], [1, 1]]}', ("nop.json", "points")),
    "json-empty": ("empty.json", '{"points": []}', ("empty.json", "no points")),
    "json-one-point": ("one.json", '{"points": [[0, 0]]}', ("one.json", "one point")),
    "json-nan": ("nan.json", '{"points": [[0, 0], [1, NaN]]}', ("nan.json", "points[1][1]",
                                                                "not finite")),
    "json-inf": ("inf.json", '{"points": [[0, 0], [Infinity, 1]]}', ("inf.json", "points[1][0]")),
    "json-text": ("text.json", '{"points": [[0, 0], ["1", 1]]}', ("text.json", "points[1][0]",
                                                                 "not a number")),
    "json-bool": ("bool.json", '{"points": [[0, 0], [true, 1]]}', ("bool.json", "points[1][0]")),
    "json-mixed-dims": ("mixed.json", '{"points": [[0, 0], [1, 1, 1]]}', ("mixed.json",
                                                                         "points[1]", "3 values")),
    "json-units": ("units.json", '{"points": [[0, 0], [1, 1]], "units": 5}', ("units.json",
                                                                             "units")),
}

LINE_DEMO = "0,0\n1,1\n2,2\n3,3\n4,4\n"
"""A straight demonstration from (0, 0) to (4, 4)."""

ARENA_CASES: dict[str, tuple[str, tuple[str, ...]]] = {
    "malformed-toml": ("bounds = [[-1, 5], [-1, 5]\n", ("arena.toml",)),
    "unknown-kind": ("bounds = [[-1, 5], [-1, 5]]\n[[obstacles]]\ntriangle = { a = 1 }\n",
                     ("arena.toml", "obstacles[0]", "unknown obstacle kind 'triangle'")),
    "unknown-field": ("bounds = [[-1, 5], [-1, 5]]\nwalls = 3\n",
                      ("arena.toml", "unknown field 'walls'")),
    "no-bounds": ("[[obstacles]]\ncircle = { center = [1, 1], radius = 0.1 }\n",
                  ("arena.toml", "bounds")),
    "text-in-bounds": ('bounds = [[-1, 5], ["a", 5]]\n', ("arena.toml", "bounds[1]")),
    "negative-radius": ("bounds = [[-1, 5], [-1, 5]]\n[[obstacles]]\n"
                        "circle = { center = [2, 1], radius = -1 }\n",
                        ("arena.toml", "obstacles[0].circle.radius")),
    "start-in-obstacle": ("bounds = [[-1, 5], [-1, 5]]\n[[obstacles]]\n"
                          "circle = { center = [0, 0], radius = 0.5 }\n",
                          ("arena.toml", "start", "inside an obstacle")),
    "goal-in-obstacle": ("bounds = [[-1, 5], [-1, 5]]\n[[obstacles]]\n"
                         "box = { min = [3.5, 3.5], max = [4.5, 4.5] }\n",
                         ("arena.toml", "goal", "inside an obstacle")),
    "start-out-of-bounds": ("bounds = [[1, 5], [1, 5]]\n",
                            ("arena.toml", "start", "outside the bounds")),
    "goal-out-of-bounds": ("bounds = [[-1, 3], [-1, 3]]\n",
                           ("arena.toml", "goal", "outside the bounds")),
}

WALLED = ("bounds = [[-1, 5], [-1, 5]]\n[[obstacles]]\n"
          "box = { min = [3.0, -1.0], max = [3.5, 5.0] }\n")
"""A wall across the whole arena between the start (0, 0) and the goal (4, 4)."""


def _write(path: Path, content: str) -> Path:
    path.write_bytes(content.encode("utf-8", errors="surrogateescape"))
    return path


# ----------------------------------------------------------------------- demonstrations
#
# Every case runs in-process through ``cli.main`` (the same code path, milliseconds each); one of
# each kind also runs through the real CLI in a subprocess (exit code, stderr, no traceback).

LEARN_CLI_DEMO_CASES = ("csv-empty", "csv-one-point", "csv-nan", "csv-text", "csv-mixed-dims",
                        "json-nan", "json-mixed-dims")
RUN_CLI_DEMO_CASES = ("csv-empty", "csv-text", "json-inf", "json-mixed-dims")
LEARN_CLI_ARENA_CASES = ("malformed-toml", "unknown-kind", "start-in-obstacle",
                         "goal-out-of-bounds")
RUN_CLI_ARENA_CASES = ("malformed-toml", "goal-in-obstacle")


def _in_process(argv: list[str], capsys: pytest.CaptureFixture[str],
                monkeypatch: pytest.MonkeyPatch) -> CliResult:
    """``cli.main(argv)`` with process creation forbidden; the outcome as a :class:`CliResult`."""

    def no_process(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"a process was started for refused input: {args}")

    monkeypatch.setattr(subprocess, "Popen", no_process)
    capsys.readouterr()
    code = cli.main(argv)
    out = capsys.readouterr()
    return CliResult(["epuck-hil", *argv], code, out.out, out.err, 0.0, 0)


@pytest.mark.parametrize("case", sorted(DEMO_CASES))
def test_learn_refuses_a_bad_demonstration(case: str, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str],
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """``learn --demo BAD --plot P --json``: exit 2, one line naming file and line/field, no PNG,
    no JSON."""
    name, content, needles = DEMO_CASES[case]
    demo = _write(tmp_path / name, content)
    png = tmp_path / "out.png"
    argv = ["learn", "--demo", str(demo), "--plot", str(png), "--json", "--quiet", *TINY]
    result = _in_process(argv, capsys, monkeypatch)
    assert_clean_error(result, 2, "epuck-hil learn:", *needles)
    assert result.stdout == ""
    assert not png.exists()


@pytest.mark.parametrize("case", sorted(DEMO_CASES))
def test_run_refuses_a_bad_demonstration(case: str, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str],
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """``run --demo BAD``: exit 2, one line, no process started, no log (not even the folder)."""
    name, content, needles = DEMO_CASES[case]
    demo = _write(tmp_path / name, content)
    logs = tmp_path / "logs"
    result = _in_process(["run", "--demo", str(demo), "--log-dir", str(logs), *TINY], capsys,
                         monkeypatch)
    assert_clean_error(result, 2, "epuck-hil run:", *needles)
    assert not logs.exists()


@pytest.mark.parametrize("case", LEARN_CLI_DEMO_CASES)
def test_learn_cli_refuses_a_bad_demonstration(case: str, tmp_path: Path) -> None:
    """The real CLI: ``python -m epuck_hil learn --demo BAD …`` exits 2 with one line."""
    name, content, needles = DEMO_CASES[case]
    demo = _write(tmp_path / name, content)
    png = tmp_path / "out.png"
    result = run_cli("learn", "--demo", str(demo), "--plot", str(png), "--json", "--quiet", *TINY)
    assert_clean_error(result, 2, "epuck-hil learn:", *needles)
    assert result.stdout == ""
    assert not png.exists()


@pytest.mark.parametrize("case", RUN_CLI_DEMO_CASES)
def test_run_cli_refuses_a_bad_demonstration_before_starting_anything(case: str,
                                                                      tmp_path: Path) -> None:
    """The real CLI: ``python -m epuck_hil run --demo BAD``: exit 2, one line, no log."""
    name, content, needles = DEMO_CASES[case]
    demo = _write(tmp_path / name, content)
    logs = tmp_path / "logs"
    result = run_cli("run", "--demo", str(demo), "--log-dir", str(logs), *TINY)
    assert_clean_error(result, 2, "epuck-hil run:", *needles)
    assert not logs.exists()


def test_a_bad_second_demonstration_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """With several ``--demo``, the error names the bad one."""
    good = _write(tmp_path / "good.csv", LINE_DEMO)
    bad = _write(tmp_path / "bad.csv", "0,0\n1,x\n")
    result = _in_process(["learn", "--demo", str(good), "--demo", str(bad), "--quiet", *TINY],
                         capsys, monkeypatch)
    assert_clean_error(result, 2, "bad.csv", "line 2")


# ------------------------------------------------------------------------------ arenas


@pytest.mark.parametrize("command", ["learn", "run"])
@pytest.mark.parametrize("case", sorted(ARENA_CASES))
def test_bad_arena_is_refused(case: str, command: str, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str],
                              monkeypatch: pytest.MonkeyPatch) -> None:
    """``learn|run --arena BAD``: exit 2 with one line naming the file and the field; no PNG, no
    log, no process."""
    content, needles = ARENA_CASES[case]
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    arena = _write(tmp_path / "arena.toml", content)
    png, logs = tmp_path / "out.png", tmp_path / "logs"
    extra = ["--plot", str(png), "--quiet"] if command == "learn" else ["--log-dir", str(logs)]
    result = _in_process([command, "--demo", str(demo), "--arena", str(arena), *extra, *TINY],
                         capsys, monkeypatch)
    assert_clean_error(result, 2, f"epuck-hil {command}:", *needles)
    assert not png.exists() and not logs.exists()


@pytest.mark.parametrize("case", LEARN_CLI_ARENA_CASES)
def test_learn_cli_refuses_a_bad_arena(case: str, tmp_path: Path) -> None:
    """The real CLI: ``learn --arena BAD``: exit 2, one line, no PNG."""
    content, needles = ARENA_CASES[case]
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    arena = _write(tmp_path / "arena.toml", content)
    png = tmp_path / "out.png"
    result = run_cli("learn", "--demo", str(demo), "--arena", str(arena), "--plot", str(png),
                     "--quiet", *TINY)
    assert_clean_error(result, 2, *needles)
    assert not png.exists()


@pytest.mark.parametrize("case", RUN_CLI_ARENA_CASES)
def test_run_cli_refuses_a_bad_arena_before_starting_anything(case: str, tmp_path: Path) -> None:
    """The real CLI: ``run --arena BAD``: exit 2, one line, no log."""
    content, needles = ARENA_CASES[case]
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    arena = _write(tmp_path / "arena.toml", content)
    logs = tmp_path / "logs"
    result = run_cli("run", "--demo", str(demo), "--arena", str(arena), "--log-dir", str(logs),
                     *TINY)
    assert_clean_error(result, 2, "epuck-hil run:", *needles)
    assert not logs.exists()


def test_missing_arena_file(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                            monkeypatch: pytest.MonkeyPatch) -> None:
    """A missing ``--arena`` file is bad input (2), named."""
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    result = _in_process(["run", "--demo", str(demo), "--arena", str(tmp_path / "nope.toml"),
                          "--log-dir", str(tmp_path / "logs"), *TINY], capsys, monkeypatch)
    assert_clean_error(result, 2, "nope.toml", "no such file")
    assert not (tmp_path / "logs").exists()


def test_learn_unreachable_goal_is_a_planning_failure(tmp_path: Path) -> None:
    """A goal walled off from the start: exit 1 (a planning failure, not bad input) with one line
    that says the goal may be unreachable; no PNG."""
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    arena = _write(tmp_path / "walled.toml", WALLED)
    png = tmp_path / "out.png"
    result = run_cli("learn", "--demo", str(demo), "--arena", str(arena), "--plot", str(png),
                     "--quiet", *TINY)
    assert_clean_error(result, 1, "epuck-hil learn:", "reachable")
    assert not png.exists()


def test_run_unreachable_goal_fails_the_job(tmp_path: Path) -> None:
    """The same through ``run``: the learner node reports the planning failure, exit 1, the log
    is finished and holds the ``learning_failed`` fault."""
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    arena = _write(tmp_path / "walled.toml", WALLED)
    logs = tmp_path / "logs"
    result = run_cli("run", "--demo", str(demo), "--arena", str(arena), "--log-dir", str(logs),
                     "--robot-radius", "0", "--quiet", *TINY, timeout=110)
    assert_clean_error(result, 1, "reachable", one_line=False)
    (path,) = logs.glob("*.mcap")
    log = open_log(path)
    kinds = [f.kind for f in log.typed("fault")]
    assert "learning_failed" in kinds, kinds
    assert log.last("exec/result").outcome == "failed"


def test_learn_plot_into_a_missing_folder_is_refused_cleanly(tmp_path: Path) -> None:
    """``--plot /no/such/dir/x.png`` is a bad argument: exit 2, one line, no traceback."""
    demo = _write(tmp_path / "line.csv", LINE_DEMO)
    result = run_cli("learn", "--demo", str(demo), "--plot", str(tmp_path / "no" / "x.png"),
                     "--quiet", *TINY)
    assert_clean_error(result, 2, "x.png")


# ---------------------------------------------------------------------------- huge files


@pytest.fixture(scope="module")
def huge_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10⁶-point sine demonstration (~18 MB of CSV)."""
    path = tmp_path_factory.mktemp("huge") / "huge.csv"
    x = np.linspace(0.0, 2.0 * np.pi, 1_000_000)
    np.savetxt(path, np.column_stack((x, np.sin(x))), delimiter=",", fmt="%.6f",
               header="x,y", comments="")
    return path


RSS_LIMIT_KB = 1_500_000
"""Peak RSS allowed for learning from a 10⁶-point file (1.5 GB)."""


def test_learn_a_million_point_csv_is_resampled_not_rejected(huge_csv: Path) -> None:
    """10⁶ points: loaded and resampled (exit 0, a result), peak RSS of the child < 1.5 GB."""
    result = run_cli("learn", "--demo", str(huge_csv), "--json", "--quiet", *TINY, timeout=110)
    assert result.code == 0, result.stderr
    assert '"best_path"' in result.stdout or '"path"' in result.stdout, result.stdout[:300]
    print(f"\n[faults huge] learn 10^6 points: {result.elapsed_s:.1f} s, "
          f"peak RSS {result.maxrss_kb / 1024:.0f} MiB")
    assert 0 < result.maxrss_kb < RSS_LIMIT_KB, f"peak RSS {result.maxrss_kb} kB"


@pytest.mark.timeout(400)
def test_run_a_million_point_csv(huge_csv: Path, tmp_path: Path) -> None:
    """``run --demo`` with 10⁶ points completes (exit 0) with a sane peak RSS: the job request
    carries the demonstration resampled to at most 2000 points (learner_node.MAX_JOB_POINTS)."""
    result = run_cli("run", "--demo", str(huge_csv), "--log-dir", str(tmp_path / "logs"),
                     "--quiet", *TINY, timeout=380)
    print(f"\n[faults huge] run 10^6 points: exit {result.code}, {result.elapsed_s:.1f} s, "
          f"peak RSS {result.maxrss_kb / 1024:.0f} MiB")
    assert result.code == 0, result.stderr
    assert result.maxrss_kb < RSS_LIMIT_KB


# --------------------------------------------------------------------------------- ports


def _answer(master: int, reply: bytes | None, stop: threading.Event) -> threading.Thread:
    """Serve the pty master: read everything; answer ``reply`` to each read (None: stay silent)."""

    def loop() -> None:
        while not stop.is_set():
            try:
                data = os.read(master, 1024)
            except OSError:
                return
            if data and reply is not None:
                try:
                    os.write(master, reply)
                except OSError:
                    return

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


@pytest.fixture
def device(make_pty: Callable[[], Pty]) -> Iterator[Callable[[bytes | None], Pty]]:
    """``device(reply)``: a pty whose far end answers ``reply`` to everything (None: nothing)."""
    stop = threading.Event()

    def factory(reply: bytes | None) -> Pty:
        p = make_pty()
        _answer(p.master, reply, stop)
        return p

    yield factory
    stop.set()


PORT_MESSAGE = "cannot be opened or does not answer as an e-puck"


def _run_on_port(port: str, logs: Path, timeout: float = 60.0) -> tuple[CliResult, float]:
    started = time.monotonic()
    result = run_cli("run", "--port", port, "--log-dir", str(logs), "--quiet", *TINY,
                     timeout=timeout)
    return result, time.monotonic() - started


def test_link_opens_ports_exclusively() -> None:
    """The link asks pyserial for an exclusive open (flock): a second daemon cannot share it."""
    import inspect

    assert "exclusive=True" in inspect.getsource(link_module.open_serial_port)


def test_run_on_a_missing_port_exits_3(tmp_path: Path) -> None:
    """``--port /dev/does-not-exist``: exit 3 naming the port; the log is finished."""
    result, _ = _run_on_port("/dev/does-not-exist", tmp_path / "logs")
    line = assert_clean_error(result, 3, "/dev/does-not-exist", PORT_MESSAGE,
                              one_line=False)
    assert "no such device" in line
    (path,) = (tmp_path / "logs").glob("*.mcap")
    assert open_log(path).complete


@pytest.mark.skipif(os.geteuid() == 0, reason="running as root: file permissions are ignored")
def test_run_on_a_port_without_permission_exits_3(tmp_path: Path,
                                                  make_pty: Callable[[], Pty]) -> None:
    """A port the user may not open (chmod 000): exit 3, 'permission denied'."""
    p = make_pty()
    os.chmod(p.path, 0)
    result, _ = _run_on_port(p.path, tmp_path / "logs")
    assert_clean_error(result, 3, p.path, "permission denied", one_line=False)


def test_run_on_a_port_another_process_holds_exits_3(tmp_path: Path,
                                                     make_pty: Callable[[], Pty]) -> None:
    """A pty held open exclusively by another program: exit 3, 'busy'."""
    p = make_pty()
    holder = serial.serial_for_url(p.path, exclusive=True, timeout=0)
    try:
        result, _ = _run_on_port(p.path, tmp_path / "logs")
    finally:
        holder.close()
    assert_clean_error(result, 3, p.path, "busy", one_line=False)


@pytest.mark.parametrize(("kind", "reply"), [
    ("garbage", b"$GPGGA,123519,4807.038,N,01131.000,E\r\n\x00\xff\xfe"),
    ("silent", None),
])
def test_run_on_a_device_that_is_not_an_epuck_exits_3_in_bounded_time(
        kind: str, reply: bytes | None, tmp_path: Path,
        device: Callable[[bytes | None], Pty]) -> None:
    """A device answering garbage, or nothing: exit 3 with 'does not answer like an e-puck',
    the whole ``run`` (two process start-ups included) within 30 s."""
    p = device(reply)
    result, elapsed = _run_on_port(p.path, tmp_path / "logs")
    assert_clean_error(result, 3, p.path, PORT_MESSAGE, "e-puck",
                       one_line=False)
    print(f"\n[faults port] {kind} device: run exited 3 after {elapsed:.1f} s")
    assert elapsed < 30.0


@pytest.mark.parametrize("reply", [b"\xff\x00garbage\r\n", None], ids=["garbage", "silent"])
def test_handshake_with_the_link_nodes_settings_gives_up_within_10_s(
        reply: bytes | None, device: Callable[[bytes | None], Pty]) -> None:
    """The link node's own settings (0.5 s timeout, 3 retries) refuse such a device in < 10 s."""
    p = device(reply)
    started = time.monotonic()
    with pytest.raises(NotAnEpuckError) as info:
        EpuckLink(p.path, timeout=0.5, retries=3, auto_reconnect=False).open()
    elapsed = time.monotonic() - started
    assert isinstance(info.value, PortError) and p.path in str(info.value)
    assert "\n" not in str(info.value)
    assert elapsed < 10.0, f"handshake took {elapsed:.1f} s"


# ---------------------------------------------------------------------------------- logs


def _finished_log(path: Path) -> Path:
    t0 = 1_800_000_000_000_000_000
    with Recorder(path, "epuck", {"job": "j"}, clock_ns=lambda: t0, chunk_size=1024) as rec:
        for i in range(400):
            t = t0 + i * 50_000_000
            rec.record_message(messages.key("epuck", "cmd/wheels"), messages.encode(
                messages.WheelCommand(t_ns=t, seq=i, left=float(i), right=-float(i))), t)
    return path


def _other_profile(path: Path) -> Path:
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start(profile="ros1", library="someone else")
        schema = writer.register_schema("std_msgs/String", "ros1msg", b"string data")
        channel = writer.register_channel("/chatter", "ros1", schema)
        writer.add_message(channel, log_time=1, data=b"\x02\x00\x00\x00hi", publish_time=1)
        writer.finish()
    return path


def _truncated(path: Path) -> Path:
    data = _finished_log(path.with_suffix(".full.mcap")).read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


LOG_CASES: dict[str, tuple[Callable[[Path], Path], tuple[str, ...]]] = {
    "zero-bytes": (lambda p: (p.write_bytes(b""), p)[1], ("empty file",)),
    "not-mcap": (lambda p: (p.write_text("x,y\n0,0\n1,1\n"), p)[1], ("not an MCAP file",)),
    "magic-only": (lambda p: (p.write_bytes(b"\x89MCAP0\r\n"), p)[1], ("run.mcap",)),
    "other-profile": (_other_profile, ("profile 'ros1'", "not an epuck-hil log")),
    "truncated": (_truncated, ("truncated", "epuck-hil recover")),
    "missing": (lambda p: p, ("no such file",)),
}

LOG_COMMANDS: dict[str, list[str]] = {
    "info": ["info", "{log}"],
    "info-json": ["info", "{log}", "--json"],
    "recover": ["recover", "{log}", "-o", "{out}"],
    "replay": ["replay", "{log}", "--speed", "0"],
    "redrive": ["replay", "{log}", "--port", "epucksim://?baud=0&latency_ms=0&jitter_ms=0",
                "-o", "{out}"],
    "plot": ["plot", "{log}", "-o", "{png}"],
}


LOG_MATRIX = [
    pytest.param(case, command, id=f"{case}-{command}")
    for case in sorted(LOG_CASES) for command in sorted(LOG_COMMANDS)
]


@pytest.mark.parametrize(("case", "command"), LOG_MATRIX)
def test_bad_logs_exit_2_with_one_line(case: str, command: str, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str],
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Truncated, zero bytes, not MCAP, another MCAP profile, missing: ``info``, ``recover``,
    ``replay`` and ``plot`` exit 2 with one line naming the file (pointing to ``recover`` for a
    truncated log) and write nothing. Two documented exceptions for a truncated log: ``recover``
    salvages it (exit 0) and ``info`` summarises it as INCOMPLETE with the ``recover`` command
    line (exit 0)."""
    module = {"redrive": "replay", "info-json": "info"}.get(command, command)
    if importlib.util.find_spec(f"epuck_hil.commands.{module}") is None:
        pytest.skip(f"epuck-hil {module} is not built yet")
    make, needles = LOG_CASES[case]
    log = make(tmp_path / "run.mcap")
    out, png = tmp_path / "out.mcap", tmp_path / "out.png"
    argv = [a.format(log=log, out=out, png=png) for a in LOG_COMMANDS[command]]
    result = _in_process(argv, capsys, monkeypatch)
    if case == "truncated" and command == "recover":
        assert result.code == 0, result.stderr
        assert open_log(out).complete
        return
    if case == "truncated" and module == "info":
        assert result.code == 0, result.stderr
        if command == "info-json":
            assert json.loads(result.stdout)["needs_recover"] is True
        else:
            assert "epuck-hil recover" in result.stdout
        return
    line = assert_clean_error(result, 2, "run.mcap", *needles)
    assert case != "truncated" or "recover" in line
    assert not out.exists() and not png.exists(), "a half-written output was left behind"
    assert result.stdout == ""


@pytest.mark.parametrize(("command", "case"), [("replay", "truncated"), ("plot", "zero-bytes"),
                                               ("recover", "not-mcap")])
def test_bad_logs_through_the_real_cli(command: str, case: str, tmp_path: Path) -> None:
    """The same through ``python -m epuck_hil`` (exit code and stderr of the real process)."""
    make, needles = LOG_CASES[case]
    log = make(tmp_path / "run.mcap")
    out, png = tmp_path / "out.mcap", tmp_path / "out.png"
    argv = [a.format(log=log, out=out, png=png) for a in LOG_COMMANDS[command]]
    result = run_cli(*argv)
    assert_clean_error(result, 2, "run.mcap", *needles)
    assert not out.exists() and not png.exists()
