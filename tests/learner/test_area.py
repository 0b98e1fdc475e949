"""Distribution area: rasterise, fill between paths, dilate, free space, thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from learner.area import DistributionArea, Grid
from learner.arena import Arena, Circle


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
    assert filled.fraction * 6.0 == pytest.approx(np.pi / 2, rel=0.05)
    assert not filled.contains(np.array([[1.0, 0.7], [-0.3, 0.0]])).any()


def test_dilation():
    arena = Arena([[0, 4], [-1, 1]])
    grid = Grid(arena, 0.025)
    line = np.linspace([0.5, 0.0], [3.5, 0.0], 50)[None]
    area = DistributionArea.from_paths(line, grid, dilation=0.2)
    assert area.contains(np.array([[2.0, 0.19], [2.0, -0.19]])).all()
    assert not area.contains(np.array([[2.0, 0.25], [10.0, 0.0]])).any()
    assert area.fraction == pytest.approx((3.0 * 0.4 + np.pi * 0.04) / 8.0, rel=0.06)


def test_area_excludes_where_the_body_does_not_fit():
    arena = Arena([[0, 4], [-1, 1]], [Circle(np.array([2.0, 0.0]), 0.15)])
    grid = Grid(arena, 0.025, margin=0.05)
    line = np.linspace([0.5, 0.0], [3.5, 0.0], 50)[None]
    area = DistributionArea.from_paths(line, grid, dilation=0.3)
    assert not area.contains(np.array([[2.0, 0.0], [2.1, 0.05], [2.0, 0.19]])).any()
    assert area.contains(np.array([[2.0, 0.25]])).all()


def test_rasterise_touches_every_cell_of_the_segments():
    grid = Grid(Arena([[0, 4], [-1, 1]]), 0.025)
    line = np.array([[[0.5, 0.0], [3.5, 0.0]], [[1.0, -0.5], [1.0, 0.5]]])
    raw = grid.rasterise(line)
    dense = np.concatenate([np.linspace(p[0], p[1], 2000) for p in line])
    idx, inside = grid.cells(dense)
    assert inside.all() and raw[idx].all()
    assert raw.sum() == pytest.approx(3.0 / 0.025 + 1.0 / 0.025, abs=4)


@pytest.mark.parametrize(("scale", "p_m"), [(1.0, 0.5), (0.3, 0.5), (1.0, 0.0), (1.0, 1.0)])
def test_acceptance_thresholds_are_the_mutation_test(scale, p_m):
    grid = Grid(Arena([[0, 4], [-1, 1]]), 0.025)
    line = np.linspace([0.5, 0.0], [3.5, 0.0], 50)[None]
    area = DistributionArea.from_paths(line, grid, dilation=0.1)
    table = area.acceptance_thresholds(scale, p_m).reshape(grid.padded_shape)
    i = int(2.0 / 0.025)
    for y, impedance in ((0.0, 0.0), (0.3, 0.2), (0.6, 0.5), (0.95, 0.85)):
        j = int((y + 1.0) / 0.025)
        if impedance == 0:
            assert table[i, j] == -1.0
            continue
        # u ~ U(0, A) > P_m is U(0, 1) > P_m / A: the threshold, +inf when A ≤ P_m.
        acceptance = np.exp(-impedance / scale)
        expected = p_m / acceptance if p_m < acceptance else np.inf
        assert table[i, j] == pytest.approx(expected, rel=0.15, abs=1e-9)
    assert np.isinf(table[-1]).all()  # the padding cells are outside the grid
