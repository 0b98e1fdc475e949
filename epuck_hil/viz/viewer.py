"""The Foxglove viewer: a robot's bus, live or from a log, served over Foxglove's WebSocket.

:class:`LiveViewer` subscribes to the robot's keys like the recorder and serves, with the
``foxglove-sdk`` server (``foxglove.start_server``), the same channels as the log: every key of
the catalogue with its ``epuck_hil.<Type>`` JSON Schema, and ``/viz/scene``, ``/viz/pose``,
``/viz/log`` built by :class:`epuck_hil.viz.scene.VizListener`, the recorder's own source.
:class:`LogPlayer` serves a finished log with Foxglove's playback controls (play, pause, seek,
speed) over the log's time range; it reads the log with mcap's indexed reader, one chunk at a
time, and a seek finds its chunks through the chunk index: its memory follows the chunks, not the
log's length.

The viewer never slows the link or the learner. It runs in its own process with its own session
(the daemon starts it as one more node) and subscribes only to what it uses: the keys the scene is
drawn from (:data:`DRAWN_KEYS`, always; their Zenoh callback only appends to a bounded queue of
:data:`QUEUE_SIZE` messages, the oldest dropped and counted when the worker falls behind), and each
other key (the wheel commands, the step counters, …: :data:`RELAYED_KEYS`) only while a client
subscribes to its channel, into a Zenoh ring of :data:`RING_SIZE` samples that keeps the newest,
with no Python on the receiving path. A worker takes what is queued every :data:`BATCH_S`; the SDK
keeps at most :data:`MESSAGE_BACKLOG` outgoing messages per client, dropping the oldest for a slow
client. Keys outside the catalogue are not served. The server listens on 127.0.0.1 unless another
host is given.

The live viewer's process runs :data:`NICE_INCREMENT` below its parent's priority
(:func:`yield_to_nodes`, called before its session and server start): a watcher, it gives way to the
link, the learner and the hub whenever they want a CPU it is using. On a saturated machine the
viewer then falls behind and drops, the robot does not.

A daemon's viewer (``run --foxglove``) joins the hub on a link of its own (:func:`watcher_link`,
``view --via``), where the keys published at the control rate (:data:`DOWNSAMPLED_HZ`: wheel
commands, step counters, wire transactions) leave the hub at most 10 Hz (Zenoh's egress
downsampling for that link): the hub does not send it every wheel command, and its process does not
wake at each. Those channels are downsampled in that viewer (about every other message at the
link's 20 Hz); the scene's keys and everything else arrive in full. ``view --connect`` alone gets
every message.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from epuck_hil import messages
from epuck_hil.messages import MessageError
from epuck_hil.viz import scene as viz

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
QUEUE_SIZE = 4096
"""Bus messages waiting for the viewer's worker; beyond this the oldest are dropped."""
BATCH_S = 0.05
"""The worker takes what is queued every this long, not at each message: its work (and the
client's) then happens away from the moments a wheel command crosses the bus."""
MESSAGE_BACKLOG = 1024
"""Outgoing messages the server keeps per client; it drops the oldest for a slow client."""
SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol the SDK's server speaks (a client must ask for it)."""
RING_SIZE = 256
"""Samples of a relayed key waiting for the worker; beyond this the oldest are dropped."""
DRAWN_KEYS: tuple[str, ...] = tuple(messages.SUFFIX_OF[cls] for cls in viz.DRAWN_TYPES)
"""Keys the scene and the log lines are drawn from: always subscribed, in arrival order."""
RELAYED_KEYS: tuple[str, ...] = tuple(k for k in messages.KEYS if k not in DRAWN_KEYS)
"""Keys only passed on to clients: subscribed while a client subscribes to their channel."""
NICE_INCREMENT = 10
"""How far below its parent's scheduling priority the live viewer runs (``os.nice``)."""
DOWNSAMPLED_HZ: dict[str, float] = {"cmd/wheels": 10.0, "link/encoders": 10.0,
                                    "link/wire": 10.0}
