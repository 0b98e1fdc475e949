"""Serve-mode soak of ``epuck-hil run --serve`` (not in CI): a job every ``--interval`` seconds
via ``epuck-hil teach`` for ``--minutes``; samples RSS (``/proc/<pid>/status`` VmRSS) and open
file descriptors (``/proc/<pid>/fd``) of the supervisor and both nodes after every job, prints
them with the growth rate (least-squares slope, MB per hour), and at the end asserts no growth
beyond the stated bounds, stops the daemon with SIGINT and checks the logs of the serve session
(one file per job, chained by ``previous_log``/``next_log``): each finished (CRC-validated), each
job's file holding its ``job/request`` and its ``exec/result`` with outcome ``reached``.

    .venv/bin/python benchmarks/soak.py                      # 30 minutes, a job every 30 s
    .venv/bin/python benchmarks/soak.py --minutes 2 --interval 20
    .venv/bin/python benchmarks/soak.py --jobs 200 --interval 0   # 200 jobs back to back

Per job it prints VmRSS and its parts (``RssAnon``: heap, the only part a leak grows;
``RssFile``: mapped libraries, paged in as code paths are first used; ``RssShmem``: Zenoh's
shared-memory segments, paged in over the first jobs), and at the end, per process, the
least-squares growth of VmRSS and of RssAnon in kB per job over the jobs after ``--warmup``
(default 64: the supervisor's per-job caches, :data:`epuck_hil.nodes.supervisor.MAX_KEPT`
entries, are full by then). Current figures: ``benchmarks/README.md``.

Loopback only; every process is started and stopped by pid.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from epuck_hil.bus import free_tcp_port  # noqa: E402
from tests.helpers.daemon import node_pids, read_log, read_session  # noqa: E402

RSS_GROWTH_KB = 10_000
"""Allowed RSS growth per process from the first sample after job 1 to the last (10 MB)."""
FD_GROWTH = 5
"""Allowed growth of open file descriptors per process over the same span."""
EDA = ("--generations", "3", "--population", "20", "--scale", "0.03")


RSS_FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")
"""The ``/proc/<pid>/status`` memory fields sampled after every job (kB)."""


def rss_parts_kb(pid: int) -> dict[str, int]:
    """:data:`RSS_FIELDS` of ``pid`` in kB (-1 for a field the kernel does not report)."""
    found = dict.fromkeys(RSS_FIELDS, -1)
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, value = line.partition(":")
        if name in found:
            found[name] = int(value.split()[0])
    return found


def vm_rss_kb(pid: int) -> int:
    """VmRSS of ``pid`` in kB."""
    return rss_parts_kb(pid)["VmRSS"]


def open_fds(pid: int) -> int:
    """Open file descriptors of ``pid``."""
    return len(os.listdir(f"/proc/{pid}/fd"))


def slope_mb_per_h(times: list[float], rss_kb: list[int]) -> float:
    """Least-squares slope of RSS over time, MB per hour (0 with fewer than 3 samples)."""
    if len(times) < 3:
        return 0.0
    n = len(times)
    mt, mr = sum(times) / n, sum(rss_kb) / n
    var = sum((t - mt) ** 2 for t in times)
    cov = sum((t - mt) * (r - mr) for t, r in zip(times, rss_kb, strict=True))
    return cov / var / 1024 * 3600 if var > 0 else 0.0


def slope_per_job(values: list[int]) -> float:
    """Least-squares slope of ``values`` against their index (units per job; 0 below 3)."""
    n = len(values)
    if n < 3:
        return 0.0
    mx, my = (n - 1) / 2, sum(values) / n
    var = sum((i - mx) ** 2 for i in range(n))
    return sum((i - mx) * (v - my) for i, v in enumerate(values)) / var


def main(argv: list[str] | None = None) -> int:
    """Run the soak; 0 if every job reached the goal and nothing grew beyond its bound."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--interval", type=float, default=30.0, help="seconds between job starts")
    parser.add_argument("--jobs", type=int, default=None,
                        help="stop after this many jobs (also bounded by --minutes)")
    parser.add_argument("--warmup", type=int, default=64,
                        help="jobs left out of the kB-per-job slopes (default 64)")
    args = parser.parse_args(argv)
    log_dir = Path(tempfile.mkdtemp(prefix="epuck-soak-"))
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    cmd = [sys.executable, "-m", "epuck_hil"]
    server = subprocess.Popen([*cmd, "run", "--serve", "--quiet", "--listen", locator,
                               "--log-dir", str(log_dir)], cwd=REPO, stdin=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    samples: list[dict[str, tuple[int, int]]] = []
    parts: list[dict[str, dict[str, int]]] = []
    times: list[float] = []
    outcomes: list[int] = []
    try:
        deadline = time.monotonic() + 30
        while len(node_pids(server.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        pids = {"supervisor": server.pid, **node_pids(server.pid)}
        assert len(pids) == 3, f"nodes not up: {pids}"
        end = time.monotonic() + args.minutes * 60
        job = 0
        try:
            while time.monotonic() < end and (args.jobs is None or job < args.jobs):
                started = time.monotonic()
                job += 1
                teach = subprocess.run([*cmd, "teach", "--connect", locator, "--demo", "sine",
                                        "--seed", str(job), *EDA], cwd=REPO, capture_output=True,
                                       text=True, timeout=max(120, args.interval * 4))
                outcomes.append(teach.returncode)
                part = {name: rss_parts_kb(pid) for name, pid in pids.items()}
                sample = {name: (part[name]["VmRSS"], open_fds(pid)) for name, pid in pids.items()}
                samples.append(sample)
                parts.append(part)
                times.append(time.monotonic())
                took = time.monotonic() - started
                print(f"job {job:3d}: exit {teach.returncode}  {took:5.1f} s  " + "  ".join(
                    f"{n} {rss / 1024:6.1f} MB (anon {part[n]['RssAnon'] / 1024:6.1f} file "
                    f"{part[n]['RssFile'] / 1024:5.1f} shm {part[n]['RssShmem'] / 1024:4.1f}) "
                    f"{fds:3d} fds" for n, (rss, fds) in sample.items()), flush=True)
                time.sleep(max(0.0, args.interval - took))
        except KeyboardInterrupt:  # Ctrl-C: stop the daemon and report on the jobs so far
            print(f"interrupted during job {job}: reporting on the {len(samples)} finished")
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
        code = server.wait(60)
    print(f"daemon exit code after SIGINT: {code}")
    log = read_session(log_dir)  # every file finished, one chain
    results = log.values("epuck/epuck/exec/result")
    requests = log.values("epuck/epuck/job/request")
    files = sorted(log_dir.glob("*.mcap"))
    per_job_problems = []
    for path in files:
        one = read_log(path)
        asked = one.values("epuck/epuck/job/request")
        answered = one.values("epuck/epuck/exec/result")
        if asked and ([r["job"] for r in answered] != [asked[0]["job"]] or len(asked) != 1):
            per_job_problems.append(f"{path.name}: requests {len(asked)}, results {answered}")
    first, last = samples[min(1, len(samples) - 1)], samples[-1]
    problems = []
    for name in first:
        rss_growth = last[name][0] - first[name][0]
        fd_growth = last[name][1] - first[name][1]
        slope = slope_mb_per_h(times[1:], [s[name][0] for s in samples[1:]])
        print(f"{name:10s} RSS {first[name][0] / 1024:6.1f} → {last[name][0] / 1024:6.1f} MB "
              f"(+{rss_growth / 1024:.1f}, bound {RSS_GROWTH_KB / 1024:.0f}; slope "
              f"{slope:+.1f} MB/h)  fds {first[name][1]} → {last[name][1]} (+{fd_growth}, "
              f"bound {FD_GROWTH})")
        steady = [p[name] for p in parts[args.warmup:]]
        if len(steady) >= 3:
            print(f"{'':10s} after job {args.warmup}: VmRSS "
                  f"{slope_per_job([p['VmRSS'] for p in steady]):+.1f} kB/job, RssAnon "
                  f"{slope_per_job([p['RssAnon'] for p in steady]):+.1f} kB/job over "
                  f"{len(steady)} jobs")
        if rss_growth > RSS_GROWTH_KB:
            problems.append(f"{name}: RSS grew by {rss_growth} kB")
        if fd_growth > FD_GROWTH:
            problems.append(f"{name}: {fd_growth} more open fds")
    ids = {r["job"] for r in requests}
    done = {r["job"]: r["outcome"] for r in results}
    print(f"logs {log_dir}: {len(files)} files, {len(log.messages)} messages, {len(requests)} "
          f"jobs, {len(results)} results, summary exit code {log.summary()['exit_code']}")
    problems += per_job_problems
    if ids != set(done) or any(o != "reached" for o in done.values()):
        problems.append(f"jobs without a reached result: {sorted(ids - set(done))} {done}")
    if any(outcomes) or code != 130:
        problems.append(f"teach exit codes {outcomes}, daemon exit {code}")
    print(json.dumps({"jobs": len(outcomes), "problems": problems}))
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
