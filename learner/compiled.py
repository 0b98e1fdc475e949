"""The learner's inner loops, written once in plain numba-compatible Python.

PRRT-Connect (:func:`plan`, paper Figs. 2–4), the exact geometry (distance from a segment to the
obstacles), arc-length resampling, the fitness distances (eq. 1) and the smoothness measures. numba
compiles them on first use and caches the machine code next to this file (``cache=True``);
``python -m learner.compiled`` fills the cache (``./dev`` runs it before the tests).

The same code runs uncompiled with numba's own switch ``NUMBA_DISABLE_JIT=1`` or with
``EPUCK_HIL_NO_JIT=1`` (slow: for debugging). The planner draws from numba's random generator,
seeded per call, so the same seed gives the same paths on one machine (compiled and uncompiled
runs use different generators and differ from each other).

Geometry (``Arena.compiled_geometry()``): (bounds (m, 2), circle centres (C, m), radii (C,), box
corners (B, m) twice, polygon edges (E, 4), the polygon of each edge (E,), number of polygons).
Obstacles are closed sets: a segment at distance 0 touches one.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np

__all__ = [
    "bends",
    "crossings",
    "distances",
    "joint_bends",
    "path_clearance",
    "paths_clear",
    "plan",
    "point_distances",
    "resample",
    "segment_free",
    "turns",
    "warm",
]

_F = TypeVar("_F", bound=Callable[..., Any])
_JIT = os.environ.get("EPUCK_HIL_NO_JIT", "") in ("", "0")


def _njit(f: _F) -> _F:
    """Compile ``f`` with numba (cached on disk), unless ``EPUCK_HIL_NO_JIT`` is set."""
    return cast(_F, numba.njit(cache=True, nogil=True)(f)) if _JIT else f


def _inline(f: _F) -> _F:
    """:func:`_njit`, inlined into its callers (no call overhead in the inner loops)."""
    return cast(_F, numba.njit(cache=True, nogil=True, inline="always")(f)) if _JIT else f


# ------------------------------------------------------------------ geometry


@_inline
def _point_segment_d2(p, a, b):  # type: ignore[no-untyped-def]
    """Squared distance from point p to segment a–b (m-D)."""
    dd = 0.0
    t = 0.0
    for k in range(p.shape[0]):
        d = b[k] - a[k]
        dd += d * d
        t += (p[k] - a[k]) * d
    t = min(max(t / dd, 0.0), 1.0) if dd > 0 else 0.0
    out = 0.0
    for k in range(p.shape[0]):
        e = p[k] - (a[k] + t * (b[k] - a[k]))
        out += e * e
    return out


@_inline
def _point_segment_d2_xy(px, py, ax, ay, bx, by):  # type: ignore[no-untyped-def]
    """Squared distance from (px, py) to segment a–b in the plane."""
    dx = bx - ax
    dy = by - ay
    dd = dx * dx + dy * dy
    t = min(max(((px - ax) * dx + (py - ay) * dy) / dd, 0.0), 1.0) if dd > 0 else 0.0
    ex = px - (ax + t * dx)
    ey = py - (ay + t * dy)
    return ex * ex + ey * ey


@_inline
def _segments_d2(ax, ay, bx, by, cx, cy, dx, dy):  # type: ignore[no-untyped-def]
    """Squared distance between segments a–b and c–d in the plane (0 if they cross or touch)."""
    rx = bx - ax
    ry = by - ay
    sx = dx - cx
    sy = dy - cy
    den = rx * sy - ry * sx
    if den != 0:
        qx = cx - ax
        qy = cy - ay
        t = (qx * sy - qy * sx) / den
        u = (qx * ry - qy * rx) / den
        if 0 <= t <= 1 and 0 <= u <= 1:
            return 0.0
    return min(
        _point_segment_d2_xy(ax, ay, cx, cy, dx, dy),
        _point_segment_d2_xy(bx, by, cx, cy, dx, dy),
        _point_segment_d2_xy(cx, cy, ax, ay, bx, by),
        _point_segment_d2_xy(dx, dy, ax, ay, bx, by),
    )


@_inline
def _in_polygon(px, py, edges, owner, k):  # type: ignore[no-untyped-def]
    """Point inside polygon k (even-odd rule: a self-intersecting polygon works too)."""
    inside = False
    for e in range(edges.shape[0]):
        if owner[e] != k:
            continue
        x0, y0, x1, y1 = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
        if (y0 > py) != (y1 > py) and px < x0 + (py - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


@_njit
def _box_d2(a, b, lo, hi):  # type: ignore[no-untyped-def]
    """Squared distance from segment a–b to the box [lo, hi]: the distance along the segment is
    convex, so a golden-section search finds its minimum."""
    g = 0.5 * (math.sqrt(5.0) - 1.0)
    t0 = 0.0
    t1 = 1.0
    best = np.inf
    for _ in range(60):
        for t in (t1 - g * (t1 - t0), t0 + g * (t1 - t0), t0, t1):
            d2 = 0.0
            for k in range(a.shape[0]):
                x = a[k] + t * (b[k] - a[k])
                e = max(lo[k] - x, 0.0, x - hi[k])
                d2 += e * e
            best = min(best, d2)
        if best == 0.0:
            return 0.0
        x1 = t1 - g * (t1 - t0)
        x2 = t0 + g * (t1 - t0)
        f1 = 0.0
        f2 = 0.0
        for k in range(a.shape[0]):
            p1 = a[k] + x1 * (b[k] - a[k])
            p2 = a[k] + x2 * (b[k] - a[k])
            e1 = max(lo[k] - p1, 0.0, p1 - hi[k])
            e2 = max(lo[k] - p2, 0.0, p2 - hi[k])
            f1 += e1 * e1
            f2 += e2 * e2
        if f1 <= f2:
            t1 = x2
        else:
            t0 = x1
        if t1 - t0 < 1e-12:
            break
    return best


@_inline
def segment_distance(a, b, geometry, stop):  # type: ignore[no-untyped-def]
    """Smallest distance from segment a–b to the obstacles (0 if it touches one, inf if there
    are none); returns as soon as a distance ≤ ``stop`` is found."""
    _, centers, radii, box_lo, box_hi, edges, owner, n_poly = geometry
    best = np.inf
    for c in range(radii.shape[0]):
        d = max(math.sqrt(_point_segment_d2(centers[c], a, b)) - radii[c], 0.0)
        best = min(best, d)
        if best <= stop:
            return best
    for j in range(box_lo.shape[0]):
        best = min(best, math.sqrt(_box_d2(a, b, box_lo[j], box_hi[j])))
        if best <= stop:
            return best
    for k in range(n_poly):
        if _in_polygon(a[0], a[1], edges, owner, k) or _in_polygon(b[0], b[1], edges, owner, k):
            return 0.0
    best2 = best * best
    for e in range(edges.shape[0]):
        d2 = _segments_d2(
            a[0], a[1], b[0], b[1], edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
        )
        if d2 < best2:
            best2 = d2
            if math.sqrt(best2) <= stop:
                return math.sqrt(best2)
    return math.sqrt(best2)


@_inline
def _in_bounds(p, bounds):  # type: ignore[no-untyped-def]
    """Point p inside the closed bounds (m, 2)."""
    for k in range(p.shape[0]):  # noqa: SIM110 - numba compiles loops, not generators
        if not (bounds[k, 0] <= p[k] <= bounds[k, 1]):
            return False
    return True


@_njit
def segment_free(a, b, geometry, margin):  # type: ignore[no-untyped-def]
    """Segment a–b inside the bounds and farther than ``margin`` from every obstacle."""
    bounds = geometry[0]
    if not (_in_bounds(a, bounds) and _in_bounds(b, bounds)):
        return False
    return segment_distance(a, b, geometry, margin) > margin


@_njit
def paths_clear(paths, geometry, margin):  # type: ignore[no-untyped-def]
    """Per polyline of ``paths`` (B, R, m): every segment free with ``margin`` (bool (B,))."""
    bounds = geometry[0]
    obstacles = geometry[2].shape[0] + geometry[3].shape[0] + geometry[7] > 0
    out = np.empty(paths.shape[0], dtype=np.bool_)
    for b in range(paths.shape[0]):
        ok = True
        for i in range(paths.shape[1]):  # bounds are convex: the points decide
            if not _in_bounds(paths[b, i], bounds):
                ok = False
                break
        i = 0
        while ok and obstacles and i < paths.shape[1] - 1:
            ok = segment_distance(paths[b, i], paths[b, i + 1], geometry, margin) > margin
            i += 1
        out[b] = ok
    return out


@_njit
def point_distances(points, geometry):  # type: ignore[no-untyped-def]
    """Distance of each point of ``points`` (N, m) to the nearest obstacle (N,)."""
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        out[i] = segment_distance(points[i], points[i], geometry, -1.0)
    return out


@_njit
def path_clearance(path, geometry):  # type: ignore[no-untyped-def]
    """Smallest distance from the polyline ``path`` (R, m) to the obstacles (inf if none)."""
    best = np.inf
    for i in range(path.shape[0] - 1):
        best = min(best, segment_distance(path[i], path[i + 1], geometry, -1.0))
    return best


# ------------------------------------------------------------------ PRRT-Connect


@_inline
def _nearest(nodes, n, q):  # type: ignore[no-untyped-def]
    """(index, squared distance) of the node of ``nodes[:n]`` nearest to q (first of equals)."""
    best = 0
    best_d2 = np.inf
    for j in range(n):
        d2 = 0.0
        for k in range(q.shape[0]):
            d = nodes[j, k] - q[k]
            d2 += d * d
        if d2 < best_d2:
            best_d2 = d2
            best = j
    return best, best_d2


@_njit
def _guide_progress(guide, at, q, window, forward):  # type: ignore[no-untyped-def]
    """The guide point nearest to q among the next ``4·window`` from ``at`` (in the tree's
    direction); the tree's progress along the guide never goes back."""
    n = guide.shape[0]
    lo = at if forward else max(at - 4 * window, 0)
    hi = min(at + 4 * window, n - 1) if forward else at
    best, _ = _nearest(guide[lo : hi + 1], hi - lo + 1, q)
    return lo + best


