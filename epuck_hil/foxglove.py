"""Foxglove well-known schemas (the subset we write) and builders for the ``/viz/*`` channels.

Foxglove recognises a JSON channel by its schema *name* (``foxglove.SceneUpdate``,
``foxglove.PoseInFrame``, ``foxglove.Log``). The schema documents below follow the JSON Schemas
published in the foxglove-sdk repository (``schemas/jsonschema/*.json``): same titles, property
names, types and ``required`` lists. Only the primitives we draw are spelled out in full; the
other primitive arrays of a ``SceneEntity`` (arrows, cubes, …) are required by the published schema,
so we always write them, empty, and describe them here just as arrays of objects.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from typing import Any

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
