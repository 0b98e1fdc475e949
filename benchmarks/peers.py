"""Peer methods for ``bench_learner.py``: OMPL's RRT-Connect, CMA-ES over waypoints, a DMP.

All three work on the learner's own objects (``learner.arena.Arena``, ``learner.area.
DistributionArea``, ``learner.demos.Demonstration``) and are scored with the learner's fitness (eq.
1–2, W = I, 100 arc-length points), so a figure here and a learner figure differ only by the method.

- :class:`OmplBand`: ``og.RRTConnect`` (C++) in a 2-D ``RealVectorStateSpace`` over the arena bounds
  whose state validity is "inside the bounds, outside every obstacle, inside the distribution area".
  Two validity callbacks: ``"numpy"`` calls the learner's own ``Arena.points_free`` and
  ``DistributionArea.contains`` on each state (what a straightforward binding costs: numpy per
  call), ``"grid"`` looks the state up in a precomputed flat boolean list of the area's cells (the
  area mask is already intersected with free space at the cell centres), pure-Python arithmetic.
  Either way OMPL pays one Python call per state check: its binding has no C++-side checker for an
  arbitrary region. ``"all"`` (``AllValidStateValidityChecker``) has no Python call at all: the
  planner's floor with no constraint, for reference only.
- :func:`cma_waypoints`: ``cma.CMAEvolutionStrategy`` over the interior waypoints of a polyline
  start→goal (x and y free), fitness = learner fitness − a collision penalty, best-so-far tracked
  per evaluation so one run gives the figure at any smaller budget.
- :func:`dmp_imitate`: a discrete dynamic movement primitive (one-shot imitation of the demo by
  locally weighted regression) with an optional steering-angle obstacle coupling term.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from learner.area import DistributionArea
from learner.arena import Arena, Circle
from learner.demos import Demonstration, resample_arc_length
from learner.fitness import DemoSet, fitness

__all__ = [
    "CmaResult",
    "DmpResult",
    "OmplBand",
    "OmplRun",
    "cma_waypoints",
    "disc_clearance",
    "disc_penetration",
    "dmp_imitate",
    "ompl_available",
]


def ompl_available() -> bool:
    """True if the ``ompl`` Python bindings import."""
    try:
        from ompl import base as _ob  # noqa: F401
        from ompl import geometric as _og  # noqa: F401
    except ImportError:
        return False
    return True


# ---------------------------------------------------------------------------------- OMPL


@dataclass
class OmplRun:
    """The outcome of ``count`` separate RRT-Connect solves."""

    seconds: float
    """Wall time of all solves (and simplifications), ``clear()`` between them, in seconds."""
    paths: list[np.ndarray]
    """The solution paths (k, 2) that were exact solutions."""
    failures: int
    """Solves that returned no exact solution within the time limit."""
    checks: int
    """Python validity-callback calls made (0 for ``"all"``)."""
    solve_seconds: float = 0.0
    """Sum of OMPL's own ``getLastPlanComputationTime`` (the solves alone, callbacks included)."""


