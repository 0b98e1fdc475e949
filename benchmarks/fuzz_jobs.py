"""Fuzz ``job/request`` payloads: ≥ 10 000 cases at the learner node's boundary, then a live
serving daemon fed fuzzed payloads, which must still be serving afterwards.

Run: ``.venv/bin/python benchmarks/fuzz_jobs.py [--cases 10000] [--daemon 300]``.

Prints how many payloads were malformed, refused (a rule broken, one line) or checked jobs, and
for the daemon part how many ``exec/result`` came back and whether both nodes are still up and a
valid job still runs. Any traceback, or an exception other than the two refusals, ends the
script with exit 1. The strategy is the suite's (``tests/faults/test_job_fuzz.py``).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from tempfile import TemporaryDirectory

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from epuck_hil import messages
from epuck_hil.bus import Bus, Endpoint, free_tcp_port, wait_for_subscriber
from tests.faults.test_job_fuzz import JOBS, VALID_JOB, boundary, payload_of


def fuzz_boundary(cases: int) -> Counter[str]:
    """Run ``cases`` drawn documents (and raw bytes) through the boundary; count outcomes."""
    outcomes: Counter[str] = Counter()

    @settings(max_examples=cases, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=JOBS.map(payload_of) | st.binary(max_size=80))
    def run(data: bytes) -> None:
        outcomes[boundary(data)] += 1

    run()
    return outcomes


def fuzz_daemon(count: int) -> dict[str, object]:
    """Start ``run --serve``, publish ``count`` fuzzed payloads, then a valid job; report."""
    payloads: list[bytes] = []

    @settings(max_examples=count, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=JOBS.map(payload_of))
    def collect(data: bytes) -> None:
        # a checked job would be learned and driven: keep the fuzz to what must be refused
        if boundary(data) != "job":
            payloads.append(data)

    collect()
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    with TemporaryDirectory() as tmp:
        # the daemon's output into a file: a pipe nobody reads fills and blocks its writers
        err_path = Path(tmp) / "stderr.txt"
        err_file = open(err_path, "w")  # noqa: SIM115 - closed below
        daemon = subprocess.Popen(
            [sys.executable, "-m", "epuck_hil", "run", "--serve", "--listen", locator,
             "--log-dir", tmp, "--port", "epucksim://?baud=0&latency_ms=0&jitter_ms=0",
             "--quiet"], stdout=subprocess.DEVNULL, stderr=err_file)
        try:
            results: list[messages.ExecResult] = []
            up = threading.Event()
            deadline = time.monotonic() + 60
            while True:
                try:
                    bus = Bus.open(Endpoint(locator).client_config(), "epuck", source="fuzz")
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)
            with bus:
                bus.subscribe_typed("exec/result", results.append)
                bus.watch_liveliness("learner", lambda alive: up.set() if alive else None)
                if not up.wait(60):
                    raise RuntimeError("the daemon's learner never came up")
                pub = bus.publisher("job/request")
                wait_for_subscriber(pub, 10)
                for data in payloads:
                    pub.put(data)
                time.sleep(2.0)
                refused = len(results)
                final = {**VALID_JOB, "job": "fuzz-final"}
                bus.publish("job/request", messages.from_dict(messages.JobRequest, final))
                asked = time.monotonic()
                while (time.monotonic() < asked + 300
                       and not any(r.job == "fuzz-final" for r in results)):
                    time.sleep(0.2)
                valid = [r.outcome for r in results if r.job == "fuzz-final"]
                valid_after_s = round(time.monotonic() - asked, 1)
                answered = len(results)
            alive = daemon.poll() is None
            nodes = len(_children(daemon.pid)) if alive else 0
        finally:
            daemon.send_signal(signal.SIGINT)
            try:
                daemon.wait(timeout=60)
            except subprocess.TimeoutExpired:
                daemon.kill()
                daemon.wait()
            err_file.close()
            stderr = err_path.read_text(errors="replace")
    if "Traceback" in stderr:
        print(stderr[stderr.index("Traceback"):][:3000], file=sys.stderr)
    return {"published": len(payloads), "failed_results": refused, "still_serving": alive,
            "valid_job_after": valid, "valid_job_s": valid_after_s, "results": answered,
            "nodes_alive": nodes,
            "exit_code": daemon.returncode,
            "traceback": "Traceback" in stderr}


def _children(pid: int) -> list[int]:
    """Child pids of ``pid`` (the daemon's two nodes while it serves)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text()
        found += [int(p) for p in text.split()]
    return found


def main() -> int:
    """Run both parts and print the figures; exit 1 on a crash or a dead daemon."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=10_000)
    parser.add_argument("--daemon", type=int, default=300, metavar="N",
                        help="fuzzed payloads for the live daemon (0: skip)")
    args = parser.parse_args()
    started = time.monotonic()
    outcomes = fuzz_boundary(args.cases)
    print(f"boundary: {sum(outcomes.values())} cases in {time.monotonic() - started:.0f} s: "
          + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    if args.daemon <= 0:
        return 0
    report = fuzz_daemon(args.daemon)
    print("daemon: " + json.dumps(report))
    ok = (report["still_serving"] and report["valid_job_after"] == ["reached"]
          and report["nodes_alive"] == 2
          and not report["traceback"] and report["exit_code"] == 130)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
