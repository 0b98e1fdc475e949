"""The learner's inner loops compiled with numba: PRRT-Connect and the fitness of a batch.

**PRRT-Connect** (:func:`run_block`): the same algorithm as :mod:`learner.prrt` (Figs. 2–4, the
module docstring there), the planners one after another, one iteration at a time, taking its
random numbers from the same blocks (one block of draws per 16 steps, per planner and iteration of
a step) and running, per step, the iterations the lockstep keeps (up to the first accepted
extension and the one after it). Nearest nodes are found by exact squared distances (the lockstep
ranks them by |x|² − 2 x·q, which can order two nodes at the same distance differently in the last
bit); everything else is the same arithmetic in the same order, so both give the same paths (the
tests hold both to a plain-Python reference, path for path). Why: a lockstep step is ~90 numpy
calls of a few µs each over small arrays and a generation needs 60–90 of them; compiled, an
iteration costs well under a microsecond.

**Fitness** (:func:`distances`): arc-length resampling and eq. 1 for a batch of paths, operation
for operation as :func:`learner.fitness.resample_coords` and numpy's pairwise mean, so the
distances are bit-identical to the numpy code's (tested); one pass per path instead of a dozen
numpy calls over (B, N) temporaries.

**Refinement** (:func:`refine_allocate`, :func:`refine_offspring`, :func:`refine_select`,
:func:`bump_exponents`, :func:`polylines_free`): a round of ``learner.eda._refine`` (offspring
shares, the perturbed paths and their turn test, the collision test, the (1+λ) and (M + λ)
selection and the step-size rule) with the numpy code's arithmetic and tie-breaking (stable sorts,
NaN last); the random draws, the sine-mode matrix product and every ``np.exp`` stay numpy's (numpy's
SIMD exp differs from libm's ``exp`` in the last bit for a few % of arguments), and the fitness
is still :class:`learner.fitness.DemoSet`'s (one round: ~10 numpy calls instead of ~60).

**Smoothing** (:func:`smooth_prepare`, :func:`smooth_finish`, :func:`points_first`): the
arithmetic around ``learner.smoothing.smooth_coords``' sine transforms (which stay scipy's) and
the transposes; :func:`turn_cosines` is ``learner.eda._turns_coords`` before its ``arccos``.

numba compiles on first use (~25 s) and caches the machine code next to this file
(``cache=True``; ``python -m learner.compiled`` fills the cache, ``./dev`` does it before the
tests). :mod:`learner.accel` decides whether the kernels are used: ``EPUCK_HIL_NO_JIT=1`` turns
them off, and an interpreter numba does not support falls back to the numpy code. Recursive
functions are avoided: numba's on-disk cache mishandles them (a segfault when loaded).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np

__all__ = ["available", "extract", "run_block", "warm"]

_F = TypeVar("_F", bound=Callable[..., Any])

try:  # pragma: no cover - exercised by whichever interpreter runs the tests
    if os.environ.get("EPUCK_HIL_NO_JIT", "") not in ("", "0"):
        raise ImportError("EPUCK_HIL_NO_JIT is set")
    import numba

    _AVAILABLE = True
except ImportError:  # pragma: no cover
    _AVAILABLE = False


def _njit(f: _F) -> _F:
    """Compile ``f`` in nopython mode, cached on disk (the function itself without numba)."""
    if not _AVAILABLE:
        return f
    return cast(_F, numba.njit(cache=True, nogil=True, boundscheck=False)(f))


def available() -> bool:
    """True if the compiled planner can be used (numba importable and not disabled)."""
    return _AVAILABLE


def warm() -> float:
    """Compile the kernels, or load them from numba's cache, by scoring a path, planning a tiny
    problem, smoothing and refining its paths; returns the seconds it took (~25 s to compile,
    well under 1 s from the cache)."""
    from learner.arena import Arena, Circle
    from learner.eda import _Context, _refine, _turns_coords, generate_paths
    from learner.fitness import DemoSet, coords
    from learner.params import LearnerParameters
    from learner.prrt import plan_batch

    started = time.perf_counter()
    demo = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 0.0]])
    DemoSet([demo]).evaluate(np.zeros((1, 2, 2)))
    arena = Arena([[0.0, 2.0], [-1.0, 1.0]], [Circle(np.array([1.0, 0.5]), 0.2)])
    rng = np.random.default_rng(0)
    plan_batch(
        arena, np.zeros(2), np.array([2.0, 0.0]), 2, rng, backend="jit" if _AVAILABLE else "numpy"
    )
    # The refinement and smoothing kernels, through the code that calls them.
    params = LearnerParameters(population=4, selected=2, path_points=40)
    paths, _ = generate_paths(arena, np.zeros(2), np.array([2.0, 0.0]), params=params, seed=0)
    ends = paths[0, 0], paths[0, -1]
    ctx = _Context(arena, *ends, params, 0.0, DemoSet([demo]), None, rng)  # type: ignore[arg-type]
    fit = ctx.demo_set.evaluate(paths)[0]
    sel, fit, _ = _refine(ctx, paths, fit, np.full(len(paths), params.refine_sigma))
    _turns_coords(coords(sel))
    if _AVAILABLE:  # the distribution area's kernels (a separate module: area.py imports it)
        from learner import area_kernels

        area_kernels.warm()
    return time.perf_counter() - started


@_njit
def _point_segment_d2(px, py, ax, ay, bx, by):  # type: ignore[no-untyped-def]
    """Squared distance from (px, py) to segment a–b (2-D), as ``arena._point_segment_distance``."""
    dx = bx - ax
    dy = by - ay
    dd = dx * dx + dy * dy
    t = ((px - ax) * dx + (py - ay) * dy) / (dd if dd > 0 else 1.0)
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    cx = px - (ax + t * dx)
    cy = py - (ay + t * dy)
    return cx * cx + cy * cy


@_njit
def _point_in_polygons(px, py, edges, owner, n_poly, margin):  # type: ignore[no-untyped-def]
    """``Arena._points_in_polygons`` for one 2-D point: inside any polygon (even-odd) or within
    ``margin`` of an edge."""
    n_e = edges.shape[0]
    for k in range(n_poly):
        crossings = 0
        for e in range(n_e):
            if owner[e] != k:
                continue
            x0 = edges[e, 0]
            y0 = edges[e, 1]
            x1 = edges[e, 2]
            y1 = edges[e, 3]
            if (y0 > py) != (y1 > py):
                den = y1 - y0 if y1 != y0 else 1.0
                if px < x0 + (py - y0) * (x1 - x0) / den:
                    crossings += 1
        if crossings % 2 == 1:
            return True
    for e in range(n_e):
        d2 = _point_segment_d2(px, py, edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3])
        if math.sqrt(d2) <= margin:
            return True
    return False


@_njit
def _segment_hits_polygons(ax, ay, bx, by, edges, owner, n_poly, margin):  # type: ignore[no-untyped-def]
    """``Arena._segments_hit_polygons`` for one 2-D segment a–b."""
    if _point_in_polygons(ax, ay, edges, owner, n_poly, margin):
        return True
    if _point_in_polygons(bx, by, edges, owner, n_poly, margin):
        return True
    rx = bx - ax
    ry = by - ay
    any_par = False
    n_e = edges.shape[0]
    for e in range(n_e):
        cx = edges[e, 0]
        cy = edges[e, 1]
        sx = edges[e, 2] - cx
        sy = edges[e, 3] - cy
        denom = rx * sy - ry * sx
        if denom == 0:
            any_par = True
            continue
        qpx = cx - ax
        qpy = cy - ay
        t = (qpx * sy - qpy * sx) / denom
        u = (qpx * ry - qpy * rx) / denom
        if t >= 0 and t <= 1 and u >= 0 and u <= 1:
            return True
    if margin > 0 or any_par:
        for e in range(n_e):
            p0x = edges[e, 0]
            p0y = edges[e, 1]
            p1x = edges[e, 2]
            p1y = edges[e, 3]
            d2 = min(
                _point_segment_d2(ax, ay, p0x, p0y, p1x, p1y),
                _point_segment_d2(bx, by, p0x, p0y, p1x, p1y),
                _point_segment_d2(p0x, p0y, ax, ay, bx, by),
                _point_segment_d2(p1x, p1y, ax, ay, bx, by),
            )
            if math.sqrt(d2) <= margin:
                return True
    return False


@_njit
def _segment_free(a, b, geometry, margin):  # type: ignore[no-untyped-def]
    """``Arena.segments_free_coords`` for one segment a→b (m,): the same exact tests
    (``geometry``: ``Arena.compiled_geometry()``)."""
    _, bounds, centers, radii, box_lo, box_hi, edges, owner, n_poly = geometry
    m = a.shape[0]
    for k in range(m):
        if not (a[k] >= bounds[k, 0] and a[k] <= bounds[k, 1]):
            return False
        if not (b[k] >= bounds[k, 0] and b[k] <= bounds[k, 1]):
            return False
    dd = 0.0
    for k in range(m):
        d = b[k] - a[k]
        dd += d * d
    dd_safe = dd if dd > 0 else 1.0
    for c in range(radii.shape[0]):
        t = 0.0
        for k in range(m):
            t += (centers[c, k] - a[k]) * (b[k] - a[k])
        t /= dd_safe
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        dist = 0.0
        for k in range(m):
            diff = centers[c, k] - (a[k] + t * (b[k] - a[k]))
            dist += diff * diff
        if math.sqrt(dist) <= radii[c] + margin:
            return False
    for j in range(box_lo.shape[0]):
        tmin = 0.0
        tmax = 1.0
        outside = False
        for k in range(m):
            lo_k = box_lo[j, k] - margin
            hi_k = box_hi[j, k] + margin
            d = b[k] - a[k]
            if d == 0:
                if a[k] < lo_k or a[k] > hi_k:
                    outside = True
                continue
            t0 = (lo_k - a[k]) / d
            t1 = (hi_k - a[k]) / d
            tmin = max(tmin, min(t0, t1))
            tmax = min(tmax, max(t0, t1))
        if tmin <= tmax and not outside:
            return False
    return n_poly == 0 or not _segment_hits_polygons(
        a[0], a[1], b[0], b[1], edges, owner, n_poly, margin
    )


@_njit
def _nearest(nodes, t, n, q):  # type: ignore[no-untyped-def]
    """Index and squared distance of the node of tree t (its first n) nearest to q (first of
    equals)."""
    m = q.shape[0]
    best = 0
    best_d2 = np.inf
    if m == 2:  # the common case, unrolled (the same sums: 0 + a is a)
        qx = q[0]
        qy = q[1]
        for j in range(n):
            dx = nodes[t, j, 0] - qx
            dy = nodes[t, j, 1] - qy
            d2 = dx * dx + dy * dy
            if d2 < best_d2:
                best_d2 = d2
                best = j
        return best, best_d2
    for j in range(n):
        d2 = 0.0
        for k in range(m):
            d = nodes[t, j, k] - q[k]
            d2 += d * d
        if d2 < best_d2:
            best_d2 = d2
            best = j
    return best, best_d2


@_njit
def _nearest_on_polyline(points, n, spacing, q, guess):  # type: ignore[no-untyped-def]
    """Index of the point of ``points[0, :n]`` nearest to q (first of equals), as a full scan
    finds it, visiting few points: consecutive points are at most ``spacing`` apart, so a point
    at distance d rules out the next ⌊(d − best)/spacing⌋ (triangle inequality, with a margin
    for rounding). ``guess``: an index likely near q, looked at first."""
    m = q.shape[0]
    best2 = 0.0
    for k in range(m):
        d = points[0, guess, k] - q[k]
        best2 += d * d
    best = guess
    best_d = math.sqrt(best2)
    j = 0
    while j < n:
        d2 = 0.0
        for k in range(m):
            d = points[0, j, k] - q[k]
            d2 += d * d
        if d2 < best2 or (d2 == best2 and j < best):
            best2 = d2
            best = j
            best_d = math.sqrt(d2)
            j += 1
            continue
        skip = int((math.sqrt(d2) - best_d) / spacing * (1.0 - 1e-9))
        j += 1 + skip
    return best


@_njit
def run_block(  # type: ignore[no-untyped-def]
    z,
    u,
    pick,
    kk,
    ahead,
    nodes,
    parent,
    size,
    sig2,
    grow,
    used,
    joint,
    pair,
    pair_d2,
    progress,
    counters,
    roots,
    step,
    max_iterations,
    spec,
    keep_second,
    pair_mode,
    std_rule,
    sigma_nearest,
    use_bias,
    bias_paths,
    bias_sigma,
    spacing,
    thresholds,
    origin,
    inv_cell,
    pstrides,
    use_area,
    geometry,
    clearance,
    needed,
):
    """Run up to ``z.shape[0]`` steps of every live planner on one block of draws, in place.

    ``sig2`` holds Σ² per tree (initially the squared root–root distance); ``sigma_nearest``
    lowers it to each new node's squared distance to the other root when smaller
    (``sigma_distance="nearest"``), else it is never updated (``"root"``).

    ``counters`` (int64, 4): steps, extensions, mutations, planners done. Returns 0 if a step
    remains to be run on a new block, 1 if no planner is live, 2 if ``needed`` planners are done.
    ``nodes`` must have room for one more node per tree and step of the block.
    """
    count = grow.shape[0]
    m = roots.shape[1]
    block = z.shape[0]
    has_obstacles = geometry[0]
    bounds = geometry[1]
    reach_tol2 = (step * (1.0 + 1e-9)) ** 2
    q_rand = np.empty(m)
    q_new = np.empty(m)
    n_thr = thresholds.shape[0]
    guide_n = bias_paths.shape[1]
    for b in range(block):
        live = False
        for r in range(count):
            if joint[r, 0] < 0 and used[r] < max_iterations:
                live = True
                break
        if not live:
            return 1
        counters[0] += 1
        for r in range(count):
            if joint[r, 0] >= 0 or used[r] >= max_iterations:
                continue
            first = -1
            consumed = spec
            for c in range(spec):
                if first >= 0 and c > first + 1:
                    consumed = first + 2
                    break
                side = grow[r] ^ (c & 1)
                t = 2 * r + side
                o = 1 - side
                sd = math.sqrt(sig2[t]) if std_rule else math.sqrt(math.sqrt(sig2[t]))
                if use_bias and pick[b, r, c]:
                    sign = 1 if side == 0 else -1
                    at = min(max(progress[t] + sign * ahead[b, r, c], 0), guide_n - 1)
                    for k in range(m):
                        q_rand[k] = bias_paths[kk[b, r, c], at, k] + bias_sigma * z[b, r, c, k]
                else:
                    for k in range(m):
                        q_rand[k] = roots[o, k] + sd * z[b, r, c, k]
                if pair_mode:
                    near = pair[t]
                else:
                    near, _ = _nearest(nodes, t, size[t], q_rand)
                dist2 = 0.0
                for k in range(m):
                    v = q_rand[k] - nodes[t, near, k]
                    dist2 += v * v
                dist = math.sqrt(dist2)
                scale = step / max(dist, step)
                ok = dist > 1e-12
                for k in range(m):
                    q_new[k] = nodes[t, near, k] + (q_rand[k] - nodes[t, near, k]) * scale
                    if not (q_new[k] >= bounds[k, 0] and q_new[k] <= bounds[k, 1]):
                        ok = False
                if ok and used[r] + c >= max_iterations:
                    ok = False
                outside = False
                if ok and use_area:
                    cell = 0
                    for k in range(m):
                        cell += int((q_new[k] - origin[k]) * inv_cell) * pstrides[k]
                    cell = min(max(cell, 0), n_thr - 1)
                    thr = thresholds[cell]
                    outside = thr >= 0.0
                    ok = u[b, r, c] > thr
                if ok and has_obstacles:
                    ok = _segment_free(nodes[t, near], q_new, geometry, clearance)
                if not ok:
                    continue
                if first < 0:
                    first = c
                j = size[t]  # Connect
                for k in range(m):
                    nodes[t, j, k] = q_new[k]
                parent[t, j] = near
                size[t] = j + 1
                counters[1] += 1
                if outside:
                    counters[2] += 1
                if sigma_nearest:  # else Σ stays the root–root distance ("root")
                    d2o = 0.0
                    for k in range(m):
                        dq = q_new[k] - roots[o, k]
                        d2o += dq * dq
                    if d2o < sig2[t]:
                        sig2[t] = d2o
                if use_bias:
                    g = _nearest_on_polyline(bias_paths, guide_n, spacing, q_new, progress[t])
                    if side == 0:
                        progress[t] = max(progress[t], g)
                    else:
                        progress[t] = min(progress[t], g)
                jb, d2 = _nearest(nodes, t ^ 1, size[t ^ 1], q_new)  # Reach
                if pair_mode and d2 < pair_d2[r]:
                    pair_d2[r] = d2
                    pair[t] = j
                    pair[t ^ 1] = jb
                reached = d2 <= reach_tol2
                if reached and has_obstacles:
                    reached = _segment_free(q_new, nodes[t ^ 1, jb], geometry, clearance)
                if reached:
                    joint[r, side] = j
                    joint[r, o] = jb
                    counters[3] += 1
                    consumed = c + 1
                    break
                if not keep_second:
                    consumed = c + 1
                    break
            used[r] += consumed
            grow[r] ^= consumed & 1  # Swap after every iteration
        if needed > 0 and counters[3] >= needed:
            return 2
    return 0


@_njit
def extract(nodes, parent, joint):  # type: ignore[no-untyped-def]
    """Paths of the planners that connected, root(Γ₀) … joint … root(Γ₁), padded with the goal:
    (paths (B, R, m), lengths (B,), planners (B,))."""
    count = joint.shape[0]
    m = nodes.shape[2]
    n_done = 0
    longest = 0
    lengths_all = np.zeros(count, dtype=np.int64)
    for r in range(count):
        if joint[r, 0] < 0:
            continue
        n = 0
        for side in range(2):
            j = joint[r, side]
            while j >= 0:
                n += 1
                j = parent[2 * r + side, j]
        lengths_all[r] = n
        longest = max(longest, n)
        n_done += 1
    paths = np.empty((n_done, longest, m))
    lengths = np.empty(n_done, dtype=np.int64)
    planners = np.empty(n_done, dtype=np.int64)
    row = 0
    for r in range(count):
        if joint[r, 0] < 0:
            continue
        n0 = 0
        j = joint[r, 0]
        while j >= 0:
            n0 += 1
            j = parent[2 * r, j]
        i = n0 - 1
        j = joint[r, 0]
        while j >= 0:  # the start tree, from its root outwards
            for k in range(m):
                paths[row, i, k] = nodes[2 * r, j, k]
            i -= 1
            j = parent[2 * r, j]
        i = n0
        j = joint[r, 1]
        while j >= 0:  # then the goal tree, from the joint to its root
            for k in range(m):
                paths[row, i, k] = nodes[2 * r + 1, j, k]
            i += 1
            j = parent[2 * r + 1, j]
        for p in range(lengths_all[r], longest):  # padded with the goal
            for k in range(m):
                paths[row, p, k] = nodes[2 * r + 1, 0, k]
        lengths[row] = lengths_all[r]
        planners[row] = r
        row += 1
    return paths, lengths, planners


@_njit
def _pairwise_block(a, lo, n):  # type: ignore[no-untyped-def]
    """numpy's pairwise summation of ``a[lo:lo + n]`` for n ≤ 128 (eight running sums)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0 = a[lo]
    r1 = a[lo + 1]
    r2 = a[lo + 2]
    r3 = a[lo + 3]
    r4 = a[lo + 4]
    r5 = a[lo + 5]
    r6 = a[lo + 6]
    r7 = a[lo + 7]
    i = 8
    end = n - (n % 8)
    while i < end:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@_njit