@_njit
def plan(  # type: ignore[no-untyped-def]
    start,
    goal,
    count,
    seed,
    step,
    max_iterations,
    std_rule,
    sigma_nearest,
    other_tree,
    thresholds,
    origin,
    inv_cell,
    strides,
    use_area,
    bias,
    guides,
    guide_from,
    guide_to,
    bias_sigma,
    bias_window,
    geometry,
    margin,
):
    """Run ``count`` PRRT-Connect planners from ``start`` to ``goal``, one after another.

    Each planner grows Γ₀ from the start and Γ₁ from the goal, alternately (Swap after every
    iteration). Rand_Config: q_rand ~ N(root(Γb), Σ²I), Σ the distance from Γa to root(Γb) (its
    nearest node if ``sigma_nearest``, else its root), used as the standard deviation
    (``std_rule``) or the variance; with probability ``bias``, a point of a random guide
    (``guides`` (G, R, m)) a few points ahead of the tree's progress along it, plus
    N(0, bias_sigma²). Extend: one ``step`` from the node of Γa nearest to q_rand (or, with
    ``other_tree``, nearest to Γb); inside the distribution area (``thresholds`` per grid cell,
    accepted iff U(0, 1) > threshold: −1 inside, P_m/Acceptance in the ring around it) it is
    accepted, and whatever the area says it must be in bounds and ``margin`` clear of the
    obstacles. Reach: the new node within one step of Γb's nearest node, the segment free.

    Returns (points (P, m) of every connected path one after the other, lengths (count,), 0 for
    a planner that did not connect within ``max_iterations``).
    """
    np.random.seed(seed)
    m = start.shape[0]
    cap = max_iterations + 1
    nodes = np.empty((2, cap, m))
    parent = np.empty((2, cap), dtype=np.int64)
    size = np.zeros(2, dtype=np.int64)
    sig2 = np.empty(2)
    progress = np.empty(2, dtype=np.int64)
    pair = np.zeros(2, dtype=np.int64)
    roots = np.empty((2, m))
    roots[0] = start
    roots[1] = goal
    q_rand = np.empty(m)
    q_new = np.empty(m)
    bounds = geometry[0]
    n_thr = thresholds.shape[0]
    n_guides = guides.shape[0]
    reach2 = (step * (1.0 + 1e-9)) ** 2
    root2 = 0.0
    for k in range(m):
        root2 += (goal[k] - start[k]) ** 2
    lengths = np.zeros(count, dtype=np.int64)
    out = np.empty((64, m))
    used = 0
    for r in range(count):
        for s in range(2):
            nodes[s, 0] = roots[s]
            parent[s, 0] = -1
            size[s] = 1
            sig2[s] = root2
        progress[0] = guide_from
        progress[1] = guide_to
        pair[0] = 0
        pair[1] = 0
        pair_d2 = root2
        joint_a = -1
        joint_b = -1
        a = 0
        for _ in range(max_iterations):
            o = 1 - a
            if n_guides > 0 and np.random.random() < bias:
                g = np.random.randint(0, n_guides)
                ahead = np.random.randint(1, bias_window + 1)
                at = min(max(progress[a] + (ahead if a == 0 else -ahead), 0), guides.shape[1] - 1)
                for k in range(m):
                    q_rand[k] = guides[g, at, k] + bias_sigma * np.random.standard_normal()
            else:
                sd = math.sqrt(sig2[a]) if std_rule else math.sqrt(math.sqrt(sig2[a]))
                for k in range(m):
                    q_rand[k] = roots[o, k] + sd * np.random.standard_normal()
            uniform = np.random.random()
            if other_tree:
                near = pair[a]
            else:
                near, _ = _nearest(nodes[a], size[a], q_rand)
            dist2 = 0.0
            for k in range(m):
                dist2 += (q_rand[k] - nodes[a, near, k]) ** 2
            dist = math.sqrt(dist2)
            ok = dist > 1e-12
            scale = step / max(dist, step)
            for k in range(m):
                q_new[k] = nodes[a, near, k] + (q_rand[k] - nodes[a, near, k]) * scale
            ok = ok and _in_bounds(q_new, bounds)
            if ok and use_area:
                cell = 0
                for k in range(m):
                    cell += int((q_new[k] - origin[k]) * inv_cell) * strides[k]
                ok = uniform > thresholds[min(max(cell, 0), n_thr - 1)]
            ok = ok and segment_distance(nodes[a, near], q_new, geometry, margin) > margin
            if ok:
                j = size[a]  # Connect
                nodes[a, j] = q_new
                parent[a, j] = near
                size[a] = j + 1
                if sigma_nearest:
                    d2o = 0.0
                    for k in range(m):
                        d2o += (q_new[k] - roots[o, k]) ** 2
                    sig2[a] = min(sig2[a], d2o)
                if n_guides > 0:
                    at = _guide_progress(guides[0], progress[a], q_new, bias_window, a == 0)
                    progress[a] = max(progress[a], at) if a == 0 else min(progress[a], at)
                jb, d2 = _nearest(nodes[o], size[o], q_new)  # Reach
                if other_tree and d2 < pair_d2:
                    pair_d2 = d2
                    pair[a] = j
                    pair[o] = jb
                if (
                    d2 <= reach2
                    and segment_distance(q_new, nodes[o, jb], geometry, margin) > margin
                ):
                    joint_a = j if a == 0 else jb
                    joint_b = jb if a == 0 else j
                    break
            a = o
        if joint_a < 0:
            continue
        n0 = 0
        j = joint_a
        while j >= 0:
            n0 += 1
            j = parent[0, j]
        n1 = 0
        j = joint_b
        while j >= 0:
            n1 += 1
            j = parent[1, j]
        while used + n0 + n1 > out.shape[0]:
            grown = np.empty((2 * out.shape[0], m))
            grown[:used] = out[:used]
            out = grown
        j = joint_a
        for i in range(n0 - 1, -1, -1):  # root(Γ₀) … joint
            out[used + i] = nodes[0, j]
            j = parent[0, j]
        j = joint_b
        for i in range(n1):  # … root(Γ₁)
            out[used + n0 + i] = nodes[1, j]
            j = parent[1, j]
        used += n0 + n1
        lengths[r] = n0 + n1
    return out[:used].copy(), lengths


