"""What a connected Foxglove viewer costs the link and the learner: figures with and without it.

Run: ``nice -n 10 .venv/bin/python benchmarks/bench_viewer.py [--n 3000] [--blocks 6] [--jobs 3]
[--conditions without,viewer,viewer-direct,...] [--harness real|hub] [--no-learner]
[--no-latency] [--payload]``.

1. Wheel-command latency on its real path (``_latency.ControlLoop``): a spawned hub (the
   supervisor's stand-in, with the viewer's watcher link), a spawned link stand-in publishing step
   counters at 20 Hz and echoing each wheel command, and this process as the learner answering
   each reading with a command; the time is the command's put to its echo (learner -> hub -> link
   -> hub -> learner), one way = half of it. Measured in blocks alternating over the conditions
   (:data:`CONDITIONS`): nothing more; ``epuck-hil view`` as ``run --foxglove`` starts it, on the
   hub's watcher link (the control-rate keys at most ``DOWNSAMPLED_HZ``), with a Foxglove
   WebSocket client (another process) of every channel, of the layout's topics
   (``docs/foxglove-layout.json``), or none; the peers on the hub's node endpoint, every message:
   the viewer with that client (``viewer-direct``), the same at the hub's priority
   (``viewer-unyielding``), a plain Zenoh subscriber of ``epuck/<robot>/**`` with a Python
   callback, one of ``learner/**`` only, a bare session receiving the wheel commands into a Zenoh
   ring (``ring``; ``ring-yielding`` at the viewer's priority). ``--harness hub``: this process
   is the hub and times its own puts to an echo at 50 Hz (:class:`HubLoop`), where one more
   receiver of each command shows most.
2. Learner ms/generation: a serving daemon runs the sine job from ``teach`` without and with
   ``--foxglove`` and a client of every channel, alternately (``--jobs`` each); the figure is the
   median of the generations' own ``elapsed_ms`` in each condition's logs.
3. ``--payload``: what the generations' drawing fields weigh (bytes on the bus and in
   ``/viz/scene``, build and encode time, log size), no bus.

Target: with the viewer, no figure more than 10 % worse.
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
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _latency import SPAWN, ControlLoop, EchoHub, one_way_line, ratio_line, spawn

from epuck_hil import bus as B
from epuck_hil import messages as m
from epuck_hil.viz.viewer import DOWNSAMPLED_HZ, NICE_INCREMENT

ROBOT = "epuck"
REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "docs" / "foxglove-layout.json"


def _epuck_hil(*args: str, **kwargs: Any) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "epuck_hil", *args], cwd=REPO,
                            stdin=subprocess.DEVNULL, **kwargs)


def layout_topics() -> set[str]:
    """The topics the layout's panels show (what the Foxglove app subscribes to with it)."""
    found: set[str] = set()

    def walk(node: Any) -> None:
        items = node.items() if isinstance(node, dict) else enumerate(node) \
            if isinstance(node, list) else ()
        for k, v in items:
            for text in (k, v):
                if isinstance(text, str) and text.startswith(("/viz/", "epuck/")):
                    found.add(text if text.startswith("/viz/") else
                              "/".join(text.split("/")[:2]) + "/"
                              + "/".join(text.split("/")[2:]).split(".")[0])
            if isinstance(v, (dict, list)):
                walk(v)

    walk(json.loads(LAYOUT.read_text()))
    return found


