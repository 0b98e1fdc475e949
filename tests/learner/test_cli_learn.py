"""``epuck-hil learn``: JSON output, progress lines, plot, exit code 2 on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from epuck_hil.cli import main


def test_learn_json_and_progress(capsys):
    code = main(
        [
            "learn",
            "--demo",
            "sine",
            "--generations",
            "3",
            "--population",
            "20",
            "--selected",
            "5",
            "--json",
            "--seed",
            "2",
        ]
    )
    assert code == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert len(doc["generations"]) == 3 and doc["seed"] == 2
    assert doc["parameters"]["population"] == 20
    assert err.count("generation ") == 3


def test_learn_plot(tmp_path, capsys):
    png = tmp_path / "learn.png"
    code = main(
        [
            "learn",
            "--demo",
            "sine",
            "--generations",
            "2",
            "--population",
            "12",
            "--selected",
            "4",
            "--plot",
            str(png),
            "--quiet",
        ]
    )
    assert code == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["learn", "--demo", "/nonexistent.csv"], "/nonexistent.csv: no such file"),
        (["learn", "--demo", "sine", "--arena", "/nonexistent.toml"], "no such file"),
        (["learn", "--demo", "sine", "--population", "1"], "population: must be"),
    ],
)
def test_bad_input_exit_code_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_module_entry_point_exit_code():
    proc = subprocess.run(
        [sys.executable, "-m", "epuck_hil", "learn", "--demo", "/nonexistent.csv"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "no such file" in proc.stderr


def test_plot_without_matplotlib_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    code = main(
        [
            "learn",
            "--demo",
            "sine",
            "--generations",
            "1",
            "--population",
            "8",
            "--selected",
            "2",
            "--plot",
            str(tmp_path / "x.png"),
            "--quiet",
        ]
    )
    assert code == 2
    assert "pip install 'epuck-hil[plot]'" in capsys.readouterr().err
