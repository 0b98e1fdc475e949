"""The paper's figures from a run's log (matplotlib, the ``plot`` extra, imported lazily).

One PNG with four panels:

1. **Floor**: the demonstration, the learned and the executed path in metres on the floor, with the
   arena's obstacles and (if available) the final distribution area. Demonstration, learned path,
   obstacles and area are in demonstration units and are drawn as ``(p − demo[0]) · scale``: the
   frame of the recorder's ``/viz/scene`` and of the learner node's odometry (origin at the start,
   axes of the demonstration). The executed path (``exec/result``, else the ``exec/pose`` series)
   is already in metres.
2. **Fitness per generation**: best, mean of the selected, mean of the population.
3. **Wheel speeds** over time: the commanded ``cmd/wheels`` speeds and the speeds measured from
   the step counters.
4. **Step counters** over time (``link/encoders``, increments from the first reading).

The log holds no distribution area; :func:`relearn_area` can recompute it by re-running the job's
learning (deterministic given its seed) and is used only when it reproduces the logged fitness.
"""

from __future__ import annotations

import os
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from epuck_hil.logs.reader import RunLog
from epuck_hil.viz.plotting import pyplot

NS_PER_S = 1_000_000_000


def _pyplot() -> Any:
    return pyplot("plot")


@dataclass
class PlotSummary:
    """What went into the picture (for the CLI's message and for tests)."""

    path: Path
    drawn: dict[str, int] = field(default_factory=dict)
    """Series drawn → number of points (``demonstration``, ``learned``, ``executed``, …)."""
    missing: list[str] = field(default_factory=list)
    """What is not drawn, because the log does not have it (the panel says so instead)."""
    area_fraction: float | None = None


@dataclass(frozen=True)
class FloorMap:
    """Demonstration units → floor metres: ``(p − origin) · scale``."""

    origin: tuple[float, float]
    scale: float

    def points(self, points: Any) -> np.ndarray:
        """Map (n, ≥2) points."""
        array = np.asarray(points, dtype=float)[:, :2]
        return (array - np.asarray(self.origin)) * self.scale

    def length(self, value: float) -> float:
        """Map a length (a radius)."""
        return value * self.scale


def _demonstrations(log: RunLog) -> list[Any]:
    from epuck_hil.logs.redrive import job_demonstrations

    job = log.last("job/request")
    return job_demonstrations(job) if job is not None else []


def _arena(log: RunLog) -> Any:
    job = log.last("job/request")
    if job is None or not job.arena:
        return None
    from learner.arena import arena_from_dict

    try:
        return arena_from_dict(job.arena, "job/request arena")
    except Exception:  # a bad arena is the learner's problem; the picture goes without it
        return None


def _floor_map(log: RunLog, demos: list[Any]) -> FloorMap | None:
    job = log.last("job/request")
    scale = job.scale if job is not None else None
    if scale is None:
        try:
            scale = float(log.metadata["scale"])
        except (KeyError, ValueError):
            return None
    if demos:
        first = demos[0].points[0]
    else:
        learned = log.last("learner/result")
        if learned is None or not learned.path:
            return None
        first = learned.path[0]
    return FloorMap((float(first[0]), float(first[1])), float(scale))


def relearn_area(log: RunLog, tolerance: float = 1e-6) -> Any:
    """Re-run the job's learning to get its final distribution area; None unless the log has the
    job and the re-run reproduces the logged best fitness within ``tolerance``."""
    from learner.eda import learn
    from learner.params import LearnerParameters

    job = log.last("job/request")
    learned = log.last("learner/result")
    demos = _demonstrations(log)
    if job is None or learned is None or not demos:
        return None
    params = LearnerParameters.from_dict({**job.parameters, "mode": job.mode})
    result = learn(demos, _arena(log), params, seed=job.seed)
    if abs(float(result.best_fitness) - float(learned.fitness)) > tolerance:
        return None
    return result.final_area


def _draw_obstacles(ax: Any, arena: Any, floor: FloorMap) -> int:
    from matplotlib.patches import Circle, Polygon, Rectangle

    from learner.arena import Box
    from learner.arena import Circle as CircleObstacle

    count = 0
    for obstacle in arena.obstacles:
        patch: Any
        if isinstance(obstacle, CircleObstacle):
            center = floor.points([obstacle.center[:2]])[0]
            patch = Circle(tuple(center), floor.length(float(obstacle.radius)))
        elif isinstance(obstacle, Box):
            lo, hi = floor.points([obstacle.min[:2], obstacle.max[:2]])
            patch = Rectangle(tuple(lo), hi[0] - lo[0], hi[1] - lo[1])
        else:
            patch = Polygon(floor.points(obstacle.vertices), closed=True)
        patch.set_facecolor("0.55")
        patch.set_edgecolor("black")
        patch.set_label("obstacle" if count == 0 else None)
        ax.add_patch(patch)
        count += 1
    return count