"""The keys published at the link's control rate (20 Hz) and the most a daemon's viewer gets of
each per second (its own link to the hub, :func:`watcher_link`): the Plot and Raw Messages
panels of the wheel commands, step counters and wire transactions show every other one or so.
The scene (``exec/pose``, 10 Hz from the learner) is drawn from every message."""
MIN_SPEED, MAX_SPEED = 0.01, 100.0
"""Playback speeds a :class:`LogPlayer` accepts (requests outside are clamped)."""


class ViewerError(Exception):
    """The viewer cannot start: the SDK is missing, a bad address, an unreadable log."""


def require_sdk() -> None:
    """Raise :class:`ViewerError` (one line, how to install it) unless ``foxglove-sdk`` is there."""
    _sdk()


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError as err:
        raise ViewerError("the Foxglove viewer needs the viewer extra: "
                          "pip install 'epuck-hil[viewer]'") from err
    return foxglove


def parse_address(text: str | None) -> tuple[str, int]:
    """``HOST:PORT``, ``HOST``, ``:PORT`` or ``[IPv6]:PORT`` → (host, port); None → the default
    127.0.0.1:8765. Raises :class:`ViewerError` naming the problem."""
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, port_text = text, ""
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else rest
    elif text.count(":") == 1:
        host, _, port_text = text.partition(":")
    host = host or DEFAULT_HOST
    port = DEFAULT_PORT
    if port_text:
        if not port_text.isdigit() or not 0 <= int(port_text) < 65536:
            raise ViewerError(f"--foxglove {text!r}: bad port {port_text!r}")
        port = int(port_text)
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ViewerError(f"--foxglove {text!r}: {host!r} is not an IP address") from None
    return host, port


def is_loopback(host: str) -> bool:
    """True for localhost and the loopback addresses."""
    return host == "localhost" or ipaddress.ip_address(host).is_loopback


def yield_to_nodes(increment: int = NICE_INCREMENT) -> int:
    """Lower this process's scheduling priority by ``increment`` (``os.nice``; capped at 19 by
    the system); returns the new niceness. On Linux each thread has its own niceness: the threads
    already running are lowered one by one (``/proc/self/task``), and the ones started afterwards
    (Zenoh's, the SDK's) inherit it from their creator."""
    niceness = os.nice(increment)
    with contextlib.suppress(OSError):  # no /proc: the calling thread alone
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError):  # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, int(tid), niceness)
    return niceness


# ------------------------------------------------------------------------------- channels


class _Channels:
    """The server's channels, one per topic, created on first use with the log's schema."""

    def __init__(self, sdk: Any, context: Any) -> None:
        self._sdk = sdk
        self._context = context
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()

    def get(self, topic: str, schema_name: str | None, schema_data: bytes | None) -> Any:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                schema = None if schema_name is None else self._sdk.Schema(
                    name=schema_name, encoding="jsonschema", data=schema_data or b"")
                channel = self._channels[topic] = self._sdk.Channel(
                    topic, schema=schema, message_encoding="json", context=self._context)
            return channel

    def viz(self, topic: str) -> Any:
        name = viz.TOPICS[topic]
        return self.get(topic, name, viz.schema_bytes(name))

    def bus(self, key: str, cls: type[Any] | None) -> Any:
        if cls is None:
            return self.get(key, None, None)
        return self.get(key, messages.schema_name(cls), messages.schema_bytes(cls))

    def close(self) -> None:
        with self._lock:
            for channel in self._channels.values():
                with contextlib.suppress(Exception):
                    channel.close()
            self._channels.clear()


def _send(channels: _Channels, out: list[viz.VizMessage]) -> int:
    for item in out:
        channels.viz(item.topic).log(item.data, log_time=item.log_time_ns)
    return len(out)


# ----------------------------------------------------------------------------------- live


@dataclass
class ViewerStats:
    """What a :class:`LiveViewer` did: bus messages received, dropped (queue full), sent."""

    received: int = 0
    dropped: int = 0
    malformed: int = 0
    sent: int = 0


