"""``info``, ``plot`` and ``replay`` on a big log: wall time and peak RSS of each command.

Writes a log of ``--mb`` megabytes (uncompressed chunks: wheel commands and step counters at the
link's 20 Hz pairs, sped up) and runs each command on it in a subprocess, reporting its time and
peak resident memory (``wait4``), next to the same command on a log a tenth of the size: memory
that does not grow with the log is the point (the reader streams it chunk by chunk).

    .venv/bin/python benchmarks/bench_logs.py [--mb 65]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from epuck_hil import messages as m  # noqa: E402
from epuck_hil.logs.recorder import Recorder  # noqa: E402


def write_log(path: Path, megabytes: float) -> int:
    """A log of about ``megabytes`` MB; returns its message count."""
    t0 = 1_800_000_000_000_000_000
    n = 0
    with Recorder(path, "epuck", clock_ns=lambda: t0, compression="none",
                  flush_interval=3600.0) as rec:
        while True:
            t = t0 + n * 25_000_000
            rec.record_message(m.key("epuck", "cmd/wheels"), m.encode(
                m.WheelCommand(t_ns=t, seq=n, left=float(n % 600), right=300.0)), t)
            rec.record_message(m.key("epuck", "link/encoders"), m.encode(
                m.Encoders(t_ns=t, seq=n, left=n * 15, right=n * 7, raw_left=(n * 15) % 32768,
                           raw_right=(n * 7) % 32768)), t)
            n += 2
            if n % 20_000 == 0 and rec.path.stat().st_size > megabytes * 1e6:
                return n


def measure(argv: list[str]) -> tuple[int, float, float]:
    """(exit code, seconds, peak RSS in MB) of ``python -m epuck_hil ARGV``."""
    started = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "epuck_hil", *argv], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    return os.waitstatus_to_exitcode(status), time.monotonic() - started, usage.ru_maxrss / 1024


def main() -> int:
    """Write the logs, time the commands, print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=float, default=65.0, help="size of the big log (MB)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for label, size in (("small", args.mb / 10), ("big", args.mb)):
            log = Path(tmp) / f"{label}.mcap"
            n = write_log(log, size)
            mb = log.stat().st_size / 1e6
            for name, argv in (("info", ["info", str(log)]),
                               ("plot", ["plot", str(log), "-o", str(Path(tmp) / "p.png")]),
                               ("replay", ["replay", str(log), "--speed", "0", "--listen",
                                           f"unixsock-stream/{tmp}/z.sock"])):
                code, seconds, rss = measure(argv)
                rows.append((name, f"{mb:.0f} MB, {n} messages", code, seconds, rss))
    print(f"{'command':<8} {'log':<28} {'exit':>4} {'time':>8} {'peak RSS':>9}")
    for name, what, code, seconds, rss in sorted(rows, key=lambda r: r[0]):
        print(f"{name:<8} {what:<28} {code:>4} {seconds:>7.1f}s {rss:>7.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
