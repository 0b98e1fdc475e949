"""Fleet capacity (not in CI): K simulated robots under one ``epuck-hil fleet``, concurrent jobs.

For every K (default 1, 2, 4, 8, 12) it starts K ``epuck-hil sim`` pty simulators (their CPU
measured apart from the fleet's), one fleet over them, waits until every link is connected
and the start-up work has ended (no robot's process above 3 % of a core over a second: the
learners have loaded their kernels, the links poll at their idle rate; its CPU is printed
apart, per robot), measures the fleet idle, then submits one sine job per robot at once
(``epuck-hil teach --robot rN``) and measures until every job ended. Printed per K:

* jobs ok (``teach`` exit 0, outcome ``reached``) and the executed fitness range (``exec/result``
  in the logs);
* link rate while driving: ``link/encoders`` per second over the robot's driving window (first
  non-zero ``cmd/wheels`` to ``exec/result``), as a share of what the round trip allows
  (``min(rate, 1 / median link/wire rtt)``);
* CPU per idle robot and per driving robot in % of one core, from ``/proc/<pid>/stat``
  (utime + stime) of every process sampled every 0.5 s: a robot's own processes (link node, its
  watchdog, learner) over its own window, plus its share (1/K) of the shared ones (hub,
  recorder, the fleet process) over the same span; the simulators and the ``teach`` clients
  are counted apart; ``--verbose`` splits both by process. The shared processes' span of the
  drives includes other robots' learning (the recorder validating and drawing generations):
  ``--verbose`` also gives the driving figure over the part of that span when no robot learns;
* log gaps: messages missing by sequence number (``epuck_hil.logs.reader``), every log.

Targets (2-core machine): 8 robots with every job ok, every link ≥ 90 % of its achievable rate,
no log gap, idle ≤ 3 % and driving ≤ 10 % of a core per robot. A target missed says MISSED.

    nice .venv/bin/python benchmarks/fleet.py                    # 1, 2, 4, 8, 12 robots
    nice .venv/bin/python benchmarks/fleet.py --robots 2,8 --idle-s 20
    nice .venv/bin/python benchmarks/fleet.py --robots 8 --set generations=12

Loopback only; every process is started and stopped by its pid.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from bisect import bisect_left
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from epuck_hil.bus import free_tcp_port  # noqa: E402
from epuck_hil.logs.reader import open_log  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
SAMPLE_S = 0.5
TARGET_ROBOTS = 8
TARGET_RATE_SHARE = 0.90
TARGET_IDLE = 3.0
TARGET_DRIVING = 10.0


def epuck_hil(*args: str) -> list[str]:
    """``python -m epuck_hil ARGS`` with this interpreter."""
    return [sys.executable, "-m", "epuck_hil", *args]


# -------------------------------------------------------------------------------- processes


def children(pid: int) -> list[int]:
    """Direct children of ``pid``."""
    found: list[int] = []
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                found += [int(p) for p in
                          Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
    return found


def descendants(pid: int) -> list[int]:
    """``pid``'s children, grandchildren, …"""
    out, todo = [], [pid]
    while todo:
        for child in children(todo.pop()):
            out.append(child)
            todo.append(child)
    return out


def cpu_ticks(pid: int) -> int | None:
    """utime + stime of ``pid`` in clock ticks, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])


def role_of(pid: int) -> str:
    """``rN link`` / ``rN watchdog`` / ``rN learner`` / ``hub`` / ``record`` / ``?``."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "?"
    robot = argv[argv.index("--robot") + 1] if "--robot" in argv else None
    if "hub" in argv:
        return "hub"
    if "record" in argv:
        return "record"
    if robot is not None and "learner" in argv:
        return f"{robot} learner"
    if robot is not None and "link" in argv:
        return f"{robot} {'link' if '--heartbeat-fd' in argv else 'watchdog'}"
    return "?"