def foxglove_client(port: int, topics: list[str] | None, ready: Any, stop: Any,
                    counts: Any) -> None:
    """Spawn target: a Foxglove WebSocket client subscribed to ``topics`` (None: every
    advertised channel)."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    deadline = time.monotonic() + 60
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])  # type: ignore[list-item]
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with ws:
        subscribed: set[int] = set()
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the viewer stopped first
                return
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    new = [c["id"] for c in msg["channels"] if c["id"] not in subscribed
                           and (topics is None or c["topic"] in topics)]
                    subscribed.update(new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": cid, "channelId": cid} for cid in new]}))
                    ready.set()
            else:
                counts.value += 1


def plain_subscriber(locator: str, glob: str, ready: Any, stop: Any) -> None:
    """Spawn target: a client of the hub subscribed to ``epuck/<robot>/<glob>`` doing nothing
    (what any extra subscriber costs the hub: the peer of the viewer)."""
    with B.open_bus(B.Endpoint(locator).client_config(), ROBOT, source="plain") as bus:
        bus.subscribe(glob, lambda _key, _data: None)
        ready.set()
        while not stop.is_set():
            time.sleep(0.05)


class PlainSubscriber:
    """:func:`plain_subscriber` in a process, for a ``with`` block."""

    def __init__(self, locator: str, glob: str = "**") -> None:
        self.ready, self.stop = SPAWN.Event(), SPAWN.Event()
        self.process = spawn(plain_subscriber, locator, glob, self.ready, self.stop)

    def __enter__(self) -> PlainSubscriber:
        self.process.start()
        if not self.ready.wait(60):
            raise RuntimeError("the plain subscriber did not come up")
        time.sleep(1.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.process.join(10)


def ring_session(locator: str, suffixes: list[str], increment: int, ready: Any,
                 stop: Any) -> None:
    """Spawn target: a session receiving ``suffixes`` into Zenoh rings drained every
    ``BATCH_S`` (no Python per message), ``increment`` below its parent's priority: what one
    more session receiving each wheel command costs, without the viewer's work."""
    import zenoh

    from epuck_hil.viz.viewer import BATCH_S, RING_SIZE

    if increment:
        os.nice(increment)
    with B.open_bus(B.Endpoint(locator).client_config(), ROBOT, source="ring") as bus:
        rings = [bus.session.declare_subscriber(bus.key(s), zenoh.handlers.RingChannel(RING_SIZE))
                 for s in suffixes]
        ready.set()
        while not stop.wait(BATCH_S):
            for ring in rings:
                while (sample := ring.try_recv()) is not None:
                    sample.payload.to_bytes()


class RingSession(PlainSubscriber):
    """:func:`ring_session` of the wheel commands in a process, for a ``with`` block."""

    def __init__(self, locator: str, increment: int = 0) -> None:
        self.ready, self.stop = SPAWN.Event(), SPAWN.Event()
        self.process = spawn(ring_session, locator, ["cmd/wheels"], increment, self.ready,
                             self.stop)


def viewer_at_parent_priority(locator: str, port: int, ready: Any, stop: Any) -> None:
    """Spawn target: the live viewer as ``epuck-hil view`` runs it, but without
    :func:`~epuck_hil.viz.viewer.yield_to_nodes` (the peer that shows what yielding buys)."""
    from epuck_hil.viz.viewer import LiveViewer

    with B.open_bus(B.Endpoint(locator).client_config(), ROBOT, source="viewer") as bus, \
            LiveViewer(ROBOT, "127.0.0.1", port) as viewer:  # closed before its bus, as in view
        viewer.attach(bus)
        bus.declare_liveliness("viewer")
        ready.set()
        while not stop.wait(0.2):
            pass


class Client:
    """A Foxglove client process of the viewer on ``port`` subscribed to ``topics`` (None: every
    channel), for a ``with`` block."""

    def __init__(self, port: int, topics: list[str] | None = None) -> None:
        self.ready, self.stop = SPAWN.Event(), SPAWN.Event()
        self.frames = SPAWN.Value("q", 0)
        self.process = spawn(foxglove_client, port, topics, self.ready, self.stop, self.frames)

    def __enter__(self) -> Client:
        self.process.start()
        if not self.ready.wait(60):
            raise RuntimeError("the Foxglove client did not connect to the viewer")
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.process.join(10)


class Viewer:
    """``epuck-hil view`` on the hub plus a Foxglove client process subscribed to ``topics``
    (None: every channel; no client with ``client=False``), for a ``with`` block. With ``via``
    it joins on the hub's watcher link as ``run --foxglove`` starts it, else on the nodes'
    endpoint; ``yielding=False``: at the hub's priority (:func:`viewer_at_parent_priority`)."""

    def __init__(self, locator: str, topics: set[str] | None = None, client: bool = True,
                 yielding: bool = True, via: str | None = None) -> None:
        self.locator = locator
        self.via = via
        self.topics = sorted(topics) if topics is not None else None
        self.with_client = client
        self.yielding = yielding
        self.report = ""

    def __enter__(self) -> Viewer:
        port = B.free_tcp_port()
        self.stop = SPAWN.Event()
        self.proc: Any = None
        self.unyielded: Any = None
        if self.yielding:
            via = ["--via", self.via] if self.via else []
            self.proc = _epuck_hil("view", "--connect", self.locator, *via, "--foxglove",
                                   f":{port}", "--robot", ROBOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.DEVNULL)
        else:
            self.served = SPAWN.Event()
            self.unyielded = spawn(viewer_at_parent_priority, self.locator, port, self.served,
                                   self.stop)
            self.unyielded.start()
            if not self.served.wait(60):
                raise RuntimeError("the viewer did not come up")
        self.client = Client(port, self.topics)
        if self.with_client:
            self.client.__enter__()
        time.sleep(2.0)  # the viewer's session settles on the hub
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        if self.with_client:
            self.client.__exit__()
        if self.unyielded is not None:
            self.unyielded.join(15)
            return
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=15)
        self.report = out.decode().strip()


