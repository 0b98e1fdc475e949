"""Zenoh configs and sessions: the one loopback-only builder, a user's config file said in one
line, and probes that name why a session was refused.

Rules (``docs/zenoh-mcap.md``): never the default config; peer mode; no multicast scouting, no
gossip; explicit loopback listen/connect endpoints (or unix sockets); adminspace off; a 1 s lease.
Every config is read back with ``get_json`` before ``zenoh.open``. A user's own config file
(``--zenoh-config``) is used as given, what it enables said in one line on stderr; when it cannot
connect, probes of its endpoints say why. Sessions are opened inside the process that uses them
(spawn, never fork) and closed explicitly.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import re
import socket
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from epuck_hil import messages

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


def check_endpoint(endpoint: str) -> str:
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


def _watcher_section(watcher: WatcherLink, others: Sequence[str]) -> tuple[str, dict[str, Any]]:
    """The watcher's protocol and its ``downsampling`` item; refused when another endpoint of
    the session uses the same protocol (its link would be downsampled too)."""
    proto = check_endpoint(watcher.locator)
    if any(check_endpoint(e) == proto for e in others):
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
    protocols = sorted({check_endpoint(e) for e in listen + connects}) or [TCP]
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
            check_endpoint(endpoint)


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


CREDENTIALS_ENV = "EPUCK_HIL_CREDENTIALS"
"""Environment variable naming a credentials file to use instead of the one found by endpoint."""


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
