"""The EDA loop: parameters, determinism, smoothness, result format, obstacle handling."""

from __future__ import annotations

import json

import numpy as np
import pytest

from learner.arena import Arena, Circle
from learner.demos import builtin_demo, resample_arc_length
from learner.eda import learn
from learner.errors import ArenaFormatError, DemoFormatError, ParameterError
from learner.params import LearnerParameters
from learner.smoothing import max_turn_deg, self_crossings


def test_parameter_defaults_and_round_trip():
    p = LearnerParameters()
    assert (p.population, p.selected, p.step, p.resample_points, p.grid) == (
        50,
        10,
        0.1,
        100,
        0.025,
    )
    assert (p.generations, p.mode, p.mutation_probability, p.impedance_scale) == (
        36,
        "improved",
        0.5,
        1.0,
    )
    assert (p.sigma_rule, p.sigma_distance, p.extend_from, p.envelope) == (
        "std",
        "nearest",
        "sample",
        "filled",
    )
    assert LearnerParameters.from_dict(p.to_dict()) == p
    assert json.loads(json.dumps(p.to_dict()))["mode"] == "improved"


@pytest.mark.parametrize(
    ("data", "pattern"),
    [
        ({"population": 1}, "population: must be an integer ≥ 2"),
        ({"selected": 50}, "selected: must be smaller than population"),
        ({"mode": "fast"}, "mode: must be one of paper, improved"),
        ({"step": -1.0}, "step: must be a positive number"),
        ({"mutation_probability": 2}, r"mutation_probability: must be in \[0, 1\]"),
        ({"weights": "abc"}, "weights: expected a list"),
        ({"weights": [1, -1]}, "weights: must be a tuple of numbers ≥ 0"),
        ({"extend_from": "root"}, "extend_from: must be one of sample, other-tree"),
        ({"sigma_distance": "tree"}, "sigma_distance: must be one of nearest, root"),
        ({"sigma_distance": None}, "sigma_distance: must be one of nearest, root"),
        ({"generations": 2.5}, "generations: must be an integer"),
        ({"colour": 1}, "unknown learner parameter 'colour'"),
        ({"target_fitness": 1.5}, r"target_fitness: must be in \(0, 1\]"),
    ],
)
def test_parameter_errors_name_the_field(data, pattern):
    with pytest.raises(ParameterError, match=pattern):
        LearnerParameters.from_dict(data)


def _strip_time(history):
    return [{k: v for k, v in h.to_dict().items() if k != "elapsed_ms"} for h in history]


@pytest.mark.parametrize("mode", ["paper", "improved"])
def test_same_seed_same_result(mode):
    params = LearnerParameters(mode=mode, generations=4, population=20, selected=5)
    a = learn(builtin_demo("sine"), params=params, seed=7)
    b = learn(builtin_demo("sine"), params=params, seed=7)
    assert a.best_path.tobytes() == b.best_path.tobytes()
    assert a.final_population.tobytes() == b.final_population.tobytes()
    assert _strip_time(a.history) == _strip_time(b.history)
    c = learn(builtin_demo("sine"), params=params, seed=8)
    assert c.best_path.tobytes() != a.best_path.tobytes()


def test_result_json_and_callback():
    seen = []
    params = LearnerParameters(generations=3, population=20, selected=5)
    r = learn(builtin_demo("sine"), params=params, seed=1, on_generation=seen.append)
    assert [g.generation for g in seen] == [1, 2, 3]
    doc = json.loads(json.dumps(r.to_json()))
    for key in (
        "best_fitness",
        "mean_distance",
        "normalised_distance",
        "generations",
        "path",
        "collision_free",
        "parameters",
        "seed",
    ):
        assert key in doc
    assert set(doc["generations"][0]) >= {
        "generation",
        "best",
        "mean_selected",
        "mean_population",
        "area_fraction",
        "elapsed_ms",
    }
    assert doc["best_fitness"] == pytest.approx(np.exp(-doc["mean_distance"]))
    assert doc["normalised_distance"] == pytest.approx(doc["mean_distance"] / 7.6404, rel=1e-3)
    assert doc["path"][0] == [0.0, 0.0]


def test_termination_target_and_stall():
    params = LearnerParameters(generations=30, target_fitness=0.8, population=20, selected=5)
    r = learn(builtin_demo("sine"), params=params, seed=0)
    assert len(r.history) < 30 and r.history[-1].best_so_far >= 0.8
    params = LearnerParameters(mode="paper", generations=30, stall=2, population=20, selected=5)
    r = learn(builtin_demo("sine"), params=params, seed=0)
    assert len(r.history) < 30


