"""The EDA loop of the paper's Fig. 1, in ``paper`` or ``improved`` mode, deterministic per seed.

1. Generate N paths start→goal with PRRT-Connect and no area constraint; smooth them.
2. Repeat until the termination criterion (``generations``, ``target_fitness``, ``stall``): evaluate
   (eq. 1–2, mean over the demonstrations); select the best M; estimate the distribution area of the
   selected; generate N new paths with PRRT-Connect inside/around it (mutation outside).
3. Return the best path seen.

Improved mode builds each chromosome along the demonstration: sub-goals every ``subgoal_spacing``
of its arc length (moved into free space where the body does not fit), PRRT-Connect between
consecutive ones, the pieces joined and smoothed as one path. So a demonstration may be closed
(start = goal), cross itself, spiral or go round walls. The first area is the demonstration's own
neighbourhood; then the loop adds elitism, an area whose dilation follows the spread of the
selected, Rand_Config biased toward the selected paths, and a gene-level refinement of the
selected chromosomes (a (1+λ) evolution strategy over smooth waypoint perturbations). Near
obstacles the sub-goals follow the fittest path (:func:`_follow`), and a stretch where the
demonstration runs into an obstacle is planned freely in the first generation.

Every path is planned, smoothed and refined in the configuration space: farther than the robot's
radius plus the clearance from every obstacle. The path returned (and reported as ``best_so_far``
each generation) is the fittest selected path that is also smooth, clear of obstacles and crosses
itself no more than the demonstration does; a fitter one that is not is reported as excluded.

One ``numpy.random.Generator`` (seeded by ``seed``) drives everything: the same inputs and seed give
the same result on one machine. The start and the goal are the means of the demonstrations' first
and last points.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from learner import compiled
from learner.area import DistributionArea, Grid
from learner.arena import Arena
from learner.demos import Demonstration, path_length, resample_arc_length, resample_batch
from learner.errors import (
    ArenaFormatError,
    DemoFormatError,
    NoRoomError,
    ParameterError,
    PlanningError,
)
from learner.fitness import DemoSet
from learner.params import LearnerParameters
from learner.prrt import PlanOptions, plan_paths
from learner.smoothing import max_turn_deg, self_crossings, smooth_paths

__all__ = [
    "GenerationSnapshot",
    "GenerationStats",
    "LearnResult",
    "default_arena",
    "generate_paths",
    "learn",
]


@dataclass(frozen=True)
class GenerationStats:
    """Figures of one generation (the first population is generation 1).

    ``best``: the fittest selected path of the generation; ``best_so_far``: the fitness of the path
    :func:`learn` would return now; ``excluded``: why the generation's fittest path is not the one
    returned, when it is fitter ("" otherwise).
    """

    generation: int
    best: float
    mean_selected: float
    mean_population: float
    area_fraction: float
    elapsed_ms: float
    best_so_far: float
    population: int
    excluded: str = ""

    def to_dict(self) -> dict[str, Any]:
        """As a plain dict (the ``learner/generation`` payload fields)."""
        return asdict(self)


@dataclass(frozen=True)
class GenerationSnapshot:
    """One generation as it stands when it ends, for a live view (not kept by :func:`learn`).

    ``population``: the generation's paths (N, R, m); ``best_path``: the path :func:`learn` would
    return now (None until one qualifies); ``area``: the distribution area estimated from the
    generation's selected paths, the one the next generation is sampled from. The arrays belong to
    the loop: copy what outlives the callback.
    """

    stats: GenerationStats
    population: np.ndarray
    best_path: np.ndarray | None
    area: DistributionArea


@dataclass
class LearnResult:
    """The outcome of :func:`learn`; ``clearance``: the smallest distance between the robot's body
    (radius ``parameters.robot_radius``, centred on the path) and an obstacle, in units;
    ``subgoals``: start, sub-goals and goal the last population was planned through;
    ``evaluations``: how many paths were scored (every fitness evaluation counts)."""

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
    clearance: float = math.inf
    subgoals: np.ndarray | None = None
    evaluations: int = 0
    elapsed_s: float = 0.0

    def to_json(self, scale: float | None = None) -> dict[str, Any]:
        """A JSON-serialisable summary; with ``scale`` (m/unit) also ``clearance_m``."""
        out = {
            "best_fitness": self.best_fitness,
            "mean_distance": self.mean_distance,
            "normalised_distance": self.normalised_distance,
            "generations": [g.to_dict() for g in self.history],
            "path": self.best_path.tolist(),
            "collision_free": self.collision_free,
            "clearance": self.clearance if math.isfinite(self.clearance) else None,
            "max_turn_deg": self.max_turn_deg,
            "self_intersecting": self.self_intersecting,
            "parameters": self.parameters.to_dict(),
            "seed": self.seed,
            "evaluations": self.evaluations,
            "elapsed_s": self.elapsed_s,
            "demos": [d.name for d in self.demos],
            "arena": self.arena.to_dict(),
        }
        if scale is not None:
            out["scale"] = scale
            finite = math.isfinite(self.clearance)
            out["clearance_m"] = self.clearance * scale if finite else None
        return out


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


def default_arena(demos: Sequence[Demonstration], room: float = 0.0) -> Arena:
    """The built-in arena if every demo shares the same hint, else the bounding box padded by 10 %
    and ``room`` units per side."""
    hints = [d.arena_bounds for d in demos if d.arena_bounds is not None]
    if len(hints) == len(demos) and all(np.array_equal(h, hints[0]) for h in hints):
        return Arena(hints[0], source=f"{demos[0].name} arena")
    return Arena.around(demos, room=room)


@dataclass
class _Context:
    arena: Arena
    params: LearnerParameters
    margin: float  # every path keeps this distance from obstacles
    options: PlanOptions
    demo_set: DemoSet
    grid: Grid
    rng: np.random.Generator
    subgoals: np.ndarray  # (S + 1, m): start, sub-goals, goal
    at: np.ndarray  # (S + 1,): where each sub-goal sits on a chromosome (point index)
    blocked: np.ndarray  # (S,): the demonstration's stretch between two sub-goals is blocked
    follow: bool  # the sub-goals follow the fittest path (see _follow)
    planner_margin: float  # the sub-goals' distance from obstacles (the planner's margin)
    turn_limit: float
    crossings_allowed: int
    target: np.ndarray  # (R, m): the mean demonstration at the chromosome's points


# The planner keeps this many steps more from obstacles than the paths must: room for smoothing.
_PLAN_EXTRA = 1.0


def _plan_options(p: LearnerParameters, margin: float) -> PlanOptions:
    return PlanOptions(
        step=p.step,
        impedance_scale=p.impedance_scale,
        mutation_probability=p.mutation_probability,
        sigma_rule=p.sigma_rule,
        sigma_distance=p.sigma_distance,
        extend_from=p.extend_from,
        max_iterations=p.max_iterations,
        margin=margin + _PLAN_EXTRA * p.step,
        bias=p.bias if p.improved else 0.0,
    )


def generate_paths(
    arena: Arena,
    start: np.ndarray,
    goal: np.ndarray,
    *,
    params: LearnerParameters | None = None,
    area: DistributionArea | None = None,
    seed: int | np.random.Generator = 0,
) -> np.ndarray:
    """One population: ``params.population`` PRRT-Connect paths start→goal, smoothed, as paper mode
    generates them (``area=None``: the unconstrained first generation). Returns (N', path_points,
    m); every path is collision-free with the body. The entry point for comparing population
    generation with other planners."""
    p = params if params is not None else LearnerParameters()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    margin = p.robot_radius + p.clearance
    options = _plan_options(p, margin)
    raw = plan_paths(
        arena, np.asarray(start), np.asarray(goal), p.population, rng, options, area=area
    )
    if not raw:
        raise PlanningError(f"PRRT-Connect connected none of {p.population} planners")
    paths, valid = smooth_paths(
        raw, arena, length=p.smoothing, points=p.path_points, step=p.step, margin=margin
    )
    return paths[valid]


def _generate(
    ctx: _Context,
    area: DistributionArea | None,
    ell: float,
    guides: np.ndarray | None,
    sigma: float,
    first: bool = False,
) -> np.ndarray:
    """N chromosomes: PRRT-Connect between consecutive sub-goals, joined (a stretch that fewer
    planners connected repeats its pieces), smoothed, kept if clear. In the ``first``
    generation a stretch where the demonstration itself is blocked is planned without the area
    and the guides (both follow the demonstration into the obstacle)."""
    p = ctx.params
    options = PlanOptions(**{**asdict(ctx.options), "impedance_scale": ell, "bias_sigma": sigma})
    sub = ctx.subgoals
    n_seg = len(sub) - 1
    r = p.path_points
    pieces: list[list[np.ndarray]] = []
    for k in range(n_seg):
        span = (int(ctx.at[k]), int(ctx.at[k + 1]))
        free = not (first and ctx.blocked[k])
        got = plan_paths(
            ctx.arena,
            sub[k],
            sub[k + 1],
            p.population,
            ctx.rng,
            options,
            area=area if free else None,
            guides=guides if free else None,
            guide_span=span,
        )
        if not got and area is not None:  # the area leaves no way round: plan without it
            got = plan_paths(ctx.arena, sub[k], sub[k + 1], p.population, ctx.rng, options)
        if not got:
            raise PlanningError(
                f"PRRT-Connect connected none of {p.population} planners from "
                f"{np.round(sub[k], 3).tolist()} to {np.round(sub[k + 1], 3).tolist()} within "
                f"{p.max_iterations} iterations"
            )
        pieces.append(got)
    joined = [
        np.concatenate(
            [pieces[0][j % len(pieces[0])]]
            + [pieces[k][j % len(pieces[k])][1:] for k in range(1, n_seg)]
        )
        for j in range(max(len(g) for g in pieces))
    ]
    paths, valid = smooth_paths(
        joined, ctx.arena, length=p.smoothing, points=r, step=p.step, margin=ctx.margin
    )
    return _ease(ctx, paths[valid], 0.9 * ctx.turn_limit)


# Gene-level refinement (improved mode). After a round a path's step size is multiplied by
# exp(_STEP_GAIN·(1 − q)) if it improved and by exp(−_STEP_GAIN·q) if not, q = 1 − (1 −
# _SUCCESS)^√n for its n offspring: it settles where the path improves in a fraction q of the
# rounds (the 1/5 rule for n = 1).
_STEP_GAIN = 0.5
_SUCCESS = 0.2
_STEP_RANGE = (1e-4, 1.0)
_BUMP_LOG_WIDTH = (math.log(0.02), math.log(0.15))
# The refinement's turn limit (× the returned path's) and the fitness it charges per degree
# beyond it.
_REFINE_LIMIT = 0.99
_TURN_PENALTY = 0.02


def _offspring_counts(count: int, total: int, share: float) -> np.ndarray:
    """Offspring per rank (0 = fittest): ``share`` of ``total`` to the fittest, the rest to the
    others in proportion to count − rank."""
    if count == 1:
        return np.array([total])
    weight = (count - np.arange(count)).astype(float)
    weight[0] = 0.0
    weight *= (1.0 - share) / weight.sum()
    weight[0] = share
    n = np.floor(total * weight + 1e-9).astype(np.int64)
    n[: total - int(n.sum())] += 1
    return n


def _refine(
    ctx: _Context, sel: np.ndarray, fit: np.ndarray, sizes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``refine_steps`` rounds of a (1+λ) evolution strategy per selected path (M, R, m) over
    waypoint moves (sine modes of the arc length, a local Gaussian bump, or a pull of a stretch
    toward the demonstration's points at the same arc length), with (M + λ) replacement of the
    least fit by offspring within the turn limit. An offspring's points closer to an obstacle
    than the margin are pushed out to it (:func:`_push_out`); an offspring that turns more than
    the limit (and its parent) has its corners eased once (:func:`_ease`, round obstacles);
    offspring that still turn more or come within the margin are dropped before scoring. A path
    is compared by its fitness less ``_TURN_PENALTY`` per degree beyond the limit; endpoints
    never move.
    Returns (paths, fitness, step sizes)."""
    p = ctx.params
    if p.refine_steps == 0 or len(sel) == 0:
        return sel, fit, sizes
    sel, fit, sizes = sel.copy(), fit.copy(), sizes.copy()
    count, r, m = sel.shape
    t = np.linspace(0.0, 1.0, r)
    modes = max(p.refine_modes, 2 * (len(ctx.subgoals) - 1))
    k = np.arange(1, modes + 1)
    basis = np.sin(np.pi * k[:, None] * t[None, :]) / k[:, None]
    basis[:, [0, -1]] = 0.0
    taper = np.sin(np.pi * t)
    taper[[0, -1]] = 0.0
    limit = _REFINE_LIMIT * ctx.turn_limit
    bends = compiled.bends(sel)
    score = fit - _TURN_PENALTY * np.maximum(bends - limit, 0.0)
    total = p.refine_offspring * count
    by_rank = _offspring_counts(count, total, p.refine_share)
    target = 1.0 - (1.0 - _SUCCESS) ** np.sqrt(by_rank)
    rng = ctx.rng
    moved = np.zeros(count, dtype=bool)
    for _ in range(p.refine_steps):
        order = np.argsort(-fit, kind="stable")
        n_off = np.empty(count, dtype=np.int64)
        n_off[order] = by_rank
        owner = np.repeat(np.arange(count), n_off)
        step = sizes[owner]
        coef = rng.standard_normal((total, m, modes)) * step[:, None, None]
        # (einsum, not BLAS's matmul: its threads spin against the other work on a shared CPU)
        delta = np.einsum("bk,kr->br", coef.reshape(-1, modes), basis)
        delta = delta.reshape(total, m, r).transpose(0, 2, 1)
        local = np.flatnonzero(rng.random(total) < p.refine_local)
        if local.size:
            centre = rng.random(local.size)
            width = np.exp(rng.uniform(*_BUMP_LOG_WIDTH, local.size))
            bump = np.exp(-0.5 * ((t[None] - centre[:, None]) / width[:, None]) ** 2) * taper
            amp = rng.standard_normal((local.size, m)) * (2.0 * step[local, None])
            delta[local] = bump[:, :, None] * amp[:, None, :]
        pull = np.flatnonzero(rng.random(total) < p.refine_pull)
        if pull.size:  # part of the way toward the demonstration, over a random stretch
            centre = rng.random(pull.size)
            width = np.exp(rng.uniform(_BUMP_LOG_WIDTH[0], 0.0, pull.size))
            bump = np.exp(-0.5 * ((t[None] - centre[:, None]) / width[:, None]) ** 2)
            amount = rng.random(pull.size)[:, None, None] * bump[:, :, None]
            delta[pull] = amount * (ctx.target[None] - sel[owner[pull]])
        cand = sel[owner] + delta
        cand = _push_out(ctx, cand, ctx.margin + 0.01 * p.step)
        b_c = compiled.bends(cand)
        # Round obstacles an offspring sharper than the limit has its corners eased once before
        # it is judged: the fittest paths lie on the turn bound there (the body cannot follow
        # the demonstration), where most moves would otherwise be lost.
        sharp = np.flatnonzero(b_c > np.maximum(limit, bends[owner]))
        if sharp.size and ctx.arena.has_obstacles:
            cand[sharp] = _ease(ctx, cand[sharp], limit, iterations=1)
            b_c[sharp] = compiled.bends(cand[sharp])
        f_c = np.full(total, -np.inf)
        ok = np.flatnonzero(b_c <= np.maximum(limit, bends[owner]))
        ok = ok[ctx.arena.paths_free(cand[ok], ctx.margin)]
        if ok.size:
            f_c[ok] = ctx.demo_set.evaluate(cand[ok])[0]
        s_c = f_c - _TURN_PENALTY * np.maximum(b_c - limit, 0.0)
        # (1+λ): the best offspring of each path replaces it if better (fitness less a penalty
        # per degree beyond the turn limit: a path too sharp to be returned is led to one that
        # is not).
        starts = np.concatenate(([0], np.cumsum(n_off)[:-1]))
        best = np.array(
            [
                s + int(np.argmax(s_c[s : s + n])) if n else -1
                for s, n in zip(starts, n_off, strict=True)
            ]
        )
        improved = (best >= 0) & (s_c[np.maximum(best, 0)] > score)
        won = np.flatnonzero(improved)
        taken = best[won]
        sel[won], fit[won], bends[won] = cand[taken], f_c[taken], b_c[taken]
        score[won] = s_c[taken]
        moved[won] = True
        q = np.empty(count)
        q[order] = target
        sizes = np.clip(
            sizes * np.exp(np.where(improved, _STEP_GAIN * (1 - q), -_STEP_GAIN * q)), *_STEP_RANGE
        )
        # (M + λ): the other scored offspring replace the least fit paths they beat.
        rest = np.isfinite(f_c) & (b_c <= limit)  # only smooth offspring displace other paths
        rest[taken] = False
        ri = np.flatnonzero(rest)
        ri = ri[np.argsort(-f_c[ri], kind="stable")[:count]]
        worst = np.argsort(score, kind="stable")[: ri.size]
        n_rep = int(np.count_nonzero(f_c[ri] > score[worst]))
        if n_rep:
            src, dst = ri[:n_rep], worst[:n_rep]
            inherited = sizes[owner[src]]
            sel[dst], fit[dst], bends[dst], sizes[dst] = cand[src], f_c[src], b_c[src], inherited
            score[dst] = f_c[src]
            moved[dst] = True
    if moved.any():  # keep the waypoints about equally spaced (points move along the polyline)
        idx = np.flatnonzero(moved)
        re = resample_batch(sel[idx], r)
        keep = (compiled.bends(re) <= np.maximum(limit, bends[idx])) & ctx.arena.paths_free(
            re, ctx.margin
        )
        if keep.any():
            sel[idx[keep]] = re[keep]
            fit[idx[keep]] = ctx.demo_set.evaluate(re[keep])[0]
    return sel, fit, sizes


