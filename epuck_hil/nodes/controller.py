"""Odometry and path following for driving the e-puck along a learned path (pure: no I/O).

Frames and units
----------------
* **Demonstration frame**: the learner's units (``path_units``), any origin.
* **Odometry / floor frame**: metres, x and y parallel to the demonstration's axes (unless a
  ``start_pose`` with another heading is given to :func:`floor_path`), origin at the robot's
  axle centre when execution starts. The robot starts at ``(0, 0, θ0)`` where ``θ0`` is the
  initial heading of the floor path (:func:`initial_heading`), so it faces along the path.
  :func:`start_pose_for` gives that pose; seed :class:`Odometry` with it.
* Angles in radians, counter-clockwise, wrapped to ``(-π, π]``. Wheel speeds in steps/s
  (positive drives the wheel forward), times ``t_ns`` in integer nanoseconds on one clock shared by
  the step-counter readings and the controller (e.g. ``time.time_ns()``).

Latency model
-------------
The step counters are *commanded* steps (docs/protocol.md §4), so the robot's motion is a known
function of the wheel commands. A command issued at time ``σ`` is visible in a reading stamped
``t`` iff ``σ ≤ t − D``, where ``D`` (``latency_s``) is the whole loop delay: actuation (link node
cycle, wire) plus sensing (age of the counters when stamped). :class:`PathFollower` predicts the
pose at the moment its new command takes effect by integrating its own command history (with the
firmware's quantised step rates) over ``[t_pose − D, now]``, and it can estimate ``D`` from the
counters themselves (:meth:`PathFollower.observe_counters`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from firmware_protocol.constants import DialectSpec

__all__ = [
    "ExecutedPath",
    "FloorFrame",
    "Odometry",
    "PathFollower",
    "Pose",
    "WheelSpeeds",
    "arc_step",
    "distances_to_path",
    "floor_frame",
    "floor_path",
    "initial_heading",
    "start_pose_for",
    "wrap_angle",
]

NS_PER_S: Final = 1_000_000_000
_TWO_PI: Final = 2.0 * math.pi


def wrap_angle(angle: float) -> float:
    """Wrap an angle in radians to ``(-π, π]``."""
    wrapped = math.remainder(angle, _TWO_PI)
    return math.pi if wrapped == -math.pi else wrapped


@dataclass(frozen=True)
class Pose:
    """Robot pose in the odometry frame: axle centre ``(x, y)`` in metres, heading ``theta``."""

    x: float
    y: float
    theta: float
    t_ns: int = 0


@dataclass(frozen=True)
class WheelSpeeds:
    """A wheel command in integer steps/s; ``done``: the robot is stopped at the goal for good."""

    left: int
    right: int
    done: bool = False


def arc_step(
    x: float, y: float, theta: float, left_m: float, right_m: float, axle_m: float
) -> tuple[float, float, float]:
    """Exact differential-drive update for wheel travels ``left_m``/``right_m`` at a constant ratio.

    The axle centre moves on a circular arc (a straight line if both travels are equal); the chord
    of that arc has length ``ds·sin(dθ/2)/(dθ/2)`` and points along ``theta + dθ/2``.
    """
    ds = 0.5 * (left_m + right_m)
    dtheta = (right_m - left_m) / axle_m
    half = 0.5 * dtheta
    # sin(h)/h, with its series near 0 (straight motion) to avoid 0/0.
    chord = ds * (1.0 - half * half / 6.0) if abs(half) < 1e-6 else ds * math.sin(half) / half
    heading = theta + half
    return x + chord * math.cos(heading), y + chord * math.sin(heading), wrap_angle(theta + dtheta)


class Odometry:
    """Differential-drive dead reckoning from unwrapped step counters.

    ``update(left, right, t_ns)`` integrates the counter increments since the previous reading with
    :func:`arc_step` (exact when the wheel speeds were constant in between, as with the simulator's
    kinematics). The first reading only sets the reference counters. The counters are the link's
    (``link/encoders``): continuous across wraps and resets, judged by the link against the
    times its requests left, so every increment is motion. A reading's stamp is when its reply
    arrived, which a busy host can make late, so the elapsed time between two stamps is no bound
    on the motion between them.
    """

    def __init__(
        self,
        dialect: DialectSpec,
        pose: Pose | None = None,
    ) -> None:
        self.dialect = dialect
        self._pose = pose if pose is not None else Pose(0.0, 0.0, 0.0, 0)
        self._reference: tuple[int, int] | None = None
        self._last_t_ns: int | None = None
        self._wheel_speeds = (0.0, 0.0)

    @property
    def pose(self) -> Pose:
        """The latest pose estimate."""
        return self._pose

    @property
    def wheel_speeds(self) -> tuple[float, float]:
        """Wheel speeds (left, right) in steps/s estimated from the last two readings."""
        return self._wheel_speeds

    @property
    def velocity(self) -> tuple[float, float]:
        """Linear (m/s) and angular (rad/s) velocity estimated from the last two readings."""
        left, right = self._wheel_speeds
        mps = self.dialect.metres_per_step
        return 0.5 * (left + right) * mps, (right - left) * mps / self.dialect.axle_m

    def update(self, left: int, right: int, t_ns: int) -> Pose:
        """Integrate a new reading of the unwrapped step counters; return the new pose."""
        left, right = int(left), int(right)
        if self._reference is None:
            self._reference = (left, right)
            self._last_t_ns = t_ns
            self._pose = Pose(self._pose.x, self._pose.y, self._pose.theta, t_ns)
            return self._pose
        d_left = left - self._reference[0]
        d_right = right - self._reference[1]
        dt = (t_ns - self._last_t_ns) / NS_PER_S if self._last_t_ns is not None else 0.0
        mps = self.dialect.metres_per_step
        x, y, theta = arc_step(
            self._pose.x, self._pose.y, self._pose.theta,
            d_left * mps, d_right * mps, self.dialect.axle_m,
        )
        if dt > 0.0:
            self._wheel_speeds = (d_left / dt, d_right / dt)
        self._reference = (left, right)
        self._last_t_ns = t_ns
        self._pose = Pose(x, y, theta, t_ns)
        return self._pose

    def reset_to(self, pose: Pose) -> None:
        """Set the pose estimate (the counter reference is kept)."""
        self._pose = pose

    def rebase(self, left: int, right: int) -> None:
        """Take ``(left, right)`` as the counters at the current pose (after a reset or ``P``)."""
        self._reference = (int(left), int(right))


# --------------------------------------------------------------------------------------------
# Demonstration → floor


def _as_path(points: ArrayLike, what: str = "path") -> NDArray[np.float64]:
    array = np.asarray(points, dtype=float)
    if array.ndim != 2 or array.shape[0] < 2 or array.shape[1] < 2:
        raise ValueError(f"{what}: expected an (n ≥ 2, 2) array of points, got shape {array.shape}")
    array = array[:, :2]
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what}: points must be finite")
    return array


def initial_heading(path: ArrayLike, min_distance: float | None = None) -> float:
    """Direction from the path's first point to its first point at least ``min_distance`` away.

    Default ``min_distance``: 2 % of the path's arc length. Returns 0.0 for a degenerate path.
    """
    points = _as_path(path)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if min_distance is None:
        min_distance = 0.02 * float(steps.sum())
    offsets = np.linalg.norm(points - points[0], axis=1)
    far = np.nonzero(offsets >= max(min_distance, 1e-12))[0]
    if far.size == 0:
        far = np.nonzero(offsets > 0.0)[0]
        if far.size == 0:
            return 0.0
    delta = points[far[0]] - points[0]
    return math.atan2(float(delta[1]), float(delta[0]))


@dataclass(frozen=True)
class FloorFrame:
    """Similarity transform between the demonstration's units and the floor (odometry) frame.

    ``floor = offset + R(rotation) · scale · (units − origin)``.
    """

    origin_units: tuple[float, float]
    scale_m_per_unit: float
    rotation: float = 0.0
    offset_m: tuple[float, float] = (0.0, 0.0)
    start_heading: float = 0.0
    """Heading (floor frame) the robot should have at the start: along the path."""

    def _matrix(self) -> NDArray[np.float64]:
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return np.array([[c, -s], [s, c]])

    def to_floor(self, points_units: ArrayLike) -> NDArray[np.float64]:
        """Map (n, 2) points from demonstration units to metres on the floor."""
        points = np.asarray(points_units, dtype=float)[:, :2]
        local = (points - np.asarray(self.origin_units)) * self.scale_m_per_unit
        return np.asarray(local @ self._matrix().T + np.asarray(self.offset_m), dtype=float)

    def to_units(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Map (n, 2) floor points in metres back to demonstration units (for scoring)."""
        points = np.asarray(points_m, dtype=float)[:, :2]
        local = (points - np.asarray(self.offset_m)) @ self._matrix()
        return np.asarray(local / self.scale_m_per_unit + np.asarray(self.origin_units),
                          dtype=float)

    @property
    def start_pose(self) -> Pose:
        """The pose the robot starts from: the path's start, facing along the path."""
        return Pose(self.offset_m[0], self.offset_m[1], self.start_heading, 0)


