"""The compiled kernels (learner.compiled) compute what the numpy code computes, to the last bit."""

from __future__ import annotations

import numpy as np
import pytest

from learner import accel, eda, smoothing
from learner.area import DistributionArea, Grid
from learner.arena import Arena, Box, Circle, Polygon
from learner.demos import builtin_demo, resample_arc_length
from learner.eda import _bends_lengths, learn
from learner.fitness import DemoSet, _distances, resample_coords
from learner.params import LearnerParameters
from learner.prrt import plan_paths

jit = accel.kernels()
pytestmark = pytest.mark.skipif(jit is None, reason="numba not available")


def _polylines(rng: np.random.Generator, m: int, b: int, r: int) -> np.ndarray:
    """Random polylines (m, B, R), some with repeated points and one of zero length."""
    c = rng.normal(size=(m, b, r)).cumsum(axis=2)
    if r > 6:
        c[:, 0, 3:6] = c[:, 0, 3:4]  # repeated points
    c[:, -1] = c[:, -1, :1]  # all points the same: zero length
    return c


@pytest.mark.parametrize(
    ("m", "points", "weights"),
    [(2, 100, None), (2, 37, [1.0, 2.5]), (2, 300, None), (3, 100, [0.5, 1.0, 2.0]), (2, 5, None)],
)
def test_fitness_kernels_are_the_numpy_code_bit_for_bit(m, points, weights, monkeypatch):
    rng = np.random.default_rng(points + m)
    demos = [rng.normal(size=(40, m)).cumsum(axis=0) for _ in range(2)]
    ds = DemoSet(demos, weights, points)
    for r in (2, 3, 9, 200, 333):
        c = _polylines(rng, m, 17, r)
        d = c[:, :, 1:] - c[:, :, :-1]
        seg = np.sqrt((d * d).sum(axis=0))
        with monkeypatch.context() as numpy_only:
            numpy_only.setattr(accel, "kernels", lambda: None)
            numpy_g = resample_coords(c, points)
            numpy_d = _distances(numpy_g, ds._demo_c, ds.weights)
        assert np.array_equal(resample_coords(c, points), numpy_g)
        assert np.array_equal(resample_coords(c, points, seg), numpy_g)
        assert np.array_equal(ds.distances_coords(c), numpy_d)
        assert np.array_equal(ds.distances_coords(c, seg), numpy_d)


@pytest.mark.parametrize("m", [2, 3])
def test_turn_kernel_is_the_numpy_code_bit_for_bit(m, monkeypatch):
    rng = np.random.default_rng(m)
    for r in (3, 4, 50, 200):
        c = _polylines(rng, m, 23, r)
        c[:, 1, 5:] = c[:, 1, 4:5]  # a path that stops part way (zero-length segments)
        with monkeypatch.context() as numpy_only:
            numpy_only.setattr(accel, "kernels", lambda: None)
            want_turn, want_len = _bends_lengths(c)
        turn, lengths = _bends_lengths(c)
        assert np.array_equal(turn, want_turn, equal_nan=True)
        assert np.array_equal(lengths, want_len)


def test_degrees_constant_is_numpys():
    x = np.random.default_rng(6).normal(scale=3.0, size=100_000)
    assert np.array_equal(x * jit._DEGREES, np.degrees(x))


def test_pairwise_sum_is_numpys():
    rng = np.random.default_rng(5)
    for n in [*range(1, 140), *range(250, 270), 511, 512, 513, 1000, 1031, 2049, 4099, 9000]:
        a = rng.random(n) * 10.0 ** rng.uniform(-4, 4, n)
        assert jit._pairwise_sum(a, 0, n) == np.add.reduce(a), n


