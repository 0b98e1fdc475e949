"""CPU per robot, idle and driving: N ``run --serve`` daemons, each on its own simulated e-puck.

Per robot it starts ``epuck-hil sim`` (a pseudo-terminal, so the simulator's CPU is its own
process, counted apart) and ``epuck-hil run --serve --port /dev/pts/N --robot rI``: a hub with
the recorder (the supervisor), a link node and a learner node. It reads utime + stime of every
process from ``/proc/<pid>/stat`` and reports, per process kind, the share of one core per robot:

- idle: ``--idle-s`` seconds with every daemon up and no job;
- driving: every robot is sent a sine job at once (a short EDA, so the drives overlap); each
  robot's share is taken over its own drive (first ``exec/pose`` to ``exec/result``), from
  samples every 0.1 s.

Where it goes: per process kind the CPU of each thread (Python's threads, the ones Zenoh runs
subscribers' callbacks on included, show as
``python``; Zenoh's runtime threads by their names: ``rx-0``, ``tx-0``, ``net-0``, …), and with
``--profile`` (needs ``py-spy`` on the PATH) the functions that take the most samples in one
robot's processes. It also reports the link rate while driving (``link/encoders`` per
second), the largest gap between two ``link/heartbeat`` of one robot (both
read from the daemons' logs afterwards: the bench's own client takes only the rare messages, so
it adds no traffic to what it measures), any liveliness token that disappeared while its
process ran (a lease that did not hold), the jobs' outcomes and faults.

    .venv/bin/python benchmarks/bench_idle.py                 # 8 robots
    .venv/bin/python benchmarks/bench_idle.py --robots 1 --robots 8 --idle-s 15
    .venv/bin/python benchmarks/bench_idle.py --robots 4 --profile

Targets (issue: capacity on 2 cores): idle ≤ 3 % and driving ≤ 10 % of a core per robot, the
simulator apart. Loopback only; every process is started and stopped by its pid.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from epuck_hil.bus import Bus, Endpoint, free_tcp_port  # noqa: E402
from epuck_hil.jobs import build_job  # noqa: E402
from epuck_hil.logs.reader import open_log  # noqa: E402
from epuck_hil.messages import ExecResult, Fault, LearnerResult  # noqa: E402
from tests.helpers.daemon import alive, node_pids  # noqa: E402

IDLE_TARGET = 3.0
"""% of one core per idle robot (simulator apart)."""
DRIVE_TARGET = 10.0
"""% of one core per driving robot (simulator apart)."""
KINDS = ("supervisor", "link", "learner")
"""The daemon's processes per robot; the simulator is reported apart."""
TICK = os.sysconf("SC_CLK_TCK")
SAMPLE_S = 0.1
DRIVE_START_S = 1.0
"""After its ``learner/result`` a robot is driving (the link's period measured first)."""


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` in seconds (0.0 if it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICK


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of ``pid``'s threads summed by thread name, and the process's system time
    (in the kernel: system calls, fsync) as ``[kernel]``."""
    found: dict[str, float] = collections.defaultdict(float)
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                text = Path(f"/proc/{pid}/task/{task}/stat").read_text()
                name = text[text.index("(") + 1:text.rindex(")")]
                fields = text.rpartition(")")[2].split()
                found[name] += (int(fields[11]) + int(fields[12])) / TICK
                found["[kernel]"] += int(fields[12]) / TICK
    return found


@dataclass
class Robot:
    """One simulated robot, its daemon, and what the bench saw of it on the bus."""

    name: str
    locator: str
    sim: subprocess.Popen[bytes]
    daemon: subprocess.Popen[bytes] | None = None
    pids: dict[str, int] = field(default_factory=dict)
    bus: Bus | None = None
    alive: dict[str, bool] = field(default_factory=dict)
    tokens_lost: list[str] = field(default_factory=list)
    poses: list[float] = field(default_factory=list)
    beats: list[float] = field(default_factory=list)
    readings: list[float] = field(default_factory=list)
    learned_at: float | None = None
    result: ExecResult | None = None
    result_at: float | None = None
    faults: collections.Counter[str] = field(default_factory=collections.Counter)
    stderr_path: Path | None = None
    details: dict[str, str] = field(default_factory=dict)

    def watch(self) -> None:
        """Join the robot's hub as a client and follow its jobs (only the rare messages: the
        poses and heartbeats are read from the logs afterwards, so the bench adds no traffic
        to measure)."""
        self.bus = Bus.open(Endpoint(self.locator).client_config(), self.name, source="bench")
        self.bus.subscribe_typed("exec/result", self._on_result)
        self.bus.subscribe_typed("learner/result", self._on_learned)
        self.bus.subscribe_typed("fault", self._on_fault)
        self.bus.watch_liveliness_all(self._on_alive)

    def _on_result(self, msg: ExecResult) -> None:
        self.result, self.result_at = msg, time.time()

    def _on_learned(self, _msg: LearnerResult) -> None:
        self.learned_at = time.time()

    def read_logs(self, log_dir: Path) -> None:
        """``exec/pose``, ``link/heartbeat`` and ``link/encoders`` receipt times (wall clock,
        s) from its logs."""
        for path in sorted(log_dir.glob(f"*-{self.name}.mcap")):
            with contextlib.suppress(Exception):
                for msg in open_log(path, allow_incomplete=True).iter_messages():
                    if msg.topic.endswith("/exec/pose"):
                        self.poses.append(msg.log_time / 1e9)
                    elif msg.topic.endswith("/link/heartbeat"):
                        self.beats.append(msg.log_time / 1e9)
                    elif msg.topic.endswith("/link/encoders"):
                        self.readings.append(msg.log_time / 1e9)
        self.poses.sort()
        self.beats.sort()
        self.readings.sort()

    def _on_fault(self, msg: Fault) -> None:
        self.faults[msg.kind] += 1
        self.details.setdefault(msg.kind, f"{self.name} {time.time():.1f}: {msg.detail}")

    def _on_alive(self, name: str, up: bool) -> None:
        if not up and self.alive.get(name) and self.daemon is not None \
                and self.daemon.poll() is None:
            self.tokens_lost.append(name)
        self.alive[name] = up

    def all_pids(self) -> dict[str, int]:
        """Process kind → pid (the simulator included)."""
        return {"sim": self.sim.pid, **self.pids}


class Sampler:
    """CPU seconds of every process, sampled every :data:`SAMPLE_S` in a thread."""

    def __init__(self, pids: list[int]) -> None:
        self.pids = pids
        self.samples: list[tuple[float, dict[int, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.time(), {p: cpu_s(p) for p in self.pids}))
            self._stop.wait(SAMPLE_S)

    def __enter__(self) -> Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def share(self, pid: int, t0: float, t1: float) -> float | None:
        """% of one core ``pid`` used between the samples nearest inside [t0, t1]."""
        inside = [(t, s[pid]) for t, s in self.samples if t0 <= t <= t1]
        if len(inside) < 2 or inside[-1][0] - inside[0][0] < 0.5:
            return None
        (ta, ca), (tb, cb) = inside[0], inside[-1]
        return 100.0 * (cb - ca) / (tb - ta)


def start_robot(index: int, log_dir: Path, rate: float) -> Robot:
    """A simulator on a pty and a serving daemon on it."""
    name = f"r{index}"
    sim = subprocess.Popen([sys.executable, "-m", "epuck_hil", "sim", "--seed", str(index)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                           stdin=subprocess.DEVNULL, cwd=REPO)
    assert sim.stdout is not None
    pts = sim.stdout.readline().decode().strip()
    if not pts.startswith("/dev/"):
        raise SystemExit(f"epuck-hil sim printed {pts!r}, not a pty path")
    robot = Robot(name, f"tcp/127.0.0.1:{free_tcp_port()}", sim)
    robot.daemon = subprocess.Popen(
        [sys.executable, "-m", "epuck_hil", "run", "--serve", "--quiet", "--port", pts,
         "--robot", name, "--listen", robot.locator, "--log-dir", str(log_dir),
         "--rate", str(rate)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=(log_dir / f"{name}.stderr").open("wb"), cwd=REPO)
    robot.stderr_path = log_dir / f"{name}.stderr"
    return robot


def wait_up(robots: list[Robot], timeout: float) -> None:
    """Wait for every daemon's nodes and their liveliness tokens (seen by the bench's client)."""
    deadline = time.monotonic() + timeout
    pending = list(robots)
    while pending and time.monotonic() < deadline:
        for robot in list(pending):
            assert robot.daemon is not None
            if robot.daemon.poll() is not None:
                err = robot.stderr_path.read_text(errors="replace") if robot.stderr_path else ""
                raise SystemExit(f"daemon {robot.name} exited {robot.daemon.returncode}: {err}")
            if robot.bus is None:
                with contextlib.suppress(Exception):
                    robot.watch()
                continue
            robot.pids = {"supervisor": robot.daemon.pid, **node_pids(robot.daemon.pid)}
            if len(robot.pids) == 3 and robot.alive.get("link") and robot.alive.get("learner"):
                pending.remove(robot)
        time.sleep(0.2)
    if pending:
        raise SystemExit(f"daemons not up within {timeout:.0f} s: "
                         f"{', '.join(r.name for r in pending)}")


def stop_robots(robots: list[Robot]) -> None:
    """SIGINT every daemon, then stop the simulators; everything by pid."""
    for robot in robots:
        if robot.bus is not None:
            with contextlib.suppress(Exception):
                robot.bus.close()
        if robot.daemon is not None and robot.daemon.poll() is None:
            robot.daemon.send_signal(signal.SIGINT)
    for robot in robots:
        if robot.daemon is not None:
            try:
                robot.daemon.wait(20)
            except subprocess.TimeoutExpired:
                robot.daemon.kill()
                robot.daemon.wait()
            for pid in robot.pids.values():  # orphans of a killed daemon
                if pid != robot.daemon.pid and alive(pid):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
        robot.sim.send_signal(signal.SIGTERM)
        try:
            robot.sim.wait(5)
        except subprocess.TimeoutExpired:
            robot.sim.kill()
            robot.sim.wait()


def threads_during(robots: list[Robot], seconds: float) -> dict[str, dict[str, float]]:
    """Per process kind, % of a core per robot by thread name over ``seconds``."""
    before = {(r.name, k): thread_cpu_s(p) for r in robots for k, p in r.all_pids().items()}
    time.sleep(seconds)
    by_kind: dict[str, dict[str, float]] = collections.defaultdict(
        lambda: collections.defaultdict(float))
    for robot in robots:
        for kind, pid in robot.all_pids().items():
            after = thread_cpu_s(pid)
            for name, value in after.items():
                by_kind[kind][name] += value - before[(robot.name, kind)].get(name, 0.0)
    n = len(robots)
    return {kind: {t: 100.0 * v / seconds / n
                   for t, v in sorted(c.items(), key=lambda item: -item[1]) if v > 0}
            for kind, c in by_kind.items()}


def profile(robot: Robot, seconds: float, out_dir: Path, label: str) -> dict[str, list[str]]:
    """py-spy's busiest functions per process kind of ``robot``: samples of the thread that
    holds the GIL (Python's own CPU), by their innermost three frames."""
    spy = shutil.which("py-spy")
    if spy is None:
        return {}
    procs = {}
    for kind, pid in robot.pids.items():
        path = out_dir / f"{label}-{kind}.txt"
        procs[kind] = (path, subprocess.Popen(
            [spy, "record", "--pid", str(pid), "--duration", str(int(seconds)), "--rate", "1000",
             "--format", "raw", "--gil", "--nonblocking", "--output", str(path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    tops: dict[str, list[str]] = {}
    for kind, (path, proc) in procs.items():
        proc.wait()
        if not path.exists():
            continue
        leaves: collections.Counter[str] = collections.Counter()
        total = 0
        for line in path.read_text().splitlines():
            stack, _, count = line.rpartition(" ")
            if not count.isdigit():
                continue
            frames = stack.split(";")
            total += int(count)
            leaves[" < ".join(f.split(" (")[0] for f in frames[-3:][::-1])] += int(count)
        tops[kind] = [f"{100 * c / max(total, 1):4.0f} %  {name}"
                      for name, c in leaves.most_common(10)]
    return tops


def submit_jobs(robots: list[Robot], generations: int) -> None:
    """Send every robot a sine job at once (through the bench's client bus)."""
    for robot in robots:
        job = build_job(["sine"], None, mode="improved", seed=0, scale=None,
                        parameters={"generations": generations})
        assert robot.bus is not None
        robot.bus.publish("job/request", job.request)


def fmt(value: float | None) -> str:
    """A share with one decimal, or a dash."""
    return "—" if value is None else f"{value:.1f}"


def run_one(n: int, args: argparse.Namespace, out_dir: Path) -> dict[str, Any]:
    """Measure ``n`` robots idle, then driving; print the figures; return them."""
    log_dir = Path(tempfile.mkdtemp(prefix="bench-idle-logs-"))
    robots: list[Robot] = []
    try:
        for i in range(n):
            robots.append(start_robot(i + 1, log_dir, args.rate))
        wait_up(robots, 60.0 + 10.0 * n)
        time.sleep(args.settle_s)  # kernels loaded, first status and log written
        pids = [p for r in robots for p in r.all_pids().values()]
        with Sampler(pids) as sampler:
            idle_t0 = time.time()
            idle_threads = threads_during(robots, args.idle_s)
            idle_t1 = time.time()
            idle_profile = profile(robots[0], args.profile_s, out_dir, f"n{n}-idle") \
                if args.profile else {}
            submit_jobs(robots, args.generations)
            deadline = time.monotonic() + args.job_timeout_s
            drive_threads: dict[str, dict[str, float]] = {}
            drive_profile: dict[str, list[str]] = {}
            while time.monotonic() < deadline and any(r.result is None for r in robots):
                now = time.time()
                driving = [r for r in robots if r.learned_at is not None
                           and now - r.learned_at > DRIVE_START_S and r.result is None]
                if not drive_threads and len(driving) == n:
                    drive_threads = threads_during(robots, 3.0)
                    if args.profile:
                        drive_profile = profile(robots[0], min(args.profile_s, 4.0), out_dir,
                                                f"n{n}-drive")
                time.sleep(0.1)
            time.sleep(0.3)
        idle = {kind: [sampler.share(r.all_pids()[kind], idle_t0, idle_t1) for r in robots]
                for kind in ("sim", *KINDS)}
        drive: dict[str, list[float | None]] = {kind: [] for kind in ("sim", *KINDS)}
        rates: list[float] = []
    finally:
        stop_robots(robots)
    for robot in robots:
        robot.read_logs(log_dir)
        if not robot.poses or robot.result_at is None:
            continue
        t0, t1 = robot.poses[0] + 0.3, robot.result_at - 0.1
        for kind in drive:
            drive[kind].append(sampler.share(robot.all_pids()[kind], t0, t1))
        inside = [t for t in robot.readings if t0 <= t <= t1]
        if len(inside) >= 2:
            rates.append((len(inside) - 1) / (inside[-1] - inside[0]))
    shutil.rmtree(log_dir, ignore_errors=True)

    def mean(values: list[float | None]) -> float | None:
        known = [v for v in values if v is not None]
        return sum(known) / len(known) if known else None

    idle_mean = {k: mean(v) for k, v in idle.items()}
    drive_mean = {k: mean(v) for k, v in drive.items()}
    idle_total = sum(idle_mean[k] or 0.0 for k in KINDS)
    drive_total = sum(drive_mean[k] or 0.0 for k in KINDS)
    outcomes = collections.Counter(r.result.outcome if r.result else "none" for r in robots)
    faults: collections.Counter[str] = collections.Counter()
    for r in robots:
        faults.update(r.faults)
    gaps = []
    for r in robots:
        beats = [t for t in r.beats if idle_t0 <= t and (r.result_at is None or t <= r.result_at)]
        gaps += [b - a for a, b in itertools.pairwise(beats)]
    idle_gaps = [b - a for r in robots for a, b in itertools.pairwise(
        [t for t in r.beats if idle_t0 <= t <= idle_t1])]
    fitness = [r.result.fitness for r in robots if r.result and r.result.fitness is not None]
    lost = [f"{r.name}:{t}" for r in robots for t in r.tokens_lost]

    print(f"\n## {n} robot(s), idle {args.idle_s:g} s, then a sine job each "
          f"(generations {args.generations}); load {os.getloadavg()[0]:.1f}")
    print("| % of one core per robot | sim (apart) | supervisor | link | learner | "
          "robot total | target | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for label, means, total, target in (("idle", idle_mean, idle_total, IDLE_TARGET),
                                        ("driving", drive_mean, drive_total, DRIVE_TARGET)):
        verdict = "met" if total <= target else "**MISSED**"
        print(f"| {label} | {fmt(means['sim'])} | {fmt(means['supervisor'])} | "
              f"{fmt(means['link'])} | {fmt(means['learner'])} | {total:.1f} | ≤ {target:g} | "
              f"{total / target:.2f} {verdict} |")
    print(f"jobs: {dict(outcomes)}; executed fitness "
          f"{min(fitness, default=0):.3f}–{max(fitness, default=0):.3f}; link rate while "
          f"driving {min(rates, default=0):.1f}–{max(rates, default=0):.1f} Hz")
    print(f"heartbeat gaps: idle max {max(idle_gaps, default=0):.2f} s, whole run max "
          f"{max(gaps, default=0):.2f} s (period 0.1 s, lease 1 s); tokens lost: "
          f"{lost or 'none'}; faults: {dict(faults) or 'none'}")
    for kind in sorted({k for r in robots for k in r.details}):
        first = min((r.details[kind] for r in robots if kind in r.details),
                    key=lambda d: d.split(": ", 1)[0].split()[1])
        print(f"first {kind}: {first}")
    print(f"idle window {idle_t0:.1f}–{idle_t1:.1f}; learned at "
          f"{', '.join(f'{r.learned_at:.1f}' for r in robots if r.learned_at)}")
    for label, table in (("idle", idle_threads), ("driving", drive_threads)):
        for kind in ("sim", *KINDS):
            threads = table.get(kind, {})
            text = ", ".join(f"{t} {v:.1f}" for t, v in list(threads.items())[:6])
            print(f"threads {label:7s} {kind:10s}: {text}")
    for label, tops in (("idle", idle_profile), ("driving", drive_profile)):
        for kind, lines in tops.items():
            print(f"py-spy {label} {kind} (r1, share of busy samples):")
            for line in lines:
                print(f"    {line}")
    return {"robots": n, "idle": idle_mean, "driving": drive_mean, "idle_total": idle_total,
            "driving_total": drive_total, "outcomes": dict(outcomes), "rates": rates}


def main() -> int:
    """Run the bench for each ``--robots``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, action="append",
                        help="robots (repeat for several runs; default 8)")
    parser.add_argument("--idle-s", type=float, default=10.0)
    parser.add_argument("--settle-s", type=float, default=3.0)
    parser.add_argument("--generations", type=int, default=4,
                        help="EDA generations of the sine jobs (short, so the drives overlap)")
    parser.add_argument("--rate", type=float, default=20.0, help="the link nodes' --rate")
    parser.add_argument("--job-timeout-s", type=float, default=120.0)
    parser.add_argument("--profile", action="store_true",
                        help="py-spy the first robot's processes (idle and driving)")
    parser.add_argument("--profile-s", type=float, default=8.0)
    args = parser.parse_args()
    out_dir = Path(tempfile.mkdtemp(prefix="bench-idle-"))
    for n in args.robots or [8]:
        run_one(n, args, out_dir)
    if args.profile:
        print(f"\npy-spy raw profiles in {out_dir}")
    else:
        shutil.rmtree(out_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
