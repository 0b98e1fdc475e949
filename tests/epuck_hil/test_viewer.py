"""The Foxglove viewer: the /viz scene from bus messages, the live viewer and the log player, seen
through a small client of the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1``), as the
Foxglove app speaks it."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import struct
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from websockets.sync.client import ClientConnection, connect

from epuck_hil import messages as m
from epuck_hil.logs.recorder import Recorder
from epuck_hil.viz import scene as viz
from epuck_hil.viz.learning import (
    BEST_POINTS,
    OUTLINE_POINTS,
    POPULATION_PATHS,
    POPULATION_POINTS,
    GenerationDrawer,
    area_outline,
    generation_fields,
)
from epuck_hil.viz.viewer import (
    BATCH_S,
    LiveViewer,
    LogPlayer,
    ViewerError,
    is_loopback,
    parse_address,
)
from epuck_hil.viz.viewer import (
    SUBPROTOCOL as SERVED_SUBPROTOCOL,
)
from tests.epuck_hil.test_messages import SAMPLES

pytestmark = pytest.mark.timeout(60)

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA, TIME, PLAYBACK_STATE = 1, 2, 5
PLAYBACK_CONTROL_REQUEST = 3
PLAY, PAUSE = 0, 1


@dataclass
class Received:
    """One message data frame: the channel's topic, log time (ns) and the decoded JSON."""

    topic: str
    log_time: int
    value: Any


