"""``epuck-hil fleet``: the fleet file (parsing, one-line errors) and fleets of simulated robots.

The end-to-end tests start real processes (``python -m epuck_hil fleet …``, ``teach``, ``sim``),
track them by pid and kill leftovers in teardown. Nothing here times anything: every wait is a
generous deadline for something that must happen.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from epuck_hil import cli
from epuck_hil.bus import free_tcp_port
from epuck_hil.fleet import LEARNER_NICE, pid_file
from epuck_hil.fleet_file import (
    DEFAULT_LISTEN,
    FleetFileError,
    diff_fleets,
    load_fleet,
    parse_fleet,
)
from epuck_hil.logs.reader import open_log
from tests.helpers.daemon import (
    Proc,
    ProcessTracker,
    alive,
    children_of,
    cmdline,
    epuck_hil_argv,
    moving_since,
    read_events,
    stopped_at,
    wait_for,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "fleet-example.toml"
TINY_EDA = ("--generations", "2", "--population", "20", "--selected", "5", "--scale", "0.03")
"""Learning quality is not the point: get to driving fast, on a short sine."""

# ---------------------------------------------------------------------------------- parsing


def test_example_file_parses() -> None:
    spec = load_fleet(EXAMPLE)
    assert [r.name for r in spec.robots] == ["r1", "r2"]
    r1, r2 = spec.robots
    assert r1.port == "epucksim://r1" and r1.dialect == "epuck1" and r1.max_speed is None
    assert r2.dialect == "epuck2" and r2.max_speed == 800 and r2.rate == 20.0
    assert r2.command_timeout == 0.5
    assert spec.bus.listen == DEFAULT_LISTEN and spec.bus.zenoh_config is None
    assert spec.log_dir == "logs" and spec.drivers == ()


def test_robot_arguments_carry_the_limits() -> None:
    r2 = load_fleet(EXAMPLE).robot("r2")
    assert r2 is not None
    link = r2.link_argv("tcp/127.0.0.1:1234")
    assert link[:1] == ["link"] and "--no-watchdog" not in link and "--parent-pid" not in link
    assert link[link.index("--max-speed") + 1] == "800"
    assert link[link.index("--robot") + 1] == "r2"
    learner = r2.learner_argv("tcp/127.0.0.1:1234", 42)
    assert learner[learner.index("--max-speed") + 1] == "600"  # below the link's clamp
    assert learner[learner.index("--parent-pid") + 1] == "42"


ROBOT = '[[robot]]\nname = "r1"\nport = "epucksim://"\n'

BAD_FILES = [
    # (text, line, what the line must say)
    ('[[robot]\nname = "r1"\n', 1, "not valid TOML"),
    ('colour = "red"\n' + ROBOT, 1, "colour: unknown field"),
    ('[bus]\nlisten = "tcp/10.0.0.1:7447"\n' + ROBOT, 2, "bus.listen"),
    ('[bus]\nlisten = "tcp/127.0.0.1:7447"\nzenoh_config = "x.json5"\n' + ROBOT, 3,
     "not both"),
    ('[bus]\nzenoh_config = "missing.json5"\n' + ROBOT, 2, "no such file"),
    ('[bus]\nport = 7447\n' + ROBOT, 2, "bus.port: unknown field"),
    (ROBOT + 'speed = 3\n', 4, "robot[1] (r1).speed: unknown field"),
    ('[[robot]]\nname = "r1"\n', 1, "robot[1] (r1): no port"),
    ('[[robot]]\nport = "epucksim://"\n', 1, "robot[1]: no name"),
    ('[[robot]]\nname = "r/1"\nport = "epucksim://"\n', 2, "robot[1] (r/1).name: 'r/1'"),
    ('[[robot]]\nname = "r1"\nport = ""\n', 3, "robot[1] (r1).port"),
    (ROBOT + 'dialect = "epuck3"\n', 4, "robot[1] (r1).dialect: 'epuck3'"),
    (ROBOT + 'max_speed = -5\n', 4, "robot[1] (r1).max_speed: -5"),
    (ROBOT + 'dialect = "epuck1"\nmax_speed = 1050\n', 5, "from 1 to 1000"),
    (ROBOT + 'max_speed = 2.5\n', 4, "max_speed: 2.5"),
    (ROBOT + 'rate = 0\n', 4, "robot[1] (r1).rate: 0"),
    (ROBOT + 'command_timeout = "soon"\n', 4, "command_timeout: 'soon'"),
    (ROBOT + 'rate = nan\n', 4, "rate: nan"),
    (ROBOT + '\n[[robot]]\nname = "r1"\nport = "epucksim://"\n', 6, "'r1' is named twice"),
    ('[[robot]]\nname = "a"\nport = "/dev/rfcomm0"\n[[robot]]\nname = "b"\n'
     'port = "/dev/rfcomm0"\n', 6, "port of another robot"),
    (ROBOT + '[[driver]]\nuser = "alice"\nrobots = ["r1"]\n', 4, "needs bus.zenoh_config"),
    ('robot = 3\n', 1, "[[robot]] table"),
    ('log_dir = 3\n' + ROBOT, 1, "log_dir: 3"),
]


@pytest.mark.parametrize(("text", "line", "what"), BAD_FILES)
def test_bad_fields_are_one_line(tmp_path: Path, text: str, line: int, what: str) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    with pytest.raises(FleetFileError) as caught:
        load_fleet(path)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"{path} line {line}: "), message
    assert what in message, message


def test_driver_errors(tmp_path: Path) -> None:
    hub = tmp_path / "hub.json5"
    hub.write_text("{}")
    bus = '[bus]\nzenoh_config = "hub.json5"\n'
    cases = [
        ('[[driver]]\nuser = "alice"\nrobots = ["r9"]\n', "'r9' is no robot of this file"),
        ('[[driver]]\nuser = "alice"\ncommon_name = "x"\nrobots = ["r1"]\n', "one of them"),
        ('[[driver]]\nuser = "alice"\nrobots = "r1"\n', "a list of robot names"),
        ('[[driver]]\ncommon_name = "pc1"\nrobots = ["r1"]\n', "drivers are users too"),
    ]
    for text, what in cases:
        path = tmp_path / "fleet.toml"
        path.write_text(bus + ROBOT + text)
        with pytest.raises(FleetFileError, match=re.escape(what)):
            load_fleet(path)
    path.write_text(bus + ROBOT + '[[driver]]\nuser = "alice"\nrobots = ["r1", "r1"]\n')
    spec = load_fleet(path)
    assert spec.drivers_by_subject() == {"alice": ["r1"]}
    assert spec.bus.zenoh_config == hub


def test_access_control_of_the_drivers(tmp_path: Path) -> None:
    from epuck_hil.fleet import access_control_section

    (tmp_path / "hub.json5").write_text("{}")
    spec = parse_fleet('[bus]\nzenoh_config = "hub.json5"\n' + ROBOT
                       + '[[robot]]\nname = "r2"\nport = "epucksim://"\n'
                       '[[driver]]\nuser = "alice"\nrobots = ["r1"]\n',
                       tmp_path / "fleet.toml")
    section = access_control_section(spec, ["epuck-hil"])
    assert section is not None and section["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in section["rules"]}
    subjects = {subject["id"]: subject for subject in section["subjects"]}
    keys_of: dict[str, set[str]] = {}
    for policy in section["policies"]:
        keys = {k for rule in policy["rules"] for k in rules[rule]["key_exprs"]}
        for subject in policy["subjects"]:
            for name in subjects[subject].get("usernames", [subject]):
                keys_of.setdefault(name, set()).update(keys)
    assert "epuck/r1/cmd/wheels" in keys_of["alice"]
    assert not any("r2" in k for k in keys_of["alice"])
    assert "epuck/*/cmd/wheels" in keys_of["epuck-hil"]  # the fleet's nodes: every robot


def test_cli_bad_file_exits_2_with_one_line(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text(ROBOT + "max_speed = 0\n")
    assert cli.main(["fleet", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path} line 4: robot[1] (r1).max_speed" in err
    assert cli.main(["fleet", str(tmp_path / "none.toml")]) == 2
    assert "cannot read the fleet file" in capsys.readouterr().err


def test_cli_check_and_reload_without_a_fleet(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["fleet", str(EXAMPLE), "--check"]) == 0
    out = capsys.readouterr().out
    assert "r1: epucksim://r1 (epuck1)" in out and "max speed 800" in out
    if not (pid_file(EXAMPLE).exists() and alive(json.loads(pid_file(EXAMPLE).read_text())["pid"])):
        assert cli.main(["fleet", str(EXAMPLE), "--reload"]) == 3
        assert "no fleet runs from" in capsys.readouterr().err


def test_diff_of_two_files(tmp_path: Path) -> None:
    old = parse_fleet(ROBOT + '[[robot]]\nname = "r2"\nport = "epucksim://"\n'
                      '[[robot]]\nname = "r3"\nport = "epucksim://"\n', tmp_path / "a.toml")
    new = parse_fleet(ROBOT + '[[robot]]\nname = "r3"\nport = "epucksim://"\nrate = 10\n'
                      '[[robot]]\nname = "r4"\nport = "epucksim://"\n', tmp_path / "a.toml")
    change = diff_fleets(old, new)
    assert [r.name for r in change.added] == ["r4"]
    assert [r.name for r in change.removed] == ["r2"]
    assert [(r.name, r.rate) for r in change.changed] == [("r3", 10.0)]


# ------------------------------------------------------------------------------ end to end


def fleet_text(port: int, robots: dict[str, str]) -> str:
    """A fleet file on ``tcp/127.0.0.1:PORT`` with ``robots`` (name → port URL)."""
    text = f'[bus]\nlisten = "tcp/127.0.0.1:{port}"\n'
    for name, url in robots.items():
        text += f'\n[[robot]]\nname = "{name}"\nport = "{url}"\n'
    return text


class RunningFleet:
    """An ``epuck-hil fleet`` process of a test, with helpers to find its nodes."""

    def __init__(self, tracker: ProcessTracker, path: Path, port: int, log_dir: Path) -> None:
        self.tracker = tracker
        self.path = path
        self.connect = f"tcp/127.0.0.1:{port}"
        self.proc: Proc = tracker.start(epuck_hil_argv("fleet", str(path), "--log-dir",
                                                       str(log_dir)))
        self.proc.start_readers()

    def said(self, text: str) -> bool:
        """True once the fleet printed a line containing ``text``."""
        return any(text in line for line in self.proc.stderr_lines)

    def wait_said(self, text: str, timeout: float = 90.0) -> None:
        """Wait for a line containing ``text`` (fail with the fleet's output if it never comes)."""
        if not wait_for(lambda: self.said(text) or self.proc.popen.poll() is not None, timeout):
            pytest.fail(f"the fleet never said {text!r}; stderr:\n{self.proc.stderr}")
        assert self.said(text), f"fleet exited; stderr:\n{self.proc.stderr}"

    def pids(self, robot: str) -> dict[str, int]:
        """``{"watchdog", "link", "learner"}`` pids of one robot (those found)."""
        found: dict[str, int] = {}
        for child in children_of(self.proc.pid):
            argv = cmdline(child)
            if "--robot" not in argv or argv[argv.index("--robot") + 1] != robot:
                continue
            self.tracker.track(child)
            if "learner" in argv:
                found["learner"] = child
            elif "link" in argv:
                found["watchdog"] = child
                nodes = children_of(child)
                if nodes:
                    found["link"] = nodes[0]
                    self.tracker.track(nodes[0])
        return found

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 90.0) -> int:
        """Signal the fleet and wait for its exit code."""
        self.proc.popen.send_signal(sig)
        return self.proc.wait(timeout)


