"""Smoothing of generated paths (endpoints exact, never closer to an obstacle than the margin)
and the smoothness measures of a returned path.

A PRRT-Connect path is a jagged chain of ``step``-long segments. :func:`smooth_paths`:

1. resamples each path densely by arc length (spacing ≤ step/2, so a resampled chord cuts a corner
   of the planned chain by at most step/4, which the planner's extra margin covers);
2. low-pass filters its deviation from the start→goal chord: a Gaussian of standard deviation
   ``length`` units of arc length, applied as a sine transform (DST-I, ``scipy.fft``), i.e. with
   odd reflection at both ends, so the start and the goal stay exactly where they are (a closed
   path's chord is a point: the same holds);
3. checks every segment against the arena with the margin (exact); a path that now comes too close
   is smoothed again with half the length (three times at most), then falls back to its dense
   resampling, and is marked invalid if even that is too close;
4. resamples the result to ``points`` points by arc length.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import fft

from learner import compiled
from learner.arena import Arena
from learner.demos import resample_batch

__all__ = ["max_turn_deg", "pad_paths", "self_crossings", "smooth_batch", "smooth_paths"]


def pad_paths(paths: Sequence[np.ndarray]) -> np.ndarray:
    """Stack variable-length polylines into (B, R, m), repeating each path's last point."""
    r = max(len(p) for p in paths)
    out = np.empty((len(paths), r, paths[0].shape[1]))
    for i, p in enumerate(paths):
        out[i, : len(p)] = p
        out[i, len(p) :] = p[-1]
    return out


def smooth_batch(paths: np.ndarray, length: np.ndarray | float) -> np.ndarray:
    """Gaussian low-pass (std ``length`` of arc length, per path) of paths (B, K, m) equally
    spaced by arc length; endpoints are kept exactly."""
    b, k, _ = paths.shape
    if k < 3:
        return paths.copy()
    seg = np.sqrt((np.diff(paths, axis=1) ** 2).sum(axis=2)).sum(axis=1)  # (B,)
    t = np.linspace(0.0, 1.0, k)[None, 1:-1, None]
    start, end = paths[:, :1], paths[:, -1:]
    chord = start + (end - start) * t  # (B, K−2, m)
    coef = fft.dst(paths[:, 1:-1] - chord, type=1, axis=1)
    freq = np.arange(1, k - 1)[None, :]  # DST-I mode j is sin(π j i / (K − 1))
    lengths = np.broadcast_to(np.asarray(length, dtype=float), (b,))[:, None]
    gain = np.exp(-0.5 * (lengths * np.pi * freq / np.where(seg > 0, seg, 1.0)[:, None]) ** 2)
    out = paths.copy()
    out[:, 1:-1] = chord + fft.idst(coef * gain[:, :, None], type=1, axis=1)
    return out


def smooth_paths(
    paths: Sequence[np.ndarray],
    arena: Arena,
    *,
    length: float,
    points: int = 200,
    step: float = 0.1,
    retries: int = 3,
    margin: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth node paths; return (paths (B, points, m), valid (B,)): every valid path is inside
    the bounds and farther than ``margin`` from every obstacle."""
    raw = pad_paths(paths)
    lengths = np.sqrt((np.diff(raw, axis=1) ** 2).sum(axis=2)).sum(axis=1)
    dense_n = int(min(max(points, np.ceil(lengths.max() / (0.5 * step)) + 1), 20 * points))
    dense_n = fft.next_fast_len(dense_n - 1, real=True) + 1  # DST-I of K points: FFT of 2(K − 1)
    dense = resample_batch(raw, dense_n)
    result = dense.copy()
    pending = np.ones(len(raw), dtype=bool)
    ell = np.full(len(raw), float(length))
    for _ in range(retries + 1 if length > 0 else 0):
        idx = np.flatnonzero(pending)
        if idx.size == 0:
            break
        cand = smooth_batch(dense[idx], ell[idx])
        free = arena.paths_free(cand, margin)
        result[idx[free]] = cand[free]
        pending[idx[free]] = False
        ell[idx] *= 0.5
    out = resample_batch(result, points)
    valid = arena.paths_free(out, margin)
    bad = np.flatnonzero(~valid)
    if bad.size:  # the dense resampling itself, once more
        fallback = resample_batch(dense[bad], points)
        ok = arena.paths_free(fallback, margin)
        out[bad[ok]] = fallback[ok]
        valid[bad[ok]] = True
    return out, valid


def max_turn_deg(path: np.ndarray) -> float:
    """Largest heading change between consecutive segments of a polyline, in degrees."""
    return float(compiled.turns(np.ascontiguousarray(path, dtype=float)[None])[0])


def self_crossings(path: np.ndarray) -> int:
    """How many pairs of non-adjacent segments of a 2-D polyline cross or touch."""
    return int(compiled.crossings(np.ascontiguousarray(np.asarray(path, dtype=float)[:, :2])))
