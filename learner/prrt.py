"""PRRT-Connect (paper Figs. 2–4) for a whole population: compiled, or numpy in lockstep.

:func:`plan_batch` runs the compiled planner of :mod:`learner.compiled` when numba is there (the
planners one after another, one iteration at a time, on the random draws made here) and the
numpy lockstep below otherwise (``backend="numpy"`` forces it); both give the same paths for the
same draws. What follows describes the algorithm and the lockstep.

Each of the ``count`` planners owns two trees, Γ₀ rooted at the start and Γ₁ at the goal; Γ₀ grows
first. One lockstep iteration advances every unfinished planner by one iteration of Fig. 2:

Rand_Config (Fig. 3)
    q_rand ~ N(root(Γb), Σ²I) with Σ the distance from the growing tree Γa to the other root:
    with ``sigma_distance="nearest"`` (default) the smallest distance of any node of Γa to it (Σ
    shrinks as Γa approaches root(Γb)), with ``"root"`` the distance from root(Γa) to root(Γb)
    (the start–goal distance, constant per planner). ``sigma_rule="std"`` (default) uses Σ as the
    standard deviation, ``"variance"`` as the variance (std √Σ), whichever the distance. With
    ``bias > 0`` (improved mode) q_rand is instead, with probability ``bias``, a point of a
    selected path (``bias_paths``, (M, R, m), equally spaced) plus N(0, bias_sigma²), taken just
    ahead of the growing tree: each tree tracks how far along the best selected path it has come
    (the path index nearest to its nodes) and samples within ``bias_window`` points beyond that.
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
  A step gathers them in two takes (floats: z, u, bias_sigma·z; integers: bias point, pick); the
  bias paths are stored padded with bias_window copies of their ends and also reversed, so the
  point "ahead" of a tree is one index (offset of the tree + drawn base), never clipped.
- One nearest-node search per step: the q_rand of every tree's iterations and the Reach tests of
  the nodes the previous step added go through one batched matmul against the trees, stored as
  rows (x, |x|²), so the score |x|² − 2 x·q (whose argmin is the nearest node) needs no further
  arithmetic. A node's Reach test therefore runs at the start of the next step; a planner that
  reached is done there and that step's iterations of it are dropped, as the sequential algorithm
  would never have run them.
- Area membership and the mutation test are one table lookup per node: the area stores, per grid
  cell, the threshold the uniform draw must exceed
  (:meth:`learner.area.DistributionArea.acceptance_thresholds`).
- The step's accept bits of a planner are packed into a key (``np.packbits``); what the step
  does for each key (kept iteration, growth, next state) is read from precomputed tables.
- Per-step arrays are coordinate-first and tree-major ((m, trees, iterations)): every numpy call
  runs over whole rows instead of looping over (x, y) pairs, and a planner's accept bits are
  adjacent.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from learner import accel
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
    """Counters of one population generation.

    ``mutations`` (grown nodes outside the area) is counted when first read: the EDA loop never
    reads it, and counting it means a grid lookup of every node of every tree.
    """

    iterations: int = 0
    extensions: int = 0
    trapped: int = 0
    failed: int = 0
    _mutations: int | Callable[[], int] = field(default=0, repr=False, compare=False)

    @property
    def mutations(self) -> int:
        """Extensions accepted outside the distribution area (Fig. 4's mutations)."""
        if callable(self._mutations):
            self._mutations = self._mutations()
        return self._mutations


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


@functools.lru_cache(maxsize=32)
def _derived_tables(spec: int, keep_second: bool) -> tuple[np.ndarray, ...]:
    """What a step does with the accept bits, per key of :func:`_tables`: the iteration kept per
    side (0 if none, (rows, 2)), whether each side grows ((rows, 2) bool), the planner's state
    after the step ((rows,); 2 stays 2) and its parity per side and iteration ((rows, 2·h) bool,
    h = ⌈spec/2⌉)."""
    acc, consumed, _, _ = _tables(spec, keep_second)
    rows = acc.shape[0]
    state = np.arange(rows) >> (2 * ((spec + 1) // 2))
    new_state = np.where(state == 2, 2, state ^ (consumed & 1))
    parity = np.repeat(((new_state & 1) == 1)[:, None], 2 * ((spec + 1) // 2), axis=1)
    return np.maximum(acc, 0), acc >= 0, new_state, parity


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
    sigma_distance: str = "nearest",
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
    backend: str = "auto",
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
        sigma_distance=sigma_distance,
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
        backend=backend,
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
    sigma_distance: str = "nearest",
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
    backend: str = "auto",
) -> tuple[PlannedBatch, PlanStats]:
    """:func:`plan_paths`, returning the connected paths as one padded :class:`PlannedBatch`.

    ``backend``: "auto" (the compiled planner of :mod:`learner.compiled` when numba is there,
    else the numpy lockstep), "jit" or "numpy"; both give the same paths for the same draws.
    """
    if backend not in ("auto", "jit", "numpy"):
        raise ValueError(f"backend: expected auto, jit or numpy, got {backend!r}")
    if sigma_distance not in ("nearest", "root"):
        raise ValueError(f"sigma_distance: expected nearest or root, got {sigma_distance!r}")
    jit = accel.kernels() if backend != "numpy" else None
    if backend == "jit" and jit is None:
        raise RuntimeError("backend 'jit' needs numba (not importable, or EPUCK_HIL_NO_JIT is set)")
    if jit is not None:
        return _plan_batch_jit(
            jit,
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
            sigma_distance=sigma_distance,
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
    _, tab_consumed, tab_later, tab_extra = _tables(spec, keep_second)
    tab_k, tab_grow, tab_state, tab_par = _derived_tables(spec, keep_second)
    # Per-step arrays are coordinate-first, tree-major: (m, T, h) and (T, h), so that the
    # iterations of one tree (and then of one planner) are adjacent.
    lo = arena.bounds[:, 0][:, None, None]
    hi = arena.bounds[:, 1][:, None, None]
    obstacles = arena.has_obstacles
    roots = np.stack((start, goal))
    trees = np.arange(n_trees)
    side_t = trees & 1
    root_o = roots[1 - side_t].T.copy()  # (m, T): the root of the other tree
    root_o3 = root_o[:, :, None]
    std_rule = sigma_rule == "std"
    sigma_nearest = sigma_distance == "nearest"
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
        bp = np.asarray(bias_paths, dtype=float)
        n_bias, guide_n = bp.shape[0], bp.shape[1]
        # Each path padded with bias_window copies of its ends, so that an index progress ± ahead
        # never leaves its path (no clipping: the clipped index is the same point), then the
        # padded paths reversed: the goal tree walks them forwards. Tree t reads the point
        # ahead of its progress at offset[t] + (base + pad + ahead) of its draw, offset[t] =
        # progress (start tree) or n_bias·padded_n + R − 1 − progress (goal tree).
        pad = int(bias_window)
        padded_n = guide_n + 2 * pad
        padded = np.concatenate(
            (np.repeat(bp[:, :1], pad, axis=1), bp, np.repeat(bp[:, -1:], pad, axis=1)), axis=1
        )
        padded = np.concatenate((padded, padded[:, ::-1]))
        bias_soa = np.ascontiguousarray(padded.reshape(-1, m).T)
        guide = bp[0]  # progress is measured along the best one
        guide_aug = np.vstack((-2.0 * guide.T, (guide * guide).sum(axis=1)))  # (m + 1, R)
        # progress p (the guide index nearest to the tree, the most advanced one: max for the
        # start tree, min for the goal tree) as offset = sign·p + const, which only ever grows.
        near_sign = np.where(side_t == 0, 1, -1)
        near_const = np.where(side_t == 0, 0, n_bias * padded_n + guide_n - 1)
        offset = near_const + near_sign * np.where(side_t == 0, 0, guide_n - 1)
        offset_col = offset[:, None]
        node_rows = np.ones((n_trees, m + 1))  # (q, 1) of each tree's new node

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
    par_t = np.zeros((n_trees, h), dtype=bool)  # per tree (and iteration): its planner's state is 1
    used = np.zeros(count, dtype=np.int64)  # iterations consumed per planner
    joint = np.full((count, 2), -1, dtype=np.int64)
    pair = np.zeros(n_trees, dtype=np.int64)  # per tree: its node of the closest pair (other-tree)
    pair_d2 = np.full(count, float(((goal - start) ** 2).sum()))
    # Query rows per tree (coordinate-first; the matmul reads them transposed): [:h] the q_rand of
    # this step's iterations growing it, [h] the Reach test of the node its sibling added in the
    # previous step.
    queries = np.zeros((m + 1, n_trees, h + 1))
    queries[m] = 1.0
    queries_t = queries.transpose(1, 2, 0)  # (T, h + 1, m + 1)
    q_rows = queries[:m, :, :h]
    reach_rows = queries[:m, :, h].reshape(m, count, 2)
    assert np.shares_memory(reach_rows, queries)  # a view: written in place every step
    pend = np.zeros((m, n_trees))  # the node each tree added in the previous step
    pend_n2 = np.zeros(n_trees)  # its |x|², _BIG if the tree did not grow (never within reach)
    pend_valid = np.zeros(n_trees, dtype=bool)
    pend_later = np.zeros(n_trees, dtype=bool)
    pend_key = np.zeros(count, dtype=np.int64)
    hide = np.full(n_trees, -1, dtype=np.int64)
    cols = 2 * np.arange(h)[None, :]
    sel_base = trees * h  # flat (tree, k) index of k = 0 in the (T, h) arrays
    idx_base = trees * (h + 1)
    reach_base = idx_base + h
    n_pend = 0
    n_live = count
    n_done = 0
    ghost_trees: list[np.ndarray] = []  # nodes grown after the node that finished a planner
    ghost_slots: list[np.ndarray] = []
    stats = PlanStats()
    step_no = 0
    planner_t = (trees >> 1)[:, None]
    draw_even = np.minimum(cols + side_t[:, None], spec - 1) + planner_t * spec  # (T, h), state 0
    draw_odd = np.minimum(cols + (side_t[:, None] ^ 1), spec - 1) + planner_t * spec  # state 1
    packed_keys = nb <= 8
    if not packed_keys:
        weights = 1 << (side_t[:, None] * h + np.arange(h)[None, :])  # accept bit of (tree, k)
    n_float = 2 * m + 1 if use_bias else m + 1  # z, u (and bias_sigma·z) per draw
    layout_cap = 0

    def reach(scores: np.ndarray, row: int, j_row: np.ndarray, width: int) -> None:
        """Reach tests of the nodes the previous step added (query row ``row`` of tree t tests
        the node of its sibling): |p − x|² = score + |p|²."""
        nonlocal n_live, n_done
        rows = scores.shape[1]
        base = reach_base if rows == h + 1 else trees
        d2 = scores.reshape(-1).take(base * width + j_row)
        d2 += pend_n2.reshape(count, 2)[:, ::-1].reshape(-1)  # the sibling's node
        if pair_mode:
            d2_row = d2.reshape(count, 2)
            db2 = d2_row[:, ::-1].reshape(-1)
            jb = j_row.reshape(count, 2)[:, ::-1].reshape(-1)
            bt = np.flatnonzero(pend_valid & (db2 < np.repeat(pair_d2, 2)))
            if bt.size:
                pair_d2[bt >> 1] = db2[bt]
                pair[bt] = size[bt] - 1
                pair[bt ^ 1] = jb[bt]
        if d2.min() > reach_tol2:
            return
        n_live, n_done = _reached(
            (d2 <= reach_tol2).reshape(count, 2)[:, ::-1].reshape(-1),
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
            own_coords3 = (tbase + coord_off)[:, :, None]  # (m, T, 1): slot 0's coordinates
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
            # iteration of a step (all planners, used or not); the per-draw values of a step
            # are gathered in one or two takes: floats (z, u, bias_sigma·z), integers (base
            # index of the bias path, ahead).
            z_block = rng.standard_normal((_BLOCK, count, spec, m))
            f_block = np.empty((_BLOCK, n_float, count * spec))
            f_block[:, :m] = z_block.reshape(_BLOCK, -1, m).transpose(0, 2, 1)
            f_block[:, m] = rng.random((_BLOCK, count * spec))
            if use_bias:
                np.multiply(f_block[:, :m], bias_sigma, out=f_block[:, m + 1 :])
                i_block = np.empty((_BLOCK, 1 + m, count * spec), dtype=np.int64)
                i_block[:, 1] = rng.random((_BLOCK, count * spec)) < bias  # pick, per coordinate
                i_block[:, 2:] = i_block[:, 1:2]
                i_block[:, 0] = rng.integers(0, n_bias, (_BLOCK, count * spec))
                i_block[:, 0] *= padded_n
                i_block[:, 0] += rng.integers(1, bias_window + 1, (_BLOCK, count * spec))
                i_block[:, 0] += pad
        step_no += 1
        stats.iterations += 1
        # Iteration c = 2k + (side ^ state) of a planner's step grows tree side with its k-th
        # query: that iteration's draws.
        draw = np.where(par_t, draw_odd, draw_even)  # (T, h)
        fd = f_block[b].take(draw, axis=1)  # (n_float, T, h)
        z = fd[:m]
        s_use = np.sqrt(sig2) if std_rule else np.sqrt(np.sqrt(sig2))
        q_rand = root_o3 + s_use[:, None] * z
        if use_bias:
            idd = i_block[b].take(draw, axis=1)  # (1 + m, T, h): base + pad + ahead, pick × m
            q_bias = bias_soa.take(idd[0] + offset_col, axis=1)
            q_bias += fd[m + 1 :]
            q_rand = np.where(idd[1:], q_bias, q_rand)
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
        near = np.broadcast_to(pair[:, None], (n_trees, h)) if pair_mode else idx[:, :h]
        q_near = aug_flat.take(own_coords3 + near)
        v = q_rand - q_near
        dist = np.sqrt(np.add.reduce(v * v, axis=0))  # (T, h)
        q_new = q_near + v * (step / np.maximum(dist, step))
        ok = dist > 1e-12
        ok &= np.logical_and.reduce((q_new >= lo) & (q_new <= hi), axis=0)
        if thresholds is not None:
            cells = np.add.reduce(((q_new - origin3) * inv).astype(np.int64) * pstrides3, axis=0)
            ok &= fd[m] > thresholds.take(cells, mode="clip")
        if obstacles:
            cand = np.flatnonzero(ok)
            if cand.size:
                ok.reshape(-1)[cand] = arena.segments_free_coords(
                    q_near.reshape(m, -1)[:, cand], q_new.reshape(m, -1)[:, cand], clearance
                )
        if (step_no + 1) * spec > max_iterations:
            # Near the iteration cap: an iteration past it is never run.
            col = cols + (side_t ^ (np.repeat(state, 2) & 1))[:, None]
            ok &= np.repeat(used, 2)[:, None] + col < max_iterations
        if packed_keys:
            bits = np.packbits(ok.reshape(count, nb), axis=1, bitorder="little")
            key = (state << nb) | bits.reshape(-1)
        else:
            codes = np.add.reduce(ok * weights, axis=1)
            key = (state << nb) | codes[0::2] | codes[1::2]
        grows = tab_grow.take(key, axis=0).reshape(-1)  # per tree: does it grow this step
        consumed = tab_consumed.take(key)
        n_pend = int(np.count_nonzero(grows))
        if n_pend:
            # Every tree writes its candidate into its free slot; only the growing ones make it
            # visible (|x|² ≠ _BIG) and count it (size).
            k = tab_k.take(key, axis=0).reshape(-1)  # the iteration kept (0 if none)
            q = q_new.reshape(m, -1).take(sel_base + k, axis=1)  # (m, T)
            q_parent = pair if pair_mode else idx.reshape(-1).take(idx_base + k)
            qq = q * q
            n2 = np.add.reduce(qq, axis=0)
            pend_n2 = np.where(grows, n2, _BIG)
            aug_flat[own_rows + size] = np.concatenate((q, pend_n2[None]))
            parent[pbase + size] = q_parent
            size += grows
            if sigma_nearest:  # "root": Σ stays the root–root distance
                dq = q - root_o
                dq *= dq
                np.minimum(sig2, np.add.reduce(dq, axis=0), out=sig2, where=grows)
            if use_bias:
                node_rows[:, :m] = q.T
                nearest = (node_rows @ guide_aug).argmin(axis=1) * near_sign
                nearest += near_const
                np.maximum(offset, nearest, out=offset, where=grows)
            pend, pend_valid = q, grows
            pend_later = tab_later.take(key, axis=0).reshape(-1)
            pend_key = key
            hide = np.where(pend_later, size - 1, -1)
        used += consumed
        par_t = tab_par.take(key, axis=0).reshape(n_trees, h)
        state = tab_state.take(key)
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
        stats._mutations = functools.partial(
            _count_mutations, aug, size, g_trees, g_slots, area, thresholds
        )
    stats.failed = int((~done).sum())
    if require_all and stats.failed:
        raise PlanningError(
            f"PRRT-Connect: {stats.failed} of {count} planners did not connect start and goal "
            f"within {max_iterations} iterations"
        )
    return _extract(aug, parent, joint, done, cap, m), stats


def _plan_batch_jit(
    jit: ModuleType,
    arena: Arena,
    start: np.ndarray,
    goal: np.ndarray,
    count: int,
    rng: np.random.Generator,
    *,
    step: float,
    area: DistributionArea | None,
    impedance_scale: float,
    mutation_probability: float,
    sigma_rule: str,
    sigma_distance: str,
    extend_from: str,
    max_iterations: int,
    clearance: float,
    bias_paths: np.ndarray | None,
    bias: float,
    bias_sigma: float,
    bias_window: int,
    speculation: int,
    needed: int | None,
    require_all: bool,
) -> tuple[PlannedBatch, PlanStats]:
    """:func:`plan_batch` on the compiled planner (:mod:`learner.compiled`): the same draws, in
    blocks of 16 steps drawn here, and the same iterations, run by compiled code."""
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    m = start.shape[0]
    count = int(count)
    n_trees = 2 * count
    spec = min(max(1, int(speculation)), _MAX_SPECULATION)
    keep_second = extend_from == "sample" and spec > 1
    roots = np.ascontiguousarray(np.stack((start, goal)))
    use_bias = bias > 0 and bias_paths is not None and len(bias_paths) > 0
    if use_bias:
        assert bias_paths is not None
        bp = np.ascontiguousarray(bias_paths, dtype=float)
        n_bias = bp.shape[0]
        # The largest gap between consecutive points of the guide, a little inflated: the
        # compiled search for the guide point nearest to a node skips what it rules out.
        gaps = np.sqrt((np.diff(bp[0], axis=0) ** 2).sum(axis=1))
        spacing = float(gaps.max()) * (1.0 + 1e-9) + 1e-300 if gaps.size else 1.0
    else:
        spacing = 1.0
        bp = np.zeros((1, 1, m))
        n_bias = 1
    if area is not None:
        thresholds = np.ascontiguousarray(
            area.acceptance_thresholds(impedance_scale, mutation_probability), dtype=float
        )
        origin = np.ascontiguousarray(area.grid.origin, dtype=float)
        inv_cell = 1.0 / area.grid.cell
        pstrides = np.ascontiguousarray(area.grid.padded_strides, dtype=np.int64)
    else:
        thresholds, origin, inv_cell = np.zeros(1), np.zeros(m), 1.0
        pstrides = np.zeros(m, dtype=np.int64)
    geometry = arena.compiled_geometry()
    cap = 128
    nodes = np.zeros((n_trees, cap, m))
    nodes[:, 0] = roots[np.arange(n_trees) & 1]
    parent = np.full((n_trees, cap), -1, dtype=np.int64)
    size = np.ones(n_trees, dtype=np.int64)
    sig2 = np.full(n_trees, float(((goal - start) ** 2).sum()))
    grow = np.zeros(count, dtype=np.int64)
    used = np.zeros(count, dtype=np.int64)
    joint = np.full((count, 2), -1, dtype=np.int64)
    pair = np.zeros(n_trees, dtype=np.int64)
    pair_d2 = np.full(count, float(((goal - start) ** 2).sum()))
    guide_n = bp.shape[1]
    progress = np.where(np.arange(n_trees) & 1, guide_n - 1, 0).astype(np.int64)
    counters = np.zeros(4, dtype=np.int64)  # steps, extensions, mutations, done
    no_bool = np.zeros((1, 1, 1), dtype=bool)
    no_int = np.zeros((1, 1, 1), dtype=np.int64)
    while True:
        if int(size.max()) + _BLOCK > cap:
            grown = np.zeros((n_trees, 2 * cap, m))
            grown[:, :cap] = nodes
            nodes = grown
            grown_p = np.full((n_trees, 2 * cap), -1, dtype=np.int64)
            grown_p[:, :cap] = parent
            parent = grown_p
            cap *= 2
        if not ((joint[:, 0] < 0) & (used < max_iterations)).any():
            break
        z = rng.standard_normal((_BLOCK, count, spec, m))
        u = rng.random((_BLOCK, count, spec))
        if use_bias:
            pick = rng.random((_BLOCK, count, spec)) < bias
            kk = rng.integers(0, n_bias, (_BLOCK, count, spec))
            ahead = rng.integers(1, bias_window + 1, (_BLOCK, count, spec))
        else:
            pick, kk, ahead = no_bool, no_int, no_int
        status = jit.run_block(
            z,
            u,
            pick,
            kk,
            ahead,
            nodes,
            parent,
            size,
            sig2,
            grow,
            used,
            joint,
            pair,
            pair_d2,
            progress,
            counters,
            roots,
            float(step),
            int(max_iterations),
            spec,
            keep_second,
            extend_from != "sample",
            sigma_rule == "std",
            sigma_distance == "nearest",
            use_bias,
            bp,
            float(bias_sigma),
            spacing,
            thresholds,
            origin,
            inv_cell,
            pstrides,
            area is not None,
            geometry,
            float(clearance),
            -1 if needed is None else int(needed),
        )
        if status:
            break
    stats = PlanStats()
    stats.iterations = int(counters[0])
    stats.extensions = int(counters[1])
    stats._mutations = int(counters[2])
    stats.trapped = int(np.minimum(used, max_iterations).sum()) - stats.extensions
    done = joint[:, 0] >= 0
    stats.failed = int((~done).sum())
    if require_all and stats.failed:
        raise PlanningError(
            f"PRRT-Connect: {stats.failed} of {count} planners did not connect start and goal "
            f"within {max_iterations} iterations"
        )
    paths, lengths, planners = jit.extract(nodes, parent, joint)
    return PlannedBatch(paths, lengths, planners, count), stats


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


def _count_mutations(
    aug: np.ndarray,
    size: np.ndarray,
    g_trees: np.ndarray,
    g_slots: np.ndarray,
    area: DistributionArea,
    thresholds: np.ndarray,
) -> int:
    """Grown nodes (slots 1 … size − 1 of each tree, less the ghosts) outside the area."""
    m = aug.shape[1] - 1
    slots = np.arange(aug.shape[2])[None, :]
    gt, gs = np.nonzero((slots >= 1) & (slots < size[:, None]))
    count = int(_outside(aug[gt, :m, gs], area, thresholds).sum())
    if g_trees.size:
        count -= int(_outside(aug[g_trees, :m, g_slots], area, thresholds).sum())
    return count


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
    # Parent links as flat indices tree·cap + slot (a root, slot 0, is its own parent here),
    # followed from both ends of every joint at once: row i of ``chain`` is the i-th ancestor.
    n_trees = aug.shape[0]
    up = np.maximum(parent, 0)
    up += np.repeat(np.arange(n_trees) * cap, cap)
    roots = np.concatenate((2 * planners, 2 * planners + 1)) * cap
    idx = roots + np.concatenate((joint[planners, 0], joint[planners, 1]))
    rows = [idx]
    while True:
        for _ in range(8):
            idx = up.take(idx)
            rows.append(idx)
        if (idx == roots).all():
            break
    chain = np.array(rows)  # (L, 2B): joint … root, then the root repeated
    depth = np.count_nonzero(chain != roots, axis=0)
    len0, len1 = depth[:nd] + 1, depth[nd:] + 1
    lengths = len0 + len1
    j = np.arange(int(lengths.max()))[None, :]
    first = j < len0[:, None]  # on the start tree, read from its root outwards, then the goal's
    row = np.where(first, len0[:, None] - 1 - j, np.minimum(j - len0[:, None], len(rows) - 1))
    col = np.arange(nd)[:, None] + np.where(first, 0, nd)
    node = chain.reshape(-1).take(np.maximum(row, 0) * (2 * nd) + col)  # flat tree·cap + slot
    tree = node // cap
    offset = node + tree * (m * cap)  # flat index of its first coordinate in aug
    paths = aug.reshape(-1).take(offset[:, :, None] + np.arange(m) * cap)  # (B, R, m)
    return PlannedBatch(paths, lengths, planners, count)
