"""Message catalogue: round trips, every rejection, agreement with the published schemas."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from epuck_hil import messages as m

SAMPLES: dict[str, Any] = {
    "link/status": m.LinkStatus(
        connected=True, port="epucksim://", dialect="epuck1", firmware="asercom 1.2.2",
        retries=1, timeouts=0, reconnects=0, resyncs=2, transactions=100, state="connected",
        t_ns=1_700_000_000_000_000_000,
    ),
    "link/encoders": m.Encoders(t_ns=5, seq=0, left=-70000, right=70000, raw_left=4464,
                                raw_right=4464),
    "link/wire": m.Wire(t_ns=5, tx="Q\\r", rx="q,1,2\\r\\n", rtt_ms=12.5, retries=0, ok=True),
    "cmd/wheels": m.WheelCommand(t_ns=5, seq=3, left=500.0, right=-1100.0),
    "job/request": m.JobRequest(
        job="job-1",
        demonstrations=[m.DemoSpec(name="sine"),
                        m.DemoSpec(name="mine", points=[[0.0, 0.0], [1.0, 2.5]], units="cm")],
        arena={"bounds": [[0, 1], [0, 1]], "obstacles": []}, parameters={"population": 40},
        scale=0.05, seed=7, mode="paper",
    ),
    "learner/generation": m.Generation(job="job-1", generation=3, best=0.91, mean_selected=0.8,
                                       mean_population=0.5, area_fraction=0.2, elapsed_ms=31.0),
    "learner/result": m.LearnerResult(job="job-1", path=[[0.0, 0.0], [0.5, 1.0], [1.0, 0.0]],
                                      fitness=0.93, generations=20, parameters={"mode": "paper"},
                                      seed=7, mean_distance=0.07),
    "exec/pose": m.Pose(t_ns=5, x=0.1, y=-0.2, theta=3.1),
    "exec/result": m.ExecResult(job="job-1", executed_path=[[0.0, 0.0], [0.3, 0.1]],
                                fitness=0.95, final_error_m=0.004, duration_s=12.0,
                                outcome="reached"),
    "fault": m.Fault(source="link", kind="timeout", detail="no reply to Q", t_ns=5),
    "job/cancel": m.JobCancel(job="job-1", t_ns=5),
    "link/heartbeat": m.Heartbeat(t_ns=5, cycles=12, state="connected"),
}


def test_an_aborted_result_has_null_numbers_and_a_reason() -> None:
    """exec/result of a job that did not reach the goal: no sentinel numbers, a detail."""
    msg = m.ExecResult(job="j", executed_path=[], fitness=None, final_error_m=None,
                       duration_s=1.5, outcome="aborted", detail="stopped by SIGINT")
    obj = json.loads(m.encode(msg))
    assert obj["fitness"] is None and obj["final_error_m"] is None
    jsonschema.validate(obj, m.SCHEMAS["epuck_hil.ExecResult"])
    assert m.decode(m.ExecResult, m.encode(msg)) == msg


def test_every_key_has_a_sample_and_a_schema() -> None:
    assert set(SAMPLES) == set(m.KEYS)
    for suffix, cls in m.KEYS.items():
        name = f"epuck_hil.{cls.__name__}"
        assert m.SCHEMAS[name]["title"] == name
        assert m.schema_name(cls) == name
        jsonschema.Draft202012Validator.check_schema(m.SCHEMAS[name])
        assert m.type_for(suffix) is cls
        assert m.type_for(name) is cls
        assert m.type_for(cls.__name__) is cls
        assert m.type_for(f"epuck/r2/{suffix}") is cls


@pytest.mark.parametrize("suffix", sorted(SAMPLES))
def test_round_trip(suffix: str) -> None:
    msg = SAMPLES[suffix]
    data = m.encode(msg)
    assert data == json.dumps(json.loads(data), separators=(",", ":")).encode()  # compact
    assert m.decode(suffix, data) == msg
    assert m.decode(type(msg), data) == msg
    schema = m.SCHEMAS[m.schema_name(type(msg))]
    jsonschema.validate(json.loads(data), schema, cls=jsonschema.Draft202012Validator)


def test_encode_is_utf8_and_converts_tuples_and_numpy_like() -> None:
    class FakeScalar:
        def tolist(self) -> float:
            return 2.5

    msg = m.LearnerResult(job="é", path=[(0, 1), (FakeScalar(), 2)],  # type: ignore[list-item]
                          fitness=1, generations=1, parameters={}, seed=0, mean_distance=0)
    data = m.encode(msg)
    assert "é".encode() in data
    assert json.loads(data)["path"] == [[0, 1], [2.5, 2]]


def test_key_builders() -> None:
    assert m.key("epuck", "cmd/wheels") == "epuck/epuck/cmd/wheels"
    assert m.split_key("epuck/r1/link/status") == ("r1", "link/status")
    assert m.split_key("other/r1/x") is None
    for bad in ("", "a/b", "r*", "r$", "a b"):
        with pytest.raises(ValueError):
            m.key(bad, "fault")
    with pytest.raises(m.MessageError):
        m.type_for("no/such/key")


def _wheels(**fields: Any) -> bytes:
    obj: dict[str, Any] = {"t_ns": 1, "seq": 0, "left": 1.0, "right": 2.0}
    obj.update(fields)
    return json.dumps({k: v for k, v in obj.items() if v is not _DROP}).encode()


_DROP = object()


@pytest.mark.parametrize(
    ("data", "field", "text"),
    [
        (b"{", "", "malformed JSON"),
        (b"", "", "malformed JSON"),
        (b"\xff\xfe", "", "not UTF-8"),
        (b"[1, 2]", "", "expected object"),
        (b'{"t_ns":1,"seq":0,"left":NaN,"right":1}', "left", "non-finite"),
        (b'{"t_ns":1,"seq":0,"left":1,"right":Infinity}', "right", "non-finite"),
        (b'{"t_ns":1,"seq":0,"left":-Infinity,"right":1}', "left", "non-finite"),
        (b'{"t_ns":1,"seq":0,"left":1e999,"right":1}', "left", "non-finite"),
        (_wheels(right=_DROP), "right", "missing field"),
        (_wheels(speed=3), "speed", "unknown field"),
        (_wheels(left="fast"), "left", "expected number"),
        (_wheels(left=True), "left", "expected number"),
        (_wheels(t_ns=True), "t_ns", "expected integer"),
        (_wheels(t_ns=1.5), "t_ns", "expected integer"),
        (_wheels(t_ns="1"), "t_ns", "expected integer"),
        (_wheels(seq=-1), "seq", "minimum"),
        (_wheels(left=None), "left", "expected number"),
        (_wheels(left=[1]), "left", "expected number"),
    ],
)
def test_rejections_name_the_field(data: bytes, field: str, text: str) -> None:
    with pytest.raises(m.MessageError) as info:
        m.decode("cmd/wheels", data)
    assert info.value.field == field
    assert text in str(info.value)
    assert "WheelCommand" in str(info.value)
    assert isinstance(info.value, ValueError)


def test_integer_valued_float_counts_as_integer_like_json_schema() -> None:
    assert m.decode("cmd/wheels", _wheels(t_ns=3.0)).t_ns == 3


def test_nested_and_cross_field_rejections() -> None:
    good = json.loads(m.encode(SAMPLES["job/request"]))

    def bad(path: str, **changes: Any) -> m.MessageError:
        obj = json.loads(json.dumps(good))
        obj.update(changes)
        with pytest.raises(m.MessageError) as info:
            m.decode("job/request", json.dumps(obj).encode())
        assert info.value.field == path, str(info.value)
        return info.value

    bad("demonstrations[0].name", demonstrations=[{}])
    bad("demonstrations[0].name", demonstrations=[{"name": None, "points": None}])
    bad("demonstrations[1].points[1][0]",
        demonstrations=[{"name": "a"}, {"points": [[0, 0], ["x", 1]]}])
    bad("demonstrations[0].colour", demonstrations=[{"name": "a", "colour": "red"}])
    bad("demonstrations", demonstrations=[])
    bad("mode", mode="fast")
    bad("scale", scale=0)
    bad("arena", arena=[1])
    bad("parameters", parameters=None)
    assert m.decode("job/request", json.dumps({**good, "arena": None}).encode()).arena is None


def test_non_finite_inside_free_objects_is_rejected() -> None:
    data = m.encode(SAMPLES["learner/result"]).replace(b'"paper"', b"NaN")
    with pytest.raises(m.MessageError) as info:
        m.decode("learner/result", data)
    assert info.value.field == "parameters.mode"


def test_encode_validates() -> None:
    with pytest.raises(m.MessageError) as info:
        m.encode(m.WheelCommand(t_ns=1, seq=0, left=math.nan, right=0))
    assert info.value.field == "left"
    with pytest.raises(m.MessageError) as info:
        m.encode(m.Pose(t_ns="now", x=0, y=0, theta=0))  # type: ignore[arg-type]
    assert info.value.field == "t_ns"
    with pytest.raises(m.MessageError):
        m.encode({"t_ns": 1})


def test_publish_time() -> None:
    assert m.publish_time_ns(SAMPLES["exec/pose"]) == 5
    assert m.publish_time_ns(SAMPLES["learner/result"]) is None


# ---------------------------------------------------- agreement with jsonschema (hypothesis)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
json_scalars = (
    st.none() | st.booleans() | st.integers(-(2**63), 2**63) | finite | st.text(max_size=8)
)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                 max_size=3),
    max_leaves=8,
)


def _strategy_for(tp: Any, meta: dict[str, Any]) -> st.SearchStrategy[Any]:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, __import__("types").UnionType):
        inner = next(a for a in args if a is not type(None))
        return st.none() | _strategy_for(inner, meta)
    if "enum" in meta:
        return st.sampled_from(meta["enum"])
    if tp is bool:
        return st.booleans()
    if tp is int:
        return st.integers(min_value=meta.get("minimum", -(2**63)), max_value=2**63)
    if tp is float:
        low = meta.get("exclusiveMinimum", meta.get("minimum"))
        if low is not None:
            return st.floats(min_value=low, exclude_min="exclusiveMinimum" in meta,
                             allow_nan=False, allow_infinity=False)
        return finite
    if tp is str:
        return st.text(max_size=10)
    if origin is list:
        return st.lists(_strategy_for(args[0], {}), min_size=meta.get("minItems", 0), max_size=3)
    if origin is dict:
        return st.dictionaries(st.text(max_size=5), json_values, max_size=3)
    if dataclasses.is_dataclass(tp):
        return _dict_strategy(tp)
    raise AssertionError(tp)


def _dict_strategy(cls: type) -> st.SearchStrategy[dict[str, Any]]:
    hints = typing.get_type_hints(cls)
    fields = {f.name: _strategy_for(hints[f.name], dict(f.metadata)) for f in
              dataclasses.fields(cls)}
    strategy = st.fixed_dictionaries(fields)
    if cls is m.DemoSpec:
        strategy = st.one_of(
            st.fixed_dictionaries({"name": st.text(max_size=5)}),
            st.fixed_dictionaries({"points": fields["points"].filter(lambda p: p is not None)},
                                  optional={"units": st.text(max_size=3)}),
        )
    return strategy


def _accepts_ours(cls: type, obj: Any) -> bool:
    try:
        m.decode(cls, json.dumps(obj).encode())
    except m.MessageError:
        return False
    return True


CLASSES = list(m.KEYS.values())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_valid_instances_agree_with_jsonschema(data: st.DataObject) -> None:
    cls = data.draw(st.sampled_from(CLASSES))
    obj = data.draw(_dict_strategy(cls))
    schema = m.SCHEMAS[m.schema_name(cls)]
    assert jsonschema.Draft202012Validator(schema).is_valid(obj)
    msg = m.decode(cls, json.dumps(obj).encode())
    again = json.loads(m.encode(msg))
    assert jsonschema.Draft202012Validator(schema).is_valid(again)
    assert m.decode(cls, m.encode(msg)) == msg


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_mutated_instances_agree_with_jsonschema(data: st.DataObject) -> None:
    cls = data.draw(st.sampled_from(CLASSES))
    obj = data.draw(_dict_strategy(cls))
    names = [f.name for f in dataclasses.fields(cls)]
    action = data.draw(st.sampled_from(["replace", "drop", "add"]))
    if action == "replace":
        obj[data.draw(st.sampled_from(names))] = data.draw(json_values)
    elif action == "drop":
        obj.pop(data.draw(st.sampled_from(names)), None)
    else:
        obj[data.draw(st.text(min_size=1, max_size=6))] = data.draw(json_values)
    schema = m.SCHEMAS[m.schema_name(cls)]
    assert jsonschema.Draft202012Validator(schema).is_valid(obj) == _accepts_ours(cls, obj), obj
