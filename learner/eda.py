"""The EDA loop of the paper's Fig. 1, in ``paper`` or ``improved`` mode, deterministic per seed.

1. Generate N paths start→goal with PRRT-Connect and no area constraint; smooth them.
2. Repeat until the termination criterion (``generations``, ``target_fitness``, ``stall``): evaluate
   (eq. 1–2, mean over the demonstrations); select the best M; estimate the distribution area of the
   selected; generate N new paths with PRRT-Connect inside/around it (mutation outside).
3. Return the best path seen.

Improved mode adds, on top of the same loop: elitism (the selected compete with the next
population), an area whose dilation follows the spread of the selected (so it tightens as they
converge), Rand_Config biased toward the selected paths, and a gene-level refinement of the selected
chromosomes: a (1+λ) evolution strategy per path over smooth waypoint perturbations that keeps every
candidate collision-free and smooth (the gene/chromosome mapping the paper's Section IV asks for).

One ``numpy.random.Generator`` (seeded by ``seed``) drives everything: the same inputs and seed give
the same result bit for bit.

The start and the goal are the means of the demonstrations' first and last points.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from learner import accel
from learner.area import DistributionArea, Grid
from learner.arena import Arena
from learner.demos import Demonstration, path_length, resample_arc_length, resample_batch
from learner.errors import ArenaFormatError, DemoFormatError, ParameterError, PlanningError
from learner.fitness import DemoSet, coords, resample_coords
from learner.params import LearnerParameters
from learner.prrt import PlanStats, plan_batch
from learner.smoothing import max_turn_deg, self_intersects, smooth_batch, smooth_paths

__all__ = ["GenerationStats", "LearnResult", "default_arena", "generate_paths", "learn"]


@dataclass(frozen=True)
class GenerationStats:
    """Figures of one generation (the first population is generation 1)."""

    generation: int
    best: float
    mean_selected: float
    mean_population: float
    area_fraction: float
    elapsed_ms: float
    best_so_far: float
    population: int

    def to_dict(self) -> dict[str, Any]:
        """As a plain dict (the ``learner/generation`` payload fields)."""
        return asdict(self)


@dataclass
class LearnResult:
    """The outcome of :func:`learn`."""

    best_path: np.ndarray
    best_fitness: float
    mean_distance: float
    normalised_distance: float
    history: list[GenerationStats]
    collision_free: bool
    parameters: LearnerParameters
    seed: int
    final_population: np.ndarray
    final_selected: np.ndarray
    final_area: DistributionArea | None
    arena: Arena
    demos: list[Demonstration] = field(default_factory=list)
    max_turn_deg: float = 0.0
    self_intersecting: bool = False
    elapsed_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable summary (path as a list of points, history as a list of dicts)."""
        return {
            "best_fitness": self.best_fitness,
            "mean_distance": self.mean_distance,
            "normalised_distance": self.normalised_distance,
            "generations": [g.to_dict() for g in self.history],
            "path": self.best_path.tolist(),
            "collision_free": self.collision_free,
            "max_turn_deg": self.max_turn_deg,
            "self_intersecting": self.self_intersecting,
            "parameters": self.parameters.to_dict(),
            "seed": self.seed,
            "elapsed_s": self.elapsed_s,
            "demos": [d.name for d in self.demos],
            "arena": self.arena.to_dict(),
        }


def _as_demos(demos: object) -> list[Demonstration]:
    if isinstance(demos, Demonstration):
        return [demos]
    if isinstance(demos, np.ndarray):
        return [Demonstration(demos)]
    if isinstance(demos, Sequence) and not isinstance(demos, (str, bytes)):
        out = [d if isinstance(d, Demonstration) else Demonstration(np.asarray(d)) for d in demos]
        if not out:
            raise DemoFormatError("no demonstrations given")
        return out
    raise DemoFormatError(f"not a demonstration: {type(demos).__name__}")


