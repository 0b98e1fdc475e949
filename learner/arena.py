"""The arena: bounds, obstacles (circle/sphere, box, 2-D polygon), TOML, exact collision checks.

Obstacles are closed sets: a point on an obstacle's boundary collides. Every check is exact for the
three shapes (the distance from a segment to each obstacle, :mod:`learner.compiled`), with an
optional ``margin``: a segment is free if it is farther than ``margin`` from every obstacle (the
obstacles grown by the robot's radius and the clearance: the configuration space). Bounds hold the
robot's centre and are never grown. A polygon may be self-intersecting (even-odd rule).

TOML format (DESIGN.md); ``units`` (m, cm or mm, optional) is the unit of every number in the
file, converted to demonstration units by the scale (metres per unit); without it the numbers are
already in demonstration units::

    units = "m"
    bounds = [[-0.5, 6.8], [-2.0, 2.0]]          # one [min, max] per dimension
    [[obstacles]]
    circle = { center = [1.57, 0.9], radius = 0.3 }
    [[obstacles]]
    box = { min = [3.0, -0.2], max = [3.4, 0.4] }
    [[obstacles]]
    polygon = [[4.0, 1.0], [4.5, 1.6], [4.2, 1.8]]
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learner import compiled
from learner.errors import ArenaFormatError, LearnerInputError

__all__ = ["Arena", "Box", "Circle", "Obstacle", "Polygon", "load_arena"]


@dataclass(frozen=True, eq=False)
class Circle:
    """A disc (a sphere in m dimensions): ``center`` (m,), ``radius`` > 0."""

    center: np.ndarray
    radius: float


@dataclass(frozen=True, eq=False)
class Box:
    """An axis-aligned box: corners ``min`` and ``max`` (m,), min < max in every dimension."""

    min: np.ndarray
    max: np.ndarray


@dataclass(frozen=True, eq=False)
class Polygon:
    """A 2-D polygon: ``vertices`` (k, 2), k ≥ 3, implicitly closed; convex or not, and
    self-intersecting allowed (even-odd rule)."""

    vertices: np.ndarray


Obstacle = Circle | Box | Polygon
CompiledGeometry = tuple[
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int
]
"""An arena as flat arrays for :mod:`learner.compiled` (see :meth:`Arena.compiled_geometry`)."""

UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""The length units a demonstration or arena file may state, in metres."""


def unit_factor(units: object, scale: float, where: str) -> float:
    """Demonstration units per file unit: ``units`` (m, cm, mm) in metres ÷ ``scale`` (m/unit);
    an unknown unit raises :class:`LearnerInputError` naming ``where``."""
    if not isinstance(units, str) or units not in UNITS_M:
        known = ", ".join(UNITS_M)
        raise LearnerInputError(f"{where}: units: {units!r} is not a known unit ({known})")
    return UNITS_M[units] / scale


