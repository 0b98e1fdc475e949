"""Whether the learner's compiled kernels (:mod:`learner.compiled`, numba) are used.

They are imported on first use, not with the learner (numba takes ~0.5 s to import), and
``EPUCK_HIL_NO_JIT=1`` turns them off: the learner then runs its numpy code, which computes the
same results (the tests hold both to the same references).
"""

from __future__ import annotations

import functools
from types import ModuleType

__all__ = ["kernels"]


@functools.cache
def kernels() -> ModuleType | None:
    """:mod:`learner.compiled` if it can be used (numba importable, ``EPUCK_HIL_NO_JIT`` unset),
    else None."""
    try:
        from learner import compiled
    except ImportError:  # pragma: no cover - numba missing or broken on this interpreter
        return None
    return compiled if compiled.available() else None
