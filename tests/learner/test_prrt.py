"""PRRT-Connect: mutation acceptance (statistics), area constraint, connectivity, failure."""

from __future__ import annotations

import numpy as np
import pytest

from learner.area import DistributionArea, Grid
from learner.arena import Arena, Box
from learner.demos import builtin_demo, resample_arc_length
from learner.errors import PlanningError
from learner.prrt import acceptance_probability, mutation_accepts, plan_paths


@pytest.mark.parametrize("impedance", [0.0, 0.1, 0.3, 0.5, 0.6, 0.69, 0.8, 2.0])
def test_mutation_acceptance_rate(impedance):
    rng = np.random.default_rng(42)
    n = 200_000
    accepted = mutation_accepts(np.full(n, impedance), rng.random(n), 1.0, 0.5)
    p = acceptance_probability(impedance, 1.0, 0.5)
    expected = max(0.0, 1.0 - 0.5 / np.exp(-impedance))
    assert p == pytest.approx(expected)
    # Binomial: within 5 standard deviations.
    sd = np.sqrt(max(p * (1 - p), 1e-12) / n)
    assert accepted.mean() == pytest.approx(p, abs=5 * sd + 1e-9)
    if np.exp(-impedance) <= 0.5:
        assert not accepted.any()  # Acceptance < P_m never accepts


def test_paths_connect_start_and_goal_with_step_segments():
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds)
    paths, stats = plan_paths(arena, sine.start, sine.goal, 20, np.random.default_rng(0))
    assert stats.failed == 0
    for p in paths:
        assert np.array_equal(p[0], sine.start) and np.array_equal(p[-1], sine.goal)
        assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() <= 0.1 + 1e-9


def test_area_constrains_nodes_without_mutation():
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds)
    grid = Grid(arena, 0.025)
    band = resample_arc_length(sine.points, 200)[None]
    area = DistributionArea.from_paths(band, grid, dilation=0.3)
    # P_m = 1: nothing outside the area is ever accepted.
    paths, stats = plan_paths(
        arena,
        sine.start,
        sine.goal,
        10,
        np.random.default_rng(1),
        area=area,
        mutation_probability=1.0,
    )
    assert stats.mutations == 0
    for p in paths:
        assert area.contains(p[1:-1]).all()


def test_mutation_lets_nodes_leave_the_area():
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds)
    grid = Grid(arena, 0.025)
    band = resample_arc_length(sine.points, 200)[None]
    area = DistributionArea.from_paths(band, grid, dilation=0.1)
    paths, stats = plan_paths(arena, sine.start, sine.goal, 10, np.random.default_rng(1), area=area)
    assert stats.mutations > 0
    outside = np.concatenate([p[~area.contains(p)] for p in paths])
    # Never beyond the distance where Acceptance = P_m (ℓ ln 2), plus a cell.
    assert area.impedance(outside).max() <= np.log(2) + 0.03


@pytest.mark.parametrize("extend_from", ["sample", "other-tree"])
@pytest.mark.parametrize("sigma_rule", ["std", "variance"])
def test_options_run(extend_from, sigma_rule):
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds)
    paths, stats = plan_paths(
        arena,
        sine.start,
        sine.goal,
        5,
        np.random.default_rng(3),
        extend_from=extend_from,
        sigma_rule=sigma_rule,
    )
    assert stats.failed == 0 and all(p is not None for p in paths)


def test_speculation_gives_valid_trees_for_any_setting():
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds, [Box(np.array([2.0, -2.0]), np.array([2.3, 1.0]))])
    for spec in (1, 2, 5):
        paths, stats = plan_paths(
            arena,
            sine.start,
            sine.goal,
            6,
            np.random.default_rng(4),
            speculation=spec,
            clearance=0.05,
        )
        assert stats.failed == 0
        for p in paths:
            assert arena.segments_free(p[:-1], p[1:], 0.05).all()


def test_unreachable_goal_fails_clearly():
    arena = Arena([[0, 4], [-1, 1]], [Box(np.array([1.9, -1.0]), np.array([2.1, 1.0]))])
    paths, stats = plan_paths(
        arena,
        np.array([0.5, 0.0]),
        np.array([3.5, 0.0]),
        4,
        np.random.default_rng(0),
        max_iterations=200,
    )
    assert stats.failed == 4 and all(p is None for p in paths)
    with pytest.raises(PlanningError, match="did not connect start and goal within 200"):
        plan_paths(
            arena,
            np.array([0.5, 0.0]),
            np.array([3.5, 0.0]),
            4,
            np.random.default_rng(0),
            max_iterations=200,
            require_all=True,
        )
