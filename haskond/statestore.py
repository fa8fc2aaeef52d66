"""The daemon's state directory: the persisted pose, written atomically off the core loop.

[IO] :func:`write_atomic` (temp file, fsync, rename, fsync the directory), :func:`read_saved`
and :class:`StateWriter`, the one thread that writes ``pose.json`` (``docs/daemon.md``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import os
import threading
from pathlib import Path
from typing import Protocol

from haskond import jsontext
from haskond.messages import MessageError, SavedPose, decode_saved, encode_saved
from haskond.service import release_memory

log = logging.getLogger(__name__)

STATE_FILE = "pose.json"
_WRITES = itertools.count()
INITIALPOSE_FILE = "initialpose.json"
"""The last initial pose applied (its payload's SHA-256 and when): a retained copy of it
that the broker sends again on a restart or a reconnect is not applied twice."""


class PersistCounters(Protocol):
    """Where :class:`StateWriter` counts (the daemon's stats)."""

    persisted: int
    persist_failures: int


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text``: temp file in the same directory, fsync, rename, fsync
    the directory. A crash leaves the old or the new file, never a torn one."""
    # one temp name per write: two writers (or a writer the caller gave up waiting for)
    # must never rename each other's file away
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{next(_WRITES)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def read_saved(path: Path) -> SavedPose | None:
    """The persisted pose, or None when absent or unreadable (logged)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as err:
        log.warning("cannot read the saved pose %s: %s", path, err)
        return None
    try:
        return decode_saved(text)
    except MessageError as err:
        log.warning("ignoring the saved pose %s: %s", path, err)
        return None


def read_applied_initialpose(state_dir: Path) -> str | None:
    """The SHA-256 (hex) of the last initial pose applied, or None (absent or unreadable)."""
    try:
        doc = jsontext.decode((state_dir / INITIALPOSE_FILE).read_bytes())
    except FileNotFoundError:
        return None
    except (OSError, jsontext.JsonTextError) as err:
        log.warning("ignoring %s: %s", state_dir / INITIALPOSE_FILE, err)
        return None
    sha = doc.get("sha256") if isinstance(doc, dict) else None
    return sha if isinstance(sha, str) else None


def write_applied_initialpose(state_dir: Path, sha256: str, wall_s: float) -> bool:
    """Remember the initial pose just applied; False (logged) when the state dir is not
    writable: a retained copy may then be applied once more after a restart."""
    try:
        state_dir.mkdir(parents=True, exist_ok=True)
        doc = {"sha256": sha256, "wall_s": wall_s}
        write_atomic(state_dir / INITIALPOSE_FILE, json.dumps(doc) + "\n")
    except OSError as err:
        log.warning("cannot remember the applied initial pose in %s: %s", state_dir, err)
        return False
    return True


RELOAD_REQUEST_FILE = "reload-request"
"""Written by ``systemctl reload``'s helper before SIGHUP: ``{"nonce": "<hex>"}``."""
RELOAD_RESULT_FILE = "reload.json"
"""The daemon's answer once the reload's load ends: nonce, ok, detail, t, pid."""
_HEX = frozenset("0123456789abcdefABCDEF")


def read_reload_nonce(state_dir: Path) -> str | None:
    """The nonce of ``reload-request``, or None (absent, unreadable or not hex)."""
    try:
        doc = jsontext.decode((state_dir / RELOAD_REQUEST_FILE).read_bytes())
    except (OSError, jsontext.JsonTextError):
        return None
    nonce = doc.get("nonce") if isinstance(doc, dict) else None
    if isinstance(nonce, str) and 0 < len(nonce) <= 128 and set(nonce) <= _HEX:
        return nonce
    return None


def write_reload_result(
    state_dir: Path, nonce: str | None, ok: bool, detail: str, t: float, pid: int
) -> None:
    """``reload.json``, atomically; a failure to write it is logged (the reload stands)."""
    doc = {"nonce": nonce, "ok": ok, "detail": " ".join(detail.split()), "t": t, "pid": pid}
    try:
        state_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(state_dir / RELOAD_RESULT_FILE, json.dumps(doc) + "\n")
    except OSError as err:
        log.warning("cannot write %s: %s", state_dir / RELOAD_RESULT_FILE, err)


class StateWriter:
    """The one writer of the persisted pose: its own thread (newest wins), then trims the heap.

    The core loop only hands over a :class:`SavedPose`: an fsync on a slow SD card must not
    delay the poses. At shutdown :meth:`close` hands the final pose to the same thread, so
    no two writes of ``pose.json`` ever run at once.
    """

    def __init__(self, stats: PersistCounters) -> None:
        self._stats = stats
        self._lock = threading.Lock()
        self._job: tuple[Path, SavedPose] | None = None
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    def submit(self, state_dir: Path, saved: SavedPose) -> None:
        """Queue ``saved`` for ``state_dir`` (replacing an unwritten one)."""
        with self._lock:
            self._job = (state_dir, saved)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="state-writer", daemon=True)
                self._thread.start()
        self._wake.set()

    def close(self, final: tuple[Path, SavedPose] | None, timeout_s: float = 2.0) -> bool:
        """Write ``final`` (replacing an unwritten job) and stop; True when all is written
        within ``timeout_s`` (else the write goes on in the thread until the process ends)."""
        with self._lock:
            if final is not None:
                self._job = final
            thread = self._thread
            self._closing.set()
        if thread is None:
            job, self._job = self._job, None
            if job is not None:
                self._write(*job)
            return True
        self._wake.set()
        thread.join(timeout_s)
        return not thread.is_alive()

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            while True:
                with self._lock:  # close() sets the final job and the flag under it too
                    job, self._job = self._job, None
                    closing = self._closing.is_set()
                if job is None:
                    if closing:
                        return
                    break
                self._write(*job)
                release_memory()

    def _write(self, state_dir: Path, saved: SavedPose) -> None:
        try:
            state_dir.mkdir(parents=True, exist_ok=True)
            write_atomic(state_dir / STATE_FILE, encode_saved(saved))
        except OSError as err:
            self._stats.persist_failures += 1
            if self._stats.persist_failures == 1:
                log.warning("cannot persist the pose in %s: %s", state_dir, err)
            return
        self._stats.persisted += 1
