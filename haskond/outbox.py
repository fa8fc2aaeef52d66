"""The durable outbox: encoded KONSENS message lines in SQLite (WAL) until KONSENS acks them.

[IO] thin shell over ``sqlite3``; one implementation for SensDug's agent and haskond's
contributions (``haskond.contrib``). A line is committed with ``synchronous=FULL`` before it
is sent, and deleted only after its ``ok`` ack (or a do-not-resend error), so a crash or
reboot loses nothing that was put and a resend after a lost ack is deduplicated by
KONSENS. The outbox is bounded: when the lines exceed ``max_bytes``, the oldest are
dropped, counted (``stats.dropped``, also persisted) and logged. One connection per
thread: the producer (SensDug's scan loop, haskond's contribution room) puts, the sender
thread (:mod:`haskond.konsensclient`) peeks and removes.

A full disk is a state, not an error (``docs/konsens-protocol.md``, "Full disk"): on
SQLITE_FULL the outbox logs once, gives up its reserve file (``RESERVE_BYTES`` kept free
beside the database for this moment), caps itself at what it holds and drops the oldest
lines to make room for new ones (counted in ``stats.dropped``). A line that still does not
fit is not queued (``put`` returns False; ``stats.lost``). An ack whose delete cannot be
written is remembered in memory (not resent, not counted as queued) and deleted at the
next write. With space back (the reserve can be written again) the state ends. Every
other SQLite failure is raised as :class:`OutboxError`.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import sqlite3
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

__all__ = ["RESERVE_BYTES", "Outbox", "OutboxEntry", "OutboxError", "OutboxStats"]

log = logging.getLogger(__name__)

# Kept free beside the database (a file of zeros) and given up when the disk fills, so
# that dropping old lines and deleting acked ones can still be written: SQLite needs disk
# space even to delete. 4 of the largest lines (64 KiB) with their WAL frames.
RESERVE_BYTES = 256 * 1024
# The WAL is checkpointed every this many pages (4 KiB): a small WAL is re-used from its
# start, so that writes on a full disk need no new space (SQLite's default, 1000 pages =
# 4 MB, would outgrow a small state partition before the first checkpoint).
WAL_AUTOCHECKPOINT_PAGES = 16

_SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    msg_id TEXT NOT NULL UNIQUE,
    line BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
"""

T = TypeVar("T")


class OutboxError(OSError):
    """The outbox cannot be opened, read or written (other than a full disk, which is a
    state): the message names the file and SQLite's or the OS's reason."""


class _DiskFullError(Exception):
    pass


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
    dropped: int = 0  # oldest lines dropped: over max_bytes or, disk full, to make room
    dropped_total: int = 0
    lost: int = 0  # lines not queued: the disk was full even after dropping
    disk_full: int = 0  # times the disk-full state began


