"""What a connected Foxglove viewer costs the link and the learner: figures with and without it.

Run: ``.venv/bin/python benchmarks/bench_viewer.py [--n 2000] [--generations 20]``.

1. Wheel-command latency: this process is the hub (as the supervisor is) and publishes a
   ``WheelCommand`` on ``cmd/wheels`` at 50 Hz; a spawned client (the stand-in for the link node)
   echoes it. Step counters flow at the link's 20 Hz all along. One-way latency = round trip / 2,
   measured in blocks alternating: nothing more; a plain Zenoh subscriber of ``epuck/<robot>/**``
   (the peer: what any extra subscriber costs the hub); ``epuck-hil view`` connected to the hub
   with a Foxglove WebSocket client (another process) subscribed to every channel.
2. Learner ms/generation: a serving daemon (``run --serve``) runs the sine job from ``teach``
   without and with the viewer and its client, alternately (``--jobs`` each); the figure is the
   median of the generations' own ``elapsed_ms`` in each condition's logs.

Target: with the viewer, no figure more than 10 % worse.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from epuck_hil import bus as B
from epuck_hil import messages as m

SPAWN = multiprocessing.get_context("spawn")
ROBOT = "epuck"
REPO = Path(__file__).resolve().parents[1]
COMMAND_PERIOD_S = 0.02
"""Wheel commands at 50 Hz: faster than the follower sends them (one per step-counter reading)."""


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _epuck_hil(*args: str, **kwargs: Any) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "epuck_hil", *args], cwd=REPO,
                            stdin=subprocess.DEVNULL, **kwargs)


def foxglove_client(port: int, ready: Any, stop: Any, counts: Any) -> None:
    """Spawn target: a Foxglove WebSocket client subscribed to every advertised channel."""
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
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    new = [c["id"] for c in msg["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": cid, "channelId": cid} for cid in new]}))
                    ready.set()
            else:
                counts.value += 1


def plain_subscriber(locator: str, ready: Any, stop: Any) -> None:
    """Spawn target: a client of the hub subscribed to ``epuck/<robot>/**`` doing nothing (what
    any extra subscriber costs the hub: the peer of the viewer)."""
    with B.open_bus(B.Endpoint(locator).client_config(), ROBOT, source="plain") as bus:
        bus.subscribe("**", lambda _key, _data: None)
        ready.set()
        while not stop.is_set():
            time.sleep(0.05)


class PlainSubscriber:
    """:func:`plain_subscriber` in a process, for a ``with`` block."""

    def __init__(self, locator: str) -> None:
        self.ready, self.stop = SPAWN.Event(), SPAWN.Event()
        self.process = SPAWN.Process(target=plain_subscriber, args=(locator, self.ready,
                                                                     self.stop), daemon=True)

    def __enter__(self) -> PlainSubscriber:
        self.process.start()
        if not self.ready.wait(60):
            raise RuntimeError("the plain subscriber did not come up")
        time.sleep(1.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.process.join(10)


class Viewer:
    """``epuck-hil view`` on the hub plus a Foxglove client process, for a ``with`` block."""

    def __init__(self, locator: str) -> None:
        self.locator = locator
        self.frames = SPAWN.Value("q", 0)

    def __enter__(self) -> Viewer:
        port = B.free_tcp_port()
        self.proc = _epuck_hil("view", "--connect", self.locator, "--foxglove", f":{port}",
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        self.ready, self.stop = SPAWN.Event(), SPAWN.Event()
        self.client = SPAWN.Process(target=foxglove_client,
                                    args=(port, self.ready, self.stop, self.frames), daemon=True)
        self.client.start()
        if not self.ready.wait(60):
            raise RuntimeError("the Foxglove client did not connect to the viewer")
        time.sleep(1.0)  # the viewer's session settles on the hub
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.client.join(10)
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=15)
        self.report = out.decode().strip()


def _encoder_traffic(bus: B.Bus, stop: threading.Event) -> None:
    """Step counters at the link's 20 Hz (what the viewer relays all the time)."""
    seq = 0
    while not stop.wait(0.05):
        bus.publish("link/encoders", m.Encoders(t_ns=time.time_ns(), seq=seq, left=seq,
                                                right=-seq, raw_left=seq, raw_right=seq))
        seq += 1


def latency_blocks(n: int, blocks: int) -> tuple[dict[str, list[float]], str]:
    """One-way latencies (s) by condition (nothing more, a plain subscriber, the viewer and its
    client), in alternating blocks; and the viewer's own report."""
    endpoint = B.Endpoint.tcp()
    ready, stop = SPAWN.Event(), SPAWN.Event()
    echo = SPAWN.Process(target=B.echo_node, args=(endpoint.locator, ROBOT, "cmd/wheels",
                                                   "echo/wheels", ready, stop), daemon=True)
    results: dict[str, list[float]] = {"without": [], "plain": [], "viewer": []}
    report = ""
    with B.Bus.open(endpoint.listen_config(), ROBOT, source="hub") as bus:
        echo.start()
        traffic_stop = threading.Event()
        traffic = threading.Thread(target=_encoder_traffic, args=(bus, traffic_stop), daemon=True)
        try:
            got = threading.Event()
            bus.subscribe("echo/wheels", lambda _k, _d: got.set())
            pub = bus.publisher("cmd/wheels")
            if not ready.wait(30) or not B.wait_for_subscriber(pub, 10):
                raise RuntimeError("echo process did not come up")
            traffic.start()

            def block(out: list[float], count: int, warmup: int = 100) -> None:
                for i in range(warmup + count):
                    data = m.encode(m.WheelCommand(t_ns=time.time_ns(), seq=i, left=512.0,
                                                   right=-512.0))
                    got.clear()
                    t0 = time.perf_counter()
                    pub.put(data)
                    if not got.wait(5):
                        raise RuntimeError(f"echo {i} lost")
                    if i >= warmup:
                        out.append((time.perf_counter() - t0) / 2)
                    time.sleep(COMMAND_PERIOD_S)

            for _ in range(blocks):
                block(results["without"], n // blocks)
                with PlainSubscriber(endpoint.locator):
                    block(results["plain"], n // blocks)
                with Viewer(endpoint.locator) as viewer:
                    block(results["viewer"], n // blocks)
                report = viewer.report
        finally:
            traffic_stop.set()
            stop.set()
            echo.join(10)
            if echo.is_alive():
                echo.kill()
    return results, report


def learner_job(logs: Path, generations: int, viewer: bool) -> list[float]:
    """The generations' ``elapsed_ms`` of one sine job on a serving daemon (logs in ``logs``)."""
    locator = f"tcp/127.0.0.1:{B.free_tcp_port()}"
    daemon = _epuck_hil("run", "--serve", "--quiet", "--listen", locator, "--log-dir", str(logs),
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        deadline = time.monotonic() + 60
        while not list(logs.glob("*.mcap")) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(3.0)  # the nodes join the hub

        def teach() -> None:
            code = _epuck_hil("teach", "--connect", locator, "--demo", "sine", "--generations",
                              str(generations), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL).wait(600)
            if code != 0:
                raise RuntimeError(f"teach exited {code}")

        if viewer:
            with Viewer(locator):
                teach()
        else:
            teach()
    finally:
        daemon.send_signal(signal.SIGINT)
        daemon.wait(60)
    from epuck_hil.logs.reader import open_log

    elapsed = []
    for path in sorted(logs.glob("*.mcap")):
        for msg in open_log(path).typed("learner/generation"):
            elapsed.append(msg.elapsed_ms)
    if not elapsed:
        raise RuntimeError(f"no generations logged in {logs}")
    return elapsed


def main() -> None:
    """Run both measurements and print the figures and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="wheel commands per condition")
    parser.add_argument("--blocks", type=int, default=2, help="alternating blocks per condition")
    parser.add_argument("--generations", type=int, default=30, help="EDA generations per job")
    parser.add_argument("--jobs", type=int, default=2, help="jobs per condition, alternating")
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPUs; wheel-command latency: {args.n} commands per condition in "
          f"{args.blocks} alternating blocks, step counters at 20 Hz")
    results, report = latency_blocks(args.n, args.blocks)
    without, with_viewer = results["without"], results["viewer"]
    for name, values in (("without viewer", without),
                         ("plain subscriber (peer)", results["plain"]),
                         ("with viewer + client", with_viewer)):
        us = [v * 1e6 for v in values]
        print(f"  {name:<24} one way p50 {_percentile(us, 0.5):7.1f} µs  "
              f"p99 {_percentile(us, 0.99):7.1f} µs  (n={len(us)})")
    p50 = _percentile(with_viewer, 0.5) / _percentile(without, 0.5)
    p99 = _percentile(with_viewer, 0.99) / _percentile(without, 0.99)
    print(f"  ratio with/without: p50 {p50:.3f}  p99 {p99:.3f}")
    plain50 = _percentile(results["plain"], 0.5) / _percentile(without, 0.5)
    plain99 = _percentile(results["plain"], 0.99) / _percentile(without, 0.99)
    print(f"  ratio plain subscriber/without: p50 {plain50:.3f}  p99 {plain99:.3f}")
    print(f"  viewer: {report}")
    times: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory(prefix="ehv") as d:
        for k in range(args.jobs):
            for viewer in (False, True):
                logs = Path(d) / f"{k}-{viewer}"
                times[viewer] += learner_job(logs, args.generations, viewer)
    base, n_base = statistics.median(times[False]), len(times[False])
    seen, n_seen = statistics.median(times[True]), len(times[True])
    print(f"learner (sine, {args.generations} generations, {args.jobs} jobs per condition, "
          "run --serve + teach):")
    print(f"  without viewer        median {base:7.1f} ms/generation (n={n_base})")
    print(f"  with viewer + client  median {seen:7.1f} ms/generation (n={n_seen})")
    print(f"  ratio with/without: {seen / base:.3f}")


if __name__ == "__main__":
    main()
