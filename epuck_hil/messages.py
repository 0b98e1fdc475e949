"""The message catalogue: one frozen dataclass per bus payload, its JSON Schema, encode and decode.

This is a leaf module (stdlib only). Every payload travels as compact UTF-8 JSON; the same bytes go
on the Zenoh bus and into the MCAP log. ``decode`` validates by hand from the dataclass field types
(the published JSON Schemas are generated from the same description, and the tests check with
``jsonschema`` that both agree). Every rejection raises one :class:`MessageError` naming the field.

Rules shared by the validator and the schemas:

* every field without a default is required; unknown fields are rejected;
* ``int`` fields take JSON integers (``1.0`` counts, as in JSON Schema), never booleans;
* ``float`` fields take any finite JSON number, never booleans; NaN and infinities are rejected;
* ``X | None`` fields also take ``null``; ``dict[str, Any]`` fields take any JSON object.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar, Union, overload

SCHEMA_PREFIX = "epuck_hil."
"""Every payload schema is named ``epuck_hil.<Type>``."""

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
"""The JSON Schema dialect of the published schemas."""

KEY_ROOT = "epuck"
"""First chunk of every bus key: ``epuck/<robot>/<suffix>``."""

LINK_STATES = ("connecting", "connected", "reconnecting", "lost", "closed")
"""Suggested values of ``LinkStatus.state`` (free text on the wire, these are the ones we use)."""

EXEC_OUTCOMES = ("reached", "failed", "lost", "aborted", "cancelled")
"""Suggested values of ``ExecResult.outcome`` (free text on the wire)."""

LEARNER_MODES = ("paper", "improved")
"""Allowed values of ``JobRequest.mode``."""


class MessageError(ValueError):
    """A payload that cannot be encoded or decoded; ``field`` names the offending field path."""

    def __init__(self, type_name: str, field_path: str, problem: str) -> None:
        self.type_name = type_name
        self.field = field_path
        self.problem = problem
        where = f"{type_name}.{field_path}" if field_path else type_name
        # one line, whatever a sender put in its field names
        super().__init__(f"{where}: {problem}".replace("\n", "\\n").replace("\r", "\\r"))


def _min0() -> dict[str, Any]:
    return {"minimum": 0}


# --------------------------------------------------------------------------------------- payloads


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """``link/status``: the link node's view of the serial link and its counters."""

    connected: bool
    port: str
    dialect: str | None
    firmware: str | None
    retries: int = field(metadata=_min0())
    timeouts: int = field(metadata=_min0())
    reconnects: int = field(metadata=_min0())
    resyncs: int = field(metadata=_min0())
    transactions: int = field(metadata=_min0())
    state: str
    t_ns: int


@dataclass(frozen=True, slots=True)
class Encoders:
    """``link/encoders``: unwrapped step counters (``left``, ``right``) and the raw ones."""

    t_ns: int
    seq: int = field(metadata=_min0())
    left: int
    right: int
    raw_left: int
    raw_right: int


@dataclass(frozen=True, slots=True)
class Wire:
    """``link/wire``: one protocol transaction, bytes as escaped text (``repr`` style)."""

    t_ns: int
    tx: str
    rx: str
    rtt_ms: float
    retries: int = field(metadata=_min0())
    ok: bool
    seq: int | None = None
    """Counts the wire messages of one publisher (a jump in a log: messages missing)."""


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """``cmd/wheels``: wheel speeds in steps/s; ``seq`` counts commands from one publisher."""

    t_ns: int
    seq: int = field(metadata=_min0())
    left: float
    right: float


@dataclass(frozen=True, slots=True)
class DemoSpec:
    """One demonstration in a :class:`JobRequest`: a built-in ``name`` or explicit ``points``."""

    name: str | None = None
    points: list[list[float]] | None = None
    units: str | None = None

    _schema_extra: ClassVar[dict[str, Any]] = {
        "anyOf": [
            {"required": ["name"], "properties": {"name": {"type": "string"}}},
            {"required": ["points"], "properties": {"points": {"type": "array"}}},
        ]
    }

    def _check(self) -> tuple[str, str] | None:
        if self.name is None and self.points is None:
            return "name", "a demonstration needs a name or points"
        return None


@dataclass(frozen=True, slots=True)
class JobRequest:
    """``job/request``: a learner job: demonstrations, arena, parameters, driving scale."""

    job: str
    demonstrations: list[DemoSpec] = field(metadata={"minItems": 1})
    arena: dict[str, Any] | None
    parameters: dict[str, Any]
    scale: float = field(metadata={"exclusiveMinimum": 0})
    seed: int = field(metadata=_min0())
    mode: str = field(metadata={"enum": list(LEARNER_MODES)})
    robot_radius_m: float = field(default=0.037, metadata=_min0())


