"""``epuck-hil learn``: learning alone (no robot, no bus): results on stdout, progress on stderr,
JSON, a plot."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from epuck_hil import exitcodes
from epuck_hil.commands import _common


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``learn`` sub-command."""
    parser = subparsers.add_parser(
        "learn",
        help="learn a demonstrated path with the EDA + PRRT-Connect (no robot)",
        description="Learn a path imitating the demonstration(s) with the paper's chromosome-level "
        "EDA and PRRT-Connect. One progress line per generation on stderr.",
    )
    parser.add_argument(
        "--demo",
        action="append",
        required=True,
        metavar="NAME|FILE",
        help="demonstration: sine, inverse-w, inverse-l, or a CSV/JSON file "
        "(repeat for several; fitness is the mean over them). A JSON file may state "
        '"units": "m", "cm" or "mm"; CSV has no units field: its numbers are demonstration '
        "units (--scale metres each)",
    )
    parser.add_argument(
        "--arena",
        metavar="FILE",
        help="arena TOML (bounds, obstacles, optional units = m|cm|mm); default: the "
        "built-in pattern's arena, or the demonstrations' bounding box padded by 10%% per side",
    )
    parser.add_argument(
        "--scale",
        type=_common.scale_m,
        default=0.05,
        metavar="M",
        help="metres per demonstration unit (default 0.05): converts files with units, the "
        "robot's radius and the reported clearance",
    )
    parser.add_argument(
        "--robot-radius",
        type=_common.robot_radius_m,
        default=0.0,
        metavar="M",
        help="the robot's radius in metres (default 0: a point robot; the e-puck is 0.037, "
        "the default of run and teach): obstacles are grown by it plus the clearance",
    )
    parser.add_argument(
        "--mode",
        choices=["paper", "improved"],
        default="improved",
        help="paper: faithful to the paper; improved (default): elitism, a "
        "tightening area, biased sampling and gene-level refinement",
    )
    parser.add_argument("--seed", type=_common.seed, default=0, help="random seed (default 0)")
    parser.add_argument("--generations", type=_common.positive_int, default=None,
                        help="generations (default 36)")
    parser.add_argument("--population", type=_common.positive_int, default=None,
                        help="paths per generation N (50)")
    parser.add_argument("--selected", type=_common.positive_int, default=None,
                        help="selected paths M (10)")
    _common.add_set_option(parser)
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument(
        "--plot", metavar="PNG", help="write a picture like the paper's Figs. 6-7 to PNG"
    )
    parser.add_argument("--quiet", action="store_true", help="no per-generation progress lines")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the learner and report; learner input errors propagate to the CLI (exit code 2)."""
    from learner.arena import load_arena
    from learner.demos import resolve_demonstration
    from learner.eda import GenerationStats, learn
    from learner.params import LearnerParameters

    if args.plot:
        from epuck_hil.viz.plot_learn import require_matplotlib
        from epuck_hil.viz.plotting import PlotUnavailableError

        try:
            require_matplotlib()  # fail before learning, not after
        except PlotUnavailableError as err:
            print(f"epuck-hil learn: {err}", file=sys.stderr)
            return exitcodes.BAD_INPUT
        folder = Path(args.plot).resolve().parent
        if not folder.is_dir():
            print(f"epuck-hil learn: --plot {args.plot}: folder {folder} does not exist",
                  file=sys.stderr)
            return exitcodes.BAD_INPUT
    demos = [resolve_demonstration(d, args.scale) for d in args.demo]
    arena = load_arena(args.arena, args.scale) if args.arena else None
    settings = {"robot_radius": args.robot_radius / args.scale, **_common.parameter_settings(args)}
    params = LearnerParameters.from_dict({**settings, "mode": args.mode})

    def progress(stats: GenerationStats) -> None:
        if not args.quiet:
            best = "none yet" if math.isnan(stats.best_so_far) else f"{stats.best_so_far:.3f}"
            note = f" ({stats.excluded}: not returned)" if stats.excluded else ""
            print(
                f"generation {stats.generation:3d}: best {best}{note} "
                f"selected {stats.mean_selected:.3f} population {stats.mean_population:.3f} "
                f"area {100 * stats.area_fraction:.1f}% {stats.elapsed_ms:.0f} ms",
                file=sys.stderr,
                flush=True,
            )

    result = learn(demos, arena, params, seed=args.seed, on_generation=progress)
    if args.plot:
        from epuck_hil.viz.plot_learn import plot_learn_result
        from epuck_hil.viz.plotting import PlotUnavailableError

        try:
            plot_learn_result(result, args.plot)
        except PlotUnavailableError as err:
            print(f"epuck-hil learn: {err}", file=sys.stderr)
            return exitcodes.BAD_INPUT
        print(f"picture written to {Path(args.plot).resolve()}", file=sys.stderr)
    if args.json:
        print(json.dumps(result.to_json(args.scale)))
    else:
        clearance = (
            f"smallest clearance {result.clearance * args.scale:.4f} m"
            if math.isfinite(result.clearance)
            else "no obstacles"
        )
        print(
            f"best fitness {result.best_fitness:.4f}, mean distance {result.mean_distance:.4f} "
            f"units ({100 * result.normalised_distance:.2f}% of the demo's length), "
            f"{len(result.history)} generations, collision-free {result.collision_free} "
            f"({clearance}), {result.elapsed_s:.2f} s"
        )
    return exitcodes.OK