class Arena:
    """Bounds (m, 2) and a list of obstacles, with exact point and segment collision checks."""

    def __init__(
        self,
        bounds: Sequence[Sequence[float]] | np.ndarray,
        obstacles: Iterable[Obstacle] = (),
        *,
        source: str = "arena",
    ) -> None:
        b = np.array(bounds, dtype=float)
        if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 2:
            raise ArenaFormatError(f"{source}: bounds: expected one [min, max] per dimension (≥ 2)")
        if not np.isfinite(b).all() or not (b[:, 0] < b[:, 1]).all():
            raise ArenaFormatError(f"{source}: bounds: need finite min < max in every dimension")
        self.bounds = b
        self.source = source
        self.obstacles: list[Obstacle] = list(obstacles)
        m = self.dim
        polygons = [o for o in self.obstacles if isinstance(o, Polygon)]
        if polygons and m != 2:
            raise ArenaFormatError(
                f"{source}: polygon obstacles need a 2-D arena, this one is {m}-D"
            )
        circles = [o for o in self.obstacles if isinstance(o, Circle)]
        boxes = [o for o in self.obstacles if isinstance(o, Box)]
        if m == 2:  # a box is a polygon: exact edge distances instead of a search
            polygons += [
                Polygon(
                    np.array(
                        [
                            [b.min[0], b.min[1]],
                            [b.max[0], b.min[1]],
                            [b.max[0], b.max[1]],
                            [b.min[0], b.max[1]],
                        ]
                    )
                )
                for b in boxes
            ]
            boxes = []
        edges = []
        for k, poly in enumerate(polygons):
            v = np.asarray(poly.vertices, dtype=float)
            edges.append(np.column_stack((v, np.roll(v, -1, axis=0), np.full(len(v), k))))
        e = np.concatenate(edges) if edges else np.zeros((0, 5))
        f64 = np.ascontiguousarray
        self._geometry: CompiledGeometry = (
            f64(b),
            f64(np.array([c.center for c in circles], dtype=float).reshape(-1, m)),
            f64(np.array([c.radius for c in circles], dtype=float)),
            f64(np.array([x.min for x in boxes], dtype=float).reshape(-1, m)),
            f64(np.array([x.max for x in boxes], dtype=float).reshape(-1, m)),
            f64(e[:, :4]),
            f64(e[:, 4].astype(np.int64)),
            len(polygons),
        )

    @property
    def dim(self) -> int:
        """Number of dimensions m."""
        return int(self.bounds.shape[0])

    @property
    def has_obstacles(self) -> bool:
        """True if the arena has at least one obstacle."""
        return bool(self.obstacles)

    def compiled_geometry(self) -> CompiledGeometry:
        """(bounds (m, 2), circle centres (C, m), radii (C,), box corners (B, m) twice, polygon
        edges (E, 4), the polygon of each edge (E,), number of polygons)."""
        return self._geometry

    @classmethod
    def around(cls, demos: Sequence[object], pad: float = 0.1, room: float = 0.0) -> Arena:
        """The demonstrations' bounding box, padded by ``pad`` of its extent and ``room`` units
        per side."""
        pts = np.vstack([np.asarray(getattr(d, "points", d), dtype=float) for d in demos])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        extent = hi - lo
        # A flat dimension (all points share a coordinate) still needs some room.
        extent = np.where(extent > 0, extent, max(float(extent.max()), 1.0))
        grow = pad * extent + room
        return cls(np.column_stack((lo - grow, hi + grow)), source="default arena")

    def to_dict(self) -> dict[str, object]:
        """The arena in the TOML layout (demonstration units), as plain lists (for JSON)."""
        obs: list[dict[str, object]] = []
        for o in self.obstacles:
            if isinstance(o, Circle):
                obs.append({"circle": {"center": o.center.tolist(), "radius": o.radius}})
            elif isinstance(o, Box):
                obs.append({"box": {"min": o.min.tolist(), "max": o.max.tolist()}})
            else:
                obs.append({"polygon": o.vertices.tolist()})
        return {"bounds": self.bounds.tolist(), "obstacles": obs}

    def _as_points(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        if p.shape[-1] != self.dim:
            raise ValueError(f"points have {p.shape[-1]} coordinates, the arena has {self.dim}")
        return p

    def in_bounds(self, points: np.ndarray) -> np.ndarray:
        """Boolean array: points (…, m) inside the bounds (closed)."""
        p = self._as_points(points)
        return np.asarray(((p >= self.bounds[:, 0]) & (p <= self.bounds[:, 1])).all(axis=-1))

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Distance of points (…, m) to the nearest obstacle (0 inside one, inf if none)."""
        p = self._as_points(points)
        flat = np.ascontiguousarray(p.reshape(-1, self.dim))
        out = compiled.point_distances(flat, self._geometry)
        return np.asarray(out).reshape(p.shape[:-1])

    def points_free(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean array: points (…, m) inside the bounds and farther than ``margin`` from every
        obstacle."""
        return np.asarray(self.in_bounds(points) & (self.distances(points) > margin))

    def segments_free(self, a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean array: segments a→b (…, m) inside the bounds and farther than ``margin`` from
        every obstacle (exact)."""
        pa, pb = np.broadcast_arrays(self._as_points(a), self._as_points(b))
        seg = np.ascontiguousarray(np.stack((pa, pb), axis=-2).reshape(-1, 2, self.dim))
        return np.asarray(compiled.paths_clear(seg, self._geometry, float(margin))).reshape(
            pa.shape[:-1]
        )

    def paths_free(self, paths: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean (B,): every segment of each polyline in the batch (B, R, m) is free."""
        p = np.ascontiguousarray(self._as_points(paths), dtype=float)
        return np.asarray(compiled.paths_clear(p, self._geometry, float(margin)))

    def clearance(self, path: np.ndarray) -> float:
        """Smallest distance from the polyline (R, m) to the obstacles (inf if none)."""
        p = np.ascontiguousarray(self._as_points(path), dtype=float)
        return float(compiled.path_clearance(p, self._geometry))

    def validate_endpoints(self, start: np.ndarray, goal: np.ndarray, margin: float = 0.0) -> None:
        """Raise ArenaFormatError if start or goal is outside the bounds or within ``margin`` of
        an obstacle."""
        for label, point in (("start", start), ("goal", goal)):
            p = np.asarray(point, dtype=float)
            if p.shape != (self.dim,):
                raise ArenaFormatError(
                    f"{self.source}: {label} has {p.size} coordinates, the arena has {self.dim}"
                )
            if not bool(self.in_bounds(p)):
                raise ArenaFormatError(
                    f"{self.source}: {label} {p.tolist()} is outside the bounds "
                    f"{self.bounds.tolist()}"
                )
            if not bool(self.points_free(p)):
                raise ArenaFormatError(f"{self.source}: {label} {p.tolist()} is inside an obstacle")
            if not bool(self.points_free(p, margin)):
                d = float(self.distances(p))
                raise ArenaFormatError(
                    f"{self.source}: {label} {p.tolist()} is {d:.3g} units from an obstacle, "
                    f"closer than the robot's radius plus the clearance ({margin:.3g})"
                )


# ---------------------------------------------------------------------- TOML


def _number_list(value: object, where: str, length: int | None = None) -> np.ndarray:
    if not isinstance(value, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
    ):
        raise ArenaFormatError(f"{where}: expected a list of numbers, got {value!r}")
    arr = np.array(value, dtype=float)
    if length is not None and len(arr) != length:
        raise ArenaFormatError(f"{where}: expected {length} numbers, got {len(arr)}")
    if not np.isfinite(arr).all():
        raise ArenaFormatError(f"{where}: values must be finite")
    return arr


def _parse_obstacle(spec: object, where: str, m: int) -> Obstacle:
    if not isinstance(spec, dict) or len(spec) != 1:
        raise ArenaFormatError(f"{where}: expected exactly one of circle, box, polygon")
    ((kind, value),) = spec.items()
    if kind == "circle":
        if not isinstance(value, dict) or set(value) != {"center", "radius"}:
            raise ArenaFormatError(f"{where}.circle: expected {{ center = [...], radius = r }}")
        center = _number_list(value["center"], f"{where}.circle.center", m)
        r = value["radius"]
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (0 < r < math.inf):
            raise ArenaFormatError(f"{where}.circle.radius: must be a positive number, got {r!r}")
        return Circle(center, float(r))
    if kind == "box":
        if not isinstance(value, dict) or set(value) != {"min", "max"}:
            raise ArenaFormatError(f"{where}.box: expected {{ min = [...], max = [...] }}")
        lo = _number_list(value["min"], f"{where}.box.min", m)
        hi = _number_list(value["max"], f"{where}.box.max", m)
        if not (lo < hi).all():
            raise ArenaFormatError(f"{where}.box: min must be < max in every dimension")
        return Box(lo, hi)
    if kind == "polygon":
        if m != 2:
            raise ArenaFormatError(f"{where}.polygon: polygons need a 2-D arena, this one is {m}-D")
        if not isinstance(value, list) or len(value) < 3:
            raise ArenaFormatError(f"{where}.polygon: expected at least 3 [x, y] vertices")
        verts = np.array([_number_list(v, f"{where}.polygon[{i}]", 2) for i, v in enumerate(value)])
        if np.linalg.matrix_rank(verts - verts[0]) < 2:
            raise ArenaFormatError(f"{where}.polygon: the vertices lie on one line")
        return Polygon(verts)
    raise ArenaFormatError(f"{where}: unknown obstacle kind {kind!r} (circle, box, polygon)")


def arena_from_dict(doc: dict[str, object], source: str = "arena", scale: float = 0.05) -> Arena:
    """Build an arena from the parsed TOML layout, with errors that name the field; a ``units``
    field converts every number to demonstration units (``scale`` metres per unit)."""
    unknown = set(doc) - {"bounds", "obstacles", "units"}
    if unknown:
        raise ArenaFormatError(f"{source}: unknown field {sorted(unknown)[0]!r}")
    if "bounds" not in doc:
        raise ArenaFormatError(f"{source}: bounds: missing")
    raw = doc["bounds"]
    if not isinstance(raw, list) or len(raw) < 2:
        raise ArenaFormatError(f"{source}: bounds: expected one [min, max] per dimension (≥ 2)")
    bounds = np.array([_number_list(b, f"{source}: bounds[{i}]", 2) for i, b in enumerate(raw)])
    for i, (lo, hi) in enumerate(bounds):
        if not lo < hi:
            raise ArenaFormatError(f"{source}: bounds[{i}]: min {lo} must be < max {hi}")
    m = len(bounds)
    obstacles_raw = doc.get("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise ArenaFormatError(f"{source}: obstacles: expected an array of tables [[obstacles]]")
    obstacles = [
        _parse_obstacle(o, f"{source}: obstacles[{i}]", m) for i, o in enumerate(obstacles_raw)
    ]
    if "units" in doc:
        try:
            f = unit_factor(doc["units"], scale, source)
        except LearnerInputError as err:
            raise ArenaFormatError(str(err)) from None
        bounds = bounds * f
        obstacles = [_scaled(o, f) for o in obstacles]
    return Arena(bounds, obstacles, source=source)


def _scaled(o: Obstacle, f: float) -> Obstacle:
    if isinstance(o, Circle):
        return Circle(o.center * f, o.radius * f)
    if isinstance(o, Box):
        return Box(o.min * f, o.max * f)
    return Polygon(o.vertices * f)


def load_arena(path: str | Path, scale: float = 0.05) -> Arena:
    """Load an arena TOML file (``scale``: metres per demonstration unit, for ``units``); errors
    are ArenaFormatError naming the file and the field."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ArenaFormatError(f"{p}: no such file") from None
    except OSError as err:
        raise ArenaFormatError(f"{p}: cannot read ({err})") from err
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ArenaFormatError(f"{p.name}: not valid TOML ({err})") from err
    return arena_from_dict(doc, p.name, scale)
