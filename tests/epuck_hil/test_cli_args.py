"""Every bad argument is refused by argparse in one line with exit 2, before anything starts;
SIGINT at any moment of a run ends it with 130 and no traceback of ours."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from epuck_hil import cli
from tests.epuck_hil._logs import REPO, run_cli

pytestmark = pytest.mark.timeout(120)

BAD_ARGUMENTS: list[tuple[list[str], str]] = [
    (["run", "--rate", "0"], "argument --rate: '0': must be a number > 0"),
    (["run", "--rate", "-5"], "argument --rate: '-5': must be a number > 0"),
    (["run", "--rate", "nan"], "argument --rate: 'nan': must be a finite number"),
    (["run", "--max-speed", "0"], "argument --max-speed: '0': must be a whole number > 0"),
    (["run", "--max-speed", "-1"], "argument --max-speed: '-1': must be a whole number > 0"),
    (["run", "--command-timeout", "0"],
     "argument --command-timeout: '0': must be a number > 0"),
    (["run", "--command-timeout", "-1"],
     "argument --command-timeout: '-1': must be a number > 0"),
    (["run", "--reconnect-budget", "-1"],
     "argument --reconnect-budget: '-1': must be a number >= 0"),
    (["run", "--reconnect-budget", "nan"],
     "argument --reconnect-budget: 'nan': must be a finite number"),
    (["run", "--scale", "0"], "argument --scale: '0': must be a number > 0"),
    (["run", "--scale", "-1"], "argument --scale: '-1': must be a number > 0"),
    (["run", "--scale", "nan"], "argument --scale: 'nan': must be a finite number"),
    (["run", "--scale", "inf"], "argument --scale: 'inf': must be a finite number"),
    (["run", "--scale", "1e300"], "argument --scale: '1e300': at most 1000 m per unit"),
    (["run", "--seed", "-1"],
     "argument --seed: '-1': a seed is a whole number from 0 to 2**63-1"),
    (["run", "--seed", "1.5"], "argument --seed: '1.5' is not a whole number"),
    (["run", "--generations", "0"], "argument --generations: '0': must be a whole number > 0"),
    (["run", "--robot", "a/b"], "argument --robot: 'a/b': a robot name is 1-64 letters, "
                                "digits, '_', '.' or '-'"),
    (["run", "--robot", ""], "argument --robot: '': a robot name is 1-64 letters, digits, '_', "
                             "'.' or '-'"),
    (["run", "--robot", "**"], "argument --robot: '**': a robot name is 1-64 letters, digits, "
                               "'_', '.' or '-'"),
    (["run", "--robot", "r" * 300], "argument --robot: '" + "r" * 80 + "': a robot name is 1-64 "
                                    "letters, digits, '_', '.' or '-'"),
    (["run", "--log-dir", "/proc/self"], "argument --log-dir: /proc/self: not a place for logs"),
    (["run", "--log-dir", "README.md"], "argument --log-dir: README.md: is a file, not a folder"),
    (["run", "--log-dir", "README.md/logs"],
     f"argument --log-dir: README.md/logs: is under a file ({REPO / 'README.md'}), not a folder"),
    (["replay", "x.mcap", "--speed", "-2"], "argument --speed: '-2': must be a number >= 0"),
    (["replay", "x.mcap", "--speed", "inf"], "argument --speed: 'inf': must be a finite number"),
    (["replay", "x.mcap", "--robot", "a b"],
     "argument --robot: 'a b': a robot name is 1-64 letters, digits, '_', '.' or '-'"),
    (["replay", "x.mcap", "--port", "epucksim://", "--rate", "0"],
     "argument --rate: '0': must be a number > 0"),
    (["link", "--rate", "0"], "argument --rate: '0': must be a number > 0"),
    (["plot", "x.mcap", "-o", "x.png", "--dpi", "0"],
     "argument --dpi: '0': must be a whole number > 0"),
]


@pytest.mark.parametrize(("argv", "message"), BAD_ARGUMENTS,
                         ids=[" ".join(a)[:40] for a, _ in BAD_ARGUMENTS])
def test_a_bad_argument_is_one_line_and_exit_2(argv: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)
    with pytest.raises(SystemExit) as refused:
        cli.main(argv)
    assert refused.value.code == 2
    err = capsys.readouterr().err
    prog = f"epuck-hil {argv[0]}"
    if "/proc/self" in argv:  # the resolved pid differs: the start and the end are fixed
        assert err.startswith(f"{prog}: {message} (") and err.endswith(f") ({prog} --help)\n")
    else:
        assert err == f"{prog}: {message} ({prog} --help)\n"


def test_bad_arguments_through_the_real_cli() -> None:
    """One of each kind in a subprocess: exit 2, one line, nothing on stdout."""
    for argv in (["run", "--rate", "0"], ["run", "--robot", "a/b"], ["run", "--seed", "-1"]):
        result = run_cli(*argv, timeout=60)
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.stderr
        assert result.stdout == ""


def test_a_good_log_dir_that_does_not_exist_yet_is_accepted(tmp_path: Path) -> None:
    from epuck_hil.commands._common import log_dir

    assert log_dir(str(tmp_path / "new" / "logs")) == str(tmp_path / "new" / "logs")


def _traceback_of_ours(stderr: str) -> bool:
    return any(f"/{package}/" in stderr for package in ("epuck_hil", "learner",
                                                        "firmware_protocol"))


@pytest.mark.parametrize("delay_s", [0.3, 0.6, 1.0, 2.0, 4.0])
def test_sigint_at_any_moment_exits_130(delay_s: float, tmp_path: Path) -> None:
    """SIGINT while importing, learning or driving: exit 130 (or death by SIGINT, which a shell
    reports as 130), never a traceback through our code. (Before the program's first line runs,
    CPython's own start-up may report the interrupt itself.)"""
    proc = subprocess.Popen([sys.executable, "-m", "epuck_hil", "run", "--log-dir",
                             str(tmp_path / "logs"), "--quiet"], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        time.sleep(delay_s)
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode in (130, -signal.SIGINT), err
    assert not _traceback_of_ours(err), err
    frames = [line for line in err.splitlines() if line.lstrip().startswith('File "')]
    assert all('File "<frozen ' in line for line in frames), err  # CPython's start-up only


def test_teach_with_no_daemon_is_one_line_and_exit_3() -> None:
    from epuck_hil.bus import free_tcp_port

    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    result = run_cli("teach", "--connect", locator, "--demo", "sine", timeout=60)
    assert result.returncode == 3, result.stderr
    assert result.stderr == (f"epuck-hil teach: no daemon reachable at {locator}: start "
                             "`epuck-hil run --serve` (or pass --connect LOCATOR of a running "
                             "daemon)\n")
