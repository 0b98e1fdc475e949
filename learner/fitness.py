"""The paper's fitness (eq. 1, 2): mean weighted distance after arc-length resampling, then exp(−·).

Distance = (1/N) Σᵢ sqrt((dᵢ − gᵢ) W (dᵢ − gᵢ)ᵀ) with W diagonal (default the identity), both paths
resampled to N points (default 100) equally spaced by arc length; Fitness = exp(−Distance). With
several demonstrations the fitness is the mean of the per-demonstration fitness values (and the
distance the mean of the distances). Reference (sine, W = I, N = 100): the straight start→goal line
scores 0.550, a·sin x scores 0.750 (a = 0.5), 0.868 (0.75), 0.946 (0.9), the demo itself 1.0.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from learner import accel
from learner.demos import Demonstration, path_length, resample_arc_length

__all__ = [
    "DemoSet",
    "batch_distance",
    "coords",
    "fitness",
    "normalised_distance",
    "path_distance",
    "resample_coords",
]

DemoLike = Demonstration | np.ndarray
_NO_SEG = np.zeros((0, 0))  # "no segment lengths given" for the compiled kernel


def _points(demo: DemoLike) -> np.ndarray:
    return demo.points if isinstance(demo, Demonstration) else np.asarray(demo, dtype=float)


def _weights(weights: Sequence[float] | np.ndarray | None, m: int) -> np.ndarray:
    if weights is None:
        return np.ones(m)
    w = np.asarray(weights, dtype=float)
    if w.ndim == 2:
        w = np.diag(w)
    if w.shape != (m,):
        raise ValueError(f"weights must have {m} entries (the diagonal of W), got shape {w.shape}")
    return w


def path_distance(
    path: np.ndarray,
    demo: DemoLike,
    weights: Sequence[float] | np.ndarray | None = None,
    points: int = 100,
) -> float:
    """Eq. 1: mean weighted distance of path and demo, both resampled by arc length."""
    g = resample_arc_length(np.asarray(path, dtype=float), points)
    d = resample_arc_length(_points(demo), points)
    w = _weights(weights, d.shape[1])
    return float(np.sqrt((((d - g) ** 2) * w).sum(axis=1)).mean())


def fitness(
    path: np.ndarray,
    demo: DemoLike | Sequence[DemoLike],
    weights: Sequence[float] | np.ndarray | None = None,
    points: int = 100,
) -> float:
    """Eq. 2: exp(−Distance); with a list of demonstrations, the mean fitness over them."""
    demos: Sequence[DemoLike] = demo if isinstance(demo, (list, tuple)) else [demo]  # type: ignore[list-item]
    return float(np.mean([np.exp(-path_distance(path, d, weights, points)) for d in demos]))


def normalised_distance(
    path: np.ndarray,
    demo: DemoLike,
    weights: Sequence[float] | np.ndarray | None = None,
    points: int = 100,
) -> float:
    """Eq. 1's distance divided by the demonstration's arc length (a scale-free figure)."""
    return path_distance(path, demo, weights, points) / path_length(_points(demo))


def coords(paths: np.ndarray) -> np.ndarray:
    """A batch of polylines (B, R, m) coordinate-first, (m, B, R), contiguous.

    The batch functions below work on this layout: with m = 2 as the innermost axis every numpy
    call would loop over pairs; coordinate-first, each call runs over whole rows.
    """
    return np.ascontiguousarray(np.asarray(paths, dtype=float).transpose(2, 0, 1))


@functools.lru_cache(maxsize=16)
def _unit_grid(n: int) -> np.ndarray:
    """``linspace(0, 1, n)``, read-only (cached: the same few sizes come back every call)."""
    t = np.linspace(0.0, 1.0, n)
    t.flags.writeable = False
    return t


def _kernel_paths(c: np.ndarray, seg: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, bool]:
    """(paths, segment lengths, whether they are given) as the compiled kernels take them."""
    given = seg is not None
    return (
        np.ascontiguousarray(c, dtype=float),
        np.ascontiguousarray(seg, dtype=float) if given else _NO_SEG,
        given,
    )


def resample_coords(c: np.ndarray, n: int, seg: np.ndarray | None = None) -> np.ndarray:
    """Resample polylines given coordinate-first (m, B, R) to (m, B, n) points equally spaced by arc
    length (linear interpolation, endpoints kept exactly); the batch twin of
    :func:`learner.demos.resample_arc_length`. ``seg``: their segment lengths (B, R − 1), if the
    caller has them already (they must be computed as here)."""
    m, b, r = c.shape
    jit = accel.kernels() if r >= 2 else None
    if jit is not None:
        return np.asarray(jit.resample(*_kernel_paths(c, seg), _unit_grid(n)))
    if seg is None:
        d = c[:, :, 1:] - c[:, :, :-1]  # (np.diff)
        seg = d[0] * d[0]
        for k in range(1, m):
            seg += d[k] * d[k]
        np.sqrt(seg, out=seg)  # (B, R−1)
    cum = np.empty((b, r))
    cum[:, 0] = 0.0
    np.cumsum(seg, axis=1, out=cum[:, 1:])
    total = cum[:, -1:]
    u = cum / np.where(total > 0, total, 1.0)  # (B, R) in [0, 1], non-decreasing, last exactly 1
    t = _unit_grid(n)
    # Target j lies on the segment after the last vertex with u ≤ t_j = j/(n−1): count, per row,
    # the vertices up to each target (a histogram of ⌈u·(n−1)⌉ and its running sum).
    rows = np.arange(b)[:, None]
    bins = np.ceil(u * (n - 1)).astype(np.int64)
    bins += n * rows
    last = np.bincount(bins.ravel(), minlength=b * n).reshape(b, n).cumsum(axis=1)
    last += r * rows - 1  # flat index of that vertex in the rows of (B·R)
    np.minimum(last, r * rows + (r - 2), out=last)  # the end lies on the last segment
    nxt = last + 1
    u_flat = u.reshape(-1)
    u0 = u_flat.take(last)
    du = u_flat.take(nxt) - u0
    w = np.zeros((b, n))
    np.divide(t - u0, du, out=w, where=du > 0)
    np.maximum(w, 0.0, out=w)  # (clip to [0, 1])
    np.minimum(w, 1.0, out=w)
    cf = c.reshape(m, -1)
    p0 = cf.take(last, axis=1)
    out = p0 + (cf.take(nxt, axis=1) - p0) * w
    out[:, :, 0] = c[:, :, 0]
    out[:, :, -1] = c[:, :, -1]
    return out


def _distances(g: np.ndarray, demo_c: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Eq. 1 for resampled paths (m, B, N) against resampled demos (m, K, N): (B, K)."""
    m = g.shape[0]
    acc = None
    for k in range(m):
        diff = g[k][:, None, :] - demo_c[k][None, :, :]  # (B, K, N)
        term = diff * diff
        if weights[k] != 1.0:
            term *= weights[k]
        acc = term if acc is None else acc + term
    assert acc is not None
    return np.sqrt(acc).mean(axis=2)


