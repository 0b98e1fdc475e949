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
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from learner.arena import Arena

__all__ = ["DistributionArea", "Grid"]

MAX_CELLS = 4_000_000
"""Grids with more cells are coarsened (the cell grows) to keep memory and time bounded."""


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
        p = np.asarray(paths, dtype=float)
        seg = np.sqrt((np.diff(p, axis=1) ** 2).sum(axis=2))
        sub = max(int(np.ceil(seg.max() / (0.5 * self.cell))) if seg.size else 1, 1)
        t = (np.arange(sub) / sub)[None, None, :, None]
        dense = (p[:, :-1, None, :] * (1.0 - t) + p[:, 1:, None, :] * t).reshape(-1, p.shape[2])
        dense = np.concatenate((dense, p[:, -1]))
        idx, inside = self.index(dense)
        mask = np.zeros(self.shape, dtype=bool)
        mask[tuple(i[inside] for i in idx)] = True
        return mask


class DistributionArea:
    """A grid mask of the distribution area with the distance field (impedance) outside it."""

    def __init__(self, grid: Grid, mask: np.ndarray, distance: np.ndarray | None = None) -> None:
        self.grid = grid
        self.mask = mask
        if distance is not None:
            self.distance = distance
        elif mask.any():
            self.distance = ndimage.distance_transform_edt(~mask) * grid.cell
        else:
            self.distance = np.full(mask.shape, np.inf)
        self._flat_mask = self.mask.ravel()
        self._flat_distance = self.distance.ravel()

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
    ) -> DistributionArea:
        """The area of the selected paths (B, R, m): rasterise, fill, dilate, intersect free."""
        raw = grid.rasterise(paths)
        if envelope == "filled" and raw.ndim == 2:
            raw = ndimage.binary_fill_holes(raw)
        if dilation <= 0 or not raw.any():
            return cls(grid, raw & grid.free)
        to_raw = ndimage.distance_transform_edt(~raw) * grid.cell
        mask = (to_raw <= dilation) & grid.free
        if grid.free.all():
            # No obstacle: the distance to a set dilated by r is the distance to the set minus r,
            # which saves the second distance transform.
            return cls(grid, mask, np.maximum(to_raw - dilation, 0.0) * ~mask)
        return cls(grid, mask)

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
        return self._flat_mask[flat] & inside, np.where(inside, self._flat_distance[flat], np.inf)

    def impedance(self, points: np.ndarray) -> np.ndarray:
        """Distance (units) from the points' cells to the area: 0 inside, inf outside the grid."""
        flat, inside = self._flat_index(points)
        return np.where(inside, self._flat_distance[flat], np.inf)
