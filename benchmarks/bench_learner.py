"""Learner vs peers, side by side in one run: time per generation, population generation vs OMPL,
fitness at equal evaluations vs CMA-ES, and a DMP baseline.

Run: ``.venv/bin/python benchmarks/bench_learner.py [--quick]`` (quick < 2 min, full < 15 min).

1. Time per generation of ``learn()`` at N = 50 on the sine (reference set-up), improved and paper
   modes: the median of the history's ``elapsed_ms`` over interleaved repeats, with wall and CPU
   time per generation of the whole call next to it. Target ≤ 20 ms.
2. Population generation: ``plan_paths`` growing 50 paths in lockstep against OMPL's C++
   ``og.RRTConnect`` solving 50 times (``clear()`` between solves), same step/range 0.1, no
   simplification (and, separately, smoothed learner paths vs ``simplifySolution``). Case A: a band
   around the sine (the filled envelope of 0.9, 1.0 and 1.1 × sin x, dilated 0.1); case B: the
   whole arena with the disc. OMPL's validity = inside the bounds, outside the obstacles, inside the
   area, as a Python callback: either the learner's own numpy checks per state, or a precomputed
   boolean cell list (pure-Python lookup). The learner runs strict (P_m = 1: no node outside the
   area, the same problem OMPL solves) and with its default mutation (P_m = 0.5). Ratio
   learner/OMPL; target ≤ 1.0 against the cheaper (grid) checker.
3. Fitness at equal numbers of fitness evaluations against CMA-ES over 10 interior waypoints (20
   free coordinates, straight-line start, σ0 0.5, default popsize 12, fitness − collision penalty),
   free sine and sine + disc (r 0.3 at (π/2, 0.9)), several seeds, medians. Evaluations of the
   learner are counted (every path passed to the fitness, by any ``DemoSet`` method): paper mode
   spends N·G, improved mode also spends its gene-level refinement (~130–230 scored a generation;
   candidates that collide or break smoothness are dropped before scoring and cost nothing), so
   improved is compared with CMA-ES at its counted number, and also stopped after fewer
   generations, at ≤ 1500 and ≤ 4000 counted evaluations. Target: on the obstacle case the
   learner's fitness ≥ CMA-ES's (ratio ≥ 1.0).
4. A DMP (one-shot imitation, 50 basis functions): free sine, and with the disc through a steering
   obstacle coupling swept over γ (best collision-free result reported). Information only.

Peer implementations are in ``benchmarks/peers.py``. The machine is shared: the load average is
printed at the start and at the end, and every figure is a median of interleaved repeats.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from learner import compiled
from learner.area import DistributionArea, Grid
from learner.arena import Arena, Circle
from learner.demos import Demonstration, builtin_demo, resample_arc_length
from learner.eda import generate_paths, learn
from learner.fitness import DemoSet
from learner.params import LearnerParameters
from learner.prrt import PlanOptions, plan_paths

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peers import (
    CmaResult,
    OmplBand,
    cma_waypoints,
    disc_clearance,
    dmp_imitate,
    ompl_available,
)

DISC = Circle(np.array([math.pi / 2, 0.9]), 0.3)
TARGET_MS = 20.0
# Part 3: the learner is also run stopped early, at the most generations whose counted
# evaluations fit these budgets.
BUDGETS = (1500, 4000)


@dataclass
class Row:
    """One line of the final table."""

    figure: str
    measured: str
    peer: str
    ratio: str
    target: str
    verdict: str


def load_average() -> str:
    """The 1/5/15-minute load averages and the CPU count."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def verdict(ok: bool) -> str:
    """PASS or MISS."""
    return "PASS" if ok else "MISS"


# Every way into the learner's fitness: method name → the axis of the batch that counts the paths
# ((B, R, m) path-first or (m, B, R) coordinate-first).
_SCORING = {"evaluate": 0, "distances": 0, "evaluate_coords": 1, "distances_coords": 1}


