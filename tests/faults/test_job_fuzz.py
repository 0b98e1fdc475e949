"""Fuzzing ``job/request`` payloads at the learner node's boundary: every payload is a checked
job, or is refused with one line (:class:`MessageError` when it is no request, the learner's
input errors when it breaks a rule), never anything else. ``benchmarks/fuzz_jobs.py`` runs the
same strategy for ≥ 10 000 cases and against a live serving daemon."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from epuck_hil import messages
from epuck_hil.jobs import check_job
from learner.errors import LearnerInputError

NUMBERS = (st.integers(min_value=-(2**70), max_value=2**70)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.sampled_from([0, -1, 1, 1e-300, 1e300, 1e308, -1e308, 2**63, 2**64, 10**7]))
POINTS = st.lists(st.lists(NUMBERS, min_size=0, max_size=4), min_size=0, max_size=6)
ANY_JSON = st.recursive(
    st.none() | st.booleans() | NUMBERS | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                max_size=3),
    max_leaves=8)
DEMO = st.fixed_dictionaries({}, optional={
    "name": st.sampled_from(["sine", "inverse-w", "inverse-l", "figure-eight", ""]) | ANY_JSON,
    "points": POINTS | ANY_JSON,
    "units": st.sampled_from(["m", "cm", "mm", "unit", "parsec"]) | ANY_JSON,
})
ARENA = st.none() | st.fixed_dictionaries({"bounds": st.lists(POINTS.map(lambda p: p[:2]),
                                                               max_size=3) | ANY_JSON},
                                          optional={"obstacles": st.lists(st.fixed_dictionaries(
                                              {}, optional={"circle": ANY_JSON,
                                                            "box": ANY_JSON,
                                                            "polygon": POINTS}),
                                              max_size=3) | ANY_JSON})
PARAMETERS = st.dictionaries(
    st.sampled_from(["generations", "population", "selected", "max_iterations", "step",
                     "path_points", "resample_points", "weights", "mode", "warp"]),
    NUMBERS | ANY_JSON, max_size=4)
JOB_DOC = st.fixed_dictionaries({
    "job": st.text(max_size=10) | ANY_JSON,
    "demonstrations": st.lists(DEMO, max_size=3) | ANY_JSON,
    "arena": ARENA | ANY_JSON,
    "parameters": PARAMETERS | ANY_JSON,
    "scale": NUMBERS | ANY_JSON,
    "seed": NUMBERS | ANY_JSON,
    "mode": st.sampled_from(["paper", "improved", "turbo"]) | ANY_JSON,
}, optional={"robot_radius_m": NUMBERS | ANY_JSON, "extra": ANY_JSON})
"""Job documents with every field drawn from good values, bad values and any JSON."""

VALID_JOB: dict[str, Any] = {
    "job": "fuzz", "demonstrations": [{"name": "sine"}], "arena": None,
    "parameters": {"generations": 2, "population": 10, "selected": 5}, "scale": 0.05, "seed": 0,
    "mode": "improved"}


@st.composite
def mutated_job(draw: st.DrawFn) -> dict[str, Any]:
    """A valid job with one or two fields replaced by drawn values (most near the boundary)."""
    doc = dict(VALID_JOB)
    for name in draw(st.lists(st.sampled_from([*VALID_JOB, "robot_radius_m"]), min_size=1,
                              max_size=2, unique=True)):
        doc[name] = draw({"job": st.text(max_size=10), "demonstrations": st.lists(DEMO,
                                                                                   max_size=2),
                          "arena": ARENA, "parameters": PARAMETERS, "scale": NUMBERS,
                          "seed": NUMBERS, "mode": st.sampled_from(["paper", "improved", "x"]),
                          "robot_radius_m": NUMBERS}[name])
    return doc


JOBS = JOB_DOC | mutated_job()
"""What the fuzz draws: anything job-shaped, and valid jobs with a field or two broken."""


def payload_of(doc: Any) -> bytes:
    """The bytes a publisher would send (non-finite numbers as JSON's NaN/Infinity)."""
    return json.dumps(doc).encode()


def boundary(data: bytes) -> str:
    """What the learner node does with one ``job/request`` payload before learning: decode
    (the bus), then check (the node). Returns ``job``, ``malformed`` or ``refused``; any other
    exception propagates and fails the caller."""
    try:
        request = messages.decode(messages.JobRequest, data)
    except messages.MessageError as err:
        assert "\n" not in str(err)
        return "malformed"
    try:
        job = check_job(request)
    except LearnerInputError as err:
        assert str(err) and "\n" not in str(err)
        return "refused"
    assert math.isfinite(job.request.scale) and 0 < job.request.scale <= 1000
    return "job"


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=JOBS)
def test_job_documents_are_jobs_or_refused_in_one_line(doc: dict[str, Any]) -> None:
    """Structured documents, fields good and bad: a job, or one line."""
    boundary(payload_of(doc))


def test_ragged_points_are_refused_naming_the_point() -> None:
    """Points of unequal lengths (found by the fuzz test above: numpy raised ValueError)."""
    doc = {**VALID_JOB, "demonstrations": [{"points": [[0, 0], [1, 1], []]}]}
    request = messages.decode(messages.JobRequest, payload_of(doc))
    with pytest.raises(LearnerInputError, match=r"demonstrations\[0\]\.points\[2\]: 0 coordinates"):
        check_job(request)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=80) | ANY_JSON.map(lambda v: json.dumps(v).encode()))
def test_job_payloads_of_any_bytes(data: bytes) -> None:
    """Any bytes on ``job/request``: malformed or refused, never a crash."""
    boundary(data)