def _pairwise_sum(a, lo, n):  # type: ignore[no-untyped-def]
    """numpy's pairwise summation of ``a[lo:lo + n]`` (``np.add.reduce`` over a contiguous row),
    operation for operation, so means match numpy's to the last bit. Above 128 numpy halves the
    range (at a multiple of 8) recursively: one halving into two blocks is done here directly
    (the common R = 200 case), deeper trees by :func:`_pairwise_sum_deep` (no recursion: numba's
    on-disk cache cannot hold a recursive function)."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    half = n // 2
    half -= half % 8
    if n - half <= 128:
        return _pairwise_block(a, lo, half) + _pairwise_block(a, lo + half, n - half)
    return _pairwise_sum_deep(a, lo, n)


@_njit
def _pairwise_sum_deep(a, lo, n):  # type: ignore[no-untyped-def]
    """:func:`_pairwise_sum` with an explicit stack for the halving (any depth)."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    f_lo = np.empty(64, dtype=np.int64)
    f_n = np.empty(64, dtype=np.int64)
    f_st = np.zeros(64, dtype=np.int64)  # 0 new, 1 summing the left half, 2 the right half
    f_left = np.empty(64)
    sp = 0
    f_lo[0] = lo
    f_n[0] = n
    while True:
        k = f_n[sp]
        if k > 128:
            f_st[sp] = 1
            half = k // 2
            half -= half % 8
            sp += 1
            f_lo[sp] = f_lo[sp - 1]
            f_n[sp] = half
            f_st[sp] = 0
            continue
        v = _pairwise_block(a, f_lo[sp], k)
        sp -= 1
        while True:  # hand v to the frames waiting for it
            if sp < 0:
                return v
            if f_st[sp] == 1:
                f_left[sp] = v
                f_st[sp] = 2
                half = f_n[sp] // 2
                half -= half % 8
                sp += 1
                f_lo[sp] = f_lo[sp - 1] + half
                f_n[sp] = f_n[sp - 1] - half
                f_st[sp] = 0
                break
            v = f_left[sp] + v
            sp -= 1


