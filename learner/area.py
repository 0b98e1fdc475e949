"""The distribution area p(x|D^se): selected paths rasterised, filled, dilated, freed.

Construction (paper Section II.C with the readings of docs/learner.md):

1. rasterise the selected paths on a regular grid of cell ``grid`` units over the arena bounds
   (each segment sampled at half a cell, so the curves are 8-connected);
2. ``envelope="filled"`` (2-D): fill the regions the paths enclose between them (paths that share
   start and goal bound closed regions), with ``scipy.ndimage.label`` of the background;
   ``"tube"`` (or m > 2): the rasterised paths alone;
3. dilate by ``dilation`` units and keep the cells the robot may occupy (cell centres farther than
   the robot's radius plus the clearance from every obstacle);
4. the impedance of a cell outside the area is its distance to the dilated envelope
   (``scipy.ndimage.distance_transform_edt``, in units): what the mutation test reads.

Everything runs on a window around the paths, as large as the farthest impedance the mutation test
can accept (``reach``); cells beyond it are never accepted.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from learner.arena import Arena

__all__ = ["DistributionArea", "Grid"]

MAX_CELLS = 4_000_000
"""Grids with more cells are coarsened (the cell grows) to keep memory and time bounded."""


class Grid:
    """A regular grid over the arena bounds: ``origin`` (m,), ``cell``, ``shape``, and ``free``:
    the cells whose centre is farther than ``margin`` from every obstacle."""

    def __init__(self, arena: Arena, cell: float, margin: float = 0.0) -> None:
        lo, hi = arena.bounds[:, 0], arena.bounds[:, 1]
        extent = hi - lo
        # an axis never has fewer than one cell, so a long thin arena may need several passes
        cells = float(np.prod(np.maximum(np.ceil(extent / cell), 1.0)))
        while cells > MAX_CELLS:
            cell *= max((cells / MAX_CELLS) ** (1.0 / arena.dim), 1.01)
            cells = float(np.prod(np.maximum(np.ceil(extent / cell), 1.0)))
        self.cell = float(cell)
        self.origin = lo.astype(float)
        self.shape = tuple(int(s) for s in np.maximum(np.ceil(extent / self.cell), 1))
        axes = [self.origin[k] + (np.arange(n) + 0.5) * self.cell for k, n in enumerate(self.shape)]
        self.centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        self.obstacle_distance = arena.distances(self.centers)
        """Distance of each cell centre to the nearest obstacle (inf if none)."""
        self.free = self.obstacle_distance > margin
        # The padded layout has one more cell per axis (a point exactly on the upper bound falls
        # just past the grid): the planner's per-cell thresholds use it.
        self.padded_shape = tuple(n + 1 for n in self.shape)
        self.padded_strides = np.array(
            [int(np.prod(self.padded_shape[k + 1 :])) for k in range(len(self.shape))],
            dtype=np.int64,
        )

    def cells(self, points: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """(cell index tuple, inside-grid mask) of points (…, m); outside points get index 0."""
        ij = np.floor((np.asarray(points, dtype=float) - self.origin) / self.cell).astype(np.int64)
        inside = ((ij >= 0) & (ij < np.array(self.shape))).all(axis=-1)
        ij = np.where(inside[..., None], ij, 0)
        return tuple(ij[..., k] for k in range(ij.shape[-1])), inside

    def rasterise(self, paths: np.ndarray) -> np.ndarray:
        """Boolean grid with every cell touched by the polylines (B, R, m)."""
        p = np.asarray(paths, dtype=float)
        d = np.diff(p, axis=1)
        longest = float(np.sqrt((d * d).sum(axis=2)).max()) if d.size else 0.0
        sub = max(int(np.ceil(longest / (0.5 * self.cell))), 1)
        t = (np.arange(sub) / sub)[None, None, :, None]
        dense = (p[:, :-1, None, :] + d[:, :, None, :] * t).reshape(-1, p.shape[2])
        dense = np.concatenate((dense, p[:, -1]))
        idx, inside = self.cells(dense)
        mask = np.zeros(self.shape, dtype=bool)
        mask[tuple(i[inside] for i in idx)] = True
        return mask

    def window(self, mask: np.ndarray, margin: float) -> tuple[slice, ...]:
        """Index window of the cells within ``margin`` units (and a cell more) of the bounding box
        of ``mask`` (not empty)."""
        pad = int(np.ceil(margin / self.cell)) + 1 if np.isfinite(margin) else max(self.shape)
        box = []
        for k in range(mask.ndim):
            hit = np.flatnonzero(mask.any(axis=tuple(j for j in range(mask.ndim) if j != k)))
            box.append(slice(max(int(hit[0]) - pad, 0), min(int(hit[-1]) + 1 + pad, mask.shape[k])))
        return tuple(box)


def _fill_holes(raw: np.ndarray) -> np.ndarray:
    """``raw`` with the background regions that do not touch the border (4-connected) set."""
    labels, n = ndimage.label(~raw)
    if n == 0:
        return raw.copy()
    outer = np.zeros(n + 1, dtype=bool)
    for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
        outer[edge] = True
    outer[0] = True  # label 0 is the mask itself
    return raw | ~outer[labels]


class DistributionArea:
    """The area's cells (``mask``) and, in a ``window`` around it, the impedance of the others."""

    def __init__(
        self, grid: Grid, mask: np.ndarray, window: tuple[slice, ...], impedance: np.ndarray
    ) -> None:
        self.grid = grid
        self.mask = mask
        self.window = window
        self.impedance = impedance
        """Distance (units) of each cell of the window to the area's envelope, 0 inside."""
        self._thresholds: dict[tuple[float, float], np.ndarray] = {}

    @classmethod
    def everywhere(cls, grid: Grid) -> DistributionArea:
        """The whole free space (no area constraint)."""
        full = tuple(slice(0, n) for n in grid.shape)
        return cls(grid, grid.free.copy(), full, np.where(grid.free, 0.0, np.inf))

    @classmethod
    def from_paths(
        cls,
        paths: np.ndarray,
        grid: Grid,
        *,
        dilation: float,
        envelope: str = "filled",
        reach: float = np.inf,
    ) -> DistributionArea:
        """The area of the selected paths (B, R, m): rasterise, fill, dilate, keep the free
        cells; ``reach``: the farthest impedance the planner can accept."""
        raw = grid.rasterise(paths)
        box = grid.window(raw, dilation + reach)
        sub = raw[box]
        if envelope == "filled" and sub.ndim == 2:
            sub = _fill_holes(sub)
        to_raw = ndimage.distance_transform_edt(~sub) * grid.cell
        inside = (to_raw <= dilation) & grid.free[box]
        mask = np.zeros(grid.shape, dtype=bool)
        mask[box] = inside
        return cls(grid, mask, box, np.maximum(to_raw - dilation, 0.0))

    def acceptance_thresholds(
        self, impedance_scale: float, mutation_probability: float
    ) -> np.ndarray:
        """Per-cell form of Fig. 4's test, flat over ``grid.padded_shape``: accept iff U(0, 1) >
        it. −1 in the area; outside, Acceptance A = exp(−impedance/ℓ) and u ~ U(0, A) > P_m is
        U(0, 1) > P_m/A; +inf where that can never hold and outside the window. Cached."""
        key = (float(impedance_scale), float(mutation_probability))
        if key in self._thresholds:
            return self._thresholds[key]
        table = np.full(self.grid.padded_shape, np.inf)
        with np.errstate(over="ignore"):
            thr = mutation_probability * np.exp(self.impedance / impedance_scale)
        thr = np.where(thr < 1.0, thr, np.inf)
        inside = self.mask[self.window]
        table[self.window] = np.where(inside, -1.0, thr)
        self._thresholds[key] = table.ravel()
        return self._thresholds[key]

    @property
    def fraction(self) -> float:
        """Fraction of the arena's cells in the area."""
        return float(self.mask.mean())

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean array: points (…, m) whose cell is in the area."""
        idx, inside = self.grid.cells(points)
        return np.asarray(self.mask[idx] & inside)