@dataclass
class Sampler:
    """Cumulative CPU ticks of every process of interest, sampled over time (wall clock)."""

    roles: dict[int, str] = field(default_factory=dict)
    series: dict[int, list[tuple[float, int]]] = field(default_factory=dict)

    def sample(self, fleet_pid: int, extra: dict[int, str]) -> None:
        """One sample of the fleet's process tree and of ``extra`` (pid → role)."""
        now = time.time()
        pids = {fleet_pid: "fleet", **extra}
        for pid in descendants(fleet_pid):
            if pid not in self.roles:
                self.roles[pid] = role_of(pid)
            pids[pid] = self.roles[pid]
        for pid, role in pids.items():
            ticks = cpu_ticks(pid)
            if ticks is None:
                continue
            self.roles[pid] = role
            self.series.setdefault(pid, []).append((now, ticks))

    def cpu_s(self, pid: int, start: float, end: float) -> float:
        """CPU seconds of ``pid`` between two wall times (linear between samples)."""
        series = self.series.get(pid, [])
        if not series:
            return 0.0
        return (_at(series, end) - _at(series, start)) / CLK_TCK

    def share(self, match: Any, start: float, end: float) -> float:
        """% of one core used by the processes whose role satisfies ``match`` over a window."""
        if end <= start:
            return float("nan")
        total = sum(self.cpu_s(pid, start, end) for pid, role in self.roles.items()
                    if match(role))
        return 100.0 * total / (end - start)


def _at(series: list[tuple[float, int]], t: float) -> float:
    times = [s[0] for s in series]
    i = bisect_left(times, t)
    if i <= 0:
        return float(series[0][1])
    if i >= len(series):
        return float(series[-1][1])
    (t0, v0), (t1, v1) = series[i - 1], series[i]
    return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else float(v1)


SHARED = ("fleet", "hub", "record")

SETTLED_PCT = 3.0
"""The fleet has settled once no robot's process (link, watchdog, learner) used more than this
% of a core over 1 s."""


def settle(sampler: Sampler, fleet_pid: int, extra: dict[int, str], limit_s: float) -> float:
    """Sample until no robot's process used more than :data:`SETTLED_PCT` of a core over the
    last second (start-up done: imports, kernels loaded, links at their idle poll rate), at
    most ``limit_s``; the wall time it settled."""
    deadline = time.time() + limit_s
    while True:
        sampler.sample(fleet_pid, extra)
        now = time.time()
        if now - 1.0 >= min((s[0][0] for s in sampler.series.values()), default=now):
            busiest = max((100.0 * sampler.cpu_s(pid, now - 1.0, now)
                           for pid, role in sampler.roles.items()
                           if role.startswith("r") and role != "record"), default=0.0)
            if busiest <= SETTLED_PCT or now >= deadline:
                return now
        time.sleep(SAMPLE_S)


# ------------------------------------------------------------------------------------ logs


@dataclass
class RobotLog:
    """What the logs say of one robot's job."""

    fitness: float | None = None
    outcome: str | None = None
    start: float | None = None
    end: float | None = None
    learning: tuple[float, float] | None = None
    """First ``learner/generation`` to ``learner/result`` (log times)."""
    encoders: list[float] = field(default_factory=list)
    rtts: list[float] = field(default_factory=list)
    rate_hz: float | None = None
    missing: int = 0
    missing_by_topic: dict[str, int] = field(default_factory=dict)
    files: int = 0