@contextlib.contextmanager
def count_evaluations() -> Iterator[list[int]]:
    """Count every path scored by the learner's fitness (``DemoSet``) while active.

    Every public scoring method of ``DemoSet`` is wrapped (``evaluate``, ``distances`` and their
    coordinate-first twins); a path is counted once, at the outermost call (``evaluate`` calls the
    others), however the learner reaches the fitness.
    """
    counter = [0]
    depth = [0]
    saved: dict[str, Callable[..., object]] = {}

    def wrap(original: Callable[..., object], axis: int) -> Callable[..., object]:
        def counting(self: DemoSet, paths: np.ndarray, *args: object, **kw: object) -> object:
            if depth[0] == 0:
                counter[0] += int(np.shape(paths)[axis])
            depth[0] += 1
            try:
                return original(self, paths, *args, **kw)
            finally:
                depth[0] -= 1

        return counting

    for name, axis in _SCORING.items():
        original = getattr(DemoSet, name, None)
        if original is not None:
            saved[name] = original
            setattr(DemoSet, name, wrap(original, axis))
    try:
        yield counter
    finally:
        for name, original in saved.items():
            setattr(DemoSet, name, original)


def med(values: list[float]) -> float:
    """Median as a float."""
    return float(np.median(values))


# ------------------------------------------------------------------------- 1. time per generation


def time_per_generation(sine: Demonstration, repeats: int, generations: int) -> list[Row]:
    """Interleaved learn() runs per mode (compiled kernels); medians of history elapsed_ms, wall
    and CPU per generation."""
    kinds = ["improved", "paper"]
    hist: dict[str, list[float]] = {k: [] for k in kinds}
    wall: dict[str, list[float]] = {k: [] for k in kinds}
    cpu: dict[str, list[float]] = {k: [] for k in kinds}
    for rep in range(repeats):
        for mode in kinds if rep % 2 == 0 else kinds[::-1]:
            params = LearnerParameters(mode=mode, generations=generations)
            c0, t0 = time.process_time(), time.perf_counter()
            result = learn(sine, params=params, seed=rep)
            w, c = time.perf_counter() - t0, time.process_time() - c0
            gens = len(result.history)
            hist[mode].extend(h.elapsed_ms for h in result.history)
            wall[mode].append(1000.0 * w / gens)
            cpu[mode].append(1000.0 * c / gens)
    rows = []
    for mode in kinds:
        ms = med(hist[mode])
        rows.append(
            Row(
                f"1. ms/generation, N 50, sine, {mode}",
                f"{ms:.1f} ms (wall/gen {med(wall[mode]):.1f}, CPU/gen {med(cpu[mode]):.1f})",
                "—",
                "—",
                f"≤ {TARGET_MS:.0f} ms",
                verdict(ms <= TARGET_MS),
            )
        )
    return rows


# ------------------------------------------------------------------------- 2. population vs OMPL


def band_area(sine: Demonstration, arena: Arena, grid: float = 0.025) -> DistributionArea:
    """Filled envelope of 0.9, 1.0, 1.1 × the demo's y, dilated by 0.1 (a band around the demo)."""
    base = resample_arc_length(sine.points, 200)
    copies = np.stack([np.column_stack((base[:, 0], a * base[:, 1])) for a in (0.9, 1.0, 1.1)])
    return DistributionArea.from_paths(copies, Grid(arena, grid), dilation=0.1)


def inside_fraction(paths: list[np.ndarray], area: DistributionArea) -> float:
    """Fraction of the paths' nodes inside the area."""
    if not paths:
        return float("nan")
    nodes = np.concatenate(paths)
    return float(area.contains(nodes).mean())


