"""Real part: a headless Chromium (Debian package ``chromium``) driven over the DevTools
protocol, with a small stdlib websocket client (no playwright, nothing downloaded).

``needs_chromium`` skips a test, with that reason, when the browser is not installed
(``scripts/bootstrap.sh`` installs it as root). :class:`Browser` opens one page, evaluates
JavaScript in it (:meth:`Browser.evaluate`, :meth:`Browser.wait_for`) and takes
screenshots (:meth:`Browser.screenshot`, PNG bytes).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import socket
import struct
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

DEADLINE_S = 30.0


def chromium_path() -> str | None:
    """The Chromium binary, or None."""
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return None


needs_chromium = pytest.mark.skipif(
    chromium_path() is None,
    reason="chromium not installed (as root: apt-get install chromium; scripts/bootstrap.sh "
    "does it)",
)


class _WebSocket:
    """Just enough RFC 6455 for the DevTools protocol: text frames, masked from us."""

    def __init__(self, url: str) -> None:
        m = re.fullmatch(r"ws://([^/:]+):(\d+)(/.*)", url)
        if not m:
            raise ValueError(f"unexpected DevTools URL {url!r}")
        self.sock = socket.create_connection((m.group(1), int(m.group(2))), timeout=DEADLINE_S)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {m.group(3)} HTTP/1.1\r\nHost: {m.group(1)}:{m.group(2)}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the websocket handshake")
            head += chunk
        head, _, self._buf = head.partition(b"\r\n\r\n")
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"websocket refused: {head[:200]!r}")

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the websocket")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def send(self, text: str) -> None:
        data = text.encode()
        n = len(data)
        head = bytes([0x81])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(head + mask + body)

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            opcode = b0 & 0x0F
            if opcode == 0x8:
                raise ConnectionError("DevTools closed the websocket")
            if opcode in (0x9, 0xA):  # ping / pong: not used by DevTools
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


class Browser:
    """A headless Chromium with one page at ``url`` (``width`` x ``height`` CSS px)."""

    def __init__(self, url: str, width: int = 1400, height: int = 800) -> None:
        exe = chromium_path()
        if exe is None:
            pytest.skip("chromium not installed")
        self.profile = tempfile.mkdtemp(prefix="rfkon-chromium-")
        self.proc = subprocess.Popen(
            [
                exe,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                "--force-device-scale-factor=1",
                f"--window-size={width},{height}",
                f"--user-data-dir={self.profile}",
                "--remote-debugging-port=0",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        self._id = 0
        try:
            port = self._devtools_port()
            # chromium keeps logging to stderr: drain it, or a full pipe would stall it
            threading.Thread(target=self._drain, daemon=True).start()
            req = urllib.request.Request(f"http://127.0.0.1:{port}/json/new?{url}", method="PUT")
            with urllib.request.urlopen(req, timeout=DEADLINE_S) as resp:
                target = json.load(resp)
            self.ws = _WebSocket(target["webSocketDebuggerUrl"])
        except BaseException:
            self.close()
            raise

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        with contextlib.suppress(OSError, ValueError):
            while self.proc.stderr.read(65536):
                pass

    def _devtools_port(self) -> int:
        assert self.proc.stderr is not None
        end = time.monotonic() + DEADLINE_S
        seen = []
        while time.monotonic() < end:
            line = self.proc.stderr.readline().decode(errors="replace")
            if not line and self.proc.poll() is not None:
                break
            seen.append(line)
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if m:
                return int(m.group(1))
        raise RuntimeError("chromium did not start its DevTools server: " + "".join(seen)[-800:])

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """One DevTools command; its ``result`` (events in between are skipped)."""
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def evaluate(self, expression: str) -> Any:
        """The JSON value of a JavaScript expression in the page (a promise is awaited)."""
        res = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in res:
            raise RuntimeError(f"page error: {res['exceptionDetails']}")
        return res["result"].get("value")

    def wait_for(self, expression: str, what: str, timeout_s: float = DEADLINE_S) -> Any:
        """Evaluate ``expression`` until it is truthy; return it (fail naming ``what``)."""
        end = time.monotonic() + timeout_s
        while True:
            with contextlib.suppress(RuntimeError):
                got = self.evaluate(expression)
                if got:
                    return got
            if time.monotonic() > end:
                raise AssertionError(f"timed out waiting in the page for {what}")
            time.sleep(0.1)

    def screenshot(self) -> bytes:
        """A PNG of the page's viewport."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        with contextlib.suppress(AttributeError):
            self.ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        shutil.rmtree(self.profile, ignore_errors=True)


def png_pixel(png: bytes, u: int, v: int) -> tuple[int, int, int]:
    """The RGB (0-255) of pixel column ``u``, row ``v`` of a PNG (matplotlib reads it)."""
    import io

    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")
    r, g, b = (round(float(c) * 255) for c in img[v, u, :3])
    return r, g, b


def save_png(png: bytes, path: str | Path) -> None:
    Path(path).write_bytes(png)
