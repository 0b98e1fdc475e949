"""Fitness (eq. 1–2): hand-computed values and the paper-notes reference values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learner.demos import builtin_demo, resample_batch
from learner.fitness import DemoSet, fitness, normalised_distance, path_distance


def test_hand_computed_parallel_lines():
    demo = np.array([[0.0, 0.0], [1.0, 0.0]])
    path = np.array([[0.0, 0.5], [1.0, 0.5]])
    assert path_distance(path, demo, points=3) == pytest.approx(0.5)
    assert fitness(path, demo, points=3) == pytest.approx(math.exp(-0.5))
    assert normalised_distance(path, demo, points=3) == pytest.approx(0.5)


def test_hand_computed_weights():
    demo = np.array([[0.0, 0.0], [2.0, 0.0]])
    path = np.array([[0.0, 1.0], [2.0, 1.0]])
    # W = diag(1, 4): sqrt(4 * 1²) = 2 at every point.
    assert path_distance(path, demo, weights=[1.0, 4.0], points=10) == pytest.approx(2.0)
    assert path_distance(path, demo, weights=np.diag([1.0, 4.0]), points=10) == pytest.approx(2.0)


def test_hand_computed_arc_length_alignment():
    # A path twice as fast on its first half: arc-length resampling aligns it exactly.
    demo = np.array([[0.0, 0.0], [4.0, 0.0]])
    path = np.array([[0.0, 0.0], [3.0, 0.0], [3.5, 0.0], [4.0, 0.0]])
    assert path_distance(path, demo) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("amplitude", "expected"), [(0.5, 0.750), (0.75, 0.868), (0.9, 0.946)])
def test_reference_scaled_sine(amplitude, expected):
    demo = builtin_demo("sine")
    x = np.linspace(0, 2 * np.pi, 2000)
    path = np.column_stack((x, amplitude * np.sin(x)))
    assert fitness(path, demo) == pytest.approx(expected, abs=1.5e-3)


def test_reference_straight_line_and_self():
    demo = builtin_demo("sine")
    line = np.array([[0.0, 0.0], [2 * np.pi, 0.0]])
    assert fitness(line, demo) == pytest.approx(0.550, abs=1e-3)
    assert fitness(demo.points, demo) == pytest.approx(1.0, abs=1e-12)
    assert demo.length == pytest.approx(7.640, abs=1e-3)


def test_mean_over_demos_and_batch():
    a = builtin_demo("sine")
    line = np.array([[0.0, 0.0], [2 * np.pi, 0.0]])
    both = fitness(line, [a, a.points])
    assert both == pytest.approx(fitness(line, a))
    ds = DemoSet([a, a])
    paths = np.stack([np.linspace([0, 0], [2 * np.pi, 0], 200), a.points[::5][:200]])
    f, d = ds.evaluate(paths)
    assert f[0] == pytest.approx(0.550, abs=1e-3)
    assert d[0] == pytest.approx(-math.log(f[0]), rel=1e-9)


def _interp_reference(p, n):
    cum = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))))
    t = np.linspace(0.0, cum[-1], n)
    return np.column_stack([np.interp(t, cum, p[:, k]) for k in range(p.shape[1])])


def test_resampling_edge_cases_against_interpolation():
    rng = np.random.default_rng(0)
    paths = np.cumsum(rng.random((12, 40, 2)) - [0.2, 0.5], axis=1)
    paths[1, 5] = paths[1, 4]  # a zero-length segment
    paths[2] = paths[2, :1]  # a single point, repeated
    paths[3, -3:] = paths[3, -4]  # a repeated end
    for n in (2, 7, 100):
        batch = resample_batch(paths, n)
        for p, b in zip(paths, batch, strict=True):
            assert np.allclose(b, _interp_reference(p, n), rtol=0, atol=1e-9)
            assert np.array_equal(b[0], p[0]) and np.array_equal(b[-1], p[-1])


def test_batch_fitness_is_the_single_path_fitness():
    ds = DemoSet([builtin_demo("sine")], weights=[1.0, 2.0])
    rng = np.random.default_rng(1)
    paths = np.cumsum(rng.normal(0, 0.1, (5, 60, 2)), axis=1)
    f, _ = ds.evaluate(paths)
    for p, fp in zip(paths, f, strict=True):
        assert fp == pytest.approx(fitness(p, builtin_demo("sine"), weights=[1.0, 2.0]), rel=1e-12)