def population_vs_ompl(sine: Demonstration, repeats: int) -> tuple[list[Row], list[str]]:
    """Interleaved timings of plan_paths (50 paths) and 50 OMPL RRT-Connect solves."""
    notes: list[str] = []
    free_arena = Arena(sine.arena_bounds)
    disc_arena = Arena(sine.arena_bounds, [DISC])
    band = band_area(sine, free_arena)
    everywhere = DistributionArea.everywhere(Grid(disc_arena, 0.025, margin=0.0))
    start, goal = sine.start, sine.goal
    count = 50
    notes.append(
        f"band area: {100 * band.fraction:.1f} % of the arena; disc arena: whole free space "
        f"({100 * everywhere.fraction:.1f} % of the cells)"
    )

    def learner(arena: Arena, area: DistributionArea | None, pm: float) -> Callable[[int], float]:
        def run(rep: int) -> float:
            rng = np.random.default_rng(1000 + rep)
            t0 = time.perf_counter()
            options = PlanOptions(step=0.1, mutation_probability=pm)
            done = plan_paths(arena, start, goal, count, rng, options, area=area)
            dt = time.perf_counter() - t0
            extra.setdefault(f"learner {id(run)} failed", []).append(float(count - len(done)))
            if area is not None:
                extra.setdefault(f"learner {id(run)} inside", []).append(
                    inside_fraction(done, area)
                )
            return dt

        return run

    def learner_smoothed(arena: Arena, area: DistributionArea | None) -> Callable[[int], float]:
        params = LearnerParameters()

        def run(rep: int) -> float:
            t0 = time.perf_counter()
            generate_paths(arena, start, goal, params=params, area=area, seed=2000 + rep)
            return time.perf_counter() - t0

        return run

    def ompl(band_: OmplBand, simplify: bool = False) -> Callable[[int], float]:
        def run(rep: int) -> float:
            r = band_.plan(count, simplify=simplify)
            extra.setdefault(f"ompl {id(run)} failed", []).append(float(r.failures))
            extra.setdefault(f"ompl {id(run)} checks/solve", []).append(
                float(r.checks) / max(count, 1)
            )
            extra.setdefault(f"ompl {id(run)} solve-ms", []).append(1000.0 * r.solve_seconds)
            if band_.area is not None and band_.checker != "all":
                extra.setdefault(f"ompl {id(run)} inside", []).append(
                    inside_fraction(r.paths, band_.area)
                )
            return r.seconds

        return run

    extra: dict[str, list[float]] = {}
    variants: dict[str, Callable[[int], float]] = {
        "A learner strict": learner(free_arena, band, 1.0),
        "A learner P_m 0.5": learner(free_arena, band, 0.5),
        "A learner smoothed": learner_smoothed(free_arena, band),
        "B learner": learner(disc_arena, None, 0.5),
    }
    have_ompl = ompl_available()
    if have_ompl:
        variants |= {
            "A ompl grid": ompl(OmplBand(free_arena, start, goal, band, checker="grid")),
            "A ompl numpy": ompl(OmplBand(free_arena, start, goal, band, checker="numpy")),
            "A ompl grid simplified": ompl(
                OmplBand(free_arena, start, goal, band, checker="grid"), simplify=True
            ),
            "A ompl no checker": ompl(OmplBand(free_arena, start, goal, None, checker="all")),
            "B ompl grid": ompl(OmplBand(disc_arena, start, goal, everywhere, checker="grid")),
            "B ompl numpy": ompl(OmplBand(disc_arena, start, goal, None, checker="numpy")),
        }
    else:
        notes.append("ompl is not installed (pip install -e '.[bench]'): OMPL rows skipped")
    names = list(variants)
    times: dict[str, list[float]] = {n: [] for n in names}
    for name in names:  # warm-up (imports, caches, first allocations)
        variants[name](-1)
    for rep in range(repeats):
        k = rep % len(names)
        for name in names[k:] + names[:k]:
            times[name].append(1000.0 * variants[name](rep))
    ms = {n: med(v) for n, v in times.items()}

    for name in names:
        fn = id(variants[name])
        kind = "learner" if "learner" in name else "ompl"
        fields = [
            f"{k.split()[-1]} {med(v):.2f}"
            for k, v in extra.items()
            if k.startswith(f"{kind} {fn} ")
        ]
        notes.append(f"{name:24s} {ms[name]:8.1f} ms per 50 paths  " + ", ".join(fields))
    rows: list[Row] = []
    if not have_ompl:
        return rows, notes

    def pair(label: str, mine: str, peer: str, target: bool) -> None:
        ratio = ms[mine] / ms[peer]
        rows.append(
            Row(
                label,
                f"{ms[mine]:.1f} ms",
                f"{ms[peer]:.1f} ms",
                f"{ratio:.2f}",
                "≤ 1.0" if target else "info",
                verdict(ratio <= 1.0) if target else "—",
            )
        )

    pair("2A. 50 paths in sine band: strict vs OMPL grid", "A learner strict", "A ompl grid", True)
    pair("2A. strict vs OMPL numpy checker", "A learner strict", "A ompl numpy", False)
    pair("2A. P_m 0.5 vs OMPL grid", "A learner P_m 0.5", "A ompl grid", False)
    pair(
        "2A. smoothed (60→50) vs OMPL grid+simplify",
        "A learner smoothed",
        "A ompl grid simplified",
        False,
    )
    pair("2A. strict vs OMPL, no checker (floor)", "A learner strict", "A ompl no checker", False)
    pair("2B. 50 paths, arena+disc vs OMPL grid", "B learner", "B ompl grid", True)
    pair("2B. arena+disc vs OMPL numpy checker", "B learner", "B ompl numpy", False)
    return rows, notes


