"""A fake monotonic clock: time moves only when a test, a fake port or a fake sleep moves it."""

from __future__ import annotations


class FakeClock:
    """Seconds on a fake monotonic clock starting at ``start``; ``sleep`` and ``advance`` move
    it forward (never back), ``ns`` gives the same instant in nanoseconds."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    @property
    def t(self) -> float:
        """The same as :attr:`now`."""
        return self.now

    @t.setter
    def t(self, value: float) -> None:
        self.now = value

    def sleep(self, seconds: float) -> None:
        """Advance by ``seconds`` (a negative duration does nothing)."""
        self.now += max(0.0, seconds)

    advance = sleep

    def ns(self) -> int:
        """The current instant in nanoseconds."""
        return int(self.now * 1e9)
