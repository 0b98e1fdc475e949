"""Random fault scenarios on the simulated e-puck: does the link's odometry end where the robot is?

Run: ``.venv/bin/python benchmarks/fuzz_odometry.py [--scenarios 80] [--seed 0] [--resets]``;
``… --opens 200 [--faults drop=0.05&corrupt=0.01]`` opens the link that many times per dialect on
a faulty line (zero latency) and counts the handshakes that fail.

Each scenario opens an ``epucksim://`` robot (either dialect, 0–40 ms latency and jitter, and by
chance replies dropped, bytes corrupted, a 0.1–3 s outage while driving, the power save off and,
with ``--resets``, a reset of the robot) and drives it for 6 s with ``drive_and_read`` at random
wheel speeds that change every 0.1–1 s, reconnecting after every ``LinkError`` as the link node
does. Then it stops the robot and compares the link's unwrapped counters with the simulator's
steps. A reset loses the steps between the last reading before it and the reset itself (no reply
carries them); for a reset the link noticed, that much is subtracted, so the figure is the error
the link could have avoided (an unnoticed reset counts whole).
A scenario fails beyond ``SLACK`` steps (the checker's slack and one step of counter phase);
one that cannot open the link (a handshake garbled or lost every try) is counted apart.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from multiprocessing import Pool
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SLACK = 4
DRIVE_S = 6.0


def _url(rng: random.Random, seed: int, resets: bool) -> str:
    """A random scenario's ``epucksim://`` URL."""
    latency = rng.choice([0, 5, 10, 20, 40])
    query: dict[str, Any] = {"dialect": rng.choice(["epuck1", "epuck2"]), "seed": seed,
                             "latency_ms": latency,
                             "jitter_ms": latency * rng.choice([0, 0.25, 0.5])}
    if rng.random() < 0.6:
        query["drop"] = rng.choice([0.01, 0.05, 0.1])
        query["corrupt"] = rng.choice([0, 0.005, 0.01, 0.02])
    if rng.random() < 0.6:
        query["disconnect_at"] = round(rng.uniform(0.3, 3.0), 2)
        query["reconnect_after"] = round(rng.uniform(0.1, 3.0), 2)
    if rng.random() < 0.3:
        query["power_save"] = 0
    if resets and rng.random() < 0.5:
        query["reset_at"] = round(rng.uniform(0.3, 4.0), 2)
    query["faults_from_motion"] = 1
    return (f"epucksim://fuzz-odometry-{seed}-{time.time_ns()}?"
            + "&".join(f"{k}={v}" for k, v in query.items()))


def scenario(seed: int, resets: bool) -> dict[str, Any]:
    """Run one scenario; its URL, the error beyond what a reset hides, and the link's counts."""
    from firmware_protocol.errors import LinkError
    from firmware_protocol.link import EpuckLink

    rng = random.Random(seed)
    url = _url(rng, seed, resets)
    noticed: list[Any] = []  # the link's ResetEvents
    link = EpuckLink(url, auto_reconnect=False, on_reset=noticed.append)
    try:
        link.open()
    except LinkError as err:
        return {"seed": seed, "url": url,
                "open_failed": str(err).splitlines()[0].replace(url, "")[:160]}
    sim = link.port.simulator
    reset: list[tuple[int, int]] = []  # the simulator's counters as each reset cleared them
    original_reset = sim._reset

    def on_reset(t: float, kind: str) -> None:
        reset.append(sim._counters_at(t))
        original_reset(t, kind)

    sim._reset = on_reset
    start, speeds, change_at = time.monotonic(), (0, 0), 0.0
    while (now := time.monotonic() - start) < DRIVE_S:
        if now >= change_at:
            speeds = (rng.randint(-1000, 1000), rng.randint(-1000, 1000))
            change_at = now + rng.uniform(0.1, 1.0)
        try:
            link.drive_and_read(*speeds)
        except LinkError:
            _reconnect(link)
        time.sleep(rng.choice([0.0, 0.005, 0.02]))
    while True:
        try:
            link.stop()
            final = link.read_steps()
            break
        except LinkError:
            _reconnect(link)
    left, right = sim.step_counters
    hidden = [0, 0]  # steps between the last reading before a noticed reset and the reset
    for i, at_reset in enumerate(reset):
        left, right = left + at_reset[0], right + at_reset[1]
        last = noticed[i].last_reading if i < len(noticed) else None
        if last is not None:
            hidden = [hidden[0] + at_reset[0] - last.raw_left,
                      hidden[1] + at_reset[1] - last.raw_right]
    link.close()
    error = (final.left - left + hidden[0], final.right - right + hidden[1])
    return {"seed": seed, "url": url, "error": error, "hidden": hidden,
            "resets_detected": link.stats.resets_detected, "resets": len(reset),
            "reconnects": link.stats.reconnects, "discontinuities": link.stats.discontinuities}


def _reconnect(link: Any) -> None:
    """Reconnect until it works (the link node's loop, without its budget)."""
    from firmware_protocol.errors import LinkError

    for _ in range(60):
        try:
            link.reconnect()
            return
        except LinkError:
            time.sleep(0.2)
    raise SystemExit(f"fuzz_odometry: {link.url}: no reconnect in 60 tries")


def opens(n: int, faults: str) -> dict[str, int]:
    """Per dialect, how many of ``n`` handshakes on a line with ``faults`` fail."""
    from firmware_protocol.errors import LinkError
    from firmware_protocol.link import EpuckLink

    failed = {}
    for dialect in ("epuck1", "epuck2"):
        failed[dialect] = 0
        for seed in range(n):
            link = EpuckLink(f"epucksim://fuzz-open-{seed}-{time.time_ns()}?dialect={dialect}"
                             f"&latency_ms=0&jitter_ms=0&seed={seed}&{faults}",
                             auto_reconnect=False)
            try:
                link.open()
            except LinkError:
                failed[dialect] += 1
            finally:
                link.close()
    return failed


def _run(args: tuple[int, bool]) -> dict[str, Any]:
    return scenario(*args)


def main() -> int:
    """Run the scenarios two at a time; print the failures and the summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0, help="the first scenario's seed")
    parser.add_argument("--resets", action="store_true", help="half the scenarios reset")
    parser.add_argument("--opens", type=int, default=0, help="count failed handshakes instead")
    parser.add_argument("--faults", default="drop=0.05&corrupt=0.01", help="for --opens")
    args = parser.parse_args()
    if args.opens:
        failed = opens(args.opens, args.faults)
        print(", ".join(f"{d}: {k} of {args.opens} handshakes failed" for d, k in failed.items())
              + f" ({args.faults})")
        return 0
    results = []
    with Pool(2) as pool:
        jobs = [(args.seed + i, args.resets) for i in range(args.scenarios)]
        for result in pool.imap_unordered(_run, jobs):
            results.append(result)
            if "open_failed" in result or max(map(abs, result["error"])) > SLACK:
                print(json.dumps(result), flush=True)
    ran = [r for r in results if "error" in r]
    worst = max((max(map(abs, r["error"])) for r in ran), default=0)
    failed = sum(max(map(abs, r["error"])) > SLACK for r in ran)
    resets = sum(r["resets"] for r in ran)
    found = sum(min(r["resets"], r["resets_detected"]) for r in ran)
    print(f"{len(ran)} scenarios ({sum('disconnect_at' in r['url'] for r in ran)} with an outage, "
          f"{resets} resets, {found} of them found); error beyond a reset's hidden steps: "
          f"worst {worst} steps, {failed} over {SLACK}; "
          f"{len(results) - len(ran)} could not open the link")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
