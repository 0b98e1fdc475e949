"""PRRT-Connect (paper Figs. 2–4), vectorised: the trees of a whole population grow in lockstep.

Each of the ``count`` planners owns two trees, Γ₀ rooted at the start and Γ₁ at the goal; Γ₀ grows
first. One lockstep iteration advances every unfinished planner by one iteration of Fig. 2:

Rand_Config (Fig. 3)
    q_rand ~ N(root(Γb), Σ²I) with Σ the distance from the growing tree Γa to the other root
    (the smallest distance of any node of Γa to it). ``sigma_rule="std"`` (default) uses Σ as the
    standard deviation, ``"variance"`` as the variance (std √Σ). With ``bias > 0`` (improved mode)
    q_rand is instead, with probability ``bias``, a point of the selected paths plus N(0, bias_sigma²).
Extend (Fig. 4)
    q_tentative = q_near + step·(q_rand − q_near)/‖q_rand − q_near‖ (or q_rand itself if closer),
    where q_near is the node of Γa nearest to q_rand (``extend_from="sample"``, standard RRT) or the
    node of Γa nearest to Γb (``extend_from="other-tree"``, the paper's literal reading).
    Inside the distribution area it is accepted; outside, Impedance = distance to the area,
    Acceptance = exp(−Impedance/ℓ), u ~ U(0, Acceptance), accepted iff u > P_m (mutation).
    Whatever the area says, a node outside the bounds or a segment q_near→q_tentative that touches an
    obstacle (inflated by ``clearance``) is rejected (Trapped): no node or segment ever enters one.
Connect
    the accepted node joins Γa with parent q_near.
Reach
    the new node is within one step of the nearest node of Γb and the segment between them is free:
    the planner is done, its path is root(Γ₀) … joint … root(Γ₁).
Swap
    Γa and Γb exchange roles after every iteration.

Planners that are not done after ``max_iterations`` iterations fail (``None`` in the result);
:func:`plan_paths` raises :class:`PlanningError` only if ``require_all`` is set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from learner.area import DistributionArea
from learner.arena import Arena
from learner.errors import PlanningError

__all__ = ["PlanStats", "acceptance_probability", "mutation_accepts", "plan_paths"]

_FAR = 1e9  # coordinate of unused node slots: never the nearest node


def mutation_accepts(
    impedance: np.ndarray,
    uniform: np.ndarray,
    impedance_scale: float = 1.0,
    mutation_probability: float = 0.5,
) -> np.ndarray:
    """Fig. 4's test: Acceptance = exp(−impedance/ℓ); u = uniform·Acceptance ~ U(0, A); accept iff u > P_m."""
    acceptance = np.exp(-np.asarray(impedance, dtype=float) / impedance_scale)
    return np.asarray(uniform) * acceptance > mutation_probability


def acceptance_probability(
    impedance: float, impedance_scale: float = 1.0, mutation_probability: float = 0.5
) -> float:
    """Probability that :func:`mutation_accepts` accepts at this impedance: max(0, 1 − P_m/A)."""
    a = float(np.exp(-impedance / impedance_scale))
    return max(0.0, 1.0 - mutation_probability / a) if a > 0 else 0.0


@dataclass
class PlanStats:
    """Counters of one population generation."""

    iterations: int = 0
    extensions: int = 0
    mutations: int = 0
    trapped: int = 0
    failed: int = 0


