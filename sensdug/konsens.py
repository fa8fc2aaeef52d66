"""KONSENS: the asyncio TCP collector that stores node messages in MongoDB.

[IO] shell around :mod:`sensdug.protocol` (pure) and :mod:`sensdug.store` (pymongo in
worker threads). docs/konsens-protocol.md describes the behaviour; in short:

* every line is answered, in order, on its connection; a bad line gets an error ack and
  the connection stays usable; a blank line is ignored (and is no sign of life);
* an ``ok`` ack is sent only after MongoDB acknowledged (journaled) the batch holding the
  message; a duplicate ``msg_id`` from the same node is ``ok`` and stored once; a scan
  whose clock is ahead of ours is stored and flagged (``clock_skew_s``);
* MongoDB down: the batch in flight and every message until a probe succeeds get
  ``db_unavailable``; probes every ``db_retry_s``; recovery needs no restart; a document
  BSON cannot hold is answered ``invalid`` alone, the rest of its batch is written;
* bounded memory: at most ``max_pending`` messages and ``max_pending_bytes`` of their
  estimated memory wait for MongoDB (beyond: ``busy``), at most
  ``max_inflight_per_connection`` unanswered lines per connection (then the server stops
  reading that socket: TCP back-pressure), lines at most ``max_line_bytes``, at most
  ``max_connections`` connections counted from accept, TLS handshakes included (beyond:
  one ``busy`` ack on plain TCP, then closed), at most ``max_handshakes`` of them in a
  TLS handshake;
* cut off: a connection with ``flood_errors`` protocol errors among its last
  ``flood_window`` replies, one without a valid (with tokens: authorized) message within
  ``auth_grace_s`` of accept, a line not finished within ``line_timeout_s`` (slowloris),
  no non-blank line for ``idle_timeout_s``, or not reading its acks for as long. Every
  way out of a connection frees its slot (a stalled ack writer aborts the socket) and
  its pending bytes (a job whose connection ended before the batch is not written);
* held off (``holdoff_s`` > 0; by default 1 s on a network ``listen``): the address of a
  connection cut as above, or whose TLS handshake failed, is refused at accept, before
  any TLS work, for a hold-off doubling per repeat up to ``holdoff_max_s``
  (:class:`HoldOff`, at most ``holdoff_peers``);
* memory back: every ``release_memory_s`` after connections or batches ended, the C
  heap's free pages go back to the OS (``malloc_trim``).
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

from haskond.service import release_memory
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
from sensdug.store import Store, StoreUnavailable, pending_bytes, to_document

__all__ = [
    "Konsens",
    "KonsensInThread",
    "KonsensStartError",
    "KonsensStats",
    "server_ssl_context",
]

log = logging.getLogger(__name__)

READ_CHUNK = 65536
WRITE_BUFFER_BYTES = 8192  # unsent acks of one connection before the writer waits
# The kernel's send buffer of a connection (Linux doubles it): acks are small, and without
# a cap autotuning lets a client that never reads pin megabytes and make KONSENS answer
# tens of thousands of lines before back-pressure reaches it.
SEND_BUFFER_BYTES = 8192
# The kernel's receive buffer of a connection (Linux doubles it): what a client can push
# ahead of KONSENS reading it. Autotuned it grows to megabytes per connection (256 of
# them: a gigabyte of kernel memory), and a non-reader's lines in it are decoded long
# after it stopped sending; 64 KiB still holds a window of sensdug's lines in flight.
RECEIVE_BUFFER_BYTES = 65536


@dataclass(slots=True)
class KonsensStats:
    """Counters of a :class:`Konsens` (logged at exit; read by tests and benchmarks)."""

    connections: int = 0  # accepted
    active: int = 0  # open now (from accept: TLS handshakes included)
    handshaking: int = 0  # in a TLS handshake now
    refused_limit: int = 0  # closed at once: connection limit
    refused_handshakes: int = 0  # closed at once: too many TLS handshakes in progress
    lines: int = 0  # non-blank lines read
    stored: int = 0  # documents inserted
    duplicates: int = 0  # acknowledged ok, already stored
    abandoned: int = 0  # not written: their connection ended before the batch (resent)
    batches: int = 0  # insert_many calls that returned
    clock_skew: int = 0  # stored with clock_skew_s: the node's clock was ahead of ours
    clock_unset: int = 0  # stored with clock_unset: the node's clock was never set
    errors: dict[str, int] = field(default_factory=dict)  # error acks by code
    cut_flood: int = 0
    cut_slow: int = 0
    cut_idle: int = 0
    cut_unread: int = 0  # did not read its acks for idle_timeout_s
    cut_grace: int = 0  # no valid (authorized) message within auth_grace_s
    cut_handshake: int = 0  # TLS handshake failed or timed out
    holdoffs: int = 0  # an address held off after one of the cuts above
    refused_holdoff: int = 0  # closed at accept (before TLS): its address is held off
    db_outages: int = 0  # transitions MongoDB up -> down
    memory_releases: int = 0  # free heap given back to the OS (release_memory_s)

    def count_error(self, code: str) -> None:
        """One more error ack with ``code``."""
        self.errors[code] = self.errors.get(code, 0) + 1


def server_ssl_context(cert: str, key: str) -> ssl.SSLContext:
    """A TLS server context (TLS 1.2+) with the PEM chain ``cert`` and key ``key``."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(cert, key)
    return ctx