@pytest.fixture
def fleet_dir(tmp_path: Path) -> Iterator[Path]:
    """A folder for a fleet file and its logs."""
    (tmp_path / "logs").mkdir()
    yield tmp_path


def teach(tracker: ProcessTracker, fleet: RunningFleet, robot: str, seed: int) -> Proc:
    """Start ``epuck-hil teach --robot ROBOT`` (the sine, tiny EDA) against the fleet."""
    proc = tracker.start(epuck_hil_argv("teach", "--robot", robot, "--connect", fleet.connect,
                                        "--seed", str(seed), *TINY_EDA))
    proc.start_readers()
    return proc


def job_of(proc: Proc) -> str:
    """The job id a ``teach`` process submitted (its stderr line)."""
    found = re.search(r"submitted job (\S+)", proc.stderr)
    assert found, proc.stderr
    return found.group(1)


def logs_by_robot(log_dir: Path) -> dict[str, list[Path]]:
    """The fleet's log files per robot (``<utc>-<robot>.mcap``)."""
    table: dict[str, list[Path]] = {}
    for path in sorted(log_dir.glob("*.mcap")):
        table.setdefault(path.stem.rsplit("-", 1)[1], []).append(path)
    return table


@pytest.mark.timeout(300)
@pytest.mark.xdist_group("daemon")
def test_two_robots_concurrent_jobs_one_log_each(tracker: ProcessTracker,
                                                 fleet_dir: Path) -> None:
    port = free_tcp_port()
    path = fleet_dir / "fleet.toml"
    path.write_text(fleet_text(port, {"r1": "epucksim://r1", "r2": "epucksim://r2"}))
    fleet = RunningFleet(tracker, path, port, fleet_dir / "logs")
    for robot in ("r1", "r2"):
        fleet.wait_said(f"{robot}: link connected")
    # the learners are nicer than the hub and the links: learning never starves them
    nodes = wait_for(lambda: (p := fleet.pids("r1")).keys() == {"watchdog", "link", "learner"}
                     and p, 30.0)
    assert nodes, fleet.pids("r1")
    base = os.getpriority(os.PRIO_PROCESS, fleet.proc.pid)
    hubs = [c for c in children_of(fleet.proc.pid) if "hub" in cmdline(c)]
    assert [os.getpriority(os.PRIO_PROCESS, p) for p in hubs] == [base], hubs
    assert os.getpriority(os.PRIO_PROCESS, nodes["link"]) == base
    assert os.getpriority(os.PRIO_PROCESS, nodes["learner"]) == min(19, base + LEARNER_NICE)
    jobs = {robot: teach(tracker, fleet, robot, seed) for seed, robot in enumerate(("r1", "r2"))}
    for robot, proc in jobs.items():
        assert proc.wait(240) == 0, f"{robot}: {proc.stderr}"
        assert "outcome reached" in proc.stdout
    ids = {robot: job_of(proc) for robot, proc in jobs.items()}
    assert fleet.stop() == 0, fleet.proc.stderr
    assert fleet.said("stopped (2 robots)")
    logs = logs_by_robot(fleet_dir / "logs")
    assert set(logs) == {"r1", "r2"}, logs
    for robot, paths in logs.items():
        assert all(str(p) in fleet.proc.stdout for p in paths), fleet.proc.stdout
        requests: list[str] = []
        for file in paths:
            log = open_log(file)
            assert log.complete, (file, log.problem)  # gaps (log.missing): benchmarks/fleet.py
            topics = {ch.topic for ch in log.channels if ch.topic.startswith("epuck/")}
            assert topics and all(t.startswith(f"epuck/{robot}/") for t in topics), topics
            requests += [m.job for m in log.typed("job/request")]
            results = list(log.typed("exec/result"))
            assert all(r.job == ids[robot] for r in results)
        assert requests == [ids[robot]], (robot, requests)


