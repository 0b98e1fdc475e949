"""PRRT-Connect (paper Figs. 2–4) for a population: :func:`plan_paths` around the compiled
planner :func:`learner.compiled.plan` (where the algorithm is written out).

Rand_Config samples around the other tree's root with Σ the distance from the growing tree to it
(``sigma_distance``: from its nearest node, or from its root; ``sigma_rule``: Σ as the standard
deviation or the variance); Extend takes one ``step`` from the nearest node (``extend_from``:
nearest to q_rand, or to the other tree) and accepts the node inside the distribution area, or
outside it by the mutation test (u ~ U(0, Acceptance), accepted iff u > P_m, Acceptance =
exp(−impedance/ℓ)); no node or segment comes within ``margin`` of an obstacle (the robot's radius
plus the clearance); Reach joins the trees when the new node is within a step of the other tree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from learner import compiled
from learner.area import DistributionArea
from learner.arena import Arena

__all__ = ["PlanOptions", "acceptance_probability", "plan_paths"]


def acceptance_probability(
    impedance: float, impedance_scale: float = 1.0, mutation_probability: float = 0.5
) -> float:
    """Probability that Fig. 4's test accepts a node at this impedance: max(0, 1 − P_m/A)."""
    a = float(np.exp(-impedance / impedance_scale))
    return max(0.0, 1.0 - mutation_probability / a) if a > 0 else 0.0


@dataclass(frozen=True)
class PlanOptions:
    """The planner's settings (see :class:`learner.params.LearnerParameters`)."""

    step: float = 0.1
    impedance_scale: float = 1.0
    mutation_probability: float = 0.5
    sigma_rule: str = "std"
    sigma_distance: str = "nearest"
    extend_from: str = "sample"
    max_iterations: int = 4000
    margin: float = 0.0
    bias: float = 0.0
    bias_sigma: float = 0.0
    bias_window: int = 10


def plan_paths(
    arena: Arena,
    start: np.ndarray,
    goal: np.ndarray,
    count: int,
    rng: np.random.Generator,
    options: PlanOptions = PlanOptions(),
    *,
    area: DistributionArea | None = None,
    guides: np.ndarray | None = None,
    guide_span: tuple[int, int] = (0, 0),
) -> list[np.ndarray]:
    """Run ``count`` PRRT-Connect planners; return the node paths (k, m) of those that connected.

    ``area=None``: no area constraint (bounds and obstacles only). ``guides`` (G, R, m): paths
    that q_rand is drawn from with probability ``options.bias``, just ahead of the tree's progress
    along the first guide, which starts at its index ``guide_span[0]`` for the start tree and
    ``guide_span[1]`` for the goal tree.
    """
    o = options
    start = np.ascontiguousarray(start, dtype=float)
    goal = np.ascontiguousarray(goal, dtype=float)
    m = start.shape[0]
    if area is not None:
        thresholds = area.acceptance_thresholds(o.impedance_scale, o.mutation_probability)
        origin, inv_cell = area.grid.origin, 1.0 / area.grid.cell
        strides = area.grid.padded_strides
    else:
        thresholds, origin, inv_cell = np.zeros(1), np.zeros(m), 1.0
        strides = np.zeros(m, dtype=np.int64)
    use_guides = guides is not None and len(guides) > 0 and o.bias > 0
    g = np.ascontiguousarray(guides, dtype=float) if use_guides else np.zeros((0, 1, m))
    points, lengths = compiled.plan(
        start,
        goal,
        int(count),
        int(rng.integers(2**31 - 1)),
        float(o.step),
        int(o.max_iterations),
        o.sigma_rule == "std",
        o.sigma_distance == "nearest",
        o.extend_from != "sample",
        np.ascontiguousarray(thresholds, dtype=float),
        np.ascontiguousarray(origin, dtype=float),
        float(inv_cell),
        np.ascontiguousarray(strides, dtype=np.int64),
        area is not None,
        float(o.bias),
        g,
        int(guide_span[0]),
        int(guide_span[1]),
        float(o.bias_sigma),
        int(o.bias_window),
        arena.compiled_geometry(),
        float(o.margin),
    )
    ends = np.cumsum(lengths[lengths > 0]).tolist()
    return [points[a:b] for a, b in zip([0, *ends][:-1], ends, strict=True)]
