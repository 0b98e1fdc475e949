"""Distribution area: rasterise, fill between paths, dilate, free space, distance field."""

from __future__ import annotations

import numpy as np
import pytest

from learner.area import DistributionArea, Grid
from learner.arena import Arena, Circle
from learner.prrt import mutation_accepts


def _two_arcs():
    t = np.linspace(0, np.pi, 200)
    upper = np.column_stack((1 - np.cos(t), 0.5 * np.sin(t)))
    lower = np.column_stack((1 - np.cos(t), -0.5 * np.sin(t)))
    return np.stack((upper, lower))


def test_filled_envelope_between_paths():
    arena = Arena([[-0.5, 2.5], [-1, 1]])
    grid = Grid(arena, 0.025)
    paths = _two_arcs()
    filled = DistributionArea.from_paths(paths, grid, dilation=0.0, envelope="filled")
    tube = DistributionArea.from_paths(paths, grid, dilation=0.0, envelope="tube")
    centre = np.array([[1.0, 0.0], [0.5, 0.1], [1.5, -0.2]])
    assert filled.contains(centre).all()
    assert not tube.contains(centre).any()
    assert filled.contains(paths.reshape(-1, 2)).all()
    # The ellipse-like region of half-axes 1 and 0.5: area π/2 ≈ 1.571 of an arena of 6.
    assert filled.fraction * arena.volume == pytest.approx(np.pi / 2, rel=0.05)
    assert not filled.contains(np.array([[1.0, 0.7], [-0.3, 0.0]])).any()


def test_dilation_and_distance_field():
    arena = Arena([[0, 4], [-1, 1]])
    grid = Grid(arena, 0.025)
    line = np.linspace([0.5, 0.0], [3.5, 0.0], 50)[None]
    area = DistributionArea.from_paths(line, grid, dilation=0.2)
    assert area.contains(np.array([[2.0, 0.19], [2.0, -0.19]])).all()
    assert not area.contains(np.array([[2.0, 0.25]])).any()
    imp = area.impedance(np.array([[2.0, 0.0], [2.0, 0.5], [2.0, 0.8]]))
    assert imp[0] == 0.0
    assert imp[1] == pytest.approx(0.3, abs=0.03)
    assert imp[2] == pytest.approx(0.6, abs=0.03)
    assert np.isinf(area.impedance(np.array([[10.0, 0.0]])))[0]
    assert area.fraction == pytest.approx((3.0 * 0.4 + np.pi * 0.04) / 8.0, rel=0.06)


def test_area_excludes_obstacles():
    arena = Arena([[0, 4], [-1, 1]], [Circle(np.array([2.0, 0.0]), 0.15)])
    grid = Grid(arena, 0.025)
    line = np.linspace([0.5, 0.0], [3.5, 0.0], 50)[None]
    area = DistributionArea.from_paths(line, grid, dilation=0.3)
    assert not area.contains(np.array([[2.0, 0.0], [2.1, 0.05]])).any()
    assert area.contains(np.array([[2.0, 0.25]])).all()
    assert DistributionArea.everywhere(grid).fraction == pytest.approx(
        1 - np.pi * 0.15**2 / 8, abs=0.002
    )


def test_fill_is_binary_fill_holes():
    from scipy import ndimage

    arena = Arena([[0, 3], [-1, 1]])
    grid = Grid(arena, 0.05)
    rng = np.random.default_rng(0)
    for _ in range(20):
        blobs = ndimage.binary_dilation(rng.random(grid.shape) > 0.93)
        rings = blobs ^ ndimage.binary_erosion(blobs)
        assert np.array_equal(grid.fill(rings), ndimage.binary_fill_holes(rings))
    paths = _two_arcs()
    raw = Grid(Arena([[-0.5, 2.5], [-1, 1]]), 0.025).rasterise(paths)
    assert np.array_equal(
        Grid(Arena([[-0.5, 2.5], [-1, 1]]), 0.025).fill(raw), ndimage.binary_fill_holes(raw)
    )


def test_rasterise_touches_every_cell_of_the_segments():
    arena = Arena([[0, 4], [-1, 1]])
    grid = Grid(arena, 0.025)
    line = np.array([[[0.5, 0.0], [3.5, 0.0]], [[1.0, -0.5], [1.0, 0.5]]])
    raw = grid.rasterise(line)
    dense = np.concatenate([np.linspace(p[0], p[1], 2000) for p in line])
    idx, inside = grid.index(dense)
    assert inside.all() and raw[idx].all()
    assert raw.sum() == pytest.approx(3.0 / 0.025 + 1.0 / 0.025, abs=4)


@pytest.mark.parametrize(("scale", "p_m"), [(1.0, 0.5), (0.3, 0.5), (1.0, 0.0), (1.0, 1.0)])
def test_acceptance_thresholds_are_the_mutation_test(scale, p_m):
    arena = Arena([[0, 4], [-1, 1]])
    grid = Grid(arena, 0.025)
    line = np.linspace([0.5, 0.0], [3.5, 0.0], 50)[None]
    area = DistributionArea.from_paths(line, grid, dilation=0.1)
    table = area.acceptance_thresholds(scale, p_m)
    rng = np.random.default_rng(3)
    points = np.column_stack((rng.uniform(0, 4, 4000), rng.uniform(-1, 1, 4000)))
    points[:3] = [[4.0, 1.0], [4.0, 0.0], [0.0, -1.0]]  # on the bounds
    u = rng.random(len(points))
    cells = ((points - grid.origin) * (1.0 / grid.cell)).astype(np.int64) @ grid.padded_strides
    inside, impedance = area.query(points)
    expected = inside | (~inside & mutation_accepts(impedance, u, scale, p_m))
    assert np.array_equal(u > table[cells], expected)
    assert area.acceptance_thresholds(scale, p_m) is table  # cached


@pytest.mark.parametrize("obstacle", [False, True])
def test_area_with_a_reach_is_the_same_area(obstacle):
    arena = Arena([[0, 6], [-2, 2]], [Circle(np.array([3.0, 0.4]), 0.2)] if obstacle else [])
    grid = Grid(arena, 0.025)
    x = np.linspace(0.5, 5.5, 200)
    paths = np.stack([np.column_stack((x, a * np.sin(x))) for a in (0.3, 0.4)])
    full = DistributionArea.from_paths(paths, grid, dilation=0.1)
    near = DistributionArea.from_paths(paths, grid, dilation=0.1, reach=0.2)
    assert np.array_equal(near.mask, full.mask)
    for scale, p_m in [(0.25, 0.5), (0.1, 0.5), (1.0, 0.5), (1.0, 0.0)]:
        assert np.array_equal(
            near.acceptance_thresholds(scale, p_m), full.acceptance_thresholds(scale, p_m)
        )
    assert np.array_equal(near.distance, full.distance)  # the full field, when it is asked for