class FoxgloveClient:
    """Connect, read the advertisements, subscribe by topic, collect what arrives."""

    def __init__(self, url: str, timeout: float = 10.0) -> None:
        self._stack = contextlib.ExitStack()
        self.ws: ClientConnection = self._stack.enter_context(
            connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout))  # type: ignore[list-item]
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self.received: list[Received] = []
        self.times: list[int] = []
        self.playback_states: list[dict[str, Any]] = []
        self._validators: dict[int, jsonschema.Draft202012Validator] = {}

    @property
    def subprotocol(self) -> str | None:
        """The subprotocol the server accepted."""
        return self.ws.subprotocol

    def topics(self) -> dict[str, dict[str, Any]]:
        """Advertised channels by topic."""
        return {c["topic"]: c for c in self.channels.values()}

    def poll(self, seconds: float) -> None:
        """Read frames for ``seconds``."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            self._handle(frame)

    def wait_for(self, predicate: Any, timeout: float) -> bool:
        """Read frames until ``predicate(self)`` or ``timeout``."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                frame = self.ws.recv(timeout=min(left, 0.2))
            except TimeoutError:
                continue
            self._handle(frame)
        return True

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                for channel in msg["channels"]:
                    self.channels[channel["id"]] = channel
            elif msg["op"] == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(cid, None)
            return
        opcode = frame[0]
        if opcode == MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            channel = self.channels[self.subscriptions[sub_id]]
            self.received.append(Received(channel["topic"], log_time, json.loads(frame[13:])))
        elif opcode == TIME:
            self.times.append(struct.unpack_from("<Q", frame, 1)[0])
        elif opcode == PLAYBACK_STATE:
            status, current, speed, did_seek, n = struct.unpack_from("<BQfBI", frame, 1)
            self.playback_states.append({"status": status, "current_time": current,
                                         "speed": speed, "did_seek": bool(did_seek),
                                         "request_id": frame[19:19 + n].decode()})

    def subscribe(self, topics: Iterable[str]) -> None:
        """Subscribe to advertised topics (raises KeyError for one not advertised)."""
        by_topic = self.topics()
        subs = []
        for topic in topics:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = by_topic[topic]["id"]
            subs.append({"id": sub_id, "channelId": by_topic[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def playback(self, command: int, speed: float = 1.0, seek_ns: int | None = None,
                 request_id: str = "r") -> None:
        """Send a playback control request (play or pause, speed, optional seek)."""
        rid = request_id.encode()
        self.ws.send(struct.pack("<BBfBQI", PLAYBACK_CONTROL_REQUEST, command, speed,
                                 seek_ns is not None, seek_ns or 0, len(rid)) + rid)

    def of(self, topic: str) -> list[Received]:
        """Messages received on ``topic``."""
        return [r for r in self.received if r.topic == topic]

    def validate(self, received: Received) -> None:
        """Validate a received payload against its channel's advertised JSON Schema."""
        channel = self.topics()[received.topic]
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        validator = self._validators.get(channel["id"])
        if validator is None:
            validator = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
            self._validators[channel["id"]] = validator
        validator.validate(received.value)

    def close(self) -> None:
        """Close the connection."""
        self._stack.close()


# ------------------------------------------------------------------------------ the scene

ROBOT = "epuck"
T0 = 1_800_000_000_000_000_000
SCHEMA_CHECKERS = {name: jsonschema.Draft202012Validator(doc) for name, doc in viz.SCHEMAS.items()}


ARENA = {"bounds": [[-1.0, 7.0], [-2.0, 2.0]],
         "obstacles": [{"circle": {"center": [1.5, 1.2], "radius": 0.3}},
                       {"box": {"min": [3.0, -1.8], "max": [3.4, -1.2]}},
                       {"polygon": [[4.0, 1.0], [4.5, 1.6], [4.2, 1.8]]}]}


def job(**fields: Any) -> m.JobRequest:
    base = dataclasses.asdict(SAMPLES["job/request"])
    base["demonstrations"] = [m.DemoSpec(**d) for d in base["demonstrations"]]
    base.update(arena=ARENA, **fields)
    return m.JobRequest(**base)


def checked(out: list[viz.VizMessage]) -> list[dict[str, Any]]:
    """The decoded /viz messages, each validated against its schema."""
    values = []
    for item in out:
        assert viz.TOPICS[item.topic] == item.schema_name
        value = json.loads(item.data)
        SCHEMA_CHECKERS[item.schema_name].validate(value)
        values.append(value)
    return values


def xy(entity: dict[str, Any], line: int = 0) -> list[tuple[float, float]]:
    return [(p["x"], p["y"]) for p in entity["lines"][line]["points"]]


def test_a_job_draws_its_demonstration_arena_and_the_body_grown_obstacles() -> None:
    listener = viz.VizListener()
    out = listener.on_message(job(robot_radius_m=0.037), T0)
    scene, log = checked(out)
    assert scene["deletions"][0]["type"] == 1  # a new job clears the panel
    entities = {e["id"]: e for e in scene["entities"]}
    assert set(entities) == {"demonstration", "obstacles", "obstacles_grown"}
    demo = xy(entities["demonstration"])
    assert demo[0] == (0.0, 0.0)  # the odometry frame starts at the demonstration's start
    assert demo[-1][0] == pytest.approx(2 * math.pi * 0.05)  # the built-in sine, 0.05 m/unit
    circle, box, polygon = (xy(entities["obstacles"], i) for i in range(3))
    grown_circle, grown_box, grown_polygon = (xy(entities["obstacles_grown"], i)
                                              for i in range(3))
    center = (1.5 * 0.05, 1.2 * 0.05)
    assert {round(math.dist(p, center), 9) for p in circle} == {round(0.3 * 0.05, 9)}
    assert {round(math.dist(p, center), 9) for p in grown_circle} == {round(0.015 + 0.037, 9)}
    assert min(p[0] for p in grown_box) == pytest.approx(min(p[0] for p in box) - 0.037)
    assert max(p[1] for p in grown_box) == pytest.approx(max(p[1] for p in box) + 0.037)
    assert len(polygon) == 4 and polygon[0] == polygon[-1]
    edges = list(itertools.pairwise(polygon))
    for p in grown_polygon:  # every point of the grown outline is one radius from the polygon
        assert min(_segment_distance(p, a, b) for a, b in edges) == pytest.approx(0.037)
    assert log["level"] == viz.INFO and "job-1" in log["message"]


def test_without_the_body_radius_there_is_no_grown_outline() -> None:
    (scene, _log) = checked(viz.VizListener().on_message(job(robot_radius_m=0.0), T0))
    assert "obstacles_grown" not in {e["id"] for e in scene["entities"]}


def _segment_distance(p: tuple[float, float], a: tuple[float, float],
                      b: tuple[float, float]) -> float:
    dx, dy = b[0] - a[0], b[1] - a[1]
    t = max(0.0, min(1.0, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy)))
    return math.dist(p, (a[0] + t * dx, a[1] + t * dy))


def test_a_reflex_corner_is_grown_to_the_meeting_point_of_its_edges() -> None:
    ell = [[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]]  # (1, 1) is the reflex corner
    grown = viz.offset_polygon(ell, 0.1)
    assert [1.1, 1.1] in [[round(x, 9), round(y, 9)] for x, y in grown]
    edges = list(zip([*ell], [*ell[1:], ell[0]], strict=True))
    for p in grown:
        assert min(_segment_distance(p, a, b) for a, b in edges) >= 0.1 - 1e-9


def test_generation_paths_learned_path_and_the_executed_path_growing() -> None:
    listener = viz.VizListener(executed_piece_ns=100)
    checked(listener.on_message(job(), T0))
    generation = dataclasses.replace(
        SAMPLES["learner/generation"],
        population=[[[0, 0], [1, 1], [2, 0]], [[0, 0], [1, -1], [2, 0]]],
        best_path=[[0, 0], [1, 1], [2, 0]], area_outline=[[[0, 0], [2, 0], [1, 1], [0, 0]]])
    (scene,) = checked(listener.on_message(generation, T0 + 1))
    entities = {e["id"]: e for e in scene["entities"]}
    assert set(entities) == {"population", "best_path", "distribution_area"}
    assert len(entities["population"]["lines"]) == 2
    assert entities["population"]["lines"][0]["color"]["a"] < 0.5  # drawn faintly
    assert not checked(listener.on_message(SAMPLES["learner/generation"], T0 + 2))
    scene, log = checked(listener.on_message(SAMPLES["learner/result"], T0 + 3))
    assert [e["id"] for e in scene["entities"]] == ["learned_path"]
    assert "learned fitness 0.93" in log["message"]
    pieces = []
    for i in range(10):
        pose = m.Pose(t_ns=T0 + 10 + 50 * i, x=0.01 * i, y=0.0, theta=0.0)
        out = checked(listener.on_message(pose, T0 + 10 + 50 * i))
        assert out[0]["pose"]["position"]["x"] == pytest.approx(0.01 * i)  # /viz/pose
        pieces += [e for update in out[1:] for e in update["entities"]]
    assert [p["id"] for p in pieces] == [f"executed_path/{k}" for k in range(len(pieces))]
    assert len(pieces) >= 3
    drawn = [pt for piece in pieces for pt in xy(piece)]
    assert sorted(set(drawn)) == [(0.01 * i, 0.0) for i in range(len(set(drawn)))]
    for before, after in itertools.pairwise(pieces):  # one line: pieces share ends
        assert xy(before)[-1] == xy(after)[0]
    # the final executed path replaces the pieces; the update then holds the whole scene
    scene, log = checked(listener.on_message(SAMPLES["exec/result"], T0 + 1000))
    assert {d["id"] for d in scene["deletions"]} == {p["id"] for p in pieces}
    ids = {e["id"] for e in scene["entities"]}
    assert {"demonstration", "learned_path", "executed_path", "obstacles"} <= ids
    assert not any(i.startswith("executed_path/") for i in ids)
    assert set(listener.scene.entities) == ids
    assert log["message"] == "job job-1: reached, final error 4.0 mm"
    (snapshot,) = checked([listener.snapshot(T0 + 2000)])
    assert snapshot["deletions"][0]["type"] == 1
    assert {e["id"] for e in snapshot["entities"]} == ids


def _ring_area(ring: list[list[float]]) -> float:
    return 0.5 * sum(a[0] * b[1] - b[0] * a[1] for a, b in itertools.pairwise(ring))


def test_the_area_outline_traces_every_cell_with_holes_running_clockwise() -> None:
    rng = np.random.default_rng(3)
    mask = rng.random((30, 20)) < 0.45
    mask[5:12, 5:12], mask[7:10, 7:10] = True, False  # a square with a hole
    rings = area_outline(mask, (-1.0, 2.0), 0.5, max_cells=64, max_points=10**6)
    assert all(r[0] == r[-1] for r in rings)
    # the signed areas add up to the cells' (outer rings count, holes subtract)
    assert sum(_ring_area(r) for r in rings) == pytest.approx(mask.sum() * 0.25)
    assert any(_ring_area(r) < 0 for r in rings), "holes run clockwise"
    corners = {(x, y) for r in rings for x, y in r}
    assert min(corners) >= (-1.0, 2.0) and max(corners) <= (-1.0 + 15.0, 2.0 + 10.0)


def test_a_large_or_ragged_area_is_coarsened_to_the_bounds_and_still_enclosed() -> None:
    rng = np.random.default_rng(4)
    mask = rng.random((300, 170)) < 0.5
    rings = area_outline(mask, (0.0, 0.0), 0.025)
    assert sum(len(r) for r in rings) <= OUTLINE_POINTS
    assert sum(_ring_area(r) for r in rings) >= mask.sum() * 0.025 ** 2


@pytest.fixture(scope="module")
def snapshots() -> list[Any]:
    from learner.demos import builtin_demo
    from learner.eda import learn
    from learner.params import LearnerParameters

    seen: list[Any] = []
    learn(builtin_demo("sine"), None, LearnerParameters(generations=2, population=20),
          seed=1, on_snapshot=seen.append)
    return seen


def test_generation_fields_are_bounded_and_validate_against_the_schema(
        snapshots: list[Any]) -> None:
    schema = jsonschema.Draft202012Validator(m.SCHEMAS[m.schema_name(m.Generation)])
    snapshot = snapshots[-1]
    fields = generation_fields(snapshot)
    assert len(fields["population"]) == POPULATION_PATHS
    assert {len(p) for p in fields["population"]} == {POPULATION_POINTS}
    assert 2 <= len(fields["best_path"]) <= BEST_POINTS
    assert fields["best_path"][0] == pytest.approx(snapshot.best_path[0, :2].tolist(), abs=1e-3)
    assert fields["area_outline"] and all(r[0] == r[-1] for r in fields["area_outline"])
    # the outline encloses the area: its rings' signed areas cover the area's cells
    cells = snapshot.area.mask.sum() * snapshot.area.grid.cell ** 2
    assert sum(_ring_area(r) for r in fields["area_outline"]) >= cells * 0.999
    message = dataclasses.replace(SAMPLES["learner/generation"], **fields)
    data = m.encode(message)
    schema.validate(json.loads(data))
    assert m.decode(m.Generation, data) == message
    assert len(data) < 16_000
    # a ragged area spanning the grid still makes a bounded message
    ragged = dataclasses.replace(snapshot, area=type(snapshot.area)(
        snapshot.area.grid, np.random.default_rng(5).random(snapshot.area.mask.shape) < 0.5,
        snapshot.area.window, snapshot.area.impedance))
    data = m.encode(dataclasses.replace(message, **generation_fields(ragged)))
    schema.validate(json.loads(data))
    assert len(data) < 16_000


def test_the_drawer_adds_the_fields_at_most_once_an_interval(snapshots: list[Any]) -> None:
    now = [100.0]
    drawer = GenerationDrawer(0.1, clock=lambda: now[0])
    assert set(drawer.fields(snapshots[0])) == {"population", "best_path", "area_outline"}
    now[0] += 0.05
    assert drawer.fields(snapshots[1]) == {}
    now[0] += 0.06
    assert drawer.fields(snapshots[1])["population"]


def test_link_changes_faults_and_liveliness_are_log_lines() -> None:
    listener = viz.VizListener()
    status = SAMPLES["link/status"]
    levels = []
    for state, connected in [("connected", True), ("connected", True), ("lost", False)]:
        levels += [v["level"] for v in checked(listener.on_message(
            dataclasses.replace(status, state=state, connected=connected), T0))]
    levels += [v["level"] for v in checked(listener.on_message(SAMPLES["fault"], T0))]
    levels += [v["level"] for v in checked(listener.on_liveliness("learner", False, T0))]
    levels += [v["level"] for v in checked(listener.on_malformed("k", "bad", T0))]
    assert levels == [viz.INFO, viz.WARNING, viz.ERROR, viz.WARNING, viz.WARNING]


# ----------------------------------------------------------------------------- addresses


def test_addresses_default_to_loopback() -> None:
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:8766") == ("0.0.0.0", 8766)
    assert parse_address("[::1]:8767") == ("::1", 8767)
    assert parse_address("::1") == ("::1", 8765)
    assert is_loopback("127.0.0.1") and not is_loopback("0.0.0.0")
    for bad in ("127.0.0.1:http", "robot.local:8765", "127.0.0.1:70000"):
        with pytest.raises(ViewerError):
            parse_address(bad)


# ---------------------------------------------------------------------------- live viewer


@pytest.fixture
def live() -> Iterator[LiveViewer]:
    viewer = LiveViewer(ROBOT, "127.0.0.1", 0)
    try:
        yield viewer
    finally:
        viewer.close()


def _client(port: int) -> FoxgloveClient:
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    assert client.wait_for(lambda c: len(c.channels) >= 3 + len(m.KEYS), 10.0), c_topics(client)
    return client


def c_topics(client: FoxgloveClient) -> list[str]:
    return sorted(client.topics())


def test_the_live_viewer_serves_bus_keys_and_the_scene_with_their_schemas(
        live: LiveViewer) -> None:
    client = _client(live.port)
    try:
        assert client.subprotocol == SUBPROTOCOL == SERVED_SUBPROTOCOL
        topics = client.topics()
        encoders = m.key(ROBOT, "link/encoders")
        assert topics[encoders]["schemaName"] == "epuck_hil.Encoders"
        assert topics[viz.SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
        client.subscribe([viz.SCENE_TOPIC, encoders, viz.POSE_TOPIC])
        time.sleep(0.2)  # the server registers the subscription
        for suffix in ("job/request", "link/encoders", "exec/pose", "learner/result"):
            live.feed(m.key(ROBOT, suffix), m.encode(SAMPLES[suffix]))
        assert client.wait_for(lambda c: len(c.of(viz.SCENE_TOPIC)) >= 2 and c.of(encoders)
                               and c.of(viz.POSE_TOPIC), 10.0), client.received
        for received in client.received:
            client.validate(received)
        assert client.of(encoders)[0].value == m.to_dict(SAMPLES["link/encoders"])
        assert live.stats.received == 4 and live.stats.dropped == 0
    finally:
        client.close()


def test_a_late_client_gets_the_whole_scene(live: LiveViewer) -> None:
    live.feed(m.key(ROBOT, "job/request"), m.encode(SAMPLES["job/request"]))
    live.feed(m.key(ROBOT, "learner/result"), m.encode(SAMPLES["learner/result"]))
    assert live.wait_idle()
    client = _client(live.port)
    try:
        client.subscribe([viz.SCENE_TOPIC])
        assert client.wait_for(lambda c: c.of(viz.SCENE_TOPIC), 10.0)
        (snapshot,) = client.of(viz.SCENE_TOPIC)
        client.validate(snapshot)
        assert {e["id"] for e in snapshot.value["entities"]} >= {"demonstration",
                                                                  "learned_path"}
    finally:
        client.close()


def _matching(publisher: Any, wanted: bool, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while publisher.matching_status.matching != wanted:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_relayed_keys_are_subscribed_only_while_a_client_wants_them() -> None:
    """The scene's keys are always subscribed; the wheel commands only while a client
    subscribes to their channel (they then arrive at their own time)."""
    from epuck_hil import bus as B
    from epuck_hil.viz.viewer import DRAWN_KEYS, RELAYED_KEYS

    assert "cmd/wheels" in RELAYED_KEYS and "link/encoders" in RELAYED_KEYS
    assert {"job/request", "learner/generation", "exec/pose"} <= set(DRAWN_KEYS)
    endpoint = B.Endpoint.tcp()
    with B.Bus.open(endpoint.listen_config(), ROBOT, source="hub") as hub, \
            B.open_bus(endpoint.client_config(), ROBOT, source="viewer") as bus, \
            LiveViewer(ROBOT, "127.0.0.1", 0) as viewer:
        viewer.attach(bus)
        wheels, result = hub.publisher("cmd/wheels"), hub.publisher("learner/result")
        assert _matching(result, True)  # a drawn key: subscribed from the start
        assert not wheels.matching_status.matching  # no client wants the wheel commands
        client = _client(viewer.port)
        try:
            key = m.key(ROBOT, "cmd/wheels")
            client.subscribe([key])
            assert _matching(wheels, True)
            command = SAMPLES["cmd/wheels"]
            hub.publish("cmd/wheels", command)
            assert client.wait_for(lambda c: c.of(key), 10.0)
            (received,) = client.of(key)
            client.validate(received)
            assert received.value == m.to_dict(command) and received.log_time == command.t_ns
        finally:
            client.close()
        assert _matching(wheels, False)  # the last client left: unsubscribed


def test_a_session_closed_under_the_relays_leaves_the_viewer_serving() -> None:
    """The bus closing while a relayed key is subscribed (its ring gone) does not stop the
    worker: what is fed afterwards is still served."""
    from epuck_hil import bus as B

    endpoint = B.Endpoint.tcp()
    with B.Bus.open(endpoint.listen_config(), ROBOT, source="hub") as hub, \
            LiveViewer(ROBOT, "127.0.0.1", 0) as viewer:
        bus = B.Bus.open(endpoint.client_config(), ROBOT, source="viewer")
        viewer.attach(bus)
        client = _client(viewer.port)
        try:
            wheels, status = m.key(ROBOT, "cmd/wheels"), m.key(ROBOT, "link/status")
            client.subscribe([wheels, status])
            assert _matching(hub.publisher("cmd/wheels"), True)
            bus.close()  # the rings are deleted with their session
            time.sleep(3 * BATCH_S)
            viewer.feed(status, m.encode(SAMPLES["link/status"]))
            assert client.wait_for(lambda c: c.of(status), 10.0)
            assert viewer._worker.is_alive()
        finally:
            client.close()


def test_a_viewer_behind_drops_the_oldest_messages_not_the_bus() -> None:
    """The bus callback never waits: with the worker stuck, the queue keeps its newest
    ``queue_size`` messages and counts the rest as dropped."""
    viewer = LiveViewer(ROBOT, "127.0.0.1", 0, queue_size=10)
    entered, release = threading.Event(), threading.Event()
    handle = viewer._handle

    def stuck(*args: Any) -> None:
        entered.set()
        release.wait(10.0)
        handle(*args)

    viewer._handle = stuck  # type: ignore[method-assign]
    try:
        data = m.encode(SAMPLES["link/encoders"])
        viewer.feed(m.key(ROBOT, "link/encoders"), data)
        assert entered.wait(5.0)
        for _ in range(1000):  # the worker is stuck: none of these may wait for it
            viewer.feed(m.key(ROBOT, "link/encoders"), data)
        assert not release.is_set() and viewer.stats.dropped == 1000 - 10
        release.set()
        assert viewer.wait_idle()
        assert viewer.stats.received == 11
    finally:
        release.set()
        viewer.close()


# ---------------------------------------------------------------------------- log playback


def write_run_log(path: Path, seconds: float = 4.0) -> tuple[int, int]:
    """A log of a job: request, learned path, then poses and step counters at 20 Hz."""
    with Recorder(path, ROBOT, clock_ns=lambda: T0) as rec:
        rec.record_message(m.key(ROBOT, "job/request"), m.encode(SAMPLES["job/request"]), T0)
        rec.record_message(m.key(ROBOT, "learner/result"), m.encode(SAMPLES["learner/result"]),
                           T0 + 1_000_000)
        n = int(seconds * 20)
        for i in range(n):
            t = T0 + 50_000_000 * (i + 1)
            rec.record_message(m.key(ROBOT, "link/encoders"),
                               m.encode(m.Encoders(t_ns=t, seq=i, left=10 * i, right=10 * i,
                                                   raw_left=10 * i, raw_right=10 * i)), t)
            rec.record_message(m.key(ROBOT, "exec/pose"),
                               m.encode(m.Pose(t_ns=t, x=0.001 * i, y=0.0, theta=0.0)), t)
    return T0, T0 + 50_000_000 * n


def test_log_playback_with_a_seek(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    start, end = write_run_log(path)
    stop = threading.Event()
    with LogPlayer(path, "127.0.0.1", 0) as player:
        assert (player.start_ns, player.end_ns) == (start, end)
        runner = threading.Thread(target=player.run, args=(stop,), daemon=True)
        runner.start()
        client = _client_for_log(player.port)
        try:
            encoders = m.key(ROBOT, "link/encoders")
            client.subscribe([viz.SCENE_TOPIC, encoders])
            time.sleep(0.2)
            seek = start + (end - start) // 2
            client.playback(PLAY, speed=4.0, seek_ns=seek, request_id="seek-1")
            assert client.wait_for(lambda c: c.of(viz.SCENE_TOPIC) and len(c.of(encoders)) >= 3
                                   and c.playback_states, 15.0), client.received
            state = client.playback_states[0]
            assert state["did_seek"] and state["request_id"] == "seek-1"
            scene = client.of(viz.SCENE_TOPIC)[0]
            assert scene.log_time == seek
            assert "learned_path" in {e["id"] for e in scene.value["entities"]}
            assert all(r.log_time >= seek for r in client.of(encoders))
            assert client.of(encoders)[0].value["seq"] == (seek - start) // 50_000_000 - 1
            for received in client.received:
                client.validate(received)
            assert client.times and max(client.times) >= seek
        finally:
            client.close()
            stop.set()
            runner.join(5.0)


def _client_for_log(port: int) -> FoxgloveClient:
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    assert client.wait_for(lambda c: c.server_info and len(c.channels) >= 3, 10.0)
    info = client.server_info  # the ranged playback the Foxglove app shows controls for
    assert "playbackControl" in info["capabilities"], info
    assert info["dataStartTime"] == viz.timestamp(T0)
    return client


def test_an_unfinished_log_is_refused_with_the_recover_hint(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    write_run_log(path, 1.0)
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(ViewerError, match="recover"):
        LogPlayer(path, "127.0.0.1", 0)


# ---------------------------------------------------------------------------------- layout

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"


def _leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_layout_opens_the_viewers_topics_and_fields() -> None:
    """docs/foxglove-layout.json: 3-D on the odometry frame with the scene and the pose, Plot
    panels on fields that the served schemas have, Log on /viz/log, Raw Messages on a bus key."""
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)
    assert {name.partition("!")[0] for name in panels} == {"3D", "Plot", "RosOut", "RawMessages"}
    three_d = panels["3D!scene"]
    assert three_d["followTf"] == viz.FRAME_ID
    assert set(three_d["topics"]) == {viz.SCENE_TOPIC, viz.POSE_TOPIC}
    assert panels["RosOut!log"]["topicToRender"] == viz.LOG_TOPIC
    paths = [s["value"] for name, c in panels.items() if name.startswith("Plot")
             for s in c["paths"]]
    paths += [panels["Plot!fitness"]["xAxisPath"]["value"],
              panels["RawMessages!status"]["topicPath"]]
    for path in paths:
        topic, _, field = path.partition(".")
        suffix = topic.removeprefix(f"{m.KEY_ROOT}/{ROBOT}/")
        assert suffix in m.KEYS, path
        if field:
            assert field in m.SCHEMAS[m.schema_name(m.KEYS[suffix])]["properties"], path
    assert {p.partition(".")[0] for p in paths} >= {m.key(ROBOT, "learner/generation"),
                                                     m.key(ROBOT, "cmd/wheels")}


def test_view_draws_a_logs_scene_into_a_picture(tmp_path: Path) -> None:
    from epuck_hil import cli

    path = tmp_path / "run.mcap"
    write_run_log(path, 1.0)
    out = tmp_path / "scene.png"
    assert cli.main(["view", "--log", str(path), "--picture", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["view", "--picture", str(out)]) == 2  # a picture needs a log
    assert cli.main(["view", "--log", str(tmp_path / "none.mcap"), "--picture", str(out)]) == 2


def test_the_picture_draws_the_learning(tmp_path: Path, snapshots: list[Any],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """A log whose generations carry the drawing fields: its scene, and so the picture, holds the
    population, the best path and the distribution area."""
    from epuck_hil import cli
    from epuck_hil.viz.viewer import log_scene

    path = tmp_path / "learning.mcap"
    generation = dataclasses.replace(SAMPLES["learner/generation"],
                                     **generation_fields(snapshots[-1]))
    with Recorder(path, ROBOT, clock_ns=lambda: T0) as rec:
        rec.record_message(m.key(ROBOT, "job/request"), m.encode(SAMPLES["job/request"]), T0)
        rec.record_message(m.key(ROBOT, "learner/generation"), m.encode(generation), T0 + 1)
        rec.record_message(m.key(ROBOT, "learner/result"), m.encode(SAMPLES["learner/result"]),
                           T0 + 2)
    entities = {e["id"]: e for e in log_scene(path)["entities"]}
    assert {"population", "best_path", "distribution_area", "learned_path"} <= set(entities)
    assert len(entities["population"]["lines"]) == POPULATION_PATHS
    assert len(entities["distribution_area"]["lines"]) == len(generation.area_outline or [])
    out = tmp_path / "learning.png"
    capsys.readouterr()
    assert cli.main(["view", "--log", str(path), "--picture", str(out)]) == 0
    lines = sum(len(e["lines"]) for e in entities.values())
    assert f"{len(entities)} entities, {lines} lines" in capsys.readouterr().out
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