def read_robot_logs(log_dir: Path, robot: str, rate: float) -> RobotLog:
    """Driving window, link rate, round trips, fitness and gaps of ``robot``'s logs."""
    info = RobotLog()
    events: list[tuple[float, str, dict[str, Any]]] = []
    for path in sorted(log_dir.glob(f"*-{robot}.mcap")):
        log = open_log(path, allow_incomplete=True)
        info.files += 1
        info.missing += log.missing
        for channel in log.channels:
            if channel.missing:
                suffix = channel.topic.split("/", 2)[-1]
                info.missing_by_topic[suffix] = info.missing_by_topic.get(suffix, 0) + \
                    channel.missing
        for msg in log.iter_messages():
            suffix = msg.topic.split("/", 2)[-1]
            if suffix in ("cmd/wheels", "exec/result", "link/encoders", "link/wire"):
                events.append((msg.log_time / 1e9, suffix, json.loads(msg.data)))
            elif suffix in ("learner/generation", "learner/result"):
                events.append((msg.log_time / 1e9, suffix, {}))
    events.sort(key=lambda e: e[0])
    learn_start = None
    for t, suffix, value in events:
        if suffix == "learner/generation" and learn_start is None:
            learn_start = t
        elif suffix == "learner/result" and learn_start is not None and info.learning is None:
            info.learning = (learn_start, t)
        if suffix == "cmd/wheels" and info.start is None and (value["left"] or value["right"]):
            info.start = t
        elif suffix == "exec/result" and info.start is not None and info.end is None:
            info.end, info.fitness, info.outcome = t, value.get("fitness"), value.get("outcome")
    if info.start is None or info.end is None:
        return info
    for t, suffix, value in events:
        if not info.start <= t <= info.end:
            continue
        if suffix == "link/encoders":
            info.encoders.append(value["t_ns"] / 1e9)
        elif suffix == "link/wire" and value.get("rtt_ms") is not None:
            info.rtts.append(float(value["rtt_ms"]))
    if len(info.encoders) > 1:
        info.rate_hz = (len(info.encoders) - 1) / (info.encoders[-1] - info.encoders[0])
    return info


def without(span: tuple[float, float], holes: list[tuple[float, float]]
            ) -> list[tuple[float, float]]:
    """The parts of ``span`` outside every interval of ``holes``."""
    parts, t = [], span[0]
    for a, b in sorted(holes):
        if b <= t or a >= span[1]:
            continue
        if a > t:
            parts.append((t, a))
        t = max(t, b)
    if t < span[1]:
        parts.append((t, span[1]))
    return parts


def achievable_hz(info: RobotLog, rate: float) -> float | None:
    """What the link could do: the configured rate, or one cycle per round trip if slower."""
    if not info.rtts:
        return None
    rtt_s = statistics.median(info.rtts) / 1000.0
    return min(rate, 1.0 / rtt_s) if rtt_s > 0 else rate


# ------------------------------------------------------------------------------------ a run


@dataclass
class Result:
    """One K's figures."""

    k: int
    ok: int = 0
    fitness: list[float] = field(default_factory=list)
    shares: list[float] = field(default_factory=list)
    idle: float = float("nan")
    driving: list[float] = field(default_factory=list)
    driving_only: float | None = None
    """Per driving robot while no robot learned (own mean + shared / K), if such time was."""
    sims: float = float("nan")
    missing: int = 0
    detail: list[str] = field(default_factory=list)


def wait_lines(proc_lines: list[str], patterns: list[str], timeout: float,
               proc: subprocess.Popen[bytes]) -> bool:
    """Wait until every pattern occurs in the collected lines (False on timeout or exit)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = "".join(proc_lines)
        if all(p in text for p in patterns):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


def pump(stream: Any, sink: list[str]) -> None:
    """Collect a stream's lines (a thread)."""
    for raw in iter(stream.readline, b""):
        sink.append(raw.decode(errors="replace"))


def start(argv: list[str], **kw: Any) -> tuple[subprocess.Popen[bytes], list[str], list[str]]:
    """Start a process with its stdout and stderr collected by threads."""
    import threading

    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=REPO, **kw)
    out: list[str] = []
    err: list[str] = []
    for stream, sink in ((proc.stdout, out), (proc.stderr, err)):
        threading.Thread(target=pump, args=(stream, sink), daemon=True).start()
    return proc, out, err


