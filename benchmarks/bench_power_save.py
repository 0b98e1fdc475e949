"""The e-puck1 power-save effect and the link's answers to it, on the sine job, side by side.

Every D re-arms the e-puck1 motors' power-save cycle below 601 steps/s, delaying the next step
by 1.5–18.5 ms; the simulator models it (``power_save`` option, on by default). For each seed
this runs ``epuck-hil run --demo sine`` on ``epucksim://`` with the model off (the ideal robot),
and with it on under each ``LinkSettings.power_save`` answer (``off``: a D every cycle;
``rate``, the default at 10 Hz: at most ``power_save_rate_hz`` Ds per second), and prints the
executed fitness.
The daemon's nodes are processes of their own; the answer reaches the link node through a
``sitecustomize`` module on ``PYTHONPATH`` that sets the setting's default (no CLI flag for
it). Run: ``.venv/bin/python benchmarks/bench_power_save.py [--seeds N]``.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

SITECUSTOMIZE = '''
import firmware_protocol.link as _link

_init = _link.EpuckLink.__init__


def _with_answer(self, url, settings=None, **changes):
    changes.setdefault("power_save", {answer!r})
    changes.setdefault("power_save_rate_hz", {rate!r})
    _init(self, url, settings, **changes)


_link.EpuckLink.__init__ = _with_answer
'''
CASES = [  # (label, simulator power_save, answer, rate)
    ("model off, D every cycle", 0, "off", 0.0),
    ("model on, D every cycle", 1, "off", 0.0),
    ("model on, rate 10 Hz", 1, "rate", 10.0),
    ("model on, rate 5 Hz", 1, "rate", 5.0),
]


def executed_fitness(seed: int, power_save: int, answer: str, rate: float,
                     work: Path) -> float:
    """One ``epuck-hil run --demo sine``: its executed fitness."""
    site = work / f"site-{answer}-{rate:g}"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(
        SITECUSTOMIZE.format(answer=answer, rate=rate or 5.0))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), *filter(None, [os.environ.get("PYTHONPATH")])])}
    port = f"epucksim://?power_save={power_save}&seed={seed}"
    result = subprocess.run(
        [sys.executable, "-m", "epuck_hil", "run", "--demo", "sine", "--seed", str(seed),
         "--port", port, "--quiet", "--log-dir", str(work / "logs")],
        env=env, capture_output=True, text=True, timeout=600, check=False)
    match = re.search(r"executed fitness ([0-9.]+)", result.stdout + result.stderr)
    if match is None:
        raise RuntimeError(f"no executed fitness in: {result.stdout}{result.stderr}")
    return float(match.group(1))


def main(argv: Sequence[str] | None = None) -> int:
    """Print the executed fitness of each case, per seed and as a mean."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args(argv)
    seeds = list(range(args.seeds))
    print(f"epuck-hil run --demo sine on epucksim:// (e-puck1), seeds {seeds}: executed fitness")
    print(f"{'case':28} " + " ".join(f"{'seed ' + str(s):>7}" for s in seeds) + f" {'mean':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for label, power_save, answer, rate in CASES:
            values = [executed_fitness(seed, power_save, answer, rate, work)
                      for seed in seeds]
            print(f"{label:28} " + " ".join(f"{v:7.3f}" for v in values)
                  + f" {statistics.mean(values):7.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