def _why_excluded(ctx: _Context, path: np.ndarray) -> str:
    """ "" if the path may be returned, else why not: too sharp a turn (200-point resampling),
    more self-crossings than the demonstration, or too close to an obstacle."""
    check = resample_arc_length(path, 200)
    turn = max_turn_deg(check)
    if turn > ctx.turn_limit:
        return f"turns {turn:.1f}° > {ctx.turn_limit:.1f}°"
    if path.shape[1] == 2 and self_crossings(check) > ctx.crossings_allowed:
        return "crosses itself"
    if not bool(ctx.arena.paths_free(path[None], ctx.margin)[0]):
        return "too close to an obstacle"
    return ""


def _follow(ctx: _Context, path: np.ndarray) -> None:
    """Move the sub-goals onto ``path`` (the fittest selected chromosome) at their places along
    it, where it keeps the planner's margin: the next population is planned through the fittest
    path's points. Used when the demonstration passes near an obstacle: the body cannot follow
    it there, and the detour shifts every later point of a fit path along its arc length, so
    the demonstration's own points stop being the right anchors. (In free space they are the
    best anchors and stay.)"""
    moved = _push_out(ctx, path[None], ctx.planner_margin + 0.02 * ctx.params.step)[0][ctx.at]
    take = ctx.arena.points_free(moved, ctx.planner_margin)
    take[[0, -1]] = False
    ctx.subgoals[take] = moved[take]


