"""Test helpers for KONSENS and SensDug: a line client, a self-signed TLS certificate
(made at test time with the ``openssl`` program), and a KONSENS fixture on a free port.
``wait_for`` is realparts_mqtt's, re-exported for the KONSENS and SensDug tests."""

from __future__ import annotations

import json
import shutil
import socket
import ssl
import subprocess
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from realparts_mongo import MongoServer
from realparts_mqtt import wait_for  # noqa: F401 - re-exported: one polling helper

from sensdug.config import KonsensConfig
from sensdug.konsens import KonsensInThread

WAIT_S = 30.0  # safety net for waits on real parts; tests assert behaviour, not time


def wifi_doc(msg_id: str, node: str = "n1", n: int = 3, **over: Any) -> dict[str, Any]:
    """A valid wifi message object with ``n`` readings."""
    d: dict[str, Any] = {
        "v": 1,
        "msg_id": msg_id,
        "node": node,
        "tech": "wifi",
        "t": time.time() - 1.0,
        "readings": [
            {
                "mac": f"aa:bb:cc:dd:{i // 256:02x}:{i % 256:02x}",
                "rss": -40.0 - i % 60,
                "freq": 2412,
                "ssid": "lab",
            }
            for i in range(n)
        ],
    }
    d.update(over)
    return d


def as_line(d: Any) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode() + b"\n"


_OPEN: list[LineClient] = []


@pytest.fixture(autouse=True)
def _close_line_clients() -> Iterator[None]:
    """Close every :class:`LineClient` a test opened."""
    yield
    while _OPEN:
        _OPEN.pop().close()


class LineClient:
    """A blocking TCP (or TLS) client that writes lines and reads ack objects; closed
    at the end of the test that opened it."""

    def __init__(self, port: int, ctx: ssl.SSLContext | None = None, timeout_s: float = WAIT_S):
        sock = socket.create_connection(("127.0.0.1", port), timeout_s)
        if ctx is not None:
            sock = ctx.wrap_socket(sock, server_hostname="localhost")
        self.sock = sock
        self.rfile = sock.makefile("rb")
        _OPEN.append(self)

    def send(self, *lines: bytes) -> None:
        self.sock.sendall(b"".join(lines))

    def ack(self) -> dict[str, Any] | None:
        """The next ack object, or None at EOF."""
        raw = self.rfile.readline()
        if not raw:
            return None
        assert raw.endswith(b"\n"), raw
        return json.loads(raw)

    def acks(self, n: int) -> list[dict[str, Any] | None]:
        return [self.ack() for _ in range(n)]

    def exchange(self, d: Any) -> dict[str, Any] | None:
        self.send(as_line(d))
        return self.ack()

    def closed_by_server(self) -> bool:
        """True when the server closed the connection (EOF or reset) before more data."""
        try:
            return self.rfile.read(1) == b""
        except (ConnectionResetError, BrokenPipeError):
            return True

    def close(self) -> None:
        self.rfile.close()
        self.sock.close()


def make_cert(directory: Path) -> tuple[Path, Path]:
    """A self-signed certificate for ``localhost`` / 127.0.0.1 and its key (openssl CLI)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("the openssl program is missing (Debian: apt install openssl)")
    cert, key = directory / "cert.pem", directory / "key.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
         "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return cert, key


def client_context(cert: Path) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=str(cert))


def konsens_config(server: MongoServer, db: str, **over: Any) -> KonsensConfig:
    """A KONSENS config on a free loopback port against ``server`` / ``db``."""
    return replace(KonsensConfig(listen="127.0.0.1:0", mongo=server.uri, db=db), **over)


@pytest.fixture
def konsens(mongo_server: MongoServer, mongo_db: str) -> Iterator[KonsensInThread]:
    """A KONSENS (defaults, free port) on the session MongoDB, a fresh database."""
    with KonsensInThread(konsens_config(mongo_server, mongo_db)) as k:
        yield k