@dataclass(frozen=True, slots=True)
class JobCancel:
    """``job/cancel``: stop the job ``job`` (queued or running); the robot is stopped."""

    job: str
    t_ns: int


@dataclass(frozen=True, slots=True)
class Generation:
    """``learner/generation``: progress of one EDA generation."""

    job: str
    generation: int = field(metadata=_min0())
    best: float | None
    """The fitness of the path the learner would return now (None until one qualifies)."""
    mean_selected: float
    mean_population: float
    area_fraction: float
    elapsed_ms: float
    excluded: str = ""
    """Why the generation's fittest path is not the one returned ("" when it is)."""
    population: list[list[list[float]]] | None = None
    """A bounded sample of the generation's paths, each a few points (demonstration units)."""
    best_path: list[list[float]] | None = None
    """The path the learner would return now, the one ``best`` scores (demonstration units)."""
    area_outline: list[list[list[float]]] | None = None
    """The distribution area the next generation is drawn from, as closed rings (demonstration
    units; coarsened: the rings enclose the area)."""


@dataclass(frozen=True, slots=True)
class LearnerResult:
    """``learner/result``: the learned path (demonstration units) and its fitness."""

    job: str
    path: list[list[float]]
    fitness: float
    generations: int = field(metadata=_min0())
    parameters: dict[str, Any]
    seed: int
    mean_distance: float


@dataclass(frozen=True, slots=True)
class Pose:
    """``exec/pose``: odometry pose in metres and radians, odometry frame."""

    t_ns: int
    x: float
    y: float
    theta: float
    progress: float | None = None
    """Share of the path's length the robot has progressed along (0 to 1), when driving one."""


@dataclass(frozen=True, slots=True)
class ExecResult:
    """``exec/result``: the executed path (odometry, metres) scored against the demonstration."""

    job: str
    executed_path: list[list[float]]
    fitness: float | None
    """None when the job did not reach the goal (nothing to score)."""
    final_error_m: float | None
    """None when nothing was driven."""
    duration_s: float
    outcome: str
    detail: str | None = None
    """Why the job ended this way (the reason of a ``failed``, ``aborted`` or ``cancelled``)."""


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """``link/heartbeat``: the link node is alive; ``cycles`` grows while its control loop runs."""

    t_ns: int
    cycles: int = field(metadata=_min0())
    state: str


@dataclass(frozen=True, slots=True)
class Fault:
    """``fault``: something went wrong in ``source``; ``kind`` is a short machine-readable tag."""

    source: str
    kind: str
    detail: str
    t_ns: int
    seq: int | None = None
    """Counts the faults of one publisher (``source``; a jump in a log: faults missing)."""


Message = (
    LinkStatus
    | Encoders
    | Wire
    | WheelCommand
    | JobRequest
    | Generation
    | LearnerResult
    | Pose
    | ExecResult
    | Fault
    | JobCancel
    | Heartbeat
)
"""Any payload of the key table."""

KEYS: dict[str, type[Any]] = {
    "link/status": LinkStatus,
    "link/encoders": Encoders,
    "link/wire": Wire,
    "cmd/wheels": WheelCommand,
    "job/request": JobRequest,
    "learner/generation": Generation,
    "learner/result": LearnerResult,
    "exec/pose": Pose,
    "exec/result": ExecResult,
    "fault": Fault,
    "job/cancel": JobCancel,
    "link/heartbeat": Heartbeat,
}
"""Key suffix (after ``epuck/<robot>/``) → payload class."""

SUFFIX_OF: dict[type[Any], str] = {cls: suffix for suffix, cls in KEYS.items()}
"""Payload class → its key suffix."""

LIVELINESS_PREFIX = "alive"
"""Liveliness tokens live at ``epuck/<robot>/alive/<name>`` and carry no payload."""

TYPES: dict[str, type[Any]] = {cls.__name__: cls for cls in KEYS.values()}
"""Short type name (``"WheelCommand"``) → payload class."""

# ------------------------------------------------------------------------------------------ keys

_CHUNK_RE = re.compile(r"^[^/*$?#\s]+$")


def key(robot: str, suffix: str) -> str:
    """Build the bus key ``epuck/<robot>/<suffix>``; the robot name is one plain key chunk."""
    if not _CHUNK_RE.match(robot):
        raise ValueError(f"robot name {robot!r} must be one key chunk (no '/', '*', '$', '?', '#')")
    suffix = suffix.strip("/")
    if not suffix:
        raise ValueError("empty key suffix")
    return f"{KEY_ROOT}/{robot}/{suffix}"


