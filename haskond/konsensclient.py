"""The KONSENS sending client: a thread that sends an outbox's lines and handles the acks.

[IO] one implementation for SensDug's agent and haskond's contributions. The sender
thread connects to KONSENS (TCP, optionally TLS), sends up to ``window`` of the oldest
queued lines of an :class:`~haskond.outbox.Outbox`, reads one ack per line and removes a
line only on its ``ok`` ack (or a do-not-resend error, logged and counted). ``busy`` /
``db_unavailable`` and any connection failure wait a capped exponential backoff with
jitter (:class:`Backoff`, seeded RNG injectable) and send the same lines again; KONSENS
stores a resent ``msg_id`` once. A KONSENS that does not answer within ``ack_timeout_s``
is a lost connection (resent later). The producer never waits on this thread: it puts
into the outbox and calls :meth:`KonsensSender.wake`.
"""

from __future__ import annotations

import logging
import random
import socket
import ssl
import threading
from dataclasses import dataclass

from haskond.konsenswire import DO_NOT_RESEND, ProtocolError, decode_ack
from haskond.outbox import Outbox, OutboxError

__all__ = ["Backoff", "KonsensSender", "SenderSettings", "SenderStats", "client_ssl"]

log = logging.getLogger(__name__)

MAX_ACK_BYTES = 4096


class Backoff:
    """Capped exponential backoff with "equal jitter": the n-th delay (n from 0) is drawn
    uniformly from [d/2, d] with d = min(max_s, base_s * 2**n). ``rng`` is injected
    (seeded in tests); :meth:`reset` after a success."""

    def __init__(self, base_s: float, max_s: float, rng: random.Random) -> None:
        self.base_s = base_s
        self.max_s = max_s
        self._rng = rng
        self.attempt = 0

    def next_s(self) -> float:
        """The next delay in seconds."""
        d = min(self.max_s, self.base_s * 2.0 ** min(self.attempt, 60))
        self.attempt += 1
        return d / 2 + self._rng.random() * d / 2

    def reset(self) -> None:
        """Back to the first delay."""
        self.attempt = 0


@dataclass(slots=True)
class SenderStats:
    """Counters of a :class:`KonsensSender` (SensDug's ``AgentStats`` extends them)."""

    sent: int = 0  # lines written to KONSENS (resends included)
    acked: int = 0  # ok acks
    rejected: int = 0  # do-not-resend errors: removed, logged
    retry_later: int = 0  # busy / db_unavailable acks
    connects: int = 0
    connect_failures: int = 0
    disconnects: int = 0  # sessions that ended with an error (a missing ack included)
    outbox_errors: int = 0  # outbox read/write failures (other than a full disk)


@dataclass(frozen=True, slots=True)
class SenderSettings:
    """Where and how to send: ``host``/``port``, TLS (``ssl_context`` None: plain TCP;
    ``server_name`` for the certificate check, default ``host``), ``window`` lines in
    flight, timeouts and backoff in seconds."""

    host: str
    port: int
    ssl_context: ssl.SSLContext | None = None
    server_name: str = ""
    window: int = 32
    connect_timeout_s: float = 5.0
    ack_timeout_s: float = 10.0
    backoff_s: float = 0.5
    backoff_max_s: float = 60.0


def client_ssl(ca_file: str | None) -> ssl.SSLContext:
    """A TLS client context (TLS 1.2 or later) trusting ``ca_file`` (None: the system's)."""
    ctx = ssl.create_default_context(cafile=ca_file or None)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    return ctx