class KonsensStartError(RuntimeError):
    """KONSENS cannot start: the listen address is taken or not ours, or the TLS files
    cannot be loaded. The message names the address or the file (one line)."""


@dataclass(slots=True)
class _Job:
    doc: dict[str, Any]
    msg_id: str
    tech: str
    cost: int  # estimated bytes held until the job is answered (store.pending_bytes)
    future: asyncio.Future[Ack]


_GONE = Ack(None, False, "gone", "the connection ended before the ack")  # never sent


class _Batcher:
    """Pending documents -> ``insert_many`` batches in worker threads -> acks."""

    def __init__(self, store: Store, cfg: KonsensConfig, stats: KonsensStats) -> None:
        self._store = store
        self._cfg = cfg
        self._stats = stats
        self._pending: collections.deque[_Job] = collections.deque()
        self.pending_bytes = 0  # of the jobs queued or being written, not yet answered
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

    def submit(self, m: NodeMessage, received_t: float, line_bytes: int) -> asyncio.Future[Ack]:
        """Queue ``m`` (received at ``received_t``, from a line of ``line_bytes``); the
        future is its ack (already done when refused at once)."""
        fut: asyncio.Future[Ack] = asyncio.get_running_loop().create_future()
        cost = pending_bytes(m, line_bytes)
        if not self._db_up.is_set():
            fut.set_result(Ack(m.msg_id, False, "db_unavailable", "MongoDB is unreachable"))
        elif (
            len(self._pending) >= self._cfg.max_pending
            or self.pending_bytes + cost > self._cfg.max_pending_bytes
        ):
            fut.set_result(Ack(m.msg_id, False, "busy", "too many messages pending"))
        else:
            doc = to_document(m, received_t, max_future_s=self._cfg.max_future_s)
            if "clock_skew_s" in doc:
                self._stats.clock_skew += 1
                if self._stats.clock_skew == 1:  # then only counted: one clock, many scans
                    log.warning(
                        "node %s's clock is %.0f s ahead of ours: storing its scans flagged"
                        " (clock_skew_s); check NTP on both",
                        m.node,
                        doc["clock_skew_s"],
                    )
            if "clock_unset" in doc:
                self._stats.clock_unset += 1
                if self._stats.clock_unset == 1:
                    log.warning(
                        "node %s's clock was never set (t before 2000): storing its scans"
                        " flagged (clock_unset, received_t is KONSENS's time); check its NTP",
                        m.node,
                    )
            self.pending_bytes += cost
            self._pending.append(_Job(doc, m.msg_id, m.tech, cost, fut))
            self._wake.set()
        return fut

    def _answer(self, job: _Job, ack: Ack) -> None:
        """Resolve ``job`` with ``ack`` (once) and release its bytes, also when its future
        was cancelled (its connection ended before the ack: nobody will read it)."""
        self.pending_bytes -= job.cost
        job.cost = 0
        if job.future.done():
            return
        if not ack.ok:
            self._stats.count_error(ack.error or "")
        job.future.set_result(ack)

    async def _writer(self) -> None:
        while True:
            if not self._pending:
                self._wake.clear()
                await self._wake.wait()
                continue
            # no local keeps a batch: its documents are freed once answered, not held by
            # an idle writer until the next batch
            await self._write(self._take())

    def _take(self) -> list[_Job]:
        """The next batch (at most ``batch_max``), without the jobs whose connection ended
        before their ack (the node resends them: nothing to write)."""
        batch = []
        while self._pending and len(batch) < self._cfg.batch_max:
            job = self._pending.popleft()
            if job.future.cancelled():
                self._stats.abandoned += 1
                self._answer(job, _GONE)
            else:
                batch.append(job)
        return batch

    async def _write(self, batch: list[_Job]) -> None:
        """Insert ``batch`` (one ``insert_many`` per tech) and answer each job."""
        if not batch:
            return
        if not self._db_up.is_set():
            self._fail(batch, "db_unavailable", "MongoDB is unreachable")
            return
        loop = asyncio.get_running_loop()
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
            failed, unstorable = set(res.failed), set(res.unstorable)
            for i, job in enumerate(jobs):
                if i in unstorable:
                    detail = "MongoDB cannot hold this document (not BSON)"
                    self._answer(job, Ack(job.msg_id, False, "invalid", detail))
                elif i in failed:
                    detail = "MongoDB refused the document"
                    self._answer(job, Ack(job.msg_id, False, "db_unavailable", detail))
                else:
                    self._answer(job, Ack(job.msg_id, True))

    def _fail(self, jobs: list[_Job], code: str, detail: str) -> None:
        for job in jobs:
            self._answer(job, Ack(job.msg_id, False, code, detail))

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