@pytest.mark.timeout(300)
@pytest.mark.xdist_group("daemon")
def test_reload_adds_and_removes_a_robot_without_touching_the_other(
        tracker: ProcessTracker, fleet_dir: Path) -> None:
    port = free_tcp_port()
    path = fleet_dir / "fleet.toml"
    path.write_text(fleet_text(port, {"r1": "epucksim://r1"}))
    fleet = RunningFleet(tracker, path, port, fleet_dir / "logs")
    fleet.wait_said("r1: link connected")
    before = wait_for(lambda: (p := fleet.pids("r1")).keys() == {"watchdog", "link", "learner"}
                      and p, 30.0)
    assert before, fleet.pids("r1")

    path.write_text(fleet_text(port, {"r1": "epucksim://r1", "r2": "epucksim://r2"}))
    assert cli.main(["fleet", str(path), "--reload"]) == 0
    fleet.wait_said("r2: link connected")
    assert fleet.said("1 added, 0 removed, 0 changed, 1 untouched")
    job = teach(tracker, fleet, "r2", 5)
    assert job.wait(240) == 0, job.stderr
    assert fleet.pids("r1") == before

    path.write_text("this is [not toml")
    fleet.proc.popen.send_signal(signal.SIGHUP)
    fleet.wait_said("reload refused, nothing changed")
    r2 = fleet.pids("r2")
    assert r2.keys() == {"watchdog", "link", "learner"}, r2

    path.write_text(fleet_text(port, {"r1": "epucksim://r1"}))
    fleet.proc.popen.send_signal(signal.SIGHUP)
    fleet.wait_said("r2: stopped (removed from the file)")
    assert wait_for(lambda: not any(alive(pid) for pid in r2.values()), 30.0), r2
    assert fleet.pids("r1") == before
    # a fleet killed outright still takes every child with it (each gets SIGTERM)
    children = children_of(fleet.proc.pid)
    assert children
    fleet.stop(signal.SIGKILL)
    assert wait_for(lambda: not any(alive(pid) for pid in [*children, *before.values()]),
                    60.0), [cmdline(pid) for pid in children if alive(pid)]


