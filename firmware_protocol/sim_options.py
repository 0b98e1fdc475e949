"""Options of the simulated e-puck: :class:`SimOptions` and the ``epucksim://`` query.

Every :class:`SimOptions` field is also a URL query parameter (``epucksim://?latency_ms=20…``,
:func:`parse_sim_query`) and an ``epuck-hil sim`` flag; :class:`SimArena` is what the proximity
sensors see. The simulator itself is :mod:`firmware_protocol.simulator`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any
from urllib.parse import parse_qsl

from firmware_protocol.constants import DIALECTS

__all__ = [
    "FIRMWARES",
    "TRANSPORTS",
    "CircleObstacle",
    "SimArena",
    "SimConfig",
    "SimOptions",
    "parse_sim_query",
]

FIRMWARES = ("asercom", "btcom", "webots")
"""Firmware families the simulator speaks (btcom and webots exist only on the e-puck1)."""

TRANSPORTS = ("bluetooth", "usb")
"""How the host reaches the e-puck2's asercom (the e-puck1 always talks over Bluetooth)."""


@dataclass(frozen=True)
class CircleObstacle:
    """A round obstacle in the arena (metres)."""

    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class SimArena:
    """Walls (axis-aligned bounds) and round obstacles seen by the proximity sensors (metres)."""

    bounds: tuple[tuple[float, float], tuple[float, float]]
    circles: tuple[CircleObstacle, ...] = ()

    def __post_init__(self) -> None:
        (xmin, xmax), (ymin, ymax) = self.bounds
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"arena: bounds {self.bounds!r} are empty")
        for circle in self.circles:
            if circle.radius <= 0:
                raise ValueError(f"arena: obstacle radius {circle.radius!r} is not positive")

    @classmethod
    def parse(cls, text: str) -> SimArena:
        """Parse ``xmin,xmax,ymin,ymax[;cx,cy,r]...`` (the URL/CLI form)."""
        parts = [p for p in text.split(";") if p.strip()]
        if not parts:
            raise ValueError("arena: empty")
        try:
            box = [float(v) for v in parts[0].split(",")]
            circles = []
            for part in parts[1:]:
                cx, cy, r = (float(v) for v in part.split(","))
                circles.append(CircleObstacle((cx, cy), r))
        except ValueError as err:
            raise ValueError(f"arena: {text!r} is not xmin,xmax,ymin,ymax[;cx,cy,r]...") from err
        if len(box) != 4:
            raise ValueError(f"arena: {parts[0]!r} needs four numbers xmin,xmax,ymin,ymax")
        return cls(((box[0], box[1]), (box[2], box[3])), tuple(circles))

    def ray_distance(self, x: float, y: float, angle: float) -> float:
        """Distance from (x, y) along ``angle`` to the first wall or obstacle (0 if inside one)."""
        (xmin, xmax), (ymin, ymax) = self.bounds
        if not (xmin <= x <= xmax and ymin <= y <= ymax):
            return 0.0
        ux, uy = math.cos(angle), math.sin(angle)
        best = math.inf
        if ux > 1e-12:
            best = min(best, (xmax - x) / ux)
        elif ux < -1e-12:
            best = min(best, (xmin - x) / ux)
        if uy > 1e-12:
            best = min(best, (ymax - y) / uy)
        elif uy < -1e-12:
            best = min(best, (ymin - y) / uy)
        for circle in self.circles:
            dx, dy = x - circle.center[0], y - circle.center[1]
            c = dx * dx + dy * dy - circle.radius * circle.radius
            if c <= 0:
                return 0.0
            b = dx * ux + dy * uy
            disc = b * b - c
            if disc >= 0 and b < 0:
                best = min(best, -b - math.sqrt(disc))
        return max(best, 0.0)


