"""SensDug, the sensor-node agent: scan -> message -> durable outbox -> KONSENS -> ack.

[IO] two threads around pure parts:

* the scan loop (the caller's thread) runs :class:`haskond.scanner.Scanner` every
  ``interval_s``, turns each scan into one :class:`~sensdug.protocol.NodeMessage`
  (:func:`message_from_scan`) and puts its line into the :class:`~sensdug.outbox.Outbox`
  (committed to disk before anything is sent);
* the sender thread connects to KONSENS (TCP, optionally TLS), sends up to ``window``
  of the oldest queued lines, reads one ack per line and removes a line only on its
  ``ok`` ack (or a do-not-resend error, logged and counted). ``busy`` /
  ``db_unavailable`` and any connection failure wait a capped exponential backoff with
  jitter (:class:`Backoff`, seeded RNG injectable) and send the same lines again; KONSENS
  stores a resent ``msg_id`` once.

Neither loop dies of the outbox: a full disk is the outbox's state (``docs/sensdug.md``),
a message it cannot take is counted (``stats.not_queued``), any other outbox failure is
logged, counted (``stats.outbox_errors``) and retried.
"""

from __future__ import annotations

import logging
import random
import socket
import ssl
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from haskond.scanner import ScanError, Scanner
from haskond.service import Notifier
from haskond.wifi import Scan
from sensdug.config import SensdugConfig, parse_host_port
from sensdug.outbox import Outbox, OutboxError
from sensdug.protocol import (
    DO_NOT_RESEND,
    MAX_READINGS,
    RSS_MAX_DBM,
    RSS_MIN_DBM,
    NodeMessage,
    Position,
    ProtocolError,
    Reading,
    decode_ack,
    encode_line,
)

__all__ = ["Agent", "AgentStats", "Backoff", "message_from_scan"]

log = logging.getLogger(__name__)

OUTBOX_FILE = "outbox.sqlite3"
MAX_ACK_BYTES = 4096
SURVEY_RETRY_S = 0.5  # after a failed survey scan: not a tight loop on a busy radio
STOP_WAIT_S = 5.0  # under systemd's TimeoutStopSec (20 s in systemd/sensdug.service)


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
class AgentStats:
    """Counters of an :class:`Agent`."""

    scans: int = 0  # scans queued as a message
    scan_failures: int = 0  # scans that raised ScanError
    skipped_readings: int = 0  # BSS records left out (no dBm, out of range, no freq)
    sent: int = 0  # lines written to KONSENS (resends included)
    acked: int = 0  # ok acks
    rejected: int = 0  # do-not-resend errors: removed, logged
    retry_later: int = 0  # busy / db_unavailable acks
    connects: int = 0
    connect_failures: int = 0
    disconnects: int = 0  # sessions that ended with an error
    not_queued: int = 0  # scans that became a message the outbox could not take
    outbox_errors: int = 0  # outbox read/write failures (other than a full disk)


def message_from_scan(
    scan: Scan, node: str, msg_id: str, pos: Position | None = None, token: str | None = None
) -> tuple[NodeMessage, int]:
    """One WiFi message from a scan (``scan.wall_s`` as ``t``) and the number of BSS
    records left out: no dBm signal, RSS outside [-120, 0], no frequency. At most
    :data:`MAX_READINGS` readings (the strongest). Raises ValueError without ``wall_s``."""
    if scan.wall_s is None:
        raise ValueError("scan has no wall-clock time")
    readings: list[Reading] = []
    skipped = 0
    for b in scan.bss:
        s = b.signal_dbm
        freq = round(b.freq_mhz)
        if s is None or not RSS_MIN_DBM <= s <= RSS_MAX_DBM or freq <= 0:
            skipped += 1
            continue
        readings.append(Reading(b.bssid, float(s), int(freq), b.ssid[:256]))
    if len(readings) > MAX_READINGS:
        readings.sort(key=lambda r: -r.rss)
        skipped += len(readings) - MAX_READINGS
        readings = readings[:MAX_READINGS]
    return NodeMessage(
        msg_id, node, "wifi", float(scan.wall_s), tuple(readings), pos, token
    ), skipped


class _RetryLater(Exception):  # noqa: N818 (flow control inside the sender)
    pass


