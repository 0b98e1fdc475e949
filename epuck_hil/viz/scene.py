"""Foxglove well-known schemas (the subset we write), builders, and the ``/viz/*`` channels derived
from bus messages: the one source of what the recorder writes and the live viewer serves.

Foxglove recognises a JSON channel by its schema *name* (``foxglove.SceneUpdate``,
``foxglove.PoseInFrame``, ``foxglove.Log``). The schema documents below follow the JSON Schemas
published in the foxglove-sdk repository (``schemas/jsonschema/*.json``): same titles, property
names, types and ``required`` lists. Only the primitives we draw are spelled out in full; the
other primitive arrays of a ``SceneEntity`` (arrows, cubes, …) are required by the published schema,
so we always write them, empty, and describe them here just as arrays of objects.

:class:`VizListener` turns decoded bus messages into :class:`VizMessage` records (topic, schema
name, JSON bytes, times) and does no I/O: the recorder writes them into MCAP, the viewer logs them
on its Foxglove channels. :class:`SceneState` folds scene updates back into the current scene (a
late client, a seek in a log).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from epuck_hil import messages
from learner.demos import BUILTIN_DEMOS, builtin_demo

FRAME_ID = "odom"
"""The frame every ``/viz`` message is drawn in: the odometry frame, metres."""

SCENE_TOPIC = "/viz/scene"
POSE_TOPIC = "/viz/pose"
LOG_TOPIC = "/viz/log"

SCENE_UPDATE = "foxglove.SceneUpdate"
POSE_IN_FRAME = "foxglove.PoseInFrame"
LOG = "foxglove.Log"

TOPICS: dict[str, str] = {SCENE_TOPIC: SCENE_UPDATE, POSE_TOPIC: POSE_IN_FRAME, LOG_TOPIC: LOG}
"""Foxglove topic → schema name."""

LINE_STRIP = 0
"""``foxglove.LineType.LINE_STRIP``: connected segments 0-1, 1-2, …"""

# foxglove.LogLevel
UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL = range(6)

Color = tuple[float, float, float, float]

DEMONSTRATION_COLOR: Color = (0.55, 0.55, 0.55, 1.0)
LEARNED_COLOR: Color = (0.12, 0.47, 0.71, 1.0)
EXECUTED_COLOR: Color = (1.0, 0.50, 0.05, 1.0)
OBSTACLE_COLOR: Color = (0.70, 0.10, 0.10, 1.0)
GROWN_COLOR: Color = (0.85, 0.45, 0.45, 0.7)
POPULATION_COLOR: Color = (0.17, 0.63, 0.17, 0.15)
BEST_COLOR: Color = (0.17, 0.63, 0.17, 1.0)
AREA_COLOR: Color = (0.58, 0.40, 0.74, 0.8)

# ----------------------------------------------------------------------------------- schemas

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


def _xyz(title: str, names: str = "xyz") -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {n: {"type": "number"} for n in names},
        "required": list(names),
    }


_COLOR = {
    "title": "foxglove.Color",
    "type": "object",
    "properties": {c: {"type": "number"} for c in "rgba"},
    "required": list("rgba"),
}
_POSE = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {
        "position": _xyz("foxglove.Vector3"),
        "orientation": _xyz("foxglove.Quaternion", "xyzw"),
    },
    "required": ["position", "orientation"],
}
_LINE_PRIMITIVE = {
    "title": "foxglove.LinePrimitive",
    "description": "A primitive representing a series of points connected by lines",
    "type": "object",
    "properties": {
        "type": {
            "title": "foxglove.LineType",
            "oneOf": [
                {"title": "LINE_STRIP", "const": 0},
                {"title": "LINE_LOOP", "const": 1},
                {"title": "LINE_LIST", "const": 2},
            ],
        },
        "pose": _POSE,
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _xyz("foxglove.Point3")},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    },
    "required": [
        "type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices",
    ],
}
_OTHER_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")
_SCENE_ENTITY = {
    "title": "foxglove.SceneEntity",
    "description": "A visual element in a 3D scene.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": {
            "type": "array",
            "items": {
                "title": "foxglove.KeyValuePair",
                "type": "object",
                "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
                "required": ["key", "value"],
            },
        },
        "lines": {"type": "array", "items": _LINE_PRIMITIVE},
        **{name: {"type": "array", "items": {"type": "object"}} for name in _OTHER_PRIMITIVES},
    },
    "required": [
        "timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
        "spheres", "cylinders", "lines", "triangles", "texts", "models",
    ],
}

SCHEMAS: dict[str, dict[str, Any]] = {
    SCENE_UPDATE: {
        "title": SCENE_UPDATE,
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": {
                "type": "array",
                "items": {
                    "title": "foxglove.SceneEntityDeletion",
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "type": {
                            "title": "foxglove.SceneEntityDeletionType",
                            "oneOf": [
                                {"title": "MATCHING_ID", "const": 0},
                                {"title": "ALL", "const": 1},
                            ],
                        },
                        "id": {"type": "string"},
                    },
                    "required": ["timestamp", "type", "id"],
                },
            },
            "entities": {"type": "array", "items": _SCENE_ENTITY},
        },
        "required": ["deletions", "entities"],
    },
    POSE_IN_FRAME: {
        "title": POSE_IN_FRAME,
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
        "required": ["timestamp", "frame_id", "pose"],
    },
    LOG: {
        "title": LOG,
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "level": {
                "title": "foxglove.LogLevel",
                "oneOf": [
                    {"title": name, "const": value}
                    for value, name in enumerate(
                        ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
                    )
                ],
            },
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
    },
}
"""Schema name → JSON Schema document (the subset of the published one that we write)."""


def schema_bytes(name: str) -> bytes:
    """A Foxglove schema as compact UTF-8 JSON bytes."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode("utf-8")


