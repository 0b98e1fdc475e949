"""Demonstrations: built-ins, loaders, validation errors, resampling."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from learner.demos import (
    BUILTIN_DEMOS,
    Demonstration,
    builtin_demo,
    load_demonstration,
    path_length,
    resample_arc_length,
    resample_batch,
    resolve_demonstration,
)
from learner.errors import DemoFormatError, LearnerInputError


def test_builtin_geometry():
    sine = builtin_demo("sine")
    assert np.allclose(sine.start, [0, 0]) and np.allclose(sine.goal, [2 * math.pi, 0])
    assert sine.length == pytest.approx(7.640, abs=1e-3)
    assert sine.arena_bounds.tolist() == [[-0.5, 6.8], [-2.0, 2.0]]
    for name in BUILTIN_DEMOS:
        demo = builtin_demo(name)
        assert 6.0 <= demo.length <= 8.0, name
        assert np.abs(demo.points[:, 1]).max() <= 1.5 + 1e-9
        lo, hi = demo.arena_bounds[:, 0], demo.arena_bounds[:, 1]
        assert (demo.points >= lo).all() and (demo.points <= hi).all()


def test_unknown_builtin():
    with pytest.raises(DemoFormatError, match="unknown built-in"):
        builtin_demo("zigzag")


def test_csv_with_header_and_comments(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("# recorded by hand\nx,y\n0,0\n1, 1  # a comment\n\n2,0\n")
    demo = load_demonstration(f)
    assert demo.points.tolist() == [[0, 0], [1, 1], [2, 0]]
    assert demo.name == "d"


def test_csv_three_dimensions(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("0,0,0\n1,1,1\n")
    assert load_demonstration(f).dim == 3


def test_json(tmp_path):
    f = tmp_path / "d.json"
    f.write_text(json.dumps({"points": [[0, 0], [1, 2], [3, 1]], "units": "cm"}))
    demo = load_demonstration(f)
    assert demo.units == "cm" and demo.points.shape == (3, 2)


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("", "empty file"),
        ("# only a comment\n\n", "empty file"),
        ("x,y\n", "no points"),
        ("1,2\n", "only one point"),
        ("1,2\n1,2\n1,2\n", "same point"),
        ("0,0\n1e-320,0\n", r"span 1e-320, too little for a path"),  # (sub-goals came out NaN)
        ("1e6,0\n1e6,1e-4\n", r"span 0\.0001, too little for a path \(at least 0\.001\)"),
        ("0,0\n1,abc\n", r"d\.csv line 2: 'abc' is not a number"),
        ("0,0\n1,nan\n", r"line 2: 'nan' is not finite"),
        ("0,0\n1,inf\n", r"line 2: 'inf' is not finite"),
        ("0,0\n1,1\n2,2,2\n", r"line 3: 3 values, expected 2 as on line 1"),
        ("x,y\n0,0\n1,\n", r"line 3: empty field"),
    ],
)
def test_csv_errors(tmp_path, text, pattern):
    f = tmp_path / "d.csv"
    f.write_text(text)
    with pytest.raises(DemoFormatError, match=pattern) as info:
        load_demonstration(f)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, LearnerInputError)


@pytest.mark.parametrize(
    ("doc", "pattern"),
    [
        ("{", "line 1: not valid JSON"),
        ("[]", "expected an object"),
        ('{"points": []}', "empty"),
        ('{"points": [[0, 0]]}', "only one point"),
        ('{"points": [[0, 0], [0, 0]]}', "same point"),
        ('{"points": [[0, 0], [1, "a"]]}', r"points\[1\]\[1\]: 'a' is not a number"),
        ('{"points": [[0, 0], [1, 2, 3]]}', r"points\[1\]: 3 values, expected 2"),
        ('{"points": [[0, 0], [1, NaN]]}', r"points\[1\]\[1\]: nan is not finite"),
        ('{"points": [[0, 0], [1, 1]], "units": 3}', "units"),
    ],
)
def test_json_errors(tmp_path, doc, pattern):
    f = tmp_path / "d.json"
    f.write_text(doc)
    with pytest.raises(DemoFormatError, match=pattern):
        load_demonstration(f)


def test_missing_file_names_it():
    with pytest.raises(DemoFormatError, match=r"nonexistent\.csv: no such file"):
        load_demonstration("/nonexistent.csv")
    with pytest.raises(DemoFormatError):
        resolve_demonstration("/nonexistent.csv")


def test_huge_file_loads_fast(tmp_path):
    n = 1_000_000
    x = np.linspace(0, 2 * np.pi, n)
    f = tmp_path / "big.csv"
    np.savetxt(
        f, np.column_stack((x, np.sin(x))), delimiter=",", fmt="%.9f", header="x,y", comments=""
    )
    demo = load_demonstration(f)
    assert demo.points.shape == (n, 2)
    r = resample_arc_length(demo.points, 100)
    assert r.shape == (100, 2)
    assert demo.length == pytest.approx(7.6404, abs=1e-3)


def test_resample_arc_length_spacing_and_endpoints():
    pts = np.array([[0, 0], [1, 0], [1, 0], [1, 3]], dtype=float)  # a repeated point inside
    r = resample_arc_length(pts, 5)
    assert np.allclose(r, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]])
    assert path_length(r) == pytest.approx(4.0)


def test_resample_batch_matches_single():
    rng = np.random.default_rng(1)
    paths = np.cumsum(rng.normal(size=(4, 30, 2)), axis=1)
    batch = resample_batch(paths, 57)
    for p, b in zip(paths, batch, strict=True):
        assert np.allclose(resample_arc_length(p, 57), b)


def test_demonstration_validates_arrays():
    with pytest.raises(DemoFormatError, match="at least 2 coordinates"):
        Demonstration(np.zeros((3, 1)))
    with pytest.raises(DemoFormatError, match="not finite"):
        Demonstration(np.array([[0, 0], [np.inf, 1]]))