# ------------------------------------------------------------------ resampling and fitness


@_njit
def _resample_one(path, n, out):  # type: ignore[no-untyped-def]
    """``path`` (R, m) resampled into ``out`` (n, m), equally spaced by arc length."""
    r = path.shape[0]
    m = path.shape[1]
    cum = np.empty(r)
    cum[0] = 0.0
    for i in range(1, r):
        d2 = 0.0
        for k in range(m):
            d2 += (path[i, k] - path[i - 1, k]) ** 2
        cum[i] = cum[i - 1] + math.sqrt(d2)
    total = cum[r - 1]
    i = 0
    for j in range(n):
        target = total * j / (n - 1)
        while i < r - 2 and cum[i + 1] < target:
            i += 1
        du = cum[i + 1] - cum[i]
        w = min(max((target - cum[i]) / du, 0.0), 1.0) if du > 0 else 0.0
        for k in range(m):
            out[j, k] = path[i, k] + (path[i + 1, k] - path[i, k]) * w
    out[0] = path[0]
    out[n - 1] = path[r - 1]


@_njit
def resample(paths, n):  # type: ignore[no-untyped-def]
    """Polylines (B, R, m), R ≥ 2, resampled to (B, n, m) points equally spaced by arc length
    (linear interpolation, endpoints exact)."""
    out = np.empty((paths.shape[0], n, paths.shape[2]))
    for b in range(paths.shape[0]):
        _resample_one(paths[b], n, out[b])
    return out


