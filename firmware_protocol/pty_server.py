"""Serve a simulated e-puck on a real pseudo-terminal (``epuck-hil sim``).

The slave side is put in raw mode; its path is announced first (``/dev/pts/N``), then a select
loop moves bytes between the master side and the simulator on the monotonic clock until SIGINT or
SIGTERM (or ``stop`` is set). Optionally the events log is written as JSON lines as it grows,
followed at exit by one ``{"kind": "final", …}`` line with pose, speeds and counters.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from firmware_protocol.simulator import SimOptions, SimulatedEpuck

_MAX_WAIT_S = 0.05
"""Longest select() wait, so stop requests and scheduled faults are noticed promptly."""


def _event_json(event: tuple[float, str, dict[str, Any]], start: float) -> str:
    t, kind, detail = event
    return json.dumps({"t": t, "t_rel": t - start, "kind": kind, "detail": detail})


def open_pty() -> tuple[int, int, str]:
    """Open a pseudo-terminal with a raw slave side; returns (master_fd, slave_fd, slave_path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def serve(
    dialect: str = "epuck1",
    *,
    seed: int = 0,
    options: SimOptions | None = None,
    events_path: str | os.PathLike[str] | None = None,
    on_ready: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
    handle_signals: bool = True,
    clock: Callable[[], float] = time.monotonic,
) -> int | None:
    """Run the simulator on a new pty until a signal or ``stop``; returns the signal number or None.

    ``on_ready(path)`` is called once with the slave path before any byte is served.
    """
    simulator = SimulatedEpuck(dialect, clock=clock, seed=seed, options=options)
    master, slave, path = open_pty()
    received: list[int] = []
    stop_event = stop if stop is not None else threading.Event()
    previous: dict[int, Any] = {}

    def on_signal(signum: int, frame: object) -> None:
        received.append(signum)
        stop_event.set()

    if handle_signals:
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, on_signal)
    writer: _EventWriter | None = None
    try:
        if events_path is not None:
            writer = _EventWriter(simulator, Path(events_path).open("w", encoding="utf-8"))  # noqa: SIM115
        if on_ready is not None:
            on_ready(path)
        _loop(simulator, master, stop_event, writer)
    finally:
        if writer is not None:
            writer.close()
        for number, handler in previous.items():
            signal.signal(number, handler)
        for fd in (master, slave):
            with contextlib.suppress(OSError):
                os.close(fd)
    return received[0] if received else None


class _EventWriter:
    """Appends the simulator's new events to a JSON-lines file, flushing as they happen."""

    def __init__(self, simulator: SimulatedEpuck, file: IO[str]) -> None:
        self.simulator = simulator
        self.file = file
        self.done = 0

    def poll(self) -> None:
        sim = self.simulator
        events = sim.events
        total = sim.events_dropped + len(events)  # events ever logged
        if total == self.done:
            return
        for event in events[max(self.done - sim.events_dropped, 0):]:
            self.file.write(_event_json(event, sim.start_time) + "\n")
        self.done = total
        self.file.flush()

    def close(self) -> None:
        self.poll()
        self.file.write(json.dumps({"kind": "final", **self.simulator.state()}) + "\n")
        self.file.close()


def _loop(
    simulator: SimulatedEpuck,
    master: int,
    stop: threading.Event,
    writer: _EventWriter | None,
) -> None:
    pending = bytearray()
    while not stop.is_set():
        now = time.monotonic()
        # when the whole queued reply is due (one write per reply, not one wake-up per byte), or
        # when the firmware may start writing (not at every request byte's arrival)
        wake, _ = simulator.wait_target(max(1, simulator.bytes_in_flight))
        timeout = _MAX_WAIT_S if wake is None else min(_MAX_WAIT_S, max(0.0, wake - now))
        if pending:
            timeout = min(timeout, 0.005)
        try:
            readable, _, _ = select.select([master], [], [], timeout)
        except InterruptedError:
            continue
        if readable:
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                data = b""
            except OSError:
                data = b""  # no client has the slave open (EIO); keep serving
            if data:
                simulator.write(data)
        pending += simulator.read()
        if pending:
            try:
                sent = os.write(master, bytes(pending))
                del pending[:sent]
            except BlockingIOError:
                pass
            except OSError:
                pending.clear()
        if writer is not None:
            writer.poll()
