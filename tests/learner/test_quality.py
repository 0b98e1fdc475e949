"""Fitness targets of issue 3 on 3 seeds (the benchmark uses 10): the real thresholds, not loosened.

Medians over seeds 0, 1, 2 at the reference set-up (N 50, M 10, step 0.1, 36 generations).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from learner.arena import Arena, Circle
from learner.demos import builtin_demo
from learner.eda import learn
from learner.params import LearnerParameters

SEEDS = (0, 1, 2)


@cache
def _runs(name, mode, obstacle=False):
    demo = builtin_demo(name)
    arena = None
    if obstacle:
        arena = Arena(demo.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)])
    return tuple(learn(demo, arena, LearnerParameters(mode=mode), seed=s) for s in SEEDS)


def test_improved_sine():
    runs = _runs("sine", "improved")
    assert np.median([r.best_fitness for r in runs]) >= 0.97
    assert np.median([r.history[-1].mean_selected for r in runs]) >= 0.90
    assert all(r.collision_free for r in runs)


@pytest.mark.parametrize("name", ["inverse-w", "inverse-l"])
def test_improved_other_patterns(name):
    runs = _runs(name, "improved")
    assert np.median([r.best_fitness for r in runs]) >= 0.95


def test_improved_sine_with_disc_obstacle():
    runs = _runs("sine", "improved", obstacle=True)
    assert all(r.collision_free for r in runs)
    assert np.median([r.best_fitness for r in runs]) >= 0.95


def test_paper_sine_curve_shape():
    runs = _runs("sine", "paper")
    for r in runs:
        sel = np.array([h.mean_selected for h in r.history])
        # Fast rise, then a plateau: most of the gain in the first 10 generations.
        assert sel[:10].max() - sel[0] >= 0.6 * (sel.max() - sel[0])
        assert abs(sel[-10:].mean() - sel[10:20].mean()) < 0.05
        assert all(r.collision_free for r in runs)


def test_paper_sine_best():
    runs = _runs("sine", "paper")
    assert np.median([r.best_fitness for r in runs]) >= 0.85


@pytest.mark.xfail(
    reason="paper mode misses this target: selected-mean 10-seed median 0.685 (3 seeds: 0.683; "
    "the other Σ reading, sigma_distance=root, 0.739), see benchmarks/README.md; the paper's loop "
    "plateaus there (docs/paper-notes.md)",
    strict=True,
)
def test_paper_sine_selected_mean():
    runs = _runs("sine", "paper")
    assert np.median([r.history[-1].mean_selected for r in runs]) >= 0.75
