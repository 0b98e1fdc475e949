"""Compiled (numba) pieces of the distribution area: the 2-D distance transform and hole filling.

:func:`distance_to` is the exact Euclidean distance transform (Felzenszwalb & Huttenlocher's
two passes of lower envelopes of parabolas, in integer cell units): for every cell, the distance
to the nearest cell of a set. Exact means the squared distance is the true minimum over the set's
cells, an integer, and the distance its square root, so it equals
``scipy.ndimage.distance_transform_edt(~features)`` bit for bit (scipy's is exact too, and takes
the root of the same integer; the tests compare both). :func:`fill_holes` is
``scipy.ndimage.binary_fill_holes`` with its default (4-connected) structure: a flood fill of the
background from the border. Both run in a fraction of the scipy calls' time on the learner's
grids (no index arrays, no labelling), which is a good part of a generation.

:func:`kernels` gives this module when numba is usable (and ``EPUCK_HIL_NO_JIT`` unset), else
None, and :mod:`learner.area` then calls scipy; ``python -m learner.compiled`` compiles these
too (``cache=True``, like :mod:`learner.compiled`).
"""

from __future__ import annotations

import functools
import math
import time
from types import ModuleType

import numpy as np

from learner.compiled import _njit, available

__all__ = ["distance_to", "fill_holes", "kernels", "rasterise", "ring", "warm"]