@_njit
def _segment_lengths(c, b, out):  # type: ignore[no-untyped-def]
    """The segment lengths of polyline b of c (m, B, R) into ``out[: R − 1]``: the squares summed
    coordinate by coordinate, then the root (numpy's order for these few terms)."""
    m = c.shape[0]
    r = c.shape[2]
    src = c[0, b]
    for i in range(r - 1):
        d = src[i + 1] - src[i]
        out[i] = d * d
    for k in range(1, m):
        src = c[k, b]
        for i in range(r - 1):
            d = src[i + 1] - src[i]
            out[i] += d * d
    for i in range(r - 1):
        out[i] = math.sqrt(out[i])


@_njit
def _resample_row(c, b, seg, has_seg, t, scratch, out, ob):  # type: ignore[no-untyped-def]
    """:func:`learner.fitness.resample_coords` of polyline b of c (m, B, R) into ``out[:, ob]``
    (m, ·, n), operation for operation (``scratch``: :func:`_resample_scratch`). Loop by loop
    over whole rows (no branch or short inner loop in the way of the compiler)."""
    m = c.shape[0]
    r = c.shape[2]
    n = t.shape[0]
    cum, last_v, w_v = scratch
    if not has_seg:  # the segment lengths, into w_v for now
        _segment_lengths(c, b, w_v)
    cum[0] = 0.0
    acc = 0.0
    if has_seg:
        for i in range(r - 1):
            acc += seg[b, i]
            cum[i + 1] = acc
    else:
        for i in range(r - 1):
            acc += w_v[i]
            cum[i + 1] = acc
    total = cum[r - 1]
    scale = total if total > 0 else 1.0
    for i in range(r):
        cum[i] = cum[i] / scale  # u, in [0, 1]
    # Target j lies on the segment after the last vertex i with ⌈u_i·(n − 1)⌉ ≤ j: count the
    # vertices after the first per target (a histogram of ⌈u·(n − 1)⌉, then its running sum; u
    # does not decrease).
    for j in range(n):
        last_v[j] = 0
    for i in range(1, r):
        bin_i = math.ceil(cum[i] * (n - 1))
        if 0 <= bin_i < n:  # (always, unless u is NaN)
            last_v[bin_i] += 1
    count = 0
    for j in range(n):
        count += last_v[j]
        last_v[j] = min(count, r - 2)
    for j in range(n):
        last = last_v[j]
        u0 = cum[last]
        du = cum[last + 1] - u0
        w = (t[j] - u0) / du if du > 0 else 0.0
        if w < 0.0:  # (np.maximum(w, 0), np.minimum(w, 1): a NaN stays NaN)
            w = 0.0
        if w > 1.0:
            w = 1.0
        w_v[j] = w
    for k in range(m):
        src = c[k, b]
        dst = out[k, ob]
        for j in range(n):
            last = last_v[j]
            p0 = src[last]
            dst[j] = p0 + (src[last + 1] - p0) * w_v[j]
        dst[0] = src[0]
        dst[n - 1] = src[r - 1]


