"""Every command's ``--help`` works, describes the command, and shows its options."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from epuck_hil import cli


def _available() -> list[str]:
    names = []
    for name, module in cli.COMMANDS.items():
        try:
            importlib.import_module(f"epuck_hil.commands.{module}")
        except ModuleNotFoundError as err:
            if err.name == f"epuck_hil.commands.{module}":
                continue
            raise
        names.append(name)
    return names


AVAILABLE = _available()

# options each command must document (the CLI contract of DESIGN.md)
EXPECTED_OPTIONS = {
    "replay": ["--speed", "--loop", "--topics", "--robot", "--connect", "--listen", "--port",
               "--json", "--timing"],
    "plot": ["-o", "--output"],
    "ports": ["--json"],
    "info": ["--json"],
    "recover": ["-o"],
    "run": ["--port", "--demo", "--log-dir"],
}


def test_the_log_tools_exist() -> None:
    assert {"replay", "plot", "ports", "info", "recover"} <= set(AVAILABLE)


@pytest.mark.parametrize("name", AVAILABLE)
def test_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main([name, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: epuck-hil {name}")
    assert len(out.splitlines()) > 3
    for option in EXPECTED_OPTIONS.get(name, []):
        assert option in out, f"{name} --help does not mention {option}"


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for name in AVAILABLE:
        assert name in out


def test_help_through_python_m() -> None:
    result = subprocess.run([sys.executable, "-m", "epuck_hil", "replay", "--help"],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0 and "--port" in result.stdout