def _draw_area(ax: Any, area: Any, floor: FloorMap) -> bool:
    if area is None or getattr(area, "mask", None) is None or area.mask.ndim != 2:
        return False
    grid = area.grid
    lo = floor.points([grid.origin[:2]])[0]
    size = floor.length(float(grid.cell))
    extent = (lo[0], lo[0] + grid.shape[0] * size, lo[1], lo[1] + grid.shape[1] * size)
    ax.imshow(area.mask.T, origin="lower", extent=extent, cmap="Greens", alpha=0.45,
              interpolation="nearest", zorder=0)
    return True


def _executed(log: RunLog) -> np.ndarray | None:
    result = log.last("exec/result")
    if result is not None and len(result.executed_path) >= 2:
        return np.asarray(result.executed_path, dtype=float)[:, :2]
    poses = [(p.x, p.y) for p in log.typed("exec/pose")]
    return np.asarray(poses, dtype=float) if len(poses) >= 2 else None


def _seconds(t_ns: Any, t0: int) -> np.ndarray:
    return (np.asarray(t_ns, dtype=np.int64) - t0) / NS_PER_S


SERIES_POINTS = 20_000
"""A time series keeps at most twice this many points (a figure is ~1 300 pixels wide), so the
memory of ``plot`` does not grow with the length of the log."""


def _series(log: RunLog, suffix: str) -> tuple[dict[str, np.ndarray], int]:
    """(``t_ns``, ``left`` and ``right`` of the valid messages of ``suffix``, how many there
    were), streamed into compact arrays (8 bytes a value); a long series keeps every k-th
    message, k doubling whenever the arrays reach ``2 * SERIES_POINTS``."""
    t_ns, left, right = array("q"), array("d"), array("d")
    stride, count = 1, 0
    for msg in log.typed(suffix):
        if count % stride == 0:
            t_ns.append(int(msg.t_ns))
            left.append(float(msg.left))
            right.append(float(msg.right))
            if len(t_ns) >= 2 * SERIES_POINTS:
                t_ns, left, right = t_ns[::2], left[::2], right[::2]
                stride *= 2
        count += 1
    return ({"t_ns": np.frombuffer(t_ns, dtype=np.int64) if t_ns else np.zeros(0, np.int64),
             "left": np.frombuffer(left, dtype=float) if left else np.zeros(0),
             "right": np.frombuffer(right, dtype=float) if right else np.zeros(0)}, count)