def split_key(full_key: str) -> tuple[str, str] | None:
    """Split ``epuck/<robot>/<suffix>`` into ``(robot, suffix)``, or None for a foreign key."""
    parts = full_key.split("/", 2)
    if len(parts) != 3 or parts[0] != KEY_ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def type_for(key_suffix_or_type: str | type[Any]) -> type[Any]:
    """Resolve a key suffix, a full key, a type name (``Pose``, ``epuck_hil.Pose``) or a class."""
    if isinstance(key_suffix_or_type, type):
        if key_suffix_or_type in SUFFIX_OF or key_suffix_or_type is DemoSpec:
            return key_suffix_or_type
        raise MessageError(key_suffix_or_type.__name__, "", "not a message type")
    name = key_suffix_or_type
    if name in KEYS:
        return KEYS[name]
    if name in TYPES:
        return TYPES[name]
    if name.startswith(SCHEMA_PREFIX) and name[len(SCHEMA_PREFIX) :] in TYPES:
        return TYPES[name[len(SCHEMA_PREFIX) :]]
    parts = split_key(name)
    if parts is not None and parts[1] in KEYS:
        return KEYS[parts[1]]
    raise MessageError(name, "", "unknown message key or type")


def schema_name(cls: type[Any]) -> str:
    """The schema name of a payload class: ``epuck_hil.<Type>``."""
    return SCHEMA_PREFIX + cls.__name__


# --------------------------------------------------------------------------- type introspection

_Checker = Callable[[Any, str], Any]


