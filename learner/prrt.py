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

How the lockstep is organised (none of this changes what a planner does, only how fast; the
tests compare it with a plain sequential implementation, path for path):

- Speculation: one lockstep step evaluates the next ``speculation`` iterations of every planner
  (alternating trees, as Swap does) against the current trees. Up to the first accepted extension
  they are exactly what the sequential algorithm would do, since a Trapped iteration changes
  nothing; the iteration after it grows the other tree, which that extension did not change, so it
  is kept too; later ones are discarded and their random draws never used. Which iterations are
  kept is read from a precomputed table indexed by the step's accept bits.
- Random numbers come in blocks of 16 steps, one set per planner and iteration of a step, drawn
  only for steps that grow something; an iteration uses the draws of its planner and position.
- One nearest-node search per step: the q_rand of every tree's iterations and the Reach tests of
  the nodes the previous step added go through one batched matmul against the trees, stored as
  rows (x, |x|²), so the score |x|² − 2 x·q (whose argmin is the nearest node) needs no further
  arithmetic. A node's Reach test therefore runs at the start of the next step; a planner that
  reached is done there and that step's iterations of it are dropped, as the sequential algorithm
  would never have run them.
- Area membership and the mutation test are one table lookup per node: the area stores, per grid
  cell, the threshold the uniform draw must exceed
  (:meth:`learner.area.DistributionArea.acceptance_thresholds`).
- Per-step arrays are coordinate-first and tree-last ((m, iterations, trees)): every numpy call
  runs over whole rows instead of looping over (x, y) pairs.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from learner.area import DistributionArea
from learner.arena import Arena
from learner.errors import PlanningError

__all__ = [
    "PlanStats",
    "PlannedBatch",
    "acceptance_probability",
    "mutation_accepts",
    "plan_batch",
    "plan_paths",
]

_BIG = 1e30  # |x|² of an unused node slot: never the nearest node
_MAX_SPECULATION = 12  # the accept-bit tables have 3·2^(2⌈s/2⌉) rows
_BLOCK = 16  # lockstep steps per batch of random draws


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


@dataclass
class PlannedBatch:
    """The paths of the planners that connected, as one padded batch, in planner order.

    ``paths`` (B, R, m): each path from start to goal, padded to R points by repeating the goal;
    ``lengths`` (B,): its number of nodes; ``planners`` (B,): the planner index of each row.
    """

    paths: np.ndarray
    lengths: np.ndarray
    planners: np.ndarray
    count: int

    def as_list(self) -> list[np.ndarray | None]:
        """One entry per planner: its node path (k, m), or None if it did not connect."""
        out: list[np.ndarray | None] = [None] * self.count
        rows = zip(self.planners.tolist(), self.lengths.tolist(), strict=True)
        for row, (i, n) in enumerate(rows):
            out[i] = self.paths[row, :n].copy()
        return out