class OmplBand:
    """OMPL RRT-Connect start→goal in the arena, restricted to a distribution area.

    ``checker``: ``"numpy"``, ``"grid"`` or ``"all"`` (see the module docstring). ``area=None``
    means the whole free arena (bounds and obstacles only). ``step`` is RRT-Connect's range (the
    learner's Extend length). OMPL's motion checks subdivide each edge at ``resolution`` × the
    space's maximum extent (OMPL's default 0.01, ≈ 0.083 units on the sine's arena).
    """

    def __init__(
        self,
        arena: Arena,
        start: np.ndarray,
        goal: np.ndarray,
        area: DistributionArea | None,
        *,
        checker: str = "grid",
        step: float = 0.1,
        resolution: float = 0.01,
    ) -> None:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        if arena.dim != 2:
            raise ValueError("OmplBand is 2-D only")
        ou.setLogLevel(ou.LOG_ERROR)
        self.arena = arena
        self.area = area
        self.checks = 0
        space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        for k in range(2):
            bounds.setLow(k, float(arena.bounds[k, 0]))
            bounds.setHigh(k, float(arena.bounds[k, 1]))
        space.setBounds(bounds)
        self._space = space
        self._setup = og.SimpleSetup(space)
        if checker == "all":
            self._setup.setStateValidityChecker(
                ob.AllValidStateValidityChecker(self._setup.getSpaceInformation())
            )
        elif checker == "numpy":
            self._setup.setStateValidityChecker(self._numpy_checker())
        elif checker == "grid":
            self._setup.setStateValidityChecker(self._grid_checker())
        else:
            raise ValueError(f"checker must be numpy, grid or all, got {checker!r}")
        self.checker = checker
        si = self._setup.getSpaceInformation()
        si.setStateValidityCheckingResolution(resolution)
        self._start = space.allocState()
        self._goal = space.allocState()
        for k in range(2):
            self._start[k] = float(start[k])
            self._goal[k] = float(goal[k])
        self._setup.setStartAndGoalStates(self._start, self._goal)
        planner = og.RRTConnect(si)
        planner.setRange(step)
        self._setup.setPlanner(planner)
        self._setup.setup()

    def _numpy_checker(self) -> Callable[[object], bool]:
        arena, area = self.arena, self.area
        point = np.zeros((1, 2))

        def valid(state: object) -> bool:
            self.checks += 1
            point[0, 0] = state[0]  # type: ignore[index]
            point[0, 1] = state[1]  # type: ignore[index]
            ok = bool(arena.points_free(point)[0])
            if ok and area is not None:
                ok = bool(area.contains(point)[0])
            return ok

        return valid

    def _grid_checker(self) -> Callable[[object], bool]:
        if self.area is None:
            raise ValueError('checker "grid" needs an area (use "numpy" for the whole arena)')
        grid = self.area.grid
        cells = (self.area.mask & grid.free).ravel().tolist()
        ox, oy = float(grid.origin[0]), float(grid.origin[1])
        inv = 1.0 / grid.cell
        nx, ny = grid.shape
        floor = math.floor

        def valid(state: object) -> bool:
            self.checks += 1
            i = floor((state[0] - ox) * inv)  # type: ignore[index]
            j = floor((state[1] - oy) * inv)  # type: ignore[index]
            return 0 <= i < nx and 0 <= j < ny and cells[i * ny + j]

        return valid

    def plan(self, count: int, *, simplify: bool = False, timeout: float = 1.0) -> OmplRun:
        """``count`` separate solves (``clear()`` before each); optionally ``simplifySolution``."""
        ss = self._setup
        paths: list[np.ndarray] = []
        failures = 0
        checks0 = self.checks
        solve = 0.0
        t0 = time.perf_counter()
        for _ in range(count):
            ss.clear()
            ss.solve(timeout)
            solve += ss.getLastPlanComputationTime()
            if not ss.haveExactSolutionPath():
                failures += 1
                continue
            if simplify:
                ss.simplifySolution()
            path = ss.getSolutionPath()
            n = path.getStateCount()
            paths.append(np.array([[path.getState(i)[0], path.getState(i)[1]] for i in range(n)]))
        seconds = time.perf_counter() - t0
        return OmplRun(seconds, paths, failures, self.checks - checks0, solve)


# ---------------------------------------------------------------------------------- CMA-ES