@_njit
def distances(paths, demos, weights):  # type: ignore[no-untyped-def]
    """Eq. 1: the mean weighted pointwise distance (B, K) of each polyline of ``paths``
    (B, R, m), resampled to n points by arc length, to each resampled demonstration (K, n, m)."""
    n = demos.shape[1]
    m = demos.shape[2]
    out = np.empty((paths.shape[0], demos.shape[0]))
    g = np.empty((n, m))
    for b in range(paths.shape[0]):
        _resample_one(paths[b], n, g)
        for q in range(demos.shape[0]):
            total = 0.0
            for j in range(n):
                d2 = 0.0
                for k in range(m):
                    d2 += weights[k] * (g[j, k] - demos[q, j, k]) ** 2
                total += math.sqrt(d2)
            out[b, q] = total / n
    return out


# ------------------------------------------------------------------ smoothness


@_njit
def turns(paths):  # type: ignore[no-untyped-def]
    """Largest heading change (degrees) between consecutive non-empty segments, per polyline of
    ``paths`` (B, R, m)."""
    m = paths.shape[2]
    out = np.zeros(paths.shape[0])
    prev = np.empty(m)
    cur = np.empty(m)
    for b in range(paths.shape[0]):
        have = False
        low = 1.0
        for i in range(paths.shape[1] - 1):
            n2 = 0.0
            for k in range(m):
                cur[k] = paths[b, i + 1, k] - paths[b, i, k]
                n2 += cur[k] ** 2
            if n2 == 0:
                continue
            norm = math.sqrt(n2)
            for k in range(m):
                cur[k] /= norm
            if have:
                dot = 0.0
                for k in range(m):
                    dot += prev[k] * cur[k]
                low = min(low, dot)
            prev[:] = cur
            have = True
        out[b] = math.degrees(math.acos(min(max(low, -1.0), 1.0)))
    return out