def run_k(k: int, args: argparse.Namespace, workdir: Path) -> Result:
    """One fleet of ``k`` simulated robots: idle, then one job per robot at once."""
    result = Result(k)
    sims: dict[str, tuple[subprocess.Popen[bytes], str]] = {}
    started: list[subprocess.Popen[bytes]] = []
    fleet = None
    try:
        for i in range(1, k + 1):
            proc, out, _err = start(epuck_hil("sim", *args.sim))
            started.append(proc)
            deadline = time.monotonic() + 30
            while not out and time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.05)
            if not out:
                raise RuntimeError("a simulator printed no pty path")
            sims[f"r{i}"] = (proc, out[0].strip())
        port = free_tcp_port()
        log_dir = workdir / f"logs-{k}"
        log_dir.mkdir()
        text = f'log_dir = "{log_dir}"\n[bus]\nlisten = "tcp/127.0.0.1:{port}"\n'
        for name, (_proc, pty) in sims.items():
            text += f'\n[[robot]]\nname = "{name}"\nport = "{pty}"\nrate = {args.rate}\n'
        path = workdir / f"fleet-{k}.toml"
        path.write_text(text)
        fleet, _fleet_out, fleet_err = start(epuck_hil("fleet", str(path)))
        started.append(fleet)
        sim_roles = {proc.pid: f"sim {name}" for name, (proc, _pty) in sims.items()}
        sampler = Sampler()
        if not wait_lines(fleet_err, [f"{n}: link connected" for n in sims], 120, fleet):
            raise RuntimeError("links not connected:\n" + "".join(fleet_err[-20:]))
        # the start-up work (imports, each learner loading its kernels, the links' first
        # seconds at the full poll rate) is measured apart: the idle window opens once it is done
        spawned = time.time()
        settled = settle(sampler, fleet.pid, sim_roles, args.settle_s)
        startup_s = sum(sampler.cpu_s(pid, 0.0, settled) for pid, role in sampler.roles.items()
                        if not role.startswith("sim")) / k
        result.detail.append(f"start-up: {startup_s:.2f} CPU-s per robot until settled "
                             f"{settled - spawned:.1f} s after every link connected")
        idle_start = time.time()
        while time.time() - idle_start < args.idle_s:
            sampler.sample(fleet.pid, sim_roles)
            time.sleep(SAMPLE_S)
        sampler.sample(fleet.pid, sim_roles)
        idle_end = time.time()
        own_idle = sampler.share(lambda r: r.startswith("r"), idle_start, idle_end) / k
        shared_idle = sampler.share(lambda r: r in SHARED, idle_start, idle_end) / k
        result.idle = own_idle + shared_idle
        parts = {kind: sampler.share(lambda r, kind=kind: r.endswith(" " + kind), idle_start,
                                     idle_end) / k for kind in ("link", "watchdog", "learner")}
        parts.update({kind: sampler.share(lambda r, kind=kind: r == kind, idle_start, idle_end)
                      for kind in SHARED})
        sims_idle = sampler.share(lambda r: r.startswith("sim"), idle_start, idle_end) / k
        result.detail.append(
            f"idle: own {own_idle:.1f} % + shared {shared_idle:.1f} % per robot (per robot: "
            + ", ".join(f"{kind} {parts[kind]:.1f} %" for kind in ("link", "watchdog", "learner"))
            + "; in all: " + ", ".join(f"{kind} {parts[kind]:.1f} %" for kind in SHARED)
            + f"); sims {sims_idle:.1f} % each")
        teach: dict[str, tuple[subprocess.Popen[bytes], list[str], list[str]]] = {}
        for i, name in enumerate(sims):
            teach[name] = start(epuck_hil("teach", "--robot", name, "--connect",
                                          f"tcp/127.0.0.1:{port}", "--seed", str(i),
                                          "--timeout", str(args.job_timeout), *args.teach))
        teach_roles = {p.pid: f"teach {n}" for n, (p, _o, _e) in teach.items()}
        while any(p.poll() is None for p, _o, _e in teach.values()):
            sampler.sample(fleet.pid, {**sim_roles, **teach_roles})
            time.sleep(SAMPLE_S)
        sampler.sample(fleet.pid, sim_roles)
        for p, out, _err in teach.values():
            if p.returncode == 0 and any("outcome reached" in line for line in out):
                result.ok += 1
        fleet.send_signal(signal.SIGTERM)
        fleet.wait(120)
        (workdir / f"fleet-{k}.stderr").write_text("".join(fleet_err))
        for line in fleet_err:
            if any(word in line for word in ("gone", "restarting", "fault", "lost", "refused")):
                result.detail.append("fleet said: " + line.strip())
        infos = {name: read_robot_logs(log_dir, name, args.rate) for name in sims}
        drive_parts: dict[str, list[float]] = {"link": [], "watchdog": [], "learner": []}
        windows = [(i.start, i.end) for i in infos.values() if i.start and i.end]
        span = (min(w[0] for w in windows), max(w[1] for w in windows)) if windows else None
        for name, info in infos.items():
            result.missing += info.missing
            if info.fitness is not None:
                result.fitness.append(float(info.fitness))
            possible = achievable_hz(info, args.rate)
            if info.rate_hz is not None and possible:
                result.shares.append(info.rate_hz / possible)
            if info.start and info.end and span is not None:
                own = sampler.share(lambda r, n=name: r.split(" ")[0] == n, info.start, info.end)
                shared = sampler.share(lambda r: r in SHARED, span[0], span[1]) / k
                result.driving.append(own + shared)
                for kind in ("link", "watchdog", "learner"):
                    drive_parts[kind].append(sampler.share(
                        lambda r, n=name, kind=kind: r == f"{n} {kind}", info.start, info.end))
            result.detail.append(
                f"{name}: {info.outcome or 'no result'}, fitness "
                f"{info.fitness if info.fitness is None else round(info.fitness, 3)}, "
                f"{info.rate_hz or 0:.1f} Hz of {possible or 0:.1f} achievable "
                f"(median rtt {statistics.median(info.rtts) if info.rtts else 0:.0f} ms), "
                f"driving {(info.end or 0) - (info.start or 0):.1f} s, {info.files} log(s), "
                f"{info.missing} missing"
                + (f" ({', '.join(f'{t} {n}' for t, n in sorted(info.missing_by_topic.items()))})"
                   if info.missing else ""))
        if span is not None:
            # the shared processes over the drives, apart: while some robot still learns (the
            # recorder validates and draws its generations) and while none does
            quiet = without(span, [i.learning for i in infos.values() if i.learning])
            quiet_s = sum(b - a for a, b in quiet)
            if quiet_s > 0:
                def shared_pct(kind: str) -> float:
                    return sum(sampler.share(lambda r: r == kind, a, b) * (b - a)
                               for a, b in quiet) / quiet_s
                own_mean = statistics.mean(sum(v[j] for v in drive_parts.values())
                                           for j in range(len(drive_parts["link"])))
                result.driving_only = own_mean + sum(shared_pct(kind) for kind in SHARED) / k
                result.detail.append(
                    f"driving while no robot learns ({quiet_s:.1f} s of the "
                    f"{span[1] - span[0]:.1f} s of drives): shared in all "
                    + ", ".join(f"{kind} {shared_pct(kind):.1f} %" for kind in SHARED)
                    + f"; per driving robot {result.driving_only:.1f} % (own mean + shared / K)")
            result.sims = sampler.share(lambda r: r.startswith("sim"), span[0], span[1]) / k
            result.detail.append(
                "driving: own (mean per robot over its drive) "
                + ", ".join(f"{kind} {statistics.mean(v):.1f} %" for kind, v in drive_parts.items()
                            if v)
                + "; shared over every drive, in all: "
                + ", ".join(f"{kind} {sampler.share(lambda r, kind=kind: r == kind, *span):.1f} %"
                            for kind in SHARED))
        for name, (p, _out, err) in teach.items():
            if p.returncode != 0:
                result.detail.append(f"{name}: teach exit {p.returncode}: "
                                     + "".join(err[-2:]).strip())
        return result
    finally:
        for proc in reversed(started):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def verdict(ok: bool) -> str:
    """``met`` or ``MISSED``."""
    return "met" if ok else "MISSED"


