"""Fitness targets on 3 seeds (the benchmark uses more): the real thresholds, not loosened.

Medians over seeds 0, 1, 2 at the reference set-up (N 50, M 10, step 0.1, 36 generations). Paper
mode is held to the paper's claim (Fig. 15, Section III.D): the selected mean rises fast, then
plateaus well above the straight line (0.550).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from learner.arena import Arena, Circle
from learner.demos import builtin_demo
from learner.eda import learn
from learner.errors import DemoFormatError
from learner.params import LearnerParameters

SEEDS = (0, 1, 2)


@cache
def _runs(name, mode, obstacle=False, clearance=0.05):
    demo = builtin_demo(name)
    arena = None
    if obstacle:
        arena = Arena(demo.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)])
    params = LearnerParameters(mode=mode, clearance=clearance)
    return tuple(learn(demo, arena, params, seed=s) for s in SEEDS)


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
    # A point robot with no clearance: the path may come as close to the disc as it likes.
    runs = _runs("sine", "improved", obstacle=True, clearance=0.0)
    assert all(r.collision_free and r.clearance > 0 for r in runs)
    assert np.median([r.best_fitness for r in runs]) >= 0.95


def test_improved_sine_with_disc_keeps_the_clearance():
    runs = _runs("sine", "improved", obstacle=True)
    assert all(r.clearance >= 0.05 for r in runs)
    assert np.median([r.best_fitness for r in runs]) >= 0.93


def _selected_means(runs):
    return np.array([[h.mean_selected for h in r.history] for r in runs])


def test_paper_mode_rises_fast_then_plateaus():
    sel = np.median(_selected_means(_runs("sine", "paper")), axis=0)
    plateau = float(np.median(sel[19:36]))  # generations 20–36
    assert abs(sel[5] - plateau) <= 0.03  # within 0.03 of its plateau by generation 6
    assert plateau >= 0.65  # the straight line scores 0.550
    assert all(r.collision_free for r in _runs("sine", "paper"))


def test_paper_mode_best():
    assert np.median([r.best_fitness for r in _runs("sine", "paper")]) >= 0.80


def test_paper_mode_refuses_a_closed_demonstration():
    t = np.linspace(0, 2 * np.pi, 200)
    circle = np.column_stack((np.cos(t), np.sin(t)))
    circle[-1] = circle[0]
    with pytest.raises(DemoFormatError, match="use --mode improved"):
        learn(circle, params=LearnerParameters(mode="paper"))