class HoldOff:
    """Peer addresses refused at accept after abuse (times are the caller's monotonic s).

    :meth:`strike` holds an address off for ``first_s``, doubled at each strike up to
    ``max_s`` while it is remembered; an address is forgotten ``max_s`` after its hold-off
    ended (it starts again at ``first_s``). A strike while held off changes nothing (its
    other connections were accepted before). At most ``max_peers`` addresses are kept: the
    least recently struck is forgotten first, so the table is bounded whatever the number
    of addresses an attacker has. ``first_s`` = 0: never holds off."""

    def __init__(self, first_s: float, max_s: float, max_peers: int) -> None:
        self.first_s, self.max_s, self.max_peers = first_s, max_s, max_peers
        self._peers: collections.OrderedDict[str, tuple[float, float]] = (
            collections.OrderedDict()
        )  # address -> (held off until, length of that hold-off s), oldest strike first

    def __len__(self) -> int:
        return len(self._peers)

    def strike(self, addr: str, now: float) -> float:
        """Hold ``addr`` off from ``now``; the new hold-off's length, s (0: none new)."""
        if self.first_s <= 0:
            return 0.0
        self._forget(now)
        prev = self._peers.get(addr)
        if prev is not None and now < prev[0]:
            return 0.0
        if prev is None or now >= prev[0] + self.max_s:  # new, or behaved for max_s
            length = self.first_s
        else:
            length = min(2 * prev[1], self.max_s)
        self._peers.pop(addr, None)
        self._peers[addr] = (now + length, length)
        while len(self._peers) > self.max_peers:
            self._peers.popitem(last=False)
        return length

    def held(self, addr: str, now: float) -> float:
        """How long ``addr`` is still held off at ``now``, s (0: accept it)."""
        self._forget(now)
        prev = self._peers.get(addr)
        return max(0.0, prev[0] - now) if prev is not None else 0.0

    def _forget(self, now: float) -> None:
        """Forget, oldest strike first, the addresses whose hold-off ended ``max_s`` ago
        (amortised O(1); one struck later but forgotten sooner waits for those before)."""
        peers = self._peers
        while peers:
            addr, (until, _) = next(iter(peers.items()))
            if now < until + self.max_s:
                return
            del peers[addr]


