"""The learner's compiled kernels as a module (:mod:`learner.compiled`), for callers that warm
them up before a job (``kernels().warm()``)."""

from __future__ import annotations

from types import ModuleType

__all__ = ["kernels"]


def kernels() -> ModuleType:
    """:mod:`learner.compiled` (compiled by numba unless ``NUMBA_DISABLE_JIT`` or
    ``EPUCK_HIL_NO_JIT`` is set)."""
    from learner import compiled

    return compiled
