"""SensDug's durable outbox: encoded message lines in SQLite (WAL) until KONSENS acks them.

[IO] thin shell over ``sqlite3``. A line is committed with ``synchronous=FULL`` before it
is sent, and deleted only after its ``ok`` ack (or a do-not-resend error), so a crash or
reboot loses nothing that was put and a resend after a lost ack is deduplicated by
KONSENS. The outbox is bounded: when the lines exceed ``max_bytes``, the oldest are
dropped, counted (``stats.dropped``, also persisted) and logged. One connection per
thread: the scanner thread puts, the sender thread peeks and removes.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Outbox", "OutboxEntry", "OutboxStats"]

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    msg_id TEXT NOT NULL UNIQUE,
    line BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
"""


@dataclass(frozen=True, slots=True)
class OutboxEntry:
    """One queued message: ``seq`` (insertion order), ``msg_id``, the encoded ``line``."""

    seq: int
    msg_id: str
    line: bytes


@dataclass(slots=True)
class OutboxStats:
    """Counters since open (``dropped_total`` persists across restarts)."""

    put: int = 0
    removed: int = 0
    dropped: int = 0
    dropped_total: int = 0


class Outbox:
    """The outbox at ``path`` (created with its directory), at most ``max_bytes`` of lines.

    Thread-safe: each thread gets its own SQLite connection; size accounting is shared
    under a lock.
    """

    def __init__(self, path: Path | str, max_bytes: int = 100_000_000) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.stats = OutboxStats()
        self._local = threading.local()
        self._lock = threading.Lock()
        db = self._db()
        db.executescript(_SCHEMA)
        row = db.execute("SELECT COALESCE(SUM(LENGTH(line)), 0), COUNT(*) FROM outbox").fetchone()
        self._bytes = int(row[0])
        dropped = db.execute("SELECT value FROM meta WHERE key='dropped'").fetchone()
        self.stats.dropped_total = int(dropped[0]) if dropped else 0
        if row[1]:
            log.info(
                "outbox %s holds %d unacknowledged messages (%d bytes)",
                self.path,
                row[1],
                self._bytes,
            )

    def _db(self) -> sqlite3.Connection:
        db: sqlite3.Connection | None = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            self._local.db = db
        return db

    @property
    def size_bytes(self) -> int:
        """Bytes of lines held."""
        return self._bytes

    def __len__(self) -> int:
        return int(self._db().execute("SELECT COUNT(*) FROM outbox").fetchone()[0])

    def put(self, msg_id: str, line: bytes) -> None:
        """Queue ``line`` durably (committed on return); an ``msg_id`` already queued is
        ignored. Drops the oldest lines while over ``max_bytes``."""
        if len(line) > self.max_bytes:
            raise ValueError(f"line of {len(line)} bytes exceeds the outbox ({self.max_bytes})")
        db = self._db()
        with self._lock:
            db.execute("BEGIN IMMEDIATE")
            try:
                cur = db.execute(
                    "INSERT OR IGNORE INTO outbox (msg_id, line) VALUES (?, ?)", (msg_id, line)
                )
                if cur.rowcount:
                    self._bytes += len(line)
                    self.stats.put += 1
                dropped = self._trim(db)
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
        if dropped:
            log.warning(
                "outbox full (%d bytes max): dropped the %d oldest messages (%d dropped in all)",
                self.max_bytes,
                dropped,
                self.stats.dropped_total,
            )

    def _trim(self, db: sqlite3.Connection) -> int:
        dropped = 0
        while self._bytes > self.max_bytes:
            row = db.execute("SELECT seq, LENGTH(line) FROM outbox ORDER BY seq LIMIT 1").fetchone()
            if row is None:
                self._bytes = 0
                break
            db.execute("DELETE FROM outbox WHERE seq = ?", (row[0],))
            self._bytes -= int(row[1])
            dropped += 1
        if dropped:
            self.stats.dropped += dropped
            self.stats.dropped_total += dropped
            db.execute(
                "INSERT INTO meta (key, value) VALUES ('dropped', ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (self.stats.dropped_total,),
            )
        return dropped

    def peek(self, n: int, after_seq: int = 0) -> list[OutboxEntry]:
        """The oldest ``n`` entries with ``seq > after_seq``, oldest first."""
        rows = (
            self._db()
            .execute(
                "SELECT seq, msg_id, line FROM outbox WHERE seq > ? ORDER BY seq LIMIT ?",
                (after_seq, n),
            )
            .fetchall()
        )
        return [OutboxEntry(int(s), str(m), bytes(b)) for s, m, b in rows]

    def remove(self, msg_ids: Sequence[str]) -> int:
        """Delete the entries of ``msg_ids`` (acknowledged); returns how many were there."""
        if not msg_ids:
            return 0
        db = self._db()
        removed = 0
        with self._lock:
            db.execute("BEGIN IMMEDIATE")
            try:
                for mid in msg_ids:
                    row = db.execute(
                        "DELETE FROM outbox WHERE msg_id = ? RETURNING LENGTH(line)", (mid,)
                    ).fetchone()
                    if row is not None:
                        removed += 1
                        self._bytes -= int(row[0])
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
        self.stats.removed += removed
        return removed

    def close(self) -> None:
        """Close this thread's connection (others close when their thread ends)."""
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None