class LiveViewer:
    """Serve one robot's bus live over the Foxglove WebSocket protocol.

    :meth:`attach` subscribes to a :class:`epuck_hil.bus.Bus` (``epuck/<robot>/**`` and the
    liveliness tokens); a worker thread decodes, derives the ``/viz`` messages and logs them on
    the server. A client that subscribes to ``/viz/scene`` gets the whole current scene first.
    ``port=0`` picks a free port (:attr:`port` tells which).
    """

    def __init__(self, robot: str = "epuck", host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 *, queue_size: int = QUEUE_SIZE, message_backlog: int = MESSAGE_BACKLOG,
                 batch_s: float = BATCH_S, clock_ns: Callable[[], int] = time.time_ns) -> None:
        messages.key(robot, "x")  # validates the robot name
        sdk = _sdk()
        self.robot = robot
        self.stats = ViewerStats()
        self._prefix = f"{messages.KEY_ROOT}/{robot}/"
        self._clock_ns = clock_ns
        self._listener = viz.VizListener()
        self._queue: deque[tuple[str, Any, Any, int]] = deque()
        self._control: list[tuple[str, int]] = []  # (relayed suffix, +1 or -1 client)
        self._relay_clients: Counter[str] = Counter()
        self._relays: dict[str, Any] = {}  # relayed suffix -> its ring subscriber
        self._bus: Any = None
        self._queue_size = int(queue_size)
        self._batch_s = float(batch_s)
        self._busy = False
        self._cv = threading.Condition()
        self._closed = False
        self._subscriptions: list[Any] = []
        self._context = sdk.Context()
        self._channels = _Channels(sdk, self._context)
        for topic in viz.TOPICS:  # advertised before anything arrives: a client can subscribe
            self._channels.viz(topic)
        for suffix, cls in messages.KEYS.items():
            self._channels.bus(messages.key(robot, suffix), cls)
        try:
            self._server = sdk.start_server(
                name=f"epuck-hil {robot}", host=host, port=port, context=self._context,
                server_listener=_SubscribeListener(self._on_client_subscribe,
                                                   self._on_client_unsubscribe),
                message_backlog_size=message_backlog)
        except Exception as err:  # address in use, not an address of this machine
            raise ViewerError(f"cannot serve Foxglove on {host}:{port}: {err}") from err
        self.host = host
        self._worker = threading.Thread(target=self._work, name="foxglove-viewer", daemon=True)
        self._worker.start()

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    def attach(self, bus: Any) -> None:
        """Subscribe to the keys the scene is drawn from and the liveliness tokens on ``bus``
        (an :class:`epuck_hil.bus.Bus`; plain callbacks that only queue), and from then on to
        each relayed key while a client subscribes to it."""
        if bus.robot != self.robot:
            raise ValueError(f"bus robot {bus.robot!r} is not the viewer's {self.robot!r}")
        with self._cv:
            self._bus = bus
        for suffix in DRAWN_KEYS:
            self._subscriptions.append(bus.subscribe(suffix, self._on_bus_message,
                                                     replayed=True))
        self._subscriptions.append(bus.watch_liveliness_all(self._on_liveliness))
        with self._cv:
            self._control.append(("", 0))  # clients that subscribed before: declare theirs
            self._cv.notify_all()

    # ------------------------------------------------------------------- producer side

    def _put(self, item: tuple[str, Any, Any, int]) -> None:
        with self._cv:
            if self._closed:
                return
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self.stats.dropped += 1
            self._queue.append(item)

    def _on_bus_message(self, key: str, data: bytes) -> None:
        self._put(("bus", key, data, self._clock_ns()))

    def _on_liveliness(self, name: str, alive: bool) -> None:
        self._put(("alive", name, alive, self._clock_ns()))

    def _on_client_subscribe(self, topic: str) -> None:
        if topic == viz.SCENE_TOPIC:
            self._put(("snapshot", None, None, self._clock_ns()))
        self._count_client(topic, 1)

    def _on_client_unsubscribe(self, topic: str) -> None:
        self._count_client(topic, -1)

    def _count_client(self, topic: str, delta: int) -> None:
        suffix = topic[len(self._prefix):] if topic.startswith(self._prefix) else ""
        if suffix in RELAYED_KEYS:
            with self._cv:
                self._control.append((suffix, delta))
                self._cv.notify_all()

    def feed(self, key: str, data: bytes, t_ns: int | None = None) -> None:
        """Queue one bus payload as if it came from the bus (tests, benchmarks)."""
        self._put(("bus", key, data, self._clock_ns() if t_ns is None else int(t_ns)))

    # ------------------------------------------------------------------- worker side

    def _work(self) -> None:
        while True:
            with self._cv:
                if not self._control:
                    self._cv.wait(self._batch_s)  # close() and client subscriptions notify
                if self._closed:
                    return
                batch = list(self._queue)
                self._queue.clear()
                control, self._control = self._control, []
                self._busy = bool(batch or control or self._relays)
            if control:
                try:
                    self._follow_clients(control)
                except Exception:  # a session closing under it: serve what it has
                    log.exception("viewer failed to follow its clients' subscriptions")
            for kind, key, data, t_ns in batch:
                try:
                    self._handle(kind, key, data, t_ns)
                except Exception:  # one bad message must not stop the viewer
                    log.exception("viewer failed on %s %s", kind, key)
            self._relay()
            with self._cv:
                self._busy = False

    def _follow_clients(self, control: list[tuple[str, int]]) -> None:
        """Declare the ring subscriber of a relayed key when its first client subscribes,
        undeclare it when its last one leaves."""
        for suffix, delta in control:
            if suffix:
                self._relay_clients[suffix] = max(0, self._relay_clients[suffix] + delta)
        bus = self._bus
        if bus is None:
            return
        import zenoh

        for suffix in RELAYED_KEYS:
            wanted = self._relay_clients[suffix] > 0
            if wanted and suffix not in self._relays:
                self._relays[suffix] = bus.session.declare_subscriber(
                    bus.key(suffix), zenoh.handlers.RingChannel(RING_SIZE))
            elif not wanted and suffix in self._relays:
                with contextlib.suppress(Exception):
                    self._relays.pop(suffix).undeclare()

    def _relay(self) -> None:
        """Pass on what the ring subscribers hold, each message at its own time (``t_ns``)."""
        import zenoh

        from epuck_hil.bus import MAX_MESSAGE_BYTES

        for suffix, ring in list(self._relays.items()):
            while True:
                try:
                    sample = ring.try_recv()
                except zenoh.ZError:  # its session closed under it: nothing more will come
                    self._relays.pop(suffix, None)
                    break
                if sample is None:
                    break
                if sample.kind != zenoh.SampleKind.PUT or len(sample.payload) > MAX_MESSAGE_BYTES:
                    self.stats.dropped += 1
                    continue
                try:
                    self._handle("bus", str(sample.key_expr), sample.payload.to_bytes(), None)
                except Exception:
                    log.exception("viewer failed on %s", sample.key_expr)

    def _handle(self, kind: str, key: Any, data: Any, t_ns: int | None) -> None:
        """Serve one item: a bus message (relayed ones, ``t_ns`` None, at their own ``t_ns``),
        a liveliness change, the scene for a new client."""
        if kind == "alive":
            self.stats.sent += _send(self._channels, self._listener.on_liveliness(
                key, data, self._clock_ns() if t_ns is None else t_ns))
            return
        if kind == "snapshot":
            if self._listener.scene.entities:
                self.stats.sent += _send(self._channels, [self._listener.snapshot(
                    self._clock_ns() if t_ns is None else t_ns)])
            return
        self.stats.received += 1
        suffix = key[len(self._prefix):] if key.startswith(self._prefix) else None
        cls = messages.KEYS.get(suffix) if suffix is not None else None
        if cls is None:  # outside the catalogue (fed by hand): not served
            self.stats.malformed += 1
            return
        try:
            msg = messages.decode(cls, data)
        except MessageError as err:
            self.stats.malformed += 1
            self.stats.sent += _send(self._channels, self._listener.on_malformed(
                key, str(err), self._clock_ns() if t_ns is None else t_ns))
            return
        publish = messages.publish_time_ns(msg)
        if t_ns is None:
            t_ns = publish if publish is not None else self._clock_ns()
        self._channels.bus(key, cls).log(data, log_time=t_ns)
        self.stats.sent += 1 + _send(self._channels, self._listener.on_message(msg, t_ns,
                                                                               publish))

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until the worker has handled everything queued (tests)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._cv:
                if not self._queue and not self._control and not self._busy:
                    return True
            time.sleep(0.005)
        return False

    def close(self) -> None:
        """Unsubscribe, stop the worker and the server; idempotent."""
        for sub in self._subscriptions:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subscriptions.clear()
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        self._worker.join(timeout=2.0)
        for ring in self._relays.values():
            with contextlib.suppress(Exception):
                ring.undeclare()
        self._relays.clear()
        with contextlib.suppress(Exception):
            self._server.stop()
        self._channels.close()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _SubscribeListener:
    """The SDK's ``ServerListener``: tells the viewer which topic a client subscribed to or left
    (an unsubscription is also reported when the client disconnects)."""

    def __init__(self, on_subscribe: Callable[[str], None],
                 on_unsubscribe: Callable[[str], None]) -> None:
        self._on_subscribe = on_subscribe
        self._on_unsubscribe = on_unsubscribe

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._on_subscribe(str(channel.topic))

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._on_unsubscribe(str(channel.topic))


