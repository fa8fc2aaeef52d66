"""KONSENS: the asyncio TCP collector that stores node messages in MongoDB.

[IO] shell around :mod:`sensdug.protocol` (pure) and :mod:`sensdug.store` (pymongo in
worker threads). docs/konsens-protocol.md describes the behaviour; in short:

* every line is answered, in order, on its connection; a bad line gets an error ack and
  the connection stays usable; a blank line is ignored (keep-alive);
* an ``ok`` ack is sent only after MongoDB acknowledged the batch holding the message;
  a duplicate ``msg_id`` is ``ok`` and stored once;
* MongoDB down: the batch in flight and every message until a probe succeeds get
  ``db_unavailable``; probes every ``db_retry_s``; recovery needs no restart;
* bounded memory: at most ``max_pending`` messages wait for MongoDB (beyond: ``busy``),
  at most ``max_inflight_per_connection`` unanswered lines per connection (then the
  server stops reading that socket: TCP back-pressure), lines at most ``max_line_bytes``,
  at most ``max_connections`` connections (beyond: one ``busy`` ack, then closed);
* cut off: a connection with ``flood_errors`` protocol errors among its last
  ``flood_window`` replies, a line not finished within ``line_timeout_s`` (slowloris), a
  connection silent for ``idle_timeout_s`` or not reading its acks for as long.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hmac
import logging
import socket
import ssl
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from sensdug.config import KonsensConfig, parse_host_port
from sensdug.protocol import (
    OVERLONG,
    Ack,
    LineSplitter,
    NodeMessage,
    ProtocolError,
    decode_line,
    encode_ack,
)
from sensdug.store import Store, StoreUnavailable, to_document

__all__ = ["Konsens", "KonsensInThread", "KonsensStats", "server_ssl_context"]

log = logging.getLogger(__name__)

READ_CHUNK = 65536


@dataclass(slots=True)
class KonsensStats:
    """Counters of a :class:`Konsens` (logged at exit; read by tests and benchmarks)."""

    connections: int = 0  # accepted
    active: int = 0  # open now
    refused_limit: int = 0  # closed at once: connection limit
    lines: int = 0  # non-blank lines read
    stored: int = 0  # documents inserted
    duplicates: int = 0  # acknowledged ok, already stored
    batches: int = 0  # insert_many calls that returned
    errors: dict[str, int] = field(default_factory=dict)  # error acks by code
    cut_flood: int = 0
    cut_slow: int = 0
    cut_idle: int = 0
    db_outages: int = 0  # transitions MongoDB up -> down

    def count_error(self, code: str) -> None:
        """One more error ack with ``code``."""
        self.errors[code] = self.errors.get(code, 0) + 1


def server_ssl_context(cert: str, key: str) -> ssl.SSLContext:
    """A TLS server context (TLS 1.2+) with the PEM chain ``cert`` and key ``key``."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(cert, key)
    return ctx


@dataclass(slots=True)
class _Job:
    doc: dict[str, Any]
    tech: str
    future: asyncio.Future[Ack]


