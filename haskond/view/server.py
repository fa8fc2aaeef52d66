"""The view's web server: MQTT in (paho via :class:`haskond.mqtt.MqttLink`), Server-Sent
Events out, the page's static files from the package.

[IO] Threads: paho's network thread only enqueues (bounded inbox); one pump thread turns
each :data:`BATCH_S` of messages into page events (:class:`haskond.view.state.ViewState`,
under one lock) and writes the encoded bytes to every event stream's non-blocking socket
itself (one wake-up per batch for all clients: no thread hand-off per client, which was
most of the view's CPU); what a socket does not take at once waits in that client's
bounded backlog. A client with more than ``client_queue`` batches waiting (it reads too
slowly) is dropped, so the publisher side never waits for a browser. One thread per HTTP
connection (``ThreadingHTTPServer``) serves requests; an event stream's thread only waits
for its stream to end. Keep-alive ``stats`` events go out every :data:`TICK_S`.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import hmac
import json
import logging
import queue
import socket
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any

from haskond.view.state import (
    MAX_PAYLOAD_BYTES,
    PageEvent,
    PoseFix,
    ViewState,
    encode_event,
    parse_initialpose_request,
)

log = logging.getLogger(__name__)

TICK_S = 2.0
"""A ``stats`` event at least this often: the page's sign of life (stale after 3 ticks)."""
CLIENT_QUEUE = 256
"""Batches waiting for one client at most; beyond that the client is dropped."""
INBOX = 10_000
"""MQTT messages waiting for the pump at most (paho's thread drops the newest beyond)."""
SEND_BUFFER_BYTES = 64 * 1024
"""Kernel send buffer of an event stream: a stalled browser holds this much, not megabytes."""
MAX_BACKLOG_BYTES = 1 << 20
"""Bytes waiting for one client at most (besides ``client_queue`` batches)."""
HEADER_TIMEOUT_S = 10.0
BATCH_S = 0.1
"""Messages arriving within this are sent to the pages together (latency <= this)."""
IDLE_POLL_S = 1.0
"""With no messages, the pump wakes this often (broker reconnects, stop)."""
RETRY_MS = 1000
STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/view.js": ("view.js", "text/javascript; charset=utf-8"),
    "/view.css": ("view.css", "text/css; charset=utf-8"),
}
IMAGE_TYPES = {
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".svg": "image/svg+xml",
    ".webp": "image/webp",
}


_WAKE = ("", b"", 0.0)  # put into the inbox by stop(): not a message


def static_files() -> dict[str, bytes]:
    """The page's files, read from the package data (``haskond/view/static``)."""
    root = resources.files("haskond.view") / "static"
    return {name: (root / name).read_bytes() for name, _ in set(STATIC.values())}


class _Client:
    """One event stream: its socket (non-blocking once registered) and the bytes it has not
    taken yet. Only called under the hub's lock."""

    __slots__ = ("backlog", "batches", "done", "dropped", "sock")

    def __init__(self, sock: socket.socket | None) -> None:
        self.sock = sock
        self.backlog = bytearray()
        self.batches: collections.deque[int] = collections.deque()  # end offsets in backlog
        self.done = threading.Event()
        self.dropped = False

    def feed(self, data: bytes, max_batches: int) -> bool:
        """Queue ``data`` and send what the socket takes now; False when the client must go
        (too far behind, or its socket failed)."""
        if data:
            self.backlog += data
            self.batches.append(len(self.backlog))
        if self.behind(max_batches):
            return False
        if not self.backlog or self.sock is None:
            return True
        try:
            # a TLS retry after SSLWantWriteError passes the same bytes again (with more
            # appended): OpenSSL allows that with the moving-buffer mode CPython sets
            n = self.sock.send(self.backlog)
        except (BlockingIOError, ssl.SSLWantWriteError, ssl.SSLWantReadError):
            return True
        except (OSError, ValueError):
            return False
        del self.backlog[:n]
        while self.batches and self.batches[0] <= n:
            self.batches.popleft()
        for i in range(len(self.batches)):
            self.batches[i] -= n
        return True

    def behind(self, max_batches: int) -> bool:
        """Whether the client is too far behind to keep."""
        return len(self.batches) > max_batches or len(self.backlog) > MAX_BACKLOG_BYTES

    def close(self) -> None:
        self.done.set()