def batch_distance(
    paths: np.ndarray, demo_resampled: np.ndarray, weights: np.ndarray, points: int
) -> np.ndarray:
    """Distances (B, K) of paths (B, R, m) to K resampled demonstrations (K, points, m)."""
    g = resample_coords(coords(paths), points)
    return _distances(g, coords(demo_resampled), np.asarray(weights, dtype=float))


class DemoSet:
    """Several demonstrations resampled once, for fast batch evaluation of a population."""

    def __init__(
        self,
        demos: Sequence[DemoLike],
        weights: Sequence[float] | np.ndarray | None = None,
        points: int = 100,
    ) -> None:
        pts = [_points(d) for d in demos]
        self.points = points
        self.resampled = np.stack([resample_arc_length(p, points) for p in pts])
        self.weights = _weights(weights, self.resampled.shape[2])
        self.lengths = np.array([path_length(p) for p in pts])
        self._demo_c = coords(self.resampled)

    def distances(self, paths: np.ndarray) -> np.ndarray:
        """Per-demo distances (B, K)."""
        return self.distances_coords(coords(paths))

    def distances_coords(self, c: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        """Per-demo distances (B, K) of paths given coordinate-first (m, B, R); ``seg``: their
        segment lengths, if known (see :func:`resample_coords`)."""
        jit = accel.kernels()
        if jit is not None:
            # The same arithmetic compiled: one pass per path, no (B, N) temporaries.
            return np.asarray(
                jit.distances(
                    *_kernel_paths(c, seg), _unit_grid(self.points), self._demo_c, self.weights
                )
            )
        return _distances(resample_coords(c, self.points, seg), self._demo_c, self.weights)

    def evaluate(self, paths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(fitness (B,), distance (B,)) of paths (B, R, m), both means over the demos."""
        return self.evaluate_coords(coords(paths))

    def evaluate_coords(
        self, c: np.ndarray, seg: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate` of paths given coordinate-first, (m, B, R) (``seg``: see
        :meth:`distances_coords`)."""
        d = self.distances_coords(c, seg)
        return np.exp(-d).mean(axis=1), d.mean(axis=1)
