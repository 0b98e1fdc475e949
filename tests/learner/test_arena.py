"""Arena: TOML loading, field-named errors, exact vectorised collision checks, planned paths."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from learner.arena import Arena, Box, Circle, Polygon, load_arena
from learner.demos import builtin_demo
from learner.errors import ArenaFormatError
from learner.prrt import PlanOptions, plan_paths
from learner.smoothing import smooth_paths

GOOD = """
bounds = [[-0.5, 6.8], [-2.0, 2.0]]
[[obstacles]]
circle = { center = [1.57, 0.9], radius = 0.3 }
[[obstacles]]
box = { min = [3.0, -0.2], max = [3.4, 0.4] }
[[obstacles]]
polygon = [[4.0, 1.0], [4.5, 1.6], [4.2, 1.8]]
"""


def test_load_design_example(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text(GOOD)
    arena = load_arena(f)
    assert arena.dim == 2 and len(arena.obstacles) == 3
    pts = np.array([[1.57, 0.9], [3.2, 0.0], [4.25, 1.5], [0.0, 0.0], [7.0, 0.0]])
    assert arena.points_free(pts).tolist() == [False, False, False, True, False]


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("bounds = [[0, 1]]", r"a\.toml: bounds"),
        ("x = 1\nbounds = [[0, 1], [0, 1]]", "unknown field 'x'"),
        ("obstacles = []", "bounds: missing"),
        ("bounds = [[0, 1], [2, 1]]", r"bounds\[1\]: min 2.0 must be < max 1.0"),
        ("bounds = [[0, 1], [0, 'a']]", r"bounds\[1\]: expected a list of numbers"),
        (
            "bounds = [[0, 1], [0, 1]]\n[[obstacles]]\ncircle = { center = [0.5], radius = 1 }",
            r"obstacles\[0\]\.circle\.center: expected 2 numbers",
        ),
        (
            "bounds = [[0, 1], [0, 1]]\n[[obstacles]]\n"
            "circle = { center = [0.5, 0.5], radius = -1 }",
            r"obstacles\[0\]\.circle\.radius: must be a positive number",
        ),
        (
            "bounds = [[0, 1], [0, 1]]\n[[obstacles]]\n"
            "box = { min = [0.5, 0.5], max = [0.4, 0.6] }",
            r"obstacles\[0\]\.box: min must be < max",
        ),
        (
            "bounds = [[0, 1], [0, 1]]\n[[obstacles]]\npolygon = [[0, 0], [1, 1]]",
            r"obstacles\[0\]\.polygon: expected at least 3",
        ),
        (
            "bounds = [[0, 1], [0, 1], [0, 1]]\n[[obstacles]]\npolygon = [[0, 0], [1, 1], [1, 0]]",
            "polygons need a 2-D arena",
        ),
        ("bounds = [[0, 1], [0, 1]]\n[[obstacles]]\nstar = 1", "unknown obstacle kind 'star'"),
        ("bounds = [[0, 1], [0, 1]\n", "not valid TOML"),
    ],
)
def test_arena_errors(tmp_path, text, pattern):
    f = tmp_path / "a.toml"
    f.write_text(text)
    with pytest.raises(ArenaFormatError, match=pattern) as info:
        load_arena(f)
    assert "\n" not in str(info.value)


def test_missing_arena_file():
    with pytest.raises(ArenaFormatError, match="no such file"):
        load_arena("/nonexistent.toml")


def test_endpoints_validation():
    arena = Arena([[-1, 1], [-1, 1]], [Circle(np.array([0.5, 0.5]), 0.2)])
    arena.validate_endpoints(np.array([-0.9, 0]), np.array([0.9, 0]))
    with pytest.raises(ArenaFormatError, match=r"start .* inside an obstacle"):
        arena.validate_endpoints(np.array([0.5, 0.5]), np.array([0.9, 0]))
    with pytest.raises(ArenaFormatError, match=r"goal .* outside the bounds"):
        arena.validate_endpoints(np.array([0, 0]), np.array([2.0, 0]))


def test_default_arena_pads_ten_percent():
    arena = Arena.around([builtin_demo("sine")])
    w = 2 * np.pi
    assert arena.bounds[0] == pytest.approx([-0.1 * w, 1.1 * w], abs=1e-6)
    assert arena.bounds[1] == pytest.approx([-1.2, 1.2], abs=1e-5)


def test_segment_through_thin_corner_is_caught():
    # The line x + y = 1 ± 1e-9 clips (or just misses) the box's corner (0.5, 0.5): sampling
    # along the segment would miss a 1e-9 clip.
    arena = Arena([[-2, 2], [-2, 2]], [Box(np.array([0.5, 0.5]), np.array([1.0, 1.0]))])
    a = np.array([[0.0, 1.0 + 1e-9], [0.0, 1.0 - 1e-9]])
    b = np.array([[1.0 + 1e-9, 0.0], [1.0 - 1e-9, 0.0]])
    assert arena.segments_free(a, b).tolist() == [False, True]
    tri = Arena([[-2, 2], [-2, 2]], [Polygon(np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 1e-3]]))])
    assert not tri.segments_free(np.array([0.5, -1.0]), np.array([0.5, 1.0]))
    assert tri.segments_free(np.array([0.5, 0.01]), np.array([0.6, 1.0]))
    disc = Arena([[-2, 2], [-2, 2]], [Circle(np.array([0.0, 0.0]), 0.5)])
    assert not disc.segments_free(np.array([-1.0, 0.4999]), np.array([1.0, 0.4999]))
    assert disc.segments_free(np.array([-1.0, 0.5001]), np.array([1.0, 0.5001]))
    assert disc.segments_free(np.array([-1.0, 0.4]), np.array([-0.9, 0.4]))  # short, outside


def test_spheres_and_boxes_in_three_dimensions():
    arena = Arena(
        [[-1, 1]] * 3,
        [Circle(np.zeros(3), 0.3), Box(np.array([0.5, 0.5, 0.5]), np.array([0.9, 0.9, 0.9]))],
    )
    a = np.array([[-1, 0, 0], [-1, 0.4, 0], [0.7, 0.7, -1]], dtype=float)
    b = np.array([[1, 0, 0], [1, 0.4, 0], [0.7, 0.7, 1]], dtype=float)
    assert arena.segments_free(a, b).tolist() == [False, True, False]
    assert arena.points_free(np.array([[0.1, 0.1, 0.1], [0.0, 0.0, 0.5]])).tolist() == [False, True]


def _dense_collides(arena, a, b, n=400):
    t = np.linspace(0, 1, n)[:, None]
    return not arena.points_free(a + (b - a) * t).all()


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.05, 0.6)),
        min_size=1,
        max_size=4,
    ),
    st.lists(
        st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)),
        min_size=1,
        max_size=20,
    ),
)
def test_segment_check_agrees_with_dense_sampling(circles, segments):
    obs = [Circle(np.array([x, y]), r) for x, y, r in circles]
    obs.append(Box(np.array([0.2, -1.0]), np.array([0.4, -0.2])))
    obs.append(Polygon(np.array([[-1.0, 1.0], [-0.2, 1.2], [-0.6, 1.8]])))
    arena = Arena([[-2, 2], [-2, 2]], obs)
    seg = np.array(segments)
    free = arena.segments_free(seg[:, :2], seg[:, 2:])
    for (ax, ay, bx, by), f in zip(segments, free, strict=True):
        if _dense_collides(arena, np.array([ax, ay]), np.array([bx, by])):
            assert not f  # the exact check never misses what sampling finds


def _random_arena(data_circles, data_boxes):
    sine = builtin_demo("sine")
    obstacles = []
    for x, y, r in data_circles:
        obstacles.append(Circle(np.array([x, y]), r))
    for x, y, w, h in data_boxes:
        obstacles.append(Box(np.array([x, y]), np.array([x + w, y + h])))
    obstacles.append(Polygon(np.array([[4.6, -1.9], [5.4, -1.9], [5.0, -1.2]])))
    return sine, Arena(sine.arena_bounds, obstacles)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(st.floats(0.8, 5.5), st.floats(-1.5, 1.5), st.floats(0.05, 0.5)), max_size=4
    ),
    st.lists(
        st.tuples(
            st.floats(0.8, 5.5), st.floats(-1.5, 1.5), st.floats(0.02, 0.6), st.floats(0.02, 0.6)
        ),
        max_size=3,
    ),
    st.integers(0, 2**31 - 1),
)
def test_planned_and_smoothed_paths_never_touch_obstacles(circles, boxes, seed):
    sine, arena = _random_arena(circles, boxes)
    if not arena.points_free(np.stack((sine.start, sine.goal)), 0.05).all():
        return
    rng = np.random.default_rng(seed)
    options = PlanOptions(margin=0.05, max_iterations=3000)
    done = plan_paths(arena, sine.start, sine.goal, 12, rng, options)
    for p in done:
        assert arena.segments_free(p[:-1], p[1:], 0.05).all()
        assert arena.points_free(p).all()
        assert np.array_equal(p[0], sine.start) and np.array_equal(p[-1], sine.goal)
    if done:
        smooth, valid = smooth_paths(done, arena, length=0.25, points=200)
        assert arena.paths_free(smooth[valid]).all()
        assert np.allclose(smooth[:, 0], sine.start) and np.allclose(smooth[:, -1], sine.goal)


def _distance_brute_force(arena, a, b, n=4000):
    t = np.linspace(0, 1, n)[:, None]
    return float(arena.distances(a + (b - a) * t).min())


@pytest.mark.parametrize("dim", [2, 3])
def test_segment_distance_is_the_exact_distance(dim):
    if dim == 2:
        obstacles = [
            Circle(np.array([1.5, 0.9]), 0.3),
            Box(np.array([2.0, -2.0]), np.array([2.3, 1.0])),
            Polygon(np.array([[4.0, 1.0], [4.5, 1.6], [4.2, 1.8]])),
        ]
        bounds = [[-1, 7], [-2, 2]]
    else:
        obstacles = [
            Circle(np.array([1.5, 0.9, 0.0]), 0.3),
            Box(np.array([2.0, -2.0, -1.0]), np.array([2.3, 1.0, 0.5])),
        ]
        bounds = [[-1, 7], [-2, 2], [-1, 1]]
    arena = Arena(bounds, obstacles)
    rng = np.random.default_rng(7)
    for _ in range(40):
        a = rng.uniform([-1, -2, -1][:dim], [7, 2, 1][:dim])
        b = a + rng.normal(0.0, 1.0, dim)
        exact = arena.clearance(np.stack((a, b)))
        # Dense sampling is never closer than the exact distance, and close to it.
        sampled = _distance_brute_force(arena, a, b)
        assert exact <= sampled + 1e-9
        assert sampled - exact < 2e-3
        for margin in (0.0, 0.1):
            free = arena.segments_free(a, b, margin)
            inside = arena.in_bounds(np.stack((a, b))).all()
            assert bool(free) == bool(inside and exact > margin)


def test_bowtie_polygon_is_accepted(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text(
        "bounds = [[0, 4], [0, 4]]\n[[obstacles]]\npolygon = [[1, 1], [3, 3], [3, 1], [1, 3]]\n"
    )
    arena = load_arena(f)
    # Even-odd: the two triangles of the bowtie are inside, the notches between them are not.
    assert arena.points_free(np.array([[2.0, 1.5], [2.0, 2.5]])).tolist() == [True, True]
    assert arena.points_free(np.array([[1.2, 2.0], [2.8, 2.0]])).tolist() == [False, False]


def test_collinear_polygon_is_refused(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text("bounds = [[0, 4], [0, 4]]\n[[obstacles]]\npolygon = [[1, 1], [2, 2], [3, 3]]\n")
    with pytest.raises(ArenaFormatError, match="on one line"):
        load_arena(f)


@pytest.mark.parametrize(("units", "factor"), [("m", 20.0), ("cm", 0.2), ("mm", 0.02)])
def test_arena_units_are_converted(tmp_path, units, factor):
    f = tmp_path / "a.toml"
    f.write_text(
        f'units = "{units}"\nbounds = [[0, 4], [0, 2]]\n'
        "[[obstacles]]\ncircle = { center = [1, 1], radius = 0.5 }\n"
    )
    arena = load_arena(f, scale=0.05)
    np.testing.assert_allclose(arena.bounds, [[0, 4 * factor], [0, 2 * factor]])
    assert arena.obstacles[0].radius == pytest.approx(0.5 * factor)


def test_unknown_arena_unit_is_refused(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text('units = "furlongs"\nbounds = [[0, 4], [0, 2]]\n')
    with pytest.raises(ArenaFormatError, match="furlongs"):
        load_arena(f)
