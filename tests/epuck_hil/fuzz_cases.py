"""Hypothesis strategies and runners for fuzzing the CLI: argument lists, demonstration files and
arena files. Shared by ``tests/epuck_hil/test_cli_fuzz.py`` (a few hundred cases) and
``benchmarks/fuzz_cli.py`` (≥ 10 000 each).

Every case goes through :func:`epuck_hil.cli.main` in the process; what may come out is an exit
code in :data:`EXIT_CODES` (argparse's ``SystemExit`` included), never another exception.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

from hypothesis import strategies as st

from epuck_hil import cli

EXIT_CODES = frozenset({0, 1, 2, 3, 130})
"""The design's exit codes."""

TINY = ["--generations", "1", "--population", "6", "--selected", "3", "--quiet"]
"""Learner sizes where only the input handling matters."""

NUMBER_TEXTS = st.one_of(
    st.sampled_from(["0", "-0", "-1", "1", "nan", "-nan", "inf", "-inf", "1e308", "1e400",
                     "-1e400", "0x10", "1_000", " 3 ", "", "1.5", "2**8", "+5", "٣", "1e-320"]),
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=12),
)
"""What a user may type where a number is expected."""

NAME_TEXTS = st.one_of(
    st.sampled_from(["epuck", "a/b", "", "**", "$x", "a b", "@admin", "é", "r" * 300, "-x",
                     "..", "a.b-c_d"]),
    st.text(max_size=70),
)
"""What a user may type where a robot name is expected."""

PATH_TEXTS = st.sampled_from(["/proc/self", "/dev/null", "/nonexistent/x", "README.md",
                              "README.md/x", "", ".", "/", "logs"])
"""Folders and files, good and bad (relative to the repository)."""

NUMERIC_OPTIONS = {
    "run": ["--rate", "--command-timeout", "--max-speed", "--reconnect-budget", "--scale",
            "--seed", "--generations", "--population", "--selected", "--log-split-minutes"],
    "link": ["--rate", "--command-timeout", "--max-speed", "--reconnect-budget"],
    "replay": ["--speed", "--wait-timeout", "--rate", "--settle"],
    "plot": ["--dpi"],
}
"""Options taking a number, per command."""


@st.composite
def argument_lists(draw: Any) -> list[str]:
    """An argv for one command: a few of its number, name and folder options with drawn values."""
    command = draw(st.sampled_from(sorted(NUMERIC_OPTIONS)))
    argv = [command]
    if command in ("replay", "plot"):
        argv.append("x.mcap")
    if command == "plot":
        argv += ["-o", "x.png"]
    for option in draw(st.lists(st.sampled_from(NUMERIC_OPTIONS[command]), max_size=3)):
        argv += [option, draw(NUMBER_TEXTS)]
    if command in ("run", "link", "replay") and draw(st.booleans()):
        argv += ["--robot", draw(NAME_TEXTS)]
    if command == "run" and draw(st.booleans()):
        argv += ["--log-dir", draw(PATH_TEXTS)]
    return argv


def parse_only(argv: list[str]) -> tuple[int, str]:
    """Parse ``argv`` with the CLI's parser (nothing runs): (0 or argparse's code, stderr)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            cli.build_parser().parse_args(argv)
        except SystemExit as exit_:
            return int(exit_.code or 0), err.getvalue()
    return 0, err.getvalue()


def run_main(argv: list[str]) -> tuple[int, str, str]:
    """``cli.main(argv)`` in the process: (exit code, stdout, stderr); other exceptions escape."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as exit_:
            code = int(exit_.code or 0)
    return code, out.getvalue(), err.getvalue()


FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)


def _json_value(depth: int) -> Any:
    leaves = st.one_of(st.none(), st.booleans(), ANY_FLOAT, st.integers(), st.text(max_size=5))
    return st.recursive(leaves, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(st.text(max_size=6),
                                                                        inner, max_size=3)),
                        max_leaves=depth)


def _dump(value: Any) -> str:
    return json.dumps(value, allow_nan=True)


def demonstration_texts(coordinate: Any = FINITE, depth: int = 20, max_dims: int = 2) -> Any:
    """(suffix, text) of a demonstration file: near-valid CSV and JSON, and noise; points of 1 to
    ``max_dims`` coordinates."""
    point = st.lists(coordinate, min_size=1, max_size=max_dims)
    points = st.lists(point, max_size=12)
    csv_rows = points.map(lambda ps: "\n".join(",".join(repr(v) for v in p) for p in ps))
    csv = st.one_of(csv_rows, csv_rows.map(lambda t: "x,y\n# a comment\n" + t),
                    st.text(max_size=80))
    as_json = st.one_of(
        points.map(lambda ps: _dump({"points": ps})),
        st.tuples(points, st.sampled_from(["m", "cm", "mm", "ft", 5, None])).map(
            lambda pu: _dump({"points": pu[0], "units": pu[1]})),
        _json_value(depth).map(_dump),
        st.text(max_size=80),
    )
    return st.one_of(st.tuples(st.just(".csv"), csv), st.tuples(st.just(".json"), as_json))


def arena_texts(coordinate: Any = FINITE) -> Any:
    """The text of an arena TOML file: drawn bounds and obstacles, and noise."""
    pair = st.lists(coordinate, min_size=2, max_size=2)

    def toml_number(v: float) -> str:
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)

    def toml_list(values: list[float]) -> str:
        return "[" + ", ".join(toml_number(v) for v in values) + "]"

    bounds = st.lists(pair, min_size=0, max_size=3).map(
        lambda b: "bounds = [" + ", ".join(toml_list(p) for p in b) + "]\n")
    circle = st.tuples(pair, coordinate).map(
        lambda c: f"[[obstacles]]\ncircle = {{ center = {toml_list(c[0])}, "
                  f"radius = {toml_number(c[1])} }}\n")
    box = st.tuples(pair, pair).map(
        lambda b: f"[[obstacles]]\nbox = {{ min = {toml_list(b[0])}, max = {toml_list(b[1])} }}\n")
    polygon = st.lists(pair, max_size=5).map(
        lambda ps: "[[obstacles]]\npolygon = [" + ", ".join(toml_list(p) for p in ps) + "]\n")
    document = st.tuples(bounds, st.lists(st.one_of(circle, box, polygon), max_size=3)).map(
        lambda d: d[0] + "".join(d[1]))
    return st.one_of(document, st.text(max_size=80))


def learn_with_demo(tmp: Path, suffix: str, text: str) -> tuple[int, str, str]:
    """``learn --demo FILE`` (tiny sizes) on a demonstration file holding ``text``."""
    path = tmp / f"demo{suffix}"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    return run_main(["learn", "--demo", str(path), *TINY])


def learn_with_arena(tmp: Path, text: str) -> tuple[int, str, str]:
    """``learn --demo sine --arena FILE`` (tiny sizes) on an arena file holding ``text``."""
    path = tmp / "arena.toml"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    return run_main(["learn", "--demo", "sine", "--arena", str(path), *TINY])