@pytest.mark.timeout(300)
@pytest.mark.xdist_group("daemon")
def test_sigkill_of_one_link_node_stops_that_robot_only(tracker: ProcessTracker,
                                                        fleet_dir: Path, pty_sim: object) -> None:
    sims = {robot: pty_sim() for robot in ("r1", "r2")}  # type: ignore[operator]
    port = free_tcp_port()
    path = fleet_dir / "fleet.toml"
    path.write_text(fleet_text(port, {robot: sim.path for robot, sim in sims.items()}))
    fleet = RunningFleet(tracker, path, port, fleet_dir / "logs")
    for robot in sims:
        fleet.wait_said(f"{robot}: link connected")
    jobs = {robot: teach(tracker, fleet, robot, seed) for seed, robot in enumerate(sims)}
    assert wait_for(lambda: moving_since(read_events(sims["r1"].events)) is not None, 180.0), \
        jobs["r1"].stderr
    victim = fleet.pids("r1")["link"]
    os.kill(victim, signal.SIGKILL)
    killed_at = time.monotonic()
    fleet.wait_said("r1: the link node is gone")
    assert jobs["r2"].wait(240) == 0, jobs["r2"].stderr  # the other robot finishes its job
    assert "outcome reached" in jobs["r2"].stdout
    # the watchdog stopped r1 (the padded S on its port) and restarted its node
    assert wait_for(lambda: "emergency stop sent on " + sims["r1"].path in fleet.proc.stderr,
                    30.0), fleet.proc.stderr
    assert wait_for(lambda: (p := fleet.pids("r1").get("link")) and p != victim, 60.0)
    assert stopped_at(read_events(sims["r1"].events), killed_at) is not None
    jobs["r1"].wait(240)
    assert fleet.stop() == 0, fleet.proc.stderr