@_njit
def _resample_scratch(r, n):  # type: ignore[no-untyped-def]
    """Scratch arrays of :func:`_resample_row` for R-point polylines and n targets."""
    return np.empty(r), np.empty(n, dtype=np.int64), np.empty(max(r, n))


@_njit
def resample(c, seg, has_seg, t):  # type: ignore[no-untyped-def]
    """:func:`learner.fitness.resample_coords`: polylines (m, B, R) → (m, B, n) equally spaced
    by arc length at ``t`` = linspace(0, 1, n), bit-identical (``seg``: see :func:`distances`)."""
    out = np.empty((c.shape[0], c.shape[1], t.shape[0]))
    scratch = _resample_scratch(c.shape[2], t.shape[0])
    for b in range(c.shape[1]):
        _resample_row(c, b, seg, has_seg, t, scratch, out, b)
    return out


@_njit
def distances(c, seg, has_seg, t, demo_c, weights):  # type: ignore[no-untyped-def]
    """``DemoSet.distances_coords``: per-demo distances (B, K) of polylines (m, B, R) resampled
    to the points of ``t`` (n,) = linspace(0, 1, n) against demos (m, K, n), with the arithmetic
    of :func:`learner.fitness.resample_coords` and ``_distances`` (``seg`` (B, R − 1): the
    segment lengths if ``has_seg``)."""
    m = c.shape[0]
    b_n = c.shape[1]
    n = t.shape[0]
    k_n = demo_c.shape[1]
    out = np.empty((b_n, k_n))
    scratch = _resample_scratch(c.shape[2], n)
    g = np.empty((m, 1, n))
    row = np.empty(n)
    for b in range(b_n):
        _resample_row(c, b, seg, has_seg, t, scratch, g, 0)
        for q in range(k_n):
            for k in range(m):  # row by row, in the order of _distances' sum over k
                gk = g[k, 0]
                dk = demo_c[k, q]
                wk = weights[k]
                if k == 0:
                    for j in range(n):
                        diff = gk[j] - dk[j]
                        row[j] = diff * diff
                    if wk != 1.0:
                        for j in range(n):
                            row[j] *= wk
                elif wk != 1.0:
                    for j in range(n):
                        diff = gk[j] - dk[j]
                        row[j] = row[j] + (diff * diff) * wk
                else:
                    for j in range(n):
                        diff = gk[j] - dk[j]
                        row[j] = row[j] + diff * diff
            for j in range(n):
                row[j] = math.sqrt(row[j])
            out[b, q] = _pairwise_sum(row, 0, n) / n
    return out