def _centre_distances(arena: Arena, path: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """Per circle: (radius, distance of its centre to every segment of the path)."""
    out = []
    a, b = path[:-1], path[1:]
    d = b - a
    dd = np.maximum((d * d).sum(axis=1), 1e-300)
    for c in arena.obstacles:
        if isinstance(c, Circle):
            t = np.clip(((c.center - a) * d).sum(axis=1) / dd, 0.0, 1.0)
            out.append((c.radius, np.sqrt(((a + t[:, None] * d - c.center) ** 2).sum(axis=1))))
    return out


def disc_penetration(arena: Arena, path: np.ndarray, margin: float = 0.0) -> float:
    """Sum over segments and circles of max(0, r + margin − distance(centre, segment))."""
    return float(
        sum(np.maximum(r + margin - dist, 0.0).sum() for r, dist in _centre_distances(arena, path))
    )


def disc_clearance(arena: Arena, path: np.ndarray) -> float:
    """Smallest distance from the path to a circle's surface (negative inside; inf: no circle)."""
    gaps = [float((dist - r).min()) for r, dist in _centre_distances(arena, path)]
    return min(gaps) if gaps else math.inf


@dataclass
class CmaResult:
    """The outcome of one CMA-ES run over waypoints."""

    best_path: np.ndarray
    """Best-so-far polyline (waypoints + 2, 2) at the end of the run."""
    fitness: float
    """Learner fitness of ``best_path`` (``learner.fitness.fitness``, no penalty)."""
    collision_free: bool
    """``Arena.segments_free`` on every segment of ``best_path`` (margin 0)."""
    evaluations: int
    seconds: float
    checkpoints: dict[int, tuple[float, bool]] = field(default_factory=dict)
    """Evaluation budget → (fitness, collision-free) of the best-so-far path at that budget."""
    evals_to: dict[float, int | None] = field(default_factory=dict)
    """Fitness level → evaluations until a collision-free path reached it (None: never)."""
    clearance: float = math.inf
    """Smallest distance of ``best_path`` to a disc's surface (:func:`disc_clearance`)."""


def cma_waypoints(
    demo: Demonstration,
    arena: Arena,
    budget: int,
    seed: int,
    *,
    waypoints: int = 10,
    sigma0: float = 0.5,
    popsize: int | None = None,
    penalty: float = 10.0,
    margin: float = 0.0,
    checkpoints: Sequence[int] = (),
    levels: Sequence[float] = (0.95, 0.99),
) -> CmaResult:
    """CMA-ES over ``waypoints`` interior points of a polyline start→goal, ``budget`` evaluations.

    The initial mean is the straight line start→goal (fitness 0.550 on the sine), σ0 = ``sigma0``
    units, popsize ``4 + 3 ln(2·waypoints)`` unless given. Objective (maximised): fitness − (1 if
    any segment touches an obstacle) − ``penalty`` × :func:`disc_penetration`; the step term makes
    any collision-free path beat any colliding one, the depth term gives CMA-ES a gradient out of
    the obstacle. ``margin`` inflates the obstacles for the penalty and for the collision-free
    judgement (0: the obstacles themselves). Evaluations are batched per generation through
    ``DemoSet`` (the same formula as ``learner.fitness.fitness``, which scores the final path).
    """
    import cma

    start, goal = demo.start, demo.goal
    s = np.linspace(0.0, 1.0, waypoints + 2)[1:-1, None]
    x0 = (start + s * (goal - start)).ravel()
    opts: dict[str, object] = {"seed": seed + 1, "verbose": -9, "maxfevals": budget}
    if popsize is not None:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
    demo_set = DemoSet([demo])
    obstacles = arena.has_obstacles
    marks = sorted(set(int(c) for c in checkpoints if 0 < c <= budget))
    found: dict[int, tuple[float, bool]] = {}
    reached: dict[float, int | None] = {lv: None for lv in levels}
    best_obj = -np.inf
    best_path = np.vstack((start, x0.reshape(-1, 2), goal))
    evals = 0
    t0 = time.perf_counter()
    while evals < budget:
        xs = es.ask()
        xs = xs[: budget - evals]
        paths = np.stack([np.vstack((start, np.reshape(x, (-1, 2)), goal)) for x in xs])
        fit, _ = demo_set.evaluate(paths)
        if obstacles:
            free = arena.paths_free(paths, margin)
            pen = np.array([disc_penetration(arena, p, margin) for p in paths])
            obj = fit - (~free) - penalty * pen
        else:
            free = np.ones(len(paths), dtype=bool)
            obj = fit
        for k in range(len(xs)):
            evals += 1
            if obj[k] > best_obj:
                best_obj = float(obj[k])
                best_path = paths[k]
                if free[k]:
                    for lv in levels:
                        if reached[lv] is None and fit[k] >= lv:
                            reached[lv] = evals
            while marks and evals >= marks[0]:
                found[marks.pop(0)] = (
                    fitness(best_path, demo),
                    bool(arena.paths_free(best_path[None], margin)[0]),
                )
        if len(xs) == es.popsize:
            es.tell(xs, (-obj).tolist())
        if es.stop() and evals < budget:
            # Converged early (tolerances): restart around the best path, keep counting.
            restart = opts | {"seed": seed + 1 + evals, "maxfevals": budget - evals}
            es = cma.CMAEvolutionStrategy(best_path[1:-1].ravel(), sigma0 / 4, restart)
    seconds = time.perf_counter() - t0
    return CmaResult(
        best_path=best_path,
        fitness=fitness(best_path, demo),
        collision_free=bool(arena.paths_free(best_path[None], margin)[0]),
        evaluations=evals,
        seconds=seconds,
        checkpoints=found,
        evals_to=reached,
        clearance=disc_clearance(arena, best_path),
    )


# ---------------------------------------------------------------------------------- DMP


@dataclass
class DmpResult:
    """A DMP rollout and its score."""

    path: np.ndarray
    fitness: float
    collision_free: bool
    seconds: float
    gamma: float


def dmp_imitate(
    demo: Demonstration,
    arena: Arena,
    *,
    basis: int = 50,
    gamma: float = 0.0,
    beta: float = 20.0 / math.pi,
    decay: float = 3.0,
    steps: int = 2000,
) -> DmpResult:
    """One-shot imitation with a discrete DMP (Ijspeert et al. 2013), optional obstacle coupling.

    The demo is timed at constant speed along its arc length over τ = 1 s; per dimension
    τ ż = α(β_z(g − y) − z) + f(s), τ ẏ = z, τ ṡ = −α_s s, with f(s) = Σψᵢwᵢ/Σψᵢ · s fitted by
    locally weighted regression (``basis`` Gaussians spaced in time). The forcing term is not
    scaled by g − y0 (the sine's start and goal share y = 0). With ``gamma > 0`` every circle adds
    the steering-angle coupling of Hoffmann et al. (2009), γ R ẏ φ exp(−β φ), weighted by
    exp(−``decay`` × distance to the disc surface): it turns the velocity away from the obstacle.
    Euler integration, ``steps`` steps; the rollout is scored with the learner's fitness.
    """
    t0 = time.perf_counter()
    alpha, beta_z, alpha_s = 25.0, 25.0 / 4.0, 4.0
    n = steps
    dt = 1.0 / (n - 1)
    y_demo = resample_arc_length(demo.points, n)
    yd = np.gradient(y_demo, dt, axis=0)
    ydd = np.gradient(yd, dt, axis=0)
    y0, g = y_demo[0], y_demo[-1]
    t = np.linspace(0.0, 1.0, n)
    s = np.exp(-alpha_s * t)
    centres = np.exp(-alpha_s * np.linspace(0.0, 1.0, basis))
    widths = 1.0 / np.maximum(np.diff(centres, append=centres[-1] * 0.5) ** 2, 1e-12)
    psi = np.exp(-widths[None, :] * (s[:, None] - centres[None, :]) ** 2)  # (n, basis)
    f_target = ydd - alpha * (beta_z * (g - y_demo) - yd)  # (n, 2)
    weights = (
        (psi * s[:, None]).T
        @ f_target
        / np.maximum((psi * (s * s)[:, None]).sum(0), 1e-12)[:, None]
    )  # (basis, 2)
    circles = [o for o in arena.obstacles if isinstance(o, Circle)] if gamma > 0 else []
    y = y0.copy()
    z = yd[0].copy()
    out = np.empty((n, 2))
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    for k in range(n):
        out[k] = y
        ps = psi[k]
        f = (ps @ weights) * s[k] / max(ps.sum(), 1e-12)
        coupling = np.zeros(2)
        for c in circles:
            to_obs = c.center - y
            dist = float(np.linalg.norm(to_obs))
            speed = float(np.linalg.norm(z))
            if speed < 1e-9 or dist < 1e-9:
                continue
            cosphi = float(np.clip(to_obs @ z / (dist * speed), -1.0, 1.0))
            phi = math.acos(cosphi)
            cross = to_obs[0] * z[1] - to_obs[1] * z[0]
            r = rot if cross > 0 else -rot  # rotate the velocity away from the obstacle
            near = math.exp(-decay * max(dist - c.radius, 0.0))
            coupling += gamma * (r @ z) * phi * math.exp(-beta * phi) * near
        zd = alpha * (beta_z * (g - y) - z) + f + coupling
        y = y + z * dt
        z = z + zd * dt
    return DmpResult(
        path=out,
        fitness=fitness(out, demo),
        collision_free=bool(arena.paths_free(out[None])[0]),
        seconds=time.perf_counter() - t0,
        gamma=gamma,
    )