@dataclass(slots=True)
class HubStats:
    """Server-side counters (besides :meth:`ViewState.stats`)."""

    clients_total: int = 0
    clients_dropped: int = 0  # too slow: their queue overflowed
    inbox_dropped: int = 0  # MQTT messages lost to a full inbox
    initialposes_sent: int = 0
    initialposes_refused: int = 0
    events: int = 0


class Hub:
    """The view state, the connected clients and the fan-out (thread-safe)."""

    def __init__(self, state: ViewState, client_queue: int = CLIENT_QUEUE) -> None:
        self.state = state
        self.client_queue = client_queue
        self.stats = HubStats()
        self.lock = threading.Lock()
        self._clients: list[_Client] = []
        self.extra: Callable[[], dict[str, Any]] = dict

    def connect(self, sock: socket.socket | None) -> _Client:
        """Register a new event stream on ``sock`` (non-blocking from now on) and send it the
        snapshot first, atomically: no event is missed or sent twice between the two.
        ``sock`` None: a client that only collects (tests)."""
        c = _Client(sock)
        with self.lock:
            snap = self.state.snapshot()
            snap[1]["stats"] = self._stats_locked()
            first = f"retry: {RETRY_MS}\n\n".encode() + encode_event(snap)
            self._clients.append(c)
            self.stats.clients_total += 1
            if sock is not None:
                sock.setblocking(False)
            if not c.feed(first, self.client_queue):
                self._drop_locked(c, "its socket failed")
        return c

    def disconnect(self, c: _Client) -> None:
        with self.lock, contextlib.suppress(ValueError):
            self._clients.remove(c)

    def _drop_locked(self, c: _Client, why: str) -> None:
        with contextlib.suppress(ValueError):
            self._clients.remove(c)
        c.close()
        if why == "too slow":
            c.dropped = True
            self.stats.clients_dropped += 1
            log.warning("view: a client too slow to keep up was dropped")

    @property
    def n_clients(self) -> int:
        with self.lock:
            return len(self._clients)

    def _broadcast_locked(self, events: list[PageEvent]) -> None:
        if not events:
            return
        data = b"".join(encode_event(e) for e in events)
        self.stats.events += len(events)
        for c in list(self._clients):
            if not c.feed(data, self.client_queue):
                self._drop_locked(c, "too slow" if c.behind(self.client_queue) else "gone")

    def _stats_locked(self) -> dict[str, Any]:
        s = self.state.stats()
        s.update(
            clients=len(self._clients),
            clients_total=self.stats.clients_total,
            clients_dropped=self.stats.clients_dropped,
            inbox_dropped=self.stats.inbox_dropped,
            initialposes_sent=self.stats.initialposes_sent,
            initialposes_refused=self.stats.initialposes_refused,
        )
        s.update(self.extra())
        return s

    def stats_dict(self) -> dict[str, Any]:
        with self.lock:
            return self._stats_locked()

    def ingest(self, messages: list[tuple[str, bytes, float]]) -> bool:
        """MQTT messages ``(topic, payload, receive time)``, sent on as one write per
        client; returns whether the counters changed without a page event being sent (a
        malformed message: the caller sends ``stats`` soon)."""
        with self.lock:
            shown: list[PageEvent] = []
            quiet = False
            for topic, payload, now_s in messages:
                for e in self.state.ingest(topic, payload, now_s):
                    if e[0] == "stats":
                        quiet = True
                    else:
                        shown.append(e)
            self._broadcast_locked(shown)
            return quiet

    def add_pose(self, robot: str, fix: PoseFix, now_s: float) -> None:
        """A pose that does not come over MQTT (``haskond replay --view``)."""
        with self.lock:
            self._broadcast_locked(self.state.add_pose(robot, fix, now_s))

    def add_particles(self, robot: str, xs: list[float], ys: list[float]) -> None:
        """A particle cloud that does not come over MQTT (``haskond replay --view``)."""
        with self.lock:
            self._broadcast_locked(self.state.add_particles(robot, xs, ys))

    def send_stats(self) -> None:
        with self.lock:
            self._broadcast_locked([("stats", self._stats_locked())])

    def close_all(self) -> None:
        with self.lock:
            for c in self._clients:
                c.close()
            self._clients.clear()


