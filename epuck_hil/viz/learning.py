"""What a live view draws of one EDA generation, bounded: the fields the learner node adds to
``learner/generation`` (:class:`epuck_hil.messages.Generation`).

:func:`generation_fields` turns a :class:`learner.eda.GenerationSnapshot` into ``population`` (at
most :data:`POPULATION_PATHS` of the generation's paths, evenly spread over it, each resampled to
:data:`POPULATION_POINTS` points), ``best_path`` (the path the learner would return now, at most
:data:`BEST_POINTS` points) and ``area_outline`` (the distribution area's cells, coarsened to at
most :data:`AREA_CELLS` a side, traced into closed outlines of at most :data:`OUTLINE_POINTS`
points in all). Coordinates are demonstration units (the first two dimensions), rounded to a
hundredth of the learner's grid cell; the payload stays under 16 kB whatever the job (8 kB on
the sine).

Building, validating and encoding them takes a few milliseconds, a good share of a fast generation:
:class:`GenerationDrawer` (the learner node's) adds them to the first generation and then to one
generation every :data:`DRAW_INTERVAL_S` at most (every generation of a slow job): as often as
one can follow, at a small share of the learner's time.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

POPULATION_PATHS = 12
POPULATION_POINTS = 24
BEST_POINTS = 100
AREA_CELLS = 64
"""The area is coarsened until neither side has more cells than this."""
OUTLINE_POINTS = 300
"""The outline is coarsened further until its rings hold at most this many points in all."""

DRAW_INTERVAL_S = 0.1
"""Least time between two generations that carry the drawing fields."""


class GenerationDrawer:
    """The drawing fields for one job's generations, at most one set every ``interval_s``."""

    def __init__(self, interval_s: float = DRAW_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = float(interval_s)
        self._clock = clock
        self._next: float | None = None

    def fields(self, snapshot: Any) -> dict[str, Any]:
        """:func:`generation_fields` of ``snapshot`` when one is due, else ``{}``."""
        now = self._clock()
        if self._next is not None and now < self._next:
            return {}
        self._next = now + self.interval_s
        return generation_fields(snapshot)


def generation_fields(snapshot: Any) -> dict[str, Any]:
    """The optional drawing fields of ``learner/generation`` from a generation's snapshot (a
    :class:`learner.eda.GenerationSnapshot`): ``population``, ``best_path``, ``area_outline``
    (None when there is nothing to draw, e.g. an area in more than two dimensions)."""
    from learner.demos import resample_batch

    area = snapshot.area
    cell = float(area.grid.cell) if area is not None else 0.0
    digits = _digits(cell)
    population = np.asarray(snapshot.population, dtype=float)
    drawn_population = None
    if population.ndim == 3 and len(population) and population.shape[1] >= 2:
        pick = np.unique(np.linspace(0, len(population) - 1, POPULATION_PATHS).round()
                         .astype(int))
        sample = population[pick, :, :2]
        if sample.shape[1] > POPULATION_POINTS:
            sample = resample_batch(sample, POPULATION_POINTS)
        drawn_population = _rounded(sample, digits)
    best = snapshot.best_path
    drawn_best = None
    if best is not None and len(best) >= 2:
        path = np.asarray(best, dtype=float)[None, :, :2]
        if path.shape[1] > BEST_POINTS:
            path = resample_batch(path, BEST_POINTS)
        drawn_best = _rounded(path[0], digits)
    outline = None
    if area is not None and area.mask.ndim == 2 and area.mask.any():
        rings = area_outline(area.mask, area.grid.origin[:2], cell)
        outline = [_rounded(np.asarray(ring), digits) for ring in rings]
    return {"population": drawn_population, "best_path": drawn_best, "area_outline": outline}


def _digits(cell: float) -> int:
    """Decimals that keep a hundredth of a grid cell (at least 0, at most 9)."""
    if not cell > 0 or not math.isfinite(cell):
        return 6
    return int(min(9, max(0, math.ceil(-math.log10(cell / 100.0)))))


def _rounded(values: np.ndarray, digits: int) -> Any:
    return np.round(values, digits).tolist()


def area_outline(mask: np.ndarray, origin: Any, cell: float, *, max_cells: int = AREA_CELLS,
                 max_points: int = OUTLINE_POINTS) -> list[list[list[float]]]:
    """The boundary of the True cells of a 2-D grid ``mask`` (index ``[i, j]`` is the cell of
    lower corner ``origin + (i, j) * cell``) as closed rings of corner points, each with its
    first point repeated, the area on their left (holes run clockwise).

    The mask is coarsened by blocks (a block is in when any of its cells is: the outline encloses
    the whole area) until each side has at most ``max_cells`` blocks and the rings hold at most
    ``max_points`` points.
    """
    grid = np.asarray(mask, dtype=bool)
    factor = max(1, math.ceil(max(grid.shape) / max_cells))
    while True:
        rings = _trace(_coarsen(grid, factor))
        if sum(len(r) for r in rings) <= max_points or factor >= max(grid.shape):
            break
        factor *= 2
    size = cell * factor
    ox, oy = float(origin[0]), float(origin[1])
    return [[[ox + i * size, oy + j * size] for i, j in ring] for ring in rings]


def _coarsen(mask: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return mask
    nx, ny = (math.ceil(n / factor) for n in mask.shape)
    padded = np.zeros((nx * factor, ny * factor), dtype=bool)
    padded[: mask.shape[0], : mask.shape[1]] = mask
    return np.asarray(padded.reshape(nx, factor, ny, factor).any(axis=(1, 3)))


def _left_turn(heading: tuple[int, int], here: tuple[int, int], to: tuple[int, int]) -> int:
    return heading[0] * (to[1] - here[1]) - heading[1] * (to[0] - here[0])


def _trace(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """Closed rings of cell corners round the True cells (area on the left), straight runs
    merged into one segment."""
    padded = np.pad(mask, 1)
    inside = padded[1:-1, 1:-1]
    out: dict[tuple[int, int], list[tuple[int, int]]] = defaultdict(list)
    # each boundary side of a cell, directed so that the cell is on its left
    sides = (
        (inside & ~padded[1:-1, :-2], (0, 0), (1, 0)),  # bottom, nothing below
        (inside & ~padded[2:, 1:-1], (1, 0), (1, 1)),  # right
        (inside & ~padded[1:-1, 2:], (1, 1), (0, 1)),  # top
        (inside & ~padded[:-2, 1:-1], (0, 1), (0, 0)),  # left
    )
    for where, (a0, a1), (b0, b1) in sides:
        for i, j in zip(*np.nonzero(where), strict=True):
            out[(int(i) + a0, int(j) + a1)].append((int(i) + b0, int(j) + b1))
    rings: list[list[tuple[int, int]]] = []
    while out:
        start = min(out)  # its ring's lowest-left point: a corner, never inside a straight run
        ring, here, heading = [start], start, (0, 0)
        while True:
            choices = out[here]
            # where two cells touch only at this corner, turn left: each keeps its own ring
            nxt = choices[0] if len(choices) == 1 else max(
                choices, key=lambda p: _left_turn(heading, here, p))
            choices.remove(nxt)
            if not choices:
                del out[here]
            step = (nxt[0] - here[0], nxt[1] - here[1])
            if step == heading:
                ring[-1] = nxt  # a straight run: move its end
            else:
                ring.append(nxt)
            here, heading = nxt, step
            if here == start:
                break
        rings.append(ring)
    return rings