def default_arena(demos: Sequence[Demonstration]) -> Arena:
    """The built-in arena if every demo shares the same hint, else the padded bounding box."""
    hints = [d.arena_bounds for d in demos if d.arena_bounds is not None]
    if len(hints) == len(demos) and all(np.array_equal(h, hints[0]) for h in hints):
        return Arena(hints[0], source=f"{demos[0].name} arena")
    return Arena.around(demos)


@dataclass
class _Context:
    arena: Arena
    start: np.ndarray
    goal: np.ndarray
    params: LearnerParameters
    clearance: float
    demo_set: DemoSet
    grid: Grid
    rng: np.random.Generator


def generate_paths(
    arena: Arena,
    start: np.ndarray,
    goal: np.ndarray,
    *,
    params: LearnerParameters | None = None,
    area: DistributionArea | None = None,
    seed: int | np.random.Generator = 0,
) -> tuple[np.ndarray, PlanStats]:
    """One population: ``params.population`` PRRT-Connect paths, smoothed, as in a generation.

    ``area=None`` is the unconstrained first generation; otherwise build one, for instance
    ``DistributionArea.from_paths(band_paths, Grid(arena, params.grid), dilation=…)``. Returns
    (paths (N', path_points, m), planner counters); every path is collision-free. This is the entry
    point for comparing population generation with other planners.
    """
    p = params if params is not None else LearnerParameters()
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    arena.validate_endpoints(start, goal)
    ends = np.stack((start, goal))
    clearance = p.clearance if bool(arena.points_free(ends, p.clearance).all()) else 0.0
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    ctx = _Context(arena, start, goal, p, clearance, None, None, rng)  # type: ignore[arg-type]
    return generate_population(ctx, area, impedance_scale=p.impedance_scale)


def generate_population(
    ctx: _Context,
    area: DistributionArea | None,
    *,
    impedance_scale: float,
    bias_paths: np.ndarray | None = None,
    bias_sigma: float = 0.0,
) -> tuple[np.ndarray, PlanStats]:
    """N smoothed, collision-free PRRT-Connect paths (N', path_points, m); N' < N if some fail."""
    p = ctx.params
    want = p.population
    planned = want + math.ceil(want * p.oversample)
    batch, stats = plan_batch(
        ctx.arena,
        ctx.start,
        ctx.goal,
        planned,
        ctx.rng,
        step=p.step,
        area=area,
        impedance_scale=impedance_scale,
        mutation_probability=p.mutation_probability,
        sigma_rule=p.sigma_rule,
        sigma_distance=p.sigma_distance,
        extend_from=p.extend_from,
        max_iterations=p.max_iterations,
        clearance=ctx.clearance,
        bias_paths=bias_paths,
        bias=p.bias if (p.improved and bias_paths is not None) else 0.0,
        bias_sigma=bias_sigma,
        speculation=p.speculation,
        needed=want,
    )
    if not len(batch.paths):
        raise PlanningError(
            f"PRRT-Connect connected none of {planned} planners within {p.max_iterations} "
            "iterations (is the goal reachable from the start?)"
        )
    done = batch.paths[:want, : int(batch.lengths[:want].max())]
    paths, valid = smooth_paths(
        done,
        ctx.arena,
        length=p.smoothing,
        points=p.path_points,
        step=p.step,
        rng=ctx.rng,
        shortcut_rounds=p.shortcut_rounds,
        shortcut_window=p.shortcut_window,
        margin=ctx.clearance,
        area=area,
    )
    return paths[valid], stats


def _spread(selected: np.ndarray, points: int) -> float:
    """Mean pointwise distance of the selected paths to the best one (index 0), by arc length."""
    r = resample_coords(coords(selected), points)  # (m, B, points)
    d = r - r[:, :1]
    return float(np.sqrt((d * d).sum(axis=0)).mean())


def _turns(paths: np.ndarray) -> np.ndarray:
    """Largest turn (degrees) of each polyline in a batch (B, R, m)."""
    return _turns_coords(coords(paths))