def _address(peer: object) -> str:
    """The host part of an accepted socket's peer (``(host, port, ...)``)."""
    return str(peer[0]) if isinstance(peer, tuple) and peer else str(peer)


_Reply = asyncio.Future[Ack] | Ack | None  # None: the last item, close after it


class Konsens:
    """The collector: :meth:`start` binds ``cfg.listen`` (port 0: any free port, see
    :attr:`port`), :meth:`close` stops. ``store`` defaults to a :class:`Store` on
    ``cfg.mongo`` / ``cfg.db``; ``clock`` gives Unix seconds (received_t, skew flag)."""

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
        self._listeners: list[socket.socket] = []
        self._acceptors: list[asyncio.Task[None]] = []  # and the memory release task
        self._batcher: _Batcher | None = None
        self._conns: set[asyncio.Task[Any]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._ssl: ssl.SSLContext | None = None
        self.holdoff = HoldOff(cfg.first_holdoff_s, cfg.holdoff_max_s, cfg.holdoff_peers)
        self.port = 0

    @property
    def pending_bytes(self) -> int:
        """Estimated bytes of the messages waiting for MongoDB (bounded by
        ``max_pending_bytes``)."""
        return self._batcher.pending_bytes if self._batcher is not None else 0

    async def start(self) -> None:
        """Bind and begin serving; MongoDB may still be down (probed in the background).
        Raises :class:`KonsensStartError` when the address cannot be bound or the TLS
        files cannot be loaded (the store is closed then: nothing is left to close)."""
        host, port = parse_host_port(self.cfg.listen, "konsens.listen", any_port=True)
        ctx = None
        if self.cfg.tls_cert and self.cfg.tls_key:
            try:
                ctx = server_ssl_context(self.cfg.tls_cert, self.cfg.tls_key)
            except (OSError, ssl.SSLError) as err:
                self._store.close()
                raise KonsensStartError(
                    f"cannot load TLS certificate {self.cfg.tls_cert} / key"
                    f" {self.cfg.tls_key}: {err}"
                ) from None
        self._ssl = ctx
        try:
            self._listeners = await _listen(host, port)
        except OSError as err:
            self._store.close()
            raise KonsensStartError(
                f"cannot listen on {self.cfg.listen}: {err.strerror or err}"
            ) from None
        self._batcher = _Batcher(self._store, self.cfg, self.stats)
        self._batcher.start()
        loop = asyncio.get_running_loop()
        self._acceptors = [loop.create_task(self._accept(sock)) for sock in self._listeners]
        if self.cfg.release_memory_s > 0:  # cancelled with the acceptors
            self._acceptors.append(loop.create_task(self._release_memory()))
        self.port = int(self._listeners[0].getsockname()[1])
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
        for t in self._acceptors:
            t.cancel()
        for t in self._acceptors:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        for sock in self._listeners:
            sock.close()
        for t in list(self._conns):
            t.cancel()
        for t in list(self._conns):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._batcher is not None:
            await self._batcher.close()
        for w in list(self._writers):
            w.transport.abort()
        for _ in range(5):  # let cancelled connections' transports finish closing
            await asyncio.sleep(0.01)
        self._store.close()
        log.info("KONSENS stopped: %s", self.stats)

    async def _release_memory(self) -> None:
        """Every ``release_memory_s``, when connections or batches ended since the last
        time, give the C heap's free pages back to the OS (``release_memory``): what a
        burst of connections allocated (TLS buffers, decoded documents, BSON of batches in
        the writer threads) is freed at its end, but glibc keeps the pages; ~1 ms a call."""
        seen = (-1, -1)
        while True:
            await asyncio.sleep(self.cfg.release_memory_s)
            now = (self.stats.connections - self.stats.active, self.stats.batches)
            if now != seen and release_memory():
                self.stats.memory_releases += 1
            seen = now

    # ------------------------------------------------------------------ connections

    async def _accept(self, listener: socket.socket) -> None:
        """Accept connections on ``listener``; each counts from here (a TLS handshake is
        part of its connection, not a step before it)."""
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, peer = await loop.sock_accept(listener)
            except OSError as err:  # EMFILE, ECONNABORTED, ...: the listener stays open
                log.warning("accept failed: %s", err)
                await asyncio.sleep(0.1)
                continue
            held_s = self.holdoff.held(_address(peer), loop.time())
            if held_s > 0:  # cheap: no TLS handshake, no task; logged when it was struck
                self.stats.refused_holdoff += 1
                self._refuse(conn, f"held off for {held_s:.1f} s after abuse")
                continue
            if self.stats.active >= self.cfg.max_connections:
                self.stats.refused_limit += 1
                log.warning(
                    "connection from %s refused: limit of %d reached",
                    peer,
                    self.cfg.max_connections,
                )
                self._refuse(conn, "connection limit reached")
                continue
            self.stats.connections += 1
            self.stats.active += 1
            task = loop.create_task(self._connection(conn, peer, loop.time()))
            self._conns.add(task)
            task.add_done_callback(self._conns.discard)

    def _refuse(self, conn: socket.socket, detail: str) -> None:
        """Close a just accepted ``conn``; on plain TCP after one ``busy`` ack (resend
        later) saying ``detail`` (a TLS client could not read a plain-text answer)."""
        if self._ssl is None:
            with contextlib.suppress(OSError):  # a fresh socket: the send fits
                conn.send(encode_ack(Ack(None, False, "busy", detail)))
        conn.close()

    def _strike(self, peer: object) -> None:
        """``peer``'s connection was cut for abuse: hold its address off (logged once per
        hold-off: refusals meanwhile are only counted)."""
        addr = _address(peer)
        held_s = self.holdoff.strike(addr, asyncio.get_running_loop().time())
        if held_s > 0:
            self.stats.holdoffs += 1
            log.info("holding off %s for %g s: its connections are refused at accept", addr, held_s)

    async def _connection(self, conn: socket.socket, peer: object, accepted: float) -> None:
        writer: asyncio.StreamWriter | None = None
        try:
            with contextlib.suppress(OSError):
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            streams = await self._open(conn, peer, accepted)
            if streams is None:
                return
            reader, writer = streams
            writer.transport.set_write_buffer_limits(WRITE_BUFFER_BYTES)
            self._writers.add(writer)
            await self._serve(reader, writer, peer, accepted)
        except (ConnectionError, ssl.SSLError, OSError) as err:
            log.debug("connection %s ended: %s", peer, err)
        except asyncio.CancelledError:
            pass  # close() ends every connection
        finally:
            self.stats.active -= 1
            if writer is None:
                conn.close()
            else:
                self._writers.discard(writer)
                await _close(writer)

    async def _open(
        self, conn: socket.socket, peer: object, accepted: float
    ) -> tuple[asyncio.StreamReader, asyncio.StreamWriter] | None:
        """Streams on the accepted ``conn``, after the TLS handshake when TLS is on (within
        the grace period, at most ``line_timeout_s``); None (counted, logged, the socket
        closed) when refused or failed."""
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=READ_CHUNK)
        protocol = asyncio.StreamReaderProtocol(reader)
        if self._ssl is None:
            transport, _ = await loop.connect_accepted_socket(lambda: protocol, conn)
            return reader, asyncio.StreamWriter(transport, protocol, reader, loop)
        cfg = self.cfg
        if self.stats.handshaking >= cfg.max_handshakes:
            self.stats.refused_handshakes += 1
            log.warning(
                "connection from %s refused: %d TLS handshakes in progress",
                peer,
                self.stats.handshaking,
            )
            conn.close()
            return None
        timeout_s = max(0.01, min(cfg.line_timeout_s, accepted + cfg.auth_grace_s - loop.time()))
        self.stats.handshaking += 1
        try:
            transport, _ = await asyncio.wait_for(
                loop.connect_accepted_socket(
                    lambda: protocol, conn, ssl=self._ssl, ssl_handshake_timeout=timeout_s
                ),
                timeout_s + 1.0,
            )
        except (ssl.SSLError, OSError, TimeoutError) as err:  # ConnectionError is an OSError
            self.stats.cut_handshake += 1
            log.info("TLS handshake with %s failed: %s", peer, err or type(err).__name__)
            self._strike(peer)
            conn.close()
            return None
        finally:
            self.stats.handshaking -= 1
        return reader, asyncio.StreamWriter(transport, protocol, reader, loop)

    async def _serve(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        peer: object,
        accepted: float,
    ) -> None:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        splitter = LineSplitter(cfg.max_line_bytes)
        replies: asyncio.Queue[_Reply] = asyncio.Queue(cfg.max_inflight_per_connection)
        recent: collections.deque[bool] = collections.deque(maxlen=cfg.flood_window)
        n_errors = 0
        replier = loop.create_task(self._reply(replies, writer, peer))
        line_started: float | None = None
        last_line = accepted  # the last non-blank line: blank lines are no sign of life
        admitted = False  # a valid (with tokens: authorized) message arrived
        try:
            while not replier.done():
                now = loop.time()
                if not splitter.mid_line:
                    line_started = None
                elif line_started is None:
                    line_started = now
                deadline, why = last_line + cfg.idle_timeout_s, "idle"
                if not admitted and accepted + cfg.auth_grace_s < deadline:
                    deadline, why = accepted + cfg.auth_grace_s, "grace"
                if line_started is not None and line_started + cfg.line_timeout_s < deadline:
                    deadline, why = line_started + cfg.line_timeout_s, "slow"
                try:
                    chunk = await asyncio.wait_for(reader.read(READ_CHUNK), max(deadline - now, 0))
                except TimeoutError:
                    self._cut(why, peer)
                    return
                if not chunk:  # EOF: answer what was read, then close
                    if await _put(replies, None, replier):
                        await asyncio.wait({replier})
                    return
                lines = splitter.feed(chunk)
                if lines:  # a line ended: the clock of the one now pending starts now
                    line_started = loop.time() if splitter.mid_line else None
                for line in lines:
                    item, error, valid = self._answer(line)
                    if item is None:
                        continue
                    last_line = loop.time()
                    admitted = admitted or valid
                    if error:
                        n_errors += 1
                    if len(recent) == recent.maxlen and recent[0]:
                        n_errors -= 1
                    recent.append(error)
                    if not await _put(replies, item, replier):
                        return  # the ack writer gave up (it aborted the socket)
                    if n_errors >= cfg.flood_errors:
                        self.stats.cut_flood += 1
                        self._strike(peer)
                        log.warning(
                            "cut off %s: %d errors in its last %d lines",
                            peer,
                            n_errors,
                            len(recent),
                        )
                        if await _put(replies, None, replier):
                            await asyncio.wait({replier})
                        return
        finally:
            if not replier.done():
                replier.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await replier  # also retrieves a write error that ended it

    def _cut(self, why: str, peer: object) -> None:
        """Count and log the end of a connection by one of its deadlines; its address is
        held off."""
        self._strike(peer)
        if why == "grace":
            self.stats.cut_grace += 1
            log.info(
                "closing %s: no valid%s message within %g s",
                peer,
                " authorized" if self.cfg.tokens else "",
                self.cfg.auth_grace_s,
            )
        elif why == "slow":
            self.stats.cut_slow += 1
            log.warning("cut off %s: line not finished within %g s", peer, self.cfg.line_timeout_s)
        else:
            self.stats.cut_idle += 1
            log.info("closing %s: no line for %g s", peer, self.cfg.idle_timeout_s)

    def _answer(self, line: bytes | object) -> tuple[_Reply, bool, bool]:
        """The reply item for one line (None for a blank line), whether it is a protocol
        error, and whether the line was a valid (with tokens: authorized) message."""
        if line is OVERLONG:
            ack = Ack(None, False, "too_large", f"line over {self.cfg.max_line_bytes} bytes")
            self.stats.count_error("too_large")
            return ack, True, False
        assert isinstance(line, bytes)
        if not line.strip():
            return None, False, False
        self.stats.lines += 1
        now = self._clock()
        try:
            m = decode_line(line, max_line_bytes=self.cfg.max_line_bytes)
        except ProtocolError as err:
            self.stats.count_error(err.code)
            log.debug("bad line: %s", err)
            return Ack(err.msg_id, False, err.code, err.detail), True, False
        except Exception as err:  # a validation bug must cost one line, not the connection
            self.stats.count_error("invalid")
            log.error("line refused by an unexpected %s: %s", type(err).__name__, err)
            return Ack(None, False, "invalid", "the line could not be read"), True, False
        if self.cfg.tokens and not self._authorized(m):
            self.stats.count_error("unauthorized")
            detail = f"bad or missing token for node {m.node}"
            return Ack(m.msg_id, False, "unauthorized", detail), True, False
        assert self._batcher is not None
        fut = self._batcher.submit(m, now, len(line))
        if fut.done() and not fut.result().ok:
            self.stats.count_error(fut.result().error or "")
        return fut, False, True

    def _authorized(self, m: NodeMessage) -> bool:
        expected = self.cfg.tokens.get(m.node)
        if expected is None or m.token is None:
            return False
        # surrogatepass: a token is valid UTF-8 after decode_line; this only keeps the
        # comparison total (a str that is not would compare unequal, not raise)
        got = m.token.encode("utf-8", "surrogatepass")
        return hmac.compare_digest(expected.encode("utf-8", "surrogatepass"), got)

    async def _reply(
        self, replies: asyncio.Queue[_Reply], writer: asyncio.StreamWriter, peer: object
    ) -> None:
        while True:
            item = await replies.get()
            if item is None:
                return
            ack = item if isinstance(item, Ack) else await item
            writer.write(encode_ack(ack))
            if replies.empty() or writer.transport.get_write_buffer_size() > WRITE_BUFFER_BYTES:
                try:
                    await asyncio.wait_for(writer.drain(), self.cfg.idle_timeout_s)
                except TimeoutError:
                    self.stats.cut_unread += 1
                    self._strike(peer)
                    log.warning(
                        "cut off %s: it did not read its acks for %g s",
                        peer,
                        self.cfg.idle_timeout_s,
                    )
                    writer.transport.abort()  # the reader sees EOF; its slot is freed
                    return


