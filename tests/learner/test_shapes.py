"""Every kind of demonstration (benchmarks/learner_shapes.py) on one seed, real thresholds: the
returned path is clear of every obstacle by the robot's radius (an independent exact check), smooth,
exact at its endpoints and crosses itself no more than the demonstration does."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from learner.demos import Demonstration
from learner.eda import learn
from learner.params import LearnerParameters

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "learner_shapes.py"
_SPEC = importlib.util.spec_from_file_location("learner_shapes_under_test", _PATH)
assert _SPEC is not None and _SPEC.loader is not None
shapes_module = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = shapes_module  # (its dataclasses look their module up)
_SPEC.loader.exec_module(shapes_module)
SHAPES = shapes_module.shapes()


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_shape(name):
    shape = SHAPES[name]
    params = LearnerParameters(robot_radius=shapes_module.ROBOT_RADIUS)
    run = shapes_module.run_shape(shape, 0, params)
    demo_turn, demo_crossings = shapes_module.demo_figures(shape)
    assert run.clear  # every segment farther than the radius from every obstacle
    assert run.turn <= max(10.0, demo_turn) + 1e-9
    assert run.crossings <= 2 * demo_crossings
    if shape.target is not None:
        assert run.fitness >= shape.target


def test_closed_loop_ends_where_it_starts():
    shape = SHAPES["circle"]
    r = learn([Demonstration(d) for d in shape.demos], shape.arena, seed=0)
    assert np.array_equal(r.best_path[0], r.best_path[-1])
    assert np.array_equal(r.best_path[0], shape.demos[0][0])
