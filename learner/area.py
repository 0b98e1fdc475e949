"""The distribution area p(x|D^se): selected paths rasterised, filled, dilated, freed.

Construction (paper Section II.C with the paper-notes readings):

1. rasterise the selected paths on a regular grid of cell ``grid`` units covering the arena bounds
   (each segment sampled at half a cell, so the curves are 8-connected);
2. ``envelope="filled"`` (2-D): fill the regions the paths enclose between them (they share start
   and goal, so any two paths bound a closed region) with ``scipy.ndimage.binary_fill_holes``;
   ``envelope="tube"`` (or m > 2): the rasterised paths alone;
3. dilate by ``dilation`` units (Euclidean distance transform), intersect with the free cells of the
   arena (cell centres outside every obstacle);
4. the distance field outside the area (``distance_transform_edt``, in units) is the impedance
   used by the mutation test; it is 0 inside.

A point's cell is the cell that contains it; points outside the grid are outside the area with an
infinite impedance.

In 2-D the distance transforms and the hole filling run compiled (:mod:`learner.area_kernels`,
numba) when it is there: the same values as the scipy calls, bit for bit (tested), in a fraction
of their time. The planner's per-cell thresholds take an exponential only for the ring of cells
near enough to the area for a mutation to be possible.
"""

from __future__ import annotations

import functools
from types import ModuleType

import numpy as np
from scipy import ndimage

from learner import accel
from learner.arena import Arena

__all__ = ["DistributionArea", "Grid"]

MAX_CELLS = 4_000_000
"""Grids with more cells are coarsened (the cell grows) to keep memory and time bounded."""


def _kernels() -> ModuleType | None:
    """:mod:`learner.area_kernels` (imported on first use) when the learner's compiled kernels
    are used at all (:func:`learner.accel.kernels`, the one switch), else None."""
    return _area_kernels() if accel.kernels() is not None else None


@functools.cache
def _area_kernels() -> ModuleType | None:
    try:
        from learner import area_kernels
    except ImportError:  # pragma: no cover - numba missing or broken on this interpreter
        return None
    return area_kernels.kernels()


def _distance_to(features: np.ndarray, cell: float) -> np.ndarray:
    """Distance (units) from every cell to the nearest True cell of ``features`` (not empty):
    ``distance_transform_edt(~features) * cell``, compiled in 2-D (the same values, bit for bit)."""
    kernels = _kernels() if features.ndim == 2 else None
    if kernels is not None:
        out = kernels.distance_to(features, cell)
        if out is not None:
            return out
    return ndimage.distance_transform_edt(~features) * cell