@functools.lru_cache(maxsize=32)
def _tables(spec: int, keep_second: bool) -> tuple[np.ndarray, ...]:
    """Accept-bit tables of one lockstep step, indexed by (state << 2h) | bits.

    bits: bit s·h + k is set if the k-th iteration of side s in this step is acceptable; iteration c
    of the step grows side state ^ (c & 1) (state 0/1: the side that grows first; 2: stopped).
    Returns (accepted k per side or −1 (rows, 2), iterations consumed (rows,), "is the second kept
    extension" per side (rows, 2), iterations consumed beyond the first accepted one (rows,)).
    """
    h = (spec + 1) // 2
    nb = 2 * h
    rows = 3 << nb
    acc = np.full((rows, 2), -1, dtype=np.int64)
    consumed = np.zeros(rows, dtype=np.int64)
    later = np.zeros((rows, 2), dtype=bool)
    extra = np.zeros(rows, dtype=np.int64)
    for state in (0, 1):
        for bits in range(1 << nb):
            key = (state << nb) | bits
            ok = [bool(bits >> (((state ^ (c & 1)) * h) + (c >> 1)) & 1) for c in range(spec)]
            if not any(ok):
                consumed[key] = spec
                continue
            j1 = ok.index(True)
            acc[key, state ^ (j1 & 1)] = j1 >> 1
            if keep_second:
                consumed[key] = min(j1 + 2, spec)
                extra[key] = consumed[key] - (j1 + 1)
                j2 = j1 + 1
                if j2 < spec and ok[j2]:
                    s2 = state ^ (j2 & 1)
                    acc[key, s2] = j2 >> 1
                    later[key, s2] = True
            else:
                consumed[key] = j1 + 1
    return acc, consumed, later, extra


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
    ``speculation``: iterations evaluated per lockstep step (at most 12; see the module docstring);
    it changes which random draw each iteration uses, never what an iteration does with it.
    """
    batch, stats = plan_batch(
        arena,
        start,
        goal,
        count,
        rng,
        step=step,
        area=area,
        impedance_scale=impedance_scale,
        mutation_probability=mutation_probability,
        sigma_rule=sigma_rule,
        extend_from=extend_from,
        max_iterations=max_iterations,
        clearance=clearance,
        bias_paths=bias_paths,
        bias=bias,
        bias_sigma=bias_sigma,
        bias_window=bias_window,
        speculation=speculation,
        needed=needed,
        require_all=require_all,
    )
    return batch.as_list(), stats


def plan_batch(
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
) -> tuple[PlannedBatch, PlanStats]:
    """:func:`plan_paths`, returning the connected paths as one padded :class:`PlannedBatch`."""
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    m = start.shape[0]
    count = int(count)
    n_trees = 2 * count  # tree t = 2·planner + side; side 0 grows from the start, 1 from the goal
    spec = min(max(1, int(speculation)), _MAX_SPECULATION)
    h = (spec + 1) // 2  # iterations per tree and step
    nb = 2 * h
    keep_second = extend_from == "sample" and spec > 1
    pair_mode = extend_from != "sample"
    tab_acc, tab_consumed, tab_later, tab_extra = _tables(spec, keep_second)
    # Per-step arrays are coordinate-first, tree-last: (m, h, T) and (h, T).
    lo = arena.bounds[:, 0][:, None, None]
    hi = arena.bounds[:, 1][:, None, None]
    obstacles = arena.has_obstacles
    roots = np.stack((start, goal))
    trees = np.arange(n_trees)
    side_t = trees & 1
    root_o = roots[1 - side_t].T.copy()  # (m, T): the root of the other tree
    root_o3 = root_o[:, None, :]
    std_rule = sigma_rule == "std"
    reach_tol2 = (step * (1.0 + 1e-9)) ** 2
    thresholds = None
    if area is not None:
        thresholds = area.acceptance_thresholds(impedance_scale, mutation_probability)
        inv = 1.0 / area.grid.cell
        origin3 = area.grid.origin[:, None, None]
        pstrides3 = area.grid.padded_strides[:, None, None]
    use_bias = bias > 0 and bias_paths is not None and len(bias_paths) > 0
    if use_bias:
        assert bias_paths is not None
        n_bias, guide_n = bias_paths.shape[0], bias_paths.shape[1]
        bias_soa = np.ascontiguousarray(np.asarray(bias_paths, dtype=float).reshape(-1, m).T)
        guide = np.asarray(bias_paths[0], dtype=float)  # progress is measured along the best one
        guide_aug = np.vstack((-2.0 * guide.T, (guide * guide).sum(axis=1)))  # (m + 1, R)
        progress = np.where(side_t == 0, 0, guide_n - 1)
        forward = side_t == 0
        ones_row = np.ones((1, n_trees))
        ahead_sign = np.where(side_t == 0, 1, -1)  # the goal tree walks the path backwards

    # Tree t's slot p: coordinates and |x|² at aug[t, :, p] (the matmul operand, scores
    # |x|² − 2 x·q against query rows (−2q, 1)), its parent slot at parent[t·cap + p]. The slot
    # after a tree's last node may hold scratch coordinates, but its |x|² stays _BIG.
    cap = 128
    aug = np.zeros((n_trees, m + 1, cap))
    aug[:, m] = _BIG
    aug[:, :m, 0] = roots[side_t]
    aug[:, m, 0] = (roots * roots).sum(axis=1)[side_t]
    parent = np.full(n_trees * cap, -1, dtype=np.int64)
    size = np.ones(n_trees, dtype=np.int64)
    sig2 = np.full(n_trees, float(((goal - start) ** 2).sum()))  # Σ², per tree
    state = np.zeros(count, dtype=np.int64)  # side that grows first; 2 = stopped
    used = np.zeros(count, dtype=np.int64)  # iterations consumed per planner
    joint = np.full((count, 2), -1, dtype=np.int64)
    pair = np.zeros(n_trees, dtype=np.int64)  # per tree: its node of the closest pair (other-tree)
    pair_d2 = np.full(count, float(((goal - start) ** 2).sum()))
    # Query rows per tree (coordinate-first; the matmul reads them transposed): [:h] the q_rand of
    # this step's iterations growing it, [h] the Reach test of the node its sibling added in the
    # previous step.
    queries = np.zeros((m + 1, h + 1, n_trees))
    queries[m] = 1.0
    queries_t = queries.transpose(2, 1, 0)
    q_rows = queries[:m, :h]
    reach_rows = queries[:m, h].reshape(m, count, 2)
    pend = np.zeros((m, n_trees))  # the node each tree added in the previous step
    pend_n2 = np.zeros(n_trees)
    pend_valid = np.zeros(n_trees, dtype=bool)
    pend_later = np.zeros(n_trees, dtype=bool)
    pend_key = np.zeros(count, dtype=np.int64)
    hide = np.full(n_trees, -1, dtype=np.int64)
    weights = 1 << (side_t[None, :] * h + np.arange(h)[:, None])  # accept bit of (k, tree)
    cols = 2 * np.arange(h)[:, None]
    idx_base = trees * (h + 1)
    col_base = trees
    n_pend = 0
    n_live = count
    n_done = 0
    ghost_trees: list[np.ndarray] = []  # nodes grown after the node that finished a planner
    ghost_slots: list[np.ndarray] = []
    stats = PlanStats()
    step_no = 0
    planner_t = trees >> 1
    draw_even = np.minimum(cols + side_t, spec - 1) + planner_t * spec  # draw of (k, tree), state 0
    draw_odd = np.minimum(cols + (side_t ^ 1), spec - 1) + planner_t * spec  # state 1
    layout_cap = 0

    def reach(scores: np.ndarray, row: int, j_row: np.ndarray, width: int) -> None:
        """Reach tests of the nodes the previous step added (query row ``row`` of tree t tests
        the node of its sibling): |p − x|² = score + |p|²."""
        nonlocal n_live, n_done
        rows = scores.shape[1]
        d2_row = scores.reshape(-1).take((trees * rows + row) * width + j_row).reshape(count, 2)
        d2_row += pend_n2.reshape(count, 2)[:, ::-1]
        hit_row = (d2_row <= reach_tol2) & pend_valid.reshape(count, 2)[:, ::-1]
        if pair_mode:
            db2 = d2_row[:, ::-1].reshape(-1)
            jb = j_row.reshape(count, 2)[:, ::-1].reshape(-1)
            bt = np.flatnonzero(pend_valid & (db2 < np.repeat(pair_d2, 2)))
            if bt.size:
                pair_d2[bt >> 1] = db2[bt]
                pair[bt] = size[bt] - 1
                pair[bt ^ 1] = jb[bt]
        if hit_row.any():
            n_live, n_done = _reached(
                hit_row[:, ::-1].reshape(-1),
                j_row.reshape(count, 2)[:, ::-1].reshape(-1),
                arena if obstacles else None,
                clearance,
                aug,
                pend,
                pend_valid,
                pend_later,
                pend_key,
                size,
                state,
                used,
                joint,
                tab_extra,
                ghost_trees,
                ghost_slots,
                n_live,
                n_done,
            )

    while n_live or n_pend:
        width = int(size.max()) + 1  # slot width − 1 is free in every tree
        if width + 1 > cap:
            aug, parent = _grow(aug, parent, cap)
            cap *= 2
        if layout_cap != cap:
            layout_cap = cap
            tbase = trees * ((m + 1) * cap)
            aug_flat = aug.reshape(-1)
            coord_off = (np.arange(m) * cap)[:, None]
            own_coords3 = (tbase + coord_off)[:, None, :]  # (m, 1, T): slot 0's coordinates
            own_rows = tbase + (np.arange(m + 1) * cap)[:, None]  # (m + 1, T): slot 0's column
            pbase = trees * cap
        b = step_no % _BLOCK
        if b == 0:
            if n_pend:
                # Settle the Reach tests before drawing a new block: blocks are drawn for steps
                # that grow only, so the stream is consumed as the step-by-step algorithm does.
                np.multiply(pend.reshape(m, count, 2)[:, :, ::-1], -2.0, out=reach_rows)
                scores = np.matmul(queries_t[:, h:], aug[:, :, :width])
                scores[trees, 0, hide] = np.inf
                reach(scores, 0, scores.argmin(axis=2)[:, 0], width)
                n_pend = 0
                if needed is not None and n_done >= needed:
                    break
                if not n_live:
                    continue
            # Random numbers for the next block of steps in a few calls, per planner and
            # iteration of a step (all planners, used or not).
            z_block = rng.standard_normal((_BLOCK, count, spec, m))
            z_block = np.ascontiguousarray(z_block.reshape(_BLOCK, -1, m).transpose(0, 2, 1))
            u_block = rng.random((_BLOCK, count * spec))
            if use_bias:
                pick_block = rng.random((_BLOCK, count * spec)) < bias
                base_block = rng.integers(0, n_bias, (_BLOCK, count * spec)) * guide_n
                ahead_block = rng.integers(1, bias_window + 1, (_BLOCK, count * spec))
        step_no += 1
        stats.iterations += 1
        # Iteration c = 2k + (side ^ state) of a planner's step grows tree side with its k-th
        # query: that iteration's draws.
        draw = np.where(state.take(planner_t) & 1, draw_odd, draw_even)  # (h, T)
        z = z_block[b].take(draw, axis=1)  # (m, h, T)
        s_use = np.sqrt(sig2) if std_rule else np.sqrt(np.sqrt(sig2))
        q_rand = root_o3 + s_use * z
        if use_bias:
            ahead = ahead_block[b].take(draw) * ahead_sign
            at = np.minimum(np.maximum(progress + ahead, 0), guide_n - 1)
            q_bias = bias_soa.take(base_block[b].take(draw) + at, axis=1)
            q_bias += bias_sigma * z
            q_rand = np.where(pick_block[b].take(draw), q_bias, q_rand)
        np.multiply(q_rand, -2.0, out=q_rows)
        if n_pend:
            np.multiply(pend.reshape(m, count, 2)[:, :, ::-1], -2.0, out=reach_rows)
        scores = np.matmul(queries_t, aug[:, :, :width])  # (T, h + 1, width)
        if n_pend:
            # A node the previous step added after the one being tested is not visible to it.
            scores[trees, h, hide] = np.inf
        idx = scores.argmin(axis=2)
        if n_pend:
            reach(scores, h, idx[:, h], width)
            n_pend = 0
            if needed is not None and n_done >= needed:
                break
        if not n_live:
            continue
        # Extend: every planner's iterations of this step, against the current trees.
        near = np.broadcast_to(pair, (h, n_trees)) if pair_mode else idx[:, :h].T
        q_near = aug_flat.take(own_coords3 + near)
        v = q_rand - q_near
        dist = np.sqrt((v * v).sum(axis=0))  # (h, T)
        q_new = q_near + v * (step / np.maximum(dist, step))
        ok = dist > 1e-12
        ok &= np.logical_and.reduce((q_new >= lo) & (q_new <= hi), axis=0)
        if thresholds is not None:
            cells = (((q_new - origin3) * inv).astype(np.int64) * pstrides3).sum(axis=0)
            ok &= u_block[b].take(draw) > thresholds.take(cells, mode="clip")
        if obstacles:
            cand = np.flatnonzero(ok)
            if cand.size:
                ok.reshape(-1)[cand] = arena.segments_free_coords(
                    q_near.reshape(m, -1)[:, cand], q_new.reshape(m, -1)[:, cand], clearance
                )
        if (step_no + 1) * spec > max_iterations:
            # Near the iteration cap: an iteration past it is never run.
            col = cols + (side_t ^ (np.repeat(state, 2) & 1))
            ok &= np.repeat(used, 2) + col < max_iterations
        codes = (ok * weights).sum(axis=0)
        key = (state << nb) | codes[0::2] | codes[1::2]
        acc = tab_acc.take(key, axis=0).reshape(-1)  # per tree: the iteration kept, or −1
        consumed = tab_consumed.take(key)
        grows = acc >= 0
        n_pend = int(np.count_nonzero(grows))
        if n_pend:
            # Every tree writes its candidate into its free slot; only the growing ones make it
            # visible (|x|² ≠ _BIG) and count it (size).
            k = np.maximum(acc, 0)
            q = q_new.reshape(m, -1).take(k * n_trees + col_base, axis=1)  # (m, T)
            q_parent = pair if pair_mode else idx.reshape(-1).take(idx_base + k)
            n2 = (q * q).sum(axis=0)
            aug_flat[own_rows + size] = np.concatenate((q, np.where(grows, n2, _BIG)[None]))
            parent[pbase + size] = q_parent
            size += grows
            dq = q - root_o
            np.minimum(sig2, (dq * dq).sum(axis=0), out=sig2, where=grows)
            if use_bias:
                f = np.flatnonzero(grows)
                q_f = np.concatenate((q.take(f, axis=1), ones_row[:, : f.size]))
                nearest = (q_f.T @ guide_aug).argmin(axis=1)
                cur = progress.take(f)
                progress[f] = np.where(
                    forward.take(f), np.maximum(cur, nearest), np.minimum(cur, nearest)
                )
            pend, pend_n2, pend_valid = q, n2, grows
            pend_later = tab_later.take(key, axis=0).reshape(-1)
            pend_key = key
            hide = np.where(pend_later, size - 1, -1)
        used += consumed
        state ^= consumed & 1
        if (step_no + 1) * spec > max_iterations:
            capped = (state != 2) & (used >= max_iterations)
            if capped.any():
                state[capped] = 2
                n_live -= int(capped.sum())
    done = joint[:, 0] >= 0
    g_trees = np.concatenate(ghost_trees) if ghost_trees else np.zeros(0, dtype=np.int64)
    g_slots = np.concatenate(ghost_slots) if ghost_slots else np.zeros(0, dtype=np.int64)
    stats.extensions = int(size.sum()) - n_trees - g_trees.size
    stats.trapped = int(np.minimum(used, max_iterations).sum()) - stats.extensions
    if thresholds is not None:
        assert area is not None
        slots = np.arange(cap)[None, :]
        grown = (slots >= 1) & (slots < size[:, None])
        gt, gs = np.nonzero(grown)
        stats.mutations = int(_outside(aug[gt, :m, gs], area, thresholds).sum())
        if g_trees.size:
            stats.mutations -= int(_outside(aug[g_trees, :m, g_slots], area, thresholds).sum())
    stats.failed = int((~done).sum())
    if require_all and stats.failed:
        raise PlanningError(
            f"PRRT-Connect: {stats.failed} of {count} planners did not connect start and goal "
            f"within {max_iterations} iterations"
        )
    return _extract(aug, parent, joint, done, cap, m), stats


def _reached(
    hit: np.ndarray,
    jb: np.ndarray,
    arena: Arena | None,
    clearance: float,
    aug: np.ndarray,
    pend: np.ndarray,
    pend_valid: np.ndarray,
    pend_later: np.ndarray,
    pend_key: np.ndarray,
    size: np.ndarray,
    state: np.ndarray,
    used: np.ndarray,
    joint: np.ndarray,
    tab_extra: np.ndarray,
    ghost_trees: list[np.ndarray],
    ghost_slots: list[np.ndarray],
    n_live: int,
    n_done: int,
) -> tuple[int, int]:
    """Finish the planners whose newest node reached the other tree; returns (n_live, n_done).

    ``hit``/``jb`` per tree: its pending node is within a step of node ``jb`` of the sibling tree.
    A handful of planners finish per step: plain Python over them.
    """
    hh = np.flatnonzero(hit)
    if arena is not None:
        # Reach also needs the segment to the other tree free.
        m = pend.shape[0]
        q_b = aug[hh ^ 1, :m, jb[hh]].T
        hh = hh[arena.segments_free_coords(pend[:, hh], q_b, clearance)]
        if hh.size == 0:
            return n_live, n_done
    reaching = set(hh.tolist())
    g_trees: list[int] = []
    g_slots: list[int] = []
    for r in sorted({t >> 1 for t in reaching}):
        t0, t1 = 2 * r, 2 * r + 1
        if t0 in reaching and t1 in reaching:
            # Both reach: the first of the two (in iteration order) ends the planner.
            win = t1 if pend_later[t0] else t0
        else:
            win = t0 if t0 in reaching else t1
        lose = win ^ 1
        if not pend_later[win]:
            # The first node of its step reached: the iterations after it were never run.
            used[r] -= tab_extra[pend_key[r]]
            if pend_valid[lose] and pend_later[lose]:
                g_trees.append(lose)
                g_slots.append(int(size[lose]) - 1)
        joint[r, win & 1] = size[win] - 1
        joint[r, lose & 1] = jb[win]
        if state[r] != 2:
            n_live -= 1
            state[r] = 2
        n_done += 1
    if g_trees:
        ghost_trees.append(np.array(g_trees, dtype=np.int64))
        ghost_slots.append(np.array(g_slots, dtype=np.int64))
    return n_live, n_done


def _outside(points: np.ndarray, area: DistributionArea, thresholds: np.ndarray) -> np.ndarray:
    """Which grown nodes (n, m) lie outside the area (those accepted as mutations)."""
    grid = area.grid
    cells = ((points - grid.origin) * (1.0 / grid.cell)).astype(np.int64) @ grid.padded_strides
    return np.asarray(thresholds.take(cells, mode="clip") >= 0)


def _grow(aug: np.ndarray, parent: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray]:
    """Double the node capacity of every tree."""
    n_trees, rows, _ = aug.shape
    a = np.zeros((n_trees, rows, 2 * cap))
    a[:, rows - 1] = _BIG
    a[:, :, :cap] = aug
    p = np.full((n_trees, 2 * cap), -1, dtype=np.int64)
    p[:, :cap] = parent.reshape(n_trees, cap)
    return a, p.reshape(-1)


def _extract(
    aug: np.ndarray, parent: np.ndarray, joint: np.ndarray, done: np.ndarray, cap: int, m: int
) -> PlannedBatch:
    """Follow parent links from the joint to both roots, all planners at once, into one batch."""
    count = joint.shape[0]
    planners = np.flatnonzero(done)
    nd = planners.size
    if nd == 0:
        empty = np.zeros(0, dtype=np.int64)
        return PlannedBatch(np.zeros((0, 0, m)), empty, empty, count)
    up = np.maximum(parent, 0)  # the root (slot 0) is its own parent here
    chains = []
    for t in (0, 1):
        base = (2 * planners + t) * cap
        idx = joint[planners, t]
        steps = [idx]
        while True:
            for _ in range(8):
                idx = up.take(base + idx)
                steps.append(idx)
            if not idx.any():
                break
        chains.append(np.array(steps))  # (L, B): joint … root, then the root repeated
    len0 = np.count_nonzero(chains[0], axis=0) + 1
    len1 = np.count_nonzero(chains[1], axis=0) + 1
    lengths = len0 + len1
    j = np.arange(int(lengths.max()))[None, :]
    first = j < len0[:, None]  # on the start tree, read from its root outwards
    i0 = np.maximum(len0[:, None] - 1 - j, 0)
    i1 = np.minimum(np.maximum(j - len0[:, None], 0), len(chains[1]) - 1)  # then the goal
    cols = np.arange(nd)[None, :]
    slot = np.where(first, chains[0][i0.T, cols].T, chains[1][i1.T, cols].T)
    tree = 2 * planners[:, None] + ~first
    paths = aug[tree, :m, slot]  # (B, R, m)
    return PlannedBatch(paths, lengths, planners, count)
