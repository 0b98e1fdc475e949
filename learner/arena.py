"""The arena: bounds, obstacles (circle/sphere, box, 2-D polygon), TOML, exact collision checks.

Obstacles are closed sets: a point on an obstacle's boundary collides. Every check is vectorised
over points or segments and exact for the three shapes (no sampling along segments), with an
optional ``margin`` that inflates each obstacle (circles exactly; boxes by their bounding box, which
is conservative; polygons exactly, by the distance to their edges). Bounds are never inflated.

TOML format (DESIGN.md)::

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

from learner.errors import ArenaFormatError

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
    """A simple 2-D polygon (convex or not): ``vertices`` (k, 2), k ≥ 3, implicitly closed."""

    vertices: np.ndarray


Obstacle = Circle | Box | Polygon
CompiledGeometry = tuple[
    bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int
]
"""An arena as flat arrays for the compiled planner (see :meth:`Arena.compiled_geometry`)."""


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments a-b, broadcast over leading axes (last axis =
    coordinates)."""
    d = b - a
    dd = (d * d).sum(-1)
    t = ((p - a) * d).sum(-1) / np.where(dd > 0, dd, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * d
    return np.sqrt(((p - closest) ** 2).sum(-1))


def _cross2(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


class Arena:
    """Bounds (m, 2) and a list of obstacles, with vectorised point and segment collision checks."""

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
        circles = [o for o in self.obstacles if isinstance(o, Circle)]
        boxes = [o for o in self.obstacles if isinstance(o, Box)]
        self._polygons = [o for o in self.obstacles if isinstance(o, Polygon)]
        if self._polygons and m != 2:
            raise ArenaFormatError(
                f"{source}: polygon obstacles need a 2-D arena, this one is {m}-D"
            )
        self._centers = np.array([c.center for c in circles], dtype=float).reshape(-1, m)
        self._radii = np.array([c.radius for c in circles], dtype=float)
        self._box_lo = np.array([x.min for x in boxes], dtype=float).reshape(-1, m)
        self._box_hi = np.array([x.max for x in boxes], dtype=float).reshape(-1, m)
        edges = []
        owners = []
        for k, poly in enumerate(self._polygons):
            v = np.asarray(poly.vertices, dtype=float)
            edges.append(np.concatenate((v, np.roll(v, -1, axis=0)), axis=1))
            owners.append(np.full(len(v), k))
        self._edges = np.concatenate(edges) if edges else np.zeros((0, 4))
        self._edge_owner = np.concatenate(owners) if owners else np.zeros(0, dtype=int)
        self._compiled: CompiledGeometry | None = None

    # ------------------------------------------------------------------ construction
    @property
    def dim(self) -> int:
        """Number of dimensions m."""
        return int(self.bounds.shape[0])

    @property
    def has_obstacles(self) -> bool:
        """True if the arena has at least one obstacle."""
        return bool(self.obstacles)

    @property
    def volume(self) -> float:
        """Area (volume in m dimensions) of the bounding box."""
        return float(np.prod(self.bounds[:, 1] - self.bounds[:, 0]))

    def compiled_geometry(self) -> CompiledGeometry:
        """The arena as flat arrays for the compiled planner (:mod:`learner.compiled`):
        (has_obstacles, bounds (m, 2), centres (C, m), radii (C,), box corners (B, m) twice,
        polygon edges (E, 4), their owners (E,), number of polygons)."""
        cached = self._compiled
        if cached is None:
            f64 = np.ascontiguousarray
            cached = (
                self.has_obstacles,
                f64(self.bounds, dtype=float),
                f64(self._centers, dtype=float),
                f64(self._radii, dtype=float),
                f64(self._box_lo, dtype=float),
                f64(self._box_hi, dtype=float),
                f64(self._edges, dtype=float),
                f64(self._edge_owner, dtype=np.int64),
                len(self._polygons),
            )
            self._compiled = cached
        return cached

    @classmethod
    def around(cls, demos: Sequence[object], pad: float = 0.1) -> Arena:
        """The demonstrations' bounding box, padded by ``pad`` of its extent per side."""
        pts = np.vstack([np.asarray(getattr(d, "points", d), dtype=float) for d in demos])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        extent = hi - lo
        # A flat dimension (all points share a coordinate) still needs some room.
        extent = np.where(extent > 0, extent, max(float(extent.max()), 1.0))
        return cls(np.column_stack((lo - pad * extent, hi + pad * extent)), source="default arena")

    def to_dict(self) -> dict[str, object]:
        """The arena in the TOML layout, as plain lists (for JSON)."""
        obs: list[dict[str, object]] = []
        for o in self.obstacles:
            if isinstance(o, Circle):
                obs.append({"circle": {"center": o.center.tolist(), "radius": o.radius}})
            elif isinstance(o, Box):
                obs.append({"box": {"min": o.min.tolist(), "max": o.max.tolist()}})
            else:
                obs.append({"polygon": o.vertices.tolist()})
        return {"bounds": self.bounds.tolist(), "obstacles": obs}

    # ------------------------------------------------------------------ checks
    def _as_points(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        if p.shape[-1] != self.dim:
            raise ValueError(f"points have {p.shape[-1]} coordinates, the arena has {self.dim}")
        return p

    def in_bounds(self, points: np.ndarray) -> np.ndarray:
        """Boolean array: points (…, m) inside the bounds (closed)."""
        p = self._as_points(points)
        return np.asarray(((p >= self.bounds[:, 0]) & (p <= self.bounds[:, 1])).all(axis=-1))

    def points_free(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean array: points (…, m) inside the bounds and outside every (inflated) obstacle."""
        p = self._as_points(points)
        shape = p.shape[:-1]
        flat = p.reshape(-1, self.dim)
        free = self.in_bounds(flat)
        if len(self._radii):
            d = np.sqrt(((flat[:, None, :] - self._centers[None]) ** 2).sum(-1))
            free &= ~(d <= self._radii[None] + margin).any(axis=1)
        if len(self._box_lo):
            inside = (flat[:, None, :] >= self._box_lo[None] - margin) & (
                flat[:, None, :] <= self._box_hi[None] + margin
            )
            free &= ~np.any(np.all(inside, axis=2), axis=1)
        if self._polygons:
            free &= ~self._points_in_polygons(flat, margin)
        return free.reshape(shape)

    def _points_in_polygons(self, p: np.ndarray, margin: float) -> np.ndarray:
        e = self._edges
        x0, y0, x1, y1 = (e[:, k][None] for k in range(4))
        px, py = p[:, 0:1], p[:, 1:2]
        crosses = ((y0 > py) != (y1 > py)) & (
            px < x0 + (py - y0) * (x1 - x0) / np.where(y1 != y0, y1 - y0, 1.0)
        )
        hit = np.zeros(len(p), dtype=bool)
        for k in range(len(self._polygons)):
            sel = self._edge_owner == k
            hit |= (crosses[:, sel].sum(axis=1) % 2) == 1
        d = _point_segment_distance(p[:, None, :], e[None, :, :2], e[None, :, 2:])
        hit |= (d <= margin).any(axis=1)
        return hit

    def segments_free(self, a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean array: segments a→b (…, m) inside the bounds, touching no obstacle (exact)."""
        pa = self._as_points(a)
        pb = self._as_points(b)
        shape = np.broadcast_shapes(pa.shape, pb.shape)[:-1]
        fa = np.broadcast_to(pa, (*shape, self.dim)).reshape(-1, self.dim)
        fb = np.broadcast_to(pb, (*shape, self.dim)).reshape(-1, self.dim)
        # Bounds are convex: both endpoints inside means the whole segment is.
        free = self.in_bounds(fa) & self.in_bounds(fb)
        if len(self._radii):
            d = _point_segment_distance(self._centers[None], fa[:, None, :], fb[:, None, :])
            free &= ~(d <= self._radii[None] + margin).any(axis=1)
        if len(self._box_lo):
            free &= ~self._segments_hit_boxes(fa, fb, margin)
        if self._polygons:
            free &= ~self._segments_hit_polygons(fa, fb, margin)
        return free.reshape(shape)

    def _segments_hit_boxes(self, a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
        lo = self._box_lo[None] - margin  # (1, B, m)
        hi = self._box_hi[None] + margin
        a3 = a[:, None, :]
        d = (b - a)[:, None, :]
        zero = d == 0
        safe = np.where(zero, 1.0, d)
        t0 = (lo - a3) / safe
        t1 = (hi - a3) / safe
        tlo = np.where(zero, -np.inf, np.minimum(t0, t1))
        thi = np.where(zero, np.inf, np.maximum(t0, t1))
        # A dimension where the segment does not move must already be inside the slab.
        outside_flat = zero & ((a3 < lo) | (a3 > hi))
        tmin = np.maximum(tlo.max(axis=2), 0.0)
        tmax = np.minimum(thi.min(axis=2), 1.0)
        hit = (tmin <= tmax) & ~outside_flat.any(axis=2)
        return hit.any(axis=1)

    def _segments_hit_polygons(self, a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
        e = self._edges
        # A segment that does not cross any edge touches a polygon only if it lies inside it.
        hit = self._points_in_polygons(a, margin) | self._points_in_polygons(b, margin)
        ax, ay = a[:, 0:1], a[:, 1:2]
        rx, ry = (b - a)[:, 0:1], (b - a)[:, 1:2]
        cx, cy = e[None, :, 0], e[None, :, 1]
        sx, sy = e[None, :, 2] - cx, e[None, :, 3] - cy
        denom = _cross2(rx, ry, sx, sy)
        qpx, qpy = cx - ax, cy - ay
        par = denom == 0
        sd = np.where(par, 1.0, denom)
        t = _cross2(qpx, qpy, sx, sy) / sd
        u = _cross2(qpx, qpy, rx, ry) / sd
        cross = ~par & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
        hit |= cross.any(axis=1)
        if margin > 0 or par.any():
            # Segment–edge distance (covers collinear overlaps and the margin).
            p0, p1 = e[None, :, :2], e[None, :, 2:]
            a2, b2 = a[:, None, :], b[:, None, :]
            d = np.minimum.reduce(
                [
                    _point_segment_distance(a2, p0, p1),
                    _point_segment_distance(b2, p0, p1),
                    _point_segment_distance(p0, a2, b2),
                    _point_segment_distance(p1, a2, b2),
                ]
            )
            hit |= (d <= margin).any(axis=1)
        return hit

    def paths_free(self, paths: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean (B,): every segment of each polyline in the batch (B, R, m) is free."""
        p = self._as_points(paths)
        return self.paths_free_coords(np.ascontiguousarray(p.transpose(2, 0, 1)), margin)

    def paths_free_coords(self, c: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """:meth:`paths_free` of polylines given coordinate-first, (m, B, R)."""
        b, r = c.shape[1], c.shape[2]
        if r < 2:
            return np.ones(b, dtype=bool)  # no segment
        if not self.obstacles:
            # Bounds are convex: a polyline is inside iff its points are.
            return np.asarray(self._in_bounds_coords(c).all(axis=-1))
        a = c[:, :, :-1].reshape(self.dim, -1)
        e = c[:, :, 1:].reshape(self.dim, -1)
        return np.asarray(self.segments_free_coords(a, e, margin).reshape(b, r - 1).all(axis=1))

    def _in_bounds_coords(self, c: np.ndarray) -> np.ndarray:
        inside = (c[0] >= self.bounds[0, 0]) & (c[0] <= self.bounds[0, 1])
        for k in range(1, self.dim):
            inside &= c[k] >= self.bounds[k, 0]
            inside &= c[k] <= self.bounds[k, 1]
        return inside

    def segments_free_coords(self, a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """:meth:`segments_free` of segments given coordinate-first, a and b (m, N): the same exact
        tests, computed row by row (no tiny innermost axis)."""
        m = self.dim
        free = self._in_bounds_coords(a) & self._in_bounds_coords(b)
        if not self.obstacles or not free.any():
            return free
        d = b - a
        dd = d[0] * d[0]
        for k in range(1, m):
            dd += d[k] * d[k]
        dd_safe = np.where(dd > 0, dd, 1.0)
        for center, radius in zip(self._centers, self._radii, strict=True):
            # Distance from the centre to the closest point of each segment (as in segments_free).
            pa = center[0] - a[0]
            t = pa * d[0]
            for k in range(1, m):
                t += (center[k] - a[k]) * d[k]
            t /= dd_safe
            np.clip(t, 0.0, 1.0, out=t)
            diff = center[0] - (a[0] + t * d[0])
            dist = diff * diff
            for k in range(1, m):
                diff = center[k] - (a[k] + t * d[k])
                dist += diff * diff
            free &= ~(np.sqrt(dist) <= radius + margin)
        for lo_box, hi_box in zip(self._box_lo, self._box_hi, strict=True):
            tmin = np.zeros_like(dd)
            tmax = np.ones_like(dd)
            outside = np.zeros(dd.shape, dtype=bool)
            for k in range(m):
                lo_k = lo_box[k] - margin
                hi_k = hi_box[k] + margin
                zero = d[k] == 0
                safe = np.where(zero, 1.0, d[k])
                t0 = (lo_k - a[k]) / safe
                t1 = (hi_k - a[k]) / safe
                tmin = np.maximum(tmin, np.where(zero, -np.inf, np.minimum(t0, t1)))
                tmax = np.minimum(tmax, np.where(zero, np.inf, np.maximum(t0, t1)))
                outside |= zero & ((a[k] < lo_k) | (a[k] > hi_k))
            free &= ~((tmin <= tmax) & ~outside)
        if self._polygons:
            rows = np.flatnonzero(free)
            if rows.size:
                free[rows] = ~self._segments_hit_polygons(a[:, rows].T, b[:, rows].T, margin)
        return free

    def validate_endpoints(self, start: np.ndarray, goal: np.ndarray) -> None:
        """Raise ArenaFormatError if start or goal is outside the bounds or inside an obstacle."""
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
        area2 = np.sum(
            verts[:, 0] * np.roll(verts[:, 1], -1) - np.roll(verts[:, 0], -1) * verts[:, 1]
        )
        if abs(area2) == 0:
            raise ArenaFormatError(f"{where}.polygon: the vertices enclose no area")
        return Polygon(verts)
    raise ArenaFormatError(f"{where}: unknown obstacle kind {kind!r} (circle, box, polygon)")


def arena_from_dict(doc: dict[str, object], source: str = "arena") -> Arena:
    """Build an arena from the parsed TOML layout, with errors that name the field."""
    unknown = set(doc) - {"bounds", "obstacles"}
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
    return Arena(bounds, obstacles, source=source)


def load_arena(path: str | Path) -> Arena:
    """Load an arena TOML file; errors are ArenaFormatError naming the file and the field."""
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
    return arena_from_dict(doc, p.name)
