"""Fuzz the CLI: random argument lists, demonstration files and arena files, ≥ 10 000 each.

Every case runs through ``epuck_hil.cli.main`` in this process (arguments: the parser alone, since
a valid ``run`` would start a daemon). A case fails when it raises (a traceback for the user) or
ends with an exit code outside {0, 1, 2, 3, 130}. The address space is capped (``--memory-gb``),
so a case that would take the machine's memory ends as a ``MemoryError`` failure instead.
Prints, per kind, the exit codes seen and each distinct failure with its smallest example.

    .venv/bin/python benchmarks/fuzz_cli.py [--examples 10000] [--only arguments|demos|arenas]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hypothesis import HealthCheck, given, settings  # noqa: E402

from tests.epuck_hil import fuzz_cases as F  # noqa: E402

KINDS = ("arguments", "demos", "arenas")


def _run(kind: str, examples: int) -> tuple[Counter[int], dict[str, tuple[int, str]], float]:
    codes: Counter[int] = Counter()
    failures: dict[str, tuple[int, str]] = {}
    started = time.monotonic()

    def record(case: Any, call: Any) -> None:
        try:
            code = call()
        except BaseException as err:  # every escape is what we are counting
            if isinstance(err, KeyboardInterrupt):
                raise
            where = traceback.extract_tb(err.__traceback__)[-1]
            key = f"{type(err).__name__} at {Path(where.filename).name}:{where.lineno}: {err}"[:200]
            count, example = failures.get(key, (0, repr(case)))
            shorter = repr(case) if len(repr(case)) < len(example) else example
            failures[key] = (count + 1, shorter[:300])
            return
        codes[code] += 1
        if code not in F.EXIT_CODES:
            key = f"exit code {code}"
            count, example = failures.get(key, (0, repr(case)))
            failures[key] = (count + 1, example[:300])

    common = settings(max_examples=examples, deadline=None, database=None,
                      suppress_health_check=list(HealthCheck))
    if kind == "arguments":
        @common
        @given(F.argument_lists())
        def fuzz(argv: list[str]) -> None:
            record(argv, lambda: F.parse_only(argv)[0])
    elif kind == "demos":
        @common
        @given(F.demonstration_texts(coordinate=F.ANY_FLOAT, depth=200, max_dims=3))
        def fuzz(case: tuple[str, str]) -> None:
            with tempfile.TemporaryDirectory() as tmp:
                record(case, lambda: F.learn_with_demo(Path(tmp), *case)[0])
    else:
        @common
        @given(F.arena_texts(coordinate=F.ANY_FLOAT))
        def fuzz(text: str) -> None:
            with tempfile.TemporaryDirectory() as tmp:
                record(text, lambda: F.learn_with_arena(Path(tmp), text)[0])
    fuzz()
    return codes, failures, time.monotonic() - started


def main() -> int:
    """Run the fuzzers; exit 1 if any case failed."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=10_000, help="cases per kind")
    parser.add_argument("--only", choices=KINDS, action="append", help="one kind (repeatable)")
    parser.add_argument("--memory-gb", type=float, default=4.0, help="address-space cap")
    args = parser.parse_args()
    cap = int(args.memory_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    failed = False
    for kind in args.only or KINDS:
        codes, failures, elapsed = _run(kind, args.examples)
        total = sum(codes.values()) + sum(n for n, _ in failures.values())
        print(f"{kind}: {total} cases in {elapsed:.0f} s; exit codes "
              + ", ".join(f"{c}: {n}" for c, n in sorted(codes.items())))
        for key, (count, example) in sorted(failures.items(), key=lambda kv: -kv[1][0]):
            failed = True
            print(f"  FAIL ×{count}: {key}\n        e.g. {example}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
