"""Learner quality: 10-seed medians per pattern and mode, and the time per generation.

Usage: ``.venv/bin/python benchmarks/learner_quality.py [--seeds 10] [--workers 2] [--only NAME…]
[--set NAME=VALUE…]`` (``--set``: any learner parameter, as on the command line, e.g. ``--set
sigma_distance=root``, the other readings of the paper notes' open points) and ``… --timing`` (one
process, nothing else running: time per generation at N = 50, and the time of one PRRT-Connect
population of 50 smoothed paths, free and in a band around the demonstration).

Reference set-up (docs/paper-notes.md): N 50, M 10, step 0.1, grid 0.025, 36 generations, W = I, 100
arc-length points. ``sine+disc`` adds a disc of radius 0.3 at (π/2, 0.9) to the sine's arena.
Targets: paper mode, the paper's claim (Fig. 15): the selected mean within 0.03 of its plateau
(median of generations 20–36, column ``plat``) by generation 6 (column ``Δ6``), plateau ≥ 0.65, best
≥ 0.80; improved best ≥ 0.97 (sine), ≥ 0.95 (inverse-w, inverse-l), selected-mean ≥ 0.90 (sine);
sine+disc keeps the clearance (0.05) and is shown against its target 0.95 (set for a path allowed to
touch the disc); ≤ 20 ms per generation.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time

import numpy as np

from epuck_hil.commands._common import parameter_setting
from learner.arena import Arena, Circle
from learner.demos import builtin_demo
from learner.eda import learn
from learner.params import LearnerParameters

CASES = {
    "paper/sine": ("sine", "paper", False),
    "paper/inverse-w": ("inverse-w", "paper", False),
    "paper/inverse-l": ("inverse-l", "paper", False),
    "paper/sine+disc": ("sine", "paper", True),
    "improved/sine": ("sine", "improved", False),
    "improved/inverse-w": ("inverse-w", "improved", False),
    "improved/inverse-l": ("inverse-l", "improved", False),
    "improved/sine+disc": ("sine", "improved", True),
}

TARGETS = {
    "paper/sine": (0.80, None),
    "improved/sine": (0.97, 0.90),
    "improved/inverse-w": (0.95, None),
    "improved/inverse-l": (0.95, None),
    "improved/sine+disc": (0.95, None),
}


def run_one(job: tuple[str, int, dict[str, object]]) -> dict[str, float]:
    """One learning run (case, seed, parameter overrides); returns its figures."""
    case, seed, overrides = job
    name, mode, disc = CASES[case]
    demo = builtin_demo(name)
    arena = Arena(demo.arena_bounds, [Circle(np.array([np.pi / 2, 0.9]), 0.3)]) if disc else None
    params = LearnerParameters.from_dict({**overrides, "mode": mode})
    cpu0 = time.process_time()
    result = learn(demo, arena, params, seed=seed)
    cpu = time.process_time() - cpu0
    gens = len(result.history)
    sel = np.array([h.mean_selected for h in result.history])
    plateau = float(np.median(sel[19:36])) if len(sel) >= 20 else float("nan")
    return {
        "plateau": plateau,
        "rise6": abs(float(sel[5]) - plateau) if len(sel) >= 6 else float("nan"),
        "best": result.best_fitness,
        "selected": result.history[-1].mean_selected,
        "population": result.history[-1].mean_population,
        "area": result.history[-1].area_fraction,
        "distance": result.mean_distance,
        "normalised": result.normalised_distance,
        "ms_wall": float(np.median([h.elapsed_ms for h in result.history])),
        "ms_cpu": 1000.0 * cpu / gens,
        "free": float(result.collision_free),
        "turn": result.max_turn_deg,
    }


def load_average() -> str:
    """The 1/5/15-minute load averages and the CPU count (the machine is shared)."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def timing() -> None:
    """Time per generation (wall and CPU, medians) and population generation alone."""
    from learner import compiled
    from learner.area import DistributionArea, Grid
    from learner.demos import resample_arc_length
    from learner.eda import generate_paths

    print(load_average())
    print(f"kernels: numba, ready in {compiled.warm():.1f} s")
    sine = builtin_demo("sine")
    for mode in ("paper", "improved"):
        wall, cpu = [], []
        for seed in range(3):
            c0 = time.process_time()
            r = learn(sine, params=LearnerParameters(mode=mode, generations=12), seed=seed)
            cpu.append(1000.0 * (time.process_time() - c0) / len(r.history))
            wall.extend(h.elapsed_ms for h in r.history)
        print(
            f"{mode:9s} sine, N 50: {np.median(wall):6.1f} ms per generation (wall, median), "
            f"{np.median(cpu):6.1f} ms CPU"
        )
    arena = Arena(sine.arena_bounds)
    params = LearnerParameters()
    band = DistributionArea.from_paths(
        resample_arc_length(sine.points, 200)[None], Grid(arena, params.grid), dilation=0.1
    )
    for label, area in (("free arena", None), ("band ±0.1 around the demo", band)):
        times = []
        for seed in range(5):
            t0 = time.perf_counter()
            paths = generate_paths(
                arena, sine.start, sine.goal, params=params, area=area, seed=seed
            )
            times.append(1000.0 * (time.perf_counter() - t0))
        print(
            f"population of {len(paths)} smoothed PRRT-Connect paths, {label}: "
            f"{np.median(times):6.1f} ms (median of 5)"
        )
    print(load_average())