async def _put(replies: asyncio.Queue[_Reply], item: _Reply, replier: asyncio.Task[None]) -> bool:
    """Queue ``item`` for the ack writer ``replier``; False when it ended first (a put
    must never wait for a writer that will not take it)."""
    if not replies.full():
        replies.put_nowait(item)
        return True
    put = asyncio.ensure_future(replies.put(item))
    try:
        await asyncio.wait({put, replier}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not put.done():
            put.cancel()
    return put.done() and not put.cancelled()


async def _listen(host: str, port: int) -> list[socket.socket]:
    """Listening sockets on every address of ``host`` (as asyncio.start_server binds);
    raises OSError (address in use, not ours, unknown host)."""
    loop = asyncio.get_running_loop()
    infos = await loop.getaddrinfo(
        host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
    )
    socks: list[socket.socket] = []
    try:
        for family, kind, proto, _, addr in dict.fromkeys(infos):
            sock = socket.socket(family, kind, proto)
            socks.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            # inherited by accepted sockets (before listen: the window scale follows it)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            if port == 0 and socks[0] is not sock:  # port 0: the first one's, everywhere
                addr = (addr[0], socks[0].getsockname()[1], *addr[2:])
            sock.bind(addr)
            sock.listen(512)
            sock.setblocking(False)
    except OSError:
        for sock in socks:
            sock.close()
        raise
    return socks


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

        try:
            up = asyncio.run_coroutine_threadsafe(_start(), self._loop).result()
        except BaseException:  # e.g. KonsensStartError: end the thread, then say why
            self.stop()
            raise
        if not up:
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