# ------------------------------------------------------------------------------- playback


class LogPlayer:
    """Serve a finished log with Foxglove's playback controls (the SDK's ranged playback).

    The server advertises the log's time range; the client's play, pause, seek and speed requests
    arrive in :meth:`on_playback_control_request`. :meth:`run` logs the messages at their log
    times divided by the speed and broadcasts the playback time. A seek re-opens the indexed
    iterator at the new time and first sends the scene as it stood then (the ``/viz/scene``
    updates before that time, folded by :class:`epuck_hil.viz.scene.SceneState`).
    """

    def __init__(self, path: str | os.PathLike[str], host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, *, message_backlog: int = MESSAGE_BACKLOG) -> None:
        sdk = _sdk()
        from mcap.reader import make_reader

        from epuck_hil.logs.reader import check_log_file

        self.path = Path(path)
        try:
            check_log_file(self.path)
        except Exception as err:
            raise ViewerError(str(err)) from err
        self._make_reader = make_reader
        self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        try:
            summary = make_reader(self._file).get_summary()
        except Exception as err:
            summary = None
            problem = f"{type(err).__name__}: {err}"
        else:
            problem = "no summary"
        if summary is None or summary.statistics is None or not summary.chunk_indexes:
            self._file.close()
            raise ViewerError(f"{self.path}: not a finished, indexed log ({problem}); if its "
                              f"writer was killed, `epuck-hil recover {self.path} -o OUT` first")
        self.start_ns = int(summary.statistics.message_start_time)
        self.end_ns = int(summary.statistics.message_end_time)
        self.counts: Counter[str] = Counter()
        self._summary = summary
        self._lock = threading.Lock()
        self._sdk = sdk
        ws = _websocket()
        self._status_playing, self._status_paused = ws.PlaybackStatus.Playing, \
            ws.PlaybackStatus.Paused
        self._status_ended = ws.PlaybackStatus.Ended
        self._command_play, self._command_pause = ws.PlaybackCommand.Play, \
            ws.PlaybackCommand.Pause
        self._status = self._status_paused
        self._speed = 1.0
        self._current = self.start_ns
        self._anchor: tuple[float, int] | None = None  # (monotonic s, log ns) while playing
        self._iterator: Any = None
        self._pending: Any = None
        self._seek_to: int | None = self.start_ns  # the first snapshot, at the start
        self._ended_sent = False
        self._context = sdk.Context()
        self._channels = _Channels(sdk, self._context)
        self._topics: dict[int, str] = {}
        for cid, channel in summary.channels.items():
            if channel.message_encoding != "json":  # malformed payloads, kept raw in the log
                continue
            schema = summary.schemas.get(channel.schema_id)
            self._channels.get(channel.topic, schema.name if schema else None,
                               schema.data if schema else None)
            self._topics[cid] = channel.topic
        try:
            self._server = sdk.start_server(
                name=f"epuck-hil {self.path.name}", host=host, port=port,
                context=self._context, capabilities=[ws.Capability.Time],
                playback_time_range=(self.start_ns, self.end_ns), server_listener=self,
                message_backlog_size=message_backlog)
        except Exception as err:
            self._file.close()
            raise ViewerError(f"cannot serve Foxglove on {host}:{port}: {err}") from err
        self.host = host

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    # ------------------------------------------------------------------ client requests

    def on_playback_control_request(self, request: Any) -> Any:
        """Seek, speed, play or pause as the client asks; return the new playback state."""
        with self._lock:
            did_seek = request.seek_time is not None
            if did_seek:
                self._seek_to = max(self.start_ns, min(int(request.seek_time), self.end_ns))
                self._current = self._seek_to
                self._iterator = self._pending = self._anchor = None
                if self._status == self._status_ended:
                    self._status = self._status_paused
            speed = float(request.playback_speed)
            speed = MIN_SPEED if not speed >= MIN_SPEED else min(speed, MAX_SPEED)
            if speed != self._speed:
                self._speed, self._anchor = speed, None
            if request.playback_command == self._command_play:
                if self._status != self._status_ended:
                    self._status = self._status_playing
            elif (request.playback_command == self._command_pause
                  and self._status == self._status_playing):
                self._status, self._anchor = self._status_paused, None
            return self._state(did_seek, request.request_id)

    def _state(self, did_seek: bool, request_id: str | None) -> Any:
        return _websocket().PlaybackState(status=self._status, current_time=self._current,
                                          playback_speed=self._speed, did_seek=did_seek,
                                          request_id=request_id)

    # ------------------------------------------------------------------------ playing

    def _scene_at(self, t_ns: int) -> dict[str, Any] | None:
        """The scene as it stood just before ``t_ns`` (the messages from ``t_ns`` on are played
        after it), or None when there is none yet."""
        scene = log_scene(self.path, t_ns - 1)
        return scene if scene["entities"] else None

    def step(self) -> float | None:
        """Do what is due now: a pending seek's scene, the next message. Returns how long the
        caller may sleep (s), or None to call again at once."""
        with self._lock:
            if self._seek_to is not None:
                t_ns, self._seek_to = self._seek_to, None
                snapshot = self._scene_at(t_ns)
                if snapshot is not None:
                    self._channels.viz(viz.SCENE_TOPIC).log(viz.encode(snapshot), log_time=t_ns)
                    self.counts[viz.SCENE_TOPIC] += 1
                self._server.broadcast_time(t_ns)
                return None
            if self._status != self._status_playing:
                if self._status == self._status_ended and not self._ended_sent:
                    self._ended_sent = True
                    self._server.broadcast_playback_state(self._state(False, None))
                return 0.01
            self._ended_sent = False
            if self._iterator is None:
                reader = self._make_reader(self._file)
                self._iterator = iter(reader.iter_messages(starting_at=self._current))
            record = self._pending or next(self._iterator, None)
            self._pending = None
            if record is None:
                self._status, self._current, self._anchor = self._status_ended, self.end_ns, None
                return None
            message = record[2]
            now = time.monotonic()
            if self._anchor is None:
                self._anchor = (now, max(self._current, self.start_ns))
            due = self._anchor[0] + (message.log_time - self._anchor[1]) / 1e9 / self._speed
            if due > now:
                self._pending = record
                return min(due - now, 0.05)
            self._current = int(message.log_time)
            topic = self._topics.get(message.channel_id)
            if topic is not None:
                self._channels.get(topic, None, None).log(message.data,
                                                          log_time=message.log_time)
                self.counts[topic] += 1
            self._server.broadcast_time(self._current)
            return None

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set."""
        while not stop.is_set():
            pause = self.step()
            if pause:
                stop.wait(pause)

    def close(self) -> None:
        """Stop the server and close the log; idempotent."""
        with contextlib.suppress(Exception):
            self._server.stop()
        self._channels.close()
        with contextlib.suppress(Exception):
            self._file.close()

    def __enter__(self) -> LogPlayer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def log_scene(path: str | os.PathLike[str], t_ns: int | None = None) -> dict[str, Any]:
    """The ``/viz/scene`` of a finished log as it stands at ``t_ns`` (default: the end), one
    ``foxglove.SceneUpdate`` (what a seek there sends; empty entities when there is none)."""
    import json

    from mcap.reader import make_reader

    state = viz.SceneState()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, _, message in reader.iter_messages(
                topics=[viz.SCENE_TOPIC], ending_at=None if t_ns is None else int(t_ns)):
            state.apply(json.loads(message.data))
    return state.snapshot()


def draw_scene(scene: dict[str, Any], output: str | os.PathLike[str],
               title: str | None = None) -> int:
    """Draw a scene's line entities as the 3-D panel shows them from above (the odometry frame,
    metres) into a PNG; returns the number of lines drawn (needs matplotlib, the plot extra)."""
    from epuck_hil.viz.plotting import pyplot

    plt = pyplot("the scene picture")
    fig, ax = plt.subplots(figsize=(8.4, 4.2), dpi=120)
    drawn = 0
    labelled: set[str] = set()
    for entity in scene["entities"]:
        name = entity["id"].split("/")[0].replace("_", " ")  # executed_path/N: one label
        for line in entity["lines"]:
            c = line["color"]
            xs = [p["x"] for p in line["points"]]
            ys = [p["y"] for p in line["points"]]
            ax.plot(xs, ys, color=(c["r"], c["g"], c["b"]), alpha=max(c["a"], 0.3),
                    linewidth=max(0.6, line["thickness"] * 400), solid_capstyle="round",
                    label=None if name in labelled else name)
            labelled.add(name)
            drawn += 1
    if labelled:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    ax.set_aspect("equal")
    ax.grid(True, color="#248eff", alpha=0.15)
    ax.set_xlabel(f"x (m, {viz.FRAME_ID})")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(output)
    plt.close(fig)
    return drawn


def _websocket() -> Any:
    _sdk()
    import foxglove.websocket

    return foxglove.websocket


# ------------------------------------------------------------------------ for the daemon


def watcher_link(hub_locator: str) -> Any:
    """The :class:`epuck_hil.bus.WatcherLink` a daemon's hub on ``hub_locator`` opens for its
    viewer: a listener of the other protocol on whose link the keys of :data:`DOWNSAMPLED_HZ`
    leave the hub at most that often. The hub then sends each wheel command to the link node
    and only about every other one to the viewer, whose process mostly sleeps through them."""
    from epuck_hil import bus

    return bus.WatcherLink(bus.watcher_locator(hub_locator), tuple(DOWNSAMPLED_HZ.items()))


def viewer_argv(connect: str, robot: str, address: str | None = None,
                parent_pid: int | None = None, via: str | None = None) -> list[str]:
    """The arguments after ``python -m epuck_hil`` that start the live viewer as a node (on the
    hub's watcher link ``via`` when it has one, :func:`watcher_link`)."""
    argv = ["view", "--connect", connect, "--robot", robot, "--report"]
    if via:
        argv += ["--via", via]
    if address:
        argv += ["--foxglove", address]
    if parent_pid is not None:
        argv += ["--parent-pid", str(parent_pid)]
    return argv


def serve_log(path: str | os.PathLike[str], address: str | None, stop: threading.Event,
              on_ready: Callable[[LogPlayer], None] | None = None) -> Counter[str]:
    """Serve a log with playback controls at ``address`` until ``stop``; messages sent per topic
    (``replay LOG --foxglove`` calls this)."""
    host, port = parse_address(address)
    with LogPlayer(path, host, port) as player:
        if on_ready is not None:
            on_ready(player)
        player.run(stop)
        return Counter(player.counts)