@_njit
def _distance_to(features, cell):  # type: ignore[no-untyped-def]
    """Distance (× ``cell``) from each cell of a 2-D grid to the nearest True cell of ``features``:
    the root of the exact squared distance in cells; ``-1`` everywhere if there is none. Both
    passes run along rows (memory order): the first finds each cell's nearest feature in its
    column, the second the lower envelope of the parabolas (j − q)² + g[i, q]² along each row."""
    n0, n1 = features.shape
    big = np.int64(1) << np.int64(40)
    # Pass 1, along axis 0: distance to the nearest feature of the same column (big if none).
    g = np.empty((n0, n1), dtype=np.int64)
    last = np.full(n1, -1, dtype=np.int64)
    for i in range(n0):
        for j in range(n1):
            if features[i, j]:
                last[j] = i
            g[i, j] = i - last[j] if last[j] >= 0 else big
    last[:] = -1
    for i in range(n0 - 1, -1, -1):
        for j in range(n1):
            if features[i, j]:
                last[j] = i
            if last[j] >= 0 and last[j] - i < g[i, j]:
                g[i, j] = last[j] - i
    out = np.empty((n0, n1), dtype=np.float64)
    v = np.empty(n1, dtype=np.int64)
    z = np.empty(n1 + 1, dtype=np.float64)
    f = np.empty(n1, dtype=np.int64)
    for i in range(n0):
        # Pass 2, along axis 1: the lower envelope of the parabolas (j − q)² + g[i, q]².
        k = -1
        for q in range(n1):
            gq = g[i, q]
            if gq >= big:
                f[q] = big
                continue
            fq = gq * gq
            f[q] = fq
            s = 0.0
            while k >= 0:
                p = v[k]
                s = ((fq + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
                if s <= z[k]:
                    k -= 1
                else:
                    break
            if k < 0:
                k = 0
                v[0] = q
                z[0] = -np.inf
            else:
                k += 1
                v[k] = q
                z[k] = s
            z[k + 1] = np.inf
        if k < 0:  # no feature in the whole grid
            out[:, :] = -1.0
            return out
        k = 0
        for q in range(n1):
            while z[k + 1] < q:
                k += 1
            d = q - v[k]
            out[i, q] = math.sqrt(np.float64(d * d + f[v[k]])) * cell
    return out


@_njit
def _fill_holes(raw):  # type: ignore[no-untyped-def]
    """``raw`` with every background region that does not touch the border (4-connected) set.

    The grid is framed twice: an inner ring of background, which joins every background cell on
    the border, and an outer ring of wall, so the flood fill from one cell of the inner ring
    needs no bounds checks."""
    n0, n1 = raw.shape
    w = n1 + 4
    state = np.zeros((n0 + 4) * w, dtype=np.uint8)  # 0: background not reached yet
    for j in range(w):
        state[j] = 1
        state[(n0 + 3) * w + j] = 1
    for i in range(n0 + 4):
        state[i * w] = 1
        state[i * w + w - 1] = 1
    for i in range(n0):
        row = (i + 2) * w + 2
        for j in range(n1):
            if raw[i, j]:
                state[row + j] = 1
    stack = np.empty((n0 + 4) * w, dtype=np.int64)
    stack[0] = w + 1
    state[w + 1] = 1
    top = 1
    while top > 0:
        top -= 1
        at = stack[top]
        for nb in (at - 1, at + 1, at - w, at + w):
            if state[nb] == 0:
                state[nb] = 1
                stack[top] = nb
                top += 1
    out = np.empty((n0, n1), dtype=np.bool_)
    for i in range(n0):
        row = (i + 2) * w + 2
        for j in range(n1):
            # Reached background stays background; raw cells and unreached holes are set.
            out[i, j] = raw[i, j] or state[row + j] == 0
    return out


@_njit
def _rasterise(c, d, t, origin, inv, shape, strides, mask):  # type: ignore[no-untyped-def]
    """Set in the flat ``mask`` every cell that a point of the polylines ``c`` (m, B, R) sampled
    at fractions ``t`` of each segment ``d`` (m, B, R − 1), or a path's last point, falls in."""
    m, b, r = c.shape
    ns = t.shape[0]
    for p in range(b):
        for i in range(r):
            for s in range(ns if i < r - 1 else 1):
                flat = 0
                inside = True
                for k in range(m):
                    x = c[k, p, i] + d[k, p, i] * t[s] if i < r - 1 else c[k, p, i]
                    f = np.floor((x - origin[k]) * inv)
                    if not (f >= 0.0 and f < shape[k]):  # (NaN too)
                        inside = False
                        break
                    flat += np.int64(f) * strides[k]
                if inside:
                    mask[flat] = True


def rasterise(
    c: np.ndarray,
    d: np.ndarray,
    t: np.ndarray,
    origin: np.ndarray,
    inv: float,
    shape: np.ndarray,
    strides: np.ndarray,
    mask: np.ndarray,
) -> None:
    """:meth:`learner.area.Grid.rasterise`'s sampling of the segments, cell by cell into ``mask``
    (flat, boolean): c (m, B, R) points, d their segments, t the fractions sampled per segment."""
    _rasterise(c, d, t, origin, float(inv), shape, strides, mask)


@_njit
def _ring(mask, distance, r0, c0, cut, width, table, index, near):  # type: ignore[no-untyped-def]
    """Over a window (``mask`` and ``distance`` of its cells, its corner ``r0, c0`` on the grid):
    set −1 in the flat ``table`` (rows of ``width``) for the area's cells; list the flat index and
    the distance of every other cell with distance ≤ ``cut``; return how many."""
    n0, n1 = mask.shape
    count = 0
    for i in range(n0):
        row = (r0 + i) * width + c0
        for j in range(n1):
            if mask[i, j]:
                table[row + j] = -1.0
            elif distance[i, j] <= cut:
                index[count] = row + j
                near[count] = distance[i, j]
                count += 1
    return count


def ring(
    mask: np.ndarray,
    distance: np.ndarray,
    corner: tuple[int, int],
    width: int,
    cut: float,
    table: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """For :meth:`learner.area.DistributionArea.acceptance_thresholds` in 2-D: mark the area's
    cells of a window whose first cell is ``corner`` (−1 in ``table``, flat over a grid with rows
    of ``width`` cells) and return (flat indices, distances) of the window's other cells no
    farther than ``cut``, in row-major order."""
    n = mask.size
    index = np.empty(n, dtype=np.int64)
    near = np.empty(n, dtype=np.float64)
    count = _ring(
        np.ascontiguousarray(mask),
        np.ascontiguousarray(distance, dtype=np.float64),
        int(corner[0]),
        int(corner[1]),
        float(cut),
        int(width),
        table,
        index,
        near,
    )
    return index[:count], near[:count]


def distance_to(features: np.ndarray, cell: float = 1.0) -> np.ndarray | None:
    """Euclidean distance (× ``cell``) from every cell of the 2-D boolean grid ``features`` to its
    nearest True cell, as ``distance_transform_edt(~features) * cell``; None if ``features`` has
    no True cell (scipy's result is not a distance then)."""
    out = _distance_to(np.ascontiguousarray(features, dtype=np.bool_), float(cell))
    if out.size and out[0, 0] < 0:
        return None
    return out


def fill_holes(raw: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.binary_fill_holes(raw)`` of a 2-D boolean grid (4-connected background)."""
    return _fill_holes(np.ascontiguousarray(raw, dtype=np.bool_))


def warm() -> float:
    """Compile (or load from the cache) both kernels on a small grid; returns the seconds."""
    started = time.perf_counter()
    grid = np.zeros((5, 4), dtype=np.bool_)
    grid[2, 1] = grid[1, 2] = grid[3, 2] = grid[2, 3] = True
    distance = distance_to(grid, 0.5)
    fill_holes(grid)
    c = np.zeros((2, 1, 3))
    flat = np.zeros(grid.size, dtype=np.bool_)
    shape = np.array(grid.shape)
    strides = np.array([grid.shape[1], 1])
    rasterise(c, np.diff(c, axis=2), np.zeros(1), np.zeros(2), 1.0, shape, strides, flat)
    assert distance is not None
    ring(grid, distance, (0, 0), grid.shape[1] + 1, 1.0, np.zeros(grid.size + 10))
    return time.perf_counter() - started


@functools.cache
def kernels() -> ModuleType | None:
    """This module if numba is usable and not disabled (``EPUCK_HIL_NO_JIT``), else None."""
    import sys

    return sys.modules[__name__] if available() else None
