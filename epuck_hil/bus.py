"""The Zenoh bus: the one builder of Zenoh configs and sessions, and a per-robot wrapper.

Rules (``docs/zenoh-mcap.md``): never the default config; peer mode; no multicast scouting, no
gossip; explicit loopback listen/connect endpoints (or unix sockets); adminspace off; a 1 s lease.
Every config is read back with ``get_json`` before ``zenoh.open``. A user's own config file
(``--zenoh-config``) is used as given, what it enables said in one line on stderr; when it cannot
connect, probes of its endpoints say why. Sessions are opened inside the
process that uses them (spawn, never fork) and closed explicitly.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import re
import secrets
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Self

import zenoh

from epuck_hil import messages
from epuck_hil.messages import Fault, MessageError

log = logging.getLogger(__name__)

LEASE_MS = 1000
"""Transport lease: a hung peer is noticed in about a second."""

TCP = "tcp"
UNIX = "unixsock-stream"

MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""Largest payload a subscriber decodes (a job's demonstrations are resampled to 2000 points:
tens of kB); a larger one is counted in ``Bus.oversized``, reported as a fault and dropped."""

MAX_TRANSPORT_MESSAGE_BYTES = 8 * 1024 * 1024
"""Zenoh's own receive limit (``transport/link/rx/max_message_size``, default 1 GiB): a larger
message is refused by the transport before it is reassembled in memory."""

REPLAYED = b"replayed"
"""Zenoh attachment of every message ``replay`` publishes: no node acts on such a message."""


class BusError(Exception):
    """Root error of the bus."""


class BusUnreachableError(BusError):
    """Nothing listens at the endpoint a client session was to connect to."""


class BusRefusedError(BusUnreachableError):
    """Something listens at the endpoint but refused the session (a certificate, the
    credentials, TLS against plain TCP): the endpoint cannot be joined, exit 3 like an
    unreachable one."""


class BusConfigError(BusError, ValueError):
    """A Zenoh config that breaks the loopback-only rules, or a bad endpoint."""


# ------------------------------------------------------------------------------------ configs