def _turns_coords(c: np.ndarray) -> np.ndarray:
    """:func:`_turns` of polylines given coordinate-first, (m, B, R)."""
    jit = accel.kernels() if c.shape[2] >= 3 else None
    if jit is not None:
        low = jit.turn_cosines(np.ascontiguousarray(c, dtype=float))
        return np.degrees(np.arccos(np.clip(low, -1.0, 1.0)))
    d = c[:, :, 1:] - c[:, :, :-1]  # (m, B, R−1), np.diff without its wrapper
    n2 = d[0] * d[0]
    for k in range(1, d.shape[0]):
        n2 += d[k] * d[k]
    n = np.sqrt(n2)
    u = d / np.where(n > 0, n, 1.0)
    cos = u[0, :, :-1] * u[0, :, 1:]
    for k in range(1, d.shape[0]):
        cos += u[k, :, :-1] * u[k, :, 1:]
    # arccos is decreasing: the largest turn is at the smallest cosine.
    return np.degrees(np.arccos(np.clip(cos.min(axis=1), -1.0, 1.0)))


# Gene-level refinement (improved mode). The step-size rule: after a round, a path's step size is
# multiplied by exp(_STEP_GAIN·(1 − p)) if the path improved and by exp(−_STEP_GAIN·p) if not, where
# p = 1 − (1 − _SUCCESS)^√n for its n offspring; it settles where the path improves in a fraction p
# of the rounds (the 1/5 rule for n = 1; more offspring per round, a higher target, for the chance
# that the best of n improves grows with n).
_STEP_GAIN = 0.5
_SUCCESS = 0.2
_STEP_RANGE = (1e-4, 1.0)
# Moved paths whose longest segment exceeds this multiple of their shortest are resampled to equal
# spacing (and scored again) at the end of the refinement.
_RESAMPLE_RATIO = 2.0
# Log of the smallest and largest width of a local move (fractions of the path).
_BUMP_LOG_WIDTH = (np.log(0.02), np.log(0.15))


def _bends(c: np.ndarray) -> np.ndarray:
    """Largest turn (degrees) of each polyline given coordinate-first (m, B, R), every joint's turn
    rescaled to the path's mean segment length: the turn it would have on an equally spaced
    resampling, so that bunched points cannot hide a corner (2(1 − cos θ) = θ² to 0.3 % at 10°)."""
    return _bends_lengths(c)[0]


def _bends_lengths(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`_bends`, segment lengths (B, R − 1)) of polylines given coordinate-first (m, B, R);
    the lengths are those :func:`learner.fitness.resample_coords` computes."""
    jit = accel.kernels() if c.shape[2] >= 3 else None
    if jit is not None:
        value, lengths = jit.turn_lengths(np.ascontiguousarray(c, dtype=float))
        return np.degrees(value), lengths
    d = c[:, :, 1:] - c[:, :, :-1]  # (m, B, R−1), np.diff without its wrapper
    n2 = d[0] * d[0]
    dot = d[0, :, :-1] * d[0, :, 1:]
    for k in range(1, d.shape[0]):
        n2 += d[k] * d[k]
        dot += d[k, :, :-1] * d[k, :, 1:]
    n = np.sqrt(n2)
    prod = n[:, :-1] * n[:, 1:]
    mid = n[:, :-1] + n[:, 1:]
    # (θ · 2·mean / (|a| + |b|))² with θ² ≈ 2(1 − cos θ) = 2(|a||b| − a·b)/(|a||b|).
    q = 2.0 * (prod - dot) / np.where(prod > 0, prod * mid * mid, np.inf)
    mean = np.add.reduce(n, axis=1) / n.shape[1]  # (n.mean(axis=1))
    return np.degrees(2.0 * mean * np.sqrt(np.maximum(q.max(axis=1), 0.0))), n


def _allocate(fit: np.ndarray, total: int, share: float) -> np.ndarray:
    """Parent index of each of ``total`` offspring, ascending: ``share`` of them to the fittest
    path, the others to the rest in proportion to count − rank (rounding leftovers go to the
    fittest first)."""
    return _allocate_counts(fit, total, share)[0]


def _allocate_counts(
    fit: np.ndarray, total: int, share: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(:func:`_allocate`, offspring per path, fitness order (stable, fittest first))."""
    count = len(fit)
    order = np.argsort(-fit, kind="stable")
    n = np.empty(count, dtype=np.intp)
    n[order] = _allocation_by_rank(count, total, share)
    return np.repeat(np.arange(count), n), n, order


