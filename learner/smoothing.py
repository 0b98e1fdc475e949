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
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import fft

from learner.area import DistributionArea
from learner.arena import Arena
from learner.demos import resample_batch

__all__ = ["max_turn_deg", "pad_paths", "self_intersects", "smooth_batch", "smooth_paths"]


def pad_paths(paths: Sequence[np.ndarray]) -> np.ndarray:
    """Stack variable-length polylines into (B, R, m), repeating each path's last point."""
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
    b, k, _ = paths.shape
    if k < 3:
        return paths.copy()
    seg = np.sqrt((np.diff(paths, axis=1) ** 2).sum(axis=2)).sum(axis=1)  # (B,) total length
    t = np.linspace(0.0, 1.0, k)[None, :, None]
    chord = paths[:, :1] + (paths[:, -1:] - paths[:, :1]) * t
    dev = np.ascontiguousarray((paths[:, 1:-1] - chord[:, 1:-1]).transpose(0, 2, 1))  # (B, m, K-2)
    coef = fft.dst(dev, type=1, axis=2)
    freq = np.arange(1, k - 1)[None, :]  # DST-I mode j is sin(pi j i / (K-1))
    lengths = np.broadcast_to(np.asarray(length, dtype=float), (b,))[:, None]
    safe = np.where(seg > 0, seg, 1.0)[:, None]
    gain = np.exp(-0.5 * (lengths * np.pi * freq / safe) ** 2)
    smooth = fft.idst(coef * gain[:, None, :], type=1, axis=2).transpose(0, 2, 1)
    out = paths.copy()
    out[:, 1:-1] = chord[:, 1:-1] + smooth
    return out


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
    paths: Sequence[np.ndarray],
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
    """Smooth node paths; return (paths (B, points, m), valid (B,)) — every valid path is free."""
    raw = pad_paths(paths)
    lengths = np.sqrt((np.diff(raw, axis=1) ** 2).sum(axis=2)).sum(axis=1)
    dense_n = int(min(max(points, np.ceil(lengths.max() / (0.5 * step)) + 1), 20 * points))
    dense_n = fft.next_fast_len(dense_n - 1, real=True) + 1  # DST-I of K points is an FFT of 2(K-1)
    dense = resample_batch(raw, dense_n)
    if shortcut_rounds and rng is not None:
        dense = shortcut_batch(
            dense,
            arena,
            rng,
            rounds=shortcut_rounds,
            window=shortcut_window,
            margin=margin,
            area=area,
        )
        dense = resample_batch(dense, dense_n)
    result = dense.copy()
    pending = np.ones(len(paths), dtype=bool)
    if length > 0:
        ell = np.full(len(paths), float(length))
        for _ in range(retries + 1):
            idx = np.flatnonzero(pending)
            if idx.size == 0:
                break
            cand = smooth_batch(dense[idx], ell[idx])
            free = arena.paths_free(cand) if arena.has_obstacles else arena.in_bounds(cand).all(1)
            result[idx[free]] = cand[free]
            pending[idx[free]] = False
            ell[idx] *= 0.5
    # Paths still pending keep their dense resampling; check it and the final resampling.
    out = resample_batch(result, points)
    valid = arena.paths_free(out)
    bad = np.flatnonzero(~valid)
    if bad.size:
        fallback = resample_batch(dense[bad], points)
        ok = arena.paths_free(fallback)
        out[bad[ok]] = fallback[ok]
        valid[bad[ok]] = True
    return out, valid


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
    """True if two non-adjacent segments of a 2-D polyline cross or touch (vectorised, O(n²))."""
    p = np.asarray(path, dtype=float)[:, :2]
    a, b = p[:-1], p[1:]
    n = len(a)
    if n < 3:
        return False
    r = b - a
    ax, ay = a[:, 0][:, None], a[:, 1][:, None]
    rx, ry = r[:, 0][:, None], r[:, 1][:, None]
    cx, cy = a[:, 0][None], a[:, 1][None]
    sx, sy = r[:, 0][None], r[:, 1][None]
    denom = rx * sy - ry * sx
    qx, qy = cx - ax, cy - ay
    par = denom == 0
    sd = np.where(par, 1.0, denom)
    t = (qx * sy - qy * sx) / sd
    u = (qx * ry - qy * rx) / sd
    cross = ~par & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    i, j = np.triu_indices(n, k=2)
    return bool(cross[i, j].any())