class _Batcher:
    """Pending documents -> ``insert_many`` batches in worker threads -> acks."""

    def __init__(self, store: Store, cfg: KonsensConfig, stats: KonsensStats) -> None:
        self._store = store
        self._cfg = cfg
        self._stats = stats
        self._pending: collections.deque[_Job] = collections.deque()
        self._wake = asyncio.Event()
        self._db_up = asyncio.Event()
        self._pool = ThreadPoolExecutor(cfg.writers + 1, thread_name_prefix="konsens-db")
        self._tasks: list[asyncio.Task[None]] = []

    @property
    def db_up(self) -> bool:
        return self._db_up.is_set()

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._writer()) for _ in range(self._cfg.writers)]
        self._tasks.append(loop.create_task(self._prober()))

    def submit(self, m: NodeMessage, received_t: float) -> asyncio.Future[Ack]:
        fut: asyncio.Future[Ack] = asyncio.get_running_loop().create_future()
        if not self._db_up.is_set():
            fut.set_result(Ack(m.msg_id, False, "db_unavailable", "MongoDB is unreachable"))
        elif len(self._pending) >= self._cfg.max_pending:
            fut.set_result(Ack(m.msg_id, False, "busy", "too many messages pending"))
        else:
            self._pending.append(_Job(to_document(m, received_t), m.tech, fut))
            self._wake.set()
        return fut

    async def _writer(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self._pending:
                self._wake.clear()
                await self._wake.wait()
                continue
            batch = [
                self._pending.popleft() for _ in range(min(len(self._pending), self._cfg.batch_max))
            ]
            if not self._db_up.is_set():
                self._fail(batch, "db_unavailable", "MongoDB is unreachable")
                continue
            by_tech: dict[str, list[_Job]] = {}
            for job in batch:
                by_tech.setdefault(job.tech, []).append(job)
            for tech, jobs in by_tech.items():
                try:
                    res = await loop.run_in_executor(
                        self._pool, self._store.insert, tech, [j.doc for j in jobs]
                    )
                except StoreUnavailable as err:
                    self._down(str(err))
                    self._fail(jobs, "db_unavailable", "MongoDB write failed; resend later")
                    continue
                except Exception:  # a bug must not stop the writer and strand the acks
                    log.exception("insert of %d documents failed unexpectedly", len(jobs))
                    self._fail(jobs, "db_unavailable", "write failed; resend later")
                    continue
                self._stats.batches += 1
                self._stats.stored += res.inserted
                self._stats.duplicates += res.duplicates
                failed = set(res.failed)
                for i, job in enumerate(jobs):
                    if job.future.done():
                        continue
                    if i in failed:
                        self._stats.count_error("db_unavailable")
                        job.future.set_result(
                            Ack(
                                job.doc["_id"],
                                False,
                                "db_unavailable",
                                "MongoDB refused the document",
                            )
                        )
                    else:
                        job.future.set_result(Ack(job.doc["_id"], True))

    def _fail(self, jobs: list[_Job], code: str, detail: str) -> None:
        for job in jobs:
            if not job.future.done():
                self._stats.count_error(code)
                job.future.set_result(Ack(job.doc["_id"], False, code, detail))

    def _down(self, why: str) -> None:
        if self._db_up.is_set():
            self._stats.db_outages += 1
            log.error("MongoDB unavailable (%s); answering db_unavailable until it is back", why)
        self._db_up.clear()
        self._wake.set()

    async def _prober(self) -> None:
        loop = asyncio.get_running_loop()
        first = True
        while True:
            if self._db_up.is_set():
                await asyncio.sleep(self._cfg.db_retry_s)
                continue
            try:
                await loop.run_in_executor(self._pool, self._store.ensure_indexes)
            except Exception as err:  # StoreUnavailable, or anything: keep probing
                if first:
                    log.error(
                        "MongoDB unavailable at start (%s); retrying every %g s",
                        err,
                        self._cfg.db_retry_s,
                    )
                first = False
                await asyncio.sleep(self._cfg.db_retry_s)
                continue
            if not first:
                log.info("MongoDB is back at %s", self._store.db_name)
            first = False
            self._db_up.set()

    async def wait_db(self, timeout_s: float) -> bool:
        """Wait until MongoDB is up; False on timeout."""
        try:
            await asyncio.wait_for(self._db_up.wait(), timeout_s)
        except TimeoutError:
            return False
        return True

    async def close(self) -> None:
        self._fail(list(self._pending), "busy", "server shutting down")
        self._pending.clear()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._pool.shutdown(wait=True, cancel_futures=True)


class Konsens:
    """The collector: :meth:`start` binds ``cfg.listen`` (port 0: any free port, see
    :attr:`port`), :meth:`close` stops. ``store`` defaults to a :class:`Store` on
    ``cfg.mongo`` / ``cfg.db``; ``clock`` gives Unix seconds (received_t, future check)."""

    def __init__(
        self,
        cfg: KonsensConfig,
        *,
        store: Store | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = cfg
        self.stats = KonsensStats()
        self._store = store or Store(cfg.mongo, cfg.db, timeout_s=cfg.db_timeout_s)
        self._clock = clock
        self._server: asyncio.Server | None = None
        self._batcher: _Batcher | None = None
        self._conns: set[asyncio.Task[Any]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._ssl: ssl.SSLContext | None = None
        self.port = 0

    async def start(self) -> None:
        """Bind and begin serving; MongoDB may still be down (probed in the background)."""
        host, port = parse_host_port(self.cfg.listen, "konsens.listen", any_port=True)
        ctx = None
        if self.cfg.tls_cert and self.cfg.tls_key:
            ctx = server_ssl_context(self.cfg.tls_cert, self.cfg.tls_key)
        self._ssl = ctx
        self._batcher = _Batcher(self._store, self.cfg, self.stats)
        self._batcher.start()
        self._server = await asyncio.start_server(
            self._on_connect,
            host,
            port,
            ssl=ctx,
            ssl_handshake_timeout=self.cfg.line_timeout_s if ctx else None,
            limit=READ_CHUNK,
            reuse_address=True,
            backlog=512,
        )
        self.port = int(self._server.sockets[0].getsockname()[1])
        log.info(
            "KONSENS listening on %s:%d (%s, auth %s), MongoDB %s db %s",
            host,
            self.port,
            "TLS" if ctx else "plain TCP",
            "on" if self.cfg.tokens else "off",
            _redact(self.cfg.mongo),
            self.cfg.db,
        )

    async def wait_db(self, timeout_s: float) -> bool:
        """Wait until MongoDB answered (indexes made); False on timeout."""
        assert self._batcher is not None
        return await self._batcher.wait_db(timeout_s)

    async def close(self) -> None:
        """Stop accepting, close connections, fail what is pending, close the store."""
        if self._server is not None:
            self._server.close()
        for t in list(self._conns):
            t.cancel()
        for t in list(self._conns):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
        if self._batcher is not None:
            await self._batcher.close()
        for w in list(self._writers):
            w.transport.abort()
        for _ in range(5):  # let cancelled connections' transports finish closing
            await asyncio.sleep(0.01)
        self._store.close()
        log.info("KONSENS stopped: %s", self.stats)

    # ------------------------------------------------------------------ connections

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._writers.add(writer)
        try:
            await self._connection(task, reader, writer)
        finally:
            self._writers.discard(writer)

    async def _connection(
        self, task: asyncio.Task[Any], reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        peer = writer.get_extra_info("peername")
        if self.stats.active >= self.cfg.max_connections:
            self.stats.refused_limit += 1
            log.warning(
                "connection from %s refused: limit of %d reached", peer, self.cfg.max_connections
            )
            with contextlib.suppress(Exception):
                writer.write(encode_ack(Ack(None, False, "busy", "connection limit reached")))
                await asyncio.wait_for(writer.drain(), 1.0)
            await _close(writer)
            return
        sock = writer.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        self.stats.connections += 1
        self.stats.active += 1
        self._conns.add(task)
        try:
            await self._serve(reader, writer, peer)
        except (ConnectionError, ssl.SSLError, OSError) as err:
            log.debug("connection %s ended: %s", peer, err)
        except asyncio.CancelledError:
            pass  # close() ends every connection; asyncio's callback must not see this
        finally:
            self.stats.active -= 1
            self._conns.discard(task)
            await _close(writer)

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: object
    ) -> None:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        splitter = LineSplitter(cfg.max_line_bytes)
        replies: asyncio.Queue[asyncio.Future[Ack] | Ack | None] = asyncio.Queue(
            cfg.max_inflight_per_connection
        )
        recent: collections.deque[bool] = collections.deque(maxlen=cfg.flood_window)
        n_errors = 0
        replier = loop.create_task(self._reply(replies, writer))
        line_started: float | None = None
        try:
            while not replier.done():
                now = loop.time()
                if splitter.mid_line:
                    if line_started is None:
                        line_started = now
                    timeout = line_started + cfg.line_timeout_s - now
                else:
                    line_started = None
                    timeout = cfg.idle_timeout_s
                try:
                    chunk = await asyncio.wait_for(reader.read(READ_CHUNK), max(timeout, 0.0))
                except TimeoutError:
                    if splitter.mid_line:
                        self.stats.cut_slow += 1
                        log.warning(
                            "cut off %s: line not finished within %g s", peer, cfg.line_timeout_s
                        )
                    else:
                        self.stats.cut_idle += 1
                        log.info("closing %s: idle for %g s", peer, cfg.idle_timeout_s)
                    return
                if not chunk:
                    await replies.put(None)  # EOF: answer what was read, then close
                    await replier
                    return
                lines = splitter.feed(chunk)
                if lines:  # a line ended: the clock of the one now pending starts now
                    line_started = loop.time() if splitter.mid_line else None
                for line in lines:
                    item, error = self._answer(line)
                    if item is None:
                        continue
                    if error:
                        n_errors += 1
                    if len(recent) == recent.maxlen and recent[0]:
                        n_errors -= 1
                    recent.append(error)
                    await replies.put(item)
                    if n_errors >= cfg.flood_errors:
                        self.stats.cut_flood += 1
                        log.warning(
                            "cut off %s: %d errors in its last %d lines",
                            peer,
                            n_errors,
                            len(recent),
                        )
                        await replies.put(None)
                        await replier
                        return
        finally:
            if not replier.done():
                replier.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await replier  # also retrieves a write error that ended it

    def _answer(self, line: bytes | object) -> tuple[asyncio.Future[Ack] | Ack | None, bool]:
        """The reply item for one line and whether it is a protocol error."""
        if line is OVERLONG:
            ack = Ack(None, False, "too_large", f"line over {self.cfg.max_line_bytes} bytes")
            self.stats.count_error("too_large")
            return ack, True
        assert isinstance(line, bytes)
        if not line.strip():
            return None, False
        self.stats.lines += 1
        now = self._clock()
        try:
            m = decode_line(
                line,
                now_s=now,
                max_future_s=self.cfg.max_future_s,
                max_line_bytes=self.cfg.max_line_bytes,
            )
        except ProtocolError as err:
            self.stats.count_error(err.code)
            log.debug("bad line: %s", err)
            return Ack(err.msg_id, False, err.code, err.detail), True
        if self.cfg.tokens and not self._authorized(m):
            self.stats.count_error("unauthorized")
            return Ack(
                m.msg_id, False, "unauthorized", f"bad or missing token for node {m.node}"
            ), True
        assert self._batcher is not None
        fut = self._batcher.submit(m, now)
        if fut.done() and not fut.result().ok:
            self.stats.count_error(fut.result().error or "")
        return fut, False

    def _authorized(self, m: NodeMessage) -> bool:
        expected = self.cfg.tokens.get(m.node)
        if expected is None or m.token is None:
            return False
        return hmac.compare_digest(expected.encode(), m.token.encode())

    async def _reply(
        self, replies: asyncio.Queue[asyncio.Future[Ack] | Ack | None], writer: asyncio.StreamWriter
    ) -> None:
        while True:
            item = await replies.get()
            if item is None:
                return
            ack = item if isinstance(item, Ack) else await item
            writer.write(encode_ack(ack))
            if replies.empty() or writer.transport.get_write_buffer_size() > 1 << 18:
                try:
                    await asyncio.wait_for(writer.drain(), self.cfg.idle_timeout_s)
                except TimeoutError:
                    self.stats.cut_idle += 1
                    log.warning("cut off a client that does not read its acks")
                    return


async def _close(writer: asyncio.StreamWriter) -> None:
    try:
        writer.close()
        await asyncio.wait_for(writer.wait_closed(), 2.0)
    except Exception:  # a TLS peer that never answers close_notify, a reset
        writer.transport.abort()


def _redact(uri: str) -> str:
    """``uri`` without a password."""
    scheme, sep, rest = uri.partition("://")
    creds, at, host = rest.rpartition("@")
    if not at:
        return uri
    user = creds.split(":", 1)[0]
    return f"{scheme}{sep}{user}:***@{host}"


class KonsensInThread:
    """A :class:`Konsens` on its own event loop in a thread (tests and benchmarks).

    ``start()`` returns once it listens (``.port``); ``stop()`` closes it.
    """

    def __init__(self, cfg: KonsensConfig, **kwargs: Any) -> None:
        self.cfg = cfg
        self._kwargs = kwargs
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="konsens", daemon=True)
        self.server: Konsens | None = None

    @property
    def port(self) -> int:
        assert self.server is not None
        return self.server.port

    @property
    def stats(self) -> KonsensStats:
        assert self.server is not None
        return self.server.stats

    def start(self, wait_db_s: float | None = 30.0) -> KonsensInThread:
        """Start; with ``wait_db_s`` also wait that long for MongoDB (False: raise)."""
        self._thread.start()

        async def _start() -> bool:
            self.server = Konsens(self.cfg, **self._kwargs)
            await self.server.start()
            return True if wait_db_s is None else await self.server.wait_db(wait_db_s)

        if not asyncio.run_coroutine_threadsafe(_start(), self._loop).result():
            self.stop()
            raise RuntimeError("KONSENS: MongoDB did not come up")
        return self

    def stop(self) -> None:
        """Close the server and end the thread."""
        if self.server is not None and self._loop.is_running():
            asyncio.run_coroutine_threadsafe(self.server.close(), self._loop).result(30)
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)
        if not self._loop.is_running():
            self._loop.close()

    def __enter__(self) -> KonsensInThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