@_njit
def _turn_row(c, b, lengths, lb, q):  # type: ignore[no-untyped-def]
    """:func:`turn_lengths` of polyline b of c (m, B, R): writes its segment lengths to
    ``lengths[lb]`` and returns its value (before ``np.degrees``); ``q``: scratch of R floats."""
    m = c.shape[0]
    r = c.shape[2]
    ln = lengths[lb]
    _segment_lengths(c, b, ln)
    src = c[0, b]
    for i in range(r - 2):  # the dot products of consecutive segments
        q[i] = (src[i + 1] - src[i]) * (src[i + 2] - src[i + 1])
    for k in range(1, m):
        src = c[k, b]
        for i in range(r - 2):
            q[i] += (src[i + 1] - src[i]) * (src[i + 2] - src[i + 1])
    for i in range(r - 2):
        prod = ln[i] * ln[i + 1]
        mid = ln[i] + ln[i + 1]
        den = prod * mid * mid if prod > 0 else np.inf
        q[i] = 2.0 * (prod - q[i]) / den
    q_max = -np.inf
    for i in range(r - 2):
        v = q[i]
        if v > q_max or math.isnan(v):
            q_max = v
            if math.isnan(v):
                break
    mean = _pairwise_sum(ln, 0, r - 1) / (r - 1)
    if math.isnan(q_max):  # (np.max propagates NaN, and so does np.maximum)
        return np.nan
    return 2.0 * mean * math.sqrt(q_max if q_max > 0.0 else 0.0)