class HubLoop:
    """The hub-side harness (``--harness hub``): this process is the hub, with the watcher link,
    publishing a wheel command every ``HUB_PERIOD_S`` to an echo (``_latency.EchoHub``), step
    counters at 20 Hz from a thread; the time is the command's put to its echo. Its commands come
    faster than the follower sends them, and the hub's own put is timed: where one more receiver
    of each command shows most."""

    HUB_PERIOD_S = 0.02

    def __init__(self) -> None:
        from epuck_hil.viz.viewer import watcher_link

        endpoint = B.Endpoint.tcp()
        self.locator = endpoint.locator
        self.watcher = watcher_link(self.locator)
        self._hub = EchoHub(endpoint, endpoint.listen_config(None, self.watcher), robot=ROBOT)
        self._stop = threading.Event()

    def __enter__(self) -> HubLoop:
        self._hub.__enter__()
        self._traffic = threading.Thread(target=self._encoders, daemon=True)
        self._traffic.start()
        return self

    def _encoders(self) -> None:
        seq = 0
        while not self._stop.wait(0.05):
            self._hub.bus.publish("link/encoders", m.Encoders(
                t_ns=time.time_ns(), seq=seq, left=seq, right=-seq, raw_left=seq, raw_right=seq))
            seq += 1

    def round_trips(self, n: int) -> list[float]:
        """Command-to-echo times (s) of ``n`` commands."""
        return self._hub.round_trips(n, warmup=100, period_s=self.HUB_PERIOD_S)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._traffic.join(5)
        self._hub.__exit__()


def _via(loop: ControlLoop | HubLoop) -> str | None:
    return loop.watcher.locator if loop.watcher is not None else None


CONDITIONS: dict[str, Callable[[Any], Any]] = {
    "without": lambda _loop: contextlib.nullcontext(),
    "viewer": lambda loop: Viewer(loop.locator, via=_via(loop)),
    "viewer-layout": lambda loop: Viewer(loop.locator, layout_topics(), via=_via(loop)),
    "viewer-alone": lambda loop: Viewer(loop.locator, client=False, via=_via(loop)),
    "viewer-direct": lambda loop: Viewer(loop.locator),
    "viewer-unyielding": lambda loop: Viewer(loop.locator, yielding=False),
    "plain": lambda loop: PlainSubscriber(loop.locator),
    "plain-off-path": lambda loop: PlainSubscriber(loop.locator, "learner/**"),
    "ring": lambda loop: RingSession(loop.locator),
    "ring-yielding": lambda loop: RingSession(loop.locator, NICE_INCREMENT),
}
"""What runs beside the control loop in each condition: nothing more; the viewer on the hub's
watcher link with a client of every channel, of the layout's topics, or none; on the nodes'
endpoint (every wheel command reaches it) with a client of every channel, the same at the hub's
priority; a plain subscriber of ``**``; one of ``learner/**`` only; a bare session receiving the
wheel commands into a Zenoh ring, at the hub's priority and at the viewer's."""
LABELS = {
    "without": "without viewer",
    "viewer": "viewer + client (all)",
    "viewer-layout": "viewer + layout client",
    "viewer-alone": "viewer, no client",
    "viewer-direct": "same, every message",
    "viewer-unyielding": "same, not yielding",
    "plain": "plain subscriber (peer)",
    "plain-off-path": "plain, learner/** only",
    "ring": "ring session of wheels",
    "ring-yielding": "same, yielding",
}


