"""What the daemon's nodes and their watchers share: is the parent gone, is a process stopped, how
long a control loop may stand still."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PROGRESS_LOST_S = 10.0
"""The link node's cycle counter standing still this long: its control loop is wedged (longer
than any handshake or retried request of the link takes). The supervisor then kills the node;
the node itself stops feeding its local watchdog, which then does the same."""


def parent_gone(parent_pid: int | None) -> bool:
    """True once the process ``parent_pid`` that started this node is gone (we were re-parented);
    always False without one (a node started by hand)."""
    return parent_pid is not None and os.getppid() != parent_pid


def process_stopped(pid: int) -> bool:
    """True if ``pid`` is stopped (``T``/``t`` in ``/proc/<pid>/stat``: SIGSTOP, a tracer)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    fields = stat.rpartition(")")[2].split()
    return bool(fields) and fields[0] in ("T", "t")


def to_stdout(text: str) -> None:
    """A result line on stdout, flushed at once."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def to_stderr(text: str) -> None:
    """A progress or diagnostic line on stderr (stdout stays free for results), flushed."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()
