"""Learner parameters: every open point of the paper (docs/paper-notes.md) as a named field.

``mode="paper"`` runs the paper's loop only (Fig. 1: evaluate, select M, estimate the area, generate
N with PRRT-Connect; no elitism, fixed area dilation and impedance scale, no sampling bias, no
gene-level step). ``mode="improved"`` (default) keeps that loop and adds the mechanisms of the
paper's Section IV ("the next step"): elitism, an area that tightens as the selected paths converge,
Rand_Config biased toward the selected paths, and a gene-level refinement of the selected
chromosomes. The fields under "improved mode" are ignored in paper mode.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from learner.errors import ParameterError

__all__ = ["MODES", "LearnerParameters"]

MODES = ("paper", "improved")


@dataclass(frozen=True)
class LearnerParameters:
    """Parameters of :func:`learner.eda.learn`; defaults are those of docs/paper-notes.md.

    Paper's loop and PRRT-Connect:

    - ``mode``: ``"improved"`` (default) or ``"paper"``.
    - ``population`` N = 50 paths per generation; ``selected`` M = 10 (M < N).
    - ``step`` = 0.1 units: the Extend length of PRRT-Connect.
    - ``resample_points`` = 100: both paths are resampled to this many points by arc length.
    - ``weights`` = None: the diagonal of W in eq. 1 (None = identity).
    - ``sigma_rule`` = ``"std"``: Σ of Rand_Config is the standard deviation; ``"variance"``: Σ is
      the variance (std = √Σ).
    - ``sigma_distance`` = ``"nearest"``: which distance "distance(Γa, root(Γb))" of Rand_Config
      is: ``"nearest"`` (default), the smallest distance of any node of Γa to root(Γb), so Σ
      shrinks as the tree approaches it; ``"root"``, the distance from root(Γa) to root(Γb), the
      start–goal distance, constant per planner. ``sigma_rule`` applies to either.
    - ``extend_from`` = ``"sample"``: Extend grows the node of Γa nearest to q_rand (standard RRT);
      ``"other-tree"``: the node of Γa nearest to Γb (the paper's literal reading).
    - ``grid`` = 0.025 units: cell of the distribution-area raster.
    - ``dilation`` = 0.1 units: the envelope of the selected paths is dilated by this radius.
    - ``envelope`` = ``"filled"``: fill the region between the selected paths; ``"tube"``: the paths
      only.
    - ``impedance_scale`` ℓ = 1.0 units: Acceptance = exp(−distance to the area / ℓ).
    - ``mutation_probability`` P_m = 0.5: a node outside the area is accepted iff u > P_m with u ~
      U(0, Acceptance).
    - ``smoothing`` = 0.25 units: standard deviation (in arc length) of the Gaussian smoothing of
      each generated path; 0 disables it.
    - ``generations`` = 36: the maximum number of generations (the first population included).
    - ``target_fitness`` = None: stop once the best fitness reaches it.
    - ``stall`` = None: stop after this many generations without a better best fitness.

    Implementation choices (not in the paper):

    - ``max_iterations`` = 4000: PRRT-Connect iteration cap per planner.
    - ``robot_radius`` = 0 units: the robot's body; obstacles are grown by it (configuration
      space). ``clearance`` = 0.05 units: every path keeps this much more from obstacles (0 when
      the start or goal is closer). The planner keeps step/4 more still, which smoothing may cut.
    - ``path_points`` = 200: every chromosome is stored as this many equally spaced points.
    - ``max_turn`` = 10 degrees: smoothness bound of the returned path (on a 200-point resampling;
      the demonstration's own largest turn where it is sharper) and of refined paths.
    - ``subgoal_spacing`` = 1.0 units (improved mode): the chromosome is built along the
      demonstration, PRRT-Connect joining sub-goals this far apart along its arc length, so any
      demonstration (closed, crossing itself, spiralling, round walls) can be imitated.
    - ``demo_band`` = 0.3 units (improved mode): the first distribution area is the demonstration
      dilated by this, in free space.

    Improved mode:

    - ``elites`` = None: how many of the selected compete in the next generation (None = M).
    - ``tighten`` = 1.5: the area's dilation is ``tighten`` × the spread of the selected paths (mean
      distance to the best one), within [``min_dilation``, ``dilation``]; ℓ shrinks in proportion. 0
      keeps the paper's fixed dilation.
    - ``min_dilation`` = 0.05 units.
    - ``bias`` = 0.5: probability that q_rand is a point of a selected path just ahead of the
      growing tree, plus N(0, (dilation/2)²) (see learner.prrt).
    - ``refine_steps`` = 8, ``refine_offspring`` λ = 3, ``refine_share`` = 0.8, ``refine_modes`` K =
      12, ``refine_sigma`` = 0.1 units, ``refine_local`` = 0.5, ``refine_pull`` = 0.25: the
      gene-level refinement of the selected chromosomes, ``refine_steps`` rounds of a (1+λ)
      evolution strategy per selected path on its waypoints. Each round draws λ·M offspring:
      ``refine_share`` of them perturb the fittest selected path, the rest the others in proportion
      to M − rank. Offspring are smooth perturbations (sine modes 1…K of the arc length, amplitude ∝
      1/k) or, with probability ``refine_local``, local moves (a Gaussian bump of random centre and
      width 2–15 % of the path) or, with probability ``refine_pull``, pulls toward the demonstration
      (each point a random fraction of the way to the demonstration's point at the same arc length,
      over a Gaussian stretch of random centre and width 2–100 % of the path; the fitness compares
      exactly those points). An offspring whose largest turn (each joint's turn rescaled to equal
      spacing) exceeds ``max_turn`` × 0.99 and its parent's has its corners eased once (round
      obstacles); if it still does, or touches an obstacle, it is dropped before it is scored (it
      costs no fitness evaluation); the fittest remaining offspring of a path replaces it if fitter,
      then the other offspring replace the least fit selected paths they beat ((M + λ) selection).
      The per-path step size starts at ``refine_sigma`` and follows a success rule: × e^{(1 − p)/2}
      after a round in which the path improved, × e^{−p/2} otherwise, with p = 1 − 0.8^√n for its n
      offspring (the 1/5 rule at n = 1): it settles where the path improves in a fraction p of the
      rounds.
    """

    mode: str = "improved"
    population: int = 50
    selected: int = 10
    step: float = 0.1
    resample_points: int = 100
    weights: tuple[float, ...] | None = None
    sigma_rule: str = "std"
    sigma_distance: str = "nearest"
    extend_from: str = "sample"
    grid: float = 0.025
    dilation: float = 0.1
    envelope: str = "filled"
    impedance_scale: float = 1.0
    mutation_probability: float = 0.5
    smoothing: float = 0.25
    generations: int = 36
    target_fitness: float | None = None
    stall: int | None = None
    max_iterations: int = 4000
    robot_radius: float = 0.0
    clearance: float = 0.05
    path_points: int = 200
    max_turn: float = 10.0
    subgoal_spacing: float = 1.0
    demo_band: float = 0.3
    elites: int | None = None
    tighten: float = 1.5
    min_dilation: float = 0.05
    bias: float = 0.5
    refine_steps: int = 8
    refine_offspring: int = 3
    refine_share: float = 0.8
    refine_modes: int = 12
    refine_sigma: float = 0.1
    refine_local: float = 0.5
    refine_pull: float = 0.25

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def improved(self) -> bool:
        """True in improved mode."""
        return self.mode == "improved"

    def to_dict(self) -> dict[str, Any]:
        """All fields as JSON-friendly values."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if out["weights"] is not None:
            out["weights"] = list(out["weights"])
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LearnerParameters:
        """Build from a mapping; unknown names and bad values raise a field-named ParameterError."""
        names = {f.name for f in dataclasses.fields(cls)}
        for key in data:
            if key not in names:
                raise ParameterError(f"unknown learner parameter {key!r}")
        kwargs = dict(data)
        if kwargs.get("weights") is not None:
            w = kwargs["weights"]
            if not isinstance(w, (list, tuple)):
                raise ParameterError(f"weights: expected a list of numbers, got {w!r}")
            kwargs["weights"] = tuple(w)
        return cls(**kwargs)

    def replace(self, **changes: Any) -> LearnerParameters:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _validate(p: LearnerParameters) -> None:
    def need(ok: bool, name: str, what: str) -> None:
        if not ok:
            raise ParameterError(f"{name}: {what}, got {getattr(p, name)!r}")

    choices = {
        "mode": MODES,
        "sigma_rule": ("std", "variance"),
        "sigma_distance": ("nearest", "root"),
        "extend_from": ("sample", "other-tree"),
        "envelope": ("filled", "tube"),
    }
    for name, allowed in choices.items():
        need(getattr(p, name) in allowed, name, "must be one of " + ", ".join(allowed))
    ints = {
        "population": 2,
        "selected": 1,
        "resample_points": 2,
        "generations": 1,
        "max_iterations": 1,
        "path_points": 3,
        "refine_steps": 0,
        "refine_offspring": 1,
        "refine_modes": 1,
    }
    for name, low in ints.items():
        v = getattr(p, name)
        need(_is_int(v) and v >= low, name, f"must be an integer ≥ {low}")
    need(p.selected < p.population, "selected", f"must be smaller than population ({p.population})")
    positive = ("step", "grid", "impedance_scale", "min_dilation", "subgoal_spacing", "demo_band")
    for name in positive:
        v = getattr(p, name)
        need(_is_num(v) and v > 0, name, "must be a positive number")
    non_negative = ("dilation", "smoothing", "robot_radius", "clearance", "tighten", "refine_sigma")
    for name in non_negative:
        v = getattr(p, name)
        need(_is_num(v) and v >= 0, name, "must be a number ≥ 0")
    need(
        _is_num(p.mutation_probability) and 0 <= p.mutation_probability <= 1,
        "mutation_probability",
        "must be in [0, 1]",
    )
    need(_is_num(p.bias) and 0 <= p.bias <= 1, "bias", "must be in [0, 1]")
    need(_is_num(p.refine_local) and 0 <= p.refine_local <= 1, "refine_local", "must be in [0, 1]")
    need(_is_num(p.refine_pull) and 0 <= p.refine_pull <= 1, "refine_pull", "must be in [0, 1]")
    need(_is_num(p.refine_share) and 0 <= p.refine_share <= 1, "refine_share", "must be in [0, 1]")
    need(_is_num(p.max_turn) and 0 < p.max_turn <= 180, "max_turn", "must be in (0, 180] degrees")
    if p.target_fitness is not None:
        need(
            _is_num(p.target_fitness) and 0 < p.target_fitness <= 1,
            "target_fitness",
            "must be in (0, 1] or None",
        )
    if p.stall is not None:
        need(_is_int(p.stall) and p.stall >= 1, "stall", "must be an integer ≥ 1 or None")
    if p.elites is not None:
        need(
            _is_int(p.elites) and 0 <= p.elites <= p.selected,
            "elites",
            f"must be an integer in [0, selected={p.selected}] or None",
        )
    if p.weights is not None:
        ok = (
            isinstance(p.weights, tuple)
            and len(p.weights) >= 1
            and all(_is_num(w) and w >= 0 for w in p.weights)
            and any(w > 0 for w in p.weights)
        )
        need(ok, "weights", "must be a tuple of numbers ≥ 0 (the diagonal of W), not all 0")
