"""A picture of a learning run like the paper's Figs. 6 and 7 (matplotlib, the ``plot`` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from epuck_hil.viz.plotting import pyplot


def _pyplot() -> Any:
    return pyplot("--plot")


def require_matplotlib() -> None:
    """Raise PlotUnavailableError now if matplotlib cannot be imported."""
    _pyplot()


def _draw_arena(ax: Any, arena: Any) -> None:
    from matplotlib.patches import Circle, Patch, Polygon, Rectangle

    from learner.arena import Box
    from learner.arena import Circle as CircleObstacle

    for obstacle in arena.obstacles:
        patch: Patch
        if isinstance(obstacle, CircleObstacle):
            patch = Circle(tuple(obstacle.center[:2]), obstacle.radius)
        elif isinstance(obstacle, Box):
            lo, hi = obstacle.min[:2], obstacle.max[:2]
            patch = Rectangle(tuple(lo), hi[0] - lo[0], hi[1] - lo[1])
        else:
            patch = Polygon(obstacle.vertices, closed=True)
        patch.set_facecolor("0.35")
        patch.set_edgecolor("black")
        ax.add_patch(patch)
    ax.set_xlim(*arena.bounds[0])
    ax.set_ylim(*arena.bounds[1])
    ax.set_aspect("equal")


def plot_learn_result(result: Any, path: str | Path) -> None:
    """Write a PNG: demonstration, final area, last population, best path, fitness curves."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    (ax_demo, ax_best, ax_curve), (ax_area, ax_pop, ax_info) = axes
    arena = result.arena
    for ax in (ax_demo, ax_best, ax_area, ax_pop):
        _draw_arena(ax, arena)
    for demo in result.demos:
        pts = demo.points
        for ax in (ax_demo, ax_best, ax_area, ax_pop):
            ax.plot(
                pts[:, 0],
                pts[:, 1],
                color="tab:blue",
                lw=2 if ax is ax_demo else 1,
                alpha=1.0 if ax is ax_demo else 0.6,
            )
    ax_demo.set_title("demonstration")
    best = result.best_path
    radius = float(result.parameters.robot_radius)
    if radius > 0:  # the robot's body along the path
        from matplotlib.patches import Circle

        for point in best[:: max(1, len(best) // 40), :2]:
            ax_best.add_patch(Circle(tuple(point), radius, color="tab:red", alpha=0.08, lw=0))
    ax_best.plot(best[:, 0], best[:, 1], color="tab:red", lw=2)
    if result.subgoals is not None and len(result.subgoals) > 2:
        sub = result.subgoals
        ax_best.plot(sub[:, 0], sub[:, 1], "o", color="tab:orange", ms=3, label="sub-goals")
        ax_best.legend(loc="lower right", fontsize=8)
    ax_best.set_title(f"returned path (fitness {result.best_fitness:.3f})")
    area = result.final_area
    if area is not None and area.mask.ndim == 2:
        g = area.grid
        extent = (
            g.origin[0],
            g.origin[0] + g.shape[0] * g.cell,
            g.origin[1],
            g.origin[1] + g.shape[1] * g.cell,
        )
        ax_area.imshow(
            area.mask.T,
            origin="lower",
            extent=extent,
            cmap="Greens",
            alpha=0.6,
            interpolation="nearest",
        )
        ax_area.set_title(f"final distribution area ({100 * area.fraction:.1f}% of the arena)")
    for p in result.final_population:
        ax_pop.plot(p[:, 0], p[:, 1], color="0.4", lw=0.6, alpha=0.6)
    ax_pop.set_title(f"last population ({len(result.final_population)} paths)")
    gens = [h.generation for h in result.history]
    ax_curve.plot(
        gens, [h.best_so_far for h in result.history], label="best returned", color="tab:red"
    )
    best_selected = [h.best for h in result.history]
    ax_curve.plot(gens, best_selected, ":", label="best selected", color="tab:red")
    ax_curve.plot(
        gens, [h.mean_selected for h in result.history], label="mean of selected", color="tab:green"
    )
    ax_curve.plot(
        gens,
        [h.mean_population for h in result.history],
        label="mean of population",
        color="tab:gray",
    )
    ax_curve.set_xlabel("generation")
    ax_curve.set_ylabel("fitness")
    ax_curve.set_ylim(0, 1.02)
    ax_curve.grid(True, alpha=0.3)
    ax_curve.legend(loc="lower right")
    ax_curve.set_title("evolution")
    ax_info.axis("off")
    ms = np.mean([h.elapsed_ms for h in result.history]) if result.history else 0.0
    lines = [
        f"mode {result.parameters.mode}, seed {result.seed}",
        f"best fitness {result.best_fitness:.4f}",
        f"mean distance {result.mean_distance:.4f} units",
        f"normalised distance {100 * result.normalised_distance:.2f} % of the demo length",
        f"collision-free {result.collision_free}, robot radius {radius:.3g} units",
        f"smallest clearance {result.clearance:.3g} units",
        f"largest turn {result.max_turn_deg:.1f}° (200 points)",
        f"{len(result.history)} generations, {ms:.0f} ms per generation",
    ]
    ax_info.text(0.0, 1.0, "\n".join(lines), va="top", family="monospace")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