class Grid:
    """A regular grid over the arena bounds: ``origin`` (m,), ``cell``, ``shape``, ``free``."""

    def __init__(self, arena: Arena, cell: float) -> None:
        lo, hi = arena.bounds[:, 0], arena.bounds[:, 1]
        extent = hi - lo
        cells = float(np.prod(np.ceil(extent / cell)))
        if cells > MAX_CELLS:
            cell = cell * (cells / MAX_CELLS) ** (1.0 / arena.dim)
        self.cell = float(cell)
        self.origin = lo.astype(float)
        self.shape = tuple(int(s) for s in np.maximum(np.ceil(extent / self.cell), 1))
        axes = [self.origin[k] + (np.arange(n) + 0.5) * self.cell for k, n in enumerate(self.shape)]
        centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        self.free = arena.points_free(centers.reshape(-1, arena.dim)).reshape(self.shape)
        self._inv = 1.0 / self.cell
        self._shape_arr = np.array(self.shape)
        self._shape_u = self._shape_arr.astype(np.uint64)
        self._strides = np.array(
            [int(np.prod(self.shape[k + 1 :])) for k in range(len(self.shape))]
        )
        # The padded layout has one more cell per axis (a point exactly on the upper bound can
        # fall just past the grid): the planner's per-cell tables use it.
        self.padded_shape = tuple(n + 1 for n in self.shape)
        self.padded_strides = np.array(
            [int(np.prod(self.padded_shape[k + 1 :])) for k in range(len(self.shape))],
            dtype=np.int64,
        )

    def flat_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat cell index, inside-grid mask) of points (…, m); outside points get index 0."""
        ij = np.floor((np.asarray(points, dtype=float) - self.origin) * self._inv).astype(np.int64)
        # Negative indices become huge as unsigned: one comparison tests both ends.
        inside = (ij.view(np.uint64) < self._shape_u).all(axis=-1)
        flat = ij @ self._strides
        flat[~inside] = 0
        return flat, inside

    def index(self, points: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """(cell index tuple, inside-grid mask) of points (…, m); outside points get index 0."""
        p = np.asarray(points, dtype=float)
        ij = np.floor((p - self.origin) / self.cell).astype(np.int64)
        shape = np.array(self.shape)
        inside = ((ij >= 0) & (ij < shape)).all(axis=-1)
        ij = np.where(inside[..., None], ij, 0)
        return tuple(ij[..., k] for k in range(p.shape[-1])), inside

    def rasterise(self, paths: np.ndarray) -> np.ndarray:
        """Boolean grid with every cell touched by the polylines (B, R, m)."""
        c = np.ascontiguousarray(np.asarray(paths, dtype=float).transpose(2, 0, 1))  # (m, B, R)
        m = c.shape[0]
        d = np.diff(c, axis=2)
        seg2 = d[0] * d[0]
        for k in range(1, m):
            seg2 += d[k] * d[k]
        longest = float(np.sqrt(seg2.max())) if seg2.size else 0.0
        sub = max(int(np.ceil(longest / (0.5 * self.cell))) if seg2.size else 1, 1)
        t = np.arange(sub) / sub
        mask = np.zeros(int(np.prod(self.shape)), dtype=bool)
        kernels = _kernels()
        if kernels is not None and seg2.size:
            kernels.rasterise(c, d, t, self.origin, self._inv, self._shape_arr, self._strides, mask)
            return mask.reshape(self.shape)
        inside = None
        flat = None
        for k in range(m):
            # Each segment sampled at sub points (its end is the next segment's start), then the
            # last point of each path.
            dense = (c[k, :, :-1, None] + d[k, :, :, None] * t).reshape(-1)
            dense = np.concatenate((dense, c[k, :, -1]))
            ij = np.floor((dense - self.origin[k]) * self._inv).astype(np.int64)
            ok = (ij >= 0) & (ij < self.shape[k])
            inside = ok if inside is None else inside & ok
            flat = ij * self._strides[k] if flat is None else flat + ij * self._strides[k]
        assert flat is not None and inside is not None
        mask[flat[inside]] = True
        return mask.reshape(self.shape)

    def fill(self, raw: np.ndarray) -> np.ndarray:
        """``scipy.ndimage.binary_fill_holes`` of a 2-D mask: the background regions that do not
        touch the grid's border (4-connected) join it. Labelling once, within the mask's bounding
        box and a cell around it, is cheaper than scipy's iterated dilation; the result is the
        same."""
        box = self.window(raw, 0.0)
        if box is None:
            return raw.copy()
        kernels = _kernels()
        if kernels is not None:
            filled = raw.copy()
            filled[box] = kernels.fill_holes(raw[box])
            return filled
        labels, n = ndimage.label(~raw[box])
        out = raw.copy()
        if n == 0:
            return out
        outer = np.zeros(n + 1, dtype=bool)
        for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
            outer[edge] = True
        hole = ~outer
        hole[0] = False  # label 0 is the mask itself
        out[box] |= hole[labels]
        return out

    def window(self, mask: np.ndarray, margin: float) -> tuple[slice, ...] | None:
        """Index window of the cells within ``margin`` units (and a cell more) of the bounding box
        of ``mask``; None if the mask is empty."""
        if not mask.any():
            return None
        pad = int(np.ceil(margin / self.cell)) + 1 if np.isfinite(margin) else max(self.shape)
        box = []
        for k in range(mask.ndim):
            axes = tuple(j for j in range(mask.ndim) if j != k)
            hit = np.flatnonzero(mask.any(axis=axes))
            box.append(slice(max(int(hit[0]) - pad, 0), min(int(hit[-1]) + 1 + pad, mask.shape[k])))
        return tuple(box)


class DistributionArea:
    """A grid mask of the distribution area with the distance field (impedance) outside it.

    The distance field is computed when first needed; an area built with a ``reach`` (see
    :meth:`from_paths`) already knows it exactly within a window around the area, which is all
    the planner's mutation test needs.
    """

    def __init__(self, grid: Grid, mask: np.ndarray, distance: np.ndarray | None = None) -> None:
        self.grid = grid
        self.mask = mask
        self._distance = distance
        self._dilated_from: tuple[np.ndarray, float] | None = None  # (raw, dilation), no obstacle
        self._near: tuple[tuple[slice, ...], np.ndarray, float] | None = None
        self._flat_mask = self.mask.ravel()
        self._thresholds: dict[tuple[float, float], np.ndarray] = {}

    @property
    def distance(self) -> np.ndarray:
        """Distance (units) from each cell to the area, 0 inside (the impedance field)."""
        if self._distance is None:
            if self._dilated_from is not None:
                raw, dilation = self._dilated_from
                to_raw = _distance_to(raw, self.grid.cell)
                self._distance = np.maximum(to_raw - dilation, 0.0) * ~self.mask
            elif self.mask.any():
                self._distance = _distance_to(self.mask, self.grid.cell)
            else:
                self._distance = np.full(self.mask.shape, np.inf)
        return self._distance

    @classmethod
    def everywhere(cls, grid: Grid) -> DistributionArea:
        """The whole free space (the initial generation's unconstrained area)."""
        return cls(grid, grid.free.copy())

    @classmethod
    def from_paths(
        cls,
        paths: np.ndarray,
        grid: Grid,
        *,
        dilation: float,
        envelope: str = "filled",
        reach: float | None = None,
    ) -> DistributionArea:
        """The area of the selected paths (B, R, m): rasterise, fill, dilate, intersect free.

        ``reach``: the largest impedance the planner will care about (beyond ℓ·ln(1/P_m) no
        mutation is ever accepted); the distance transform then runs on a window around the
        paths only, and the full field is computed if and when :attr:`distance` is read.
        """
        raw = grid.rasterise(paths)
        if envelope == "filled" and raw.ndim == 2:
            raw = grid.fill(raw)
        if dilation <= 0 or not raw.any():
            return cls(grid, raw & grid.free)
        free = grid.free
        # No obstacle: the distance to a set dilated by r is the distance to the set minus r,
        # which saves the second distance transform.
        no_obstacle = bool(free.all())
        box = grid.window(raw, dilation + reach) if reach is not None else None
        if box is None or np.prod([b.stop - b.start for b in box]) > 0.8 * raw.size:
            to_raw = _distance_to(raw, grid.cell)
            mask = (to_raw <= dilation) & free
            if no_obstacle:
                return cls(grid, mask, np.maximum(to_raw - dilation, 0.0) * ~mask)
            return cls(grid, mask)
        # Within the window the transform is exact (every cell of the paths is in it); outside it
        # every cell is farther than the dilation plus the reach (and a cell).
        to_raw = _distance_to(raw[box], grid.cell)
        near_mask = (to_raw <= dilation) & free[box]
        mask = np.zeros(raw.shape, dtype=bool)
        mask[box] = near_mask
        if no_obstacle:
            near = np.maximum(to_raw - dilation, 0.0) * ~near_mask
        else:
            near = _distance_to(near_mask, grid.cell)
        area = cls(grid, mask)
        assert reach is not None
        area._near = (box, near, float(reach))
        if no_obstacle:
            area._dilated_from = (raw, dilation)
        return area

    def acceptance_thresholds(
        self, impedance_scale: float, mutation_probability: float
    ) -> np.ndarray:
        """Per-cell form of Fig. 4's test, flat over ``grid.padded_shape``: accept iff uniform > it.

        A node in the area is always accepted (−1); outside, u = uniform·A > P_m with A =
        exp(−impedance/ℓ) is uniform > P_m/A, +inf where that can never hold (A ≤ P_m) and in the
        padding cells, which are outside the grid. Cached per (ℓ, P_m).
        """
        key = (float(impedance_scale), float(mutation_probability))
        cached = self._thresholds.get(key)
        if cached is not None:
            return cached
        # Beyond this impedance Acceptance < P_m: never accepted (+inf).
        limit = (
            impedance_scale * np.log(1.0 / mutation_probability)
            if mutation_probability > 0
            else np.inf
        )
        # (The window reaches a cell beyond its reach: a rounding of the limit is harmless.)
        if self._near is not None and limit <= self._near[2] * (1.0 + 1e-9):
            box, distance = self._near[0], self._near[1]
        else:
            box, distance = tuple(slice(0, n) for n in self.grid.shape), self.distance
        # Only cells a little nearer than the limit can get a threshold below 1 (exp is
        # monotone; the 1e-6 dwarfs any rounding): the rest stay +inf without an exp.
        cut = limit * (1.0 + 1e-6)
        table = np.full(int(np.prod(self.grid.padded_shape)), np.inf)
        kernels = _kernels() if self.mask.ndim == 2 else None
        if kernels is not None:  # marks the area's cells in the table, lists the ring's
            corner = (box[0].start, box[1].start)
            ring, near = kernels.ring(
                self.mask[box], distance, corner, self.grid.padded_shape[1], cut, table
            )
        else:
            inside = self.mask[box]
            ring_mask = ~inside & (distance <= cut)
            near = distance[ring_mask]
            flat = np.arange(table.size).reshape(self.grid.padded_shape)[box]
            table[flat[inside]] = -1.0
            ring = flat[ring_mask]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            a = np.exp(-near / impedance_scale)
            ring_thr = mutation_probability / a
        # A threshold ≥ 1 never lets a draw in [0, 1) through: +inf, whatever its value.
        table[ring] = np.where(ring_thr < 1.0, ring_thr, np.inf)
        self._thresholds[key] = table
        return table

    @property
    def fraction(self) -> float:
        """Fraction of the arena's cells in the area."""
        return float(self.mask.mean())

    def _flat_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.grid.flat_index(points)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean array: points (…, m) whose cell is in the area."""
        flat, inside = self._flat_index(points)
        return self._flat_mask[flat] & inside

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(contains, impedance) of points (…, m) in one grid lookup."""
        flat, inside = self._flat_index(points)
        distance = self.distance.ravel()
        return self._flat_mask[flat] & inside, np.where(inside, distance[flat], np.inf)

    def impedance(self, points: np.ndarray) -> np.ndarray:
        """Distance (units) from the points' cells to the area: 0 inside, inf outside the grid."""
        flat, inside = self._flat_index(points)
        return np.where(inside, self.distance.ravel()[flat], np.inf)
