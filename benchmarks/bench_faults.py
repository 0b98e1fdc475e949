"""A faulty link against a clean one: executed fitness of the same job, runs alternating.

Run: ``.venv/bin/python benchmarks/bench_faults.py [--pairs 5] [--faults drop=0.05&corrupt=0.01]``.

Each pair runs ``epuck-hil run --demo sine --seed 1`` (small EDA: the same learned path every
time) once on a clean ``epucksim://`` and once with the fault options, in alternating order, and
reads the executed fitness from the run's last line on stdout. One run's executed fitness moves by
±0.02 from run to run on a clean link (the closed loop's timing), so the figure is the difference
of the medians over the pairs. Target (``docs/faults.md``): 5 % of replies dropped and 1 % of bytes
corrupted cost at most 0.02 of the clean run's executed fitness.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EDA = ("--generations", "3", "--population", "20", "--seed", "1")
TARGET = 0.02
RESULT = re.compile(r"executed fitness ([0-9.]+), .* outcome (\w+)")


def executed_fitness(port: str) -> tuple[float, str]:
    """Run the sine job on ``port``; its executed fitness and outcome."""
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as logs:
        proc = subprocess.run([sys.executable, "-m", "epuck_hil", "run", "--port", port,
                               "--demo", "sine", *EDA, "--log-dir", logs, "--quiet"],
                              cwd=REPO, capture_output=True, text=True, timeout=600,
                              check=False)
    found = RESULT.search(proc.stdout)
    if found is None:
        raise SystemExit(f"bench_faults: no result from {port} (exit {proc.returncode}): "
                         f"{proc.stderr.strip().splitlines()[-1:]}")
    return float(found.group(1)), found.group(2)


def main() -> int:
    """Print each pair and the medians' difference against the target."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--faults", default="drop=0.05&corrupt=0.01")
    args = parser.parse_args()
    clean_port, faulty_port = "epucksim://", f"epucksim://?{args.faults}"
    print(f"# bench_faults, load {os.getloadavg()[0]:.1f}; faults {args.faults}")
    clean: list[float] = []
    faulty: list[float] = []
    for pair in range(args.pairs):
        order = [(clean_port, clean), (faulty_port, faulty)]
        for port, into in order if pair % 2 == 0 else order[::-1]:
            fitness, outcome = executed_fitness(port)
            into.append(fitness)
            print(f"pair {pair + 1}: {'clean' if into is clean else 'faulty'} "
                  f"{fitness:.4f} {outcome}")
    difference = statistics.median(clean) - statistics.median(faulty)
    verdict = "met" if difference <= TARGET else "MISSED"
    print(f"clean median {statistics.median(clean):.4f} (range {min(clean):.4f}–"
          f"{max(clean):.4f}), faulty median {statistics.median(faulty):.4f} (range "
          f"{min(faulty):.4f}–{max(faulty):.4f}); cost {difference:+.4f} ≤ {TARGET}: {verdict}; "
          f"load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