def plan_paths(
    arena: Arena,
    start: np.ndarray,
    goal: np.ndarray,
    count: int,
    rng: np.random.Generator,
    *,
    step: float = 0.1,
    area: DistributionArea | None = None,
    impedance_scale: float = 1.0,
    mutation_probability: float = 0.5,
    sigma_rule: str = "std",
    extend_from: str = "sample",
    max_iterations: int = 4000,
    clearance: float = 0.0,
    bias_points: np.ndarray | None = None,
    bias: float = 0.0,
    bias_sigma: float = 0.0,
    require_all: bool = False,
) -> tuple[list[np.ndarray | None], PlanStats]:
    """Run ``count`` PRRT-Connect planners in lockstep; return their node paths (k, m) and counters.

    ``area=None`` is the unconstrained initial generation (only bounds and obstacles apply).
    """
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    m = start.shape[0]
    n_trees = 2 * count
    lo, hi = arena.bounds[:, 0], arena.bounds[:, 1]
    obstacles = arena.has_obstacles
    roots = np.stack((start, goal))
    cap = 256
    nodes = np.full((n_trees, cap, m), _FAR)
    parent = np.full((n_trees, cap), -1, dtype=np.int64)
    nodes[0::2, 0] = start
    nodes[1::2, 0] = goal
    size = np.ones(n_trees, dtype=np.int64)
    kmax = 1
    sigma = np.full(n_trees, float(np.linalg.norm(goal - start)))
    grow = np.zeros(count, dtype=np.int64)
    joint = np.full((count, 2), -1, dtype=np.int64)
    # Closest pair of nodes between the two trees (for extend_from="other-tree").
    pair = np.zeros((count, 2), dtype=np.int64)
    pair_d = np.full(count, float(np.linalg.norm(goal - start)))
    use_bias = bias > 0 and bias_points is not None and len(bias_points) > 0
    active = np.arange(count)
    stats = PlanStats()
    reach_tol = step * (1.0 + 1e-9)
    for _ in range(max_iterations):
        if active.size == 0:
            break
        stats.iterations += 1
        n = active.size
        ga = grow[active]
        ta = 2 * active + ga
        tb = ta ^ 1
        z = rng.standard_normal((n, m))
        u = rng.random(n)
        s = sigma[ta] if sigma_rule == "std" else np.sqrt(sigma[ta])
        q_rand = roots[1 - ga] + s[:, None] * z
        if use_bias:
            pick = rng.random(n) < bias
            k = rng.integers(0, len(bias_points), n)
            jitter = rng.standard_normal((n, m)) * bias_sigma
            q_rand = np.where(pick[:, None], bias_points[k] + jitter, q_rand)
        tree_a = nodes[ta, :kmax]
        rows = np.arange(n)
        if extend_from == "sample":
            diff = tree_a - q_rand[:, None, :]
            near = np.einsum("ijk,ijk->ij", diff, diff).argmin(axis=1)
        else:
            near = pair[active, ga]
        q_near = tree_a[rows, near]
        v = q_rand - q_near
        dist = np.sqrt(np.einsum("ij,ij->i", v, v))
        scale = np.where(dist > step, step / np.where(dist > 0, dist, 1.0), 1.0)
        q_new = q_near + v * scale[:, None]
        ok = (dist > 1e-12) & ((q_new >= lo) & (q_new <= hi)).all(axis=1)
        if area is not None:
            inside, imp = area.query(q_new)
            mutated = ~inside & mutation_accepts(imp, u, impedance_scale, mutation_probability)
            ok &= inside | mutated
        else:
            mutated = np.zeros(n, dtype=bool)
        w = np.flatnonzero(ok)
        if obstacles and w.size:
            w = w[arena.segments_free(q_near[w], q_new[w], clearance)]
        stats.trapped += n - w.size
        if w.size == 0:
            grow[active] ^= 1
            continue
        stats.extensions += w.size
        stats.mutations += int(mutated[w].sum())
        tw = ta[w]
        pos = size[tw]
        if int(pos.max()) + 1 > cap:
            nodes = np.concatenate((nodes, np.full((n_trees, cap, m), _FAR)), axis=1)
            parent = np.concatenate((parent, np.full((n_trees, cap), -1, dtype=np.int64)), axis=1)
            cap *= 2
        qw = q_new[w]
        nodes[tw, pos] = qw
        parent[tw, pos] = near[w]
        size[tw] = pos + 1
        kmax = max(kmax, int(pos.max()) + 1)
        root_o = roots[1 - ga[w]]
        sigma[tw] = np.minimum(sigma[tw], np.sqrt(((qw - root_o) ** 2).sum(axis=1)))
        # Reach: nearest node of the other tree within one step, joined by a free segment.
        tree_b = nodes[tb[w], :kmax]
        diff_b = tree_b - qw[:, None, :]
        d2b = np.einsum("ijk,ijk->ij", diff_b, diff_b)
        jb = d2b.argmin(axis=1)
        db = np.sqrt(d2b[np.arange(w.size), jb])
        if extend_from != "sample":
            better = db < pair_d[active[w]]
            pw = active[w][better]
            pair_d[pw] = db[better]
            pair[pw, ga[w][better]] = pos[better]
            pair[pw, 1 - ga[w][better]] = jb[better]
        reach = db <= reach_tol
        if obstacles and reach.any():
            r = np.flatnonzero(reach)
            reach[r] = arena.segments_free(qw[r], tree_b[r, jb[r]], clearance)
        if reach.any():
            r = np.flatnonzero(reach)
            planners = active[w[r]]
            g = ga[w[r]]
            joint[planners, g] = pos[r]
            joint[planners, 1 - g] = jb[r]
        grow[active] ^= 1
        if reach.any():
            active = active[joint[active, 0] < 0]
    done = joint[:, 0] >= 0
    stats.failed = int((~done).sum())
    if require_all and stats.failed:
        raise PlanningError(
            f"PRRT-Connect: {stats.failed} of {count} planners did not connect start and goal "
            f"within {max_iterations} iterations"
        )
    return _extract(nodes, parent, joint, done), stats


def _extract(
    nodes: np.ndarray, parent: np.ndarray, joint: np.ndarray, done: np.ndarray
) -> list[np.ndarray | None]:
    """Follow parent links from the joint to both roots, all planners at once."""
    count = joint.shape[0]
    chains = []
    for t in (0, 1):
        trees = 2 * np.arange(count) + t
        idx = np.where(done, joint[:, t], -1)
        steps = []
        while (idx >= 0).any():
            steps.append(idx)
            idx = np.where(idx >= 0, parent[trees, np.maximum(idx, 0)], -1)
        chains.append(np.array(steps) if steps else np.zeros((0, count), dtype=np.int64))
    paths: list[np.ndarray | None] = []
    for i in range(count):
        if not done[i]:
            paths.append(None)
            continue
        c0 = chains[0][:, i]
        c1 = chains[1][:, i]
        a = nodes[2 * i, c0[c0 >= 0][::-1]]
        b = nodes[2 * i + 1, c1[c1 >= 0]]
        paths.append(np.concatenate((a, b)))
    return paths
