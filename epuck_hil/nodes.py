"""What the daemon's nodes share: knowing when the supervisor that started them is gone."""

from __future__ import annotations

import os


def parent_gone(parent_pid: int | None) -> bool:
    """True once the process ``parent_pid`` that started this node is gone (we were re-parented);
    always False without one (a node started by hand)."""
    return parent_pid is not None and os.getppid() != parent_pid
