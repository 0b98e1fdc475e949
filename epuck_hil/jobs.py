"""Jobs: demonstrations and arena ↔ ``job/request``, and the rules a job must meet.

The one place a job is built from files (``run``, ``teach``), turned back into learner objects
(the learner node, ``replay``), and checked. The CLI's argument types and the learner node's
boundary apply the same checks (:func:`check_seed`, :func:`check_scale`, …), so a job refused on
the bus gets the message the command line would have printed.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from epuck_hil.messages import DemoSpec, JobRequest
from learner.arena import Arena, arena_from_dict
from learner.demos import (
    BUILTIN_DEMOS,
    Demonstration,
    builtin_demo,
    resample_arc_length,
    resolve_demonstration,
)
from learner.errors import ArenaFormatError, LearnerInputError
from learner.params import LearnerParameters

BUILTIN_SCALE_M = 0.05
"""Metres per unit for the built-in patterns (the sine is 31 cm long on the floor)."""

DEFAULT_ROBOT_RADIUS_M = 0.037
"""The e-puck's body radius: planning keeps obstacles this far (at the job's scale)."""

MAX_JOB_POINTS = 2000
"""A demonstration goes on the bus with at most this many points (arc-length resampled): the
fitness compares 100 arc-length points, and a 10⁶-point file would make a 20 MB message."""

MAX_DEMONSTRATIONS = 16
MAX_DIMENSIONS = 8
MAX_OBSTACLES = 1000
MAX_COORDINATE = 1e9
"""Largest magnitude of a demonstration or arena number (their differences stay finite)."""
MAX_SCALE_M = 1000.0
"""Largest metres per unit (a 1 km unit: anything larger is a typo, and overflows the floor)."""
MAX_ROBOT_RADIUS_M = 10.0
MAX_SEED = 2**63 - 1
SIZE_CAPS: dict[str, int] = {
    "generations": 10_000,
    "population": 100_000,
    "selected": 100_000,
    "max_iterations": 10_000_000,
    "path_points": 100_000,
    "resample_points": 100_000,
}
"""Upper bounds of the learner's sizes on a job (their lower bounds are the learner's own)."""

_JOB_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class JobError(LearnerInputError):
    """A job that breaks a rule: the message names the field (exit code 2 on the command line)."""


@dataclass
class Job:
    """A checked job: the request and the learner objects it stands for."""

    request: JobRequest
    demos: list[Demonstration]
    arena: Arena | None
    parameters: LearnerParameters


# ----------------------------------------------------------------------------- the rules


def check_seed(value: object) -> int:
    """A seed: an integer in [0, 2⁶³ − 1]."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise JobError(f"seed: must be an integer in [0, 2^63 - 1], got {value!r}")
    return value


def check_scale(value: object) -> float:
    """Metres per demonstration unit: finite, > 0 and ≤ :data:`MAX_SCALE_M`."""
    if (isinstance(value, bool) or not isinstance(value, (int, float))
            or not math.isfinite(value) or not 0 < value <= MAX_SCALE_M):
        raise JobError(f"scale: must be a number of metres per unit in (0, {MAX_SCALE_M:g}], "
                       f"got {value!r}")
    return float(value)


def check_robot_radius(value: object) -> float:
    """The robot's body radius in metres: finite, ≥ 0 and ≤ :data:`MAX_ROBOT_RADIUS_M`."""
    if (isinstance(value, bool) or not isinstance(value, (int, float))
            or not math.isfinite(value) or not 0 <= value <= MAX_ROBOT_RADIUS_M):
        raise JobError(f"robot_radius_m: must be a number of metres in [0, "
                       f"{MAX_ROBOT_RADIUS_M:g}], got {value!r}")
    return float(value)


def check_size(name: str, value: object) -> object:
    """One of the learner's sizes (:data:`SIZE_CAPS`) below its cap; other names pass."""
    cap = SIZE_CAPS.get(name)
    if cap is not None and isinstance(value, int) and not isinstance(value, bool) and value > cap:
        raise JobError(f"{name}: at most {cap} on the daemon, got {value}")
    return value


def _check_points(points: Sequence[Sequence[float]], what: str) -> None:
    if len(points) > MAX_JOB_POINTS:
        raise JobError(f"{what}: {len(points)} points, at most {MAX_JOB_POINTS} on the bus")
    if points and not 2 <= len(points[0]) <= MAX_DIMENSIONS:
        raise JobError(f"{what}: {len(points[0])} dimensions, expected 2 to {MAX_DIMENSIONS}")
    for i, point in enumerate(points):
        if len(point) != len(points[0]):
            raise JobError(f"{what}[{i}]: {len(point)} coordinates, the first point has "
                           f"{len(points[0])}")
        for value in point:
            if not abs(value) <= MAX_COORDINATE:
                raise JobError(f"{what}[{i}]: {value!r} is beyond ±{MAX_COORDINATE:g}")


