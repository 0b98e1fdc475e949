"""``epuck-hil info LOG [--json]``: what a run's log holds, and whether it needs ``recover``."""

from __future__ import annotations

import argparse
import datetime as _dt
import itertools
import json
import sys
from typing import Any

from epuck_hil import exitcodes
from epuck_hil.logs.reader import LogError, RunLog, open_log

MAX_FAULTS_SHOWN = 20
"""Faults listed in full (all of them are counted)."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``info`` sub-command."""
    parser = subparsers.add_parser(
        "info",
        help="summary of a log: duration, robot, job, channels, fitness, faults",
        description="Summarise an epuck-hil MCAP log. A log without its footer is read as far "
        "as it goes and reported as needing `epuck-hil recover`.",
    )
    parser.add_argument("log", metavar="LOG", help="the MCAP log")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
    return parser


def _maybe_json(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return text


def _utc(t_ns: int | None) -> str | None:
    if t_ns is None:
        return None
    return _dt.datetime.fromtimestamp(t_ns / 1e9, _dt.UTC).isoformat()


def summarise(log: RunLog) -> dict[str, Any]:
    """The ``info`` summary of a log as a JSON-ready dict."""
    meta = log.metadata
    channels = []
    for ch in log.channels:
        span = ((ch.last_log_time or 0) - (ch.first_log_time or 0)) / 1e9
        channels.append({
            "topic": ch.topic,
            "schema": ch.schema_name,
            "count": ch.count,
            "rate_hz": round((ch.count - 1) / span, 3) if ch.count > 1 and span > 0 else None,
            "malformed": ch.malformed,
            "missing": ch.missing,
        })
    request = log.last("job/request")
    learned = log.last("learner/result")
    executed = log.last("exec/result")
    faults = list(itertools.islice(log.typed("fault"), MAX_FAULTS_SHOWN))
    fault_count = sum(ch.count for ch in log.channels
                      if ch.suffix == "fault" and ch.schema_name is not None)
    seed = _maybe_json(meta.get("seed"))
    return {
        "path": str(log.path),
        "complete": log.complete,
        "needs_recover": not log.complete and not log.being_written,
        "being_written": log.being_written,
        "problem": log.problem,
        "start_utc": _utc(log.start_ns),
        "duration_s": round(log.duration_s, 6),
        "messages": log.message_count,
        "missing": log.missing,
        "robot": log.robot,
        "dialect": meta.get("dialect"),
        "port": meta.get("port"),
        "firmware": meta.get("firmware"),
        "job": meta.get("job") or (request.job if request else None),
        "mode": meta.get("mode") or (request.mode if request else None),
        "parameters": _maybe_json(meta.get("parameters"))
        or (learned.parameters if learned else None),
        "seed": seed if seed is not None else (learned.seed if learned else None),
        "versions": {
            "epuck_hil": meta.get("epuck_hil_version"),
            "zenoh": meta.get("zenoh_version"),
            "mcap": meta.get("mcap_version"),
        },
        "channels": channels,
        "learned": None if learned is None else {
            "fitness": learned.fitness,
            "generations": learned.generations,
            "mean_distance": learned.mean_distance,
            "path_points": len(learned.path),
        },
        "executed": None if executed is None else {
            "fitness": executed.fitness,
            "final_error_m": executed.final_error_m,
            "duration_s": executed.duration_s,
            "outcome": executed.outcome,
        },
        "fault_count": fault_count,
        "faults": [
            {"source": f.source, "kind": f.kind, "detail": f.detail, "utc": _utc(f.t_ns)}
            for f in faults
        ],
        "malformed": sum(ch.not_json if ch.not_json else ch.count
                         for ch in log.channels if ch.malformed),
        "previous_log": meta.get("previous_log"),
        "next_log": meta.get("next_log"),
    }


def _num(value: float | None, spec: str) -> str:
    """A number in ``spec`` format, or ``-`` for a value the log does not have."""
    return "-" if value is None else format(value, spec)


def _text(info: dict[str, Any]) -> str:
    lines = [f"log        {info['path']}"]
    if info.get("previous_log") or info.get("next_log"):
        lines.append(f"session    previous {info.get('previous_log') or '-'}   "
                     f"next {info.get('next_log') or '-'}")
    gaps = ", ".join(f"{c['missing']} on {c['topic']}" for c in info["channels"] if c["missing"])
    if info["complete"] and info["missing"]:
        lines.append(f"status     finished, but {info['missing']} message(s) missing "
                     f"(sequence gaps: {gaps})")
    elif info["complete"]:
        lines.append("status     complete (finished summary, no sequence gaps)")
    elif info["being_written"]:
        lines.append("status     being written by a running daemon (read as far as it goes)")
    else:
        lines.append(f"status     INCOMPLETE ({info['problem']}): "
                     f"run `epuck-hil recover {info['path']} -o OUT`")
    if not info["complete"] and info["missing"]:
        lines.append(f"missing    {info['missing']} message(s) (sequence gaps: {gaps})")
    lines.append(f"start      {info['start_utc']}   duration {info['duration_s']:.3f} s   "
                 f"{info['messages']} messages")
    lines.append(f"robot      {info['robot']}   dialect {info['dialect']}   port {info['port']}"
                 f"   firmware {info['firmware']}")
    lines.append(f"job        {info['job']}   mode {info['mode']}   seed {info['seed']}")
    lines.append(f"parameters {json.dumps(info['parameters'], sort_keys=True)}")
    v = info["versions"]
    lines.append(f"versions   epuck-hil {v['epuck_hil']}, zenoh {v['zenoh']}, mcap {v['mcap']}")
    lines.append("channels")
    width = max((len(c["topic"]) for c in info["channels"]), default=10)
    for c in info["channels"]:
        rate = f"{c['rate_hz']:9.2f} Hz" if c["rate_hz"] is not None else "        - Hz"
        flag = "  MALFORMED" if c["malformed"] else ""
        lines.append(f"  {c['topic']:<{width}}  {c['count']:>8}  {rate}  "
                     f"{c['schema'] or '(no schema)'}{flag}")
    learned, executed = info["learned"], info["executed"]
    lines.append("learned    " + ("-" if learned is None else
                 f"fitness {learned['fitness']:.4f} after {learned['generations']} generations"))
    lines.append("executed   " + ("-" if executed is None else
                 f"fitness {_num(executed['fitness'], '.4f')}, "
                 f"final error {_num(executed['final_error_m'], '.4f')} m, "
                 f"{_num(executed['duration_s'], '.2f')} s, {executed['outcome']}"))
    lines.append(f"faults     {info['fault_count']}")
    for f in info["faults"]:
        lines.append(f"  {f['utc']}  {f['source']}: {f['kind']}: {f['detail']}")
    if info["fault_count"] > len(info["faults"]):
        lines.append(f"  (the first {len(info['faults'])} shown)")
    if info["malformed"]:
        lines.append(f"malformed  {info['malformed']} message(s) failed validation")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the summary of ``args.log``; exit 2 with one line if it cannot be read."""
    try:
        log = open_log(args.log, allow_incomplete=True)
    except LogError as err:
        print(f"epuck-hil info: {err}", file=sys.stderr)
        return exitcodes.BAD_INPUT
    info = summarise(log)
    print(json.dumps(info, indent=2) if args.json else _text(info))
    return exitcodes.OK