def encode(obj: dict[str, Any]) -> bytes:
    """Compact UTF-8 JSON bytes of a built Foxglove message."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


# ---------------------------------------------------------------------------------- builders


def timestamp(t_ns: int) -> dict[str, int]:
    """Foxglove ``time`` from integer nanoseconds: ``{"sec": s, "nsec": ns}``."""
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _identity_pose() -> dict[str, Any]:
    return {
        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


def _color(color: Color) -> dict[str, float]:
    r, g, b, a = color
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


def line_strip(
    points: Iterable[Sequence[float]], color: Color, thickness: float = 0.004
) -> dict[str, Any]:
    """A ``foxglove.LinePrimitive`` LINE_STRIP through 2-D (or 3-D) points, metres."""
    pts = []
    for p in points:
        z = float(p[2]) if len(p) > 2 else 0.0
        pts.append({"x": float(p[0]), "y": float(p[1]), "z": z})
    return {
        "type": LINE_STRIP,
        "pose": _identity_pose(),
        "thickness": float(thickness),
        "scale_invariant": False,
        "points": pts,
        "color": _color(color),
        "colors": [],
        "indices": [],
    }


def scene_entity(
    entity_id: str,
    t_ns: int,
    lines: Sequence[dict[str, Any]],
    *,
    frame_id: str = FRAME_ID,
    metadata: dict[str, str] | None = None,
) -> dict[str, Any]:
    """A ``foxglove.SceneEntity`` with line primitives (and the other primitive arrays empty)."""
    entity: dict[str, Any] = {
        "timestamp": timestamp(t_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
        "lines": list(lines),
    }
    for name in _OTHER_PRIMITIVES:
        entity[name] = []
    return entity


def scene_update(entities: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` that adds or replaces ``entities`` (no deletions)."""
    return {"deletions": [], "entities": list(entities)}


def pose_in_frame(
    t_ns: int, x: float, y: float, theta: float, *, frame_id: str = FRAME_ID
) -> dict[str, Any]:
    """A ``foxglove.PoseInFrame`` for a planar pose (heading ``theta`` about +z)."""
    half = 0.5 * float(theta)
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": float(x), "y": float(y), "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
        },
    }


def log_entry(t_ns: int, level: int, message: str, name: str) -> dict[str, Any]:
    """A ``foxglove.Log`` line from process or node ``name``."""
    return {
        "timestamp": timestamp(t_ns),
        "level": int(level),
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }


def scene_deletion(t_ns: int, entity_id: str | None = None) -> dict[str, Any]:
    """A ``foxglove.SceneEntityDeletion``: of the entity ``entity_id``, or of all (None)."""
    return {"timestamp": timestamp(t_ns), "type": 1 if entity_id is None else 0,
            "id": entity_id or ""}


# ------------------------------------------------------------------------ scene from the bus

EXECUTED_PIECE_NS = 250_000_000
"""Log time between two pieces of the executed path drawn while the robot drives."""

DRAWN_POINTS = 500
"""Demonstration and paths are drawn with at most this many points (every k-th point)."""

CIRCLE_SEGMENTS = 48


