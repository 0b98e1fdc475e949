"""PRRT-Connect (paper Figs. 2–4), vectorised: the trees of a whole population grow in lockstep.

Each of the ``count`` planners owns two trees, Γ₀ rooted at the start and Γ₁ at the goal; Γ₀ grows
first. One lockstep iteration advances every unfinished planner by one iteration of Fig. 2:

Rand_Config (Fig. 3)
    q_rand ~ N(root(Γb), Σ²I) with Σ the distance from the growing tree Γa to the other root (the
    smallest distance of any node of Γa to it). ``sigma_rule="std"`` (default) uses Σ as the
    standard deviation, ``"variance"`` as the variance (std √Σ). With ``bias > 0`` (improved mode)
    q_rand is instead, with probability ``bias``, a point of a selected path (``bias_paths``, (M, R,
    m), equally spaced) plus N(0, bias_sigma²), taken just ahead of the growing tree: each tree
    tracks how far along the best selected path it has come (the path index nearest to its nodes)
    and samples within ``bias_window`` points beyond that.
Extend (Fig. 4)
    q_tentative = q_near + step·(q_rand − q_near)/‖q_rand − q_near‖ (or q_rand itself if closer),
    where q_near is the node of Γa nearest to q_rand (``extend_from="sample"``, standard RRT) or the
    node of Γa nearest to Γb (``extend_from="other-tree"``, the paper's literal reading). Inside the
    distribution area it is accepted; outside, Impedance = distance to the area, Acceptance =
    exp(−Impedance/ℓ), u ~ U(0, Acceptance), accepted iff u > P_m (mutation). Whatever the area
    says, a node outside the bounds or a segment q_near→q_tentative that touches an obstacle
    (inflated by ``clearance``) is rejected (Trapped): no node or segment ever enters one.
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
    """Fig. 4's test: A = exp(−impedance/ℓ), u = uniform·A ~ U(0, A), accepted iff u > P_m."""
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
    bias_paths: np.ndarray | None = None,
    bias: float = 0.0,
    bias_sigma: float = 0.0,
    bias_window: int = 10,
    speculation: int = 8,
    needed: int | None = None,
    require_all: bool = False,
) -> tuple[list[np.ndarray | None], PlanStats]:
    """Run ``count`` PRRT-Connect planners in lockstep; return their node paths (k, m) and counters.

    ``area=None`` is the unconstrained initial generation (only bounds and obstacles apply).
    ``needed``: stop as soon as that many planners are done (the others are returned as ``None``);
    planning a few more than needed and keeping the first to finish cuts the straggler tail of the
    lockstep (the slowest planner would otherwise set the time of the whole population).

    Speculative lockstep: one vectorised step evaluates the next ``speculation`` iterations of every
    planner (alternating trees, as Swap does) against the current trees. Up to the first accepted
    extension they are exactly what the sequential algorithm would do, since a Trapped iteration
    changes nothing; the iteration after it grows the other tree, which that extension did not
    change, so it is kept too (its Reach test sees the new node); later ones are discarded and their
    random draws never used. The result is the sequential algorithm's, in far fewer steps.
    """
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    m = start.shape[0]
    n_trees = 2 * count
    spec = max(1, int(speculation))
    lo, hi = arena.bounds[:, 0], arena.bounds[:, 1]
    obstacles = arena.has_obstacles
    roots = np.stack((start, goal))
    cap = 256
    nodes = np.full((n_trees, cap, m), _FAR)
    parent = np.full((n_trees, cap), -1, dtype=np.int64)
    nodes[0::2, 0] = start
    nodes[1::2, 0] = goal
    # Nearest-node searches run in float32 on a transposed copy (half the memory traffic; the
    # nodes themselves stay float64): score = |x|² − 2 x·q, whose argmin is the nearest node.
    nodes_t = np.full((n_trees, m, cap), _FAR, dtype=np.float32)
    norms = np.full((n_trees, cap), m * _FAR * _FAR, dtype=np.float32)
    nodes_t[0::2, :, 0] = start
    nodes_t[1::2, :, 0] = goal
    norms[0::2, 0] = start @ start
    norms[1::2, 0] = goal @ goal
    size = np.ones(n_trees, dtype=np.int64)
    sigma = np.full(n_trees, float(np.linalg.norm(goal - start)))
    grow = np.zeros(count, dtype=np.int64)
    used = np.zeros(count, dtype=np.int64)  # iterations consumed per planner
    joint = np.full((count, 2), -1, dtype=np.int64)
    pair = np.zeros((count, 2), dtype=np.int64)  # closest pair between the trees (other-tree rule)
    pair_d = np.full(count, float(np.linalg.norm(goal - start)))
    use_bias = bias > 0 and bias_paths is not None and len(bias_paths) > 0
    if use_bias:
        assert bias_paths is not None
        guide = bias_paths[0]  # progress is measured along the best selected path
        guide_n = len(guide)
        guide_norms = (guide * guide).sum(axis=1)
        progress = np.where(np.arange(n_trees) % 2 == 0, 0, guide_n - 1)
    keep_second = extend_from == "sample" and spec > 1
    parity = np.arange(spec) & 1
    active = np.arange(count)
    stats = PlanStats()
    reach_tol = step * (1.0 + 1e-9)

    def add(planners: np.ndarray, trees: np.ndarray, q: np.ndarray, near: np.ndarray) -> np.ndarray:
        nonlocal nodes, nodes_t, norms, parent, cap
        pos = size[trees]
        if int(pos.max()) + 1 > cap:
            nodes = np.concatenate((nodes, np.full((n_trees, cap, m), _FAR)), axis=1)
            nodes_t = np.concatenate(
                (nodes_t, np.full((n_trees, m, cap), _FAR, dtype=np.float32)), axis=2
            )
            norms = np.concatenate(
                (norms, np.full((n_trees, cap), m * _FAR * _FAR, dtype=np.float32)), axis=1
            )
            parent = np.concatenate((parent, np.full((n_trees, cap), -1, dtype=np.int64)), axis=1)
            cap *= 2
        nodes[trees, pos] = q
        nodes_t[trees, :, pos] = q
        norms[trees, pos] = (q * q).sum(axis=1)
        parent[trees, pos] = near
        size[trees] = pos + 1
        root_o = roots[1 - (trees & 1)]
        sigma[trees] = np.minimum(sigma[trees], np.sqrt(((q - root_o) ** 2).sum(axis=1)))
        if use_bias:
            nearest = (guide_norms[None, :] - 2.0 * (q @ guide.T)).argmin(axis=1)
            forward = (trees & 1) == 0
            progress[trees] = np.where(
                forward, np.maximum(progress[trees], nearest), np.minimum(progress[trees], nearest)
            )
        return pos

    def reach(
        planners: np.ndarray, trees: np.ndarray, q: np.ndarray, pos: np.ndarray, hide: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reach test of new nodes q (in ``trees``) against the other tree: (hit, nearest index).

        ``hide[r] ≥ 0`` hides that node of the other tree from row r (a node added later in the same
        step, which the sequential algorithm would not have seen yet).
        """
        other = trees ^ 1
        kb = int(size[other].max())
        q32 = q.astype(np.float32)
        d2 = norms[other, :kb] - 2.0 * np.matmul(q32[:, None, :], nodes_t[other, :, :kb])[:, 0]
        hidden = np.flatnonzero(hide >= 0)
        if hidden.size:
            d2[hidden, hide[hidden]] = np.inf
        jb = d2.argmin(axis=1)  # |q|² is common to a row: irrelevant to the argmin
        qb = nodes[other, jb]
        db = np.sqrt(((qb - q) ** 2).sum(axis=1))
        t = trees & 1
        if extend_from != "sample":
            better = db < pair_d[planners]
            pw = planners[better]
            pair_d[pw] = db[better]
            pair[pw, t[better]] = pos[better]
            pair[pw, 1 - t[better]] = jb[better]
        hit = db <= reach_tol
        if obstacles and hit.any():
            r = np.flatnonzero(hit)
            hit[r] = arena.segments_free(q[r], qb[r], clearance)
        return hit, jb

    block = 16
    step_no = 0
    draws: dict[str, np.ndarray] = {}
    while active.size:
        stats.iterations += 1
        n = active.size
        g0 = grow[active]
        trees = 2 * active[:, None] + (g0[:, None] ^ parity[None, :])  # (n, spec)
        t_side = trees & 1
        if step_no % block == 0:
            # Random numbers for the next block of steps in a few calls (all planners, used or not).
            draws["z"] = rng.standard_normal((block, count, spec, m))
            draws["u"] = rng.random((block, count, spec))
            if use_bias:
                assert bias_paths is not None
                draws["pick"] = rng.random((block, count, spec)) < bias
                draws["k"] = rng.integers(0, len(bias_paths), (block, count, spec))
                draws["ahead"] = rng.integers(1, bias_window + 1, (block, count, spec))
        b = step_no % block
        step_no += 1
        every = n == count  # all planners active: views instead of gathers
        z = draws["z"][b] if every else draws["z"][b][active]
        u = draws["u"][b] if every else draws["u"][b][active]
        s = sigma[trees] if sigma_rule == "std" else np.sqrt(sigma[trees])
        q_rand = roots[1 - t_side] + s[..., None] * z
        if use_bias:
            assert bias_paths is not None
            pick = draws["pick"][b] if every else draws["pick"][b][active]
            k = draws["k"][b] if every else draws["k"][b][active]
            ahead = draws["ahead"][b] if every else draws["ahead"][b][active]
            at = progress[trees] + np.where(t_side == 0, ahead, -ahead)
            at = np.clip(at, 0, guide_n - 1)
            q_rand = np.where(pick[..., None], bias_paths[k, at] + bias_sigma * z, q_rand)
        # Nearest node of the growing tree of each candidate iteration.
        q_near = np.empty_like(q_rand)
        near = np.empty((n, spec), dtype=np.int64)
        for par in (0, 1):
            cols = np.flatnonzero(parity == par)
            if cols.size == 0:
                continue
            tr = trees[:, cols[0]]
            if extend_from == "sample":
                kt = int(size[tr].max())
                q = q_rand[:, cols].astype(np.float32)
                score = np.matmul(q, nodes_t[tr, :, :kt])
                score *= -2.0
                score += norms[tr, None, :kt]
                idx = score.argmin(axis=2)
            else:
                idx = np.repeat(pair[active, tr & 1][:, None], cols.size, axis=1)
            near[:, cols] = idx
            q_near[:, cols] = nodes[tr[:, None], idx]
        v = q_rand - q_near
        dist = np.sqrt((v * v).sum(axis=2))
        scale = np.where(dist > step, step / np.where(dist > 0, dist, 1.0), 1.0)
        q_new = q_near + v * scale[..., None]
        ok = (dist > 1e-12) & ((q_new >= lo) & (q_new <= hi)).all(axis=2)
        if area is not None:
            inside, imp = area.query(q_new)
            mutated = ~inside & mutation_accepts(imp, u, impedance_scale, mutation_probability)
            ok &= inside | mutated
        else:
            mutated = np.zeros((n, spec), dtype=bool)
        if obstacles:
            cand = np.flatnonzero(ok)
            if cand.size:
                flat_ok = ok.ravel()
                flat_ok[cand] = arena.segments_free(
                    q_near.reshape(-1, m)[cand], q_new.reshape(-1, m)[cand], clearance
                )
                ok = flat_ok.reshape(n, spec)
        has = ok.any(axis=1)
        j1 = ok.argmax(axis=1)
        consumed = (
            np.where(has, np.minimum(j1 + 2, spec), spec)
            if keep_second
            else np.where(has, j1 + 1, spec)
        )
        # First accepted extension, and the one after it (other tree) when kept.
        w = np.flatnonzero(has)
        accepted = 0
        if w.size:
            c1 = j1[w]
            if keep_second:
                c2 = c1 + 1
                sec = c2 < spec
                sec[sec] = ok[w[sec], np.minimum(c2[sec], spec - 1)]
            else:
                sec = np.zeros(w.size, dtype=bool)
            w2 = w[sec]
            c2 = c1[sec] + 1
            rows_w = np.concatenate((w, w2))
            cols = np.concatenate((c1, c2))
            tr = trees[rows_w, cols]
            q = q_new[rows_w, cols]
            planners = active[rows_w]
            sigma_before = sigma[tr]
            pos = add(planners, tr, q, near[rows_w, cols])
            n1 = w.size
            hide = np.full(rows_w.size, -1, dtype=np.int64)
            hide[np.flatnonzero(sec)] = pos[n1:]  # j1 must not see j2's node
            hit, jb = reach(planners, tr, q, pos, hide)
            hit1 = hit[:n1]
            # A j1 that reaches ends its planner: undo its j2 node (never grown sequentially).
            undo = np.flatnonzero(hit1[sec])
            if undo.size:
                r2 = n1 + undo
                t2, p2 = tr[r2], pos[r2]
                nodes[t2, p2] = _FAR
                nodes_t[t2, :, p2] = _FAR
                norms[t2, p2] = m * _FAR * _FAR
                parent[t2, p2] = -1
                size[t2] = p2
                sigma[t2] = sigma_before[r2]
                hit[r2] = False
                consumed[w2[undo]] -= 1
            kept = np.ones(rows_w.size, dtype=bool)
            if undo.size:
                kept[n1 + undo] = False
            accepted = int(kept.sum())
            stats.extensions += accepted
            stats.mutations += int((mutated[rows_w, cols] & kept).sum())
            if hit.any():
                r = np.flatnonzero(hit)
                side = tr[r] & 1
                joint[planners[r], side] = pos[r]
                joint[planners[r], 1 - side] = jb[r]
        stats.trapped += int(consumed.sum()) - accepted
        used[active] += consumed
        grow[active] ^= consumed & 1
        active = active[(joint[active, 0] < 0) & (used[active] < max_iterations)]
        if needed is not None and int((joint[:, 0] >= 0).sum()) >= needed:
            break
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