def _is_optional(tp: Any) -> tuple[bool, Any]:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def _json_type_name(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    return type(value).__name__


class _Fail(Exception):
    """Internal: carries a field path and a problem up to the top-level call."""

    def __init__(self, path: str, problem: str) -> None:
        super().__init__(path, problem)
        self.path = path
        self.problem = problem


def _check_any_json(value: Any, path: str) -> Any:
    if value is None or isinstance(value, (bool, str, int)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise _Fail(path, f"non-finite number {value!r}")
        return value
    if isinstance(value, list):
        return [_check_any_json(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise _Fail(path, f"object key {k!r} is not a string")
            out[k] = _check_any_json(v, f"{path}.{k}")
        return out
    raise _Fail(path, f"{type(value).__name__} is not a JSON value")


def _apply_constraints(value: Any, path: str, meta: Mapping[str, Any]) -> None:
    if "minimum" in meta and value < meta["minimum"]:
        raise _Fail(path, f"{value!r} is below the minimum {meta['minimum']}")
    if "exclusiveMinimum" in meta and value <= meta["exclusiveMinimum"]:
        raise _Fail(path, f"{value!r} must be greater than {meta['exclusiveMinimum']}")
    if "enum" in meta and value not in meta["enum"]:
        raise _Fail(path, f"{value!r} is not one of {', '.join(map(str, meta['enum']))}")
    if "minItems" in meta and len(value) < meta["minItems"]:
        raise _Fail(path, f"needs at least {meta['minItems']} item(s), got {len(value)}")


def _checker_for(tp: Any, meta: Mapping[str, Any]) -> _Checker:
    optional, inner = _is_optional(tp)
    base = _base_checker(inner)
    if meta:
        plain = base

        def base(value: Any, path: str) -> Any:
            out = plain(value, path)
            _apply_constraints(out, path, meta)
            return out

    if not optional:
        return base
    checked = base

    def nullable(value: Any, path: str) -> Any:
        return None if value is None else checked(value, path)

    return nullable


def _base_checker(tp: Any) -> _Checker:
    if tp is bool:

        def check_bool(value: Any, path: str) -> bool:
            if not isinstance(value, bool):
                raise _Fail(path, f"expected boolean, got {_json_type_name(value)}")
            return value

        return check_bool
    if tp is int:

        def check_int(value: Any, path: str) -> int:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise _Fail(path, f"expected integer, got {_json_type_name(value)}")
            if isinstance(value, float):
                if not math.isfinite(value):
                    raise _Fail(path, f"non-finite number {value!r}")
                if not value.is_integer():
                    raise _Fail(path, f"expected integer, got {value!r}")
                return int(value)
            return int(value)

        return check_int
    if tp is float:

        def check_float(value: Any, path: str) -> float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise _Fail(path, f"expected number, got {_json_type_name(value)}")
            out = float(value)
            if not math.isfinite(out):
                raise _Fail(path, f"non-finite number {value!r}")
            return out

        return check_float
    if tp is str:

        def check_str(value: Any, path: str) -> str:
            if not isinstance(value, str):
                raise _Fail(path, f"expected string, got {_json_type_name(value)}")
            return value

        return check_str
    if tp is Any:
        return _check_any_json
    origin = typing.get_origin(tp)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        item = _checker_for(item_tp, {})

        def check_list(value: Any, path: str) -> list[Any]:
            if not isinstance(value, list):
                raise _Fail(path, f"expected array, got {_json_type_name(value)}")
            return [item(v, f"{path}[{i}]") for i, v in enumerate(value)]

        return check_list
    if origin is dict:

        def check_object(value: Any, path: str) -> dict[str, Any]:
            if not isinstance(value, dict):
                raise _Fail(path, f"expected object, got {_json_type_name(value)}")
            return typing.cast(dict[str, Any], _check_any_json(value, path))

        return check_object
    if dataclasses.is_dataclass(tp):
        spec = _spec(typing.cast(type[Any], tp))

        def check_nested(value: Any, path: str) -> Any:
            return spec.build(value, path)

        return check_nested
    raise TypeError(f"unsupported field type {tp!r}")  # a programming error in this module


def _schema_for_type(tp: Any, meta: Mapping[str, Any]) -> dict[str, Any]:
    optional, inner = _is_optional(tp)
    schema = _base_schema(inner)
    for name in ("minimum", "exclusiveMinimum", "enum", "minItems"):
        if name in meta:
            schema[name] = meta[name]
    if optional:
        if set(schema) == {"type"}:
            schema = {"type": [schema["type"], "null"]}
        else:
            schema = {"anyOf": [schema, {"type": "null"}]}
    return schema


def _base_schema(tp: Any) -> dict[str, Any]:
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if tp in simple:
        return {"type": simple[tp]}
    origin = typing.get_origin(tp)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        return {"type": "array", "items": _schema_for_type(item_tp, {})}
    if origin is dict:
        return {"type": "object"}
    if dataclasses.is_dataclass(tp):
        return _spec(typing.cast(type[Any], tp)).object_schema()
    raise TypeError(f"unsupported field type {tp!r}")


class _Spec:
    """Validator and schema of one dataclass, derived once from its fields."""

    def __init__(self, cls: type[Any]) -> None:
        self.cls = cls
        hints = typing.get_type_hints(cls)
        self.fields: list[tuple[str, Any, Mapping[str, Any], bool]] = []
        for f in dataclasses.fields(cls):
            has_default = (
                f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            )
            self.fields.append((f.name, hints[f.name], f.metadata, not has_default))
        self.names = frozenset(name for name, *_ in self.fields)
        self.required = [name for name, _, _, req in self.fields if req]
        self.checkers: list[tuple[str, _Checker, bool]] = []

    def compile(self) -> None:
        self.checkers = [(n, _checker_for(tp, meta), req) for n, tp, meta, req in self.fields]

    def build(self, value: Any, path: str) -> Any:
        """Validate a decoded JSON object and build the dataclass instance."""
        if not self.checkers:
            self.compile()
        if not isinstance(value, dict):
            raise _Fail(path, f"expected object, got {_json_type_name(value)}")
        unknown = [k for k in value if k not in self.names]
        if unknown:
            name = str(unknown[0])
            shown = name if name.isidentifier() and len(name) <= 40 else repr(name[:40])
            raise _Fail(_join(path, shown), "unknown field")
        kwargs = {}
        for name, check, required in self.checkers:
            if name in value:
                kwargs[name] = check(value[name], _join(path, name))
            elif required:
                raise _Fail(_join(path, name), "missing field")
        instance = self.cls(**kwargs)
        cross = getattr(instance, "_check", None)
        if cross is not None:
            problem = cross()
            if problem is not None:
                raise _Fail(_join(path, problem[0]), problem[1])
        return instance

    def object_schema(self) -> dict[str, Any]:
        """The JSON Schema object for this dataclass (no ``$schema``/``$id``)."""
        schema: dict[str, Any] = {
            "type": "object",
            "properties": {n: _schema_for_type(tp, meta) for n, tp, meta, _ in self.fields},
            "required": list(self.required),
            "additionalProperties": False,
        }
        schema.update(getattr(self.cls, "_schema_extra", {}))
        return schema


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


_SPECS: dict[type[Any], _Spec] = {}


def _spec(cls: type[Any]) -> _Spec:
    spec = _SPECS.get(cls)
    if spec is None:
        spec = _SPECS[cls] = _Spec(cls)
        spec.compile()
    return spec


# ---------------------------------------------------------------------------------- the schemas


def json_schema(cls: type[Any]) -> dict[str, Any]:
    """The published JSON Schema (draft 2020-12) of a payload class, titled ``epuck_hil.<Type>``."""
    schema = {
        "$schema": JSON_SCHEMA_DIALECT,
        "$id": f"urn:{schema_name(cls)}",
        "title": schema_name(cls),
        "description": (cls.__doc__ or "").strip(),
    }
    schema.update(_spec(cls).object_schema())
    return schema


SCHEMAS: dict[str, dict[str, Any]] = {schema_name(cls): json_schema(cls) for cls in KEYS.values()}
"""Schema name (``epuck_hil.WheelCommand``) → JSON Schema document."""

_SCHEMA_BYTES: dict[str, bytes] = {
    name: json.dumps(doc, separators=(",", ":"), sort_keys=False).encode("utf-8")
    for name, doc in SCHEMAS.items()
}


def schema_bytes(cls_or_name: type[Any] | str) -> bytes:
    """The JSON Schema of a payload as compact UTF-8 bytes (what goes into MCAP)."""
    cls = type_for(cls_or_name)
    return _SCHEMA_BYTES[schema_name(cls)]


# --------------------------------------------------------------------------- encode and decode


def _to_jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_jsonable(v) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays, without importing numpy
    if callable(tolist):
        return _to_jsonable(tolist())
    return value


def to_dict(msg: Any) -> dict[str, Any]:
    """The validated JSON object of a message (numpy values and tuples converted to plain JSON)."""
    cls = type(msg)
    if cls not in SUFFIX_OF:
        raise MessageError(cls.__name__, "", "not a message of the key table")
    obj = _to_jsonable(msg)
    try:
        _spec(cls).build(obj, "")
    except _Fail as fail:
        raise MessageError(cls.__name__, fail.path, fail.problem) from None
    return typing.cast(dict[str, Any], obj)


def encode(msg: Any) -> bytes:
    """Validate a message and encode it as compact UTF-8 JSON (the bytes for the bus and MCAP)."""
    obj = to_dict(msg)
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode(
        "utf-8"
    )


def _reject_constant(name: str) -> Any:
    raise _Fail("", f"non-finite number {name}")


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _Fail("", f"non-finite number {text}")
    return value


def parse_json(data: bytes | bytearray | memoryview | str) -> Any:
    """Parse JSON strictly: UTF-8 only, no NaN/Infinity, no numbers that overflow to infinity."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        data = bytes(data).decode("utf-8")
    return json.loads(data, parse_constant=_reject_constant, parse_float=_parse_float)


M = TypeVar("M")


@overload
def from_dict(key_suffix_or_type: type[M], obj: Any) -> M: ...
@overload
def from_dict(key_suffix_or_type: str, obj: Any) -> Message: ...
def from_dict(key_suffix_or_type: str | type[Any], obj: Any) -> Any:
    """Validate a decoded JSON object and build the message of the given key or type."""
    cls = type_for(key_suffix_or_type)
    try:
        return _spec(cls).build(obj, "")
    except _Fail as fail:
        raise MessageError(cls.__name__, fail.path, fail.problem) from None


@overload
def decode(key_suffix_or_type: type[M], data: bytes | bytearray | memoryview) -> M: ...
@overload
def decode(key_suffix_or_type: str, data: bytes | bytearray | memoryview) -> Message: ...
def decode(key_suffix_or_type: str | type[Any], data: bytes | bytearray | memoryview) -> Any:
    """Decode and validate a payload; raise :class:`MessageError` naming the faulty field."""
    cls = type_for(key_suffix_or_type)
    try:
        # Lenient parse (NaN, Infinity and 1e999 come through as floats) so that the validator,
        # which rejects every non-finite number, can name the field that holds it.
        obj = json.loads(bytes(data).decode("utf-8"))
    except UnicodeDecodeError as err:
        raise MessageError(cls.__name__, "", f"payload is not UTF-8 ({err.reason})") from None
    except json.JSONDecodeError as err:
        raise MessageError(cls.__name__, "", f"malformed JSON: {err}") from None
    except RecursionError:
        raise MessageError(cls.__name__, "", "malformed JSON: nested too deeply") from None
    return from_dict(cls, obj)


def publish_time_ns(msg: Any) -> int | None:
    """The payload's own timestamp (``t_ns``), or None for payloads without one."""
    value = getattr(msg, "t_ns", None)
    return value if isinstance(value, int) else None
