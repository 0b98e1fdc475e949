"""Errors of the learner: bad input (exit code 2) or a planning failure (exit code 1)."""

from __future__ import annotations


class LearnerError(Exception):
    """Root of every error raised by learner."""


class LearnerInputError(LearnerError, ValueError):
    """A demonstration, arena or parameter that cannot be used (message names file/line/field)."""


class DemoFormatError(LearnerInputError):
    """A demonstration file or array that is not a valid path."""


class ArenaFormatError(LearnerInputError):
    """An arena file that is not valid, or start/goal not in free space."""


class ParameterError(LearnerInputError):
    """A learner parameter out of range or unknown."""


class PlanningError(LearnerError):
    """PRRT-Connect did not connect start and goal within its iteration cap."""


class NoRoomError(PlanningError):
    """No way from start to goal (or between two sub-goals) fits the robot's body: the message
    names the narrowest place."""
