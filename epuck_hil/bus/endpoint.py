"""Where a daemon's bus listens and how its nodes join it: loopback TCP or unix-socket
endpoints and the daemon's private credentials file."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import zenoh

from epuck_hil.bus.config import (
    CREDENTIALS_ENV,
    UNIX,
    BusConfigError,
    BusError,
    WatcherLink,
    check_endpoint,
    free_tcp_port,
    loopback_config,
)

# -------------------------------------------------------------------------------- credentials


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
        proto = check_endpoint(self.locator)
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



def unix_socket_path(directory: str | os.PathLike[str], name: str = "zenoh.sock") -> str:
    """A unix-socket path in ``directory``, checked against the ~107-byte sun_path limit."""
    path = str(Path(directory) / name)
    if len(path.encode()) > 100:
        raise BusConfigError(f"unix socket path too long ({len(path)} bytes): {path}")
    return path


def watcher_locator(hub_locator: str, folder: str | os.PathLike[str] | None = None) -> str:
    """A locator for a :class:`WatcherLink` of the hub on ``hub_locator``, of the other protocol:
    a unix socket in ``folder`` (default :func:`runtime_dir`) beside a tcp hub, a free loopback
    tcp port beside a unix-socket hub."""
    if check_endpoint(hub_locator) == UNIX:
        return f"tcp/127.0.0.1:{free_tcp_port()}"
    name = f"w{os.getpid()}-{secrets.token_hex(3)}.sock"  # short: sun_path holds ~107 bytes
    return f"{UNIX}/{unix_socket_path(folder if folder is not None else runtime_dir(), name)}"