class KonsensSender:
    """Sends ``outbox`` to KONSENS per ``settings`` until ``stop_event`` is set.

    ``stats`` receives the counters (a :class:`SenderStats` or a subclass); ``rng`` drives
    the backoff jitter; ``name`` names the thread.
    """

    def __init__(
        self,
        outbox: Outbox,
        settings: SenderSettings,
        *,
        stats: SenderStats,
        stop_event: threading.Event,
        rng: random.Random | None = None,
        name: str = "konsens-send",
    ) -> None:
        self.outbox = outbox
        self.settings = settings
        self.stats = stats
        self.stop_event = stop_event
        self._rng = rng or random.Random()
        self._name = name
        self._queued = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = False

    def wake(self) -> None:
        """A line was queued (or a stop is wanted): look at the outbox now."""
        self._queued.set()

    def start(self) -> None:
        """Start the sender thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._send_loop, name=self._name, daemon=True)
            self._thread.start()

    @property
    def alive(self) -> bool:
        """True while the sender thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def is_thread(self, thread: threading.Thread) -> bool:
        """True when ``thread`` is the sender's."""
        return self._thread is thread

    def join(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the thread (after ``stop_event``); True if it ended.
        A sender still waiting for acks is abandoned (a daemon thread): its lines stay in
        the outbox and are resent by the next run."""
        self._queued.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            return not self._thread.is_alive()
        return True

    def _send_loop(self) -> None:
        try:
            self._send_until_stopped()
        finally:
            self.connected = False
            self.outbox.close()  # this thread's SQLite connection

    def _send_until_stopped(self) -> None:
        st = self.settings
        backoff = Backoff(st.backoff_s, st.backoff_max_s, self._rng)
        while not self.stop_event.is_set():
            if not len(self.outbox):
                self._queued.wait(1.0)
                self._queued.clear()
                continue
            try:
                sock = self._connect()
            except OSError as err:
                self.stats.connect_failures += 1
                delay = backoff.next_s()
                log.log(
                    logging.WARNING if backoff.attempt == 1 else logging.DEBUG,
                    "cannot reach KONSENS at %s:%d (%s); retrying in %.2f s",
                    st.host,
                    st.port,
                    err,
                    delay,
                )
                self.stop_event.wait(delay)
                continue
            self.stats.connects += 1
            self.connected = True
            try:
                self._session(sock, backoff)
            except OutboxError as err:  # before OSError: it is one
                self.stats.outbox_errors += 1
                delay = backoff.next_s()
                log.error("outbox failed (%s); retrying in %.2f s", err, delay)
                self.stop_event.wait(delay)
            except (OSError, ProtocolError) as err:
                self.stats.disconnects += 1
                delay = backoff.next_s()
                log.warning("KONSENS connection lost (%s); reconnecting in %.2f s", err, delay)
                self.stop_event.wait(delay)
            finally:
                self.connected = False
                sock.close()

    def _connect(self) -> socket.socket:
        st = self.settings
        sock = socket.create_connection((st.host, st.port), st.connect_timeout_s)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if st.ssl_context is not None:
                sock = st.ssl_context.wrap_socket(sock, server_hostname=st.server_name or st.host)
            sock.settimeout(st.ack_timeout_s)
        except BaseException:
            sock.close()
            raise
        log.info(
            "connected to KONSENS at %s:%d%s",
            st.host,
            st.port,
            " (TLS)" if st.ssl_context else "",
        )
        return sock

    def _session(self, sock: socket.socket, backoff: Backoff) -> None:
        rfile = sock.makefile("rb")
        try:
            while not self.stop_event.is_set():
                entries = self.outbox.peek(self.settings.window)
                if not entries:
                    self._queued.wait(1.0)
                    self._queued.clear()
                    continue
                sock.sendall(b"".join(e.line for e in entries))
                self.stats.sent += len(entries)
                done: list[str] = []
                later = False
                try:
                    for e in entries:
                        raw = rfile.readline(MAX_ACK_BYTES)
                        if not raw.endswith(b"\n"):
                            raise ConnectionError("KONSENS closed the connection")
                        ack = decode_ack(raw)
                        if ack.ack is not None and ack.ack != e.msg_id:
                            raise ProtocolError(
                                "invalid", f"ack for {ack.ack!r}, expected {e.msg_id!r}"
                            )
                        if ack.ok:
                            self.stats.acked += 1
                            done.append(e.msg_id)
                        elif ack.error in DO_NOT_RESEND:
                            self.stats.rejected += 1
                            log.error(
                                "KONSENS refused %s (%s: %s); dropped",
                                e.msg_id,
                                ack.error,
                                ack.detail,
                            )
                            done.append(e.msg_id)
                        else:
                            self.stats.retry_later += 1
                            later = True
                            log.debug("KONSENS: %s for %s (%s)", ack.error, e.msg_id, ack.detail)
                finally:
                    self.outbox.remove(done)
                if later:
                    delay = backoff.next_s()
                    log.info("KONSENS asks to resend later; waiting %.2f s", delay)
                    self.stop_event.wait(delay)
                else:
                    backoff.reset()
        finally:
            rfile.close()
