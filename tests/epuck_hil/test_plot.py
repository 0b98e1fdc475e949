"""``epuck-hil plot``: the PNG of a real run, obstacles and distribution area, missing data,
no matplotlib, bad logs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from epuck_hil import cli
from epuck_hil import messages as m
from epuck_hil.logs.reader import open_log
from epuck_hil.logs.recorder import Recorder
from epuck_hil.viz.plot_log import plot_log, relearn_area
from epuck_hil.viz.plotting import PlotUnavailableError
from tests.epuck_hil._logs import real_run_log
from tests.epuck_hil.test_recorder import write_sample_log

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="session")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ``epuck-hil run --demo sine --generations 5`` log on the simulator."""
    return real_run_log(tmp_path_factory)


def _image(path: Path) -> np.ndarray:
    import matplotlib.image

    image = matplotlib.image.imread(str(path))
    return np.asarray(image[..., :3], dtype=float)


def _coloured_fraction(image: np.ndarray, rgb: tuple[float, float, float], tol: float = 0.12
                       ) -> float:
    return float(np.mean(np.all(np.abs(image - np.asarray(rgb)) < tol, axis=2)))


def test_plot_of_a_real_run(run_log: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.png"
    assert cli.main(["plot", str(run_log), "-o", str(out)]) == 0
    captured = capsys.readouterr()
    text = captured.out
    # the only thing not drawn says how to get it, once, on stderr
    assert captured.err == ("epuck-hil plot: not drawn: distribution area "
                            "(--area recomputes it)\n")
    assert str(out) in text and "generations 5" in text
    assert out.stat().st_size > 20_000
    image = _image(out)
    height, width = image.shape[:2]
    assert width >= 1000 and height >= 800
    not_white = np.mean(np.any(image < 0.95, axis=2))
    assert 0.03 < not_white < 0.9  # drawn, and not a solid block
    assert len(np.unique((image * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 100
    # the series colours are there: red learned path / best fitness, green executed, blue demo
    assert _coloured_fraction(image, (0.84, 0.15, 0.16)) > 1e-4  # tab:red
    assert _coloured_fraction(image, (0.17, 0.63, 0.17)) > 1e-4  # tab:green
    assert _coloured_fraction(image, (0.12, 0.47, 0.71)) > 1e-4  # tab:blue
    # what was drawn, as the command reports it: every series of the run, nothing else missing
    drawn = dict(part.rsplit(" ", 1) for part in text.split("(", 1)[1].split(")")[0].split(", "))
    assert {"demonstration", "learned", "executed", "generations", "commands", "encoders"} <= set(
        drawn)
    log = open_log(run_log)
    assert int(drawn["generations"]) == 5
    assert int(drawn["commands"]) == log.counts["epuck/epuck/cmd/wheels"]
    assert int(drawn["encoders"]) == log.counts["epuck/epuck/link/encoders"]
    assert "not in the log" not in text  # a result on stdout; what is not drawn: stderr


def _job_log(path: Path, *, fitness: float, result_path: list[list[float]],
             parameters: dict, arena: dict | None, seed: int = 3) -> None:
    t0 = 1_800_000_000_000_000_000
    with Recorder(path, "epuck", clock_ns=lambda: t0) as rec:
        job = m.JobRequest(job="j1", demonstrations=[m.DemoSpec(name="sine")], arena=arena,
                           parameters=parameters, scale=0.05, seed=seed, mode="improved")
        rec.record_message("job/request", m.encode(job), t0)
        for g in range(1, 4):
            rec.record_message("learner/generation", m.encode(m.Generation(
                job="j1", generation=g, best=0.5 + 0.1 * g, mean_selected=0.4 + 0.1 * g,
                mean_population=0.3 + 0.1 * g, area_fraction=0.5, elapsed_ms=10.0)),
                t0 + g * 1_000_000)
        rec.record_message("learner/result", m.encode(m.LearnerResult(
            job="j1", path=result_path, fitness=fitness, generations=3, parameters=parameters,
            seed=seed, mean_distance=0.1)), t0 + 5_000_000)


ARENA = {"bounds": [[-0.5, 6.8], [-2.0, 2.0]],
         "obstacles": [{"circle": {"center": [1.57, 1.6], "radius": 0.2}},
                       {"box": {"min": [4.0, 1.2], "max": [4.4, 1.6]}}]}


def test_plot_draws_obstacles_and_a_recomputed_distribution_area(tmp_path: Path) -> None:
    from learner.demos import builtin_demo
    from learner.eda import learn
    from learner.params import LearnerParameters

    parameters = {"population": 16, "selected": 4, "generations": 2}
    params = LearnerParameters.from_dict({**parameters, "mode": "improved"})
    from learner.arena import arena_from_dict

    result = learn([builtin_demo("sine")], arena_from_dict(ARENA), params, seed=3)
    path = tmp_path / "job.mcap"
    _job_log(path, fitness=float(result.best_fitness),
             result_path=np.asarray(result.best_path).tolist(), parameters=parameters,
             arena=ARENA)
    log = open_log(path)
    area = relearn_area(log)
    assert area is not None and area.fraction == pytest.approx(result.final_area.fraction)
    summary = plot_log(log, tmp_path / "job.png", area=area)
    assert summary.drawn["obstacles"] == 2
    assert summary.drawn["distribution_area"] > 0
    assert summary.area_fraction == pytest.approx(area.fraction)
    assert "executed path" in summary.missing and "cmd/wheels" in summary.missing
    image = _image(tmp_path / "job.png")
    assert _coloured_fraction(image, (0.55, 0.55, 0.55), tol=0.03) > 1e-4  # grey obstacles
    # a log whose fitness the re-run does not reproduce gets no area
    wrong = tmp_path / "wrong.mcap"
    _job_log(wrong, fitness=0.123, result_path=[[0, 0], [1, 1]], parameters=parameters,
             arena=ARENA)
    assert relearn_area(open_log(wrong)) is None


def test_plot_cli_area_flag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wrong = tmp_path / "wrong.mcap"
    _job_log(wrong, fitness=0.123, result_path=[[0, 0], [1, 1]],
             parameters={"population": 16, "selected": 4, "generations": 1}, arena=None)
    assert cli.main(["plot", str(wrong), "-o", str(tmp_path / "w.png"), "--area"]) == 0
    captured = capsys.readouterr()
    assert "could not be reproduced" in captured.err
    assert (tmp_path / "w.png").stat().st_size > 10_000


def test_plot_of_a_log_with_almost_nothing(tmp_path: Path) -> None:
    path = tmp_path / "sample.mcap"
    write_sample_log(path, n_wheels=20)
    summary = plot_log(open_log(path), tmp_path / "sample.png")
    assert summary.drawn["commands"] == 21
    assert (tmp_path / "sample.png").stat().st_size > 10_000
    empty = tmp_path / "empty.mcap"
    with Recorder(empty, "epuck"):
        pass
    summary = plot_log(open_log(empty), tmp_path / "empty.png")
    assert not summary.drawn
    assert {"executed path", "learner/generation", "cmd/wheels", "link/encoders"} <= set(
        summary.missing)


def test_plot_without_matplotlib(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "sample.mcap"
    write_sample_log(path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    with pytest.raises(PlotUnavailableError, match=r"epuck-hil\[plot\]"):
        plot_log(open_log(path), tmp_path / "x.png")
    assert cli.main(["plot", str(path), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "matplotlib" in err and "pip install" in err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("kind", ["zero", "text", "truncated", "other-profile", "missing"])
def test_plot_bad_log_is_one_line_and_exit_2(kind: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from tests.epuck_hil.test_replay import _bad_logs

    good = tmp_path / "good.mcap"
    write_sample_log(good)
    path = _bad_logs(tmp_path, good)[kind]
    assert cli.main(["plot", str(path), "-o", str(tmp_path / "out.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err
    assert ("recover" in err) == (kind == "truncated"), err  # no recover for a missing file
    assert not (tmp_path / "out.png").exists()


def test_plot_on_a_missing_file_names_it_and_no_recover(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.mcap"
    assert cli.main(["plot", str(missing), "-o", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err == f"epuck-hil plot: {missing}: no such file\n"


def test_a_long_series_is_thinned_to_a_bounded_size(monkeypatch: pytest.MonkeyPatch) -> None:
    """``plot`` keeps at most ``2 * SERIES_POINTS`` points of a series however long the log,
    evenly spaced in message order, and still counts every message."""
    from epuck_hil.viz import plot_log as P

    class FakeLog:
        def typed(self, suffix: str) -> object:
            return (m.WheelCommand(t_ns=i, seq=i, left=i, right=-i) for i in range(10_001))

    monkeypatch.setattr(P, "SERIES_POINTS", 100)
    series, count = P._series(FakeLog(), "cmd/wheels")  # type: ignore[arg-type]
    assert count == 10_001
    assert 100 <= len(series["t_ns"]) < 200
    steps = np.diff(series["t_ns"])
    assert len(set(steps.tolist())) == 1  # one stride: every k-th message
    assert series["t_ns"][0] == 0 and np.array_equal(series["right"], -series["left"])