@functools.lru_cache(maxsize=16)
def _allocation_by_rank(count: int, total: int, share: float) -> np.ndarray:
    """Offspring per rank (0 = fittest) for :func:`_allocate`: they depend on the ranks only."""
    if count == 1:
        n = np.full(1, total, dtype=np.intp)
        n.flags.writeable = False
        return n
    weight = (count - np.arange(count)).astype(float)
    weight[0] = 0.0
    weight *= (1.0 - share) / weight.sum()  # (a sum of integers: exact in any order)
    weight[0] = share
    n = np.floor(total * weight + 1e-9).astype(np.intp)  # (+ 1e-9: exact shares stay whole)
    n[: total - int(n.sum())] += 1
    n.flags.writeable = False
    return n


def _perturbations(
    rng: np.random.Generator,
    sizes: np.ndarray,
    basis: np.ndarray,
    t: np.ndarray,
    taper: np.ndarray,
    local: float,
    m: int,
) -> np.ndarray:
    """Waypoint moves (m, n, R), one per step size in ``sizes`` (n,): a sum of the sine modes in
    ``basis`` (K, R) with N(0, size²) coefficients or, with probability ``local``, a Gaussian bump
    (random centre, width 2–15 % of the path, amplitude N(0, (2·size)²) per coordinate); both are
    exactly 0 at the endpoints."""
    delta, idx, bump, amp = _perturbation_parts(rng, sizes, basis, t, taper, local, m)
    if idx.size:
        delta[:, idx] = bump[None] * amp[:, idx, None]
    return delta