@_njit
def turn_lengths(c):  # type: ignore[no-untyped-def]
    """The numpy part of ``learner.eda._bends_lengths`` for polylines (m, B, R), R ≥ 3:
    (2·mean segment length·√max(q, 0) per path (B,), before ``np.degrees``; segment lengths
    (B, R − 1)), operation for operation."""
    b_n = c.shape[1]
    lengths = np.empty((b_n, c.shape[2] - 1))
    value = np.empty(b_n)
    q = np.empty(c.shape[2])
    for b in range(b_n):
        value[b] = _turn_row(c, b, lengths, b, q)
    return value, lengths


@_njit
def turn_cosines(c):  # type: ignore[no-untyped-def]
    """The numpy part of ``learner.eda._turns_coords`` for polylines (m, B, R), R ≥ 3: the
    smallest cosine of the turn at a joint per path (B,) (NaN if any is NaN, as ``np.min``),
    before ``np.arccos``, operation for operation."""
    m = c.shape[0]
    b_n = c.shape[1]
    r = c.shape[2]
    out = np.empty(b_n)
    n = np.empty(r - 1)
    cos = np.empty(r - 2)
    for b in range(b_n):
        _segment_lengths(c, b, n)
        for i in range(r - 1):
            if not n[i] > 0:  # (the divisor of the unit vectors; NaN too, as before)
                n[i] = 1.0
        for k in range(m):
            src = c[k, b]
            for i in range(r - 2):
                term = ((src[i + 1] - src[i]) / n[i]) * ((src[i + 2] - src[i + 1]) / n[i + 1])
                cos[i] = term if k == 0 else cos[i] + term
        low = np.inf
        for i in range(r - 2):
            v = cos[i]
            if v < low or math.isnan(v):
                low = v
                if math.isnan(v):
                    break
        out[b] = low
    return out


# ------------------------------------------------------------------ gene-level refinement (eda)

# np.degrees(x) is x · (180/π), one rounding (tested).
_DEGREES = 180.0 / math.pi


@_njit
def _before(a, b):  # type: ignore[no-untyped-def]
    """a sorts strictly before b in numpy's float order (NaN last)."""
    return a < b or (b != b and a == a)


@_njit
def _stable_argsort(keys):  # type: ignore[no-untyped-def]
    """``np.argsort(keys, kind="stable")`` (insertion sort: the arrays here are short)."""
    n = keys.shape[0]
    idx = np.empty(n, dtype=np.int64)
    for i in range(n):
        key = keys[i]
        j = i
        while j > 0 and _before(key, keys[idx[j - 1]]):
            idx[j] = idx[j - 1]
            j -= 1
        idx[j] = i
    return idx


@_njit
def refine_allocate(fit, by_rank):  # type: ignore[no-untyped-def]
    """``learner.eda._allocate_counts`` given the offspring per rank ``by_rank`` (intp):
    (parent of each offspring, ascending; offspring per path; fitness order, fittest first)."""
    count = fit.shape[0]
    neg = np.empty(count)
    for i in range(count):
        neg[i] = -fit[i]
    order = _stable_argsort(neg)
    n_off = np.empty(count, dtype=np.int64)
    total = 0
    for p in range(count):
        n_off[order[p]] = by_rank[p]
        total += by_rank[p]
    owner = np.empty(total, dtype=np.int64)
    o = 0
    for i in range(count):
        for _ in range(n_off[i]):
            owner[o] = i
            o += 1
    return owner, n_off, order


@_njit
def _polyline_in_bounds(c, b, bounds):  # type: ignore[no-untyped-def]
    """Every point of polyline b of c (m, B, R) inside the closed bounds (``Arena.paths_free``
    of an arena without obstacles)."""
    inside = True
    for k in range(c.shape[0]):
        lo = bounds[k, 0]
        hi = bounds[k, 1]
        row = c[k, b]
        for i in range(c.shape[2]):  # (no early exit: the loop runs vectorised)
            v = row[i]
            inside &= (v >= lo) & (v <= hi)
    return inside


