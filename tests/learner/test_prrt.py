"""PRRT-Connect: mutation acceptance (statistics), area constraint, connectivity, failure."""

from __future__ import annotations

import numpy as np
import pytest

from learner import accel
from learner.area import DistributionArea, Grid
from learner.arena import Arena, Box, Circle, Polygon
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
@pytest.mark.parametrize("sigma_distance", ["nearest", "root"])
def test_options_run(extend_from, sigma_rule, sigma_distance):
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
        sigma_distance=sigma_distance,
    )
    assert stats.failed == 0 and all(p is not None for p in paths)


def test_unknown_sigma_distance_is_refused():
    sine = builtin_demo("sine")
    with pytest.raises(ValueError, match="sigma_distance: expected nearest or root"):
        plan_paths(
            Arena(sine.arena_bounds),
            sine.start,
            sine.goal,
            2,
            np.random.default_rng(0),
            sigma_distance="tree",
        )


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


# --- the lockstep is the sequential algorithm ---------------------------------------------------


def _sequential(
    arena,
    start,
    goal,
    count,
    rng,
    *,
    step=0.1,
    area=None,
    impedance_scale=1.0,
    mutation_probability=0.5,
    sigma_rule="std",
    sigma_distance="nearest",
    extend_from="sample",
    max_iterations=4000,
    clearance=0.0,
    bias_paths=None,
    bias=0.0,
    bias_sigma=0.0,
    bias_window=10,
    speculation=8,
    needed=None,
    sds=None,
):
    """PRRT-Connect one planner and one iteration at a time, in plain Python (Figs. 2–4).

    It takes its random numbers from the same blocks as the lockstep (one block of draws per 16
    steps, per planner and iteration of a step) and runs, per step, the iterations the lockstep
    keeps: up to the first accepted extension and the one after it. Nearest nodes are found by
    exact distances; everything else is the module docstring, literally. ``sds``: a list that
    collects (tree, standard deviation) of every Rand_Config draw.
    """
    block, m = 16, len(start)
    spec = min(speculation, 12)
    keep_second = extend_from == "sample" and spec > 1
    roots = [np.asarray(start, float), np.asarray(goal, float)]
    nodes = [[roots[t % 2]] for t in range(2 * count)]
    parent = [[-1] for _ in range(2 * count)]
    sigma = [float(np.linalg.norm(roots[1] - roots[0]))] * (2 * count)
    pair = [0] * (2 * count)
    pair_d = [sigma[0]] * count
    grow, used, joint = [0] * count, [0] * count, [None] * count
    guide = None if bias_paths is None or bias <= 0 else bias_paths[0]
    progress = (
        [0 if t % 2 == 0 else len(bias_paths[0]) - 1 for t in range(2 * count)]
        if guide is not None
        else None
    )
    lo, hi = arena.bounds[:, 0], arena.bounds[:, 1]
    extensions = mutations = 0

    def nearest(t, q):
        d = ((np.array(nodes[t]) - q) ** 2).sum(axis=1)
        j = int(np.argmin(d))
        return j, float(d[j])

    s = 0
    while True:
        live = [r for r in range(count) if joint[r] is None and used[r] < max_iterations]
        if not live:
            break
        if s % block == 0:
            z = rng.standard_normal((block, count, spec, m))
            u = rng.random((block, count, spec))
            if guide is not None:
                pick = rng.random((block, count, spec)) < bias
                kk = rng.integers(0, len(bias_paths), (block, count, spec))
                ahead = rng.integers(1, bias_window + 1, (block, count, spec))
        b = s % block
        s += 1
        for r in live:
            first = None
            consumed = spec
            for c in range(spec):
                if first is not None and c > first + 1:
                    consumed = first + 2
                    break
                side = grow[r] ^ (c & 1)
                t = 2 * r + side
                sd = sigma[t] if sigma_rule == "std" else np.sqrt(sigma[t])
                if sds is not None:
                    sds.append((t, sd))
                q_rand = roots[1 - side] + sd * z[b, r, c]
                if guide is not None and pick[b, r, c]:
                    at = progress[t] + (ahead[b, r, c] if side == 0 else -ahead[b, r, c])
                    at = min(max(at, 0), len(guide) - 1)
                    q_rand = bias_paths[kk[b, r, c], at] + bias_sigma * z[b, r, c]
                near = nearest(t, q_rand)[0] if extend_from == "sample" else pair[t]
                q_near = nodes[t][near]
                v = q_rand - q_near
                dist = float(np.sqrt((v * v).sum()))
                q_new = q_near + v * (step / max(dist, step))
                ok = dist > 1e-12 and bool(((q_new >= lo) & (q_new <= hi)).all())
                ok = ok and used[r] + c < max_iterations
                outside = False
                if ok and area is not None:
                    inside, impedance = area.query(q_new[None])
                    outside = not inside[0]
                    ok = not outside or bool(
                        mutation_accepts(
                            impedance, u[b, r, c], impedance_scale, mutation_probability
                        )[0]
                    )
                if ok and arena.has_obstacles:
                    ok = bool(arena.segments_free(q_near, q_new, clearance))
                if not ok:
                    continue
                first = c if first is None else first
                nodes[t].append(q_new)  # Connect
                parent[t].append(near)
                extensions += 1
                mutations += outside
                if sigma_distance == "nearest":  # "root": the root–root distance throughout
                    sigma[t] = min(sigma[t], float(np.linalg.norm(q_new - roots[1 - side])))
                if guide is not None:
                    g = int(np.argmin(((guide - q_new) ** 2).sum(axis=1)))
                    progress[t] = max(progress[t], g) if side == 0 else min(progress[t], g)
                jb, d2 = nearest(t ^ 1, q_new)  # Reach
                if extend_from != "sample" and np.sqrt(d2) < pair_d[r]:
                    pair_d[r] = np.sqrt(d2)
                    pair[t], pair[t ^ 1] = len(nodes[t]) - 1, jb
                reached = d2 <= (step * (1 + 1e-9)) ** 2 and (
                    not arena.has_obstacles
                    or arena.segments_free(q_new, nodes[t ^ 1][jb], clearance)
                )
                if reached:
                    joint[r] = (len(nodes[t]) - 1, jb) if side == 0 else (jb, len(nodes[t]) - 1)
                    consumed = c + 1
                    break
                if not keep_second:
                    consumed = c + 1
                    break
            used[r] += consumed
            grow[r] ^= consumed & 1  # Swap after every iteration
        if needed is not None and sum(j is not None for j in joint) >= needed:
            break
    paths = []
    for r in range(count):
        if joint[r] is None:
            paths.append(None)
            continue
        chains = []
        for side in (0, 1):
            j, chain = joint[r][side], []
            while j >= 0:
                chain.append(nodes[2 * r + side][j])
                j = parent[2 * r + side][j]
            chains.append(chain)
        paths.append(np.array(chains[0][::-1] + chains[1]))
    return paths, extensions, mutations