def latency_blocks(n: int, blocks: int, conditions: list[str], harness: str = "real"
                   ) -> tuple[dict[str, list[float]], dict[str, str]]:
    """Command-to-echo times (s) by condition, in alternating blocks, on the real path
    (:class:`ControlLoop`) or the hub-side harness (:class:`HubLoop`); each viewer's report of
    its last block (what it received)."""
    results: dict[str, list[float]] = {name: [] for name in conditions}
    reports: dict[str, str] = {}
    with ControlLoop(robot=ROBOT) if harness == "real" else HubLoop() as loop:
        for _ in range(blocks):
            for name in conditions:
                with CONDITIONS[name](loop) as beside:
                    results[name] += loop.round_trips(n // blocks)
                if getattr(beside, "report", ""):
                    reports[name] = beside.report
    return results, reports


def _children(pid: int) -> dict[str, int]:
    """The ``epuck_hil`` sub-command of each child of ``pid`` → its pid."""
    found: dict[str, int] = {}
    with contextlib.suppress(OSError):
        for tid in os.listdir(f"/proc/{pid}/task"):
            for child in Path(f"/proc/{pid}/task/{tid}/children").read_text().split():
                with contextlib.suppress(OSError, ValueError, IndexError):
                    argv = Path(f"/proc/{child}/cmdline").read_bytes().decode().split("\0")
                    found[argv[argv.index("epuck_hil") + 1]] = int(child)
    return found


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def learner_job(logs: Path, generations: int, viewer: bool) -> tuple[list[float], dict[str, float]]:
    """The generations' ``elapsed_ms`` of one sine job on a serving daemon (logs in ``logs``),
    with ``viewer`` its ``--foxglove`` viewer and a client of every channel; and the CPU seconds
    of each of the daemon's nodes during the job."""
    locator = f"tcp/127.0.0.1:{B.free_tcp_port()}"
    port = B.free_tcp_port()
    foxglove = ["--foxglove", f"127.0.0.1:{port}"] if viewer else []
    daemon = _epuck_hil("run", "--serve", "--quiet", "--listen", locator, "--log-dir", str(logs),
                        *foxglove, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        deadline = time.monotonic() + 60
        while not list(logs.glob("*.mcap")) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(3.0)  # the nodes join the hub

        def teach() -> None:
            proc = _epuck_hil("teach", "--connect", locator, "--demo", "sine", "--generations",
                              str(generations), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
            _, err = proc.communicate(timeout=600)
            if proc.returncode != 0:  # the generations are logged all the same
                last = err.decode(errors="replace").strip().splitlines()[-1:]
                print(f"  (teach exited {proc.returncode}: {' '.join(last)})", file=sys.stderr)

        nodes = _children(daemon.pid)
        before = {name: _cpu_s(pid) for name, pid in nodes.items()}
        if viewer:
            with Client(port):
                teach()
        else:
            teach()
        cpu = {name: _cpu_s(pid) - before[name] for name, pid in nodes.items()}
    finally:
        daemon.send_signal(signal.SIGINT)
        daemon.wait(60)
    from epuck_hil.logs.reader import open_log

    elapsed: list[float] = []
    for path in sorted(logs.glob("*.mcap")):
        elapsed += [g.elapsed_ms for g in open_log(path).typed("learner/generation")]
    if not elapsed:
        raise RuntimeError(f"no generations logged in {logs}")
    return elapsed, cpu


def payload_figures(generations: int) -> None:
    """What the drawing fields cost: bytes per generation on the bus and in ``/viz/scene``, the
    time to build and encode them, and the log's size per generation with and without them
    (every generation drawn: the learner node draws one every ``DRAW_INTERVAL_S`` at most)."""
    from epuck_hil.logs.recorder import Recorder
    from epuck_hil.viz.learning import DRAW_INTERVAL_S, generation_fields
    from epuck_hil.viz.scene import VizListener
    from learner.demos import builtin_demo
    from learner.eda import learn
    from learner.params import LearnerParameters

    snapshots: list[Any] = []
    learn(builtin_demo("sine"), None, LearnerParameters(generations=generations), seed=1,
          on_snapshot=snapshots.append)
    job = m.JobRequest(job="j", demonstrations=[m.DemoSpec(name="sine")], arena=None,
                       parameters={}, scale=0.05, seed=1, mode="improved")
    sizes: dict[bool, int] = {}
    bus_bytes: list[int] = []
    scene_bytes: list[int] = []
    build_ms: list[float] = []
    plain_ms: list[float] = []
    with tempfile.TemporaryDirectory(prefix="ehp") as d:
        for drawn in (False, True):
            path = Path(d) / f"{drawn}.mcap"
            listener = VizListener()
            with Recorder(path, ROBOT) as rec:
                rec.record_message(m.key(ROBOT, "job/request"), m.encode(job))
                for snap in snapshots:
                    stats = snap.stats
                    t0 = time.perf_counter()
                    fields = generation_fields(snap) if drawn else {}
                    data = m.encode(m.Generation(
                        job="j", generation=stats.generation, best=None,
                        mean_selected=stats.mean_selected, mean_population=stats.mean_population,
                        area_fraction=stats.area_fraction, elapsed_ms=stats.elapsed_ms,
                        excluded=stats.excluded, **fields))
                    (build_ms if drawn else plain_ms).append((time.perf_counter() - t0) * 1e3)
                    if drawn:
                        bus_bytes.append(len(data))
                        derived = listener.on_message(m.decode(m.Generation, data),
                                                      time.time_ns())
                        scene_bytes.append(sum(len(v.data) for v in derived))
                    rec.record_message(m.key(ROBOT, "learner/generation"), data)
            sizes[drawn] = path.stat().st_size
    n = len(snapshots)
    bare = len(m.encode(m.Generation(job="j", generation=1, best=0.9, mean_selected=0.8,
                                     mean_population=0.5, area_fraction=0.1, elapsed_ms=15.0)))
    print(f"generation payload (sine, {n} generations, every one drawn):")
    print(f"  learner/generation {statistics.median(bus_bytes):,.0f} B (max {max(bus_bytes):,}),"
          f" /viz/scene {statistics.median(scene_bytes):,.0f} B; without the fields {bare} B")
    print(f"  build + encode {statistics.median(build_ms):.2f} ms per drawn generation "
          f"(without the fields {statistics.median(plain_ms):.2f} ms); drawn at most every "
          f"{DRAW_INTERVAL_S} s")
    print(f"  log (zstd chunks) {(sizes[True] - sizes[False]) / n / 1024:.1f} kB more per "
          f"drawn generation ({sizes[False] / 1024:.0f} kB → {sizes[True] / 1024:.0f} kB)")


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def main() -> None:
    """Run both measurements and print the figures and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="wheel commands per condition")
    parser.add_argument("--blocks", type=int, default=2, help="alternating blocks per condition")
    parser.add_argument("--generations", type=int, default=30, help="EDA generations per job")
    parser.add_argument("--jobs", type=int, default=2, help="jobs per condition, alternating")
    parser.add_argument("--conditions", default="without,viewer,viewer-direct",
                        help=f"latency conditions, comma-separated, of {', '.join(CONDITIONS)}")
    parser.add_argument("--harness", choices=["real", "hub"], default="real",
                        help="real: learner -> hub -> link at 20 Hz (default); hub: this "
                             "process the hub, commands at 50 Hz to an echo")
    parser.add_argument("--no-learner", action="store_true", help="latency only")
    parser.add_argument("--no-latency", action="store_true", help="learner only")
    parser.add_argument("--payload", action="store_true",
                        help="only the generation payload's figures (no bus)")
    args = parser.parse_args()
    if args.payload:
        payload_figures(args.generations)
        return
    conditions = args.conditions.split(",")
    unknown = set(conditions) - set(CONDITIONS)
    if unknown or "without" not in conditions:
        parser.error(f"--conditions: need 'without' and some of {', '.join(CONDITIONS)}")
    rates = ", ".join(f"{k} {hz:g} Hz" for k, hz in DOWNSAMPLED_HZ.items())
    path = "on its real path (learner -> hub -> link), one per step-counter reading at 20 Hz" \
        if args.harness == "real" else "hub -> echo at 50 Hz, step counters at 20 Hz"
    print(f"{os.cpu_count()} CPUs, load {_load()}; wheel-command latency {path}: {args.n} "
          f"commands per condition in {args.blocks} alternating blocks; watcher link: {rates}")
    if not args.no_latency:
        results, reports = latency_blocks(args.n, args.blocks, conditions, args.harness)
        print(f"  (load after: {_load()})")
        for name in conditions:
            print(one_way_line(LABELS[name], results[name]))
        for name in conditions[1:]:
            print(ratio_line(f"{LABELS[name]} / without", results[name], results["without"]))
        for name, report in reports.items():
            print(f"  {LABELS[name]}, its last block of {args.n // args.blocks} commands: {report}")
    if args.no_learner:
        return
    times: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory(prefix="ehv") as d:
        for k in range(args.jobs):
            for viewer in (False, True):
                elapsed, cpu = learner_job(Path(d) / f"{k}-{viewer}", args.generations, viewer)
                times[viewer] += elapsed
                print(f"  job {k + 1} {'with' if viewer else 'without'} viewer: median "
                      f"{statistics.median(elapsed):.1f} ms/generation; CPU s "
                      + ", ".join(f"{n} {c:.2f}" for n, c in sorted(cpu.items()))
                      + f"; load {_load()}", flush=True)
    print(f"learner (sine, {args.generations} generations, {args.jobs} jobs per condition, "
          f"run --serve [--foxglove] + teach, load after {_load()}):")
    for viewer, name in ((False, "without viewer"), (True, "--foxglove + client")):
        print(f"  {name:<22} median {statistics.median(times[viewer]):7.1f} ms/generation "
              f"(n={len(times[viewer])})")
    ratio = statistics.median(times[True]) / statistics.median(times[False])
    print(f"  ratio with/without: {ratio:.3f}")


if __name__ == "__main__":
    main()
