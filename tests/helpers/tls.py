"""Test certificates (a CA, hub and node certificates, a rogue CA) made with ``openssl``, and copies
of the ``docs/zenoh-config/`` examples with their placeholders replaced for loopback."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "docs" / "zenoh-config"
EXAMPLE_FILES = ("multihost-tls-hub.json5", "multihost-tls-link.json5", "userpass-hub.json5",
                 "userpass-client.json5")
PLACEHOLDER_ENDPOINT = "192.0.2.10:7447"
PLACEHOLDER_TLS_DIR = "/etc/epuck-hil/tls/"
PLACEHOLDER_DICTIONARY = "/etc/epuck-hil/credentials.txt"
EXAMPLE_PASSWORD = "a-long-random-password"

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not found")


def openssl(*args: str, cwd: Path) -> None:
    """Run ``openssl ARGS`` in ``cwd``; raise on failure."""
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_ca(directory: Path, name: str) -> None:
    """A self-signed CA ``NAME.pem``/``NAME.key`` in ``directory``."""
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.pem", "-days", "30", "-subj", f"/CN=epuck-hil test {name}", cwd=directory)


def make_cert(directory: Path, name: str, ca: str) -> None:
    """A certificate ``NAME.pem``/``NAME.key`` (common name ``NAME``, valid for localhost and
    127.0.0.1, server and client use) signed by the CA ``ca``."""
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", f"/CN={name}", cwd=directory)
    (directory / f"{name}.ext").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
            "-CAcreateserial", "-days", "30", "-extfile", f"{name}.ext", "-out", f"{name}.pem",
            cwd=directory)


def make_test_certs(directory: Path, nodes: tuple[str, ...] = ("hub", "link")) -> Path:
    """The CA ``ca`` with a certificate per name in ``nodes``, plus ``rogue-ca`` and the
    ``rogue-link`` certificate it signed, in ``directory`` (skips the test without openssl)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not found")
    make_ca(directory, "ca")
    for name in nodes:
        make_cert(directory, name, "ca")
    make_ca(directory, "rogue-ca")
    make_cert(directory, "rogue-link", "rogue-ca")
    return directory


def example(name: str, directory: Path, port: int, certs: Path | None = None,
            dictionary: Path | None = None, edit: Callable[[str], str] | None = None) -> Path:
    """A copy of the example ``name`` in ``directory`` with the placeholders replaced (the
    loopback ``port``, the generated certificate folder and credentials dictionary)."""
    text = (EXAMPLES / name).read_text()
    text = text.replace(PLACEHOLDER_ENDPOINT, f"127.0.0.1:{port}")
    if certs is not None:
        text = text.replace(PLACEHOLDER_TLS_DIR, f"{certs}/")
    if dictionary is not None:
        text = text.replace(PLACEHOLDER_DICTIONARY, str(dictionary))
    if edit is not None:
        text = edit(text)
    out = directory / name
    out.write_text(text)
    return out
