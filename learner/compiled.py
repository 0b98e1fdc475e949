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

numba compiles on first use (~15 s) and caches the machine code next to this file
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

__all__ = ["available", "extract", "run_block"]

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
    """Compile the kernels, or load them from numba's cache, by scoring a path and planning a
    tiny problem; returns the seconds it took (~15 s to compile, well under 1 s from the cache)."""
    from learner.arena import Arena, Circle
    from learner.fitness import DemoSet
    from learner.prrt import plan_batch

    started = time.perf_counter()
    DemoSet([np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 0.0]])]).evaluate(np.zeros((1, 2, 2)))
    arena = Arena([[0.0, 2.0], [-1.0, 1.0]], [Circle(np.array([1.0, 0.5]), 0.2)])
    plan_batch(
        arena,
        np.zeros(2),
        np.array([2.0, 0.0]),
        2,
        np.random.default_rng(0),
        backend="jit" if _AVAILABLE else "numpy",
    )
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
    range (at a multiple of 8) recursively; this walks the same tree with an explicit stack
    (numba's on-disk cache cannot hold a recursive function)."""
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
def _resample_row(c, b, seg, has_seg, t, cum, out, ob):  # type: ignore[no-untyped-def]
    """:func:`learner.fitness.resample_coords` of polyline b of c (m, B, R) into ``out[:, ob]``
    (m, ·, n), operation for operation (``cum``: scratch of R floats)."""
    m = c.shape[0]
    r = c.shape[2]
    n = t.shape[0]
    cum[0] = 0.0
    acc = 0.0
    for i in range(r - 1):
        if has_seg:
            s_i = seg[b, i]
        else:
            d = c[0, b, i + 1] - c[0, b, i]
            s2 = d * d
            for k in range(1, m):
                d = c[k, b, i + 1] - c[k, b, i]
                s2 += d * d
            s_i = math.sqrt(s2)
        acc += s_i
        cum[i + 1] = acc
    total = cum[r - 1]
    scale = total if total > 0 else 1.0
    for i in range(r):
        cum[i] = cum[i] / scale  # u, in [0, 1]
    # Target j lies on the segment after the last vertex i with ⌈u_i·(n − 1)⌉ ≤ j.
    v = 0
    for j in range(n):
        while v + 1 < r and math.ceil(cum[v + 1] * (n - 1)) <= j:
            v += 1
        last = min(v, r - 2)
        u0 = cum[last]
        du = cum[last + 1] - u0
        w = (t[j] - u0) / du if du > 0 else 0.0
        w = max(w, 0.0)
        w = min(w, 1.0)
        for k in range(m):
            p0 = c[k, b, last]
            out[k, ob, j] = p0 + (c[k, b, last + 1] - p0) * w
    for k in range(m):
        out[k, ob, 0] = c[k, b, 0]
        out[k, ob, n - 1] = c[k, b, r - 1]


@_njit
def resample(c, seg, has_seg, t):  # type: ignore[no-untyped-def]
    """:func:`learner.fitness.resample_coords`: polylines (m, B, R) → (m, B, n) equally spaced
    by arc length at ``t`` = linspace(0, 1, n), bit-identical (``seg``: see :func:`distances`)."""
    out = np.empty((c.shape[0], c.shape[1], t.shape[0]))
    cum = np.empty(c.shape[2])
    for b in range(c.shape[1]):
        _resample_row(c, b, seg, has_seg, t, cum, out, b)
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
    cum = np.empty(c.shape[2])
    g = np.empty((m, 1, n))
    row = np.empty(n)
    for b in range(b_n):
        _resample_row(c, b, seg, has_seg, t, cum, g, 0)
        for q in range(k_n):
            for j in range(n):
                diff = g[0, 0, j] - demo_c[0, q, j]
                term = diff * diff
                if weights[0] != 1.0:
                    term *= weights[0]
                for k in range(1, m):
                    diff = g[k, 0, j] - demo_c[k, q, j]
                    tk = diff * diff
                    if weights[k] != 1.0:
                        tk *= weights[k]
                    term = term + tk
                row[j] = math.sqrt(term)
            out[b, q] = _pairwise_sum(row, 0, n) / n
    return out


@_njit
def turn_lengths(c):  # type: ignore[no-untyped-def]
    """The numpy part of ``learner.eda._bends_lengths`` for polylines (m, B, R), R ≥ 3:
    (2·mean segment length·√max(q, 0) per path (B,), before ``np.degrees``; segment lengths
    (B, R − 1)), operation for operation."""
    m = c.shape[0]
    b_n = c.shape[1]
    r = c.shape[2]
    lengths = np.empty((b_n, r - 1))
    value = np.empty(b_n)
    for b in range(b_n):
        for i in range(r - 1):
            d = c[0, b, i + 1] - c[0, b, i]
            n2 = d * d
            for k in range(1, m):
                d = c[k, b, i + 1] - c[k, b, i]
                n2 += d * d
            lengths[b, i] = math.sqrt(n2)
        q_max = -np.inf
        for i in range(r - 2):
            dot = (c[0, b, i + 1] - c[0, b, i]) * (c[0, b, i + 2] - c[0, b, i + 1])
            for k in range(1, m):
                dot += (c[k, b, i + 1] - c[k, b, i]) * (c[k, b, i + 2] - c[k, b, i + 1])
            prod = lengths[b, i] * lengths[b, i + 1]
            mid = lengths[b, i] + lengths[b, i + 1]
            den = prod * mid * mid if prod > 0 else np.inf
            q = 2.0 * (prod - dot) / den
            if q > q_max or math.isnan(q):
                q_max = q
                if math.isnan(q):
                    break
        mean = _pairwise_sum(lengths[b], 0, r - 1) / (r - 1)
        if math.isnan(q_max):  # (np.max propagates NaN, and so does np.maximum)
            value[b] = np.nan
        else:
            value[b] = 2.0 * mean * math.sqrt(q_max if q_max > 0.0 else 0.0)
    return value, lengths


if __name__ == "__main__":  # pragma: no cover - ``python -m learner.compiled``: fill the cache
    seconds = warm()
    what = "compiled or loaded" if _AVAILABLE else "not used (numba not available)"
    sys.stderr.write(f"learner kernels {what} in {seconds:.1f} s\n")
