"""The local watchdog of ``epuck-hil link``: stops the robot when the link node dies or freezes.

On a multi-host set-up the link node runs next to the robot with no supervisor to stop the robot
for it. The watchdog is a small parent process that holds no bus and no port: it starts the node
(``epuck-hil link … --heartbeat-fd N``), reads the node's heartbeat byte on a pipe (one every
0.1 s from the node's heartbeat thread), and when the node exits by a signal, or sends no
heartbeat for :data:`HEARTBEAT_LOST_S` while stopped (for :data:`HEARTBEAT_DEAD_S` whatever its
state), kills it, opens the port and sends the padded ``S`` at once, then starts it again after a
back-off (doubling up to :data:`MAX_BACKOFF_S`). SIGINT/SIGTERM go to the node (also to one
that was starting when they came), which stops the robot on its way out; one still running
:data:`STOP_GRACE_S` later is killed and stopped like a frozen one. A node that exits by itself
(done, or the port cannot be opened) ends the watchdog with its exit code.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from epuck_hil.nodes.common import process_stopped, to_stderr
from firmware_protocol import send_emergency_stop

HEARTBEAT_LOST_S = 0.75
"""No heartbeat byte for this long and the node's process is stopped: frozen."""

HEARTBEAT_DEAD_S = 3.0
"""No heartbeat byte for this long, whatever the process's state: frozen."""

STARTUP_GRACE_S = 30.0
"""Before its first heartbeat byte (the node has not driven yet: it beats from the end of its
handshake, which stops the robot), a node starting on a busy machine is given this long."""

FIRST_BACKOFF_S = 0.5
MAX_BACKOFF_S = 10.0

STOP_GRACE_S = 10.0
"""After SIGINT/SIGTERM the node has this long to stop the robot and exit; then it is killed
and the watchdog sends ``S`` itself."""

CHECK_S = 0.05
"""How often a silent node (no byte for :data:`HEARTBEAT_LOST_S`) or one that closed its pipe
is looked at again."""


class Watchdog:
    """Runs the link node ``argv`` (without the heartbeat option) under watch; :meth:`run`
    returns the exit code ``epuck-hil link`` ends with."""

    def __init__(self, argv: Sequence[str], port: str, *,
                 out: Callable[[str], None] | None = None,
                 max_restarts: int | None = None) -> None:
        self.argv = list(argv)
        self.port = port
        self.out = out or to_stderr
        self.max_restarts = max_restarts
        self.restarts = 0
        self.stops_sent = 0
        self._signal: int | None = None
        self._signal_t = 0.0
        self._child: subprocess.Popen[bytes] | None = None

    def _on_signal(self, signum: int, frame: Any) -> None:
        self._signal, self._signal_t = signum, time.monotonic()
        if self._child is not None and self._child.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self._child.send_signal(signal.SIGTERM)

    def _start(self) -> tuple[subprocess.Popen[bytes], int]:
        read_fd, write_fd = os.pipe()
        child = subprocess.Popen(
            [sys.executable, "-m", "epuck_hil", *self.argv, "--heartbeat-fd", str(write_fd)],
            pass_fds=(write_fd,), stdin=subprocess.DEVNULL, start_new_session=True)
        os.close(write_fd)
        return child, read_fd

    def stop_robot(self, why: str) -> None:
        """Send the padded ``S`` on the port (the simulated robot died with the node)."""
        if self.port.startswith("epucksim://"):
            self.out(f"epuck-hil link: the link node {why}; the simulated robot ended with it")
            return
        try:
            send_emergency_stop(self.port, None)
        except Exception as err:
            self.out(f"epuck-hil link: the link node {why}; emergency stop FAILED on "
                     f"{self.port}: {err}")
            return
        self.stops_sent += 1
        self.out(f"epuck-hil link: the link node {why}; emergency stop sent on {self.port}")

    def _watch(self, child: subprocess.Popen[bytes], read_fd: int) -> str | None:
        """Follow one node until it exits (None) or must be killed (the reason).

        It sleeps until a heartbeat byte comes, the pipe closes (the node is gone: its end of
        the pipe closes with it) or the next check is due (:data:`HEARTBEAT_LOST_S` after the
        last byte, then every :data:`CHECK_S` while the node stays silent): a healthy node
        wakes it once per beat, not on a timer."""
        last = time.monotonic()
        limit = STARTUP_GRACE_S  # HEARTBEAT_DEAD_S from the first heartbeat on
        pipe_open = True
        while True:
            silent = time.monotonic() - last
            timeout = CHECK_S if silent >= HEARTBEAT_LOST_S or not pipe_open else \
                HEARTBEAT_LOST_S - silent + CHECK_S / 5
            if pipe_open:
                ready, _, _ = select.select([read_fd], [], [], timeout)
            else:  # the node closed the pipe (it is exiting): wait for its exit, not the fd
                with contextlib.suppress(subprocess.TimeoutExpired):
                    child.wait(timeout)
                ready = []
            if ready:
                try:
                    data = os.read(read_fd, 4096)
                except OSError:
                    data = b""
                if data:
                    last = time.monotonic()
                    limit = HEARTBEAT_DEAD_S
                else:
                    pipe_open = False
            if child.poll() is not None:
                return None
            if self._signal is not None:  # the node is stopping the robot on SIGTERM: let it
                waited = time.monotonic() - self._signal_t
                if waited > STOP_GRACE_S:
                    name = signal.Signals(self._signal).name
                    return f"had not exited {waited:.1f} s after {name}"
                continue
            silent = time.monotonic() - last
            if silent > HEARTBEAT_LOST_S and (process_stopped(child.pid)
                                               or silent > limit):
                return f"sent no heartbeat for {silent:.1f} s (frozen)"

    def run(self) -> int:
        """Start, watch and restart the node until it ends by itself or a signal ends us."""
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        backoff = FIRST_BACKOFF_S
        try:
            while True:
                child, read_fd = self._start()
                self._child = child
                if self._signal is not None:  # it came while the node was starting: pass it on
                    with contextlib.suppress(ProcessLookupError):
                        child.send_signal(signal.SIGTERM)
                started = time.monotonic()
                try:
                    why = self._watch(child, read_fd)
                finally:
                    os.close(read_fd)
                if why is not None:
                    with contextlib.suppress(ProcessLookupError):
                        child.kill()  # SIGKILL also ends a stopped process
                    child.wait()  # its exit releases the port's lock
                    self.stop_robot(why + ": killed it")
                    if self._signal is not None:
                        return 130
                else:
                    code = child.wait()
                    if self._signal is not None:
                        return 130  # interrupted (a node still starting dies by the SIGTERM)
                    if code >= 0:
                        return code  # done, or a port that cannot be opened: no restart
                    self.stop_robot(f"was killed by {signal.Signals(-code).name}")
                if self._signal is not None:
                    return 130
                if self.max_restarts is not None and self.restarts >= self.max_restarts:
                    return 1
                if time.monotonic() - started > 4 * MAX_BACKOFF_S:
                    backoff = FIRST_BACKOFF_S  # it ran well for a while: start over
                self.out(f"epuck-hil link: restarting the link node in {backoff:g} s")
                deadline = time.monotonic() + backoff
                while time.monotonic() < deadline and self._signal is None:
                    time.sleep(0.05)
                if self._signal is not None:
                    return 130
                backoff = min(MAX_BACKOFF_S, backoff * 2)
                self.restarts += 1
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