def floor_frame(
    path_units: ArrayLike, scale_m_per_unit: float, start_pose: Pose | None = None
) -> FloorFrame:
    """The :class:`FloorFrame` that puts the path's start at the robot's start pose.

    Without ``start_pose`` the path is only translated and scaled: its start goes to (0, 0) and the
    robot's start pose is ``(0, 0, θ0)``, θ0 = :func:`initial_heading` of the path. With a
    ``start_pose`` (e.g. re-planning from where the robot stands) the path is also rotated so its
    initial heading equals ``start_pose.theta``.
    """
    points = _as_path(path_units, "path_units")
    if not (math.isfinite(scale_m_per_unit) and scale_m_per_unit > 0.0):
        raise ValueError(f"scale_m_per_unit: must be a positive number, got {scale_m_per_unit!r}")
    heading = initial_heading(points)
    origin = (float(points[0, 0]), float(points[0, 1]))
    if start_pose is None:
        return FloorFrame(origin, float(scale_m_per_unit), 0.0, (0.0, 0.0), heading)
    rotation = wrap_angle(start_pose.theta - heading)
    return FloorFrame(
        origin, float(scale_m_per_unit), rotation, (start_pose.x, start_pose.y),
        wrap_angle(heading + rotation),
    )


def floor_path(
    path_units: ArrayLike, scale_m_per_unit: float, start_pose: Pose | None = None
) -> NDArray[np.float64]:
    """Map a demonstration/learned path (units) to the floor in metres (see :func:`floor_frame`)."""
    return floor_frame(path_units, scale_m_per_unit, start_pose).to_floor(
        _as_path(path_units, "path_units")
    )


