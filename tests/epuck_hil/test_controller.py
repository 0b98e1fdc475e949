"""Odometry and path follower: hand-computed odometry cases and closed-loop simulations.

The closed-loop plant is a tiny exact differential drive written here (independent of the
firmware simulator): the commanded speed becomes the firmware's quantised step rate
(``DialectSpec.quantise``), the wheels advance continuously, the counters are the integer steps,
and the ground-truth pose is integrated exactly every millisecond. The controller runs on an
irregular ~50 ms period and sees counters that are ``latency`` old (seeded jitter).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epuck_hil.nodes.controller import (
    ExecutedPath,
    Odometry,
    PathFollower,
    Pose,
    WheelSpeeds,
    arc_step,
    distances_to_path,
    floor_frame,
    floor_path,
    initial_heading,
    start_pose_for,
    wrap_angle,
)
from firmware_protocol.constants import EPUCK1, EPUCK2, DialectSpec

DIALECTS = [EPUCK1, EPUCK2]
MPS = EPUCK1.metres_per_step
AXLE = EPUCK1.axle_m
NS = 1_000_000_000


# ------------------------------------------------------------------------------------------
# Odometry, hand-computed


def test_straight_line() -> None:
    odo = Odometry(EPUCK1)
    odo.update(0, 0, 0)
    pose = odo.update(1000, 1000, NS)
    assert pose.x == pytest.approx(math.pi * 0.041, rel=1e-12)
    assert pose.y == pytest.approx(0.0, abs=1e-15)
    assert pose.theta == pytest.approx(0.0, abs=1e-15)
    assert odo.wheel_speeds == pytest.approx((1000.0, 1000.0))
    assert odo.velocity[0] == pytest.approx(1000 * MPS)


def test_straight_line_with_start_heading_and_offset_counters() -> None:
    odo = Odometry(EPUCK1, Pose(0.1, -0.2, math.pi / 2))
    odo.update(5000, -300, 0)
    pose = odo.update(5100, -200, NS // 10)
    assert pose.x == pytest.approx(0.1, abs=1e-12)
    assert pose.y == pytest.approx(-0.2 + 100 * MPS, rel=1e-12)


def test_spin_in_place() -> None:
    # Wheels in opposite directions by a quarter of the turning circle: 90° about the axle centre.
    steps = round((math.pi * AXLE / 4) / MPS)
    odo = Odometry(EPUCK1)
    odo.update(0, 0, 0)
    pose = odo.update(-steps, steps, NS)
    expected = 2 * steps * MPS / AXLE
    assert pose.theta == pytest.approx(expected, rel=1e-12)
    assert math.hypot(pose.x, pose.y) < 1e-15
    assert odo.velocity[1] == pytest.approx(expected)


def test_arc_quarter_circle() -> None:
    # Left wheel on radius R - b/2, right on R + b/2, a quarter circle of radius R = 0.1 m.
    radius = 0.1
    left = (radius - AXLE / 2) * math.pi / 2 / MPS
    right = (radius + AXLE / 2) * math.pi / 2 / MPS
    x, y, theta = arc_step(0.0, 0.0, 0.0, left * MPS, right * MPS, AXLE)
    assert (x, y, theta) == pytest.approx((radius, radius, math.pi / 2), abs=1e-12)
    # Integer counters in one reading or in many: the same exact arc.
    odo = Odometry(EPUCK1)
    odo.update(0, 0, 0)
    n = 50
    for k in range(1, n + 1):
        pose = odo.update(round(left * k / n), round(right * k / n), k * NS // 10)
    assert pose.x == pytest.approx(radius, abs=2e-4)
    assert pose.y == pytest.approx(radius, abs=2e-4)
    assert pose.theta == pytest.approx(math.pi / 2, abs=5e-3)


def test_full_circle_is_closed_and_theta_wrapped() -> None:
    x, y, theta = 0.0, 0.0, 0.0
    for _ in range(40):
        x, y, theta = arc_step(x, y, theta, 0.01, 0.02, AXLE)
    # Exact arcs: the pose is on the circle whatever the number of steps, past a full turn.
    total = 40 * (0.02 - 0.01) / AXLE
    turns = total / (2 * math.pi)
    radius = 0.015 / ((0.02 - 0.01) / AXLE)
    expected_x = radius * math.sin(total)
    expected_y = radius * (1 - math.cos(total))
    assert (x, y) == pytest.approx((expected_x, expected_y), abs=1e-12)
    assert -math.pi < theta <= math.pi
    assert theta == pytest.approx(wrap_angle(total), abs=1e-12)
    assert turns > 1


def test_rebase_keeps_pose_continuous() -> None:
    odo = Odometry(EPUCK1)
    odo.update(0, 0, 0)
    before = odo.update(500, 500, NS)
    odo.rebase(0, 0)  # the robot was reset: counters back to zero
    after = odo.update(0, 0, NS + NS // 20)
    assert (after.x, after.y, after.theta) == pytest.approx((before.x, before.y, before.theta))
    moved = odo.update(100, 100, NS + NS // 10)
    assert moved.x == pytest.approx(before.x + 100 * MPS)


def test_a_reading_stamped_late_is_motion_all_the_same() -> None:
    """A reply read 430 ms late on a busy host: the next reading, stamped 51 ms after it, holds
    the 455 ms of driving in between (229 steps). The link's counters are continuous and judged
    against its requests' times, so the odometry integrates them all: the pose is where the
    same arc driven in small readings ends."""
    speeds, late_s = (263.0, 505.0), 0.455
    odo = Odometry(EPUCK2)
    odo.update(0, 0, 0)
    odo.update(round(speeds[0] * 0.05), round(speeds[1] * 0.05), NS // 20)  # on time
    base = (round(speeds[0] * 0.05), round(speeds[1] * 0.05))
    end = (base[0] + round(speeds[0] * late_s), base[1] + round(speeds[1] * late_s))
    jumped = odo.update(*end, NS // 20 + NS * 51 // 1000)  # stamped 51 ms later
    fine = Odometry(EPUCK2)
    fine.update(0, 0, 0)
    for k in range(1, 11):
        fine.update(round(end[0] * k / 10), round(end[1] * k / 10), k * NS // 20)
    assert (jumped.x, jumped.y, jumped.theta) == pytest.approx(
        (fine.pose.x, fine.pose.y, fine.pose.theta), abs=2e-4)
    assert math.hypot(jumped.x, jumped.y) > 0.02  # the 229 steps moved it


# ------------------------------------------------------------------------------------------
# Floor mapping


def sine_units(n: int = 200) -> np.ndarray:
    x = np.linspace(0.0, 2 * math.pi, n)
    return np.column_stack([x, np.sin(x)])


def zigzag_units() -> np.ndarray:
    """An inverse-W: down, up, down, up with sharp turns; its arms come close to each other."""
    return np.array([[0.0, 1.5], [1.2, -1.5], [2.4, 0.9], [3.6, -1.5], [4.8, 1.5]])


def l_units() -> np.ndarray:
    """An inverse L: down 3 units, then a sharp 90° corner and 3 units to the right."""
    down = np.column_stack([np.zeros(31), np.linspace(3.0, 0.0, 31)])
    right = np.column_stack([np.linspace(0.0, 3.0, 31), np.zeros(31)])[1:]
    return np.vstack([down, right])


def test_floor_path_translates_and_scales() -> None:
    units = sine_units() + np.array([2.0, 5.0])
    floor = floor_path(units, 0.05)
    assert floor[0] == pytest.approx([0.0, 0.0])
    assert floor[-1] == pytest.approx([2 * math.pi * 0.05, 0.0])
    length = np.linalg.norm(np.diff(floor, axis=0), axis=1).sum()
    assert length == pytest.approx(0.382, abs=0.002)  # 7.64 units of arc, 0.05 m/unit
    start = start_pose_for(floor)
    assert start.theta == pytest.approx(math.pi / 4, abs=0.03)  # y = sin x leaves at 45°
    frame = floor_frame(units, 0.05)
    assert frame.start_pose.theta == pytest.approx(start.theta, abs=1e-9)
    assert frame.to_units(floor) == pytest.approx(units)


def test_floor_path_with_start_pose_rotates_to_the_robot_heading() -> None:
    units = l_units()
    robot = Pose(0.3, 0.1, 0.0)
    floor = floor_path(units, 0.05, robot)
    assert floor[0] == pytest.approx([0.3, 0.1])
    assert initial_heading(floor) == pytest.approx(0.0, abs=1e-9)
    frame = floor_frame(units, 0.05, robot)
    assert frame.to_units(floor) == pytest.approx(units)


def test_floor_path_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="scale"):
        floor_path(sine_units(), 0.0)
    with pytest.raises(ValueError, match="finite"):
        floor_path(np.array([[0.0, 0.0], [np.nan, 1.0]]), 0.05)
    with pytest.raises(ValueError, match="n ≥ 2"):
        floor_path(np.array([[0.0, 0.0]]), 0.05)


def test_executed_path_helper() -> None:
    executed = ExecutedPath(min_spacing_m=0.001)
    assert executed.add(Pose(0.0, 0.0, 0.0, 0))
    assert not executed.add(Pose(0.0005, 0.0, 0.0, NS // 20))
    assert executed.add(Pose(0.002, 0.0, 0.0, NS // 10))
    executed.finish(Pose(0.0025, 0.0, 0.0, NS // 5))
    assert len(executed) == 3
    assert executed.points.shape == (3, 2)
    assert executed.points[-1] == pytest.approx([0.0025, 0.0])
    assert executed.length_m == pytest.approx(0.0025)
    assert executed.duration_s == pytest.approx(0.2)
    frame = floor_frame(np.array([[1.0, 1.0], [2.0, 1.0]]), 0.05)
    assert executed.to_units(frame)[-1] == pytest.approx([1.05, 1.0])


# ------------------------------------------------------------------------------------------
# Closed loop


@dataclass
class Run:
    final_error_m: float
    mean_cross_track_m: float
    max_cross_track_m: float
    duration_s: float
    commands: list[tuple[int, int, int]] = field(default_factory=list)  # (t_ms, left, right)
    true_final_speeds: tuple[float, float] = (0.0, 0.0)
    latency_estimate_s: float = 0.0
    odometry_error_m: float = 0.0
    done: bool = False


def simulate(
    path_units: np.ndarray,
    dialect: DialectSpec,
    *,
    latency_ms: float = 0.0,
    jitter_ms: float = 0.0,
    actuation_ms: int = 0,
    seed: int = 1,
    scale: float = 0.05,
    time_limit_s: float = 30.0,
    **follower_options: float,
) -> Run:
    rng = random.Random(seed)
    path_m = floor_path(path_units, scale)
    start = start_pose_for(path_m)
    follower = PathFollower(path_m, dialect, **follower_options)
    odometry = Odometry(dialect, start)
    executed = ExecutedPath()
    # Plant state: continuous wheel positions in steps, exact pose, integer counter history.
    position = [0.0, 0.0]
    rates = (0.0, 0.0)
    x, y, theta = start.x, start.y, start.theta
    counters: list[tuple[int, int]] = []
    truth: list[tuple[float, float]] = []
    pending: list[tuple[int, float, float]] = []
    commands: list[tuple[int, int, int]] = []
    next_tick = 0
    sample_ms = 0
    done_at: int | None = None
    for t_ms in range(int(time_limit_s * 1000)):
        while pending and pending[0][0] <= t_ms:
            _, left_rate, right_rate = pending.pop(0)
            rates = (left_rate, right_rate)
        counters.append((math.floor(position[0]), math.floor(position[1])))
        truth.append((x, y))
        if t_ms >= next_tick:
            delay = latency_ms + (rng.uniform(-jitter_ms, jitter_ms) if jitter_ms else 0.0)
            sample_ms = max(sample_ms, min(t_ms, round(t_ms - delay)), 0)
            left, right = counters[sample_ms]
            t_ns = t_ms * 1_000_000
            pose = odometry.update(left, right, t_ns)
            follower.observe_counters(left, right, t_ns)
            executed.add(pose)
            wheels = follower.command(pose, t_ns)
            commands.append((t_ms, wheels.left, wheels.right))
            pending.append((t_ms + actuation_ms, dialect.quantise(wheels.left),
                            dialect.quantise(wheels.right)))
            if wheels.done:
                done_at = t_ms
                break
            next_tick = t_ms + rng.randint(40, 60)
        dl, dr = rates[0] * 1e-3, rates[1] * 1e-3
        position[0] += dl
        position[1] += dr
        if dl or dr:
            x, y, theta = arc_step(x, y, theta, dl * dialect.metres_per_step,
                                   dr * dialect.metres_per_step, dialect.axle_m)
    goal = path_m[-1]
    cross = distances_to_path(np.array(truth[::10]), path_m)
    odometry_pose = odometry.update(*counters[-1], len(counters) * 1_000_000)
    return Run(
        final_error_m=math.hypot(x - goal[0], y - goal[1]),
        mean_cross_track_m=float(cross.mean()),
        max_cross_track_m=float(cross.max()),
        duration_s=(done_at if done_at is not None else len(counters)) / 1000.0,
        commands=commands,
        true_final_speeds=rates,
        latency_estimate_s=follower.latency_estimate_s,
        odometry_error_m=math.hypot(odometry_pose.x - x, odometry_pose.y - y),
        done=done_at is not None,
    )


def reversals(values: np.ndarray) -> int:
    """Number of sign reversals (+ to − or − to +), zeros ignored."""
    signs = np.sign(values[values != 0])
    return int(np.sum(signs[1:] != signs[:-1]))


PATHS = {"sine": sine_units, "inverse-w": zigzag_units, "inverse-l": l_units}
# Measured with the defaults (max over both dialects, latency 0 and 80 ± 40 ms, seed 1):
# mean cross-track sine 0.26 mm, inverse-w 1.7 mm, inverse-l 1.2 mm; max 0.5 / 4.5 / 5.0 mm;
# final error ≤ 0.5 mm; sine 7.7 s to the goal.
MEAN_CROSS_TRACK_M = {"sine": 0.001, "inverse-w": 0.003, "inverse-l": 0.002}
MAX_CROSS_TRACK_M = {"sine": 0.002, "inverse-w": 0.007, "inverse-l": 0.007}
# Sharp corners make the inner wheel turn backwards once per corner (a pivot), never more.
CORNERS = {"sine": 0, "inverse-w": 3, "inverse-l": 1}


@pytest.mark.parametrize("latency", [(0.0, 0.0), (80.0, 40.0)], ids=["no-latency", "bt-80ms"])
@pytest.mark.parametrize("dialect", DIALECTS, ids=lambda d: d.name)
@pytest.mark.parametrize("name", list(PATHS))
def test_closed_loop_reaches_goal_stopped(
    name: str, dialect: DialectSpec, latency: tuple[float, float]
) -> None:
    run = simulate(PATHS[name](), dialect, latency_ms=latency[0], jitter_ms=latency[1])
    assert run.done
    assert run.final_error_m < 0.002  # measured ≤ 0.5 mm; the requirement is 1 cm
    assert run.true_final_speeds == (0.0, 0.0)
    assert run.commands[-1][1:] == (0, 0)
    assert run.mean_cross_track_m < MEAN_CROSS_TRACK_M[name]
    assert run.max_cross_track_m < MAX_CROSS_TRACK_M[name]
    assert run.odometry_error_m < 5e-4
    commands = np.array(run.commands, dtype=float)
    limit = min(600, dialect.speed_limit)
    assert np.abs(commands[:, 1:]).max() <= limit
    dt = np.diff(np.concatenate([[commands[0, 0] - 50], commands[:, 0]])) / 1000.0
    change = np.abs(np.diff(np.vstack([[0, 0], commands[:, 1:]]), axis=0)).max(axis=1)
    assert np.all(change <= 1200.0 * np.minimum(dt, 0.25) + 1e-9)
    for wheel in (1, 2):
        assert reversals(commands[:, wheel]) <= 2 * CORNERS[name]
    if latency[0]:
        assert run.latency_estimate_s == pytest.approx(0.08, abs=0.015)


def test_sine_figures_no_latency_and_bluetooth_latency() -> None:
    clean = simulate(sine_units(), EPUCK1)
    late = simulate(sine_units(), EPUCK1, latency_ms=80.0, jitter_ms=40.0, actuation_ms=30)
    for run in (clean, late):
        assert run.done
        assert run.mean_cross_track_m < 0.001
        assert 6.0 < run.duration_s < 9.0  # 38 cm of sine at ≤ 7.7 cm/s with slow-downs
    assert late.latency_estimate_s == pytest.approx(0.11, abs=0.015)
    assert late.duration_s - clean.duration_s < 0.5


def test_latency_compensation_matters() -> None:
    # 120 ms sensing + 50 ms actuation, no jitter: without compensation the pivot at the corner
    # oscillates; with the measured delay it is as clean as without latency.
    plain = simulate(l_units(), EPUCK1, latency_ms=120.0, actuation_ms=50,
                     adapt_latency=False, latency_s=0.0)
    compensated = simulate(l_units(), EPUCK1, latency_ms=120.0, actuation_ms=50)
    assert compensated.latency_estimate_s == pytest.approx(0.17, abs=0.01)
    assert compensated.mean_cross_track_m < 0.5 * plain.mean_cross_track_m
    assert reversals(np.array(compensated.commands)[:, 1]) <= 2
    assert compensated.duration_s < plain.duration_s


def test_fixed_latency_without_adaptation() -> None:
    run = simulate(zigzag_units(), EPUCK2, latency_ms=80.0, jitter_ms=40.0,
                   adapt_latency=False, latency_s=0.08)
    assert run.done
    assert run.final_error_m < 0.002
    assert run.mean_cross_track_m < 0.003


def test_progress_is_monotonic_on_a_hairpin() -> None:
    # Right 10 cm, up 2.5 cm, back left 10 cm: the return leg passes 2.5 cm from the first one.
    units = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 0.5], [0.0, 0.5]])
    path_m = floor_path(units, 0.05)
    follower = PathFollower(path_m, EPUCK1)
    # Poses along the first leg but offset so that they are closer to the return leg (11 mm)
    # than to the first one (14 mm): a global nearest-point search would jump to the return leg.
    progress = []
    for k in range(20):
        pose = Pose(0.003 * k, 0.014, 0.0, k * 50_000_000)
        follower.command(pose, pose.t_ns)
        progress.append(follower.progress_m)
    assert np.all(np.diff(progress) >= 0)
    assert progress[-1] < 0.08  # still on the first leg, not on the return leg
    run = simulate(units, EPUCK1, latency_ms=80.0, jitter_ms=40.0)
    assert run.done
    assert run.final_error_m < 0.002


def test_tiny_path_and_done_is_sticky() -> None:
    units = np.array([[0.0, 0.0], [0.1, 0.0]])  # 5 mm on the floor
    run = simulate(units, EPUCK2)
    assert run.done
    assert run.final_error_m < 0.002
    follower = PathFollower(floor_path(units, 0.05), EPUCK2)
    follower._phase = "done"  # as after a finished run
    for k in range(3):
        assert follower.command(Pose(0.0, 0.0, 0.0, k), k) == WheelSpeeds(0, 0, True)


def test_follower_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        PathFollower(np.zeros((3, 2)), EPUCK1)
    with pytest.raises(ValueError):
        PathFollower(floor_path(sine_units(), 0.05), EPUCK1, max_speed_steps=0)


@settings(max_examples=150, deadline=None)
@given(
    dialect=st.sampled_from(DIALECTS),
    max_speed=st.floats(50, 2000),
    steps=st.lists(
        st.tuples(
            st.floats(-0.3, 0.6), st.floats(-0.3, 0.3), st.floats(-10, 10),
            st.integers(0, 400_000_000),
        ),
        min_size=1, max_size=25,
    ),
)
def test_follower_never_exceeds_limits(
    dialect: DialectSpec, max_speed: float, steps: list[tuple[float, float, float, int]]
) -> None:
    follower = PathFollower(floor_path(sine_units(60), 0.05), dialect,
                            max_speed_steps=max_speed, max_accel_steps=1000.0)
    limit = min(max_speed, dialect.speed_limit)
    t_ns = 0
    last = (0, 0)
    last_t: int | None = None
    for x, y, theta, dt_ns in steps:
        t_ns += dt_ns
        follower.observe_counters(int(x * 1e4), int(y * 1e4), t_ns)
        wheels = follower.command(Pose(x, y, theta, t_ns - dt_ns // 2), t_ns)
        assert isinstance(wheels.left, int) and isinstance(wheels.right, int)
        assert abs(wheels.left) <= limit and abs(wheels.right) <= limit
        dt = 0.05 if last_t is None else min((t_ns - last_t) / 1e9, 0.25)
        assert abs(wheels.left - last[0]) <= 1000.0 * dt + 1e-9
        assert abs(wheels.right - last[1]) <= 1000.0 * dt + 1e-9
        last, last_t = (wheels.left, wheels.right), t_ns