def _subgoals(
    demo: np.ndarray, p: LearnerParameters, grid: Grid, arena: Arena, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Start, sub-goals along the mean demonstration, goal (S + 1, m): at most
    ``subgoal_spacing`` of arc length and 30° of turning apart (so the straight chords between
    them stay close to it); where the body does not fit, the sub-goals are left out and
    PRRT-Connect finds the way round between their neighbours."""
    if p.improved:
        seg = np.linalg.norm(np.diff(demo, axis=0), axis=1)
        heading = np.diff(demo, axis=0)
        cos = (heading[:-1] * heading[1:]).sum(axis=1) / np.maximum(seg[:-1] * seg[1:], 1e-300)
        turn = np.concatenate(([0.0], np.arccos(np.clip(cos, -1.0, 1.0)), [0.0]))
        step = seg / p.subgoal_spacing + 0.5 * (turn[:-1] + turn[1:]) / _SUBGOAL_TURN
        measure = np.concatenate(([0.0], np.cumsum(step)))
        n_seg = max(1, math.ceil(measure[-1]))
        at = np.searchsorted(measure, np.linspace(0.0, measure[-1], n_seg + 1)[1:-1])
        sub = np.vstack((demo[0], demo[at], demo[-1]))
        arc = np.concatenate(([0.0], np.cumsum(seg)))
        frac = np.concatenate(([0.0], arc[at] / arc[-1], [1.0]))
    else:
        sub = np.stack((demo[0], demo[-1]))
        frac = np.array([0.0, 1.0])
    keep = np.concatenate(([True], arena.points_free(sub[1:-1], margin), [True]))
    index = np.round(frac[keep] * (p.path_points - 1)).astype(np.int64)
    return sub[keep], index


_SUBGOAL_TURN = math.radians(20.0)  # the most the demonstration turns between two sub-goals


def _check_room(grid: Grid, points: np.ndarray, margin: float, source: str) -> None:
    """Raise :class:`NoRoomError` if two consecutive points cannot be joined by a way that keeps
    ``margin`` from the obstacles (on the grid), naming the narrowest place of the widest way."""
    dist = grid.obstacle_distance
    idx, _ = grid.cells(points)
    cells = list(zip(*(i.tolist() for i in idx), strict=True))

    def joined(level: float, a: tuple[int, ...], b: tuple[int, ...]) -> tuple[bool, np.ndarray]:
        labels, _ = ndimage.label(dist > level)
        return bool(labels[a] and labels[a] == labels[b]), labels

    for k in range(len(cells) - 1):
        a, b = cells[k], cells[k + 1]
        if joined(margin, a, b)[0]:
            continue
        lo, hi = 0.0, margin
        if not joined(lo, a, b)[0]:
            raise NoRoomError(
                f"{source}: no way from {np.round(points[k], 3).tolist()} to "
                f"{np.round(points[k + 1], 3).tolist()}: not reachable, the obstacles close it off"
            )
        while hi - lo > 0.25 * grid.cell:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if joined(mid, a, b)[0] else (lo, mid)
        _, labels = joined(hi, a, b)
        near_a = ndimage.distance_transform_edt(labels != labels[a])
        near_b = ndimage.distance_transform_edt(labels != labels[b])
        gap = (dist > lo) & (dist <= hi)
        score = np.where(gap, np.maximum(near_a, near_b), np.inf)
        place = grid.centers[np.unravel_index(int(np.argmin(score)), score.shape)]
        raise NoRoomError(
            f"{source}: the robot does not fit: the widest way from "
            f"{np.round(points[k], 3).tolist()} to {np.round(points[k + 1], 3).tolist()} narrows "
            f"to a gap of {2 * lo:.3g} units near {np.round(place, 3).tolist()}; the body needs "
            f"{2 * margin:.3g} (2 × (robot radius + clearance + room to smooth))"
        )


def _mean_demo(demos: list[Demonstration], points: int) -> np.ndarray:
    return np.mean([resample_arc_length(d.points, points) for d in demos], axis=0)


MAX_EXTENT_STEPS = 100_000
"""The arena may span at most this many planner steps per axis: beyond it no plan is feasible
(a tree grows by one step at a time) and the grid and sub-goals would not fit in memory."""


def _check_extent(arena: Arena, step: float) -> None:
    """Refuse an arena (given, or the demonstrations' padded box) too large for the step."""
    with np.errstate(over="ignore"):  # ±1e308 bounds: an infinite extent, refused below
        extent = arena.bounds[:, 1] - arena.bounds[:, 0]
    widest = int(np.argmax(np.where(np.isfinite(extent), extent, np.inf)))
    if not np.isfinite(extent[widest]) or extent[widest] > MAX_EXTENT_STEPS * step:
        raise ArenaFormatError(
            f"{arena.source}: bounds span {float(extent[widest]):.3g} units on axis {widest}, more "
            f"than {MAX_EXTENT_STEPS} planner steps of {step:g} (use smaller units, or a larger "
            f"step: --set step=…)"
        )


def learn(
    demos: Demonstration | Sequence[Demonstration] | np.ndarray,
    arena: Arena | None = None,
    params: LearnerParameters | None = None,
    *,
    seed: int = 0,
    on_generation: Callable[[GenerationStats], None] | None = None,
    on_snapshot: Callable[[GenerationSnapshot], None] | None = None,
) -> LearnResult:
    """Learn a path that imitates the demonstration(s); see the module docstring.

    ``on_generation`` is called after every generation with its :class:`GenerationStats`, then
    ``on_snapshot`` with its :class:`GenerationSnapshot` (its paths and area). Raises
    :class:`~learner.errors.LearnerInputError` for bad input, :class:`~learner.errors.NoRoomError`
    if the body does not fit, :class:`~learner.errors.PlanningError` if PRRT-Connect fails.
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
    _check_extent(arena, p.step)
    start = np.mean([d.start for d in demo_list], axis=0)
    goal = np.mean([d.goal for d in demo_list], axis=0)
    demo = _mean_demo(demo_list, 4 * p.path_points)
    demo[0], demo[-1] = start, goal
    closed = float(np.linalg.norm(goal - start)) <= 1e-9 * path_length(demo)
    if closed and not p.improved:
        raise DemoFormatError(
            "paper mode: start and goal are the same point (a closed demonstration), which the "
            "paper's PRRT-Connect cannot join; use --mode improved"
        )
    arena.validate_endpoints(start, goal, p.robot_radius)
    margin = p.robot_radius + p.clearance
    if not bool(arena.points_free(np.stack((start, goal)), margin + _PLAN_EXTRA * p.step).all()):
        margin = p.robot_radius  # the clearance is dropped where the start or goal is closer
    grid = Grid(arena, p.grid, margin)
    subgoals, at = _subgoals(demo, p, grid, arena, margin + _PLAN_EXTRA * p.step)
    if arena.has_obstacles:
        _check_room(grid, subgoals, margin + _PLAN_EXTRA * p.step, arena.source)
    check = resample_arc_length(demo, 200)
    guide = resample_arc_length(demo, p.path_points)[None]
    ctx_margin = margin + _PLAN_EXTRA * p.step
    ctx = _Context(
        arena=arena,
        params=p,
        margin=margin,
        options=_plan_options(p, margin),
        demo_set=DemoSet(demo_list, p.weights, p.resample_points),
        grid=grid,
        rng=np.random.default_rng(seed),
        subgoals=subgoals.copy(),
        at=at,
        blocked=np.array(
            [
                not arena.points_free(guide[0, at[k] : at[k + 1] + 1], ctx_margin).all()
                for k in range(len(at) - 1)
            ]
        ),
        planner_margin=ctx_margin,
        follow=bool((arena.distances(subgoals) < ctx_margin + p.subgoal_spacing).any()),
        turn_limit=max(p.max_turn, max_turn_deg(check)),
        crossings_allowed=2 * self_crossings(check) if m == 2 else 0,
        target=guide[0],
    )
    envelope = p.envelope
    if p.improved and (closed or ctx.crossings_allowed):
        envelope = "tube"  # filling between the paths of a loop would fill the loop
    area: DistributionArea | None = None
    guides: np.ndarray | None = None
    if p.improved:
        area = DistributionArea.from_paths(guide, grid, dilation=p.demo_band, envelope="tube")
        guides = guide
    ell, dilation = p.impedance_scale, p.dilation
    n_elites = p.selected if p.elites is None else p.elites
    elites, elite_fit, elite_sizes = np.zeros((0, p.path_points, m)), np.zeros(0), np.zeros(0)
    best_path: np.ndarray | None = None
    best_fit = -np.inf
    history: list[GenerationStats] = []
    population = selected = elites
    stall = 0
    for gen in range(1, p.generations + 1):
        t0 = time.perf_counter()
        population = _generate(ctx, area, ell, guides, 0.5 * dilation, first=gen == 1)
        fit, _ = ctx.demo_set.evaluate(population)
        pool = np.concatenate((elites, population))
        pool_fit = np.concatenate((elite_fit, fit))
        pool_sizes = np.concatenate((elite_sizes, np.full(len(population), p.refine_sigma)))
        rank = -pool_fit
        if p.improved:  # paths too sharp to be returned rank after every path smooth enough
            rank = rank + 2.0 * (compiled.bends(pool) > ctx.turn_limit)
        order = np.argsort(rank, kind="stable")[: min(p.selected, len(pool))]
        selected, sel_fit, sel_sizes = pool[order], pool_fit[order], pool_sizes[order]
        if p.improved:
            selected, sel_fit, sel_sizes = _refine(ctx, selected, sel_fit, sel_sizes)
            sharp = compiled.bends(selected) > ctx.turn_limit
            order = np.argsort(2.0 * sharp - sel_fit, kind="stable")
            selected, sel_fit, sel_sizes = selected[order], sel_fit[order], sel_sizes[order]
        excluded = ""
        for i in np.flatnonzero(sel_fit > best_fit):
            why = _why_excluded(ctx, selected[i])
            if why.startswith("turns"):
                smoother = _smoother(ctx, selected[i])
                if smoother is not None:
                    selected[i] = smoother
                    sel_fit[i] = ctx.demo_set.evaluate(smoother[None])[0][0]
                    why = "" if sel_fit[i] > best_fit else "was smoothed"
            if not why:
                best_fit, best_path, stall = float(sel_fit[i]), selected[i].copy(), -1
                break
            if not excluded and why != "was smoothed":
                excluded = f"the fittest ({sel_fit[i]:.3f}) {why}"
        stall += 1
        area_fraction = area.fraction if area is not None else float(grid.free.mean())
        if p.improved and p.tighten > 0:
            spread = float(np.linalg.norm(selected - selected[:1], axis=2).mean())
            top = max(p.dilation, p.min_dilation)
            dilation = float(np.clip(p.tighten * spread, p.min_dilation, top))
            ell = p.impedance_scale * dilation / top
        # The next generation's mutation test accepts nothing beyond ℓ·ln(1/P_m) from the area.
        reach = (
            ell * math.log(1.0 / p.mutation_probability) if p.mutation_probability > 0 else np.inf
        )
        area = DistributionArea.from_paths(
            selected, grid, dilation=dilation, envelope=envelope, reach=reach
        )
        if p.improved:
            elites, elite_fit, elite_sizes = (
                selected[:n_elites],
                sel_fit[:n_elites],
                sel_sizes[:n_elites],
            )
            guides = selected
            if ctx.follow:
                _follow(ctx, selected[0])
        stats = GenerationStats(
            generation=gen,
            best=float(sel_fit[0]),
            mean_selected=float(sel_fit.mean()),
            mean_population=float(fit.mean()) if len(fit) else 0.0,
            area_fraction=area_fraction,
            elapsed_ms=(time.perf_counter() - t0) * 1000.0,
            best_so_far=best_fit if best_path is not None else math.nan,
            population=len(population),
            excluded=excluded,
        )
        history.append(stats)
        if on_generation is not None:
            on_generation(stats)
        if on_snapshot is not None:
            on_snapshot(GenerationSnapshot(stats, population, best_path, area))
        if p.target_fitness is not None and best_fit >= p.target_fitness:
            break
        if p.stall is not None and stall >= p.stall:
            break
    if best_path is None:
        raise PlanningError(
            f"no path met the smoothness bound ({ctx.turn_limit:.1f}° per step) clear of the "
            f"obstacles; {history[-1].excluded}"
        )
    best_path[0], best_path[-1] = start, goal
    final_fit, final_dist = ctx.demo_set.evaluate(best_path[None])
    check = resample_arc_length(best_path, 200)
    return LearnResult(
        best_path=best_path,
        best_fitness=float(final_fit[0]),
        mean_distance=float(final_dist[0]),
        normalised_distance=float(final_dist[0]) / float(np.mean(ctx.demo_set.lengths)),
        history=history,
        collision_free=bool(arena.paths_free(best_path[None], p.robot_radius)[0]),
        parameters=p,
        seed=seed,
        final_population=population,
        final_selected=selected,
        final_area=area,
        arena=arena,
        demos=demo_list,
        max_turn_deg=max_turn_deg(check),
        self_intersecting=bool(m == 2 and self_crossings(check) > 0),
        clearance=arena.clearance(best_path) - p.robot_radius,
        subgoals=ctx.subgoals,
        evaluations=ctx.demo_set.evaluations,
        elapsed_s=time.perf_counter() - t_start,
    )


def _smoother(ctx: _Context, path: np.ndarray) -> np.ndarray | None:
    """The path eased until it meets the turn bound clear of the obstacles, or None."""
    cand = _ease(ctx, path[None], 0.9 * ctx.turn_limit, iterations=60)[0]
    return None if _why_excluded(ctx, cand) else cand


def _push_out(ctx: _Context, paths: np.ndarray, target: float) -> np.ndarray:
    """Paths (B, R, m) whose interior points closer than ``target`` to an obstacle are moved out
    to it along the distance's gradient; a point the move does not clear (a concave corner)
    stays where it was."""
    arena = ctx.arena
    if not arena.has_obstacles:
        return paths
    out = paths.copy()
    inner = out[:, 1:-1].reshape(-1, paths.shape[2])
    d = arena.distances(inner)
    close = np.flatnonzero(d < target)
    if close.size:
        h = 1e-4
        base = inner[close]
        grad = np.stack(
            [arena.distances(base + h * e) - d[close] for e in np.eye(paths.shape[2])], axis=1
        )
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        moved = base + (target - d[close])[:, None] * grad / np.where(norm > 0, norm, np.inf)
        cleared = arena.distances(moved) >= ctx.margin
        inner[close[cleared]] = moved[cleared]
        out[:, 1:-1] = inner.reshape(len(paths), -1, paths.shape[2])
    return out


def _ease(ctx: _Context, paths: np.ndarray, limit: float, iterations: int = 20) -> np.ndarray:
    """Ease the corners sharper than ``limit`` (degrees, :func:`compiled.joint_bends`): each
    round moves the points within five of such a corner halfway to the midpoint of their
    neighbours and resamples the path to equal spacing; then every point closer to an obstacle
    than the margin is pushed back out (:func:`_push_out`: a corner pressed against an obstacle
    becomes an arc round it). A path is changed only if it stays clear and its sharpest turn
    does not grow. Local, so the rest of the path does not shrink as a global low-pass would."""
    out = paths.copy()
    target = ctx.margin + 0.02 * ctx.params.step
    bends = compiled.joint_bends(out)
    active = np.ones(len(out), dtype=bool)  # paths still getting smoother
    for _ in range(iterations):
        sharp = bends > limit
        rows = np.flatnonzero(active & sharp.any(axis=1))
        if rows.size == 0:
            break
        near = ndimage.binary_dilation(sharp[rows], structure=np.ones((1, 11), dtype=bool))
        new = out[rows].copy()
        mid = 0.5 * (new[:, :-2] + new[:, 2:])
        new[:, 1:-1] = np.where(near[:, :, None], 0.5 * (new[:, 1:-1] + mid), new[:, 1:-1])
        new = _push_out(ctx, resample_batch(new, paths.shape[1]), target)
        new_bends = compiled.joint_bends(new)
        ok = ctx.arena.paths_free(new, ctx.margin)
        old_max, new_max = bends[rows].max(axis=1), new_bends.max(axis=1)
        better = ok & (new_max <= old_max)
        out[rows[better]] = new[better]
        bends[rows[better]] = new_bends[better]
        active[rows[~better]] = False  # blocked or worse: leave it
    return out