@_njit
def joint_bends(paths):  # type: ignore[no-untyped-def]
    """The turn (degrees) at every joint of each polyline (B, R, m) → (B, R − 2), rescaled to the
    path's mean segment length: the turn it would have on an equally spaced resampling, so
    bunched points cannot hide a corner."""
    m = paths.shape[2]
    r = paths.shape[1]
    out = np.zeros((paths.shape[0], max(r - 2, 0)))
    seg = np.empty(r - 1)
    for b in range(paths.shape[0]):
        total = 0.0
        for i in range(r - 1):
            d2 = 0.0
            for k in range(m):
                d2 += (paths[b, i + 1, k] - paths[b, i, k]) ** 2
            seg[i] = math.sqrt(d2)
            total += seg[i]
        mean = total / (r - 1)
        for i in range(r - 2):
            if seg[i] == 0 or seg[i + 1] == 0:
                continue
            dot = 0.0
            for k in range(m):
                dot += (paths[b, i + 1, k] - paths[b, i, k]) * (
                    paths[b, i + 2, k] - paths[b, i + 1, k]
                )
            angle = math.acos(min(max(dot / (seg[i] * seg[i + 1]), -1.0), 1.0))
            out[b, i] = math.degrees(angle * 2.0 * mean / (seg[i] + seg[i + 1]))
    return out