# ------------------------------------------------------------------------- 3. fitness vs CMA-ES


def fitness_vs_cma(
    sine: Demonstration, seeds: int, generations: int
) -> tuple[list[Row], list[str]]:
    """Learner (improved, paper) vs CMA-ES at equal counted evaluations, free and with the disc.

    Per seed, in turn: improved (``generations``), paper (``generations``), improved stopped after
    the most generations whose counted evaluations fit each of ``BUDGETS`` (read off the full run:
    a run is deterministic, so its first G generations are those of a G-generation run; each is
    then run on its own and counted again), then one CMA-ES run whose best-so-far is read at every
    learner run's counted evaluations (CMA-ES is anytime: the figure at a smaller budget is that of
    a run stopped there). With the disc, a second CMA-ES run keeps the learner's planner
    clearance (0.05) from the disc.
    """
    notes: list[str] = []
    rows: list[Row] = []
    nominal = LearnerParameters().population * generations
    margin = LearnerParameters().clearance
    budgets = {f"improved-{b}": b for b in BUDGETS}
    modes = ("paper", *budgets, "improved")
    labels = {
        "paper": f"paper, {generations} gen",
        **{k: f"improved, stopped at ≤ {b} evals" for k, b in budgets.items()},
        "improved": f"improved, {generations} gen",
    }
    for case, arena in (
        ("sine", Arena(sine.arena_bounds)),
        ("sine+disc", Arena(sine.arena_bounds, [DISC])),
    ):
        obstacle = arena.has_obstacles
        peers = ("CMA-ES", "CMA-ES 0.05") if obstacle else ("CMA-ES",)
        # per mode: (fitness, collision-free, counted evaluations, seconds, clearance)
        res: dict[str, list[tuple[float, bool, int, float, float]]] = {k: [] for k in modes}
        at: dict[tuple[str, str], list[tuple[float, bool]]] = {
            (k, q): [] for k in modes for q in peers
        }
        runs: dict[str, list[CmaResult]] = {q: [] for q in peers}
        gens_used: dict[str, list[int]] = {k: [] for k in modes}
        for seed in range(seeds):
            cumulative: list[int] = []  # counted evaluations after each generation of the full run
            for mode in ("improved", "paper", *budgets):
                gens = generations
                if mode in budgets:  # (+ 1: the returned path is scored once more)
                    gens = max(1, sum(c + 1 <= budgets[mode] for c in cumulative))
                gens_used[mode].append(gens)
                params = LearnerParameters(
                    mode="paper" if mode == "paper" else "improved", generations=gens
                )
                with count_evaluations() as counter:
                    log = cumulative if mode == "improved" else []

                    def tally(_: object, log: list[int] = log, n: list[int] = counter) -> None:
                        log.append(n[0])

                    t0 = time.perf_counter()
                    r = learn(sine, arena, params, seed=seed, on_generation=tally)
                    dt = time.perf_counter() - t0
                gap = disc_clearance(arena, r.best_path)
                res[mode].append((r.best_fitness, r.collision_free, counter[0], dt, gap))
                if mode in budgets and gens > 1 and counter[0] > budgets[mode]:
                    notes.append(f"seed {seed}: {mode} counted {counter[0]} evaluations (over)")
            marks = [nominal] + [res[k][-1][2] for k in modes]
            for q in peers:
                c = cma_waypoints(
                    sine,
                    arena,
                    max(marks),
                    seed,
                    checkpoints=marks,
                    margin=margin if q.endswith("0.05") else 0.0,
                )
                runs[q].append(c)
                for k in modes:
                    at[(k, q)].append(c.checkpoints[res[k][-1][2]])
        for mode in modes:
            fits = [x[0] for x in res[mode]]
            free = sum(x[1] for x in res[mode])
            evals = med([x[2] for x in res[mode]])
            secs = med([x[3] for x in res[mode]])
            for q in peers:
                if q != "CMA-ES" and mode != "improved":
                    continue
                peer = [f for f, _ in at[(mode, q)]]
                peer_free = sum(ok for _, ok in at[(mode, q)])
                ratio = med(fits) / med(peer)
                # The learner keeps its 0.05 clearance: the peer that keeps it too is the target.
                target = obstacle and q == "CMA-ES 0.05"
                g = ""
                if mode in budgets:
                    g = f", {med([float(x) for x in gens_used[mode]]):.0f} gen"
                rows.append(
                    Row(
                        f"3. {case}: {labels[mode]}{g} ({evals:.0f} evals)"
                        + (" vs CMA-ES keeping 0.05 clearance" if q != "CMA-ES" else ""),
                        f"{med(fits):.4f} free {free}/{len(fits)} ({secs:.1f} s)",
                        f"{q.split()[0]} {med(peer):.4f} free {peer_free}/{len(peer)}",
                        f"{ratio:.4f}",
                        "≥ 1.0" if target else "info",
                        verdict(ratio >= 1.0 and free == len(fits)) if target else "—",
                    )
                )

        def evals_to(xs: list[int | None]) -> str:
            got = [x for x in xs if x is not None]
            return f"{med(got):.0f} ({len(got)}/{len(xs)} runs)" if got else f"never (0/{len(xs)})"

        for q in peers:
            cs = runs[q]
            gaps = (
                f", clearance to the disc {med([c.clearance for c in cs]):.3f}" if obstacle else ""
            )
            notes.append(
                f"{q} {case}: {med([c.checkpoints[nominal][0] for c in cs]):.4f} at {nominal} "
                f"evals, {med([c.fitness for c in cs]):.4f} at ~{cs[0].evaluations} evals in "
                f"{med([c.seconds for c in cs]):.1f} s; collision-free evals to 0.95: "
                f"{evals_to([c.evals_to[0.95] for c in cs])}, to 0.99: "
                f"{evals_to([c.evals_to[0.99] for c in cs])}{gaps}"
            )
        for mode in modes:
            per_seed = ", ".join(f"{x[0]:.4f}" for x in res[mode])
            gaps = f"; clearance {med([x[4] for x in res[mode]]):.3f}" if obstacle else ""
            notes.append(f"learner {labels[mode]}, {case}, per seed: {per_seed}{gaps}")
    return rows, notes


