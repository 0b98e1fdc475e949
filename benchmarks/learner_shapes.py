"""The learner on demonstrations of every kind, with a body, beside CMA-ES at equal evaluations.

Run: ``.venv/bin/python benchmarks/learner_shapes.py [--seeds 5] [--only NAME …] [--no-cma]
[--cma-free]`` (CMA-ES runs on the shapes with obstacles, and on the others with ``--cma-free``).

Shapes (demonstration units, 0.05 m each; the robot is the e-puck, radius 0.037 m = 0.74 units,
plus the learner's clearance 0.05 units):

- free space: ``circle`` (closed), ``figure-eight`` (closed, crossing itself), ``spiral`` (two
  turns), ``meander`` (four lanes), ``two-demos`` (two demonstrations at once);
- round walls and through corridors: ``hairpin`` (start and goal either side of a wall, the
  demonstration round its far end), ``corridor`` (the demonstration hugs a wall; the body fits
  through the corridor only off its line);
- obstacles on the pattern: ``eight-disc`` (a figure eight with a disc 0.2 from one lobe's tip,
  under the robot's body) and ``eight-on-disc`` (a disc on the top of a lobe, on the line).

Per shape, improved mode, 36 generations, medians over the seeds: best fitness, whether every path
keeps the body clear (checked here by the exact distance from each segment to each obstacle,
independently of the learner's geometry), the largest turn (200-point resampling) against the
demonstration's own, self-crossings against the demonstration's, seconds per ``learn`` (wall,
the target's figure, and CPU: the machine is shared, and the load is printed). Beside
it, CMA-ES over waypoints (fitness − a penalty for coming closer to an obstacle than the body
allows, from the straight start–goal line and from the demonstration) at the learner's number of
fitness evaluations. Targets: ≥ 0.95 in free space, ≥ 0.93 round walls and through corridors,
every path clear, ≥ CMA-ES on the obstacle shapes, ≤ 5 s per ``learn``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from learner.arena import Arena, Box, Circle, Polygon
from learner.demos import Demonstration, resample_arc_length
from learner.eda import learn
from learner.errors import PlanningError
from learner.fitness import DemoSet
from learner.params import LearnerParameters
from learner.smoothing import max_turn_deg, self_crossings

SCALE_M = 0.05
ROBOT_RADIUS = 0.037 / SCALE_M
CLEARANCE = LearnerParameters().clearance


@dataclass(frozen=True)
class Shape:
    """A demonstration (or several), its arena, its kind and its fitness target."""

    name: str
    kind: str  # "free", "walls" or "obstacles"
    demos: list[np.ndarray]
    arena: Arena
    target: float | None = None
    extra: dict[str, float] = field(default_factory=dict)


def _closed(points: np.ndarray) -> np.ndarray:
    points = points.copy()
    points[-1] = points[0]
    return points


def _around(demos: list[np.ndarray], obstacles: list[object], pad: float = 1.5) -> Arena:
    pts = np.vstack(demos)
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    return Arena(np.column_stack((lo, hi)), obstacles)  # type: ignore[arg-type]


def shapes() -> dict[str, Shape]:
    """Every shape of the benchmark, by name."""
    t = np.linspace(0.0, 2.0 * math.pi, 600)
    circle = _closed(np.column_stack((2.5 * np.cos(t), 2.5 * np.sin(t))))
    eight = _closed(np.column_stack((3.0 * np.sin(t), 1.5 * np.sin(2.0 * t))))
    s = np.linspace(0.0, 4.0 * math.pi, 1200)
    radius = 0.8 + 2.2 * s / (4.0 * math.pi)
    spiral = np.column_stack((radius * np.cos(s), radius * np.sin(s)))
    lanes = []
    for k in range(4):
        y = 2.0 * k
        x = np.linspace(0.0, 5.0, 200) if k % 2 == 0 else np.linspace(5.0, 0.0, 200)
        lanes.append(np.column_stack((x, np.full(200, y))))
        if k < 3:
            a = np.linspace(-math.pi / 2, math.pi / 2, 60)
            cx, sign = (5.0, 1.0) if k % 2 == 0 else (0.0, -1.0)
            lanes.append(np.column_stack((cx + sign * np.cos(a), y + 1.0 + np.sin(a))))
    meander = np.vstack(lanes)
    x = np.linspace(0.0, 2.0 * math.pi, 400)
    two = [np.column_stack((x, 0.95 * np.sin(x))), np.column_stack((x, 1.05 * np.sin(x)))]
    # Hairpin: up the left of a wall, round its far (top) end, down the right.
    up = np.column_stack((np.full(200, -1.6), np.linspace(-3.0, 2.0, 200)))
    a = np.linspace(math.pi, 0.0, 120)
    top = np.column_stack((1.6 * np.cos(a), 2.0 + 1.6 * np.sin(a)))
    down = np.column_stack((np.full(200, 1.6), np.linspace(2.0, -3.0, 200)))
    hairpin = np.vstack((up, top, down))
    wall = Box(np.array([-0.25, -4.5]), np.array([0.25, 2.2]))
    # Corridor: the demonstration runs along y = 0, 0.6 from the lower wall; the corridor
    # (y from -0.6 to 1.3) fits the body (0.84 from each wall with its clearance) only from
    # y = 0.24 to 0.46.
    line = np.column_stack((np.linspace(0.0, 12.0, 400), np.zeros(400)))
    corridor_walls = [
        Box(np.array([5.0, -3.0]), np.array([7.0, -0.6])),
        Polygon(np.array([[5.0, 1.3], [7.0, 1.3], [7.0, 4.0], [5.0, 4.0]])),
    ]
    beside = Circle(np.array([3.55, 0.0]), 0.35)  # 0.2 from the right lobe's tip: on its body
    on_line = Circle(np.array([2.12, 1.5]), 0.3)  # on the top of the right lobe
    return {
        "circle": Shape("circle", "free", [circle], _around([circle], []), 0.95),
        "figure-eight": Shape("figure-eight", "free", [eight], _around([eight], []), 0.95),
        "spiral": Shape("spiral", "free", [spiral], _around([spiral], []), 0.95),
        "meander": Shape("meander", "free", [meander], _around([meander], []), 0.95),
        "two-demos": Shape("two-demos", "free", two, _around(two, []), 0.95),
        "hairpin": Shape("hairpin", "walls", [hairpin], _around([hairpin], [wall]), 0.93),
        "corridor": Shape("corridor", "walls", [line], _around([line], corridor_walls, 3.0), 0.93),
        "eight-disc": Shape("eight-disc", "obstacles", [eight], _around([eight], [beside]), None),
        "eight-on-disc": Shape(
            "eight-on-disc", "obstacles", [eight], _around([eight], [on_line]), None
        ),
    }


# ------------------------------------------------------------------ independent clearance check


def _point_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p (n, 2) to segments a–b (n, 2)."""
    d = b - a
    dd = (d * d).sum(axis=1)
    t = np.clip(((p - a) * d).sum(axis=1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        u, v = q - p, r - p
        return np.sign(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])

    return (orient(a, b, c) != orient(a, b, d)) & (orient(c, d, a) != orient(c, d, b))


def _inside(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Even-odd rule, by ray casting to +x."""
    inside = np.zeros(len(points), dtype=bool)
    for (x0, y0), (x1, y1) in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
        px, py = points[:, 0], points[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            cross = ((y0 > py) != (y1 > py)) & (px < x0 + (py - y0) * (x1 - x0) / (y1 - y0))
        inside ^= cross
    return inside


def exact_clearance(path: np.ndarray, arena: Arena) -> float:
    """Smallest distance from the segments of a 2-D path to the obstacles (inf if none),
    computed here from the obstacle shapes alone."""
    a, b = path[:-1], path[1:]
    best = math.inf
    for o in arena.obstacles:
        if isinstance(o, Circle):
            centre = np.broadcast_to(o.center, a.shape)
            best = min(best, float((_point_segment(centre, a, b) - o.radius).min()))
            continue
        if isinstance(o, Box):
            lo, hi = o.min, o.max
            vertices = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        else:
            vertices = np.asarray(o.vertices, dtype=float)
        if _inside(path, vertices).any():
            return 0.0
        for c, d in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
            cc, dd = np.broadcast_to(c, a.shape), np.broadcast_to(d, a.shape)
            if _segments_cross(a, b, cc, dd).any():
                return 0.0
            dist = np.minimum.reduce(
                [_point_segment(a, cc, dd), _point_segment(b, cc, dd),
                 _point_segment(cc, a, b), _point_segment(dd, a, b)]
            )
            best = min(best, float(dist.min()))
    return best


# ------------------------------------------------------------------ CMA-ES over waypoints


def cma_waypoints(
    shape: Shape, budget: int, seed: int, start_from: str, margin: float
) -> tuple[float, float]:
    """CMA-ES over interior waypoints (one per 0.5 units of the demonstration, at least 10) from
    the straight start–goal line or from the demonstration, ``budget`` evaluations; objective:
    fitness − (1 + 10·depth) for a path closer than ``margin`` to an obstacle (depth: how much).
    Returns (fitness of the best path that keeps the margin, or 0, its clearance)."""
    import cma

    demos = [Demonstration(d) for d in shape.demos]
    ds = DemoSet(demos)
    demo = np.mean([resample_arc_length(d, 400) for d in shape.demos], axis=0)
    start, goal = demo[0], demo[-1]
    length = float(np.linalg.norm(np.diff(demo, axis=0), axis=1).sum())
    w = max(10, round(length / 0.5))
    if start_from == "line":
        s = np.linspace(0.0, 1.0, w + 2)[1:-1, None]
        x0 = (start + s * (goal - start)).ravel()
    else:
        x0 = resample_arc_length(demo, w + 2)[1:-1].ravel()
    es = cma.CMAEvolutionStrategy(x0, 0.5, {"seed": seed + 1, "verbose": -9, "maxfevals": budget})
    best, best_clear = 0.0, math.inf
    evals = 0
    while evals < budget and not es.stop():
        xs = es.ask()[: budget - evals]
        paths = np.stack([np.vstack((start, np.reshape(x, (-1, 2)), goal)) for x in xs])
        fit, _ = ds.evaluate(paths)
        obj = fit.copy()
        for k, p in enumerate(paths):
            clear = shape.arena.clearance(p) if shape.arena.has_obstacles else math.inf
            inside = bool(shape.arena.in_bounds(p).all())
            if clear <= margin or not inside:
                obj[k] -= 1.0 + 10.0 * max(margin - clear, 0.0)
            elif fit[k] > best:
                best, best_clear = float(fit[k]), clear
        evals += len(xs)
        if len(xs) == es.popsize:
            es.tell(xs, (-obj).tolist())
    return best, best_clear


# ------------------------------------------------------------------ the run


@dataclass
class Run:
    """One ``learn`` on one shape and seed."""

    fitness: float
    clear: bool
    clearance: float
    turn: float
    crossings: int
    seconds: float
    evaluations: int
    cpu_seconds: float = math.nan


def run_shape(shape: Shape, seed: int, params: LearnerParameters) -> Run:
    """Learn ``shape`` with ``seed`` and check the result independently (a run that returns no
    path counts as fitness 0, not clear)."""
    demos = [Demonstration(d, name=shape.name) for d in shape.demos]
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        r = learn(demos, shape.arena, params, seed=seed)
    except PlanningError:
        return Run(0.0, False, -math.inf, math.nan, 0, time.perf_counter() - t0, 0)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    path = r.best_path
    clearance = exact_clearance(path, shape.arena)
    inside = bool(shape.arena.in_bounds(path).all())
    check = resample_arc_length(path, 200)
    return Run(
        fitness=r.best_fitness,
        clear=inside and clearance >= ROBOT_RADIUS,
        clearance=clearance - ROBOT_RADIUS,
        turn=max_turn_deg(check),
        crossings=self_crossings(check),
        seconds=seconds,
        evaluations=r.evaluations,
        cpu_seconds=cpu,
    )


def demo_figures(shape: Shape) -> tuple[float, int]:
    """(largest turn, self-crossings) of the mean demonstration on a 200-point resampling."""
    demo = np.mean([resample_arc_length(d, 400) for d in shape.demos], axis=0)
    check = resample_arc_length(demo, 200)
    return max_turn_deg(check), self_crossings(check)


def main() -> None:
    """Print one line per shape (medians over seeds) and the verdicts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--no-cma", action="store_true", help="skip CMA-ES")
    parser.add_argument(
        "--cma-free", action="store_true", help="run CMA-ES on the free-space shapes too"
    )
    args = parser.parse_args()
    params = LearnerParameters(robot_radius=ROBOT_RADIUS)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"learner_shapes: {args.seeds} seeds, robot radius {ROBOT_RADIUS:.2f} units, load {load}")
    header = (
        f"{'shape':13s} {'kind':9s} {'fitness':>7s} {'target':>6s} {'clear':>5s} {'gap':>6s} "
        f"{'turn':>5s} {'demo':>5s} {'cross':>5s} {'s/learn':>7s} {'cpu s':>6s} {'evals':>6s} "
        f"{'CMA line':>8s} {'CMA demo':>8s}  verdict"
    )
    print(header)
    verdicts: list[str] = []

    def run_all(shape: Shape) -> list[Run]:
        return [run_shape(shape, s, params) for s in range(args.seeds)]

    for name, shape in shapes().items():
        if args.only and name not in args.only:
            continue
        runs = run_all(shape)
        fit = float(np.median([r.fitness for r in runs]))
        evals = int(np.median([r.evaluations for r in runs])) or 10_000
        demo_turn, demo_cross = demo_figures(shape)
        cma_line = cma_demo = float("nan")
        if not args.no_cma and (shape.kind != "free" or args.cma_free):
            margin = ROBOT_RADIUS + CLEARANCE
            cma_line = float(np.median(
                [cma_waypoints(shape, evals, s, "line", margin)[0] for s in range(args.seeds)]
            ))
            cma_demo = float(np.median(
                [cma_waypoints(shape, evals, s, "demo", margin)[0] for s in range(args.seeds)]
            ))
        clear = all(r.clear for r in runs)
        seconds = float(np.median([r.seconds for r in runs]))
        ok = clear and seconds <= 5.0
        ok &= all(r.turn <= max(10.0, demo_turn) + 1e-9 for r in runs)
        ok &= all(r.crossings <= 2 * demo_cross for r in runs)
        if shape.target is not None:
            ok &= fit >= shape.target
        if shape.kind != "free" and not args.no_cma:
            ok &= fit >= max(cma_line, cma_demo)
        verdict = "PASS" if ok else "MISS"
        verdicts.append(verdict)
        target = f"{shape.target:.2f}" if shape.target is not None else "CMA"
        gap = min(r.clearance for r in runs)
        print(
            f"{name:13s} {shape.kind:9s} {fit:7.4f} {target:>6s} "
            f"{sum(r.clear for r in runs)}/{len(runs):<3d} {gap:6.3f} "
            f"{max(r.turn for r in runs):5.1f} {demo_turn:5.1f} "
            f"{max(r.crossings for r in runs)}/{demo_cross:<3d} {seconds:7.2f} "
            f"{float(np.median([r.cpu_seconds for r in runs])):6.2f} {evals:6d} "
            f"{cma_line:8.4f} {cma_demo:8.4f}  {verdict}",
            flush=True,
        )
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{verdicts.count('PASS')}/{len(verdicts)} shapes meet every target; load {load}")


if __name__ == "__main__":
    main()
