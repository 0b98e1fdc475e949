"""Demonstrations: the paper's three patterns, CSV/JSON loaders, arc-length resampling.

A demonstration is a path ``points`` of shape ``(n, m)`` (n ≥ 2 points, m ≥ 2 dimensions); its first
and last points are the start and the goal.

Built-in patterns (units are the demonstration's own; the three share one scale, length 6–8 units):

``sine``
    y = sin x for x ∈ [0, 2π], 1000 points; start (0, 0), goal (2π, 0); length 7.640.
    Arena x ∈ [−0.5, 6.8], y ∈ [−2, 2].
``inverse-w``
    The letter W flipped upside down (two peaks, an "M"): y = −0.65·cos(4πx/5) for x ∈ [0, 5], 1000
    points; start (0, −0.65), goal (5, −0.65), peaks (1.25, 0.65) and (3.75, 0.65), middle valley
    (2.5, −0.65); length 7.47, smallest radius of curvature 0.24.
    Arena x ∈ [−0.5, 5.5], y ∈ [−2, 2].
``inverse-l``
    The letter L flipped upside down (a "Γ"): up the stroke from (0, −1.5) to (0, 1.0), a quarter
    circle of radius 0.5 centred on (0.5, 1.0), then along the bar from (0.5, 1.5) to the goal (4.0,
    1.5); length 6.785, extent x ∈ [0, 4], y ∈ [−1.5, 1.5]. Arena x ∈ [−0.5, 4.5], y ∈ [−2, 2].

File formats (DESIGN.md): CSV with one point per row ``x,y[,z…]``, an optional header row and ``#``
comments; JSON ``{"points": [[x, y], …], "units": "m" | "cm" | "mm"}`` (``units`` optional: the
points are converted to demonstration units, ``scale`` metres each; CSV is in demonstration units).
Errors are :class:`DemoFormatError` with a one-line message naming the file, the line (or point
index) and the reason. Large files (10⁶ points) are parsed with numpy and kept whole.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from learner import compiled
from learner.arena import unit_factor
from learner.errors import DemoFormatError, LearnerInputError

__all__ = [
    "BUILTIN_DEMOS",
    "Demonstration",
    "builtin_demo",
    "load_demonstration",
    "path_length",
    "resample_arc_length",
    "resolve_demonstration",
]

MIN_SPAN = 1e-9
"""A demonstration spans at least this much of its largest coordinate (or of 1): below it its
arc length underflows or is lost in rounding, and the learner's sub-goals come out NaN."""


@dataclass(frozen=True, eq=False)
class Demonstration:
    """A demonstrated path: ``points`` (n, m), a name, its units, an optional arena hint."""

    points: np.ndarray
    name: str = "demo"
    units: str = "unit"
    arena_bounds: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        pts = validate_points(self.points, self.name)
        object.__setattr__(self, "points", pts)
        if self.arena_bounds is not None:
            object.__setattr__(self, "arena_bounds", np.asarray(self.arena_bounds, dtype=float))

    @property
    def start(self) -> np.ndarray:
        """The first point of the demonstration."""
        return self.points[0]

    @property
    def goal(self) -> np.ndarray:
        """The last point of the demonstration."""
        return self.points[-1]

    @property
    def dim(self) -> int:
        """The number of dimensions m."""
        return int(self.points.shape[1])

    @property
    def length(self) -> float:
        """The arc length of the demonstration, in its units."""
        return path_length(self.points)


def validate_points(points: object, where: str = "demo") -> np.ndarray:
    """``points`` as a finite (n, m) float array with two distinct points at least, spanning
    :data:`MIN_SPAN` of its largest coordinate (or of 1), or raise."""
    try:
        pts = np.array(points, dtype=float)
    except (TypeError, ValueError) as err:
        raise DemoFormatError(
            f"{where}: points are not an (n, m) array of numbers ({err})"
        ) from err
    if pts.ndim != 2:
        raise DemoFormatError(f"{where}: points must be an (n, m) array, got shape {pts.shape}")
    if pts.shape[0] == 0:
        raise DemoFormatError(f"{where}: no points")
    if pts.shape[1] < 2:
        raise DemoFormatError(f"{where}: points need at least 2 coordinates, got {pts.shape[1]}")
    if pts.shape[0] == 1:
        raise DemoFormatError(f"{where}: only one point; a path needs at least two")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise DemoFormatError(f"{where}: point {i} is not finite: {pts[i].tolist()}")
    if not (pts != pts[0]).any():
        raise DemoFormatError(f"{where}: all {pts.shape[0]} points are the same point")
    span = float(np.ptp(pts, axis=0).max())
    least = MIN_SPAN * max(1.0, float(np.abs(pts).max()))
    if span < least:  # (its arc length would underflow, or drown in rounding)
        raise DemoFormatError(f"{where}: the points span {span:.3g}, too little for a path "
                              f"(at least {least:.3g})")
    return pts


