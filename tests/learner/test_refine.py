"""The gene-level refinement of improved mode (learner.eda._refine) and its evaluation count."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from learner import eda
from learner.area import Grid
from learner.arena import Arena, Circle
from learner.demos import builtin_demo, resample_arc_length
from learner.errors import ParameterError
from learner.fitness import DemoSet, coords
from learner.params import LearnerParameters
from learner.smoothing import max_turn_deg

SINE = builtin_demo("sine")
DISC = Circle(np.array([math.pi / 2, 0.9]), 0.3)
LIMIT = LearnerParameters().max_turn * 0.9


def _context(arena: Arena, seed: int = 0, **params: object) -> eda._Context:
    p = LearnerParameters(**params)  # type: ignore[arg-type]
    return eda._Context(
        arena=arena,
        start=SINE.start,
        goal=SINE.goal,
        params=p,
        clearance=p.clearance,
        demo_set=DemoSet([SINE], p.weights, p.resample_points),
        grid=Grid(arena, p.grid),
        rng=np.random.default_rng(seed),
    )


def _scaled_sines(amplitudes: tuple[float, ...]) -> np.ndarray:
    """a·sin x for each a, 200 points equally spaced by arc length (M, 200, 2)."""
    x = np.linspace(0.0, 2.0 * math.pi, 2000)
    out = np.stack(
        [resample_arc_length(np.column_stack((x, a * np.sin(x))), 200) for a in amplitudes]
    )
    out[:, 0], out[:, -1] = SINE.start, SINE.goal  # the learner's start and goal, exactly
    return out


# Below the disc (0.5·sin x peaks at 0.5, the disc spans y 0.6–1.2): refining toward the demo
# (1·sin x, through the disc) presses the paths against the obstacle.
START_PATHS = _scaled_sines((0.5, 0.45, 0.4, 0.3))


def _refine_rounds(ctx: eda._Context, rounds: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sel = START_PATHS.copy()
    fit = ctx.demo_set.evaluate(sel)[0]
    sizes = np.full(len(sel), ctx.params.refine_sigma)
    for _ in range(rounds):
        sel, fit, sizes = eda._refine(ctx, sel, fit, sizes)
        order = np.argsort(-fit, kind="stable")
        sel, fit, sizes = sel[order], fit[order], sizes[order]
    return sel, fit, sizes


def test_start_paths_are_free_and_smooth():
    arena = Arena(SINE.arena_bounds, [DISC])
    assert arena.paths_free(START_PATHS).all()
    assert (eda._bends(coords(START_PATHS)) <= LIMIT).all()


@pytest.mark.parametrize("obstacle", [False, True])
def test_refinement_improves_keeps_endpoints_and_stays_feasible(obstacle):
    arena = Arena(SINE.arena_bounds, [DISC] if obstacle else [])
    ctx = _context(arena)
    before = ctx.demo_set.evaluate(START_PATHS)[0]
    sel, fit, sizes = _refine_rounds(ctx, 6)
    assert sel.shape == START_PATHS.shape and fit.shape == (4,) and sizes.shape == (4,)
    # Fitter: the best clearly, and no path worse than the one it replaced ranks below.
    assert fit[0] > before.max() + 0.05
    assert np.sort(fit).min() >= np.sort(before).min()
    # The stored fitness is the fitness of the stored path (no bookkeeping drift).
    np.testing.assert_allclose(ctx.demo_set.evaluate(sel)[0], fit, rtol=0, atol=1e-12)
    # Endpoints exactly, collision-free exactly, smooth on the raw points and on a resampling.
    assert np.array_equal(sel[:, 0], np.broadcast_to(SINE.start, (4, 2)))
    assert np.array_equal(sel[:, -1], np.broadcast_to(SINE.goal, (4, 2)))
    assert arena.paths_free(sel).all()
    assert (eda._bends(coords(sel)) <= LIMIT + 1e-9).all()
    for path in sel:
        assert max_turn_deg(resample_arc_length(path, 200)) <= ctx.params.max_turn


def test_refinement_hugs_the_disc_without_touching_it():
    arena = Arena(SINE.arena_bounds, [DISC])
    sel, fit, _ = _refine_rounds(_context(arena), 20)
    # Pressed against the disc: the best path comes within 0.01 of it, and still misses it.
    a, b = sel[0, :-1], sel[0, 1:]
    d = b - a
    s = np.clip(((DISC.center - a) * d).sum(axis=1) / (d * d).sum(axis=1), 0.0, 1.0)
    gap = np.sqrt(((a + s[:, None] * d - DISC.center) ** 2).sum(axis=1)).min() - DISC.radius
    assert 0.0 < gap < 0.01
    assert fit[0] > 0.92  # from 0.750


def test_only_feasible_candidates_are_scored():
    """Every path the refinement passes to the fitness is collision-free and smooth."""
    arena = Arena(SINE.arena_bounds, [DISC])
    ctx = _context(arena)
    scored: list[np.ndarray] = []
    original = DemoSet.evaluate_coords

    def spy(
        self: DemoSet, c: np.ndarray, seg: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        scored.append(np.array(c))
        return original(self, c, seg)

    sel = START_PATHS.copy()
    fit = ctx.demo_set.evaluate(sel)[0]
    sizes = np.full(4, 0.3)  # large steps: many candidates collide or kink
    DemoSet.evaluate_coords = spy  # type: ignore[method-assign]
    try:
        for _ in range(4):
            sel, fit, sizes = eda._refine(ctx, sel, fit, sizes)
    finally:
        DemoSet.evaluate_coords = original  # type: ignore[method-assign]
    batch = np.concatenate(scored, axis=1)
    offered = 4 * ctx.params.refine_steps * ctx.params.refine_offspring * 4
    assert 0 < batch.shape[1] < offered  # some were dropped unscored
    assert arena.paths_free_coords(batch).all()
    assert (eda._bends(batch) <= LIMIT + 1e-9).all()


def test_refinement_is_deterministic_per_seed():
    arena = Arena(SINE.arena_bounds, [DISC])
    a = _refine_rounds(_context(arena, seed=3), 3)
    b = _refine_rounds(_context(arena, seed=3), 3)
    c = _refine_rounds(_context(arena, seed=4), 3)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_no_refinement_without_steps_or_paths():
    arena = Arena(SINE.arena_bounds)
    ctx = _context(arena, refine_steps=0)
    fit = ctx.demo_set.evaluate(START_PATHS)[0]
    sizes = np.full(4, 0.1)
    sel, fit2, sizes2 = eda._refine(ctx, START_PATHS, fit, sizes)
    assert sel is START_PATHS and fit2 is fit and sizes2 is sizes
    empty = np.zeros((0, 200, 2))
    assert eda._refine(_context(arena), empty, np.zeros(0), np.zeros(0))[0] is empty


def test_paper_mode_never_refines(monkeypatch):
    def fail(*args: object) -> None:
        raise AssertionError("paper mode called _refine")

    monkeypatch.setattr(eda, "_refine", fail)
    eda.learn(SINE, params=LearnerParameters(mode="paper", generations=2), seed=0)


def test_allocation_shares_offspring_by_rank():
    fit = np.array([0.5, 0.9, 0.7, 0.6])
    owner = eda._allocate(fit, 40, 0.7)
    assert len(owner) == 40 and np.all(np.diff(owner) >= 0)
    n = np.bincount(owner, minlength=4)
    assert n[1] == 28  # 70 % to the fittest
    assert np.bincount(eda._allocate(fit, 30, 0.8), minlength=4)[1] == 24
    assert n[2] >= n[3] >= n[0] >= 1  # the rest by rank
    assert np.array_equal(eda._allocate(np.array([0.3]), 5, 0.7), np.zeros(5, dtype=int))
    assert np.bincount(eda._allocate(fit, 40, 1.0), minlength=4).tolist() == [0, 40, 0, 0]


def test_bends_match_turns_on_equal_spacing_and_see_bunched_corners():
    paths = _scaled_sines((1.0, 0.5))
    c = coords(paths)
    np.testing.assert_allclose(eda._bends(c), eda._turns_coords(c), rtol=2e-3)
    # A 20° corner taken in 10 steps of 2° over bunched points (0.001 apart, the rest ~0.01): each
    # raw turn is 2°, but on an equally spaced resampling the path turns ~20° at once.
    heading = np.radians(np.linspace(0.0, 20.0, 11))
    left = np.column_stack((np.linspace(-1.0, -0.01, 95), np.zeros(95)))
    bunch = left[-1] + np.cumsum(0.001 * np.column_stack((np.cos(heading), np.sin(heading))), 0)
    out = np.array([np.cos(heading[-1]), np.sin(heading[-1])])
    right = bunch[-1] + np.outer(np.linspace(0.0105, 1.0, 94), out)
    path = coords(np.vstack((left, bunch, right))[None])
    assert eda._turns_coords(path)[0] == pytest.approx(2.0, abs=1e-6)
    assert eda._bends(path)[0] > 15.0


def test_refine_share_is_validated():
    assert LearnerParameters().refine_share == 0.8
    with pytest.raises(ParameterError, match=r"refine_share: must be in \[0, 1\]"):
        LearnerParameters(refine_share=1.5)


def test_benchmark_counts_every_scored_path_once():
    """benchmarks/bench_learner.py counts coordinate-first scoring too, and nested calls once."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_learner.py"
    sys.path.insert(0, str(path.parent))
    try:
        spec = importlib.util.spec_from_file_location("bench_learner_under_test", path)
        assert spec is not None and spec.loader is not None
        bench = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = bench  # (its dataclasses look their module up)
        spec.loader.exec_module(bench)
    finally:
        sys.path.remove(str(path.parent))
        sys.modules.pop("bench_learner_under_test", None)
    ds = DemoSet([SINE])
    with bench.count_evaluations() as counter:
        ds.evaluate(START_PATHS)  # 4 (evaluate calls the coordinate-first methods inside)
        ds.evaluate_coords(coords(START_PATHS[:3]))  # 3
        ds.distances(START_PATHS[:2])  # 2
    assert counter[0] == 9
    assert DemoSet.evaluate_coords is not None and "counting" not in DemoSet.evaluate.__name__
    with bench.count_evaluations() as counter:
        r = eda.learn(SINE, params=LearnerParameters(generations=2), seed=0)
    assert counter[0] > 2 * LearnerParameters().population
    assert r.best_fitness > 0