def plot_log(log: RunLog, output: str | os.PathLike[str], *, area: Any = None,
             dpi: int = 100) -> PlotSummary:
    """Write the four-panel PNG of a run to ``output``; ``area`` is a distribution area to draw
    (e.g. from :func:`relearn_area`). Raises :class:`PlotUnavailableError` without matplotlib."""
    plt = _pyplot()
    summary = PlotSummary(Path(output))
    fig, axes = plt.subplots(2, 2, figsize=(13, 9.5))
    (ax_floor, ax_fit), (ax_speed, ax_steps) = axes
    title = f"{log.path.name}  (robot {log.robot}"
    job = log.last("job/request")
    if job is not None:
        title += f", job {job.job}, mode {job.mode}, seed {job.seed}"
    fig.suptitle(title + ")", fontsize=11)

    # ---- floor
    demos = _demonstrations(log)
    floor = _floor_map(log, demos)
    learned = log.last("learner/result")
    executed = _executed(log)
    if floor is not None:
        arena = _arena(log)
        if arena is not None:
            summary.drawn["obstacles"] = _draw_obstacles(ax_floor, arena, floor)
        if _draw_area(ax_floor, area, floor):
            summary.drawn["distribution_area"] = int(area.mask.sum())
            summary.area_fraction = float(area.fraction)
        else:
            summary.missing.append("distribution area" if area is not None
                                   else "distribution area (--area recomputes it)")
        for i, demo in enumerate(demos):
            pts = floor.points(demo.points)
            ax_floor.plot(pts[:, 0], pts[:, 1], color="tab:blue", lw=2.5, alpha=0.8,
                          label="demonstration" if i == 0 else None)
            summary.drawn["demonstration"] = summary.drawn.get("demonstration", 0) + len(pts)
        if learned is not None and len(learned.path) >= 2:
            pts = floor.points(learned.path)
            ax_floor.plot(pts[:, 0], pts[:, 1], color="tab:red", lw=1.8,
                          label=f"learned (fitness {learned.fitness:.3f})")
            summary.drawn["learned"] = len(pts)
    else:
        summary.missing.append("demonstration and learned path (no job/request scale)")
    if executed is not None:
        result = log.last("exec/result")
        label = "executed" + (f" (fitness {result.fitness:.3f})" if result is not None else "")
        ax_floor.plot(executed[:, 0], executed[:, 1], color="tab:green", lw=1.5, ls="--",
                      label=label)
        ax_floor.plot(*executed[0], marker="o", color="black", ms=5)
        summary.drawn["executed"] = len(executed)
    else:
        summary.missing.append("executed path")
    ax_floor.set_aspect("equal", adjustable="datalim")
    ax_floor.set_xlabel("x (m)")
    ax_floor.set_ylabel("y (m)")
    ax_floor.grid(True, alpha=0.3)
    ax_floor.set_title("paths on the floor (odometry frame)")
    if ax_floor.get_legend_handles_labels()[0]:
        ax_floor.legend(loc="best", fontsize=8)

    # ---- fitness per generation
    generations = list(log.typed("learner/generation"))
    if generations:
        gens = [g.generation for g in generations]
        best = [np.nan if g.best is None else g.best for g in generations]
        ax_fit.plot(gens, best, marker="o", ms=3, color="tab:red", label="best")
        ax_fit.plot(gens, [g.mean_selected for g in generations], marker="o", ms=3,
                    color="tab:green", label="mean of the selected")
        ax_fit.plot(gens, [g.mean_population for g in generations], marker="o", ms=3,
                    color="tab:gray", label="mean of the population")
        ax_fit.set_ylim(0, 1.02)
        ax_fit.legend(loc="lower right", fontsize=8)
        summary.drawn["generations"] = len(generations)
    else:
        summary.missing.append("learner/generation")
        ax_fit.text(0.5, 0.5, "no learner/generation messages", ha="center", va="center",
                    transform=ax_fit.transAxes)
    ax_fit.set_xlabel("generation")
    ax_fit.set_ylabel("fitness")
    ax_fit.grid(True, alpha=0.3)
    ax_fit.set_title("fitness per generation")

    # ---- wheel speeds and step counters over time
    commands, n_commands = _series(log, "cmd/wheels")
    encoders, n_encoders = _series(log, "link/encoders")
    # the drive is what matters here: time from the first wheel command (learning came before)
    t0 = int(commands["t_ns"][0]) if n_commands else (log.start_ns or 0)
    time_label = ("time since the first wheel command (s)" if n_commands
                  else "time since the log's start (s)")
    if n_commands:
        t = _seconds(commands["t_ns"], t0)
        ax_speed.step(t, commands["left"], where="post", color="tab:blue",
                      label="left commanded")
        ax_speed.step(t, commands["right"], where="post", color="tab:orange",
                      label="right commanded")
        summary.drawn["commands"] = n_commands
    else:
        summary.missing.append("cmd/wheels")
    if n_encoders >= 2:
        t = _seconds(encoders["t_ns"], t0)
        left, right = encoders["left"], encoders["right"]
        dt = np.diff(t)
        ok = dt > 0
        mid = (t[1:] + t[:-1])[ok] / 2
        ax_speed.plot(mid, (np.diff(left)[ok] / dt[ok]), color="tab:blue", lw=0.8, ls=":",
                      label="left measured")
        ax_speed.plot(mid, (np.diff(right)[ok] / dt[ok]), color="tab:orange", lw=0.8, ls=":",
                      label="right measured")
        ax_steps.plot(t, left - left[0], color="tab:blue", label="left")
        ax_steps.plot(t, right - right[0], color="tab:orange", label="right")
        ax_steps.legend(loc="upper left", fontsize=8)
        summary.drawn["encoders"] = n_encoders
    else:
        summary.missing.append("link/encoders")
        ax_steps.text(0.5, 0.5, "no link/encoders messages", ha="center", va="center",
                      transform=ax_steps.transAxes)
    if ax_speed.get_legend_handles_labels()[0]:
        ax_speed.legend(loc="lower center", ncol=2, fontsize=8)
    else:
        ax_speed.text(0.5, 0.5, "no wheel commands or step counters", ha="center",
                      va="center", transform=ax_speed.transAxes)
    ax_speed.set_xlabel(time_label)
    ax_speed.set_ylabel("wheel speed (steps/s)")
    ax_speed.grid(True, alpha=0.3)
    ax_speed.set_title("wheel speeds")
    ax_steps.set_xlabel(time_label)
    ax_steps.set_ylabel("steps since the first reading")
    ax_steps.grid(True, alpha=0.3)
    ax_steps.set_title("step counters")
    if n_commands and n_encoders:
        end = max(_seconds(np.array([encoders["t_ns"][-1], commands["t_ns"][-1]]), t0))
        for ax in (ax_speed, ax_steps):
            ax.set_xlim(-0.5, end + 0.5)

    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.07, top=0.92, wspace=0.22, hspace=0.3)
    summary.path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(summary.path, dpi=dpi)
    plt.close(fig)
    return summary