# ------------------------------------------------------------------------- 4. DMP


def dmp_rows(sine: Demonstration, learner_ref: dict[str, float]) -> tuple[list[Row], list[str]]:
    """DMP one-shot imitation: free, and with the disc over a sweep of the coupling gain."""
    rows: list[Row] = []
    notes: list[str] = []
    free = dmp_imitate(sine, Arena(sine.arena_bounds), steps=1000)
    disc = Arena(sine.arena_bounds, [DISC])
    sweep = [dmp_imitate(sine, disc, gamma=g, steps=1000) for g in (0, 1e3, 3e3, 1e4, 3e4)]
    notes.append(
        "DMP with disc, γ → fitness (collision-free): "
        + ", ".join(
            f"{d.gamma:.0f} → {d.fitness:.3f} ({'free' if d.collision_free else 'HIT'})"
            for d in sweep
        )
    )
    ok = [d for d in sweep if d.collision_free]
    best = max(ok, key=lambda d: d.fitness) if ok else None
    for case, value in (("sine", free), ("sine+disc", best)):
        ref = learner_ref.get(case)
        if value is None:
            rows.append(Row(f"4. {case}: DMP", "—", "no collision-free γ", "—", "info", "—"))
            continue
        rows.append(
            Row(
                f"4. {case}: learner improved vs DMP"
                + (f" (best free γ {value.gamma:.0f})" if case != "sine" else ""),
                f"{ref:.3f}" if ref is not None else "—",
                f"DMP {value.fitness:.3f} ({1000 * value.seconds:.0f} ms)",
                f"{ref / value.fitness:.3f}" if ref is not None else "—",
                "info",
                "—",
            )
        )
    return rows, notes