class Agent:
    """The agent for ``cfg`` (``cfg.node`` must be set). ``scanner`` defaults to a
    :class:`Scanner` on ``cfg.iface``; ``rng`` drives the backoff jitter; ``notifier``
    reports READY / WATCHDOG / STATUS to systemd."""

    def __init__(
        self,
        cfg: SensdugConfig,
        *,
        scanner: Scanner | None = None,
        rng: random.Random | None = None,
        notifier: Notifier | None = None,
        new_msg_id: Callable[[], str] | None = None,
    ) -> None:
        if not cfg.node:
            raise ValueError("the agent needs a node id")
        self.cfg = cfg
        self.node = cfg.node
        self.stats = AgentStats()
        self.outbox = Outbox(Path(cfg.state_dir) / OUTBOX_FILE, cfg.outbox_max_bytes)
        self.scanner = scanner or Scanner(
            cfg.iface,
            mode=cfg.scan_mode,  # type: ignore[arg-type]
            max_age_ms=cfg.max_age_ms,
        )
        self._rng = rng or random.Random()
        self._notifier = notifier or Notifier()
        self._new_msg_id = new_msg_id or (lambda: f"{self.node}-{uuid.uuid4().hex}")
        self.stop_event = threading.Event()
        self._queued = threading.Event()
        self._sender: threading.Thread | None = None
        self._sender_progress = 0
        self.host, self.port = parse_host_port(cfg.konsens, "sensdug.konsens")
        self._ssl = self._client_ssl() if cfg.tls else None

    def _client_ssl(self) -> ssl.SSLContext:
        ctx = ssl.create_default_context(cafile=self.cfg.tls_ca)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        return ctx

    # ------------------------------------------------------------------ scanning

    def scan_once(self, pos: Position | None = None) -> bool:
        """Scan, queue the message; False when the scan failed (logged by the scanner)."""
        try:
            scan = self.scanner.scan()
        except ScanError:
            self.stats.scan_failures += 1
            return False
        return self.enqueue_scan(scan, pos)

    def enqueue_scan(self, scan: Scan, pos: Position | None = None) -> bool:
        """Queue one scan as a message (durably); False when it cannot be encoded.

        A scan too big for one line (long SSIDs, hundreds of APs) keeps its strongest
        readings that fit; the rest are counted in ``stats.skipped_readings``."""
        msg, skipped = message_from_scan(
            scan, self.node, self._new_msg_id(), pos or self.cfg.pos, self.cfg.token
        )
        self.stats.skipped_readings += skipped
        while True:
            try:
                line = encode_line(msg)
            except ProtocolError as err:
                if err.code != "too_large" or len(msg.readings) < 2:
                    log.error("scan not queued: %s", err)
                    return False
                keep = sorted(msg.readings, key=lambda r: -r.rss)[: len(msg.readings) * 3 // 4]
                self.stats.skipped_readings += len(msg.readings) - len(keep)
                msg = replace(msg, readings=tuple(keep))
                continue
            return self._put(msg, line)

    def enqueue(self, msg: NodeMessage) -> bool:
        """Queue any message (WiFi or BT) durably; False (logged) when it is invalid."""
        try:
            line = encode_line(msg)
        except ProtocolError as err:
            log.error("not queued: %s", err)
            return False
        return self._put(msg, line)

    def _put(self, msg: NodeMessage, line: bytes) -> bool:
        """Into the outbox; False (counted, logged by the outbox or here) when it could
        not take the line: the disk is full even after dropping, or SQLite failed."""
        try:
            queued = self.outbox.put(msg.msg_id, line)
        except OutboxError as err:
            self.stats.outbox_errors += 1
            log.error("scan not queued: %s", err)
            queued = False
        if not queued:
            self.stats.not_queued += 1
            return False
        self.stats.scans += 1
        self._queued.set()
        return True

    def status(self) -> str:
        """One line of counters (systemd STATUS=, the summary on stop)."""
        st, box = self.stats, self.outbox
        text = (
            f"scans {st.scans}, sent {st.sent}, acked {st.acked}, rejected {st.rejected}, "
            f"queued {len(box)}, dropped {box.stats.dropped_total}"
        )
        if st.not_queued:
            text += f", not queued {st.not_queued}"
        if st.scan_failures:
            text += f", scan failures {st.scan_failures}"
        return text + (", DISK FULL" if box.disk_full else "")

    def run(self) -> None:
        """Scan every ``interval_s`` until :meth:`stop`; READY=1 once the outbox is open
        and the sender runs; WATCHDOG=1 (``haskond.service.Notifier``) after each scan and
        every half watchdog period while waiting, only while the sender thread is alive."""
        self.start_sender()
        self._notifier.ready(f"node {self.node}, {len(self.outbox)} queued")
        ping_s = self._notifier.watchdog_period_s()
        next_t = time.monotonic()
        try:
            while not self.stop_event.is_set():
                self.scan_once()
                self._watchdog()
                self._notifier.status(self.status())
                next_t += self.cfg.interval_s
                delay = next_t - time.monotonic()
                if delay < 0:  # scans take longer than the interval: no catch-up burst
                    next_t = time.monotonic()
                    delay = 0.0
                # a scan interval longer than the watchdog period: keep pinging while idle
                while delay > 0 and not self.stop_event.wait(min(delay, ping_s or delay)):
                    if ping_s:
                        self._watchdog()
                    delay = next_t - time.monotonic()
        finally:
            self._notifier.stopping()
            self.stop()

    def _watchdog(self) -> None:
        """WATCHDOG=1 only while the agent progresses: the scan loop runs (this is it) and
        the sender thread is alive."""
        if self._sender is not None and self._sender.is_alive():
            self._notifier.watchdog()

    def survey(
        self,
        n_scans: int,
        pos: Position,
        drain_timeout_s: float = 300.0,
        interval_s: float = 0.0,
    ) -> bool:
        """Queue ``n_scans`` scans tagged ``pos``, ``interval_s`` apart (0: back to back;
        failed scans are retried), then wait until the outbox is empty; True when it
        drained within ``drain_timeout_s``."""
        self.start_sender()
        done = failed = 0
        while done < n_scans and not self.stop_event.is_set():
            if self.scan_once(pos):
                done += 1
                pause = interval_s
            else:
                failed += 1
                if failed > 2 * n_scans + 5:
                    log.error("survey: %d scans failed; giving up after %d of %d", failed,
                              done, n_scans)  # fmt: skip
                    break
                pause = max(interval_s, SURVEY_RETRY_S)
            if done < n_scans and pause > 0:
                self.stop_event.wait(pause)
        ok = self.drain(drain_timeout_s) and done == n_scans
        self.stop()
        return ok

    def drain(self, timeout_s: float) -> bool:
        """Wait until every queued message is acknowledged (or dropped); True if so."""
        deadline = time.monotonic() + timeout_s
        while len(self.outbox) and time.monotonic() < deadline:
            if self.stop_event.wait(0.02):
                break
        return len(self.outbox) == 0

    def stop(self, timeout_s: float = STOP_WAIT_S) -> None:
        """Stop both loops; wait up to ``timeout_s`` for the sender to finish its current
        exchange. A sender still waiting for acks then is abandoned (a daemon thread):
        its lines stay in the outbox and are resent by the next run."""
        self.stop_event.set()
        self._queued.set()
        if self._sender is not None and self._sender is not threading.current_thread():
            self._sender.join(timeout_s)
            if self._sender.is_alive():
                log.info("stopping without the acks still awaited; they stay queued")

    # ------------------------------------------------------------------ sending

    def start_sender(self) -> None:
        """Start the sender thread (idempotent)."""
        if self._sender is None:
            self._sender = threading.Thread(
                target=self._send_loop, name="sensdug-send", daemon=True
            )
            self._sender.start()

    def _send_loop(self) -> None:
        try:
            self._send_until_stopped()
        finally:
            self.outbox.close()  # this thread's SQLite connection

    def _send_until_stopped(self) -> None:
        backoff = Backoff(self.cfg.backoff_s, self.cfg.backoff_max_s, self._rng)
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
                    self.host,
                    self.port,
                    err,
                    delay,
                )
                self.stop_event.wait(delay)
                continue
            self.stats.connects += 1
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
                sock.close()

    def _connect(self) -> socket.socket:
        sock = socket.create_connection((self.host, self.port), self.cfg.connect_timeout_s)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._ssl is not None:
                sock = self._ssl.wrap_socket(
                    sock, server_hostname=self.cfg.tls_server_name or self.host
                )
            sock.settimeout(self.cfg.ack_timeout_s)
        except BaseException:
            sock.close()
            raise
        log.info(
            "connected to KONSENS at %s:%d%s", self.host, self.port, " (TLS)" if self._ssl else ""
        )
        return sock

    def _session(self, sock: socket.socket, backoff: Backoff) -> None:
        rfile = sock.makefile("rb")
        try:
            while not self.stop_event.is_set():
                entries = self.outbox.peek(self.cfg.window)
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