def test_planner_compiles_once_for_every_kind_of_problem():
    """2-D and 3-D, area or not, bias or not, obstacles or not: one machine-code specialisation
    (a second one would mean a silent ~10 s recompile in the daemon)."""
    sine = builtin_demo("sine")
    sel = np.stack([resample_arc_length(sine.points * [1.0, a], 200) for a in (1.0, 0.9)])
    free = Arena(sine.arena_bounds)
    disc = Arena(sine.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)])
    area = DistributionArea.from_paths(sel, Grid(free, 0.025), dilation=0.1)
    rng = np.random.default_rng(0)
    plan_paths(disc, sine.start, sine.goal, 3, rng)
    plan_paths(free, sine.start, sine.goal, 3, rng, area=area, bias=0.5, bias_paths=sel, needed=2)
    box3 = Arena(
        [[0, 3], [-1, 1], [-1, 1]], [Box(np.array([1.0, -0.3, -0.3]), np.array([2, 0.3, 0.3]))]
    )
    plan_paths(box3, np.zeros(3), np.array([3.0, 0.0, 0.0]), 3, rng, max_iterations=300)
    assert len(jit.run_block.signatures) == 1
    assert len(jit.extract.signatures) == 1


@pytest.mark.parametrize("mode", ["improved", "paper"])
def test_learn_gives_the_same_result_with_and_without_the_kernels(mode, monkeypatch):
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)])
    params = LearnerParameters(mode=mode, generations=4, population=20, selected=5)
    compiled = learn(sine, arena=arena, params=params, seed=3)
    monkeypatch.setattr(accel, "kernels", lambda: None)
    plain = learn(sine, arena=arena, params=params, seed=3)
    assert np.array_equal(compiled.best_path, plain.best_path)
    assert np.array_equal(compiled.final_population, plain.final_population)
    assert [h.best for h in compiled.history] == [h.best for h in plain.history]
    assert [h.mean_selected for h in compiled.history] == [h.mean_selected for h in plain.history]


def _numpy_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(accel, "kernels", lambda: None)


def test_stable_argsort_is_numpys():
    rng = np.random.default_rng(11)
    for n in (1, 2, 5, 10, 30, 31):
        keys = rng.integers(-3, 4, n).astype(float)  # many ties
        keys[rng.random(n) < 0.2] = np.nan
        keys[rng.random(n) < 0.1] = -0.0
        keys[rng.random(n) < 0.1] = -np.inf
        assert np.array_equal(jit._stable_argsort(keys), np.argsort(keys, kind="stable"))


def test_allocation_kernel_is_the_numpy_code():
    rng = np.random.default_rng(12)
    for count, total, share in (
        (1, 3, 0.8),
        (4, 12, 0.8),
        (10, 30, 0.8),
        (7, 40, 0.0),
        (5, 9, 1.0),
    ):
        fit = np.round(rng.random(count), 1)  # ties
        want = eda._allocate_counts(fit, total, share)
        got = jit.refine_allocate(fit, eda._allocation_by_rank(count, total, share))
        for a, b in zip(got, want, strict=True):
            assert np.array_equal(a, b)


def test_bump_kernel_is_the_numpy_expression():
    rng = np.random.default_rng(13)
    t = eda._refine_modes(200, 12)[0]  # (read-only, as the refinement passes it)
    centre = rng.random(30)
    width = np.exp(rng.uniform(np.log(0.02), np.log(0.15), 30))
    idx = np.flatnonzero(rng.random(30) < 0.5)
    z = (t[None, :] - centre[idx, None]) / width[idx, None]
    assert np.array_equal(jit.bump_exponents(t, centre, width, idx), -0.5 * z * z)


def _refine_context(arena: Arena, seed: int, demo: np.ndarray, **params: object) -> eda._Context:
    p = LearnerParameters(**params)  # type: ignore[arg-type]
    return eda._Context(
        arena=arena,
        start=demo[0],
        goal=demo[-1],
        params=p,
        clearance=p.clearance,
        demo_set=DemoSet([demo], p.weights, p.resample_points),
        grid=Grid(arena, p.grid),
        rng=np.random.default_rng(seed),
    )


_SINE = builtin_demo("sine")
_DISC = Circle(np.array([np.pi / 2, 0.9]), 0.3)
_REFINE_ARENAS = {
    "free": Arena(_SINE.arena_bounds),  # in-kernel bounds check
    "disc": Arena(_SINE.arena_bounds, [_DISC]),  # in-kernel segment checks
    "box": Arena(_SINE.arena_bounds, [Box(np.array([2.0, 0.2]), np.array([2.4, 1.3]))]),
    # polygons: the arena's own numpy check between the kernels
    "polygon": Arena(_SINE.arena_bounds, [Polygon(np.array([[1.2, 0.7], [1.9, 0.7], [1.6, 1.2]]))]),
}


