"""The compiled kernels (learner.compiled) compute what the numpy code computes, to the last bit."""

from __future__ import annotations

import numpy as np
import pytest

from learner import accel
from learner.area import DistributionArea, Grid
from learner.arena import Arena, Box, Circle
from learner.demos import builtin_demo, resample_arc_length
from learner.eda import _bends_lengths, learn
from learner.fitness import DemoSet, _distances, resample_coords
from learner.params import LearnerParameters
from learner.prrt import plan_paths

jit = accel.kernels()
pytestmark = pytest.mark.skipif(jit is None, reason="numba not available")


def _polylines(rng: np.random.Generator, m: int, b: int, r: int) -> np.ndarray:
    """Random polylines (m, B, R), some with repeated points and one of zero length."""
    c = rng.normal(size=(m, b, r)).cumsum(axis=2)
    if r > 6:
        c[:, 0, 3:6] = c[:, 0, 3:4]  # repeated points
    c[:, -1] = c[:, -1, :1]  # all points the same: zero length
    return c


@pytest.mark.parametrize(
    ("m", "points", "weights"),
    [(2, 100, None), (2, 37, [1.0, 2.5]), (2, 300, None), (3, 100, [0.5, 1.0, 2.0]), (2, 5, None)],
)
def test_fitness_kernels_are_the_numpy_code_bit_for_bit(m, points, weights, monkeypatch):
    rng = np.random.default_rng(points + m)
    demos = [rng.normal(size=(40, m)).cumsum(axis=0) for _ in range(2)]
    ds = DemoSet(demos, weights, points)
    for r in (2, 3, 9, 200, 333):
        c = _polylines(rng, m, 17, r)
        d = c[:, :, 1:] - c[:, :, :-1]
        seg = np.sqrt((d * d).sum(axis=0))
        with monkeypatch.context() as numpy_only:
            numpy_only.setattr(accel, "kernels", lambda: None)
            numpy_g = resample_coords(c, points)
            numpy_d = _distances(numpy_g, ds._demo_c, ds.weights)
        assert np.array_equal(resample_coords(c, points), numpy_g)
        assert np.array_equal(resample_coords(c, points, seg), numpy_g)
        assert np.array_equal(ds.distances_coords(c), numpy_d)
        assert np.array_equal(ds.distances_coords(c, seg), numpy_d)


@pytest.mark.parametrize("m", [2, 3])
def test_turn_kernel_is_the_numpy_code_bit_for_bit(m, monkeypatch):
    rng = np.random.default_rng(m)
    for r in (3, 4, 50, 200):
        c = _polylines(rng, m, 23, r)
        c[:, 1, 5:] = c[:, 1, 4:5]  # a path that stops part way (zero-length segments)
        with monkeypatch.context() as numpy_only:
            numpy_only.setattr(accel, "kernels", lambda: None)
            want_turn, want_len = _bends_lengths(c)
        turn, lengths = _bends_lengths(c)
        assert np.array_equal(turn, want_turn, equal_nan=True)
        assert np.array_equal(lengths, want_len)


def test_pairwise_sum_is_numpys():
    rng = np.random.default_rng(5)
    for n in [*range(1, 140), 255, 256, 257, 1000, 4099]:
        a = rng.random(n) * 10.0 ** rng.uniform(-4, 4, n)
        assert jit._pairwise_sum(a, 0, n) == np.add.reduce(a), n


def test_planner_compiles_once_for_every_kind_of_problem():
    """2-D and 3-D, area or not, bias or not, obstacles or not: one machine-code specialisation
    (a second one would mean a silent ~10 s recompile in the daemon)."""
    sine = builtin_demo("sine")
    sel = np.stack([resample_arc_length(sine.points * [1.0, a], 200) for a in (1.0, 0.9)])
    free = Arena(sine.arena_bounds)
    disc = Arena(sine.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)])
    area = DistributionArea.from_paths(sel, Grid(free, 0.025), dilation=0.1)
    rng = np.random.default_rng(0)
    plan_paths(disc, sine.start, sine.goal, 3, rng)
    plan_paths(free, sine.start, sine.goal, 3, rng, area=area, bias=0.5, bias_paths=sel, needed=2)
    box3 = Arena(
        [[0, 3], [-1, 1], [-1, 1]], [Box(np.array([1.0, -0.3, -0.3]), np.array([2, 0.3, 0.3]))]
    )
    plan_paths(box3, np.zeros(3), np.array([3.0, 0.0, 0.0]), 3, rng, max_iterations=300)
    assert len(jit.run_block.signatures) == 1
    assert len(jit.extract.signatures) == 1


@pytest.mark.parametrize("mode", ["improved", "paper"])
def test_learn_gives_the_same_result_with_and_without_the_kernels(mode, monkeypatch):
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)])
    params = LearnerParameters(mode=mode, generations=4, population=20, selected=5)
    compiled = learn(sine, arena=arena, params=params, seed=3)
    monkeypatch.setattr(accel, "kernels", lambda: None)
    plain = learn(sine, arena=arena, params=params, seed=3)
    assert np.array_equal(compiled.best_path, plain.best_path)
    assert np.array_equal(compiled.final_population, plain.final_population)
    assert [h.best for h in compiled.history] == [h.best for h in plain.history]
    assert [h.mean_selected for h in compiled.history] == [h.mean_selected for h in plain.history]