def _check_numbers(value: Any, what: str) -> None:
    """Every number of an arena document within ±:data:`MAX_COORDINATE`."""
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        if not abs(value) <= MAX_COORDINATE:
            raise JobError(f"{what}: {value!r} is beyond ±{MAX_COORDINATE:g}")
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _check_numbers(v, f"{what}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_numbers(v, f"{what}[{i}]")


def job_id_of(data: bytes) -> str | None:
    """The ``job`` id of a ``job/request`` payload that failed to decode, when it has a valid
    one (so its sender can be told why), else None. Only small payloads are looked into."""
    if len(data) > 1_000_000:
        return None
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        return None
    job = doc.get("job") if isinstance(doc, dict) else None
    return job if isinstance(job, str) and _JOB_ID.match(job) else None


def parameters_of(settings: Mapping[str, Any], mode: str) -> LearnerParameters:
    """The learner parameters of a job's ``parameters`` and ``mode`` (sizes capped)."""
    for name, value in settings.items():
        check_size(name, value)
    return LearnerParameters.from_dict({**settings, "mode": mode})


def check_job(request: JobRequest) -> Job:
    """Apply every rule to a decoded ``job/request`` and build its learner objects.

    Raises :class:`JobError` (or the learner's own input errors) naming the field.
    """
    if not _JOB_ID.match(request.job):
        raise JobError(f"job: an id of 1 to 64 letters, digits, '_', '.' or '-', "
                       f"got {request.job[:80]!r}")
    check_seed(request.seed)
    check_scale(request.scale)
    check_robot_radius(request.robot_radius_m)
    if len(request.demonstrations) > MAX_DEMONSTRATIONS:
        raise JobError(f"demonstrations: {len(request.demonstrations)}, at most "
                       f"{MAX_DEMONSTRATIONS}")
    for i, spec in enumerate(request.demonstrations):
        if spec.points is not None:
            _check_points(spec.points, f"demonstrations[{i}].points")
    if request.arena is not None:
        obstacles = request.arena.get("obstacles")
        if isinstance(obstacles, list) and len(obstacles) > MAX_OBSTACLES:
            raise JobError(f"arena.obstacles: {len(obstacles)}, at most {MAX_OBSTACLES}")
        _check_numbers(request.arena, "arena")
    parameters = parameters_of(request.parameters, request.mode)
    demos = demonstrations_of(request)
    arena = (arena_from_dict(request.arena, f"job {request.job} arena", request.scale)
             if request.arena else None)
    if arena is not None:
        for demo in demos:
            arena.validate_endpoints(demo.start, demo.goal)
    return Job(request, demos, arena, parameters)


# ------------------------------------------------------------------------- conversions


def demonstrations_of(request: JobRequest) -> list[Demonstration]:
    """The job's demonstrations as learner objects (built-in names or explicit points)."""
    demos = []
    for i, spec in enumerate(request.demonstrations):
        if spec.points is not None:
            demos.append(Demonstration(np.asarray(spec.points, dtype=float),
                                       name=spec.name or f"demo{i}", units=spec.units or "unit"))
        else:
            name = str(spec.name)
            if name not in BUILTIN_DEMOS:
                raise JobError(f"demonstrations[{i}].name: {name[:80]!r} is not a built-in "
                               f"pattern ({', '.join(BUILTIN_DEMOS)})")
            demos.append(builtin_demo(name))
    return demos


def demo_spec(demo: Demonstration, builtin: bool) -> DemoSpec:
    """A :class:`DemoSpec` for a job request: the name for built-ins, else the points."""
    if builtin:
        return DemoSpec(name=demo.name)
    points = demo.points
    if len(points) > MAX_JOB_POINTS:
        points = resample_arc_length(points, MAX_JOB_POINTS)
    return DemoSpec(name=demo.name, points=points.tolist(), units=demo.units)


def load_arena(arena_path: str, scale: float) -> tuple[dict[str, Any], Arena]:
    """Read an arena TOML file: its document (for the bus) and the arena (``scale`` m/unit)."""
    path = Path(arena_path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ArenaFormatError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ArenaFormatError(f"{path.name}: cannot read arena ({err})") from err
    return doc, arena_from_dict(doc, path.name, scale)


def build_job(
    demos: Sequence[str],
    arena_path: str | None,
    *,
    mode: str,
    seed: int,
    scale: float | None,
    parameters: Mapping[str, Any],
    robot_radius_m: float = DEFAULT_ROBOT_RADIUS_M,
) -> Job:
    """Load demonstrations, arena and parameters into a checked :class:`Job` (a new job id).

    Raises the learner's input errors and :class:`JobError` (exit code 2) before anything
    is started; the request passes :func:`check_job` as the learner node will apply it.
    """
    scale = check_scale(BUILTIN_SCALE_M if scale is None else scale)
    loaded = [resolve_demonstration(d, scale) for d in demos]
    builtin = [d in BUILTIN_DEMOS and not Path(d).exists() for d in demos]
    arena_doc: dict[str, Any] | None = None
    if arena_path is not None:
        arena_doc, arena = load_arena(arena_path, scale)
        for demo in loaded:
            arena.validate_endpoints(demo.start, demo.goal)
    params = parameters_of(parameters, mode)
    request = JobRequest(
        job=uuid.uuid4().hex[:12],
        demonstrations=[demo_spec(d, b) for d, b in zip(loaded, builtin, strict=True)],
        arena=arena_doc,
        parameters={k: v for k, v in params.to_dict().items() if k != "mode"},
        scale=scale,
        seed=check_seed(seed),
        mode=mode,
        robot_radius_m=check_robot_radius(robot_radius_m),
    )
    job = check_job(request)
    job.demos = loaded  # the full-resolution demonstrations (the request may be resampled)
    return job


def learner_parameters_for(job: Job) -> LearnerParameters:
    """The parameters the learner runs the job with: the job's, plus the robot's body radius
    in demonstration units (``robot_radius_m / scale``)."""
    return job.parameters.replace(robot_radius=job.request.robot_radius_m / job.request.scale)
