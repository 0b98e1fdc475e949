"""Unwrapping of the firmware's wrapping step counters into unbounded Python ints (§4, §5.6)."""

from __future__ import annotations

__all__ = ["CounterUnwrapper", "wrap_delta"]


def wrap_delta(previous: int, current: int, bits: int) -> int:
    """Signed difference current − previous modulo 2**bits, in [−2**(bits−1), 2**(bits−1))."""
    full = 1 << bits
    half = full >> 1
    return (current - previous + half) % full - half


class CounterUnwrapper:
    """Turns a ``bits``-wide wrapping counter (16 on e-puck1, 32 for e-puck2 ASCII) into an int.

    A jump of more than half the range between two readings is taken as a wrap. Readings may be
    given signed (−32768…32767) or unsigned (0…65535); both give the same result. The unwrapped
    value starts equal to the first raw reading.
    """

    def __init__(self, bits: int = 16) -> None:
        if bits < 2:
            raise ValueError(f"counter width must be at least 2 bits, got {bits}")
        self._bits = bits
        self._full = 1 << bits
        self._half = self._full >> 1
        self._low = -self._half
        self._last_raw: int | None = None
        self._value = 0

    @property
    def bits(self) -> int:
        """Width of the wrapping counter in bits (fixed at construction)."""
        return self._bits

    @property
    def value(self) -> int:
        """The current unwrapped value (0 before the first reading)."""
        return self._value

    @property
    def last_raw(self) -> int | None:
        """The last raw reading, or None before the first one."""
        return self._last_raw

    def _check(self, raw: int) -> int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ValueError(f"counter reading must be an int, got {raw!r}")
        if not self._low <= raw < self._full:
            raise ValueError(f"counter reading {raw} outside a {self._bits}-bit range")
        return raw

    def delta(self, raw: int) -> int:
        """Steps from the last reading to ``raw`` (wrap-aware), without updating."""
        raw = self._check(raw)
        if self._last_raw is None:
            return 0
        return wrap_delta(self._last_raw, raw, self._bits)

    def update(self, raw: int) -> int:
        """Feed one raw reading; return the unwrapped value."""
        last = self._last_raw
        raw = self._check(raw)
        if last is None:
            self._value = self._signed(raw)
        else:
            self._value += wrap_delta(last, raw, self._bits)
        self._last_raw = raw
        return self._value

    def reset(self, value: int = 0, *, unwrapped: int | None = None) -> None:
        """Re-base after P (counters set to ``value``) or a robot reset (counters back at 0).

        The next raw reading is taken relative to ``value``. The unwrapped value becomes
        ``unwrapped`` (default: ``value``); pass the old unwrapped total to keep odometry
        continuous across a robot reset.
        """
        self._last_raw = self._check(value)
        self._value = self._signed(value) if unwrapped is None else unwrapped

    def _signed(self, raw: int) -> int:
        return raw - self._full if raw >= self._half else raw