class _StubNode:
    """Stands for a NodeProcess: records that it was stopped."""

    def __init__(self) -> None:
        self.stopped = False

    def stop(self, timeout: float = 8.0, grace: float = 0.0) -> int:
        self.stopped = True
        return 0

    def poll(self) -> int | None:
        return 0 if self.stopped else None


def test_a_robot_of_the_wrong_dialect_is_stopped_and_kept_stopped(tmp_path: Path) -> None:
    from epuck_hil.fleet import Fleet, _Robot
    from epuck_hil.messages import LinkStatus

    spec = parse_fleet(ROBOT + 'dialect = "epuck2"\n', tmp_path / "fleet.toml")
    lines: list[str] = []
    fleet = Fleet(spec, out=lines.append)
    robot = _Robot(spec.robots[0])
    link, learner = _StubNode(), _StubNode()
    robot.link, robot.learner = link, learner  # type: ignore[assignment]
    fleet.robots["r1"] = robot

    def status(dialect: str) -> LinkStatus:
        return LinkStatus(connected=True, port="epucksim://", dialect=dialect,
                          firmware="asercom", retries=0, timeouts=0, reconnects=0, resyncs=0,
                          transactions=1, state="connected", t_ns=1)

    fleet._on_status(robot, status("epuck2"))
    assert not link.stopped and robot.refused is None
    fleet._on_status(robot, status("epuck1"))
    assert link.stopped and learner.stopped
    assert robot.refused is not None and robot.link is None
    assert any("answers as an epuck1, the file says epuck2" in line for line in lines), lines