def path_length(points: np.ndarray) -> float:
    """Arc length of a polyline (n, m)."""
    pts = np.asarray(points, dtype=float)
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def resample_arc_length(points: np.ndarray, n: int) -> np.ndarray:
    """Resample a polyline to ``n`` points equally spaced by arc length (endpoints kept exactly)."""
    if n < 2:
        raise ValueError("n must be at least 2")
    return resample_batch(np.asarray(points, dtype=float)[None], n)[0]


def resample_batch(paths: np.ndarray, n: int) -> np.ndarray:
    """Resample polylines (B, R, m) to (B, n, m) equally spaced by arc length."""
    return np.asarray(compiled.resample(np.ascontiguousarray(paths, dtype=float), n))


# --- built-in patterns ----------------------------------------------------------------------------


def _sine() -> np.ndarray:
    x = np.linspace(0.0, 2.0 * math.pi, 1000)
    return np.column_stack((x, np.sin(x)))


def _inverse_w() -> np.ndarray:
    x = np.linspace(0.0, 5.0, 1000)
    return np.column_stack((x, -0.65 * np.cos(4.0 * math.pi * x / 5.0)))


def _inverse_l() -> np.ndarray:
    up = np.column_stack((np.zeros(400), np.linspace(-1.5, 1.0, 400, endpoint=False)))
    ang = np.linspace(math.pi, math.pi / 2.0, 130, endpoint=False)
    arc = np.column_stack((0.5 + 0.5 * np.cos(ang), 1.0 + 0.5 * np.sin(ang)))
    bar = np.column_stack((np.linspace(0.5, 4.0, 470), np.full(470, 1.5)))
    return np.vstack((up, arc, bar))


_BUILTINS: dict[str, tuple[Callable[[], np.ndarray], list[list[float]]]] = {
    "sine": (_sine, [[-0.5, 6.8], [-2.0, 2.0]]),
    "inverse-w": (_inverse_w, [[-0.5, 5.5], [-2.0, 2.0]]),
    "inverse-l": (_inverse_l, [[-0.5, 4.5], [-2.0, 2.0]]),
}

BUILTIN_DEMOS: tuple[str, ...] = tuple(_BUILTINS)
"""Names of the built-in demonstrations."""


def builtin_demo(name: str) -> Demonstration:
    """The built-in demonstration ``name`` (see :data:`BUILTIN_DEMOS`) with its arena hint."""
    try:
        make, bounds = _BUILTINS[name]
    except KeyError:
        known = ", ".join(BUILTIN_DEMOS)
        raise DemoFormatError(f"unknown built-in demonstration {name!r} (known: {known})") from None
    return Demonstration(make(), name=name, units="unit", arena_bounds=np.array(bounds))


def resolve_demonstration(name_or_path: str | Path, scale: float = 0.05) -> Demonstration:
    """A built-in name, or else a CSV/JSON file path (``scale``: see :func:`load_demonstration`)."""
    if isinstance(name_or_path, str) and name_or_path in _BUILTINS:
        return builtin_demo(name_or_path)
    return load_demonstration(name_or_path, scale)


# --- loaders --------------------------------------------------------------------------------------