@_njit
def bends(paths):  # type: ignore[no-untyped-def]
    """Largest of :func:`joint_bends` per polyline (B,)."""
    joints = joint_bends(paths)
    out = np.zeros(paths.shape[0])
    for b in range(paths.shape[0]):
        for i in range(joints.shape[1]):
            out[b] = max(out[b], joints[b, i])
    return out


@_njit
def crossings(path):  # type: ignore[no-untyped-def]
    """How many pairs of non-adjacent segments of a 2-D polyline (R, ≥ 2) cross or touch."""
    count = 0
    r = path.shape[0]
    for i in range(r - 1):
        for j in range(i + 2, r - 1):
            if (
                i == 0
                and j == r - 2
                and path[0, 0] == path[r - 1, 0]
                and path[0, 1] == path[r - 1, 1]
            ):
                continue  # a closed loop's last segment meets its first at the start
            d2 = _segments_d2(
                path[i, 0],
                path[i, 1],
                path[i + 1, 0],
                path[i + 1, 1],
                path[j, 0],
                path[j, 1],
                path[j + 1, 0],
                path[j + 1, 1],
            )
            if d2 == 0.0:
                count += 1
    return count


def warm() -> float:
    """Compile every kernel (or load it from numba's cache) on a tiny problem with the argument
    types the learner uses; returns the seconds it took."""
    started = time.perf_counter()
    empty2 = np.zeros((0, 2))
    geometry = (
        np.array([[0.0, 2.0], [-1.0, 1.0]]),
        np.array([[1.0, 0.5]]),
        np.array([0.2]),
        np.array([[0.5, -0.8]]),
        np.array([[0.6, -0.7]]),
        np.array([[1.4, 0.0, 1.6, 0.0], [1.6, 0.0, 1.5, 0.2], [1.5, 0.2, 1.4, 0.0]]),
        np.zeros(3, dtype=np.int64),
        1,
    )
    start, goal = np.zeros(2), np.array([2.0, 0.0])
    thresholds = np.full(10, -1.0)
    points, lengths = plan(
        start,
        goal,
        2,
        0,
        0.1,
        500,
        True,
        True,
        False,
        thresholds,
        np.zeros(2),
        1.0,
        np.zeros(2, dtype=np.int64),
        False,
        0.0,
        np.zeros((0, 1, 2)),
        0,
        0,
        0.0,
        1,
        geometry,
        0.0,
    )
    path = np.stack((start, np.array([1.0, -0.5]), goal))[None]
    resampled = resample(path, 5)
    distances(path, resampled, np.ones(2))
    turns(resampled)
    bends(resampled)
    joint_bends(resampled)
    crossings(resampled[0])
    paths_clear(path, geometry, 0.01)
    path_clearance(path[0], geometry)
    point_distances(path[0], geometry)
    segment_free(start, goal, geometry, 0.0)
    del points, lengths, empty2
    return time.perf_counter() - started


def _compiled_now() -> int:
    """How many kernel specialisations numba compiled (rather than loaded from its cache)."""
    kernels: tuple[Any, ...] = (
        plan, resample, distances, turns, joint_bends, bends, crossings, paths_clear,
        path_clearance, point_distances, segment_free,
    )  # fmt: skip
    return sum(int(sum(k.stats.cache_misses.values())) for k in kernels)


if __name__ == "__main__":  # pragma: no cover - ``python -m learner.compiled``: fill the cache
    sys.stderr.write(
        "learner kernels: loading from numba's cache or compiling (under 1 s from the cache; "
        "~30-60 s to compile after an install or a change) ...\n"
    )
    sys.stderr.flush()
    seconds = warm()
    if not _JIT:
        what = "not compiled (EPUCK_HIL_NO_JIT is set)"
    else:
        what = "compiled" if _compiled_now() else "loaded from the cache"
    sys.stderr.write(f"learner kernels {what} in {seconds:.1f} s\n")