class Outbox:
    """The outbox at ``path`` (created with its directory), at most ``max_bytes`` of lines.

    Thread-safe: each thread gets its own SQLite connection; writes and size accounting
    are serialised under a lock. Raises :class:`OutboxError` when the directory or the
    database cannot be used (permissions, not a directory, corrupt file).
    """

    def __init__(self, path: Path | str, max_bytes: int = 100_000_000) -> None:
        self.path = Path(path)
        self.reserve_path = self.path.with_name(self.path.name + ".reserve")
        self.max_bytes = max_bytes
        self.stats = OutboxStats()
        self._local = threading.local()
        self._lock = threading.Lock()
        self._cap_bytes = max_bytes  # lower while the disk is full
        self._full = False
        self._acked: set[str] = set()  # acknowledged, delete not yet written (disk full)
        try:
            if self.path.parent.exists() and not self.path.parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "not a directory", str(self.path.parent))
            self.path.parent.mkdir(parents=True, exist_ok=True)
            db = self._db()
            db.executescript(_SCHEMA)
            row = db.execute(
                "SELECT COALESCE(SUM(LENGTH(line)), 0), COUNT(*) FROM outbox"
            ).fetchone()
            dropped = db.execute("SELECT value FROM meta WHERE key='dropped'").fetchone()
        except (OSError, sqlite3.Error) as err:
            self.close()
            raise OutboxError(f"cannot open the outbox {self.path}: {_reason(err)}") from err
        self._bytes = int(row[0])
        self._count = int(row[1])
        self.stats.dropped_total = int(dropped[0]) if dropped else 0
        if not self._make_reserve():
            self._enter_full("no room for its reserve file")
        if self._count:
            log.info(
                "outbox %s holds %d unacknowledged messages (%d bytes)",
                self.path,
                self._count,
                self._bytes,
            )

    def _db(self) -> sqlite3.Connection:
        db: sqlite3.Connection | None = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            try:
                # a new database gives freed pages back (incremental_vacuum); an old one
                # keeps its mode
                db.execute("PRAGMA auto_vacuum=INCREMENTAL")
                db.execute("PRAGMA journal_mode=WAL")
                # zeroing deleted lines only where it costs no extra page writes (a
                # delete must fit on a full disk); Debian's SQLite zeroes all by default
                db.execute("PRAGMA secure_delete=FAST")
                db.execute("PRAGMA synchronous=FULL")
                db.execute(f"PRAGMA wal_autocheckpoint={WAL_AUTOCHECKPOINT_PAGES}")
            except BaseException:
                db.close()
                raise
            self._local.db = db
        return db

    @property
    def size_bytes(self) -> int:
        """Bytes of lines held (acknowledged lines awaiting their delete included)."""
        return self._bytes

    @property
    def disk_full(self) -> bool:
        """True while the disk-full state lasts (see the module docstring)."""
        return self._full

    def __len__(self) -> int:
        """Lines still to send (acknowledged lines awaiting their delete left out)."""
        return self._count - len(self._acked)

    # ------------------------------------------------------------------ writing

    def _write(self, body: Callable[[sqlite3.Connection], T]) -> T:
        """``body`` in one immediate transaction; SQLITE_FULL -> _DiskFullError, any other
        failure -> OutboxError. Rolled back (when SQLite has not already) on failure."""
        db = self._db()
        try:
            db.execute("BEGIN IMMEDIATE")
            try:
                result = body(db)
                db.execute("COMMIT")
            except BaseException:
                if db.in_transaction:  # SQLite rolls back by itself on some errors
                    db.execute("ROLLBACK")
                raise
        except sqlite3.Error as err:
            if getattr(err, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL:
                raise _DiskFullError from err
            raise OutboxError(f"outbox {self.path}: {_reason(err)}") from err
        return result

    def put(self, msg_id: str, line: bytes) -> bool:
        """Queue ``line`` durably (committed on return); an ``msg_id`` already queued is
        ignored. Drops the oldest lines while over ``max_bytes`` (or, the disk full, to
        make room). False when the disk is full and the line could not be queued
        (counted in ``stats.lost``); OutboxError when SQLite fails otherwise."""
        if len(line) > self.max_bytes:
            raise ValueError(f"line of {len(line)} bytes exceeds the outbox ({self.max_bytes})")
        with self._lock:
            self._flush_acked()  # an acknowledged line makes room before an unsent one
            try:
                trim = self._write(lambda db: self._insert(db, msg_id, line))
            except _DiskFullError:
                self._enter_full("database or disk is full")
                # what fits is what is held: from now on new lines take the place of old
                self._cap_bytes = self._bytes
                try:
                    trim = self._write(lambda db: self._insert(db, msg_id, line))
                except _DiskFullError:
                    self.stats.lost += 1
                    log.debug("disk full: message %s not queued", msg_id)
                    return False
            if trim is None:  # already queued
                return True
            self._bytes, deleted = trim
            self._count += 1 - len(deleted)
            lost = [mid for mid in deleted if mid not in self._acked]
            self._acked.difference_update(deleted)
            self.stats.put += 1
            self.stats.dropped += len(lost)
            self.stats.dropped_total += len(lost)
            if self._full:
                self._try_leave_full()
        if lost:
            log.log(
                logging.DEBUG if self._full else logging.WARNING,
                "outbox full (%d bytes max): dropped the %d oldest messages (%d dropped in all)",
                self._cap_bytes,
                len(lost),
                self.stats.dropped_total,
            )
        return True

    def _insert(
        self, db: sqlite3.Connection, msg_id: str, line: bytes
    ) -> tuple[int, list[str]] | None:
        """Insert and trim inside a transaction: None when ``msg_id`` is already queued,
        else (bytes held after, msg_ids deleted). The caller updates the counters after
        the commit."""
        if db.execute("SELECT 1 FROM outbox WHERE msg_id = ?", (msg_id,)).fetchone():
            return None
        size = self._bytes + len(line)
        deleted: list[str] = []
        while size > self._cap_bytes:
            old = db.execute(
                "SELECT seq, msg_id, LENGTH(line) FROM outbox ORDER BY seq LIMIT 1"
            ).fetchone()
            if old is None:
                break
            db.execute("DELETE FROM outbox WHERE seq = ?", (old[0],))
            size -= int(old[2])
            deleted.append(str(old[1]))
        lost = sum(mid not in self._acked for mid in deleted)
        if lost:
            db.execute(
                "INSERT INTO meta (key, value) VALUES ('dropped', ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (self.stats.dropped_total + lost,),
            )
        db.execute("INSERT INTO outbox (msg_id, line) VALUES (?, ?)", (msg_id, line))
        return size, deleted

    def remove(self, msg_ids: Sequence[str]) -> int:
        """Delete the entries of ``msg_ids`` (acknowledged); returns how many were there.
        The disk full, they are kept in memory and deleted at the next write (neither
        resent by :meth:`peek` nor counted by ``len``)."""
        if not msg_ids:
            return 0
        with self._lock:
            queued = self._queued_ids(msg_ids) - self._acked
            self._acked |= queued
            self._flush_acked()
        self.stats.removed += len(queued)
        return len(queued)

    def _queued_ids(self, msg_ids: Sequence[str]) -> set[str]:
        db = self._db()
        try:
            return {
                mid
                for mid in set(msg_ids)
                if db.execute("SELECT 1 FROM outbox WHERE msg_id = ?", (mid,)).fetchone()
            }
        except sqlite3.Error as err:
            raise OutboxError(f"outbox {self.path}: {_reason(err)}") from err

    def _flush_acked(self) -> None:
        """Write the pending deletes (under the lock); on a full disk they wait."""
        if not self._acked:
            return
        ids = sorted(self._acked)

        def delete(db: sqlite3.Connection) -> tuple[int, int]:
            n = b = 0
            for mid in ids:
                row = db.execute(
                    "DELETE FROM outbox WHERE msg_id = ? RETURNING LENGTH(line)", (mid,)
                ).fetchone()
                if row is not None:
                    n += 1
                    b += int(row[0])
            return n, b

        try:
            n, b = self._write(delete)
        except _DiskFullError:
            self._enter_full("database or disk is full")
            return
        self._count -= n
        self._bytes -= b
        self._acked.clear()
        if self._full:
            self._reclaim()
            self._try_leave_full()

    # ------------------------------------------------------------------ disk full

    def _enter_full(self, why: str) -> None:
        if self._full:
            return
        self._full = True
        self.stats.disk_full += 1
        freed = self.reserve_path.exists()
        with contextlib.suppress(OSError):
            self.reserve_path.unlink()
        log.warning(
            "outbox %s: %s; keeping %d messages (%d bytes), dropping the oldest for new ones%s",
            self.path,
            why,
            self._count,
            self._bytes,
            f" ({RESERVE_BYTES} reserved bytes released)" if freed else "",
        )

    def _reclaim(self) -> None:
        """Give freed pages back to the file system (best effort, disk full only)."""
        try:
            db = self._db()
            db.executescript("PRAGMA incremental_vacuum;")  # to the end: execute() steps once
            db.execute("PRAGMA wal_checkpoint(PASSIVE)")
        except sqlite3.Error as err:
            log.debug("outbox: reclaiming space failed: %s", err)

    def _try_leave_full(self) -> None:
        """End the disk-full state once the reserve can be written again and as much
        space stays free beside it."""
        try:
            st = os.statvfs(self.path.parent)
        except OSError:
            return
        if st.f_bavail * st.f_frsize >= 2 * RESERVE_BYTES and self._make_reserve():
            self._full = False
            self._cap_bytes = self.max_bytes
            log.warning("outbox %s: disk space is back; %d messages queued", self.path, len(self))

    def _make_reserve(self) -> bool:
        """Write the reserve file (zeros, synced); False, leaving none, without room."""
        with contextlib.suppress(OSError):
            if self.reserve_path.stat().st_size == RESERVE_BYTES:
                return True
        try:
            fd = os.open(self.reserve_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                # written, not fallocate'd: every file system allocates written zeros
                block = bytes(64 * 1024)
                for _ in range(RESERVE_BYTES // len(block)):
                    os.write(fd, block)
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            with contextlib.suppress(OSError):
                self.reserve_path.unlink()
            return False
        return True

    # ------------------------------------------------------------------ reading

    def peek(self, n: int, after_seq: int = 0) -> list[OutboxEntry]:
        """The oldest ``n`` entries with ``seq > after_seq``, oldest first (acknowledged
        entries awaiting their delete left out)."""
        with self._lock:  # put() may change the set meanwhile (another thread)
            acked = set(self._acked)
        try:
            rows = (
                self._db()
                .execute(
                    "SELECT seq, msg_id, line FROM outbox WHERE seq > ? ORDER BY seq LIMIT ?",
                    (after_seq, n + len(acked)),
                )
                .fetchall()
            )
        except sqlite3.Error as err:
            raise OutboxError(f"outbox {self.path}: {_reason(err)}") from err
        entries = [OutboxEntry(int(s), str(m), bytes(b)) for s, m, b in rows if m not in acked]
        return entries[:n]

    def close(self) -> None:
        """Close this thread's connection (others close when their thread ends)."""
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None


def _reason(err: BaseException) -> str:
    """The OS's or SQLite's reason, without the exception's class name."""
    if isinstance(err, OSError) and err.strerror:
        return f"{err.filename}: {err.strerror}" if err.filename else err.strerror
    return str(err)