DRAWN_TYPES: tuple[type[Any], ...] = (
    messages.JobRequest, messages.Generation, messages.LearnerResult, messages.Pose,
    messages.ExecResult, messages.Fault, messages.LinkStatus,
)
"""The bus messages the ``/viz`` channels are derived from (:meth:`VizListener.on_message`
returns nothing for the others)."""


@dataclass(frozen=True, slots=True)
class VizMessage:
    """One derived Foxglove message: ``topic`` (``/viz/…``), its schema name, its JSON bytes."""

    topic: str
    schema_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


def _viz(topic: str, obj: dict[str, Any], log_time: int, publish_time: int) -> VizMessage:
    return VizMessage(topic, TOPICS[topic], encode(obj), int(log_time), int(publish_time))


def _circle(center: Sequence[float], radius: float) -> list[list[float]]:
    cx, cy = float(center[0]), float(center[1])
    angles = [2.0 * math.pi * k / CIRCLE_SEGMENTS for k in range(CIRCLE_SEGMENTS + 1)]
    return [[cx + radius * math.cos(a), cy + radius * math.sin(a)] for a in angles]


def _rectangle(lo: Sequence[float], hi: Sequence[float], margin: float = 0.0) -> list[list[float]]:
    x0, y0, x1, y1 = lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]