def _check_endpoint(endpoint: str) -> str:
    """Accept ``tcp/<loopback>:PORT`` or ``unixsock-stream/PATH``; return the protocol."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        raise BusConfigError(f"endpoint {endpoint!r}: expected 'tcp/127.0.0.1:PORT' or "
                             "'unixsock-stream/PATH'")
    if proto == UNIX:
        return UNIX
    if proto != TCP:
        raise BusConfigError(f"endpoint {endpoint!r}: only tcp and unixsock-stream are allowed")
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise BusConfigError(f"endpoint {endpoint!r} is not a loopback address; "
                             "use --zenoh-config for multi-host set-ups")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise BusConfigError(f"endpoint {endpoint!r}: bad port")
    return TCP


MODES = ("peer", "client")
"""Session modes we build: the hub (supervisor) is a peer; nodes are clients of the hub, since
peers without gossip do not route between the other peers connected to them."""


@dataclass(frozen=True)
class WatcherLink:
    """A second listener of the hub for a watcher (the viewer): on its link the keys of
    ``rates_hz`` (suffixes after ``epuck/<robot>/``) leave the hub at most that often (Zenoh's
    egress ``downsampling`` for that link protocol), so the watcher is not one more receiver of
    each wheel command. Its protocol differs from every other endpoint of the hub: no node's link
    is ever downsampled."""

    locator: str
    rates_hz: tuple[tuple[str, float], ...]


def watcher_locator(hub_locator: str, folder: str | os.PathLike[str] | None = None) -> str:
    """A locator for a :class:`WatcherLink` of the hub on ``hub_locator``, of the other protocol:
    a unix socket in ``folder`` (default :func:`runtime_dir`) beside a tcp hub, a free loopback
    tcp port beside a unix-socket hub."""
    if _check_endpoint(hub_locator) == UNIX:
        return f"tcp/127.0.0.1:{free_tcp_port()}"
    name = f"w{os.getpid()}-{secrets.token_hex(3)}.sock"  # short: sun_path holds ~107 bytes
    return f"{UNIX}/{unix_socket_path(folder if folder is not None else runtime_dir(), name)}"


def _watcher_section(watcher: WatcherLink, others: Sequence[str]) -> tuple[str, dict[str, Any]]:
    """The watcher's protocol and its ``downsampling`` item; refused when another endpoint of
    the session uses the same protocol (its link would be downsampled too)."""
    proto = _check_endpoint(watcher.locator)
    if any(_check_endpoint(e) == proto for e in others):
        raise BusConfigError(f"watcher endpoint {watcher.locator!r}: the hub's other endpoints "
                             f"use {proto} too; the watcher's link needs a protocol of its own")
    rules = [{"key_expr": f"{messages.KEY_ROOT}/*/{suffix}", "freq": float(hz)}
             for suffix, hz in watcher.rates_hz]
    if not rules or not all(hz > 0 for _, hz in watcher.rates_hz):
        raise BusConfigError("watcher link: give at least one key and positive rates")
    return proto, {"id": "watcher", "link_protocols": [proto], "flows": ["egress"],
                   "messages": ["put"], "rules": rules}


def loopback_document(
    listen_port: int | None = None,
    connect: Sequence[str | int] = (),
    unix_socket: str | os.PathLike[str] | None = None,
    mode: str = "peer",
    watcher: WatcherLink | None = None,
) -> dict[str, Any]:
    """The explicit config document of :func:`loopback_config` (a plain dict, for inspection)."""
    if mode not in MODES:
        raise BusConfigError(f"zenoh mode {mode!r}: only {', '.join(MODES)} are built here")
    listen: list[str] = []
    if listen_port is not None:
        listen.append(f"tcp/127.0.0.1:{int(listen_port)}")
    if unix_socket is not None:
        listen.append(f"{UNIX}/{os.fspath(unix_socket)}")
    connects = [f"tcp/127.0.0.1:{c}" if isinstance(c, int) else c for c in connect]
    protocols = sorted({_check_endpoint(e) for e in listen + connects}) or [TCP]
    if len(protocols) > 1:
        raise BusConfigError("mixing tcp and unix-socket endpoints in one session is not supported")
    downsampling: list[dict[str, Any]] = []
    if watcher is not None:
        proto, item = _watcher_section(watcher, listen + connects)
        listen.append(watcher.locator)
        protocols = sorted({*protocols, proto})
        downsampling.append(item)
    doc: dict[str, Any] = {
        "mode": mode,
        "scouting": {
            "multicast": {"enabled": False, "listen": False},
            "gossip": {"enabled": False},
        },
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connects},
        "transport": {"link": {"protocols": protocols, "tx": {"lease": LEASE_MS},
                               "rx": {"max_message_size": MAX_TRANSPORT_MESSAGE_BYTES}}},
        "adminspace": {"enabled": False},
    }
    if downsampling:
        doc["downsampling"] = downsampling
    return doc


def loopback_config(
    listen_port: int | None = None,
    connect: Sequence[str | int] = (),
    unix_socket: str | os.PathLike[str] | None = None,
    mode: str = "peer",
    watcher: WatcherLink | None = None,
) -> zenoh.Config:
    """Build the loopback-only Zenoh config.

    ``listen_port`` listens on ``tcp/127.0.0.1:PORT``; ``unix_socket`` listens on that socket path
    instead (``unixsock-stream``, no IP socket at all); ``connect`` lists endpoints to connect to
    (``"tcp/127.0.0.1:PORT"``, ``"unixsock-stream/PATH"`` or a bare port number). With neither
    listen option the listen list is an explicit ``[]``. ``watcher`` adds its listener of the
    other protocol and its egress downsampling (:class:`WatcherLink`).
    """
    doc = loopback_document(listen_port, connect, unix_socket, mode, watcher)
    config = zenoh.Config.from_json5(json.dumps(doc))
    check_loopback(config)
    return config


def _read(config: zenoh.Config, path: str) -> Any:
    try:
        return json.loads(config.get_json(path))
    except Exception:  # a key never set is an error in get_json: it means "the default"
        return None


def check_loopback(config: zenoh.Config) -> None:
    """Read the config back and raise :class:`BusConfigError` unless it obeys the loopback rules."""
    mode = _read(config, "mode")
    if mode not in MODES:
        raise BusConfigError(f"zenoh config mode reads {mode!r}, must be one of {MODES}")
    expected: dict[str, Any] = {
        "scouting/multicast/enabled": False,
        "scouting/multicast/listen": False,
        "scouting/gossip/enabled": False,
        "adminspace/enabled": False,
        "transport/link/tx/lease": LEASE_MS,
    }
    for path, want in expected.items():
        got = _read(config, path)
        if got != want:
            raise BusConfigError(f"zenoh config {path} reads {got!r}, must be {want!r}")
    protocols = _read(config, "transport/link/protocols")
    downsampling = _read(config, "downsampling") or []
    both = sorted([TCP, UNIX])
    if protocols not in ([TCP], [UNIX], both) or (protocols == both and len(downsampling) != 1):
        raise BusConfigError(f"zenoh config transport/link/protocols reads {protocols!r}")
    for item in downsampling:  # only a watcher's link: egress, on one protocol of its own
        if item.get("flows") != ["egress"] or len(item.get("link_protocols") or []) != 1:
            raise BusConfigError(f"zenoh config downsampling reads {item!r}: only a watcher "
                                 "link's egress on one protocol is built here")
    for path in ("listen/endpoints", "connect/endpoints"):
        endpoints = _read(config, path)
        if not isinstance(endpoints, list):
            raise BusConfigError(f"zenoh config {path} reads {endpoints!r}, must be a list")
        for endpoint in endpoints:
            _check_endpoint(endpoint)


_BUILD_PATH_RE = re.compile(r"\s*\bat \S+\.rs:\d+\.?")
_PEST_RE = re.compile(r"-->\s*(\d+):(\d+).*?=\s*(.+)", re.S)
_JSON5_RE = re.compile(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+)')


def zenoh_reason(err: BaseException) -> str:
    """Zenoh's error text in one line, without the library's build paths (``at …/x.rs:447``);
    a parse error of a config document as ``line L column C: what was expected``."""
    text = _BUILD_PATH_RE.sub("", str(err)).strip()
    text = re.sub(r"(\S+:) \1", r"\1", text)  # "127.0.0.1:7447: 127.0.0.1:7447: Address …"
    pest = _PEST_RE.search(text)
    if pest:
        return f"line {pest[1]} column {pest[2]}: {' '.join(pest[3].split())}"
    json5 = _JSON5_RE.search(text)
    if json5:
        return f"line {json5[2]} column {json5[3]}: {json5[1]}"
    return " ".join(text.split()) or type(err).__name__


def _endpoints(config: zenoh.Config, path: str) -> list[str]:
    """``listen/endpoints`` or ``connect/endpoints`` as a list (the per-mode form resolved)."""
    value = _read(config, path)
    if isinstance(value, dict):
        value = value.get(_read(config, "mode") or "peer", [])
    return [str(e) for e in value] if isinstance(value, list) else []


def describe_config(config: zenoh.Config) -> str:
    """What a Zenoh config enables, in one line: mode, listen and connect endpoints, protocols,
    multicast scouting and gossip, TLS (and mutual TLS), user/password, access control."""
    listen = _endpoints(config, "listen/endpoints")
    connect = _endpoints(config, "connect/endpoints")
    protocols = _read(config, "transport/link/protocols")
    parts = [f"mode {_read(config, 'mode') or 'peer (default)'}",
             f"listen {' '.join(listen) or 'none'}", f"connect {' '.join(connect) or 'none'}",
             f"protocols {','.join(protocols) if protocols else 'all (default)'}"]
    for name, path in (("multicast", "scouting/multicast/enabled"),
                       ("gossip", "scouting/gossip/enabled")):
        value = _read(config, path)
        parts.append(f"{name} {'off' if value is False else 'ON'}"
                     + (" (unset: on by default)" if value is None else ""))
    tls = _read(config, "transport/link/tls") or {}
    if any(e.partition("/")[0] in ("tls", "quic") for e in listen + connect):
        parts.append("TLS on, mutual" if tls.get("enable_mtls") else "TLS on, server certificate "
                     "only" if listen else "TLS on, no client certificate")
    else:
        parts.append("TLS off")
    usrpwd = _read(config, "transport/auth/usrpwd") or {}
    if usrpwd.get("dictionary_file"):
        parts.append(f"user/password from {usrpwd['dictionary_file']}")
    elif usrpwd.get("user"):
        parts.append(f"user/password as {usrpwd['user']!r}")
    else:
        parts.append("no user/password")
    acl = _read(config, "access_control") or {}
    if acl.get("enabled"):
        parts.append(f"access control on ({len(acl.get('subjects') or [])} subjects, default "
                     f"{acl.get('default_permission', 'deny')})")
    else:
        parts.append("access control off")
    return ", ".join(parts)


def config_from_file(path: str | os.PathLike[str], *, announce: bool = True) -> zenoh.Config:
    """Load a user's own Zenoh config (``--zenoh-config``), used as given; with ``announce``
    what it enables (:func:`describe_config`) is one line on stderr. A file that cannot be read
    or parsed is a :class:`BusConfigError` naming it (and the line and column Zenoh names)."""
    name = os.fspath(path)
    try:
        config = zenoh.Config.from_file(name)
    except Exception as err:
        reason = zenoh_reason(err)
        if not Path(name).is_file():
            reason = "no such file"
        raise BusConfigError(f"{name}: cannot load zenoh config: {reason}") from None
    if announce:
        sys.stderr.write(f"epuck-hil: zenoh config {name}: {describe_config(config)}\n")
        sys.stderr.flush()
    return config


def add_loopback_listener(config: zenoh.Config) -> str:
    """Add a ``tcp/127.0.0.1:<free port>`` listener to a user's hub config; return its locator.

    ``epuck-hil run --zenoh-config HUB`` uses the user's config for the hub (TLS, credentials,
    remote peers) and lets its own two nodes join on this loopback endpoint as clients; if the
    config has access control, those loopback sessions may drive (:func:`acl.with_loopback_nodes`).
    """
    protocols = _read(config, "transport/link/protocols")
    if protocols is not None and TCP not in protocols:
        raise BusConfigError(
            f"zenoh config transport/link/protocols is {protocols!r}: add \"tcp\" so the "
            "daemon's own nodes can join the hub on 127.0.0.1, or start them yourself with "
            "`epuck-hil link|learner --zenoh-config FILE`")
    endpoints = _read(config, "listen/endpoints") or []
    if isinstance(endpoints, dict):  # per-mode form {"router": [...], "peer": [...]}
        raise BusConfigError("zenoh config listen/endpoints: use a plain list for the hub")
    locator = f"tcp/127.0.0.1:{free_tcp_port()}"
    config.insert_json5("listen/endpoints", json.dumps([*endpoints, locator]))
    section = _read(config, "access_control") or {}
    if section.get("enabled"):
        from epuck_hil import acl

        acl.apply_access_control(config, acl.with_loopback_nodes(section))
    return locator


def open_session(config: zenoh.Config, *, user_config: bool = False) -> zenoh.Session:
    """Open a Zenoh session; refuses a config that is not loopback-only unless ``user_config``.

    ``user_config=True`` is for a config from :func:`config_from_file`: the user is in charge of
    it. When Zenoh cannot connect, probes of the connect endpoints say why (:func:`diagnose`):
    :class:`BusUnreachableError` when nothing listens, :class:`BusRefusedError` when something
    listens and refuses (a certificate, the credentials, TLS against plain TCP), a
    :class:`BusConfigError` for a certificate file that cannot be read, or for access control
    whose subjects the config cannot authenticate (:func:`check_access_control`).
    """
    if not user_config:
        check_loopback(config)
    check_access_control(config)
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:  # e.g. address in use, hub unreachable, refused credentials
        if "Unable to connect" not in str(err):
            raise BusError(f"cannot open the Zenoh session: {zenoh_reason(err)}") from None
        endpoints = _endpoints(config, "connect/endpoints")
        if user_config:
            raise diagnose(config, endpoints) from None
        where = ", ".join(endpoints) or "the configured endpoints"
        listening = [e for e in endpoints if probe_listener(e) is None]
        if listening:
            raise BusRefusedError(
                f"the daemon on {listening[0]} refused this session: it takes only "
                f"sessions with its credentials file (run as the daemon's user, or point "
                f"{CREDENTIALS_ENV} at a copy of the file it printed)") from None
        raise BusUnreachableError(
            f"no epuck-hil daemon on {where}: start one with `epuck-hil run --serve` "
            "(or `epuck-hil replay LOG --listen LOCATOR` to watch a log), or give "
            "--connect its endpoint") from None


def check_access_control(config: zenoh.Config) -> None:
    """Raise :class:`BusConfigError` when the config's ``access_control`` names user names but
    the hub has no ``transport/auth/usrpwd/dictionary_file``, or certificate common names
    without mutual TLS: no session could be recognised as those subjects."""
    section = _read(config, "access_control") or {}
    if not section.get("enabled") or not _endpoints(config, "listen/endpoints"):
        return
    subjects = section.get("subjects") or []
    users = sorted({u for s in subjects for u in s.get("usernames") or []})
    names = sorted({c for s in subjects for c in s.get("cert_common_names") or []})
    if users and not (_read(config, "transport/auth/usrpwd") or {}).get("dictionary_file"):
        raise BusConfigError(f"zenoh config access_control names the users {', '.join(users)} "
                             "but transport/auth/usrpwd has no dictionary_file: no session "
                             "could log in as them")
    if names and not (_read(config, "transport/link/tls") or {}).get("enable_mtls"):
        raise BusConfigError(f"zenoh config access_control names the certificates "
                             f"{', '.join(names)} but transport/link/tls/enable_mtls is not "
                             "true: no session shows a certificate")


PROBE_TIMEOUT_S = 1.5
"""How long a probe of a refused endpoint waits for a TCP connection or a TLS answer."""


def _address(locator: str) -> tuple[str, Any]:
    """``(protocol, address)`` of a locator: ``(host, port)`` for IP protocols, a path for unix
    sockets; the address is None when it cannot be read."""
    proto, _, rest = locator.partition("/")
    rest = rest.split("?", 1)[0].split("#", 1)[0]
    if proto == UNIX:
        return proto, rest or None
    host, _, port = rest.rpartition(":")
    return proto, (host.strip("[]"), int(port)) if host and port.isdigit() else None


def probe_listener(locator: str, timeout: float = PROBE_TIMEOUT_S) -> str | None:
    """None if a socket accepts connections at ``locator`` (tcp, tls or unix), else why not
    (``connection refused``, ``timed out``, …)."""
    proto, address = _address(locator)
    if address is None:
        return "not an address this probe can read"
    family = socket.AF_UNIX if proto == UNIX else socket.AF_INET6 if ":" in address[0] \
        else socket.AF_INET
    try:
        if proto == UNIX:
            with socket.socket(family, socket.SOCK_STREAM) as sock:
                sock.settimeout(timeout)
                sock.connect(address)
        else:
            socket.create_connection(address, timeout=timeout).close()
    except TimeoutError:
        return "timed out"
    except socket.gaierror as err:
        return f"host name not found: {err.strerror or err}".lower()
    except OSError as err:
        return (err.strerror or str(err)).lower()
    return None


def _tls_file(tls: dict[str, Any], name: str, folder: Path) -> str | None:
    """The file of the TLS setting ``name`` (or of ``name_base64``, written to ``folder``);
    :class:`BusConfigError` when the named file cannot be read."""
    path = tls.get(name)
    if path:
        if not os.access(path, os.R_OK):
            raise BusConfigError(f"zenoh config transport/link/tls/{name}: cannot read {path}")
        return str(path)
    encoded = tls.get(f"{name}_base64")
    if encoded:
        import base64

        target = folder / name
        target.write_bytes(base64.b64decode(encoded))
        return str(target)
    return None


def _tls_probe(locator: str, tls: dict[str, Any], *, verify: bool) -> str | None:
    """Open a TLS connection to ``locator`` as the Zenoh config's TLS settings would: None when
    the hub accepted it, else the likely cause in words."""
    import ssl
    import tempfile

    _, (host, port) = _address(locator)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        if verify:
            ca = _tls_file(tls, "root_ca_certificate", folder)
            try:
                if ca:
                    context.load_verify_locations(cafile=ca)
                else:
                    context.load_default_certs()
            except (ssl.SSLError, OSError) as err:
                raise BusConfigError(f"zenoh config transport/link/tls/root_ca_certificate {ca}: "
                                     f"not a PEM certificate ({err})") from None
            context.check_hostname = tls.get("verify_name_on_connect") is not False
        else:
            context.check_hostname = False
            context.verify_mode = ssl.CERT_NONE
        cert = _tls_file(tls, "connect_certificate", folder)
        key = _tls_file(tls, "connect_private_key", folder)
        if verify and cert and key:
            try:
                context.load_cert_chain(cert, key)
            except (ssl.SSLError, OSError) as err:
                raise BusConfigError(f"zenoh config transport/link/tls/connect_certificate {cert} "
                                     f"with connect_private_key {key}: {err}") from None
        try:
            with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S) as raw, \
                    context.wrap_socket(raw, server_hostname=host) as conn:
                conn.settimeout(PROBE_TIMEOUT_S / 2)
                with contextlib.suppress(TimeoutError):
                    conn.recv(1)  # a hub that refuses our certificate says so here (TLS 1.3)
        except ssl.SSLCertVerificationError as err:
            message = err.verify_message or str(err)
            if "hostname" in message.lower() or "ip address mismatch" in message.lower():
                return (f"the hub's certificate is not valid for {host} (wrong host name: the "
                        "address the nodes connect to must be in the hub certificate's "
                        "subjectAltName)")
            return (f"the hub's certificate is not trusted: {message} (unknown CA: is it "
                    f"signed by root_ca_certificate {tls.get('root_ca_certificate') or ''}?)")
        except ssl.SSLError as err:
            reason = (err.reason or str(err)).lower().replace("_", " ")
            if "certificate required" in reason:
                return ("the hub requires a client certificate (mutual TLS): set "
                        "transport/link/tls/connect_certificate and connect_private_key")
            if "alert" in reason and ("unknown ca" in reason or "certificate" in reason
                                      or "decrypt" in reason):
                return (f"the hub refused this node's certificate {cert} ({reason}: not signed "
                        "by the hub's root_ca_certificate?)")
            return f"no TLS handshake ({reason}: a plain tcp listener?)"
        except TimeoutError:
            return f"no TLS answer within {PROBE_TIMEOUT_S:.1f} s (a plain tcp listener?)"
        except (ConnectionResetError, BrokenPipeError):
            return "no TLS handshake (the hub closed the connection: a plain tcp listener?)"
        except OSError as err:
            return f"the TLS connection failed ({err.strerror or err})"
    return None


def _speaks_tls(locator: str) -> bool:
    """True if the listener at ``locator`` answers a TLS handshake (completes it, or refuses it
    with a TLS alert such as "certificate required")."""
    cause = _tls_probe(locator, {}, verify=False)
    return cause is None or "client certificate" in cause or "refused this node's" in cause


def diagnose(config: zenoh.Config, endpoints: Sequence[str]) -> BusError:
    """The error that says why a session of a user's config could not connect: what was tried
    and the likely cause, one endpoint after the other (probes: a TCP connection, a TLS
    handshake with the config's certificates)."""
    if not endpoints:
        return BusUnreachableError("the zenoh config has no connect/endpoints to join")
    tls = _read(config, "transport/link/tls") or {}
    user = (_read(config, "transport/auth/usrpwd") or {}).get("user")
    causes: list[str] = []
    nothing = True
    for locator in endpoints:
        proto = locator.partition("/")[0]
        down = probe_listener(locator)
        if down is not None:
            verb = "nothing listens at" if down == "connection refused" else "cannot reach"
            causes.append(f"{verb} {locator} ({down})")
            continue
        nothing = False
        cause = None
        if proto == "tls":
            cause = _tls_probe(locator, tls, verify=True)
        elif proto == TCP and _speaks_tls(locator):
            cause = (f"the hub speaks TLS there, not plain tcp: connect to "
                     f"tls/{locator.partition('/')[2]} with a root_ca_certificate")
        if cause is None:
            cause = (f"the hub refused user {user!r} (wrong password, or a user its "
                     "dictionary_file does not list)" if user else
                     "the hub refused the session (does it require user/password, "
                     "transport/auth/usrpwd, or a protocol this config does not use?)")
        causes.append(f"{locator}: {cause}")
    text = "cannot join the Zenoh network: " + "; ".join(causes)
    return BusUnreachableError(text) if nothing else BusRefusedError(text)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# -------------------------------------------------------------------------------- credentials

CREDENTIALS_ENV = "EPUCK_HIL_CREDENTIALS"
"""Environment variable naming a credentials file to use instead of the one found by endpoint."""

BUS_USER = "epuck-hil"
"""The Zenoh user name of a daemon's own bus (the password is what is secret)."""


def runtime_dir() -> Path:
    """The private folder (0700, this user's) of the credentials files:
    ``$XDG_RUNTIME_DIR/epuck-hil`` or ``/tmp/epuck-hil-<uid>``; refused if someone else owns
    it or others may enter it."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    folder = Path(base) / "epuck-hil" if base and Path(base).is_dir() else \
        Path(f"/tmp/epuck-hil-{os.getuid()}")
    folder.mkdir(mode=0o700, exist_ok=True)
    info = folder.stat()
    if info.st_uid != os.getuid() or info.st_mode & 0o077:
        raise BusConfigError(f"{folder}: not a private folder of this user (mode "
                             f"{info.st_mode & 0o777:o}); remove it or fix its permissions")
    return folder


def credentials_path(locator: str) -> Path:
    """Where the credentials of the daemon listening on ``locator`` are written."""
    name = "".join(c if c.isalnum() or c in ".-" else "-" for c in locator)[:120]
    return runtime_dir() / f"bus-{name}.json"


@dataclass(frozen=True)
class Credentials:
    """The secret a daemon's hub and its clients share (Zenoh user/password authentication).

    The hub reads the password from a dictionary file, the clients from the credentials file;
    both are 0600 in :func:`runtime_dir`. A process without the file cannot join the bus, so it
    can neither drive the robot nor forge a result.
    """

    locator: str
    user: str
    password: str
    path: Path
    pid: int

    @classmethod
    def create(cls, locator: str) -> Credentials:
        """A fresh secret for a hub about to listen on ``locator``, written to its file.

        Raises :class:`BusError` when a live daemon already holds that endpoint's file.
        """
        if os.environ.get(CREDENTIALS_ENV) is None:
            current = cls.find(locator)
            if current is not None and current.pid != os.getpid():
                raise BusError(f"a daemon (pid {current.pid}) already serves on {locator}; "
                               "stop it or give another --listen endpoint")
        creds = cls(locator, BUS_USER, secrets.token_urlsafe(32), credentials_path(locator),
                    os.getpid())
        try:
            _write_private(creds.path, json.dumps({
                "endpoint": locator, "user": creds.user, "password": creds.password,
                "pid": creds.pid}).encode())
            _write_private(creds.dictionary_path, f"{creds.user}:{creds.password}\n".encode())
        except OSError as err:
            creds.remove()
            raise BusError(f"cannot write the bus credentials {creds.path}: "
                           f"{err.strerror or err}") from err
        return creds

    @property
    def dictionary_path(self) -> Path:
        """The hub's Zenoh ``usrpwd`` dictionary file."""
        return self.path.with_suffix(".dictionary")

    @classmethod
    def find(cls, locator: str) -> Credentials | None:
        """The credentials of the live daemon on ``locator`` (or of :data:`CREDENTIALS_ENV`), or
        None when there is none (the daemon then runs without authentication)."""
        named = os.environ.get(CREDENTIALS_ENV)
        path = Path(named) if named else credentials_path(locator)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            creds = cls(str(doc["endpoint"]), str(doc["user"]), str(doc["password"]), path,
                        int(doc["pid"]))
        except FileNotFoundError:
            if named:
                raise BusConfigError(f"{path}: no such credentials file ({CREDENTIALS_ENV})") \
                    from None
            return None
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise BusConfigError(f"{path}: not an epuck-hil credentials file ({err})") from err
        if not named and not _pid_alive(creds.pid):
            return None  # left by a daemon that was killed
        return creds

    def remove(self) -> None:
        """Delete both files (the daemon is stopping)."""
        for path in (self.path, self.dictionary_path):
            with contextlib.suppress(OSError):
                path.unlink()


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by this user only (0600), replacing it atomically."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _with_auth(config: zenoh.Config, auth: dict[str, str]) -> zenoh.Config:
    config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return config


@dataclass(frozen=True)
class Endpoint:
    """Where one session listens and the others connect; picklable, so it crosses spawn.

    ``locator`` is ``tcp/127.0.0.1:PORT`` or ``unixsock-stream/PATH``.
    """

    locator: str

    @classmethod
    def tcp(cls, port: int | None = None) -> Endpoint:
        """A loopback TCP endpoint (a free port unless given)."""
        return cls(f"tcp/127.0.0.1:{port if port is not None else free_tcp_port()}")

    @classmethod
    def unix(cls, path: str | os.PathLike[str]) -> Endpoint:
        """A unix-socket endpoint at ``path`` (keep it short: sun_path holds ~107 bytes)."""
        return cls(f"{UNIX}/{os.fspath(path)}")

    def listen_config(self, credentials: Credentials | None = None,
                      watcher: WatcherLink | None = None) -> zenoh.Config:
        """Config for the session that listens on this endpoint; with ``credentials`` only
        sessions that present them may join; ``watcher`` adds that :class:`WatcherLink`."""
        proto = _check_endpoint(self.locator)
        if proto == UNIX:
            config = loopback_config(unix_socket=self.locator[len(UNIX) + 1 :], watcher=watcher)
        else:
            config = loopback_config(listen_port=int(self.locator.rpartition(":")[2]),
                                     watcher=watcher)
        if credentials is not None:
            _with_auth(config, {"dictionary_file": str(credentials.dictionary_path)})
        return config

    def _join(self, config: zenoh.Config, hub: str | None = None) -> zenoh.Config:
        creds = Credentials.find(hub or self.locator)
        if creds is not None:
            _with_auth(config, {"user": creds.user, "password": creds.password})
        return config

    def connect_config(self) -> zenoh.Config:
        """Config for a peer session that connects to this endpoint (and listens nowhere),
        with the daemon's credentials when it has some (:meth:`Credentials.find`)."""
        return self._join(loopback_config(connect=[self.locator]))

    def client_config(self, hub: str | None = None) -> zenoh.Config:
        """Config for a node of the daemon: a client of the hub listening on this endpoint,
        with the daemon's credentials when it has some (:meth:`Credentials.find`; those of the
        hub's main endpoint ``hub`` when this is its :class:`WatcherLink`)."""
        return self._join(loopback_config(connect=[self.locator], mode="client"), hub)


# ---------------------------------------------------------------------------------------- Bus

class Entity(Protocol):
    """A subscription, liveliness token or queryable: something to undeclare."""

    def undeclare(self) -> None:
        """Stop it."""


class BusInterface(Protocol):
    """What the daemon's nodes, recorder and supervisor use of a bus (one robot's keys)."""

    robot: str
    source: str
    published: Counter[str]
    malformed: int

    @property
    def closed(self) -> bool:
        """True once closed."""

    def key(self, suffix: str) -> str:
        """The full key of a suffix."""

    def publish(self, suffix: str, msg: messages.Message, *, replayed: bool = False) -> bytes:
        """Encode and publish a message; return the bytes."""

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish bytes as they are."""

    def publish_fault(self, kind: str, detail: str) -> None:
        """Publish a fault from this bus's source; never raises."""

    def subscribe(self, suffix_or_glob: str, handler: Callable[[str, bytes], None], *,
                  replayed: bool = False, max_bytes: int = ...) -> Any:
        """Raw subscription: ``handler(full_key, payload)``."""

    def subscribe_typed(self, suffix: str, handler: Callable[[Any], None], *,
                        replayed: bool = False,
                        on_malformed: Callable[[bytes, MessageError], None] | None = None
                        ) -> Any:
        """Decoded subscription; malformed payloads are counted and faulted."""

    def declare_liveliness(self, name: str) -> Any:
        """Declare ``alive/<name>``."""

    def watch_liveliness(self, name: str, on_change: Callable[[bool], None]) -> Any:
        """Follow ``alive/<name>`` (present tokens reported at once)."""

    def watch_liveliness_all(self, on_change: Callable[[str, bool], None]) -> Any:
        """Follow every ``alive/*`` token of the robot."""

    def drain(self, timeout: float = 5.0, name: str = "recorder") -> bool:
        """Wait until the recorder has what this bus published."""

    def serve_drain(self, name: str = "recorder",
                    wait_for: Callable[[dict[str, int], float], bool] | None = None,
                    timeout: float = 5.0) -> Any:
        """Answer :meth:`drain` calls."""

    def close(self) -> None:
        """Undeclare everything; idempotent."""



RawHandler = Callable[[str, bytes], None]
"""A raw subscriber: ``handler(key, payload_bytes)``."""


class BusBase:
    """What every bus does the same way on top of its transport's ``publish_raw`` and
    ``subscribe`` (python-can's ``BusABC``): keys, validated publishing, faults, decoded
    subscriptions, the context manager. Subclasses set ``robot``, ``source``, ``malformed``,
    ``_lock`` and ``_closed``."""

    robot: str
    source: str
    published: Counter[str]
    malformed: int
    _lock: threading.Lock
    _closed: bool

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish bytes as they are (the transport's part)."""
        raise NotImplementedError

    def subscribe(self, suffix_or_glob: str, handler: Callable[[str, bytes], None], *,
                  replayed: bool = False, max_bytes: int = 0) -> Any:
        """Raw subscription (the transport's part)."""
        raise NotImplementedError

    def close(self) -> None:
        """Undeclare everything; idempotent (the transport's part)."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def key(self, suffix: str) -> str:
        """The full key of a suffix for this robot."""
        return messages.key(self.robot, suffix)

    def publish(self, suffix: str, msg: messages.Message, *, replayed: bool = False) -> bytes:
        """Encode ``msg`` (validated) and publish it on ``suffix``; return the bytes sent."""
        expected = messages.KEYS.get(suffix)
        if expected is not None and type(msg) is not expected:
            raise MessageError(type(msg).__name__, "", f"{suffix} carries {expected.__name__}")
        data = messages.encode(msg)
        self.publish_raw(suffix, data, replayed=replayed)
        return data

    def publish_fault(self, kind: str, detail: str) -> None:
        """Publish a :class:`Fault` from this bus's ``source``; never raises."""
        try:
            self.publish("fault", Fault(source=self.source, kind=kind, detail=detail,
                                        t_ns=time.time_ns(), seq=self.published["fault"]))
        except Exception:  # a closed session must not turn a fault into a crash
            log.exception("could not publish fault %s: %s", kind, detail)

    def subscribe_typed(
        self, suffix: str, handler: Callable[[Any], None], *, replayed: bool = False,
        on_malformed: Callable[[bytes, MessageError], None] | None = None,
    ) -> Any:
        """Subscribe to ``suffix`` (or a glob of catalogue keys) and hand over decoded messages.

        A payload that fails to decode increments ``malformed`` and is published as a ``fault``
        (kind ``malformed_message``); the handler never sees it (``on_malformed(payload,
        error)`` does, if given) and the node keeps running.
        """

        def on_raw(full_key: str, data: bytes) -> None:
            parts = messages.split_key(full_key)
            key_suffix = parts[1] if parts else full_key
            try:
                msg = messages.decode(key_suffix, data)
            except MessageError as err:
                with self._lock:
                    self.malformed += 1
                log.warning("malformed message on %s: %s", full_key, err)
                self.publish_fault("malformed_message", f"{full_key}: {err}")
                if on_malformed is not None:
                    on_malformed(data, err)
                return
            handler(msg)

        return self.subscribe(suffix, on_raw, replayed=replayed)


class Bus(BusBase):
    """A Zenoh session seen by one robot: keys are ``epuck/<robot>/<suffix>``.

    Everything published goes through declared publishers with ``CongestionControl.BLOCK`` (never
    dropped: what is published must reach the log). ``published`` counts messages per suffix and
    ``malformed`` counts payloads that failed to decode in :meth:`subscribe_typed`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = "epuck",
        *,
        source: str = "bus",
        owns_session: bool = True,
    ) -> None:
        messages.key(robot, "x")  # validates the robot name
        self.session = session
        self.robot = robot
        self.source = source
        self.published: Counter[str] = Counter()
        self.malformed = 0
        self.oversized = 0
        self.replayed_ignored = 0
        self._owns_session = owns_session
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []
        self._closed = False

    @classmethod
    def open(
        cls,
        config: zenoh.Config,
        robot: str = "epuck",
        *,
        source: str = "bus",
        user_config: bool = False,
    ) -> Bus:
        """Open a session from ``config`` (see :func:`open_session`) and wrap it."""
        return cls(open_session(config, user_config=user_config), robot, source=source)

    def publisher(self, suffix: str) -> zenoh.Publisher:
        """The (cached) publisher of ``suffix``, declared with ``CongestionControl.BLOCK``."""
        with self._lock:
            pub = self._publishers.get(suffix)
            if pub is None:
                pub = self.session.declare_publisher(
                    self.key(suffix),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                self._publishers[suffix] = pub
            return pub

    def publish_raw(self, suffix: str, data: bytes, *, replayed: bool = False) -> None:
        """Publish already-encoded bytes on ``suffix`` (marked :data:`REPLAYED` if ``replayed``)."""
        if replayed:
            self.publisher(suffix).put(data, attachment=REPLAYED)
        else:
            self.publisher(suffix).put(data)
        with self._lock:
            self.published[suffix] += 1

    def subscribe(self, suffix_or_glob: str, handler: RawHandler, *, replayed: bool = False,
                  max_bytes: int = MAX_MESSAGE_BYTES) -> zenoh.Subscriber[None]:
        """Subscribe to ``epuck/<robot>/<suffix_or_glob>`` with a plain callback (no drops).

        ``handler(key, payload)`` runs on a Zenoh thread; an exception in it is logged, not raised.
        Messages marked :data:`REPLAYED` reach it only with ``replayed=True`` (a viewer's choice:
        nothing that actuates asks for them); a payload over ``max_bytes`` never does (counted
        in ``oversized`` and reported as a ``fault``, before it is copied).
        """

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if not replayed and is_replayed(sample):
                with self._lock:
                    self.replayed_ignored += 1
                return
            size = len(sample.payload)
            if size > max_bytes:
                with self._lock:
                    self.oversized += 1
                self.publish_fault("oversized_message", f"{sample.key_expr}: {size} bytes, at "
                                                        f"most {max_bytes} taken: dropped")
                return
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber of %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(self.key(suffix_or_glob), on_sample)
        with self._lock:
            self._entities.append(sub)
        return sub

    def declare_liveliness(self, name: str) -> zenoh.LivelinessToken:
        """Declare the liveliness token ``epuck/<robot>/alive/<name>``."""
        token = self.session.liveliness().declare_token(self.key(f"alive/{name}"))
        with self._lock:
            self._entities.append(token)
        return token

    def watch_liveliness(
        self, name: str, on_change: Callable[[bool], None]
    ) -> zenoh.Subscriber[None]:
        """Call ``on_change(True)`` when ``alive/<name>`` appears (also if already present) and
        ``on_change(False)`` when it disappears."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                on_change(sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher of %s failed", name)

        sub = self.session.liveliness().declare_subscriber(
            self.key(f"alive/{name}"), on_sample, history=True
        )
        with self._lock:
            self._entities.append(sub)
        return sub

    def watch_liveliness_all(
        self, on_change: Callable[[str, bool], None]
    ) -> zenoh.Subscriber[None]:
        """Call ``on_change(name, alive)`` for every ``alive/<name>`` token of this robot."""
        prefix = self.key("alive") + "/"

        def on_sample(sample: zenoh.Sample) -> None:
            key_text = str(sample.key_expr)
            name = key_text[len(prefix):] if key_text.startswith(prefix) else key_text
            try:
                on_change(name, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher of %s failed", key_text)

        sub = self.session.liveliness().declare_subscriber(
            self.key("alive/**"), on_sample, history=True
        )
        with self._lock:
            self._entities.append(sub)
        return sub

    def drain(self, timeout: float = 5.0, name: str = "recorder") -> bool:
        """Wait until ``name`` (the recorder) has handled everything this bus published so far.

        Closing a session drops whatever is still queued (measured: a session closed right after
        50 000 puts delivered 17 596 of them to a slow subscriber). The query carries this bus's
        per-suffix ``published`` counts; the ``epuck/<robot>/sync/<name>`` queryable (see
        :meth:`serve_drain`) replies once its own counts have caught up. Returns False when
        nobody confirmed within ``timeout``. Call it before :meth:`close` in every node.
        """
        with self._lock:
            counts = dict(self.published)
        payload = json.dumps({"source": self.source, "published": counts}).encode()
        replies = self.session.get(self.key(f"sync/{name}"), payload=payload, timeout=timeout)
        return any(reply.ok is not None for reply in replies)

    def serve_drain(
        self,
        name: str = "recorder",
        wait_for: Callable[[dict[str, int], float], bool] | None = None,
        timeout: float = 5.0,
    ) -> Any:
        """Declare the ``sync/<name>`` queryable that :meth:`drain` waits for.

        ``wait_for(published_counts, timeout)`` (the recorder's) blocks until those counts have
        been handled and returns whether they were; without it the reply only proves the puts
        reached this process.
        """

        def on_query(query: Any) -> None:
            try:
                counts: dict[str, int] = {}
                if query.payload is not None:
                    counts = json.loads(query.payload.to_bytes() or b"{}").get("published", {})
                if wait_for is not None and not wait_for(counts, timeout):
                    return  # no reply: the caller's drain() reports False
                query.reply(self.key(f"sync/{name}"), b"{}")
            except Exception:
                log.exception("drain query failed")

        queryable = self.session.declare_queryable(self.key(f"sync/{name}"), on_query)
        with self._lock:
            self._entities.append(queryable)
        return queryable

    def close(self) -> None:
        """Undeclare everything and close the session (if this bus owns it); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = list(self._entities) + list(self._publishers.values())
            self._entities.clear()
            self._publishers.clear()
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()


def is_replayed(sample: zenoh.Sample) -> bool:
    """True if ``sample`` carries the :data:`REPLAYED` attachment."""
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == REPLAYED


@contextlib.contextmanager
def open_bus(
    config: zenoh.Config, robot: str = "epuck", *, source: str = "bus", user_config: bool = False
) -> Iterator[Bus]:
    """Context manager: a :class:`Bus` on a fresh session, always closed on exit."""
    bus = Bus.open(config, robot, source=source, user_config=user_config)
    try:
        yield bus
    finally:
        bus.close()


# ---------------------------------------------------------------------- spawnable test endpoint


def wait_for_subscriber(publisher: zenoh.Publisher, timeout: float = 5.0) -> bool:
    """Wait until a publisher has a matching subscriber (connections take a few ms to settle)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = publisher.matching_status
        if getattr(status, "matching", status) is True:
            return True
        time.sleep(0.005)
    return False


def echo_node(
    locator: str,
    robot: str,
    in_suffix: str,
    out_suffix: str,
    ready: Any,
    stop: Any,
    listen: bool = False,
) -> None:
    """Spawn target for tests and benchmarks: republish every payload of ``in_suffix`` unchanged on
    ``out_suffix`` until ``stop`` (an Event) is set. ``ready`` (an Event) is set once subscribed.

    Connects to ``locator`` (or listens on it with ``listen=True``); the session is closed on exit.
    """
    endpoint = Endpoint(locator)
    config = endpoint.listen_config() if listen else endpoint.connect_config()
    with open_bus(config, robot, source="echo") as bus:
        pub = bus.publisher(out_suffix)

        def on_raw(_key: str, data: bytes) -> None:
            pub.put(data)

        bus.subscribe(in_suffix, on_raw)
        bus.declare_liveliness("echo")
        ready.set()
        while not stop.is_set():  # poll: a waiter killed inside Event.wait deadlocks set()
            time.sleep(0.02)


def unix_socket_path(directory: str | os.PathLike[str], name: str = "zenoh.sock") -> str:
    """A unix-socket path in ``directory``, checked against the ~107-byte sun_path limit."""
    path = str(Path(directory) / name)
    if len(path.encode()) > 100:
        raise BusConfigError(f"unix socket path too long ({len(path)} bytes): {path}")
    return path


# ------------------------------------------------------------------------- the whole network

RobotHandler = Callable[[str, str, bytes], None]
"""A subscriber of every robot: ``handler(robot, full_key, payload_bytes)``."""

RobotLivelinessHandler = Callable[[str, str, bool], None]
"""A liveliness watcher of every robot: ``handler(robot, token_name, alive)``."""


class NetworkBusInterface(Protocol):
    """What ``record`` and ``status`` use of a bus: every robot's keys, not one prefix."""

    def subscribe_robots(self, handler: RobotHandler, robots: Sequence[str] = ()) -> Any:
        """Every message on ``epuck/<robot>/**`` of ``robots`` (every robot if empty)."""

    def watch_robots(self, on_change: RobotLivelinessHandler,
                     robots: Sequence[str] = ()) -> Any:
        """Every ``epuck/<robot>/alive/<name>`` token (present ones reported at once)."""

    def robot_bus(self, robot: str) -> BusInterface:
        """A per-robot bus on the same session (closed with this one)."""

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""


def robot_key_exprs(robots: Sequence[str], suffix: str) -> list[str]:
    """``epuck/*/<suffix>``, or ``epuck/<robot>/<suffix>`` for each of ``robots``."""
    if not robots:
        return [f"{messages.KEY_ROOT}/*/{suffix}"]
    return [messages.key(robot, suffix) for robot in dict.fromkeys(robots)]


class NetworkBus:
    """A Zenoh session seen across robots: subscriptions and liveliness on ``epuck/*/…``.

    Delivery rules are those of :meth:`Bus.subscribe`: messages marked :data:`REPLAYED` are left
    out, payloads over :data:`MAX_MESSAGE_BYTES` are counted in ``oversized`` and dropped unread.
    :meth:`robot_bus` gives a :class:`Bus` of one robot on the same session (to serve that
    robot's ``sync/recorder`` or publish its faults).
    """

    def __init__(self, session: zenoh.Session, *, source: str = "network",
                 owns_session: bool = True) -> None:
        self.session = session
        self.source = source
        self.oversized = 0
        self.replayed_ignored = 0
        self._owns_session = owns_session
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._robot_buses: dict[str, Bus] = {}
        self._closed = False

    @classmethod
    def open(cls, config: zenoh.Config, *, source: str = "network",
             user_config: bool = False) -> NetworkBus:
        """Open a session from ``config`` (see :func:`open_session`) and wrap it."""
        return cls(open_session(config, user_config=user_config), source=source)

    def subscribe_robots(self, handler: RobotHandler, robots: Sequence[str] = ()) -> list[Any]:
        """Subscribe to ``epuck/*/**`` (or the named robots' keys); ``handler(robot, key,
        payload)`` runs on a Zenoh thread, an exception in it is logged."""

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if is_replayed(sample):
                with self._lock:
                    self.replayed_ignored += 1
                return
            key_text = str(sample.key_expr)
            parts = messages.split_key(key_text)
            if parts is None:
                return
            if len(sample.payload) > MAX_MESSAGE_BYTES:
                with self._lock:
                    self.oversized += 1
                log.warning("%s: %d bytes, at most %d taken: dropped", key_text,
                            len(sample.payload), MAX_MESSAGE_BYTES)
                return
            try:
                handler(parts[0], key_text, sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber of %s failed", key_text)

        subs = [self.session.declare_subscriber(expr, on_sample)
                for expr in robot_key_exprs(robots, "**")]
        with self._lock:
            self._entities.extend(subs)
        return subs

    def watch_robots(self, on_change: RobotLivelinessHandler,
                     robots: Sequence[str] = ()) -> list[Any]:
        """Follow every ``epuck/<robot>/alive/<name>`` token (those present reported at once)."""

        def on_sample(sample: zenoh.Sample) -> None:
            key_text = str(sample.key_expr)
            parts = messages.split_key(key_text)
            if parts is None or not parts[1].startswith("alive/"):
                return
            try:
                on_change(parts[0], parts[1][len("alive/"):],
                          sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher of %s failed", key_text)

        subs = [self.session.liveliness().declare_subscriber(expr, on_sample, history=True)
                for expr in robot_key_exprs(robots, "alive/**")]
        with self._lock:
            self._entities.extend(subs)
        return subs

    def robot_bus(self, robot: str) -> Bus:
        """The :class:`Bus` of ``robot`` on this session (one per robot, closed with this)."""
        with self._lock:
            bus = self._robot_buses.get(robot)
            if bus is None:
                bus = self._robot_buses[robot] = Bus(self.session, robot, source=self.source,
                                                     owns_session=False)
            return bus

    def close(self) -> None:
        """Undeclare everything and close the session (if this owns it); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = list(self._entities), []
            buses = list(self._robot_buses.values())
        for bus in buses:
            bus.close()
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
