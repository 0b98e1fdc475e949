"""Fuzzing the CLI (a few hundred cases each; ``benchmarks/fuzz_cli.py`` runs ≥ 10 000): random
arguments, demonstration files and arena files end in a design exit code, never a traceback."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings

from tests.epuck_hil import fuzz_cases as F

pytestmark = pytest.mark.timeout(300)

SETTINGS = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


@SETTINGS
@given(F.argument_lists())
def test_random_arguments_are_accepted_or_refused_in_one_line(argv: list[str]) -> None:
    code, err = F.parse_only(argv)
    assert code in (0, 2), (argv, code, err)
    if code == 2:
        assert len(err.strip().splitlines()) == 1, (argv, err)
        assert "Traceback" not in err


@settings(SETTINGS, max_examples=200)
@given(F.demonstration_texts())
def test_random_demonstration_files(case: tuple[str, str]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        code, _out, err = F.learn_with_demo(Path(tmp), *case)
    assert code in F.EXIT_CODES and "Traceback" not in err, (case, code, err)
    assert code == 0 or len(err.strip().splitlines()) == 1, (case, err)


@settings(SETTINGS, max_examples=200)
@given(F.arena_texts())
def test_random_arena_files(text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        code, _out, err = F.learn_with_arena(Path(tmp), text)
    assert code in F.EXIT_CODES and "Traceback" not in err, (text, code, err)


def test_a_deeply_nested_json_demonstration(tmp_path: Path) -> None:
    text = '{"points": ' + "[" * 100_000 + "]" * 100_000 + "}"
    code, _out, err = F.learn_with_demo(tmp_path, ".json", text)
    assert code == 2 and len(err.strip().splitlines()) == 1, err


def test_a_small_3d_demonstration(tmp_path: Path) -> None:
    code, _out, err = F.learn_with_demo(tmp_path, ".csv", "0,0,0\n0,5,0\n")
    assert code in (0, 2), err


def test_arena_bounds_of_1e308(tmp_path: Path) -> None:
    code, _out, err = F.learn_with_arena(tmp_path, "bounds = [[-1e308, 1e308], [-1e308, 1e308]]\n")
    assert code == 2 and "Traceback" not in err and "planner steps" in err, err


def test_a_demonstration_too_large_for_the_step(tmp_path: Path) -> None:
    """A demonstration 10^16 units wide would need more grid cells and sub-goals than memory
    holds: refused in one line naming the bounds, exit 2."""
    code, _out, err = F.learn_with_demo(tmp_path, ".csv", "0,1.9\n-1.07e16,0\n")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "planner steps" in err, err