def test_bad_inputs():
    sine = builtin_demo("sine")
    with pytest.raises(ArenaFormatError, match=r"start .* inside an obstacle"):
        learn(sine, Arena(sine.arena_bounds, [Circle(np.array([0.0, 0.0]), 0.2)]))
    with pytest.raises(ArenaFormatError, match="3-D arena"):
        learn(sine, Arena([[-1, 7], [-2, 2], [-1, 1]]))
    with pytest.raises(DemoFormatError, match="dimensions"):
        learn([sine, np.zeros((2, 3)) + [[0, 0, 0], [1, 1, 1]]])
    with pytest.raises(ParameterError, match="weights"):
        learn(sine, params=LearnerParameters(weights=(1.0, 1.0, 1.0)))


def _check_smooth(path, start, goal):
    r = resample_arc_length(path, 200)
    assert max_turn_deg(r) <= 10.0
    assert self_crossings(r) == 0
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)


@pytest.mark.parametrize("mode", ["paper", "improved"])
def test_returned_path_is_smooth(mode):
    sine = builtin_demo("sine")
    r = learn(sine, params=LearnerParameters(mode=mode, generations=6), seed=3)
    _check_smooth(r.best_path, sine.start, sine.goal)
    assert r.max_turn_deg <= 10.0 and not r.self_intersecting


def test_several_demonstrations_and_default_arena():
    x = np.linspace(0, 4, 50)
    demos = [np.column_stack((x, 0.5 * np.sin(x))), np.column_stack((x, 0.6 * np.sin(x)))]
    r = learn(demos, params=LearnerParameters(generations=5, population=20, selected=5), seed=0)
    assert r.arena.bounds[0].tolist() == pytest.approx([-0.4, 4.4])
    assert r.best_fitness > 0.8 and r.collision_free


def test_three_dimensional_demonstration():
    t = np.linspace(0, 2 * np.pi, 100)
    demo = np.column_stack((t, np.sin(t), 0.5 * np.cos(t)))
    params = LearnerParameters(generations=4, population=20, selected=5, grid=0.1)
    r = learn(demo, params=params, seed=0)
    assert r.best_path.shape[1] == 3 and r.collision_free and r.best_fitness > 0.5


def _crosses_brute_force(path):
    p = np.asarray(path, dtype=float)
    a, b = p[:-1], p[1:]
    for i in range(len(a)):
        for j in range(i + 2, len(a)):
            r, s = b[i] - a[i], b[j] - a[j]
            denom = r[0] * s[1] - r[1] * s[0]
            if denom == 0:
                continue
            q = a[j] - a[i]
            t = (q[0] * s[1] - q[1] * s[0]) / denom
            u = (q[0] * r[1] - q[1] * r[0]) / denom
            if 0 <= t <= 1 and 0 <= u <= 1:
                return True
    return False


def test_self_intersection_check_is_exhaustive():
    rng = np.random.default_rng(5)
    found = 0
    for trial in range(150):
        k = int(rng.integers(4, 40))
        path = np.cumsum(rng.normal(0, 1, (k, 2)), axis=0)
        if trial % 7 == 0:
            path[k // 2] = path[k // 2 - 2]  # touching
        expected = _crosses_brute_force(path)
        assert (self_crossings(path) > 0) == expected
        found += expected
    assert 20 < found < 140


def test_subgoals_follow_the_fittest_path_only_near_obstacles():
    demo = builtin_demo("sine")
    dense = resample_arc_length(demo.points, 20_000)

    def off_demo(points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points[:, None] - dense[None], axis=2).min(axis=1)

    params = LearnerParameters(generations=4)
    free = learn(demo, params=params, seed=0)
    assert off_demo(free.subgoals).max() < 1e-3  # in free space the demonstration's points stay
    disc = Circle(np.array([np.pi / 2, 0.9]), 0.3)
    arena = Arena(demo.arena_bounds, [disc])
    near = learn(demo, arena, params, seed=0)
    assert np.array_equal(near.subgoals[[0, -1]], free.subgoals[[0, -1]])
    assert off_demo(near.subgoals).max() > 0.02  # they moved onto the fittest path
    assert arena.distances(near.subgoals).min() > params.clearance + params.step  # planner margin
