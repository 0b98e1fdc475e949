"""``epuck-hil teach``: submit a job to a serving daemon and follow it, or cancel one."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from epuck_hil.commands import _common
from epuck_hil.commands.run import add_learner_options, learner_parameters

CANCEL_WAIT_S = 5.0
"""How long ``teach`` waits for the daemon to confirm a cancel (the job's ``exec/result``)."""

LEARNER_GONE_S = 5.0
"""How long the learner's liveliness token may be gone before ``teach`` fails the job: on a
loaded machine a session can miss its lease, and its tokens come back once it reconnects."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register the ``teach`` sub-command."""
    parser = subparsers.add_parser(
        "teach", help="submit a job to a serving daemon (epuck-hil run --serve) and follow it",
        description="Submit a demonstration to a daemon started with `epuck-hil run --serve`, "
                    "print its progress, and exit with the job's outcome. The daemon runs one "
                    "job at a time: a job submitted while another runs waits its turn. Ctrl-C "
                    "cancels the job on the daemon (the robot is stopped).")
    add_learner_options(parser)
    _common.add_scale(parser)
    _common.add_robot_radius(parser)
    parser.add_argument("--timeout", type=_common.positive_float, default=600.0, metavar="S",
                        help="give up after this long, cancelling the job (default 600 s)")
    parser.add_argument("--cancel", metavar="JOB", default=None,
                        help="cancel the job JOB on the daemon (queued or running) and exit")
    _common.add_robot(parser)
    _common.add_bus(parser, default_connect="tcp/127.0.0.1:7447")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Submit the job (or cancel one), print progress on stderr and the result on stdout;
    0 when the robot reached the goal, 1 when the job failed or was cancelled."""
    from epuck_hil import exitcodes
    from epuck_hil.jobs import build_job
    from epuck_hil.messages import ExecResult, Fault, Generation, JobCancel, LearnerResult
    from epuck_hil.nodes.supervisor import describe_generation, describe_result

    job_id: str
    job = None
    if args.cancel is not None:
        job_id = args.cancel
    else:
        job = build_job(args.demo or ["sine"], args.arena, mode=args.mode, seed=args.seed,
                        scale=args.scale, parameters=learner_parameters(args),
                        robot_radius_m=args.robot_radius)
        job_id = job.request.job
    done = threading.Event()
    alive = threading.Event()
    outcome: dict[str, Any] = {}
    stop = _common.stop_on_signals()
    where = args.zenoh_config or args.connect

    def on_generation(msg: Generation) -> None:
        if msg.job == job_id:
            print(describe_generation(msg), file=sys.stderr)

    def on_learned(msg: LearnerResult) -> None:
        if msg.job == job_id:
            outcome["learned"] = msg

    def on_exec(msg: ExecResult) -> None:
        if msg.job == job_id:
            outcome["result"] = msg
            done.set()

    def on_fault(msg: Fault) -> None:
        print(f"fault from {msg.source}: {msg.kind}: {msg.detail}", file=sys.stderr)

    def cancel(bus: Any, why: str) -> int:
        bus.publish("job/cancel", JobCancel(job=job_id, t_ns=time.time_ns()))
        print(f"epuck-hil teach: {why}: cancelling job {job_id} on the daemon", file=sys.stderr)
        if done.wait(CANCEL_WAIT_S):
            print(describe_result(outcome["result"]))
        else:
            print(f"epuck-hil teach: the daemon on {where} did not confirm the cancel of job "
                  f"{job_id} within {CANCEL_WAIT_S:.0f} s", file=sys.stderr)
        return exitcodes.JOB_FAILED

    bus = _common.open_node_bus(args, "teach")
    try:
        bus.subscribe_typed("learner/generation", on_generation)
        bus.subscribe_typed("learner/result", on_learned)
        bus.subscribe_typed("exec/result", on_exec)
        bus.subscribe_typed("fault", on_fault)
        # the learner's token comes from the daemon's own learner node: a stranger's process
        # cannot declare it on an authenticated bus
        bus.watch_liveliness("learner", lambda up: alive.set() if up else alive.clear())
        if not alive.wait(10.0):
            print(f"epuck-hil teach: no learner node for robot {args.robot} on {where} "
                  f"({_learners_hint(bus)})", file=sys.stderr)
            return exitcodes.JOB_FAILED
        if job is None:
            time.sleep(0.2)
            return cancel(bus, "asked to")
        time.sleep(0.2)
        bus.publish("job/request", job.request)
        print(f"epuck-hil teach: submitted job {job_id}", file=sys.stderr)
        deadline = time.monotonic() + args.timeout
        gone_since: float | None = None
        while not done.wait(0.1):
            now = time.monotonic()
            if stop.is_set():
                cancel(bus, "interrupted")
                return exitcodes.INTERRUPTED
            if now > deadline:
                return cancel(bus, f"not done after {args.timeout:.0f} s")
            if alive.is_set():
                gone_since = None
            elif gone_since is None:
                gone_since = now
            elif now - gone_since > LEARNER_GONE_S:
                print(f"epuck-hil teach: the daemon's learner node on {where} went away "
                      f"before job {job_id} finished (gone for {LEARNER_GONE_S:.0f} s)",
                      file=sys.stderr)
                return exitcodes.JOB_FAILED
        result: ExecResult = outcome["result"]
        learned = outcome.get("learned")
        if learned is not None:
            print(f"learned: fitness {learned.fitness:.3f} after {learned.generations} "
                  "generations")
        print(describe_result(result))
        if result.outcome != "reached":
            print(f"epuck-hil teach: job {job_id} {result.outcome}"
                  + (f": {result.detail}" if result.detail else ""), file=sys.stderr)
            return exitcodes.JOB_FAILED
        return exitcodes.OK
    finally:
        bus.close()


def _learners_hint(bus: Any, listen_s: float = 0.5) -> str:
    """What to do when the robot has no learner: the robots that have one (``--robot``), or
    what to start."""
    from epuck_hil.bus import NetworkBus

    robots: set[str] = set()
    session = getattr(bus, "session", None)
    if session is not None:
        net = NetworkBus(session, source="teach", owns_session=False)
        try:
            net.watch_robots(lambda robot, name, up: robots.add(robot)
                             if up and name == "learner" else None)
            time.sleep(listen_s)
        finally:
            net.close()
    if robots:
        return f"learners serve {', '.join(sorted(robots))}: pick one with --robot NAME"
    return ("start `epuck-hil run --serve`, `epuck-hil fleet FILE` or `epuck-hil learner`, "
            "or give the endpoint of one with --connect / --zenoh-config")
