"""SensDug, the sensor-node agent: scan -> message -> durable outbox -> KONSENS -> ack.

[IO] two threads around pure parts:

* the scan loop (the caller's thread) runs :class:`haskond.scanner.Scanner` every
  ``interval_s``, turns each scan into one :class:`~sensdug.protocol.NodeMessage`
  (:func:`message_from_scan`) and puts its line into the :class:`~sensdug.outbox.Outbox`
  (committed to disk before anything is sent);
* the sender thread (:class:`haskond.konsensclient.KonsensSender`, shared with haskond's
  contributions) connects to KONSENS (TCP, optionally TLS), sends up to ``window`` of the
  oldest queued lines, reads one ack per line and removes a line only on its ``ok`` ack
  (or a do-not-resend error, logged and counted). ``busy`` / ``db_unavailable`` and any
  connection failure wait a capped exponential backoff with jitter (:class:`Backoff`,
  seeded RNG injectable) and send the same lines again; KONSENS stores a resent
  ``msg_id`` once.

Neither loop dies of the outbox: a full disk is the outbox's state (``docs/sensdug.md``),
a message it cannot take is counted (``stats.not_queued``), any other outbox failure is
logged, counted (``stats.outbox_errors``) and retried.
"""

from __future__ import annotations

import logging
import random
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from haskond.konsensclient import (
    Backoff,
    KonsensSender,
    SenderSettings,
    SenderStats,
    client_ssl,
)
from haskond.konsenswire import message_from_scan
from haskond.outbox import Outbox, OutboxError
from haskond.scanner import ScanError, Scanner
from haskond.service import Notifier
from haskond.wifi import Scan
from sensdug.config import SensdugConfig, parse_host_port
from sensdug.protocol import NodeMessage, Position, ProtocolError, encode_line

__all__ = ["Agent", "AgentStats", "Backoff", "message_from_scan"]

log = logging.getLogger(__name__)

OUTBOX_FILE = "outbox.sqlite3"
SURVEY_RETRY_S = 0.5  # after a failed survey scan: not a tight loop on a busy radio
STOP_WAIT_S = 5.0  # under systemd's TimeoutStopSec (20 s in systemd/sensdug.service)


@dataclass(slots=True)
class AgentStats(SenderStats):
    """Counters of an :class:`Agent`: the sender's (:class:`SenderStats`) and these."""

    scans: int = 0  # scans queued as a message
    scan_failures: int = 0  # scans that raised ScanError
    skipped_readings: int = 0  # BSS records left out (no dBm, out of range, no freq)
    not_queued: int = 0  # scans that became a message the outbox could not take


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
        self.host, self.port = parse_host_port(cfg.konsens, "sensdug.konsens")
        settings = SenderSettings(
            self.host,
            self.port,
            ssl_context=client_ssl(cfg.tls_ca) if cfg.tls else None,
            server_name=cfg.tls_server_name or "",
            window=cfg.window,
            connect_timeout_s=cfg.connect_timeout_s,
            ack_timeout_s=cfg.ack_timeout_s,
            backoff_s=cfg.backoff_s,
            backoff_max_s=cfg.backoff_max_s,
        )
        self._sender = KonsensSender(
            self.outbox,
            settings,
            stats=self.stats,
            stop_event=self.stop_event,
            rng=self._rng,
            name="sensdug-send",
        )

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
        self._sender.wake()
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
        if self._sender.alive:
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
        if not self._sender.join(timeout_s):
            log.info("stopping without the acks still awaited; they stay queued")

    # ------------------------------------------------------------------ sending

    def start_sender(self) -> None:
        """Start the sender thread (idempotent)."""
        self._sender.start()