@_njit
def polylines_free(c, geometry):  # type: ignore[no-untyped-def]
    """``Arena.paths_free_coords`` (margin 0) of polylines (m, B, R), R ≥ 2, for an arena
    without polygons (``geometry``: ``Arena.compiled_geometry()``): the same exact tests as its
    numpy code (and :func:`_segment_free`), written out here, the geometry unpacked once (a call
    of :func:`_segment_free` per segment costs ~0.15 µs in reference counting alone)."""
    has_obstacles, bounds, centers, radii, box_lo, box_hi, _, _, _ = geometry
    m = c.shape[0]
    r = c.shape[2]
    out = np.empty(c.shape[1], dtype=np.bool_)
    for b in range(c.shape[1]):
        # Bounds are convex: a polyline is inside iff its points are.
        ok = _polyline_in_bounds(c, b, bounds)
        i = 0
        while ok and has_obstacles and i < r - 1:
            dd = 0.0
            for k in range(m):
                d = c[k, b, i + 1] - c[k, b, i]
                dd += d * d
            dd_safe = dd if dd > 0 else 1.0
            for q in range(radii.shape[0]):  # distance from the centre to the segment
                t = 0.0
                for k in range(m):
                    t += (centers[q, k] - c[k, b, i]) * (c[k, b, i + 1] - c[k, b, i])
                t /= dd_safe
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
                dist = 0.0
                for k in range(m):
                    a_k = c[k, b, i]
                    diff = centers[q, k] - (a_k + t * (c[k, b, i + 1] - a_k))
                    dist += diff * diff
                if math.sqrt(dist) <= radii[q]:
                    ok = False
            for q in range(box_lo.shape[0]):  # slab test
                tmin = 0.0
                tmax = 1.0
                outside = False
                for k in range(m):
                    a_k = c[k, b, i]
                    d = c[k, b, i + 1] - a_k
                    if d == 0:
                        if a_k < box_lo[q, k] or a_k > box_hi[q, k]:
                            outside = True
                        continue
                    t0 = (box_lo[q, k] - a_k) / d
                    t1 = (box_hi[q, k] - a_k) / d
                    tmin = max(tmin, min(t0, t1))
                    tmax = min(tmax, max(t0, t1))
                if tmin <= tmax and not outside:
                    ok = False
            i += 1
        out[b] = ok
    return out


@_njit
def bump_exponents(t, centre, width, idx):  # type: ignore[no-untyped-def]
    """−0.5·z² with z = (t − centre[idx[l]]) / width[idx[l]], (L, R): the argument of the
    Gaussian bumps of ``learner.eda._perturbations`` (whose ``np.exp`` stays numpy's)."""
    r = t.shape[0]
    out = np.empty((idx.shape[0], r))
    for q in range(idx.shape[0]):
        c = centre[idx[q]]
        w = width[idx[q]]
        for i in range(r):
            z = (t[i] - c) / w
            out[q, i] = -0.5 * z * z
    return out


@_njit
def refine_offspring(sel, owner, delta, local_of, bump, amp, bends, limit):  # type: ignore[no-untyped-def]
    """Offspring of one refinement round (``learner.eda._refine``) and the smooth ones.

    Offspring o is ``sel[:, owner[o]]`` (m, M, R) plus ``delta[:, o]`` (m, n, R), or, if
    ``local_of[o]`` ≥ 0, plus the bump ``bump[local_of[o]] · amp[:, o]``. It is kept if its turn
    (``_bends``, degrees) is ≤ max(limit, bends[owner[o]]) (the caller checks collisions).
    Returns, for those kept, in order: (paths (m, F, R), segment lengths (F, R − 1), turns (F,),
    offspring indices (F,)).
    """
    m = sel.shape[0]
    r = sel.shape[2]
    n = owner.shape[0]
    cand = np.empty((m, n, r))
    lengths = np.empty((n, r - 1))
    turn = np.empty(n)
    rows = np.empty(n, dtype=np.int64)
    q = np.empty(r)
    f = 0
    for o in range(n):
        s = owner[o]
        lo = local_of[o]
        for k in range(m):
            if lo >= 0:
                w = amp[k, o]
                for i in range(r):
                    cand[k, f, i] = sel[k, s, i] + bump[lo, i] * w
            else:
                for i in range(r):
                    cand[k, f, i] = sel[k, s, i] + delta[k, o, i]
        value = _turn_row(cand, f, lengths, f, q) * _DEGREES
        bound = bends[s]
        if not math.isnan(bound) and bound < limit:
            bound = limit
        if not value <= bound:
            continue
        turn[f] = value
        rows[f] = o
        f += 1
    out_c = np.empty((m, f, r))
    out_len = np.empty((f, r - 1))
    out_turn = np.empty(f)
    out_rows = np.empty(f, dtype=np.int64)
    for j in range(f):
        for k in range(m):
            for i in range(r):
                out_c[k, j, i] = cand[k, j, i]
        for i in range(r - 1):
            out_len[j, i] = lengths[j, i]
        out_turn[j] = turn[j]
        out_rows[j] = rows[j]
    return out_c, out_len, out_turn, out_rows