def _opt_float(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"simulator option {name!r}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"simulator option {name!r}: {text!r} is not finite")
    return value


def _opt_optional_float(name: str, text: str) -> float | None:
    if text.strip().lower() in ("", "none", "off"):
        return None
    return _opt_float(name, text)


def _opt_int(name: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"simulator option {name!r}: {text!r} is not an integer") from None


def _opt_optional_int(name: str, text: str) -> int | None:
    if text.strip().lower() in ("", "none", "default"):
        return None
    return _opt_int(name, text)


def _opt_str(name: str, text: str) -> str:
    return text


def _opt_bool(name: str, text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "on", "yes"):
        return True
    if value in ("0", "false", "off", "no"):
        return False
    raise ValueError(f"simulator option {name!r}: {text!r} is not on/off (1/0, true/false)")


def _opt_arena(name: str, text: str) -> SimArena | None:
    if text.strip().lower() in ("", "none"):
        return None
    return SimArena.parse(text)


def _opt_pose(name: str, text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"simulator option {name!r}: {text!r} is not x,y,theta")
    x, y, theta = (_opt_float(name, p) for p in parts)
    return (x, y, theta)


@dataclass(frozen=True)
class SimOptions:
    """Wire realism, fault injection and world of a simulated e-puck; defaults match Bluetooth.

    Every field is also a URL query parameter (``SimOptions.from_query``). Times ending in ``_at``
    are seconds after the simulator was created.
    """

    firmware: str = "asercom"
    """``asercom`` (AS1 on e-puck1, AS2 on e-puck2), ``btcom`` (BTcom 2.0) or ``webots`` (1.5.3)."""
    baud: int = 115200
    """UART speed: each byte takes 10/baud s on the wire in both directions; 0 = no byte time."""
    latency_ms: float = 20.0
    """One-way Bluetooth latency added to every chunk in both directions."""
    jitter_ms: float = 5.0
    """Extra one-way delay, uniform in [0, jitter_ms], drawn per chunk (order is kept)."""
    spike: float = 0.0
    """Probability that a reply (one firmware write) is delayed by ``spike_ms`` more (a Bluetooth
    retransmission burst); later replies queue behind it."""
    spike_ms: float = 0.0
    """Extra one-way delay of a spiked reply."""
    drop: float = 0.0
    """Probability that a whole reply (one firmware write) is lost."""
    corrupt: float = 0.0
    """Per-byte probability that a reply byte is altered."""
    disconnect_at: float | None = None
    """Seconds after start at which the Bluetooth link drops (the robot keeps driving)."""
    reconnect_after: float | None = None
    """Seconds after the disconnect at which the link is back; None = never."""
    reset_at: float | None = None
    """Seconds after start at which the robot resets (counters and speeds to 0, banner)."""
    faults_from_motion: bool = False
    """Count ``disconnect_at`` and ``reset_at`` from the moment the wheels first turn, not from
    start (a fault in the driving phase however long the host takes to start driving)."""
    rx_buffer: int | None = None
    """Firmware receive buffer size; None = the firmware's: the e-puck1's 64-byte ring, which
    overwrites unread bytes when it overflows, the e-puck2's 128-byte Bluetooth queue, which
    drops new bytes when full (unlimited over USB); 0 = unlimited."""
    boot_s: float = 1.0
    """e-puck1: how long the bootloader listens after a reset before it starts the firmware (a
    byte arriving meanwhile is eaten and starts it at once); e-puck2: the boot time, during
    which bytes are lost."""
    transport: str = "bluetooth"
    """e-puck2: ``bluetooth`` (selector 3, asercom over the ESP32's UART) or ``usb`` (selector
    8, asercom over USB CDC: the 10 ms sleeps after −0x09 and −0x0F…−0x11 apply)."""
    calibration_s: float = 1.0
    """Time the firmware is busy between the two lines of K."""
    sensor_noise: float = 1.0
    """Scale of the sensor noise (0 = exact, repeatable values)."""
    arena: SimArena | None = None
    """Walls and obstacles for the proximity sensors; None = open floor."""
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Initial (x, y, theta) of the robot in metres and radians."""
    power_save: bool = True
    """e-puck1: model the motors' power-save cycle (``e_motors.c`` ``POWERSAVE``), which makes
    every D/−D below 601 steps/s delay the wheel's next step (see
    :mod:`firmware_protocol.sim_motors`); off = the firmware built without it. No effect on
    the e-puck2."""

    def __post_init__(self) -> None:
        if self.firmware not in FIRMWARES:
            raise ValueError(
                f"simulator option 'firmware': {self.firmware!r} is not one of "
                f"{', '.join(FIRMWARES)}"
            )
        for name in (
            "baud", "latency_ms", "jitter_ms", "spike_ms", "boot_s", "calibration_s",
            "sensor_noise",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"simulator option {name!r}: {getattr(self, name)!r} is negative")
        for name in ("spike", "drop", "corrupt"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(
                    f"simulator option {name!r}: {getattr(self, name)!r} "
                    "is not a probability in [0, 1]"
                )
        for name in ("disconnect_at", "reconnect_after", "reset_at"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"simulator option {name!r}: {value!r} is negative")
        if self.transport not in TRANSPORTS:
            raise ValueError(
                f"simulator option 'transport': {self.transport!r} is not one of "
                f"{', '.join(TRANSPORTS)}"
            )
        if self.rx_buffer is not None and self.rx_buffer < 0:
            raise ValueError(f"simulator option 'rx_buffer': {self.rx_buffer!r} is negative")

    @classmethod
    def instant(cls, **changes: Any) -> SimOptions:
        """Options for tests: no latency, no jitter, no byte time (replies readable at once)."""
        values: dict[str, Any] = {"baud": 0, "latency_ms": 0.0, "jitter_ms": 0.0}
        values.update(changes)
        return cls(**values)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of every option (the accepted URL query parameters)."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_query(cls, query: str) -> SimOptions:
        """Build options from a URL query string like ``latency_ms=20&drop=0.05``.

        Raises ValueError naming the unknown or invalid field.
        """
        return cls.from_mapping(dict(_parse_pairs(query)))

    @classmethod
    def from_mapping(cls, values: dict[str, str]) -> SimOptions:
        """Build options from field name → text value (as in a query string)."""
        kwargs: dict[str, Any] = {}
        for name, text in values.items():
            parser = _OPTION_PARSERS.get(name)
            if parser is None:
                raise ValueError(
                    f"unknown simulator option {name!r} (known: {', '.join(cls.field_names())})"
                )
            kwargs[name] = parser(name, text)
        return cls(**kwargs)


_OPTION_PARSERS: dict[str, Callable[[str, str], Any]] = {
    "firmware": _opt_str,
    "baud": _opt_int,
    "latency_ms": _opt_float,
    "jitter_ms": _opt_float,
    "spike": _opt_float,
    "spike_ms": _opt_float,
    "drop": _opt_float,
    "corrupt": _opt_float,
    "disconnect_at": _opt_optional_float,
    "reconnect_after": _opt_optional_float,
    "reset_at": _opt_optional_float,
    "faults_from_motion": _opt_bool,
    "rx_buffer": _opt_optional_int,
    "boot_s": _opt_float,
    "transport": _opt_str,
    "calibration_s": _opt_float,
    "sensor_noise": _opt_float,
    "arena": _opt_arena,
    "start_pose": _opt_pose,
    "power_save": _opt_bool,
}


def _parse_pairs(query: str) -> list[tuple[str, str]]:
    query = query.lstrip("?")
    pairs = parse_qsl(query, keep_blank_values=True)
    seen: set[str] = set()
    for name, _ in pairs:
        if name in seen:
            raise ValueError(f"simulator option {name!r} given twice")
        seen.add(name)
    return pairs


@dataclass(frozen=True)
class SimConfig:
    """Everything an ``epucksim://`` URL query selects: dialect, seed and options."""

    dialect: str = "epuck1"
    seed: int = 0
    options: SimOptions = SimOptions()


def parse_sim_query(query: str) -> SimConfig:
    """Parse ``dialect=…&seed=…&<SimOptions fields>`` into a SimConfig.

    Raises ValueError naming the unknown or invalid field.
    """
    values = dict(_parse_pairs(query))
    dialect = values.pop("dialect", "epuck1")
    if dialect not in DIALECTS:
        raise ValueError(
            f"simulator option 'dialect': {dialect!r} is not one of {', '.join(DIALECTS)}"
        )
    seed = _opt_int("seed", values.pop("seed")) if "seed" in values else 0
    return SimConfig(dialect, seed, SimOptions.from_mapping(values))