def load_demonstration(path: str | Path, scale: float = 0.05) -> Demonstration:
    """Load a demonstration file: ``.json`` is JSON, anything else CSV.

    A JSON file's ``units`` (m, cm, mm) converts its points to demonstration units, ``scale``
    metres each; without ``units`` (and in CSV) the points are in demonstration units already.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DemoFormatError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise DemoFormatError(f"{p}: is a directory, not a demonstration file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise DemoFormatError(f"{p}: cannot read ({err})") from err
    units = "unit"
    if p.suffix.lower() == ".json":
        pts, stated = _parse_json(text, p.name)
        if stated is not None:
            try:
                pts = pts * unit_factor(stated, scale, p.name)
            except LearnerInputError as err:
                raise DemoFormatError(str(err)) from None
            units = stated
    else:
        pts = _parse_csv(text, p.name)
    return Demonstration(validate_points(pts, p.name), name=p.stem, units=units)


def _parse_json(text: str, where: str) -> tuple[np.ndarray, str | None]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise DemoFormatError(f"{where} line {err.lineno}: not valid JSON ({err.msg})") from err
    except RecursionError:
        raise DemoFormatError(f"{where}: nested too deeply to be a demonstration") from None
    if not isinstance(doc, dict) or "points" not in doc:
        raise DemoFormatError(f'{where}: expected an object {{"points": [[x, y], ...]}}')
    units = doc.get("units")
    raw = doc["points"]
    if not isinstance(raw, list):
        raise DemoFormatError(f"{where}: points: must be a list of [x, y, ...] lists")
    if not raw:
        raise DemoFormatError(f"{where}: points: empty, no points")
    dim = None
    for i, row in enumerate(raw):
        if not isinstance(row, list):
            raise DemoFormatError(f"{where}: points[{i}]: must be a list of numbers, got {row!r}")
        if dim is None:
            dim = len(row)
        elif len(row) != dim:
            raise DemoFormatError(
                f"{where}: points[{i}]: {len(row)} values, expected {dim} like points[0]"
            )
        for j, v in enumerate(row):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DemoFormatError(f"{where}: points[{i}][{j}]: {v!r} is not a number")
            if not math.isfinite(v):
                raise DemoFormatError(f"{where}: points[{i}][{j}]: {v!r} is not finite")
    return np.array(raw, dtype=float), units


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _parse_csv(text: str, where: str) -> np.ndarray:
    lines = text.splitlines()
    # First data line (skip blanks and comments); it is a header if it is not all numbers.
    first = None
    for i, line in enumerate(lines):
        body = line.split("#", 1)[0].strip()
        if body:
            first = i
            break
    if first is None:
        raise DemoFormatError(f"{where}: empty file, no points")
    header_tokens = [t.strip() for t in lines[first].split("#", 1)[0].split(",")]
    skip = first + 1 if not all(_is_number(t) for t in header_tokens) else first
    if skip == first + 1 and all(_is_number(t) or not t for t in header_tokens):
        skip = first  # empty fields: report as a data error below, not as a header
    data_lines = lines[skip:]
    # Fast path: numpy's C parser. On any problem, a line-by-line scan finds the culprit.
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            arr = np.loadtxt(data_lines, delimiter=",", comments="#", dtype=float, ndmin=2)
    except ValueError:
        arr = None
    if arr is not None and arr.size and np.isfinite(arr).all():
        return arr
    if arr is not None and arr.size == 0:
        raise DemoFormatError(f"{where}: no points (only a header or comments)")
    _scan_csv(data_lines, skip, where)
    raise DemoFormatError(f"{where}: cannot parse as CSV points")  # pragma: no cover


def _scan_csv(data_lines: list[str], offset: int, where: str) -> None:
    """Raise the DemoFormatError for the first bad line (1-based line numbers of the file)."""
    dim = None
    first_line = None
    for k, line in enumerate(data_lines):
        lineno = offset + k + 1
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        tokens = [t.strip() for t in body.split(",")]
        for t in tokens:
            if not t:
                raise DemoFormatError(f"{where} line {lineno}: empty field")
            try:
                v = float(t)
            except ValueError:
                raise DemoFormatError(f"{where} line {lineno}: {t!r} is not a number") from None
            if not math.isfinite(v):
                raise DemoFormatError(f"{where} line {lineno}: {t!r} is not finite")
        if dim is None:
            dim, first_line = len(tokens), lineno
        elif len(tokens) != dim:
            raise DemoFormatError(
                f"{where} line {lineno}: {len(tokens)} values, "
                f"expected {dim} as on line {first_line}"
            )