def start_pose_for(path_m: ArrayLike) -> Pose:
    """The pose to start a floor path from: its first point, facing along the path."""
    points = _as_path(path_m, "path_m")
    return Pose(float(points[0, 0]), float(points[0, 1]), initial_heading(points), 0)


def distances_to_path(points: ArrayLike, path: ArrayLike) -> NDArray[np.float64]:
    """Distance from each of ``points`` (n, 2) to the polyline ``path`` (m, 2); O(n·m) memory."""
    p = np.asarray(points, dtype=float)[:, :2]
    poly = _as_path(path)
    a = poly[:-1]
    ab = poly[1:] - a
    length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    ap = p[:, None, :] - a[None, :, :]
    u = np.clip(np.einsum("nij,ij->ni", ap, ab) / length2, 0.0, 1.0)
    nearest = a[None, :, :] + u[:, :, None] * ab[None, :, :]
    squared = np.min(np.sum((p[:, None, :] - nearest) ** 2, axis=2), axis=1)
    return np.asarray(np.sqrt(squared), dtype=float)


class ExecutedPath:
    """Collects the poses of an execution for ``exec/pose`` and ``exec/result``.

    Poses closer than ``min_spacing_m`` to the last kept one are skipped (except by :meth:`finish`),
    so a robot standing still does not flood the path.
    """

    def __init__(self, min_spacing_m: float = 0.0) -> None:
        self.min_spacing_m = min_spacing_m
        self._poses: list[Pose] = []

    def add(self, pose: Pose) -> bool:
        """Add a pose; return True if it was kept."""
        if self._poses and self.min_spacing_m > 0.0:
            last = self._poses[-1]
            if math.hypot(pose.x - last.x, pose.y - last.y) < self.min_spacing_m:
                return False
        self._poses.append(pose)
        return True

    def finish(self, pose: Pose) -> None:
        """Add the final pose unconditionally (unless it is the very last one already)."""
        if not self._poses or self._poses[-1] != pose:
            self._poses.append(pose)

    def __len__(self) -> int:
        return len(self._poses)

    @property
    def poses(self) -> list[Pose]:
        """The kept poses, oldest first (a copy)."""
        return list(self._poses)

    @property
    def points(self) -> NDArray[np.float64]:
        """The kept positions as an (n, 2) array in metres."""
        if not self._poses:
            return np.zeros((0, 2))
        return np.array([(p.x, p.y) for p in self._poses], dtype=float)

    def to_units(self, frame: FloorFrame) -> NDArray[np.float64]:
        """The positions mapped back to demonstration units, for scoring against the demo."""
        return frame.to_units(self.points) if self._poses else np.zeros((0, 2))

    @property
    def length_m(self) -> float:
        """Arc length of the executed path."""
        pts = self.points
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0

    @property
    def duration_s(self) -> float:
        """Time between the first and the last kept pose."""
        if len(self._poses) < 2:
            return 0.0
        return (self._poses[-1].t_ns - self._poses[0].t_ns) / NS_PER_S


