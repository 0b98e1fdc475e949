"""PRRT-Connect: mutation acceptance (statistics), area constraint, connectivity, body, failure."""

from __future__ import annotations

import numpy as np
import pytest

from learner.area import DistributionArea, Grid
from learner.arena import Arena, Box, Circle
from learner.demos import builtin_demo, resample_arc_length
from learner.prrt import PlanOptions, acceptance_probability, plan_paths


def _sine():
    sine = builtin_demo("sine")
    return sine, Arena(sine.arena_bounds)


@pytest.mark.parametrize("impedance", [0.0, 0.3, 0.6, 0.69, 0.8])
def test_acceptance_probability(impedance):
    expected = max(0.0, 1.0 - 0.5 / np.exp(-impedance))
    assert acceptance_probability(impedance, 1.0, 0.5) == pytest.approx(expected)


def test_paths_connect_start_and_goal_with_step_segments():
    sine, arena = _sine()
    paths = plan_paths(arena, sine.start, sine.goal, 20, np.random.default_rng(0))
    assert len(paths) == 20
    for p in paths:
        assert np.array_equal(p[0], sine.start) and np.array_equal(p[-1], sine.goal)
        assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() <= 0.1 + 1e-9


def test_same_seed_same_paths():
    sine, arena = _sine()
    a = plan_paths(arena, sine.start, sine.goal, 5, np.random.default_rng(7))
    b = plan_paths(arena, sine.start, sine.goal, 5, np.random.default_rng(7))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_area_constrains_nodes_without_mutation():
    sine, arena = _sine()
    band = resample_arc_length(sine.points, 200)[None]
    area = DistributionArea.from_paths(band, Grid(arena, 0.025), dilation=0.3)
    options = PlanOptions(mutation_probability=1.0)  # nothing outside the area is accepted
    paths = plan_paths(
        arena, sine.start, sine.goal, 10, np.random.default_rng(1), options, area=area
    )
    assert paths
    for p in paths:
        assert area.contains(p[1:-1]).all()


def test_mutation_lets_nodes_leave_the_area_but_not_far():
    sine, arena = _sine()
    band = resample_arc_length(sine.points, 200)[None]
    grid = Grid(arena, 0.025)
    area = DistributionArea.from_paths(band, grid, dilation=0.1)
    paths = plan_paths(arena, sine.start, sine.goal, 10, np.random.default_rng(1), area=area)
    outside = np.concatenate([p[~area.contains(p)] for p in paths])
    assert len(outside) > 0
    # Never beyond the distance where Acceptance = P_m (ℓ ln 2) from the envelope, plus a cell.
    nearest = np.min(np.linalg.norm(outside[:, None] - band[0][None], axis=2), axis=1)
    assert nearest.max() <= 0.1 + np.log(2) + 0.05


@pytest.mark.parametrize("extend_from", ["sample", "other-tree"])
@pytest.mark.parametrize("sigma_rule", ["std", "variance"])
@pytest.mark.parametrize("sigma_distance", ["nearest", "root"])
def test_options_run(extend_from, sigma_rule, sigma_distance):
    sine, arena = _sine()
    options = PlanOptions(
        extend_from=extend_from, sigma_rule=sigma_rule, sigma_distance=sigma_distance
    )
    paths = plan_paths(arena, sine.start, sine.goal, 5, np.random.default_rng(3), options)
    assert len(paths) == 5


def test_margin_is_kept_from_every_obstacle():
    sine = builtin_demo("sine")
    obstacles = [
        Box(np.array([2.0, -2.0]), np.array([2.3, 1.0])),
        Circle(np.array([4.5, 0.0]), 0.4),
    ]
    arena = Arena(sine.arena_bounds, obstacles)
    paths = plan_paths(
        arena, sine.start, sine.goal, 6, np.random.default_rng(4), PlanOptions(margin=0.3)
    )
    assert len(paths) == 6
    for p in paths:
        assert arena.clearance(p) > 0.3


def test_unreachable_goal_connects_nothing():
    arena = Arena([[0, 4], [-1, 1]], [Box(np.array([1.9, -1.0]), np.array([2.1, 1.0]))])
    options = PlanOptions(max_iterations=300)
    paths = plan_paths(
        arena, np.array([0.5, 0.0]), np.array([3.5, 0.0]), 3, np.random.default_rng(0), options
    )
    assert paths == []


def test_three_dimensions():
    arena = Arena([[0, 3], [-1, 1], [-1, 1]], [Circle(np.array([1.5, 0.0, 0.0]), 0.4)])
    start, goal = np.array([0.2, 0.0, 0.0]), np.array([2.8, 0.0, 0.0])
    paths = plan_paths(arena, start, goal, 4, np.random.default_rng(2))
    assert len(paths) == 4
    assert all(arena.clearance(p) > 0 for p in paths)