def main() -> None:
    """Run every case over the seeds and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", nargs="*", default=None, help="cases, e.g. improved/sine")
    parser.add_argument("--timing", action="store_true", help="time per generation instead")
    parser.add_argument(
        "--set", dest="overrides", action="append", type=parameter_setting, default=[],
        metavar="NAME=VALUE", help="a learner parameter for every case (repeatable)",
    )  # fmt: skip
    args = parser.parse_args()
    overrides = dict(args.overrides)
    LearnerParameters.from_dict(overrides)  # a bad name or value fails here, not in a worker
    if args.timing:
        timing()
        return
    cases = args.only or list(CASES)
    jobs = [(c, s, overrides) for c in cases for s in range(args.seeds)]
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(run_one, jobs)
    by_case: dict[str, list[dict[str, float]]] = {c: [] for c in cases}
    for (c, _, _), r in zip(jobs, results, strict=True):
        by_case[c].append(r)
    print(
        f"{args.seeds} seeds per case, medians; {time.perf_counter() - t0:.0f} s total, "
        f"{args.workers} workers; {load_average()}"
        + (f"; parameters {overrides}" if overrides else "")
    )
    head = (
        f"{'case':22s} {'best':>6s} {'sel':>6s} {'pop':>6s} {'dist':>7s} {'norm%':>6s} "
        f"{'area%':>6s} {'free':>5s} {'turn°':>6s} {'ms/gen':>7s} {'cpu ms':>7s} "
        f"{'plat':>6s} {'Δ6':>6s}  target"
    )
    print(head)
    for c in cases:
        rs = by_case[c]

        def med(key: str, rs: list[dict[str, float]] = rs) -> float:
            return float(np.median([r[key] for r in rs]))

        target = TARGETS.get(c)
        verdict = ""
        if target:
            ok = med("best") >= target[0] and (target[1] is None or med("selected") >= target[1])
            if c.startswith("paper/"):
                ok = ok and med("plateau") >= 0.65 and med("rise6") <= 0.03
            verdict = (
                ("met" if ok else "MISSED")
                + f" (best ≥ {target[0]}"
                + (f", sel ≥ {target[1]})" if target[1] else ")")
            )
        free = min(r["free"] for r in rs)
        print(
            f"{c:22s} {med('best'):6.3f} {med('selected'):6.3f} {med('population'):6.3f} "
            f"{med('distance'):7.4f} {100 * med('normalised'):6.2f} {100 * med('area'):6.1f} "
            f"{'all' if free == 1.0 else 'NO':>5s} {max(r['turn'] for r in rs):6.1f} "
            f"{med('ms_wall'):7.1f} {med('ms_cpu'):7.1f} {med('plateau'):6.3f} "
            f"{med('rise6'):6.3f}  {verdict}"
        )


if __name__ == "__main__":
    main()