def _perturbation_parts(
    rng: np.random.Generator,
    sizes: np.ndarray,
    basis: np.ndarray,
    t: np.ndarray,
    taper: np.ndarray,
    local: float,
    m: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The draws of :func:`_perturbations`: (sine-mode moves (m, n, R), indices of the local
    moves (L,), their bumps (L, R), amplitudes (m, n)); move ``idx[l]`` is ``bump[l] · amp[:,
    idx[l]]`` instead of its sine-mode move."""
    n = len(sizes)
    coef = rng.standard_normal((m, n, basis.shape[0])) * sizes[None, :, None]
    delta = coef @ basis
    if local > 0:
        is_local = rng.random(n) < local
        centre = rng.random(n)
        width = np.exp(rng.uniform(_BUMP_LOG_WIDTH[0], _BUMP_LOG_WIDTH[1], n))
        amp = rng.standard_normal((m, n)) * (2.0 * sizes)
        idx = np.flatnonzero(is_local)
        if idx.size:
            jit = accel.kernels()
            if jit is not None:
                bump = jit.bump_exponents(t, centre, width, idx)
                np.exp(bump, out=bump)
                bump *= taper
            else:
                z = (t[None, :] - centre[idx, None]) / width[idx, None]
                bump = np.exp(-0.5 * z * z) * taper  # (L, R)
            return delta, idx, bump, amp
        return delta, idx, np.zeros((0, len(t))), amp
    return delta, np.zeros(0, dtype=np.intp), np.zeros((0, len(t))), np.zeros((m, n))


@functools.lru_cache(maxsize=8)
def _refine_modes(r: int, modes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arc-length parameter t (R,), sine modes 1…K over it with amplitude 1/k (K, R), the taper
    sin πt (R,)) of the refinement's perturbations, all exactly 0 at both ends; read-only."""
    t = np.linspace(0.0, 1.0, r)
    k = np.arange(1, modes + 1)
    basis = np.sin(np.pi * k[:, None] * t[None, :]) / k[:, None]  # (K, R)
    basis[:, 0] = basis[:, -1] = 0.0  # endpoints exactly fixed (sin kπ is not exactly 0)
    taper = np.sin(np.pi * t)
    taper[0] = taper[-1] = 0.0
    for a in (t, basis, taper):
        a.flags.writeable = False
    return t, basis, taper


@functools.lru_cache(maxsize=16)
def _success_targets(count: int, total: int, share: float) -> np.ndarray:
    """Target success rate p = 1 − (1 − _SUCCESS)^√n of the step-size rule, per rank (0 =
    fittest), for the offspring counts of :func:`_allocation_by_rank`."""
    target = 1.0 - (1.0 - _SUCCESS) ** np.sqrt(_allocation_by_rank(count, total, share))
    target.flags.writeable = False
    return target


def _refine(
    ctx: _Context,
    selected: np.ndarray,
    fit: np.ndarray,
    step_sizes: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gene-level refinement of the selected paths (M, R, m): ``refine_steps`` rounds of a (1+λ)
    evolution strategy per path over smooth waypoint perturbations, the offspring shared out by
    :func:`_allocate`, with (M + λ) replacement of the least fit (see LearnerParameters).

    Offspring that break the smoothness bound or touch an obstacle are dropped before scoring, so
    every path passed to the fitness is a feasible one; every path it changes is collision-free
    (``Arena.paths_free``), keeps its endpoints exactly and turns (as :func:`_bends` measures) no
    more than ``max_turn`` × 0.9 or than the path it replaced. Returns (paths, fitness, step
    sizes), one per input path, the fitness that of the returned path."""
    p = ctx.params
    if p.refine_steps == 0 or len(selected) == 0:
        return selected, fit, step_sizes
    # Coordinate-first, (m, M, R): every array operation runs over whole rows of points.
    sel = coords(selected)
    fit = fit.copy()
    sizes = step_sizes.copy()
    m, count, r = sel.shape
    t, basis, taper = _refine_modes(r, p.refine_modes)
    limit = p.max_turn * 0.9
    bends = _bends(sel)
    moved = np.zeros(count, dtype=bool)
    total = p.refine_offspring * count
    slots = np.arange(count)
    jit = accel.kernels()
    for _ in range(p.refine_steps):
        if jit is not None:
            _refine_round_compiled(jit, ctx, sel, fit, bends, sizes, moved, basis, t, taper)
            continue
        owner, n_off, rank_order = _allocate_counts(fit, total, p.refine_share)
        cand = sel[:, owner] + _perturbations(
            ctx.rng, sizes[owner], basis, t, taper, p.refine_local, m
        )
        # Feasible first (cheap, and not a fitness evaluation): smooth, then collision-free.
        f_c = np.full(len(owner), -np.inf)
        b_c, seg_c = _bends_lengths(cand)
        idx = np.flatnonzero(b_c <= np.maximum(limit, bends[owner]))
        if idx.size:
            sub = cand if idx.size == len(owner) else cand[:, idx]
            free = ctx.arena.paths_free_coords(sub)
            if not free.all():
                idx, sub = idx[free], sub[:, free]
        if idx.size:
            # (The segment lengths _bends measured are the ones the resampling needs.)
            f_c[idx] = ctx.demo_set.evaluate_coords(sub, seg_c[idx])[0]
        # (1+λ) per path: its fittest offspring replaces it if fitter.
        order = np.lexsort((-f_c, owner))
        first = order[np.minimum(np.searchsorted(owner, slots), len(owner) - 1)]
        improved = (n_off > 0) & (f_c[first] > fit)
        won = np.flatnonzero(improved)
        if won.size:
            src = first[won]
            sel[:, won] = cand[:, src]
            fit[won] = f_c[src]
            bends[won] = b_c[src]
            moved[won] = True
        target = np.empty(count)
        target[rank_order] = _success_targets(count, total, p.refine_share)
        gain = np.where(improved, _STEP_GAIN * (1.0 - target), -_STEP_GAIN * target)
        sizes = np.clip(sizes * np.exp(gain), *_STEP_RANGE)
        # (M + λ): the other feasible offspring replace the least fit paths they beat.
        rest = np.isfinite(f_c)
        rest[first[won]] = False
        ri = np.flatnonzero(rest)
        if ri.size:
            ri = ri[np.argsort(-f_c[ri], kind="stable")[:count]]
            worst = np.argsort(fit, kind="stable")[: ri.size]
            n_rep = int(np.count_nonzero(f_c[ri] > fit[worst]))  # f_c[ri] falls, fit[worst] rises
            if n_rep:
                src, dst = ri[:n_rep], worst[:n_rep]
                inherited = sizes[owner[src]]
                sel[:, dst] = cand[:, src]
                fit[dst] = f_c[src]
                bends[dst] = b_c[src]
                sizes[dst] = inherited
                moved[dst] = True
    if moved.any():
        # Keep the waypoints about equally spaced; resampling only moves points along the polyline.
        idx = np.flatnonzero(moved)
        d = np.diff(sel[:, idx], axis=2)
        seg = np.sqrt((d * d).sum(axis=0))
        idx = idx[seg.max(axis=1) > _RESAMPLE_RATIO * seg.min(axis=1)]
        if idx.size:
            resampled = resample_coords(sel[:, idx], r)
            b_r = _bends(resampled)
            keep = b_r <= np.maximum(limit, bends[idx])
            keep[keep] = accel.paths_free_coords(ctx.arena, resampled[:, keep])
            if keep.any():
                kept = idx[keep]
                sel[:, kept] = resampled[:, keep]
                fit[kept] = ctx.demo_set.evaluate_coords(resampled[:, keep])[0]
    out = jit.points_first(sel) if jit is not None else np.ascontiguousarray(sel.transpose(1, 2, 0))
    return out, fit, sizes


@functools.lru_cache(maxsize=16)
def _step_factors(count: int, total: int, share: float) -> tuple[np.ndarray, np.ndarray]:
    """Step-size factors of the success rule per rank (0 = fittest), (after a success, after a
    failure): exp(_STEP_GAIN·(1 − p)) and exp(−_STEP_GAIN·p); read-only."""
    target = _success_targets(count, total, share)
    up = np.exp(_STEP_GAIN * (1.0 - target))
    down = np.exp(-_STEP_GAIN * target)
    for a in (up, down):
        a.flags.writeable = False
    return up, down


def _refine_round_compiled(
    jit: Any,
    ctx: _Context,
    sel: np.ndarray,
    fit: np.ndarray,
    bends: np.ndarray,
    sizes: np.ndarray,
    moved: np.ndarray,
    basis: np.ndarray,
    t: np.ndarray,
    taper: np.ndarray,
) -> None:
    """One round of :func:`_refine`'s loop on the compiled kernels, in place on ``sel`` (m, M, R),
    ``fit``, ``bends``, ``sizes`` and ``moved``: the same draws and arithmetic as the numpy round
    (offspring built, checked and selected by ``learner.compiled.refine_*``)."""
    p = ctx.params
    m, count, _ = sel.shape
    total = p.refine_offspring * count
    by_rank = _allocation_by_rank(count, total, p.refine_share)
    owner, n_off, rank_order = jit.refine_allocate(fit, by_rank)
    delta, idx, bump, amp = _perturbation_parts(
        ctx.rng, sizes[owner], basis, t, taper, p.refine_local, m
    )
    local_of = np.full(total, -1, dtype=np.int64)
    local_of[idx] = np.arange(idx.size)
    cand, seg, turn, rows = jit.refine_offspring(
        sel, owner, delta, local_of, bump, amp, bends, p.max_turn * 0.9
    )
    if rows.size:
        free = accel.paths_free_coords(ctx.arena, cand)
        if not free.all():
            cand = np.ascontiguousarray(cand[:, free])
            seg, turn, rows = seg[free], turn[free], rows[free]
    f_c = np.full(total, -np.inf)
    if rows.size:
        # (The segment lengths the turn test measured are the ones the resampling needs.)
        f_c[rows] = ctx.demo_set.evaluate_coords(cand, seg)[0]
    up, down = _step_factors(count, total, p.refine_share)
    jit.refine_select(
        sel,
        fit,
        bends,
        sizes,
        moved,
        owner,
        n_off,
        rank_order,
        f_c,
        rows,
        cand,
        turn,
        up,
        down,
        *_STEP_RANGE,
    )


def _first_smooth(
    selected: np.ndarray, fit: np.ndarray, max_turn: float, better_than: float
) -> int | None:
    """Index of the fittest selected path (sorted by fitness) fitter than ``better_than`` that meets
    the smoothness bound on a 200-point resampling and does not cross itself."""
    fitter = np.flatnonzero(fit > better_than)
    if fitter.size == 0:
        return None
    turns = _turns_coords(resample_coords(coords(selected[fitter]), 200))
    for i, turn in zip(fitter, turns, strict=True):
        if turn <= max_turn and (selected.shape[2] != 2 or not self_intersects(selected[i])):
            return int(i)
    return None


def _finalise_path(ctx: _Context, path: np.ndarray) -> np.ndarray:
    """Smooth the returned path further if it breaks the smoothness bound (staying free)."""
    p = ctx.params
    check = resample_arc_length(path, 200)
    if max_turn_deg(check) <= p.max_turn:
        return path
    length = max(p.smoothing, p.step)
    for _ in range(6):
        cand = smooth_batch(resample_batch(path[None], 4 * p.path_points), length)
        cand = resample_batch(cand, p.path_points)
        free = bool(ctx.arena.paths_free(cand)[0])
        if free and max_turn_deg(resample_arc_length(cand[0], 200)) <= p.max_turn:
            return cand[0]
        length *= 1.5
    return path


def learn(
    demos: Demonstration | Sequence[Demonstration] | np.ndarray,
    arena: Arena | None = None,
    params: LearnerParameters | None = None,
    *,
    seed: int = 0,
    on_generation: Callable[[GenerationStats], None] | None = None,
) -> LearnResult:
    """Learn a path that imitates the demonstration(s); see the module docstring.

    ``on_generation`` is called after every generation with its :class:`GenerationStats`. Raises
    :class:`~learner.errors.LearnerInputError` for bad input and
    :class:`~learner.errors.PlanningError` if PRRT-Connect cannot connect start and goal.
    """
    t_start = time.perf_counter()
    p = params if params is not None else LearnerParameters()
    demo_list = _as_demos(demos)
    m = demo_list[0].dim
    for d in demo_list[1:]:
        if d.dim != m:
            raise DemoFormatError(
                f"{d.name}: {d.dim} dimensions, but {demo_list[0].name} has {m}; all must agree"
            )
    if p.weights is not None and len(p.weights) != m:
        raise ParameterError(f"weights: {len(p.weights)} entries, the demonstrations have {m} dims")
    arena = arena if arena is not None else default_arena(demo_list)
    if arena.dim != m:
        raise ArenaFormatError(f"{arena.source}: {arena.dim}-D arena, demonstrations are {m}-D")
    start = np.mean([d.start for d in demo_list], axis=0)
    goal = np.mean([d.goal for d in demo_list], axis=0)
    arena.validate_endpoints(start, goal)
    if np.array_equal(start, goal):
        raise DemoFormatError("start and goal are the same point; nothing to learn")
    ends = np.stack((start, goal))
    clearance = p.clearance if bool(arena.points_free(ends, p.clearance).all()) else 0.0
    rng = np.random.default_rng(seed)
    ctx = _Context(
        arena=arena,
        start=start,
        goal=goal,
        params=p,
        clearance=clearance,
        demo_set=DemoSet(demo_list, p.weights, p.resample_points),
        grid=Grid(arena, p.grid),
        rng=rng,
    )
    m_sel = p.selected
    n_elites = m_sel if p.elites is None else p.elites
    area: DistributionArea | None = None
    ell = p.impedance_scale
    dilation = p.dilation
    elites = np.zeros((0, p.path_points, m))
    elite_fit = np.zeros(0)
    elite_sizes = np.zeros(0)
    bias_paths: np.ndarray | None = None
    best_path: np.ndarray | None = None
    best_fit = -np.inf
    history: list[GenerationStats] = []
    population = elites
    selected = elites
    stall = 0
    free_fraction = float(ctx.grid.free.mean())
    for gen in range(1, p.generations + 1):
        t0 = time.perf_counter()
        population, _stats = generate_population(
            ctx, area, impedance_scale=ell, bias_paths=bias_paths, bias_sigma=0.5 * dilation
        )
        fit, _dist = ctx.demo_set.evaluate(population)
        if p.improved and len(elites):
            pool = np.concatenate((elites, population))
            pool_fit = np.concatenate((elite_fit, fit))
            pool_sizes = np.concatenate((elite_sizes, np.full(len(population), p.refine_sigma)))
        else:
            pool, pool_fit = population, fit
            pool_sizes = np.full(len(population), p.refine_sigma)
        order = np.argsort(-pool_fit, kind="stable")[: min(m_sel, len(pool))]
        selected, sel_fit, sel_sizes = pool[order], pool_fit[order], pool_sizes[order]
        if p.improved:
            selected, sel_fit, sel_sizes = _refine(ctx, selected, sel_fit, sel_sizes)
            order = np.argsort(-sel_fit, kind="stable")
            selected, sel_fit, sel_sizes = selected[order], sel_fit[order], sel_sizes[order]
        gen_best = float(sel_fit[0])
        # The best path returned must be smooth: the fittest selected path that is.
        candidate = _first_smooth(selected, sel_fit, p.max_turn, best_fit)
        if candidate is not None:
            best_fit = float(sel_fit[candidate])
            best_path = selected[candidate].copy()
            stall = 0
        else:
            stall += 1
        area_fraction = area.fraction if area is not None else free_fraction
        # Estimate the distribution area of the selected for the next generation.
        if p.improved and p.tighten > 0:
            spread = _spread(selected, p.resample_points)
            dilation = float(
                np.clip(p.tighten * spread, p.min_dilation, max(p.dilation, p.min_dilation))
            )
            ell = p.impedance_scale * dilation / max(p.dilation, p.min_dilation)
        # The next generation's mutation test accepts nothing beyond ℓ·ln(1/P_m) from the area.
        reach = ell * math.log(1.0 / p.mutation_probability) if p.mutation_probability > 0 else None
        area = DistributionArea.from_paths(
            selected, ctx.grid, dilation=dilation, envelope=p.envelope, reach=reach
        )
        if p.improved:
            elites = selected[:n_elites]
            elite_fit = sel_fit[:n_elites]
            elite_sizes = sel_sizes[:n_elites]
            bias_paths = selected
        stats = GenerationStats(
            generation=gen,
            best=gen_best,
            mean_selected=float(sel_fit.mean()),
            mean_population=float(fit.mean()),
            area_fraction=area_fraction,
            elapsed_ms=(time.perf_counter() - t0) * 1000.0,
            best_so_far=float(best_fit) if best_path is not None else gen_best,
            population=len(population),
        )
        history.append(stats)
        if on_generation is not None:
            on_generation(stats)
        if p.target_fitness is not None and best_fit >= p.target_fitness:
            break
        if p.stall is not None and stall >= p.stall:
            break
    if best_path is None:  # no selected path ever met the smoothness bound: smooth the best one
        best_path = selected[0].copy()
    final = _finalise_path(ctx, best_path)
    final[0], final[-1] = start, goal
    final_fit, final_dist = ctx.demo_set.evaluate(final[None])
    demo_len = float(np.mean([path_length(d.points) for d in demo_list]))
    check = resample_arc_length(final, 200)
    return LearnResult(
        best_path=final,
        best_fitness=float(final_fit[0]),
        mean_distance=float(final_dist[0]),
        normalised_distance=float(final_dist[0]) / demo_len,
        history=history,
        collision_free=bool(arena.paths_free(final[None])[0]),
        parameters=p,
        seed=seed,
        final_population=population,
        final_selected=selected,
        final_area=area,
        arena=arena,
        demos=demo_list,
        max_turn_deg=max_turn_deg(check),
        self_intersecting=self_intersects(check) if m == 2 else False,
        elapsed_s=time.perf_counter() - t_start,
    )