@pytest.mark.parametrize("arena_name", list(_REFINE_ARENAS))
@pytest.mark.parametrize(
    ("count", "params"),
    [
        (4, {}),
        (6, {"refine_local": 0.0, "refine_offspring": 2}),
        (3, {"refine_local": 1.0, "refine_share": 0.5}),
        (1, {"refine_steps": 5}),
        (10, {"refine_share": 0.0}),
    ],
)
def test_refinement_kernels_are_the_numpy_code_bit_for_bit(arena_name, count, params, monkeypatch):
    """Whole refinement calls (allocation, offspring, feasibility, fitness, (1+λ) and (M + λ)
    selection, step sizes, final resampling) with and without the kernels, from paths some of
    which cross the obstacles and with step sizes from tiny to huge (kinks, collisions, ties)."""
    arena = _REFINE_ARENAS[arena_name]
    demo = resample_arc_length(_SINE.points, 200)
    x = np.linspace(0.0, 2.0 * np.pi, 400)
    amps = np.linspace(0.3, 1.1, count)
    sel = np.stack([resample_arc_length(np.column_stack((x, a * np.sin(x))), 200) for a in amps])
    sel[:, 0], sel[:, -1] = demo[0], demo[-1]
    sizes = np.geomspace(1e-4, 1.0, count)
    results = []
    for use_kernels in (True, False):
        with monkeypatch.context() as mp:
            if not use_kernels:
                _numpy_only(mp)
            ctx = _refine_context(arena, count, demo, **params)
            s, f, z = sel.copy(), ctx.demo_set.evaluate(sel)[0], sizes.copy()
            f[count // 2] = f[0]  # a tie
            for _ in range(3):
                s, f, z = eda._refine(ctx, s, f, z)
            results.append((s, f, z, ctx.rng.random()))
    (s1, f1, z1, r1), (s2, f2, z2, r2) = results
    assert np.array_equal(s1, s2)
    assert np.array_equal(f1, f2)
    assert np.array_equal(z1, z2)
    assert r1 == r2  # the same draws


def test_refinement_kernels_in_3d(monkeypatch):
    t = np.linspace(0.0, 3.0, 200)
    demo = np.column_stack((t, 0.5 * np.sin(t), 0.3 * np.cos(t) - 0.3))
    arena = Arena(
        [[-0.5, 3.5], [-1, 1], [-1, 1]],
        [Box(np.array([1.2, -0.1, 0.3]), np.array([1.8, 0.2, 0.6]))],
    )
    sel = np.stack([demo * [1.0, a, a] for a in (0.2, 0.5, 0.8)])
    results = []
    for use_kernels in (True, False):
        with monkeypatch.context() as mp:
            if not use_kernels:
                _numpy_only(mp)
            ctx = _refine_context(arena, 1, demo)
            f = ctx.demo_set.evaluate(sel)[0]
            results.append(eda._refine(ctx, sel.copy(), f, np.full(3, 0.1)))
    for a, b in zip(*results, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("m", [2, 3])
def test_turn_cosine_kernel_is_the_numpy_code_bit_for_bit(m, monkeypatch):
    rng = np.random.default_rng(20 + m)
    for r in (3, 4, 50, 200):
        c = _polylines(rng, m, 23, r)
        c[:, 1, 5:] = c[:, 1, 4:5]  # zero-length segments
        if r > 10:
            c[:, 2, 7] = np.nan
        with monkeypatch.context() as mp:
            _numpy_only(mp)
            want = eda._turns_coords(c)
        assert np.array_equal(eda._turns_coords(c), want, equal_nan=True)


@pytest.mark.parametrize("m", [2, 3])
def test_smoothing_kernels_are_the_numpy_code_bit_for_bit(m, monkeypatch):
    rng = np.random.default_rng(30 + m)
    for k in (3, 4, 17, 201, 513):
        c = _polylines(rng, m, 9, k)
        for length in (0.25, rng.random(9) * 3.0, 1e-3, 40.0):  # 40: gains far below 1e-308
            with monkeypatch.context() as mp:
                _numpy_only(mp)
                want = smoothing.smooth_coords(c, length)
                want_batch = smoothing.smooth_batch(np.ascontiguousarray(c.transpose(1, 2, 0)), 0.3)
            assert np.array_equal(smoothing.smooth_coords(c, length), want)
            got_batch = smoothing.smooth_batch(np.ascontiguousarray(c.transpose(1, 2, 0)), 0.3)
            assert np.array_equal(got_batch, want_batch)
        assert np.array_equal(jit.points_first(c), np.ascontiguousarray(c.transpose(1, 2, 0)))


@pytest.mark.parametrize(
    ("obstacles", "kw"),
    [
        ([], {}),
        ([_DISC], {"margin": 0.05}),
        ([_DISC, Box(np.array([2.2, -0.2]), np.array([2.5, 0.3]))], {"shortcut_rounds": 4}),
    ],
)
def test_smooth_paths_is_the_numpy_code_bit_for_bit(obstacles, kw, monkeypatch):
    """Planner paths smoothed with and without the kernels (retries and fallbacks included:
    a long smoothing length pulls many paths into the obstacles)."""
    arena = Arena(_SINE.arena_bounds, obstacles)
    paths, _ = plan_paths(arena, _SINE.start, _SINE.goal, 12, np.random.default_rng(4))
    raw = [p for p in paths if p is not None]
    for length in (0.25, 1.5):
        results = []
        for use_kernels in (True, False):
            with monkeypatch.context() as mp:
                if not use_kernels:
                    _numpy_only(mp)
                rng = np.random.default_rng(5)
                results.append(smoothing.smooth_paths(raw, arena, length=length, rng=rng, **kw))
        (p1, v1), (p2, v2) = results
        assert np.array_equal(p1, p2)
        assert np.array_equal(v1, v2)


@pytest.mark.parametrize("m", [2, 3])
def test_free_kernel_is_the_arenas_numpy_check(m):
    """Polylines wandering over circles and boxes, some ending exactly on an obstacle or on the
    bounds: the same verdicts as ``Arena.paths_free_coords``."""
    rng = np.random.default_rng(40 + m)
    bounds = np.array([[0.0, 4.0]] * m)
    obstacles = [
        Circle(np.full(m, 1.0), 0.4),
        Circle(np.full(m, 3.0), 0.25),
        Box(np.full(m, 2.0), np.full(m, 2.5)),
    ]
    for arena in (Arena(bounds), Arena(bounds, obstacles)):
        c = 2.0 + rng.normal(scale=0.15, size=(m, 60, 30)).cumsum(axis=2)
        c[:, 0, 7] = 1.0  # a point exactly on the first circle's...
        c[0, 0, 7] = 1.4  # ...boundary
        c[:, 1, 4] = 2.5  # a box corner
        c[:, 2, 9] = 0.0  # a bounds corner
        c[0, 3, 5] = 4.0 + 1e-12  # just outside the bounds
        c[1, 4, :] = np.nan  # NaN: never free
        want = arena.paths_free_coords(c)
        assert 0 < want.sum() < len(want)
        assert np.array_equal(jit.polylines_free(c, arena.compiled_geometry()), want)
        assert np.array_equal(accel.paths_free_coords(arena, c), want)


def test_new_kernels_compile_once():
    """The refinement and smoothing kernels, like the planner, have one specialisation each
    after learning in 2-D and 3-D with and without obstacles."""
    for arena_name in ("free", "disc", "polygon"):
        learn(
            _SINE,
            arena=_REFINE_ARENAS[arena_name],
            params=LearnerParameters(generations=2, population=8, selected=3),
        )
    t = np.linspace(0.0, 3.0, 60)
    demo = np.column_stack((t, 0.5 * np.sin(t), 0.3 * np.cos(t) - 0.3))
    learn(demo, params=LearnerParameters(generations=2, population=8, selected=3))
    for name in (
        "refine_allocate",
        "refine_offspring",
        "refine_select",
        "bump_exponents",
        "smooth_prepare",
        "smooth_finish",
        "points_first",
        "polylines_free",
        "turn_cosines",
        "turn_lengths",
        "resample",
        "distances",
    ):
        assert len(getattr(jit, name).signatures) == 1, name
