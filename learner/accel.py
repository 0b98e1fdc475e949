"""Whether the learner's compiled kernels (:mod:`learner.compiled` and
:mod:`learner.area_kernels`, numba) are used: :func:`kernels` is the one switch for both.

They are imported on first use, not with the learner (numba takes ~0.5 s to import), and
``EPUCK_HIL_NO_JIT=1`` turns them off: the learner then runs its numpy code, which computes the
same results (the tests hold both to the same references).
"""

from __future__ import annotations

import functools
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from learner.arena import Arena

__all__ = ["kernels", "paths_free_coords"]


@functools.cache
def kernels() -> ModuleType | None:
    """:mod:`learner.compiled` if it can be used (numba importable, ``EPUCK_HIL_NO_JIT`` unset),
    else None."""
    try:
        from learner import compiled
    except ImportError:  # pragma: no cover - numba missing or broken on this interpreter
        return None
    return compiled if compiled.available() else None


def paths_free_coords(arena: Arena, c: np.ndarray) -> np.ndarray:
    """``arena.paths_free_coords(c)`` (margin 0) of polylines (m, B, R): compiled
    (``learner.compiled.polylines_free``, the same exact tests) if the kernels are used and the
    arena has no polygons, else the arena's numpy code."""
    jit = kernels()
    if jit is not None and c.shape[2] >= 2:
        geometry = arena.compiled_geometry()
        if geometry[8] == 0:
            return np.asarray(jit.polylines_free(np.ascontiguousarray(c, dtype=float), geometry))
    return arena.paths_free_coords(c)