# --------------------------------------------------------------------------------------------
# Path follower


_FOLLOW: Final = "follow"
_STOPPING: Final = "stopping"
_SETTLING: Final = "settling"
_APPROACH: Final = "approach"
_DONE: Final = "done"


class _CommandHistory:
    """Issued wheel commands as actual (quantised) step rates, piecewise constant in issue time."""

    def __init__(self, maxlen: int = 400) -> None:
        self._entries: deque[tuple[int, float, float]] = deque(maxlen=maxlen)
        self.complete = True
        """True while no entry was dropped: before the first one the wheels stood still."""

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def oldest_ns(self) -> int | None:
        """Issue time of the oldest kept command."""
        return self._entries[0][0] if self._entries else None

    def append(self, t_ns: int, rate_left: float, rate_right: float) -> None:
        if len(self._entries) == self._entries.maxlen:
            self.complete = False
        if self._entries and self._entries[-1][0] >= t_ns:
            last_t = self._entries[-1][0]
            self._entries.pop()
            t_ns = max(t_ns, last_t)
        self._entries.append((t_ns, rate_left, rate_right))

    def segments(self, start_ns: int, end_ns: int) -> list[tuple[float, float, float]]:
        """(duration s, left rate, right rate) segments covering [start_ns, end_ns]."""
        out: list[tuple[float, float, float]] = []
        if end_ns <= start_ns:
            return out
        entries = self._entries
        rate = (0.0, 0.0)
        cursor = start_ns
        for t_ns, left, right in entries:
            if t_ns <= start_ns:
                rate = (left, right)
                continue
            if t_ns >= end_ns:
                break
            out.append(((t_ns - cursor) / NS_PER_S, rate[0], rate[1]))
            cursor = t_ns
            rate = (left, right)
        out.append(((end_ns - cursor) / NS_PER_S, rate[0], rate[1]))
        return out

    def integrals(
        self, starts_ns: NDArray[np.float64], ends_ns: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Steps driven by each wheel over many [start, end] issue-time windows at once."""
        if not self._entries:
            zero = np.zeros_like(starts_ns, dtype=float)
            return zero, zero.copy()
        times = np.array([e[0] for e in self._entries], dtype=float)
        rates = np.array([(e[1], e[2]) for e in self._entries], dtype=float)
        spans = np.diff(times) / NS_PER_S
        cumulative = np.vstack([np.zeros(2), np.cumsum(rates[:-1] * spans[:, None], axis=0)])

        def primitive(t: NDArray[np.float64]) -> NDArray[np.float64]:
            index = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
            elapsed = np.maximum(t - times[index], 0.0) / NS_PER_S
            value = cumulative[index] + rates[index] * elapsed[:, None]
            # Before the oldest command: standing still if it was the first one ever, else
            # extrapolate the oldest kept command backwards (it is the best guess there).
            before = t < times[0]
            if np.any(before):
                value[before] = 0.0 if self.complete else (
                    rates[0] * ((t[before] - times[0]) / NS_PER_S)[:, None])
            return np.asarray(value, dtype=float)

        delta = primitive(np.asarray(ends_ns, dtype=float)) - primitive(
            np.asarray(starts_ns, dtype=float)
        )
        return delta[:, 0], delta[:, 1]


class PathFollower:
    """Pure-pursuit path follower with a speed profile, latency compensation and a stop at the goal.

    ``command(pose, t_ns)`` returns integer wheel speeds in steps/s. Per call it:

    1. predicts the pose at the moment the new command takes effect (odometry pose + the known
       command history over the loop delay, at the firmware's quantised step rates);
    2. advances the progress index to the closest path point inside a forward window (monotonic:
       it never goes back and never jumps to a later part of a path that comes back near itself);
    3. steers towards a look-ahead point (pure pursuit, look-ahead shrinking with speed) at the
       speed of a profile precomputed along the path: ``max_speed_steps``, slower on curvature
       (lateral acceleration and inner/outer wheel limits), decelerating to the goal;
    4. limits each wheel to ``min(max_speed_steps, dialect.speed_limit)`` and the change of the
       command vector to ``max_accel_steps·dt``, then picks the integer command whose quantised
       firmware rate is closest to the wanted one;
    5. near the goal stops, waits for a reading showing the robot stopped, and if it is farther
       than ``goal_tolerance_m`` from the goal makes a slow final approach (turn, drive, stop);
       then returns ``WheelSpeeds(0, 0, done=True)`` for good.

    ``path_m`` is an (n, 2) floor path in metres (see :func:`floor_path`). ``latency_s`` is the
    initial loop-delay estimate; with ``adapt_latency`` it is re-estimated from
    :meth:`observe_counters` (the unwrapped step counters of each reading).
    """

    def __init__(
        self,
        path_m: ArrayLike,
        dialect: DialectSpec,
        *,
        max_speed_steps: float = 600.0,
        max_accel_steps: float = 1200.0,
        lookahead_m: float = 0.03,
        min_lookahead_m: float = 0.012,
        goal_tolerance_m: float = 0.005,
        latency_s: float = 0.1,
        adapt_latency: bool = True,
        max_latency_s: float = 0.4,
        max_lateral_accel: float = 0.05,
        min_speed_steps: float = 40.0,
        decel_fraction: float = 0.6,
        steering_headroom: float = 0.85,
        spacing_m: float = 0.002,
        curvature_window_m: float = 0.01,
        nominal_period_s: float = 0.05,
        quantise_aware: bool = True,
        max_approach_attempts: int = 3,
        settle_timeout_s: float = 1.0,
    ) -> None:
        points = _as_path(path_m, "path_m")
        if max_speed_steps <= 0 or max_accel_steps <= 0:
            raise ValueError("max_speed_steps and max_accel_steps must be positive")
        if not (0 < min_lookahead_m <= lookahead_m):
            raise ValueError("need 0 < min_lookahead_m <= lookahead_m")
        self.dialect = dialect
        self.max_wheel_steps = float(min(max_speed_steps, dialect.speed_limit))
        self.max_accel_steps = float(max_accel_steps)
        self.lookahead_m = float(lookahead_m)
        self.min_lookahead_m = float(min_lookahead_m)
        self.goal_tolerance_m = float(goal_tolerance_m)
        self.latency_s = float(latency_s)
        self.adapt_latency = adapt_latency
        self.max_lateral_accel = float(max_lateral_accel)
        self.min_speed_steps = float(min_speed_steps)
        self.nominal_period_s = float(nominal_period_s)
        self.quantise_aware = quantise_aware
        self.max_approach_attempts = int(max_approach_attempts)
        self.settle_timeout_s = float(settle_timeout_s)
        self._mps = dialect.metres_per_step
        self._half_axle = 0.5 * dialect.axle_m

        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
        points = points[keep]
        if len(points) < 2:
            raise ValueError("path_m: needs at least two distinct points")
        self.path = points
        self.goal = points[-1].copy()
        self._build_dense(points, spacing_m, curvature_window_m)
        self._build_profile(steering_headroom, decel_fraction)

        self._index = 0
        self._phase = _FOLLOW
        self._history = _CommandHistory()
        self._last_command = (0, 0)
        self._last_t_ns: int | None = None
        self._period_s = self.nominal_period_s
        self._stop_t_ns = 0
        self._approach_attempts = 0
        self._anchor: tuple[int, int, int | None] | None = None
        self._mismatches = 0
        self._reading: tuple[int, float] | None = None
        self._latency_grid = np.arange(0.0, max_latency_s + 1e-9, 0.002)
        self._latency_samples: deque[float] = deque(maxlen=25)
        self.predicted_pose: Pose | None = None
        """The latency-compensated pose used by the last :meth:`command`."""

    # -- set-up ---------------------------------------------------------------------------

    def _build_dense(self, points: NDArray[np.float64], spacing: float, window: float) -> None:
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        s_vertices = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(s_vertices[-1])
        count = max(2, math.ceil(total / spacing) + 1)
        s = np.union1d(np.linspace(0.0, total, count), s_vertices)
        s = s[np.concatenate([[True], np.diff(s) > 1e-6])]
        s[-1] = total
        xy = np.column_stack([np.interp(s, s_vertices, points[:, 0]),
                              np.interp(s, s_vertices, points[:, 1])])
        # Heading of each segment, unwrapped, sampled at segment midpoints.
        d = np.diff(xy, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        mid = 0.5 * (s[:-1] + s[1:])
        half = 0.5 * window
        ahead = np.interp(np.minimum(s + half, total), mid, heading)
        behind = np.interp(np.maximum(s - half, 0.0), mid, heading)
        span = np.minimum(s + half, total) - np.maximum(s - half, 0.0)
        curvature = np.abs(ahead - behind) / np.maximum(span, 1e-9)
        # Virtual extension beyond the goal along the final heading, so the look-ahead point
        # never collapses onto the goal (no steering singularity in the last centimetres).
        final = heading[-1]
        extra = np.arange(1, math.ceil((self.lookahead_m + 0.03) / spacing) + 1) * spacing
        ext_xy = xy[-1] + extra[:, None] * np.array([math.cos(final), math.sin(final)])
        self.total_length_m = total
        self._s = np.concatenate([s, total + extra])
        self._xy = np.vstack([xy, ext_xy])
        self._curvature = np.concatenate([curvature, np.zeros_like(extra)])
        self._n_path = len(s)
        self.final_heading = wrap_angle(float(final))

    def _build_profile(self, headroom: float, decel_fraction: float) -> None:
        v_wheel = self.max_wheel_steps * self._mps * headroom
        kappa = self._curvature
        v = np.minimum(v_wheel / (1.0 + kappa * self._half_axle),
                       np.sqrt(self.max_lateral_accel / np.maximum(kappa, 1e-9)))
        v_min = self.min_speed_steps * self._mps
        v = np.maximum(v, v_min)
        self._decel = decel_fraction * self.max_accel_steps * self._mps
        end = self._n_path - 1
        v[end:] = v_min
        for i in range(end - 1, -1, -1):
            ds = self._s[i + 1] - self._s[i]
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * self._decel * ds))
        self._v_profile = v
        self._v_min = v_min

    # -- public state ---------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """True once the robot has been stopped at the goal (or gave up approaching it)."""
        return self._phase == _DONE

    @property
    def phase(self) -> str:
        """Current phase: follow, stopping, settling, approach or done."""
        return self._phase

    @property
    def progress_m(self) -> float:
        """Arc length of the path's point the robot has progressed to."""
        return float(min(self._s[self._index], self.total_length_m))

    @property
    def latency_estimate_s(self) -> float:
        """The loop delay used for prediction (``latency_s`` until adapted)."""
        return self.latency_s

    # -- latency --------------------------------------------------------------------------

    def observe_counters(self, left: int, right: int, t_ns: int) -> None:
        """Feed an unwrapped step-counter reading to measure the loop delay of that reading.

        The counters are commanded steps, so ``counters − counters_at_anchor`` equals the steps of
        the command history integrated in issue time up to ``t_ns − D``. For each candidate delay
        ``D`` (0 to ``max_latency_s`` in 2 ms) both wheels are compared; the delays that explain
        the reading to within a step give this reading's delay (used by the next :meth:`command`
        with the pose of this reading, so jitter is compensated reading by reading), and
        ``latency_s`` becomes the median of the last 25 such delays. A robot standing still tells
        nothing; readings no delay explains (lost commands, a reset) are skipped, and after three
        in a row the anchor is moved to the current reading.
        """
        left, right, t_ns = int(left), int(right), int(t_ns)
        self._reading = None
        if not self.adapt_latency:
            return
        if self._anchor is None:
            sigma = None if len(self._history) == 0 else int(t_ns - self.latency_s * NS_PER_S)
            self._anchor = (left, right, sigma)
            return
        anchor_left, anchor_right, anchor_sigma = self._anchor
        oldest = self._history.oldest_ns
        if oldest is None:
            self._anchor = (left, right, None)
            return
        grid_ns = t_ns - self._latency_grid * NS_PER_S
        start = float(anchor_sigma if anchor_sigma is not None else oldest - 1)
        pred_l, pred_r = self._history.integrals(np.full_like(grid_ns, start), grid_ns)
        err = np.maximum(np.abs(pred_l - (left - anchor_left)),
                         np.abs(pred_r - (right - anchor_right)))
        best = float(err.min())
        if best > 2.0:
            self._mismatches += 1
            if self._mismatches >= 3:
                self._anchor = (left, right, int(t_ns - self.latency_s * NS_PER_S))
                self._mismatches = 0
            return
        self._mismatches = 0
        candidates = self._latency_grid[err <= best + 1.0]
        if candidates[-1] - candidates[0] > 0.03:
            return  # (nearly) standing still: the delay is not observable
        delay = float(np.median(candidates))
        self._reading = (t_ns, delay)
        self._latency_samples.append(delay)
        self.latency_s = float(np.median(self._latency_samples))
        # Keep the anchor inside the kept history.
        if (anchor_sigma is None and not self._history.complete) or (
            anchor_sigma is not None and t_ns - anchor_sigma > 10 * NS_PER_S
        ):
            self._anchor = (left, right, int(t_ns - delay * NS_PER_S))

    def predict(self, pose: Pose, t_ns: int) -> Pose:
        """Pose when a command issued at ``t_ns`` takes effect, from a (delayed) odometry pose."""
        delay = self.latency_s
        if self._reading is not None and self._reading[0] == pose.t_ns:
            delay = self._reading[1]
        start = int(pose.t_ns - delay * NS_PER_S)
        x, y, theta = pose.x, pose.y, pose.theta
        for duration, left, right in self._history.segments(start, t_ns):
            if duration <= 0.0 or (left == 0.0 and right == 0.0):
                continue
            x, y, theta = arc_step(x, y, theta, left * duration * self._mps,
                                   right * duration * self._mps, self.dialect.axle_m)
        return Pose(x, y, theta, t_ns)

    # -- control --------------------------------------------------------------------------

    def command(self, pose: Pose, t_ns: int) -> WheelSpeeds:
        """Wheel command for the current odometry ``pose`` (possibly old) at time ``t_ns``."""
        if self._last_t_ns is None:
            dt = self.nominal_period_s
        else:
            dt = min(max((t_ns - self._last_t_ns) / NS_PER_S, 0.0), 0.25)
            if dt > 0.0:
                self._period_s = 0.8 * self._period_s + 0.2 * dt
        if self._phase == _DONE:
            return self._emit(0.0, 0.0, t_ns, dt, done=True)
        predicted = self.predict(pose, t_ns)
        self.predicted_pose = predicted
        v_now = 0.5 * (self._last_command[0] + self._last_command[1]) * self._mps

        if self._phase == _FOLLOW:
            self._advance(predicted)
            remaining = self._remaining(predicted)
            if remaining <= self._stopping_distance(v_now):
                self._phase = _STOPPING
            else:
                v, omega = self._pursuit(predicted, v_now)
                return self._drive(v, omega, t_ns, dt)
        if self._phase == _APPROACH:
            along, result = self._approach(predicted, v_now)
            if along is not None:
                return self._drive(result[0], result[1], t_ns, dt)
            self._phase = _STOPPING
        if self._phase == _STOPPING:
            out = self._drive(0.0, 0.0, t_ns, dt)
            if out.left == 0 and out.right == 0:
                self._phase = _SETTLING
                self._stop_t_ns = t_ns
            return out
        # Settling: wait for a reading that includes the stop, then judge the final position.
        seen_stop = pose.t_ns - self.latency_s * NS_PER_S >= self._stop_t_ns
        timed_out = (t_ns - self._stop_t_ns) / NS_PER_S > self.settle_timeout_s + self.latency_s
        if seen_stop or timed_out:
            error = math.hypot(predicted.x - self.goal[0], predicted.y - self.goal[1])
            gave_up = self._approach_attempts >= self.max_approach_attempts
            if error <= self.goal_tolerance_m or gave_up:
                self._phase = _DONE
                return self._emit(0.0, 0.0, t_ns, dt, done=True)
            self._approach_attempts += 1
            self._phase = _APPROACH
        return self._emit(0.0, 0.0, t_ns, dt)

    def _stopping_distance(self, v: float) -> float:
        """Distance covered if the stop is commanded now (half a period, then braking)."""
        v = abs(v)
        brake = self.max_accel_steps * self._mps
        beyond_one_step = max(0.0, v - brake * self._period_s)
        return max(v * 0.5 * self._period_s + beyond_one_step ** 2 / (2.0 * brake), 2e-4)

    def _advance(self, pose: Pose) -> None:
        window = max(0.05, 3.0 * self.lookahead_m)
        hi = int(np.searchsorted(self._s, self._s[self._index] + window, side="right"))
        hi = min(max(hi, self._index + 2), len(self._s))
        window_xy = self._xy[self._index:hi]
        d2 = (window_xy[:, 0] - pose.x) ** 2 + (window_xy[:, 1] - pose.y) ** 2
        self._index += int(np.argmin(d2))

    def _projected_s(self, pose: Pose) -> float:
        i = min(self._index, len(self._s) - 2)
        a, b = self._xy[i], self._xy[i + 1]
        ab = b - a
        u = ((pose.x - a[0]) * ab[0] + (pose.y - a[1]) * ab[1]) / max(float(ab @ ab), 1e-18)
        if u < 0.0 and i > 0:
            a0 = self._xy[i - 1]
            ab0 = a - a0
            u0 = ((pose.x - a0[0]) * ab0[0] + (pose.y - a0[1]) * ab0[1]) / max(
                float(ab0 @ ab0), 1e-18)
            return float(self._s[i - 1] + np.clip(u0, 0.0, 1.0) * (self._s[i] - self._s[i - 1]))
        return float(self._s[i] + max(u, 0.0) * (self._s[i + 1] - self._s[i]))

    def _remaining(self, pose: Pose) -> float:
        return self.total_length_m - self._projected_s(pose)

    def _point_at(self, s: float) -> tuple[float, float]:
        s = min(s, float(self._s[-1]))
        return (float(np.interp(s, self._s, self._xy[:, 0])),
                float(np.interp(s, self._s, self._xy[:, 1])))

    def _pursuit(self, pose: Pose, v_now: float) -> tuple[float, float]:
        s_here = self._projected_s(pose)
        v_profile = float(np.interp(s_here, self._s, self._v_profile))
        v_top = self.max_wheel_steps * self._mps
        speed = max(abs(v_now), v_profile)
        lookahead = min(self.lookahead_m,
                        max(self.min_lookahead_m, self.lookahead_m * speed / v_top))
        tx, ty = self._point_at(s_here + lookahead)
        dx, dy = tx - pose.x, ty - pose.y
        distance = max(math.hypot(dx, dy), 1e-6)
        alpha = wrap_angle(math.atan2(dy, dx) - pose.theta)
        curvature = 2.0 * math.sin(alpha) / distance
        heading_factor = max(0.0, math.cos(alpha)) ** 2
        return v_profile * heading_factor, curvature * v_profile

    def _approach(self, pose: Pose, v_now: float) -> tuple[float | None, tuple[float, float]]:
        dx, dy = self.goal[0] - pose.x, self.goal[1] - pose.y
        distance = math.hypot(dx, dy)
        alpha = wrap_angle(math.atan2(dy, dx) - pose.theta)
        direction = 1.0
        if abs(alpha) > 0.5 * math.pi:
            direction = -1.0
            alpha = wrap_angle(alpha - math.pi)
        along = distance * math.cos(alpha)
        if along <= self._stopping_distance(v_now) or distance < 0.5e-3:
            return None, (0.0, 0.0)
        omega_max = 0.8
        omega = max(-omega_max, min(omega_max, 2.0 * alpha))
        if abs(alpha) > 0.2:
            return along, (0.0, omega)
        v = max(self._v_min, min(0.5 * self.max_wheel_steps * self._mps,
                                 math.sqrt(2.0 * self._decel * along)))
        return along, (direction * v, omega)

    def _drive(self, v: float, omega: float, t_ns: int, dt: float) -> WheelSpeeds:
        left = (v - omega * self._half_axle) / self._mps
        right = (v + omega * self._half_axle) / self._mps
        return self._emit(left, right, t_ns, dt)

    def _emit(
        self, left: float, right: float, t_ns: int, dt: float, *, done: bool = False
    ) -> WheelSpeeds:
        limit = self.max_wheel_steps
        peak = max(abs(left), abs(right))
        if peak > limit:
            left, right = left * limit / peak, right * limit / peak
        last_left, last_right = self._last_command
        step = self.max_accel_steps * dt
        change = max(abs(left - last_left), abs(right - last_right))
        if change > step:
            ratio = step / change
            left = last_left + (left - last_left) * ratio
            right = last_right + (right - last_right) * ratio
        left_cmd = self._integer(left, last_left, step)
        right_cmd = self._integer(right, last_right, step)
        self._last_command = (left_cmd, right_cmd)
        self._last_t_ns = t_ns
        self._history.append(
            t_ns, self.dialect.quantise(left_cmd), self.dialect.quantise(right_cmd)
        )
        return WheelSpeeds(left_cmd, right_cmd, done)

    def _integer(self, wanted: float, last: int, step: float) -> int:
        """Integer command within the speed and acceleration bands, closest in actual rate."""
        limit = math.floor(self.max_wheel_steps)
        low = max(-limit, math.ceil(last - step - 1e-9))
        high = min(limit, math.floor(last + step + 1e-9))
        if low > high:  # only if ``last`` itself was out of band (cannot happen normally)
            low = high = max(-limit, min(limit, last))
        nearest = max(low, min(high, round(wanted)))
        if not self.quantise_aware or nearest == 0:
            return int(nearest)
        clock = self.dialect.step_clock_hz
        candidates = {nearest, low, high}
        magnitude = abs(wanted)
        if magnitude >= 1.0:
            ticks = math.floor(clock / magnitude)
            for k in (ticks, ticks + 1):
                if k <= 0:
                    continue
                lo_c = math.floor(clock / (k + 1)) + 1
                hi_c = math.floor(clock / k)
                for c in (lo_c, hi_c):
                    signed = int(math.copysign(c, wanted))
                    candidates.add(max(low, min(high, signed)))
        return int(min(candidates, key=lambda c: (abs(self.dialect.quantise(c) - wanted),
                                                  abs(c - wanted))))