@dataclass(slots=True)
class ViewSettings:
    """How the server listens and what it shows."""

    host: str = "127.0.0.1"
    port: int = 8080
    password: str | None = None  # HTTP Basic, any user name; None: no authentication
    tls_cert: str = ""
    tls_key: str = ""
    allow_initialpose: bool = False
    map_layer: dict[str, Any] = field(default_factory=dict)
    floorplan_file: str = ""  # the image /floorplan serves
    client_queue: int = CLIENT_QUEUE


class ViewServer:
    """``haskond view``: start, then :meth:`serve` (blocks) or use from a test in a thread.

    ``link``: an :class:`haskond.mqtt.MqttLink` whose ``on_message`` is :meth:`on_mqtt`
    (None for a replay fed through :meth:`Hub.add_pose`).
    """

    def __init__(self, settings: ViewSettings, state: ViewState, link: Any = None) -> None:
        self.settings = settings
        self.hub = Hub(state, settings.client_queue)
        self.link = link
        self.hub.extra = self._extra
        self._inbox: queue.Queue[tuple[str, bytes, float]] = queue.Queue(INBOX)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._files = static_files()
        self._map_json = json.dumps(settings.map_layer, separators=(",", ":")).encode()
        self._floorplan = b""
        if settings.floorplan_file:
            self._floorplan = Path(settings.floorplan_file).read_bytes()
        handler = type("ViewHandler", (_Handler,), {"view": self})
        self.httpd = ThreadingHTTPServer((settings.host, settings.port), handler)
        self.httpd.daemon_threads = True
        if settings.tls_cert:
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            ctx.load_cert_chain(settings.tls_cert, settings.tls_key or None)
            # the handshake runs in the connection's thread, not in the accepting one
            self.httpd.socket = ctx.wrap_socket(
                self.httpd.socket, server_side=True, do_handshake_on_connect=False
            )

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        scheme = "https" if self.settings.tls_cert else "http"
        shown = f"[{host}]" if ":" in str(host) else host
        return f"{scheme}://{shown}:{port}/"

    def _extra(self) -> dict[str, Any]:
        mqtt = None if self.link is None else bool(self.link.connected)
        return {"mqtt_connected": mqtt, "allow_initialpose": self.settings.allow_initialpose}

    # -- MQTT (paho's thread: enqueue only) --------------------------------------------------

    def on_mqtt(self, topic: str, payload: bytes) -> None:
        try:
            self._inbox.put_nowait((topic, payload, time.monotonic()))
        except queue.Full:
            self.hub.stats.inbox_dropped += 1

    def _pump(self) -> None:
        next_tick = time.monotonic() + TICK_S
        dirty = False
        was_connected: bool | None = None
        while not self._stop.is_set():
            if self.link is not None:
                self.link.service()
                if self.link.connected != was_connected:
                    was_connected = self.link.connected
                    dirty = True
            now = time.monotonic()
            try:
                first = self._inbox.get(timeout=max(0.0, min(IDLE_POLL_S, next_tick - now)))
            except queue.Empty:
                pass
            else:
                if first is _WAKE:
                    continue
                # what arrives within BATCH_S goes out together: one wake-up and one write
                # per client instead of one per message (CPU), at most BATCH_S later
                self._stop.wait(BATCH_S)
                batch = [first]
                with contextlib.suppress(queue.Empty):
                    while len(batch) < INBOX:
                        batch.append(self._inbox.get_nowait())
                dirty |= self.hub.ingest(batch)
            now = time.monotonic()
            if now >= next_tick or (dirty and now >= next_tick - TICK_S + 0.25):
                self.hub.send_stats()
                dirty = False
                next_tick = now + TICK_S

    # -- life cycle ----------------------------------------------------------------------------

    def start(self) -> ViewServer:
        """Serve and pump in background threads (returns at once)."""
        for target, name in ((self.httpd.serve_forever, "view-http"), (self._pump, "view-pump")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if self.link is not None:
            self.link.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(queue.Full):
            self._inbox.put_nowait(_WAKE)  # the pump may be waiting for a message
        self.hub.close_all()
        self.httpd.shutdown()
        self.httpd.server_close()
        if self.link is not None:
            self.link.stop()
        for t in self._threads:
            t.join(5.0)

    def publish_initialpose(self, body: bytes) -> tuple[int, str]:
        """The page's initial pose -> ``rfkon/<robot>/initialpose`` (QoS 1)."""
        if not self.settings.allow_initialpose or self.link is None:
            self.hub.stats.initialposes_refused += 1
            return 403, "this view was started without --allow-initialpose"
        with self.hub.lock:
            known = frozenset(self.hub.state.robots)
        try:
            req = parse_initialpose_request(body, known)
        except ValueError as err:
            self.hub.stats.initialposes_refused += 1
            return 400, str(err)
        from haskond.mqtt import Topics

        payload = json.dumps(req.payload, separators=(",", ":"))
        if not self.link.publish(Topics.of(req.robot).initialpose, payload, qos=1):
            self.hub.stats.initialposes_refused += 1
            return 503, "not connected to the MQTT broker"
        self.hub.stats.initialposes_sent += 1
        log.warning("view: initial pose for %s published: %s", req.robot, payload)
        return 200, "published"


class _Handler(BaseHTTPRequestHandler):
    view: ViewServer
    server_version = "haskond-view"
    protocol_version = "HTTP/1.1"
    timeout = 60.0  # a request must arrive within this; the event stream sets its own

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("view http %s: " + format, self.address_string(), *args)

    def _authorised(self) -> bool:
        password = self.view.settings.password
        if password is None:
            return True
        header = self.headers.get("Authorization", "")
        if header.startswith("Basic "):
            try:
                _, _, given = base64.b64decode(header[6:]).decode("utf-8").partition(":")
            except (ValueError, UnicodeDecodeError):
                given = ""
            if hmac.compare_digest(given.encode(), password.encode()):
                return True
        self.send_response(HTTPStatus.UNAUTHORIZED)
        self.send_header("WWW-Authenticate", 'Basic realm="haskond view"')
        self.send_header("Content-Length", "0")
        self.end_headers()
        return False

    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._authorised():
            return
        path = self.path.split("?", 1)[0]
        v = self.view
        if path in STATIC:
            name, ctype = STATIC[path]
            self._send(200, v._files[name], ctype)
        elif path == "/map.json":
            self._send(200, v._map_json, "application/json")
        elif path == "/stats.json":
            self._send(200, json.dumps(v.hub.stats_dict()).encode(), "application/json")
        elif path == "/floorplan" and v._floorplan:
            ext = Path(v.settings.floorplan_file).suffix.lower()
            self._send(200, v._floorplan, IMAGE_TYPES.get(ext, "application/octet-stream"), True)
        elif path == "/events":
            self._events()
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")

    def do_POST(self) -> None:
        if not self._authorised():
            return
        if self.path != "/initialpose":
            self._send(404, b"not found\n", "text/plain; charset=utf-8")
            return
        # a page of another origin cannot send this header without a CORS preflight
        if self.headers.get("X-Rfkon-View") != "1":
            self._send(403, b"missing X-Rfkon-View header\n", "text/plain; charset=utf-8")
            return
        try:
            n = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            n = -1
        if not 0 < n <= MAX_PAYLOAD_BYTES:
            self._send(400, b"bad Content-Length\n", "text/plain; charset=utf-8")
            return
        status, text = self.view.publish_initialpose(self.rfile.read(n))
        self._send(status, (text + "\n").encode(), "text/plain; charset=utf-8")

    def _events(self) -> None:
        hub = self.view.hub
        with contextlib.suppress(OSError):
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        self.connection.settimeout(HEADER_TIMEOUT_S)  # non-blocking once registered
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")
        self.end_headers()
        client = hub.connect(self.connection)
        try:
            client.done.wait()  # the pump writes this stream; this thread waits for its end
        finally:
            hub.disconnect(client)
            self.close_connection = True
