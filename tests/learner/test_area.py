"""Distribution area: rasterise, fill between paths, dilate, free space, distance field."""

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
