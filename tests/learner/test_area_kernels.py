"""The compiled area kernels (learner.area_kernels) give scipy's results, to the last bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from learner import area as area_module
from learner.area import DistributionArea, Grid
from learner.arena import Arena, Circle
from learner.demos import builtin_demo
from learner.eda import learn
from learner.params import LearnerParameters

kernels = area_module._kernels()
pytestmark = pytest.mark.skipif(kernels is None, reason="numba not available")


def _masks(rng: np.random.Generator, count: int):
    """Random boolean grids from 1×1 to 60×60, sparse to dense, plus lines and single cells."""
    for _ in range(count):
        n0, n1 = (int(n) for n in rng.integers(1, 61, 2))
        yield rng.random((n0, n1)) < rng.choice([0.001, 0.01, 0.1, 0.5, 0.97])
    one = np.zeros((40, 30), dtype=bool)
    one[39, 0] = True
    yield one
    yield np.ones((7, 9), dtype=bool)
    line = np.zeros((50, 50), dtype=bool)
    line[np.arange(50), np.arange(50)] = True  # a diagonal: 8- but not 4-connected
    yield line


def test_distance_is_scipys_edt_bit_for_bit():
    rng = np.random.default_rng(7)
    checked = 0
    for features in _masks(rng, 1500):
        if not features.any():
            assert kernels.distance_to(features, 0.025) is None
            continue
        for cell in (1.0, 0.025, 0.1):
            want = ndimage.distance_transform_edt(~features) * cell
            got = kernels.distance_to(features, cell)
            assert got.dtype == np.float64 and got.shape == features.shape
            assert np.array_equal(got.view(np.int64), want.view(np.int64))
        checked += 1
    assert checked > 1000


def test_distance_of_a_transposed_or_sliced_view_is_the_same():
    rng = np.random.default_rng(3)
    features = rng.random((80, 50)) < 0.02
    view = features.T[5:40, ::2]
    want = ndimage.distance_transform_edt(~view)
    assert np.array_equal(kernels.distance_to(view, 1.0), want)


def test_fill_holes_is_scipys():
    rng = np.random.default_rng(11)
    for raw in _masks(rng, 1500):
        assert np.array_equal(kernels.fill_holes(raw), ndimage.binary_fill_holes(raw))
    ring = np.zeros((9, 9), dtype=bool)
    ring[2:7, 2:7] = True
    ring[3:6, 3:6] = False
    ring[4, 4] = True  # an island inside the hole
    filled = kernels.fill_holes(ring)
    assert filled[2:7, 2:7].all() and filled.sum() == 25


@pytest.mark.parametrize("m", [2, 3])
def test_rasterise_is_the_numpy_code(m, monkeypatch):
    rng = np.random.default_rng(m)
    bounds = [[-1.0, 4.0], [-2.0, 2.0], [0.0, 1.0]][:m]
    grid = Grid(Arena(bounds, []), 0.05)
    paths = [
        rng.normal(scale=0.3, size=(b, r, m)).cumsum(axis=1) for b, r in ((1, 2), (6, 50), (3, 200))
    ]
    paths.append(np.full((2, 5, m), 0.5))  # zero-length segments
    paths.append(np.full((1, 4, m), 9.0))  # wholly outside the grid
    compiled = [grid.rasterise(p) for p in paths]
    monkeypatch.setattr(area_module, "_kernels", lambda: None)
    for p, got in zip(paths, compiled, strict=True):
        assert np.array_equal(got, grid.rasterise(p))
    assert compiled[1].sum() > 50 and not compiled[-1].any()


def _reference_thresholds(area: DistributionArea, ell: float, pm: float) -> np.ndarray:
    """The threshold table computed the plain way: every cell, on the full distance field."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        thr = np.where(area.mask, -1.0, pm / np.exp(-area.distance / ell))
    thr = np.where(thr < 1.0, thr, np.inf)
    table = np.full(area.grid.padded_shape, np.inf)
    table[tuple(slice(0, n) for n in area.grid.shape)] = thr
    return table.ravel()


@pytest.mark.parametrize("obstacle", [False, True])
def test_areas_and_thresholds_are_the_same_with_and_without_kernels(obstacle, monkeypatch):
    sine = builtin_demo("sine")
    obstacles = [Circle(np.array([math.pi / 2, 0.9]), 0.3)] if obstacle else []
    arena = Arena(sine.arena_bounds, obstacles)
    grid = Grid(arena, 0.025)
    rng = np.random.default_rng(5)
    x = np.linspace(0.0, 2 * math.pi, 200)
    paths = np.stack([np.stack((x, a * np.sin(x)), axis=1) for a in rng.uniform(-0.2, 0.6, 8)])
    cases = [(0.1, math.log(2.0)), (0.04, 0.02), (0.1, None), (0.0, None)]
    built = []
    for use in (True, False):
        if not use:
            monkeypatch.setattr(area_module, "_kernels", lambda: None)
        built.append(
            [
                DistributionArea.from_paths(paths, grid, dilation=d, envelope=env, reach=reach)
                for d, reach in cases
                for env in ("filled", "tube")
            ]
        )
    for compiled, plain in zip(*built, strict=True):
        assert np.array_equal(compiled.mask, plain.mask)
        assert np.array_equal(compiled.distance, plain.distance)
        for ell, pm in ((1.0, 0.5), (0.04, 0.5), (1.0, 0.0), (0.3, 0.9)):
            table = compiled.acceptance_thresholds(ell, pm)
            assert np.array_equal(table, plain.acceptance_thresholds(ell, pm))
            assert np.array_equal(table, _reference_thresholds(plain, ell, pm))


@pytest.mark.parametrize("mode", ["improved", "paper"])
def test_learn_gives_the_same_result_with_and_without_the_area_kernels(mode, monkeypatch):
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds, [Circle(np.array([math.pi / 2, 0.9]), 0.3)])
    params = LearnerParameters(mode=mode, generations=4, population=20, selected=5)
    compiled = learn(sine, arena=arena, params=params, seed=4)
    monkeypatch.setattr(area_module, "_kernels", lambda: None)
    plain = learn(sine, arena=arena, params=params, seed=4)
    assert np.array_equal(compiled.best_path, plain.best_path)
    assert np.array_equal(compiled.final_population, plain.final_population)
    assert [h.mean_selected for h in compiled.history] == [h.mean_selected for h in plain.history]
    assert np.array_equal(compiled.final_area.mask, plain.final_area.mask)


def test_each_area_kernel_compiles_once_for_warm_and_for_learning():
    kernels.warm()
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds, [Circle(np.array([math.pi / 2, 0.9]), 0.3)])
    for mode in ("improved", "paper"):
        params = LearnerParameters(mode=mode, generations=3, population=12, selected=4)
        learn(sine, arena=arena, params=params, seed=1)
    for kernel in (kernels._distance_to, kernels._fill_holes, kernels._rasterise, kernels._ring):
        assert len(kernel.signatures) == 1, kernel