@_njit
def refine_select(  # type: ignore[no-untyped-def]
    sel, fit, bends, sizes, moved, owner, n_off, order, f_c, rows, cand, turn, up, down, lo, hi
):
    """The selection step of one refinement round (``learner.eda._refine``), in place on the
    paths ``sel`` (m, M, R) and their ``fit``, ``bends``, step ``sizes`` and ``moved`` flags.

    ``owner``, ``n_off``, ``order``: :func:`refine_allocate`'s; ``f_c`` (n,): each offspring's
    fitness (−inf if not scored); ``rows``, ``cand``, ``turn``: :func:`refine_offspring`'s
    (offspring ``rows[j]`` is ``cand[:, j]``); ``up``/``down`` (M,): the step-size factor per
    rank after a success/failure; [lo, hi]: the step-size range.
    """
    m = sel.shape[0]
    r = sel.shape[2]
    count = fit.shape[0]
    n = owner.shape[0]
    row_of = np.full(n, -1, dtype=np.int64)
    for j in range(rows.shape[0]):
        row_of[rows[j]] = j
    # (1+λ) per path: its fittest offspring (the first of equals) replaces it if fitter.
    improved = np.zeros(count, dtype=np.bool_)
    taken = np.zeros(n, dtype=np.bool_)
    start = 0
    for s in range(count):
        k_n = n_off[s]
        if k_n > 0:
            best = start
            for o in range(start + 1, start + k_n):
                if _before(-f_c[o], -f_c[best]):
                    best = o
            if f_c[best] > fit[s]:
                improved[s] = True
                taken[best] = True
                j = row_of[best]
                for k in range(m):
                    for i in range(r):
                        sel[k, s, i] = cand[k, j, i]
                fit[s] = f_c[best]
                bends[s] = turn[j]
                moved[s] = True
        start += k_n
    for p in range(count):
        i = order[p]
        v = sizes[i] * (up[p] if improved[i] else down[p])
        if v < lo:
            v = lo
        if v > hi:
            v = hi
        sizes[i] = v
    # (M + λ): the other feasible offspring replace the least fit paths they beat.
    n_rest = 0
    rest = np.empty(n, dtype=np.int64)
    for o in range(n):
        if math.isfinite(f_c[o]) and not taken[o]:
            rest[n_rest] = o
            n_rest += 1
    if n_rest == 0:
        return
    neg = np.empty(n_rest)
    for q in range(n_rest):
        neg[q] = -f_c[rest[q]]
    ranked = _stable_argsort(neg)
    n_ri = min(n_rest, count)
    worst = _stable_argsort(fit)
    n_rep = 0
    for q in range(n_ri):
        if f_c[rest[ranked[q]]] > fit[worst[q]]:
            n_rep += 1
    inherited = np.empty(n_rep)
    for q in range(n_rep):
        inherited[q] = sizes[owner[rest[ranked[q]]]]
    for q in range(n_rep):
        src = rest[ranked[q]]
        dst = worst[q]
        j = row_of[src]
        for k in range(m):
            for i in range(r):
                sel[k, dst, i] = cand[k, j, i]
        fit[dst] = f_c[src]
        bends[dst] = turn[j]
        sizes[dst] = inherited[q]
        moved[dst] = True


# ------------------------------------------------------------------ smoothing (learner.smoothing)


@_njit
def smooth_prepare(c, t, lengths):  # type: ignore[no-untyped-def]
    """The numpy part of ``learner.smoothing.smooth_coords`` before its sine transform, for paths
    (m, B, K), K ≥ 3, ``t`` = linspace(0, 1, K)[1:-1] and the smoothing lengths (B,): (the
    interior's deviation from the start→goal chord (m, B, K − 2), the exponents of the Gaussian
    gain −0.5·(length·π·j/total)² (B, K − 2), whose ``np.exp`` stays numpy's)."""
    m = c.shape[0]
    b_n = c.shape[1]
    k_n = c.shape[2]
    n = k_n - 2
    dev = np.empty((m, b_n, n))
    expo = np.empty((b_n, n))
    scratch = np.empty(k_n - 1)
    for b in range(b_n):
        _segment_lengths(c, b, scratch)
        total = _pairwise_sum(scratch, 0, k_n - 1)
        safe = total if total > 0 else 1.0
        lp = lengths[b] * np.pi
        row = expo[b]
        for j in range(n):
            v = lp * float(j + 1) / safe
            row[j] = -0.5 * (v * v)
        for k in range(m):
            src = c[k, b]
            start = src[0]
            span = src[k_n - 1] - start
            dst = dev[k, b]
            for j in range(n):
                dst[j] = src[j + 1] - (start + span * t[j])
    return dev, expo


@_njit
def smooth_finish(c, t, smoothed):  # type: ignore[no-untyped-def]
    """The end of ``learner.smoothing.smooth_coords``: the paths c (m, B, K) with their interior
    replaced by the start→goal chord plus ``smoothed`` (m, B, K − 2), the inverse transform."""
    m = c.shape[0]
    b_n = c.shape[1]
    k_n = c.shape[2]
    out = np.empty((m, b_n, k_n))
    for k in range(m):
        for b in range(b_n):
            src = c[k, b]
            dst = out[k, b]
            sm = smoothed[k, b]
            start = src[0]
            span = src[k_n - 1] - start
            dst[0] = start
            dst[k_n - 1] = src[k_n - 1]
            for j in range(k_n - 2):
                dst[j + 1] = (start + span * t[j]) + sm[j]
    return out


@_njit
def points_first(c):  # type: ignore[no-untyped-def]
    """Polylines (m, B, R) as (B, R, m), contiguous (``np.ascontiguousarray(c.transpose(1, 2,
    0))``)."""
    m = c.shape[0]
    b_n = c.shape[1]
    r = c.shape[2]
    out = np.empty((b_n, r, m))
    for b in range(b_n):
        for k in range(m):
            src = c[k, b]
            for i in range(r):
                out[b, i, k] = src[i]
    return out


if __name__ == "__main__":  # pragma: no cover - ``python -m learner.compiled``: fill the cache
    seconds = warm()
    what = "compiled or loaded" if _AVAILABLE else "not used (numba not available)"
    sys.stderr.write(f"learner kernels {what} in {seconds:.1f} s\n")
