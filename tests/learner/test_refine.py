"""Gene-level refinement (improved mode): fitter, endpoints exact, feasible, deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learner import compiled, eda
from learner.area import Grid
from learner.arena import Arena, Circle
from learner.demos import builtin_demo, resample_arc_length
from learner.errors import ParameterError
from learner.fitness import DemoSet
from learner.params import LearnerParameters
from learner.prrt import PlanOptions
from learner.smoothing import max_turn_deg

SINE = builtin_demo("sine")
DISC = Circle(np.array([math.pi / 2, 0.9]), 0.3)
LIMIT = LearnerParameters().max_turn * eda._REFINE_LIMIT


def _context(
    arena: Arena, seed: int = 0, margin: float = 0.05, p: LearnerParameters | None = None
) -> eda._Context:
    p = p if p is not None else LearnerParameters()
    return eda._Context(
        arena=arena,
        params=p,
        margin=margin,
        options=PlanOptions(),
        demo_set=DemoSet([SINE], p.weights, p.resample_points),
        grid=Grid(arena, p.grid),
        rng=np.random.default_rng(seed),
        subgoals=np.stack((SINE.start, SINE.goal)),
        at=np.array([0, p.path_points - 1]),
        blocked=np.zeros(1, dtype=bool),
        planner_margin=margin + p.step,
        follow=False,
        turn_limit=p.max_turn,
        crossings_allowed=0,
        target=resample_arc_length(SINE.points, p.path_points),
    )


def _scaled_sines(amplitudes: tuple[float, ...]) -> np.ndarray:
    """a·sin x for each a, 200 points equally spaced by arc length (M, 200, 2)."""
    x = np.linspace(0.0, 2.0 * math.pi, 2000)
    out = np.stack(
        [resample_arc_length(np.column_stack((x, a * np.sin(x))), 200) for a in amplitudes]
    )
    out[:, 0], out[:, -1] = SINE.start, SINE.goal
    return out


# Below the disc (0.5·sin x peaks at 0.5, the disc spans y 0.6–1.2): refining toward the demo
# (1·sin x, through the disc) presses the paths against the obstacle.
START_PATHS = _scaled_sines((0.5, 0.45, 0.4, 0.3))


def _refine_rounds(ctx: eda._Context, rounds: int) -> tuple[np.ndarray, np.ndarray]:
    sel = START_PATHS.copy()
    fit = ctx.demo_set.evaluate(sel)[0]
    sizes = np.full(len(sel), ctx.params.refine_sigma)
    for _ in range(rounds):
        sel, fit, sizes = eda._refine(ctx, sel, fit, sizes)
    return sel, fit


@pytest.mark.parametrize("obstacle", [False, True])
def test_refinement_improves_keeps_endpoints_and_stays_feasible(obstacle):
    arena = Arena(SINE.arena_bounds, [DISC] if obstacle else [])
    ctx = _context(arena)
    before = ctx.demo_set.evaluate(START_PATHS)[0]
    sel, fit = _refine_rounds(ctx, 6)
    assert fit.max() > before.max() + 0.05
    np.testing.assert_allclose(ctx.demo_set.evaluate(sel)[0], fit, rtol=0, atol=1e-12)
    assert np.array_equal(sel[:, 0], np.broadcast_to(SINE.start, (4, 2)))
    assert np.array_equal(sel[:, -1], np.broadcast_to(SINE.goal, (4, 2)))
    assert arena.paths_free(sel, 0.05).all()
    assert (compiled.bends(sel) <= LIMIT + 1e-9).all()
    for path in sel:
        assert max_turn_deg(resample_arc_length(path, 200)) <= ctx.params.max_turn


def test_refinement_keeps_the_margin_round_the_disc():
    arena = Arena(SINE.arena_bounds, [DISC])
    sel, fit = _refine_rounds(_context(arena, margin=0.05), 20)
    best = sel[int(np.argmax(fit))]
    gap = arena.clearance(best)
    assert 0.05 < gap < 0.07  # pressed against the grown disc, never inside it
    assert fit.max() > 0.9  # from 0.750


def test_pulls_toward_the_demonstration_reach_it_in_free_space():
    arena = Arena(SINE.arena_bounds, [])
    pulls = LearnerParameters(refine_pull=1.0)
    _, fit = _refine_rounds(_context(arena, p=pulls), 3)
    assert fit.max() > 0.995  # from 0.750: the demonstration itself is clear and smooth
    _, without = _refine_rounds(_context(arena, p=LearnerParameters(refine_pull=0.0)), 3)
    assert without.max() < fit.max()


def test_refinement_is_deterministic_per_seed():
    arena = Arena(SINE.arena_bounds, [DISC])
    a, fa = _refine_rounds(_context(arena, seed=3), 2)
    b, fb = _refine_rounds(_context(arena, seed=3), 2)
    assert np.array_equal(a, b) and np.array_equal(fa, fb)


def test_offspring_shared_by_rank():
    n = eda._offspring_counts(4, 40, 0.7)
    assert n.sum() == 40 and n[0] == 28 and n[1] >= n[2] >= n[3] >= 1
    assert eda._offspring_counts(1, 5, 0.7).tolist() == [5]
    assert eda._offspring_counts(4, 40, 1.0).tolist() == [40, 0, 0, 0]


def test_bends_match_turns_on_equal_spacing_and_see_bunched_corners():
    paths = _scaled_sines((1.0, 0.5))
    np.testing.assert_allclose(compiled.bends(paths), compiled.turns(paths), rtol=2e-3)
    # A 20° corner taken in 10 steps of 2° over bunched points: each raw turn is 2°, but on an
    # equally spaced resampling the path turns ~20° at once.
    heading = np.radians(np.linspace(0.0, 20.0, 11))
    left = np.column_stack((np.linspace(-1.0, -0.01, 95), np.zeros(95)))
    bunch = left[-1] + np.cumsum(0.001 * np.column_stack((np.cos(heading), np.sin(heading))), 0)
    out = np.array([np.cos(heading[-1]), np.sin(heading[-1])])
    right = bunch[-1] + np.outer(np.linspace(0.0105, 1.0, 94), out)
    path = np.vstack((left, bunch, right))[None]
    assert compiled.turns(path)[0] == pytest.approx(2.0, abs=1e-6)
    assert compiled.bends(path)[0] > 15.0


def test_refine_share_and_pull_are_validated():
    with pytest.raises(ParameterError, match=r"refine_share: must be in \[0, 1\]"):
        LearnerParameters(refine_share=1.5)
    with pytest.raises(ParameterError, match=r"refine_pull: must be in \[0, 1\]"):
        LearnerParameters(refine_pull=-0.1)


def test_paper_mode_never_refines(monkeypatch):
    def fail(*args: object) -> None:
        raise AssertionError("paper mode refined")

    monkeypatch.setattr(eda, "_refine", fail)
    eda.learn(SINE, params=LearnerParameters(mode="paper", generations=2), seed=0)


def test_every_scored_path_is_counted():
    ds = DemoSet([SINE])
    ds.evaluate(START_PATHS)
    ds.distances(START_PATHS[:2])
    assert ds.evaluations == 6
