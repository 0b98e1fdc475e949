"""``epuck-hil learn``: JSON output, progress lines, plot, exit code 2 on bad input."""

from __future__ import annotations

import json
import re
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
        (["learn", "--demo", "sine", "--set", "sigma_distance=rot"], "sigma_distance: must be"),
        (["learn", "--demo", "sine", "--set", "no_such=1"], "unknown learner parameter 'no_such'"),
        (["learn", "--demo", "sine", "--set", "step=-1"], "step: must be a positive number"),
    ],
)
def test_bad_input_exit_code_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_set_reaches_every_learner_parameter(capsys):
    """--set NAME=VALUE: JSON values (numbers, lists, null) or bare strings; sizes win."""
    code = main(
        [
            "learn", "--demo", "sine", "--mode", "paper", "--json", "--quiet",
            "--set", "sigma_distance=root", "--set", "impedance_scale=0.5",
            "--set", "weights=[1, 2]", "--set", "target_fitness=null",
            "--set", "generations=9", "--generations", "2",
            "--set", "population=12", "--set", "selected=3",
        ]
    )  # fmt: skip
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    p = doc["parameters"]
    assert (p["sigma_distance"], p["impedance_scale"], p["weights"]) == ("root", 0.5, [1, 2])
    assert p["target_fitness"] is None and p["mode"] == "paper"
    assert (p["generations"], p["population"], p["selected"]) == (2, 12, 3)
    assert len(doc["generations"]) == 2


@pytest.mark.parametrize("bad", ["step", "=1", "mode=paper"])
def test_set_needs_name_and_value_and_not_the_mode(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["learn", "--demo", "sine", "--set", bad])
    assert exc.value.code == 2
    assert "--set" in capsys.readouterr().err


def test_run_and_teach_pass_set_into_the_job():
    from epuck_hil.cli import build_parser
    from epuck_hil.commands.run import learner_parameters
    from epuck_hil.nodes.supervisor import build_job

    for command in ("run", "teach"):
        args = build_parser().parse_args(
            [command, "--set", "sigma_distance=root", "--set", "dilation=0.05", "--selected", "4"]
        )
        settings = learner_parameters(args)
        assert settings == {"sigma_distance": "root", "dilation": 0.05, "selected": 4}
        job = build_job(["sine"], None, mode="paper", seed=0, scale=None, parameters=settings)
        assert job.request.parameters["sigma_distance"] == "root"
        assert job.request.parameters["dilation"] == 0.05 and job.request.mode == "paper"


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


def _learn(argv, capsys):
    code = main(["learn", "--generations", "3", "--population", "20", "--selected", "5", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_results_on_stdout_agree_with_the_progress(capsys):
    code, out, err = _learn(["--demo", "sine", "--json", "--seed", "1"], capsys)
    assert code == 0
    doc = json.loads(out)
    last = doc["generations"][-1]
    assert doc["best_fitness"] == pytest.approx(last["best_so_far"], abs=1e-12)
    assert f"best {last['best_so_far']:.3f}" in err.splitlines()[-1]
    code, out, err = _learn(["--demo", "sine", "--quiet"], capsys)
    assert code == 0 and out.startswith("best fitness ") and err == ""


def _gap_arena(tmp_path, gap_m):
    """Two walls across x = 2 leaving a gap of ``gap_m`` metres (scale 0.05) round y = 0."""
    half = gap_m / 0.05 / 2
    f = tmp_path / "gap.toml"
    f.write_text(
        "bounds = [[0, 4], [-3, 3]]\n"
        f"[[obstacles]]\nbox = {{ min = [1.9, {half}], max = [2.1, 3.0] }}\n"
        f"[[obstacles]]\nbox = {{ min = [1.9, -3.0], max = [2.1, {-half}] }}\n"
    )
    demo = tmp_path / "line.csv"
    demo.write_text("0.5,0.3\n2.0,0.3\n3.5,0.3\n")
    return str(f), str(demo)


def test_a_gap_narrower_than_the_robot_is_refused(tmp_path, capsys):
    arena, demo = _gap_arena(tmp_path, 0.06)
    code, out, err = _learn(["--demo", demo, "--arena", arena, "--robot-radius", "0.037"], capsys)
    assert code == 1 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "does not fit" in lines[0]
    assert re.search(r"gap of 1\.(1[5-9]|2[0-5]) units", lines[0])  # 0.06 m, on the grid
    near = re.search(r"near \[([-0-9.]+), ([-0-9.]+)\]", lines[0])
    assert near and abs(float(near[1]) - 2.0) <= 0.1 and abs(float(near[2])) <= 0.3


def test_a_robot_that_fits_goes_through_the_gap_with_its_clearance(tmp_path, capsys):
    arena, demo = _gap_arena(tmp_path, 0.06)
    argv = ["--demo", demo, "--arena", arena, "--robot-radius", "0.02", "--json"]
    code, out, _ = _learn(argv, capsys)
    assert code == 0
    doc = json.loads(out)
    assert doc["collision_free"] and doc["clearance_m"] >= 0.05 * 0.05 - 1e-12


def test_json_demonstration_units_are_honoured_and_refused(tmp_path, capsys):
    cm = tmp_path / "hump.json"
    cm.write_text(json.dumps({"units": "cm", "points": [[0, 0], [5, 5], [10, 0]]}))
    code, out, _ = _learn(["--demo", str(cm), "--json", "--scale", "0.01"], capsys)
    assert code == 0
    path = json.loads(out)["path"]
    assert path[-1] == pytest.approx([10.0, 0.0])  # 10 cm at 1 cm per unit
    code, out, _ = _learn(["--demo", str(cm), "--json", "--scale", "0.05"], capsys)
    assert json.loads(out)["path"][-1] == pytest.approx([2.0, 0.0])  # 0.10 m at 0.05 m/unit
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"units": "furlongs", "points": [[0, 0], [1, 1]]}))
    code, _, err = _learn(["--demo", str(bad)], capsys)
    assert code == 2 and "furlongs" in err and len(err.strip().splitlines()) == 1


def test_paper_mode_on_a_closed_demonstration_suggests_improved(tmp_path, capsys):
    loop = tmp_path / "loop.csv"
    loop.write_text("0,0\n1,0\n1,1\n0,1\n0,0\n")
    code, _, err = _learn(["--demo", str(loop), "--mode", "paper"], capsys)
    assert code == 2 and "--mode improved" in err and len(err.strip().splitlines()) == 1