def main() -> int:
    """Run the fleets and print one row per K, then the targets at :data:`TARGET_ROBOTS`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="1,2,4,8,12", help="comma-separated K values")
    parser.add_argument("--idle-s", type=float, default=15.0, help="idle measuring window")
    parser.add_argument("--rate", type=float, default=20.0, help="link rate of every robot")
    parser.add_argument("--settle-s", type=float, default=60.0,
                        help="longest wait for the start-up work to end before the idle window")
    parser.add_argument("--job-timeout", type=float, default=600.0)
    parser.add_argument("--set", dest="sets", action="append", default=[],
                        metavar="NAME=VALUE", help="learner parameter for every job (teach --set)")
    parser.add_argument("--verbose", action="store_true", help="per-robot lines")
    parser.add_argument("--keep", metavar="DIR", default=None,
                        help="keep the fleet files, logs and the fleets' stderr in DIR")
    args = parser.parse_args()
    args.sim = []
    args.teach = [x for s in args.sets for x in ("--set", s)]
    ks = [int(k) for k in args.robots.split(",") if k.strip()]
    load = os.getloadavg()
    print(f"# fleet benchmark, {os.cpu_count()} CPUs, load {load[0]:.1f} / {load[1]:.1f} / "
          f"{load[2]:.1f} at start, nice {os.nice(0)}; sine jobs, default EDA"
          + (f" with {', '.join(args.sets)}" if args.sets else ""))
    print("| robots | jobs ok | executed fitness | link rate (share of achievable) | "
          "CPU per idle robot | CPU per driving robot | sim CPU each | log gaps | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    results = {}
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        if args.keep:
            tmp = args.keep
            Path(tmp).mkdir(parents=True, exist_ok=True)
        for k in ks:
            try:
                r = run_k(k, args, Path(tmp))
            except RuntimeError as err:
                print(f"| {k} | failed to start: {err} |")
                continue
            results[k] = r
            fit = (f"{min(r.fitness):.3f}–{max(r.fitness):.3f}" if r.fitness else "—")
            share = (f"{min(r.shares):.0%}–{max(r.shares):.0%}" if r.shares else "—")
            drive = (f"{min(r.driving):.1f}–{max(r.driving):.1f} %" if r.driving else "—")
            print(f"| {k} | {r.ok}/{k} | {fit} | {share} | {r.idle:.1f} % | {drive} | "
                  f"{r.sims:.1f} % | {r.missing} | {os.getloadavg()[0]:.1f} |", flush=True)
            if args.verbose:
                for line in r.detail:
                    print(f"#   K={k} {line}", flush=True)
    r8 = results.get(TARGET_ROBOTS)
    if r8 is not None:
        print(f"# targets at {TARGET_ROBOTS} robots:")
        print(f"#   every job ok: {r8.ok}/{TARGET_ROBOTS} {verdict(r8.ok == TARGET_ROBOTS)}")
        low = min(r8.shares) if r8.shares else 0.0
        print(f"#   every link >= 90 % of achievable: lowest {low:.0%} "
              f"{verdict(len(r8.shares) == TARGET_ROBOTS and low >= TARGET_RATE_SHARE)}")
        print(f"#   no log gap: {r8.missing} missing {verdict(r8.missing == 0)}")
        print(f"#   idle <= 3 % of a core per robot: {r8.idle:.1f} % "
              f"{verdict(r8.idle <= TARGET_IDLE)}")
        worst = max(r8.driving) if r8.driving else float("nan")
        print(f"#   driving <= 10 % of a core per robot: worst {worst:.1f} % "
              f"{verdict(bool(r8.driving) and worst <= TARGET_DRIVING)} (the shared processes "
              "over every drive, other robots' learning included)")
        if r8.driving_only is not None:
            print(f"#   (while no robot learned: {r8.driving_only:.1f} % per driving robot)")
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
    sys.exit(130)
