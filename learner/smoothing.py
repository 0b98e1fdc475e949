"""Smoothing of generated paths: endpoints exact, never outside free space; smoothness measures.

A PRRT-Connect path is a jagged chain of ``step``-long segments. :func:`smooth_paths` (vectorised
over the population):

1. resamples each path densely by arc length (spacing ≤ step/2, so a resampled chord cuts a
   corner of the planned chain by at most step/4, which the planner's clearance covers);
2. low-pass filters its deviation from the start→goal chord: a Gaussian of standard deviation
   ``length`` units of arc length, applied as a sine transform (DST-I), i.e. with odd reflection at
   both ends, so the start and the goal stay exactly where they are;
3. checks every segment against the arena (exact); a path that now touches an obstacle is smoothed
   again with half the length (three times at most), then falls back to its dense resampling, and is
   marked invalid if even that collides;
4. resamples the result to ``points`` points by arc length and checks it once more.

The output is a fixed-size batch (B, points, m) plus a validity mask: every valid path is free.
With the compiled kernels (:mod:`learner.accel`) the arithmetic around the transforms, the
collision checks of arenas without polygons and the transposes run compiled, bit for bit the same.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
from scipy import fft

from learner import accel
from learner.area import DistributionArea
from learner.arena import Arena
from learner.fitness import coords, resample_coords

__all__ = [
    "max_turn_deg",
    "pad_paths",
    "self_intersects",
    "smooth_batch",
    "smooth_coords",
    "smooth_paths",
]


def pad_paths(paths: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """Stack variable-length polylines into (B, R, m), repeating each path's last point.

    A batch that is already an array (B, R, m) is returned as it is.
    """
    if isinstance(paths, np.ndarray):
        return paths
    r = max(len(p) for p in paths)
    m = paths[0].shape[1]
    out = np.empty((len(paths), r, m))
    for i, p in enumerate(paths):
        out[i, : len(p)] = p
        out[i, len(p) :] = p[-1]
    return out


def smooth_batch(paths: np.ndarray, length: np.ndarray | float) -> np.ndarray:
    """Gaussian low-pass (std ``length`` of arc length, per path) of uniformly resampled paths.

    ``paths`` (B, K, m) must be equally spaced by arc length; endpoints are kept exactly.
    """
    if paths.shape[1] < 3:
        return paths.copy()
    return _points_first(smooth_coords(coords(paths), length))


def smooth_coords(c: np.ndarray, length: np.ndarray | float) -> np.ndarray:
    """:func:`smooth_batch` of paths given coordinate-first, (m, B, K) → (m, B, K)."""
    m, b, k = c.shape
    if k < 3:
        return c.copy()
    jit = accel.kernels()
    if jit is not None:
        # The same arithmetic compiled around the same transforms and np.exp.
        c = np.ascontiguousarray(c, dtype=float)
        lengths = np.array(np.broadcast_to(np.asarray(length, dtype=float), (b,)))  # (writable)
        t_in = _interior_grid(k)
        dev, exponent = jit.smooth_prepare(c, t_in, lengths)
        coef = fft.dst(dev, type=1, axis=2)
        coef *= np.exp(exponent, out=exponent)
        return jit.smooth_finish(c, t_in, np.ascontiguousarray(fft.idst(coef, type=1, axis=2)))
    d = c[:, :, 1:] - c[:, :, :-1]  # (np.diff)
    seg = d[0] * d[0]
    for j in range(1, m):
        seg += d[j] * d[j]
    total = np.sqrt(seg).sum(axis=1)  # (B,)
    t = np.linspace(0.0, 1.0, k)[1:-1]
    start, end = c[:, :, :1], c[:, :, -1:]
    chord = start + (end - start) * t  # (m, B, K−2), the interior of the start→goal chord
    coef = fft.dst(c[:, :, 1:-1] - chord, type=1, axis=2)
    freq = np.arange(1, k - 1)  # DST-I mode j is sin(pi j i / (K-1))
    lengths = np.broadcast_to(np.asarray(length, dtype=float), (b,))[:, None]
    safe = np.where(total > 0, total, 1.0)[:, None]
    gain = np.exp(-0.5 * (lengths * np.pi * freq / safe) ** 2)  # (B, K−2)
    coef *= gain
    out = c.copy()
    out[:, :, 1:-1] = chord + fft.idst(coef, type=1, axis=2)
    return out


@functools.lru_cache(maxsize=16)
def _interior_grid(k: int) -> np.ndarray:
    """``linspace(0, 1, k)[1:-1]``, contiguous and read-only (the chord's parameter)."""
    t = np.ascontiguousarray(np.linspace(0.0, 1.0, k)[1:-1])
    t.flags.writeable = False
    return t


def _points_first(c: np.ndarray) -> np.ndarray:
    """Polylines (m, B, R) as a contiguous batch (B, R, m)."""
    jit = accel.kernels()
    if jit is not None:
        return np.asarray(jit.points_first(np.ascontiguousarray(c, dtype=float)))
    return np.ascontiguousarray(c.transpose(1, 2, 0))


def shortcut_batch(
    paths: np.ndarray,
    arena: Arena,
    rng: np.random.Generator,
    *,
    rounds: int,
    window: float,
    margin: float = 0.0,
    area: DistributionArea | None = None,
) -> np.ndarray:
    """Random local shortcuts on uniformly resampled paths (B, K, m), all paths at once.

    Each round picks, per path, two points at most ``window`` units of arc length apart and replaces
    the points between them by the straight segment, if that segment is free (exact, with
    ``margin``) and, when an ``area`` is given, stays inside it (checked at half-cell spacing).
    """
    b, k, _ = paths.shape
    if rounds <= 0 or k < 3:
        return paths
    out = paths.copy()
    total = np.sqrt((np.diff(paths, axis=1) ** 2).sum(axis=2)).sum(axis=1)
    spacing = np.where(total > 0, total / (k - 1), 1.0)
    span_max = np.clip((window / spacing).astype(np.int64), 2, k - 1)
    rows = np.arange(b)
    idx = np.arange(k)[None, :]
    samples = None
    if area is not None:
        samples = int(np.ceil(window / (0.5 * area.grid.cell))) + 1
        ts = np.linspace(0.0, 1.0, samples)[None, :, None]
    for _ in range(rounds):
        span = 2 + (rng.random(b) * (span_max - 1)).astype(np.int64)
        i = (rng.random(b) * (k - span)).astype(np.int64)
        j = i + span
        a = out[rows, i]
        c = out[rows, j]
        ok = arena.segments_free(a, c, margin)
        if samples is not None and ok.any():
            assert area is not None  # samples exist only with an area
            line = a[:, None, :] + (c - a)[:, None, :] * ts
            ok &= area.contains(line).all(axis=1)
        if not ok.any():
            continue
        t = ((idx - i[:, None]) / span[:, None])[..., None]
        inside = ((idx > i[:, None]) & (idx < j[:, None]) & ok[:, None])[..., None]
        out = np.where(inside, a[:, None, :] + t * (c - a)[:, None, :], out)
    return out


def smooth_paths(
    paths: Sequence[np.ndarray] | np.ndarray,
    arena: Arena,
    *,
    length: float,
    points: int = 200,
    step: float = 0.1,
    retries: int = 3,
    rng: np.random.Generator | None = None,
    shortcut_rounds: int = 0,
    shortcut_window: float = 1.0,
    margin: float = 0.0,
    area: DistributionArea | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth node paths; return (paths (B, points, m), valid (B,)) — every valid path is free.

    ``paths``: a list of node paths, or a padded batch (B, R, m) as :func:`pad_paths` makes.
    """
    raw = pad_paths(paths)
    c = coords(raw)
    m = c.shape[0]
    d = c[:, :, 1:] - c[:, :, :-1]  # (np.diff)
    seg = d[0] * d[0]
    for j in range(1, m):
        seg += d[j] * d[j]
    np.sqrt(seg, out=seg)
    lengths = seg.sum(axis=1)
    dense_n = int(min(max(points, np.ceil(lengths.max() / (0.5 * step)) + 1), 20 * points))
    dense_n = fft.next_fast_len(dense_n - 1, real=True) + 1  # DST-I of K points is an FFT of 2(K-1)
    dense = resample_coords(c, dense_n, seg)
    if shortcut_rounds and rng is not None:
        short = shortcut_batch(
            _points_first(dense),
            arena,
            rng,
            rounds=shortcut_rounds,
            window=shortcut_window,
            margin=margin,
            area=area,
        )
        dense = resample_coords(coords(short), dense_n)
    result = dense  # (copied before it is written to)
    n_paths = c.shape[1]
    pending = np.ones(n_paths, dtype=bool)
    if length > 0:
        ell = np.full(n_paths, float(length))
        for _ in range(retries + 1):
            idx = np.flatnonzero(pending)
            if idx.size == 0:
                break
            sub = dense if idx.size == n_paths else dense[:, idx]
            cand = smooth_coords(sub, ell[idx])
            free = accel.paths_free_coords(arena, cand)
            if idx.size == n_paths and free.all():
                result = cand
            else:
                if result is dense:
                    result = dense.copy()
                result[:, idx[free]] = cand[:, free]
            pending[idx[free]] = False
            ell[idx] *= 0.5
    # Paths still pending keep their dense resampling; check it and the final resampling.
    out = resample_coords(result, points)
    valid = accel.paths_free_coords(arena, out)
    bad = np.flatnonzero(~valid)
    if bad.size:
        fallback = resample_coords(dense[:, bad], points)
        ok = accel.paths_free_coords(arena, fallback)
        out[:, bad[ok]] = fallback[:, ok]
        valid[bad[ok]] = True
    return _points_first(out), valid


def max_turn_deg(path: np.ndarray) -> float:
    """Largest heading change between consecutive segments of a polyline, in degrees."""
    d = np.diff(np.asarray(path, dtype=float), axis=0)
    n = np.linalg.norm(d, axis=1)
    d = d[n > 0] / n[n > 0, None]
    if len(d) < 2:
        return 0.0
    cos = np.clip((d[:-1] * d[1:]).sum(axis=1), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max())


def self_intersects(path: np.ndarray) -> bool:
    """True if two non-adjacent segments of a 2-D polyline cross or touch (vectorised).

    Only pairs whose bounding boxes overlap can meet: a sweep over the segments sorted by their
    smallest x finds those, then the exact crossing test runs on them alone.
    """
    p = np.asarray(path, dtype=float)[:, :2]
    a, b = p[:-1], p[1:]
    n = len(a)
    if n < 3:
        return False
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    order = np.argsort(lo[:, 0], kind="stable")
    xs = lo[order, 0]
    ends = np.searchsorted(xs, hi[order, 0], side="right")  # boxes overlapping in x come after
    pos = np.arange(n)
    counts = np.maximum(ends - pos - 1, 0)
    total = int(counts.sum())
    if total == 0:
        return False
    first = np.repeat(pos, counts)
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    i = order[first]
    j = order[first + 1 + offset]
    keep = (np.abs(i - j) >= 2) & (lo[i, 1] <= hi[j, 1]) & (lo[j, 1] <= hi[i, 1])
    i, j = i[keep], j[keep]
    if i.size == 0:
        return False
    r = b - a
    ax, ay = a[i, 0], a[i, 1]
    rx, ry = r[i, 0], r[i, 1]
    cx, cy = a[j, 0], a[j, 1]
    sx, sy = r[j, 0], r[j, 1]
    denom = rx * sy - ry * sx
    qx, qy = cx - ax, cy - ay
    par = denom == 0
    sd = np.where(par, 1.0, denom)
    t = (qx * sy - qy * sx) / sd
    u = (qx * ry - qy * rx) / sd
    cross = ~par & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return bool(cross.any())
