"""Shared fixtures of the firmware_protocol tests."""

from __future__ import annotations

import os

import pytest


@pytest.fixture
def real_robot_port() -> str:
    """The port of a real e-puck from ``EPUCK_HIL_PORT``; skips the test when unset."""
    port = os.environ.get("EPUCK_HIL_PORT")
    if not port:
        pytest.skip("EPUCK_HIL_PORT not set: no real robot")
    return port
