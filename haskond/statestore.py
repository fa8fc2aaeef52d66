"""The daemon's state directory: the persisted pose, written atomically off the core loop.

[IO] :func:`write_atomic` (temp file, fsync, rename, fsync the directory), :func:`read_saved`
and :class:`StateWriter`, the one thread that writes ``pose.json`` (``docs/daemon.md``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from pathlib import Path
from typing import Protocol

from haskond.messages import MessageError, SavedPose, decode_saved, encode_saved
from haskond.service import release_memory

log = logging.getLogger(__name__)

STATE_FILE = "pose.json"


class PersistCounters(Protocol):
    """Where :class:`StateWriter` counts (the daemon's stats)."""

    persisted: int
    persist_failures: int


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text``: temp file in the same directory, fsync, rename, fsync
    the directory. A crash leaves the old or the new file, never a torn one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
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


class StateWriter:
    """Writes the persisted pose in its own thread (newest wins), then trims the heap.

    The core loop only hands over a :class:`SavedPose`: an fsync on a slow SD card must not
    delay the poses.
    """

    def __init__(self, stats: PersistCounters) -> None:
        self._stats = stats
        self._lock = threading.Lock()
        self._job: tuple[Path, SavedPose] | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def submit(self, state_dir: Path, saved: SavedPose, *, wait: bool = False) -> None:
        """Queue ``saved`` for ``state_dir`` (replacing an unwritten one); ``wait``: write now."""
        if wait:
            self._write(state_dir, saved)
            return
        with self._lock:
            self._job = (state_dir, saved)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="state-writer", daemon=True)
            self._thread.start()
        self._wake.set()

    def stop(self) -> None:
        """Stop the thread (an unwritten job is dropped: the caller writes the final one)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(0.5)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                job, self._job = self._job, None
            if job is not None and not self._stop.is_set():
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