def _band(dilation=0.1):
    sine = builtin_demo("sine")
    grid = Grid(Arena(sine.arena_bounds), 0.025)
    return DistributionArea.from_paths(
        resample_arc_length(sine.points, 200)[None], grid, dilation=dilation
    )


def _selected():
    sine = builtin_demo("sine")
    return np.stack([resample_arc_length(sine.points * [1.0, a], 200) for a in (1.0, 0.9, 1.1)])


_BACKENDS = [
    "numpy",
    pytest.param(
        "jit", marks=pytest.mark.skipif(accel.kernels() is None, reason="numba not available")
    ),
]


@pytest.mark.parametrize("backend", _BACKENDS)
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"area": "band"},
        {"area": "band", "mutation_probability": 0.3, "impedance_scale": 0.5},
        {"area": "band", "bias": 0.5, "bias_sigma": 0.05},
        {"sigma_rule": "variance", "speculation": 5},
        {"sigma_distance": "root"},
        {"sigma_distance": "root", "sigma_rule": "variance", "area": "band", "speculation": 5},
        {"sigma_distance": "root", "area": "band", "bias": 0.5, "bias_sigma": 0.05},
        {"sigma_distance": "root", "extend_from": "other-tree", "obstacles": True},
        {"extend_from": "other-tree", "area": "band"},
        {"speculation": 1},
        {"speculation": 10},  # more than 8 accept bits per planner (no packed keys)
        {"area": "band", "bias": 0.5, "bias_sigma": 0.05, "bias_window": 3, "speculation": 3},
        {"max_iterations": 60, "speculation": 6},
        {"needed": 4},
        {"obstacles": True, "clearance": 0.05},
        {"obstacles": True, "clearance": 0.05, "area": "wide", "impedance_scale": 0.3},
        {"obstacles": "polygon"},
        {"obstacles": "polygon", "clearance": 0.05, "area": "wide"},
    ],
)
def test_lockstep_is_the_sequential_algorithm(options, backend):
    """Both planners (the numpy lockstep and the compiled one) are the sequential algorithm."""
    sine = builtin_demo("sine")
    options = dict(options)
    arena = Arena(sine.arena_bounds)
    obstacles = options.pop("obstacles", False)
    if obstacles == "polygon":
        # A non-convex polygon across the sine's crest and a triangle under its trough.
        arena = Arena(
            sine.arena_bounds,
            [
                Polygon(np.array([[1.2, 0.6], [2.0, 0.6], [2.0, 1.4], [1.6, 0.9], [1.2, 1.4]])),
                Polygon(np.array([[4.4, -1.6], [5.0, -1.6], [4.7, -0.7]])),
            ],
        )
    elif obstacles:
        arena = Arena(
            sine.arena_bounds,
            [
                Circle(np.array([np.pi / 2, 0.9]), 0.3),
                Box(np.array([4.0, -2.0]), np.array([4.3, -1.1])),
            ],
        )
    kind = options.pop("area", None)
    if kind == "band":
        options["area"] = _band()
    elif kind == "wide":
        options["area"] = DistributionArea.from_paths(_selected(), Grid(arena, 0.025), dilation=0.4)
    if "bias" in options:
        options["bias_paths"] = _selected()
    options.setdefault("speculation", 4)
    for seed in range(2):
        lock, stats = plan_paths(
            arena, sine.start, sine.goal, 4, np.random.default_rng(seed), backend=backend, **options
        )
        seq, extensions, mutations = _sequential(
            arena, sine.start, sine.goal, 4, np.random.default_rng(seed), **options
        )
        assert (stats.extensions, stats.mutations) == (extensions, mutations)
        for a, b in zip(lock, seq, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                assert np.array_equal(a, b)


@pytest.mark.parametrize("backend", _BACKENDS)
def test_lockstep_is_the_sequential_algorithm_in_3d(backend):
    """As above in 3-D; the reference's Σ (``np.linalg.norm``) can differ from the lockstep's
    √(Σ²) in the last bit there, so nodes agree to rounding, not bit for bit."""
    arena = Arena([[0.0, 3.0], [-1.0, 1.0], [-1.0, 1.0]], [Circle(np.array([1.5, 0.0, 0.0]), 0.4)])
    start, goal = np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.2, -0.1])
    options = {"clearance": 0.05, "speculation": 4}
    for seed in range(2):
        lock, stats = plan_paths(
            arena, start, goal, 4, np.random.default_rng(seed), backend=backend, **options
        )
        seq, extensions, mutations = _sequential(
            arena, start, goal, 4, np.random.default_rng(seed), **options
        )
        assert (stats.extensions, stats.mutations) == (extensions, mutations)
        for a, b in zip(lock, seq, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                assert a.shape == b.shape and np.allclose(a, b, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("backend", _BACKENDS)
@pytest.mark.parametrize("sigma_rule", ["std", "variance"])
def test_sigma_distance_root_draws_with_one_sigma(sigma_rule, backend):
    """``sigma_distance="root"``: every q_rand is drawn with the start–goal distance as Σ (the
    reference records it), unlike "nearest"; both backends give the reference's paths and differ
    from "nearest" for the same draws. (Under "nearest" the reference's Σ, ``np.linalg.norm``, can
    differ from the backends' √(Σ²) in the last bit, as in 3-D: not compared here.)"""
    sine = builtin_demo("sine")
    arena = Arena(sine.arena_bounds)
    d = float(np.linalg.norm(sine.goal - sine.start))
    sd_root = d if sigma_rule == "std" else np.sqrt(d)
    runs = {}
    for distance in ("nearest", "root"):
        sds = []
        options = {"sigma_rule": sigma_rule, "sigma_distance": distance, "speculation": 4}
        seq, _, _ = _sequential(
            arena, sine.start, sine.goal, 3, np.random.default_rng(5), sds=sds, **options
        )
        used = np.array([sd for _, sd in sds])
        if distance == "root":
            assert np.array_equal(used, np.full(len(used), sd_root))
        else:
            assert used.min() < 0.8 * sd_root  # Σ shrinks as the trees approach
        lock, _ = plan_paths(
            arena, sine.start, sine.goal, 3, np.random.default_rng(5), backend=backend, **options
        )
        if distance == "root":
            for a, b in zip(lock, seq, strict=True):
                assert a is not None and np.array_equal(a, b)
        runs[distance] = lock
    assert any(
        a.shape != b.shape or not np.array_equal(a, b)
        for a, b in zip(runs["nearest"], runs["root"], strict=True)
    )
