"""``epuck-hil teach``: submit a job to a serving daemon and follow it to the end."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from epuck_hil.commands import _common
from epuck_hil.commands.run import add_learner_options, learner_parameters


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``teach`` sub-command."""
    parser = subparsers.add_parser(
        "teach", help="submit a job to a serving daemon (epuck-hil run --serve) and follow it",
        description="Submit a demonstration to a daemon started with `epuck-hil run --serve`, "
                    "print its progress, and exit with the job's outcome.")
    add_learner_options(parser)
    parser.add_argument("--scale", type=float, default=None, metavar="M",
                        help="metres per demonstration unit on the floor (default 0.05)")
    parser.add_argument("--timeout", type=float, default=600.0, metavar="S",
                        help="give up after this long (default 600 s)")
    _common.add_robot(parser)
    _common.add_bus(parser, default_connect="tcp/127.0.0.1:7447")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Submit the job, print generations and results, return 0 when the robot reached the goal."""
    from epuck_hil import exitcodes
    from epuck_hil.messages import ExecResult, Fault, Generation, LearnerResult
    from epuck_hil.supervisor import build_job

    job = build_job(args.demo or ["sine"], args.arena, mode=args.mode, seed=args.seed,
                    scale=args.scale, parameters=learner_parameters(args))
    job_id = job.request.job
    done = threading.Event()
    alive = threading.Event()
    outcome: dict[str, Any] = {}
    stop = _common.stop_on_signals()

    def on_generation(msg: Generation) -> None:
        if msg.job == job_id:
            print(f"generation {msg.generation:3d}: best {msg.best:.3f}  selected "
                  f"{msg.mean_selected:.3f}", file=sys.stderr)

    def on_learned(msg: LearnerResult) -> None:
        if msg.job == job_id:
            print(f"learned: fitness {msg.fitness:.3f}", file=sys.stderr)

    def on_exec(msg: ExecResult) -> None:
        if msg.job == job_id:
            outcome["result"] = msg
            done.set()

    def on_fault(msg: Fault) -> None:
        print(f"fault from {msg.source}: {msg.kind}: {msg.detail}", file=sys.stderr)

    bus = _common.open_node_bus(args, "teach")
    try:
        bus.subscribe_typed("learner/generation", on_generation)
        bus.subscribe_typed("learner/result", on_learned)
        bus.subscribe_typed("exec/result", on_exec)
        bus.subscribe_typed("fault", on_fault)
        bus.watch_liveliness("learner", lambda up: alive.set() if up else alive.clear())
        if not alive.wait(10.0):
            print(f"epuck-hil teach: no learner node on {args.connect or args.zenoh_config} "
                  "(is `epuck-hil run --serve` running?)", file=sys.stderr)
            return exitcodes.JOB_FAILED
        time.sleep(0.2)
        bus.publish("job/request", job.request)
        print(f"epuck-hil teach: submitted job {job_id}", file=sys.stderr)
        deadline = time.monotonic() + args.timeout
        while not done.wait(0.1):
            if stop.is_set():
                return exitcodes.INTERRUPTED
            if time.monotonic() > deadline:
                print(f"epuck-hil teach: job {job_id} not done after {args.timeout:.0f} s",
                      file=sys.stderr)
                return exitcodes.JOB_FAILED
        result = outcome["result"]
        print(f"executed fitness {result.fitness:.3f}, final error "
              f"{result.final_error_m * 1000:.1f} mm, outcome {result.outcome}")
        return exitcodes.OK if result.outcome == "reached" else exitcodes.JOB_FAILED
    finally:
        bus.close()
