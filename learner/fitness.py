"""The paper's fitness (eq. 1, 2): mean weighted distance after arc-length resampling, then exp(−·).

Distance = (1/N) Σᵢ sqrt((dᵢ − gᵢ) W (dᵢ − gᵢ)ᵀ) with W diagonal (default the identity), both paths
resampled to N points (default 100) equally spaced by arc length; Fitness = exp(−Distance). With
several demonstrations the fitness is the mean of the per-demonstration fitness values (and the
distance the mean of the distances). Reference (sine, W = I, N = 100): the straight start→goal line
scores 0.550, a·sin x scores 0.750 (a = 0.5), 0.868 (0.75), 0.946 (0.9), the demo itself 1.0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from learner import compiled
from learner.demos import Demonstration, path_length, resample_arc_length

__all__ = ["DemoSet", "fitness", "normalised_distance", "path_distance"]

DemoLike = Demonstration | np.ndarray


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
    return np.ascontiguousarray(w)


class DemoSet:
    """Several demonstrations resampled once, for the batch evaluation of a population."""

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
        self.evaluations = 0
        """Paths scored so far (every call of :meth:`evaluate` counts its batch)."""

    def distances(self, paths: np.ndarray) -> np.ndarray:
        """Per-demo distances (B, K) of paths (B, R, m)."""
        p = np.ascontiguousarray(paths, dtype=float)
        self.evaluations += p.shape[0]
        return np.asarray(compiled.distances(p, self.resampled, self.weights))

    def evaluate(self, paths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(fitness (B,), distance (B,)) of paths (B, R, m), both means over the demos."""
        d = self.distances(paths)
        return np.exp(-d).mean(axis=1), d.mean(axis=1)


def path_distance(
    path: np.ndarray,
    demo: DemoLike,
    weights: Sequence[float] | np.ndarray | None = None,
    points: int = 100,
) -> float:
    """Eq. 1: mean weighted distance of path and demo, both resampled by arc length."""
    return float(DemoSet([demo], weights, points).distances(np.asarray(path)[None])[0, 0])


def fitness(
    path: np.ndarray,
    demo: DemoLike | Sequence[DemoLike],
    weights: Sequence[float] | np.ndarray | None = None,
    points: int = 100,
) -> float:
    """Eq. 2: exp(−Distance); with a list of demonstrations, the mean fitness over them."""
    demos: Sequence[DemoLike] = demo if isinstance(demo, (list, tuple)) else [demo]  # type: ignore[list-item]
    return float(DemoSet(demos, weights, points).evaluate(np.asarray(path)[None])[0][0])


def normalised_distance(
    path: np.ndarray,
    demo: DemoLike,
    weights: Sequence[float] | np.ndarray | None = None,
    points: int = 100,
) -> float:
    """Eq. 1's distance divided by the demonstration's arc length (a scale-free figure)."""
    return path_distance(path, demo, weights, points) / path_length(_points(demo))