# ------------------------------------------------------------------------- main


def print_table(rows: list[Row]) -> None:
    """Print the rows as one aligned table."""
    head = Row("figure", "measured", "peer", "ratio", "target", "verdict")
    cols = [max(len(getattr(r, f)) for r in [head, *rows]) for f in Row.__dataclass_fields__]
    for r in [head, *rows]:
        cells = [
            getattr(r, f).ljust(w) for f, w in zip(Row.__dataclass_fields__, cols, strict=True)
        ]
        print("  ".join(cells).rstrip())


def main() -> None:
    """Run the four comparisons and print one table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds and repeats (< 2 min)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds for part 3 (default 7/2)")
    args = parser.parse_args()
    quick = args.quick
    seeds = args.seeds if args.seeds is not None else (2 if quick else 7)
    t_start = time.perf_counter()
    print(f"bench_learner ({'quick' if quick else 'full'}): start, {load_average()}")
    sine = builtin_demo("sine")
    rows: list[Row] = []
    notes: list[str] = []

    # Compile or load the kernels before anything is timed.
    print(f"  learner kernels (numba) ready in {compiled.warm():.1f} s", flush=True)
    rows += time_per_generation(sine, repeats=3 if quick else 6, generations=12)
    print(f"  part 1 done ({time.perf_counter() - t_start:.0f} s)", flush=True)
    r2, n2 = population_vs_ompl(sine, repeats=3 if quick else 11)
    rows += r2
    notes += n2
    print(f"  part 2 done ({time.perf_counter() - t_start:.0f} s)", flush=True)
    r3, n3 = fitness_vs_cma(sine, seeds=seeds, generations=36)
    rows += r3
    notes += n3
    print(f"  part 3 done ({time.perf_counter() - t_start:.0f} s)", flush=True)
    ref = {}
    for line in r3:
        if "improved, 36 gen" in line.figure and "clearance" not in line.figure:
            ref[line.figure.split(":")[0][3:]] = float(line.measured.split()[0])
    r4, n4 = dmp_rows(sine, ref)
    rows += r4
    notes += n4

    print()
    print_table(rows)
    print()
    for n in notes:
        print("  " + n)
    print(
        f"\nbench_learner: {time.perf_counter() - t_start:.0f} s, seeds {seeds}, end, "
        f"{load_average()}",
        flush=True,
    )
    sys.stderr.flush()
    # The OMPL bindings (nanobind) print reference-leak warnings at interpreter exit: skip them.
    os._exit(0)


if __name__ == "__main__":
    main()