def offset_polygon(vertices: Sequence[Sequence[float]], margin: float) -> list[list[float]]:
    """The outline of a simple polygon grown by ``margin`` (closed: the first point repeated).

    Convex corners get a circular arc of radius ``margin`` (the exact Minkowski sum with a disc);
    a reflex corner gets the meeting point of its two offset edges, exact while ``margin`` is
    smaller than the polygon's features.
    """
    pts = [(float(v[0]), float(v[1])) for v in vertices]
    n = len(pts)
    area2 = sum(pts[i][0] * pts[(i + 1) % n][1] - pts[(i + 1) % n][0] * pts[i][1]
                for i in range(n))
    ccw = area2 > 0

    def normal(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
        dx, dy = b[0] - a[0], b[1] - a[1]
        length = math.hypot(dx, dy) or 1.0
        return (dy / length, -dx / length) if ccw else (-dy / length, dx / length)

    out: list[list[float]] = []
    for i in range(n):
        prev, here, nxt = pts[i - 1], pts[i], pts[(i + 1) % n]
        n1, n2 = normal(prev, here), normal(here, nxt)
        turn = (here[0] - prev[0]) * (nxt[1] - here[1]) - (here[1] - prev[1]) * (nxt[0] - here[0])
        convex = (turn > 0) == ccw
        if convex:
            a1, a2 = math.atan2(n1[1], n1[0]), math.atan2(n2[1], n2[0])
            sweep = (a2 - a1) % (2.0 * math.pi) if ccw else -((a1 - a2) % (2.0 * math.pi))
            steps = max(1, math.ceil(abs(sweep) / (2.0 * math.pi / CIRCLE_SEGMENTS)))
            for k in range(steps + 1):
                a = a1 + sweep * k / steps
                out.append([here[0] + margin * math.cos(a), here[1] + margin * math.sin(a)])
        else:
            denominator = 1.0 + n1[0] * n2[0] + n1[1] * n2[1]
            factor = margin / denominator if denominator > 1e-9 else margin
            out.append([here[0] + factor * (n1[0] + n2[0]), here[1] + factor * (n1[1] + n2[1])])
    out.append(list(out[0]))
    return out


def arena_outlines(
    arena: Mapping[str, Any], to_floor: Any, grow_m: float | None, scale: float = 0.05
) -> tuple[list[list[list[float]]], list[list[list[float]]]]:
    """(obstacles, body-grown obstacles) of an arena document, as floor polylines.

    ``to_floor`` maps demonstration-unit points to metres; ``grow_m`` (the body's radius, metres;
    None: no grown outlines) grows circles exactly, boxes by their bounding box and polygons by
    :func:`offset_polygon`: the shapes the planner keeps the robot's centre out of.
    """
    from learner.arena import Box, Circle, arena_from_dict

    parsed = arena_from_dict(dict(arena), "job arena", scale)
    if parsed.dim != 2:
        return [], []
    shapes: list[list[list[float]]] = []
    grown: list[list[list[float]]] = []
    scale = abs(to_floor([[1.0, 0.0]])[0][0] - to_floor([[0.0, 0.0]])[0][0])
    for obstacle in parsed.obstacles:
        if isinstance(obstacle, Circle):
            (center,) = to_floor([obstacle.center.tolist()])
            radius = float(obstacle.radius) * scale
            shapes.append(_circle(center, radius))
            if grow_m is not None:
                grown.append(_circle(center, radius + grow_m))
        elif isinstance(obstacle, Box):
            lo, hi = to_floor([obstacle.min.tolist(), obstacle.max.tolist()])
            shapes.append(_rectangle(lo, hi))
            if grow_m is not None:
                grown.append(_rectangle(lo, hi, grow_m))
        else:
            vertices = to_floor(obstacle.vertices.tolist())
            shapes.append([*vertices, vertices[0]])
            if grow_m is not None:
                grown.append(offset_polygon(vertices, grow_m))
    return shapes, grown


def _drawn(points: Sequence[Sequence[float]]) -> list[list[float]]:
    """At most :data:`DRAWN_POINTS` points of a polyline (2-D) for display: every k-th point and
    the last."""
    pts = [[float(p[0]), float(p[1])] for p in points]
    if len(pts) <= DRAWN_POINTS:
        return pts
    kept = pts[:: math.ceil((len(pts) - 1) / (DRAWN_POINTS - 1))]
    return kept if kept[-1] is pts[-1] else [*kept, pts[-1]]


def _builtin_points(name: str | None) -> list[list[float]] | None:
    """The points of a built-in demonstration named in a job (the job carries only the name)."""
    if name not in BUILTIN_DEMOS:
        return None
    return [[float(p[0]), float(p[1])] for p in builtin_demo(name).points.tolist()]


class SceneState:
    """The current 3-D scene: entities by id, updated by ``foxglove.SceneUpdate`` objects."""

    def __init__(self) -> None:
        self.entities: dict[str, dict[str, Any]] = {}

    def apply(self, update: Mapping[str, Any]) -> None:
        """Apply the deletions, then add or replace the entities, as Foxglove's 3-D panel does."""
        for deletion in update.get("deletions", ()):
            if deletion.get("type") == 1:
                self.entities.clear()
            else:
                self.entities.pop(deletion.get("id", ""), None)
        for entity in update.get("entities", ()):
            self.entities[entity["id"]] = entity

    def snapshot(self) -> dict[str, Any]:
        """One ``foxglove.SceneUpdate`` that draws the whole scene after clearing the panel."""
        return {"deletions": [scene_deletion(0)], "entities": list(self.entities.values())}


class VizListener:
    """The ``/viz/*`` messages derived from one robot's bus messages, with the scene's state.

    Feed it every decoded bus message in order (:meth:`on_message`), liveliness changes
    (:meth:`on_liveliness`) and rejected payloads (:meth:`on_malformed`); each call returns the
    :class:`VizMessage` records to write or send, in order. The scene, in the odometry frame
    (metres; demonstration units become ``(p - origin) * scale``, origin the demonstration's
    first point), holds: ``obstacles`` and, when the job carries the body's
    radius (``robot_radius_m``), ``obstacles_grown``; ``demonstration``; per generation the
    ``population`` (faint), ``best_path`` and ``distribution_area`` (its outline) from the
    generations that carry them (:mod:`epuck_hil.viz.learning`);
    ``learned_path``; the executed path growing in pieces (``executed_path/N``, one every
    :data:`EXECUTED_PIECE_NS` of log time from ``exec/pose``), replaced by the final
    ``executed_path`` of ``exec/result``. A scene update carries every entity that changed but
    the pieces only with their own; :attr:`scene` is the whole scene (:meth:`snapshot`).
    """

    def __init__(self, *, executed_piece_ns: int = EXECUTED_PIECE_NS) -> None:
        self.scene = SceneState()
        self._piece_ns = int(executed_piece_ns)
        self._scale: float | None = None
        self._origin: list[float] | None = None
        self._explicit_demo = False
        self._link_state: tuple[bool, str] | None = None
        self._pieces: list[str] = []
        self._trail: list[list[float]] = []
        self._trail_time: int | None = None

    # ------------------------------------------------------------------------- geometry

    def _to_floor(self, points: Sequence[Sequence[float]]) -> list[list[float]]:
        scale = self._scale if self._scale is not None else 1.0
        origin = self._origin if self._origin is not None else [0.0, 0.0]
        return [[(float(p[0]) - origin[0]) * scale, (float(p[1]) - origin[1]) * scale]
                for p in points]

    def _entity(self, entity_id: str, t_ns: int, polylines: Iterable[Sequence[Sequence[float]]],
                color: Color, thickness: float = 0.004) -> dict[str, Any]:
        lines = [line_strip(points, color, thickness) for points in polylines if len(points) > 1]
        return scene_entity(entity_id, t_ns, lines)

    def _scene(self, t_ns: int, entities: Sequence[dict[str, Any]],
               deletions: Sequence[dict[str, Any]] = ()) -> list[VizMessage]:
        update = {"deletions": list(deletions), "entities": list(entities)}
        self.scene.apply(update)
        return [_viz(SCENE_TOPIC, update, t_ns, t_ns)]

    def _log(self, t_ns: int, log_time: int, level: int, text: str, name: str) -> VizMessage:
        return _viz(LOG_TOPIC, log_entry(t_ns, level, text, name), log_time, log_time)

    # --------------------------------------------------------------------------- inputs

    def set_demonstration(
        self,
        points: Sequence[Sequence[float]],
        t_ns: int,
        *,
        scale: float | None = None,
        origin: Sequence[float] | None = None,
    ) -> list[VizMessage]:
        """Draw ``points`` (demonstration units) as the demonstration; it wins over the job's.

        ``scale`` defaults to the job's (else 1), ``origin`` to the first point.
        """
        self._explicit_demo = True
        return self._set_demo(points, t_ns, scale, origin)

    def _set_demo(self, points: Sequence[Sequence[float]], t_ns: int, scale: float | None,
                  origin: Sequence[float] | None) -> list[VizMessage]:
        if scale is not None:
            self._scale = float(scale)
        first = origin if origin is not None else points[0]
        self._origin = [float(first[0]), float(first[1])]
        demo = self._entity("demonstration", t_ns, [self._to_floor(_drawn(points))],
                            DEMONSTRATION_COLOR)
        return self._scene(t_ns, [demo])

    def on_liveliness(self, name: str, alive: bool, t_ns: int) -> list[VizMessage]:
        """A ``/viz/log`` line for a node's liveliness token appearing or going."""
        level = INFO if alive else WARNING
        text = f"{name} is alive" if alive else f"{name} lost its liveliness token"
        return [self._log(t_ns, t_ns, level, text, name)]

    def on_malformed(self, key: str, problem: str, t_ns: int) -> list[VizMessage]:
        """A ``/viz/log`` warning for a payload on ``key`` that failed validation."""
        return [self._log(t_ns, t_ns, WARNING, f"malformed message on {key}: {problem}",
                          "recorder")]

    def on_message(self, msg: Any, log_time: int, publish_time: int | None = None
                   ) -> list[VizMessage]:
        """The ``/viz`` messages derived from one decoded bus message (often none)."""
        publish = log_time if publish_time is None else publish_time
        if isinstance(msg, messages.Pose):
            out = [_viz(POSE_TOPIC, pose_in_frame(msg.t_ns, msg.x, msg.y, msg.theta),
                        log_time, publish)]
            return out + self._grow_trail([msg.x, msg.y], log_time)
        if isinstance(msg, messages.Fault):
            return [self._log(msg.t_ns, log_time, ERROR, f"{msg.kind}: {msg.detail}",
                              msg.source)]
        if isinstance(msg, messages.LinkStatus):
            return self._link_status(msg, log_time)
        if isinstance(msg, messages.JobRequest):
            return self._job(msg, log_time)
        if isinstance(msg, messages.Generation):
            return self._generation(msg, log_time)
        if isinstance(msg, messages.LearnerResult):
            if self._origin is None and msg.path:
                self._origin = [float(msg.path[0][0]), float(msg.path[0][1])]
            learned = self._entity("learned_path", log_time, [self._to_floor(_drawn(msg.path))],
                                   LEARNED_COLOR)
            text = f"job {msg.job}: learned fitness {msg.fitness:.4g} after " \
                   f"{msg.generations} generations"
            return [*self._scene(log_time, [learned]),
                    self._log(log_time, log_time, INFO, text, "learner")]
        if isinstance(msg, messages.ExecResult):
            return self._exec_result(msg, log_time)
        return []

    # --------------------------------------------------------------------------- events

    def _link_status(self, msg: messages.LinkStatus, log_time: int) -> list[VizMessage]:
        state = (msg.connected, msg.state)
        if state == self._link_state:
            return []
        self._link_state = state
        level = INFO if msg.connected else WARNING
        text = (f"link {msg.state} ({'connected' if msg.connected else 'not connected'})"
                f" on {msg.port}, dialect {msg.dialect}, firmware {msg.firmware}")
        return [self._log(msg.t_ns, log_time, level, text, "link")]

    def _job(self, msg: messages.JobRequest, log_time: int) -> list[VizMessage]:
        """A new job: clear the scene, draw its arena and demonstration."""
        self._scale = msg.scale
        self._pieces, self._trail, self._trail_time = [], [], None
        keep = [self.scene.entities["demonstration"]] if self._explicit_demo and \
            "demonstration" in self.scene.entities else []
        entities: list[dict[str, Any]] = []
        first = msg.demonstrations[0]
        points = first.points if first.points is not None else _builtin_points(first.name)
        if not self._explicit_demo and points:
            self._origin = [float(points[0][0]), float(points[0][1])]
            entities.append(self._entity("demonstration", log_time,
                                         [self._to_floor(_drawn(points))], DEMONSTRATION_COLOR))
        grow_m = msg.robot_radius_m or None  # a point robot: no grown outlines
        if msg.arena:
            try:
                shapes, grown = arena_outlines(msg.arena, self._to_floor, grow_m, msg.scale)
            except Exception:  # validated by whoever submitted the job; draw nothing then
                shapes, grown = [], []
            if shapes:
                entities.append(self._entity("obstacles", log_time, shapes, OBSTACLE_COLOR))
            if grown:
                entities.append(self._entity("obstacles_grown", log_time, grown, GROWN_COLOR,
                                             0.002))
        names = ", ".join(d.name or f"{len(d.points or [])} points" for d in msg.demonstrations)
        text = f"job {msg.job}: {names} ({msg.mode}, seed {msg.seed}, scale {msg.scale:g} m/unit)"
        return [*self._scene(log_time, keep + entities, [scene_deletion(log_time)]),
                self._log(log_time, log_time, INFO, text, "job")]

    def _generation(self, msg: messages.Generation, log_time: int) -> list[VizMessage]:
        """The population, best path and distribution area of a generation that carries them
        (a generation without them leaves the scene as it is)."""
        entities = []
        if msg.population:
            entities.append(self._entity("population", log_time,
                                         [self._to_floor(p) for p in msg.population],
                                         POPULATION_COLOR, 0.002))
        if msg.best_path:
            entities.append(self._entity("best_path", log_time, [self._to_floor(msg.best_path)],
                                         BEST_COLOR))
        if msg.area_outline:
            entities.append(self._entity("distribution_area", log_time,
                                         [self._to_floor(p) for p in msg.area_outline],
                                         AREA_COLOR, 0.002))
        return self._scene(log_time, entities) if entities else []

    def _grow_trail(self, point: list[float], log_time: int) -> list[VizMessage]:
        """Add a pose to the executed path; a new piece when one is due (pieces share their end
        points, so they draw one line)."""
        self._trail.append([float(point[0]), float(point[1])])
        if self._trail_time is None:
            self._trail_time = log_time
        if log_time - self._trail_time < self._piece_ns or len(self._trail) < 2:
            return []
        piece_id = f"executed_path/{len(self._pieces)}"
        self._pieces.append(piece_id)
        piece = self._entity(piece_id, log_time, [self._trail], EXECUTED_COLOR)
        self._trail, self._trail_time = [self._trail[-1]], log_time
        return self._scene(log_time, [piece])

    def _exec_result(self, msg: messages.ExecResult, log_time: int) -> list[VizMessage]:
        deletions = [scene_deletion(log_time, piece) for piece in self._pieces]
        self._pieces, self._trail, self._trail_time = [], [], None
        executed = self._entity("executed_path", log_time, [_drawn(msg.executed_path)],
                                EXECUTED_COLOR)
        entities = [e for i, e in self.scene.entities.items()
                    if not i.startswith("executed_path")]
        level = INFO if msg.outcome == "reached" else WARNING
        final = "" if msg.final_error_m is None else \
            f", final error {msg.final_error_m * 1000:.1f} mm"
        text = f"job {msg.job}: {msg.outcome}{final}"
        return [*self._scene(log_time, [*entities, executed], deletions),
                self._log(log_time, log_time, level, text, "learner")]

    def snapshot(self, t_ns: int) -> VizMessage:
        """The whole current scene as one ``/viz/scene`` message (clears the panel first)."""
        return _viz(SCENE_TOPIC, self.scene.snapshot(), t_ns, t_ns)
