"""Session logs written live: ``haskond record`` and the daemon's ``--record``.

[IO] A :class:`~haskond.serialio.SerialReader` and (with an interface) a scanner thread put
events on one queue; this thread writes them through a
:class:`~haskond.sessionlog.SessionWriter` (one flushed line per record). The header is
written once the serial port is open, so a header on disk means bytes are being recorded.
Ends on SIGINT/SIGTERM, ``duration_s`` or a ``stop`` event, then drains the queue.
:class:`RotatingRecorder` is the daemon's log of the events it consumed, rotated by size.
"""

from __future__ import annotations

import datetime
import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from haskond import __version__
from haskond.events import DskBytes, Event, IwText
from haskond.odometry import DEFAULT_GEOMETRY, RobotGeometry
from haskond.serialio import DEFAULT_BAUD, LinkStats, SerialReader
from haskond.sessionlog import SessionWriter

log = logging.getLogger(__name__)

QUEUE_SIZE = 4096  # chunks; at 115200 baud a full queue is minutes of data


@dataclass(slots=True)
class RecordStats:
    """What a recording wrote."""

    records: int = 0
    dsk_bytes: int = 0
    scans: int = 0  # iw runs logged (failed ones included: they carry rc and stderr)
    scan_errors: int = 0  # scanner raised instead of returning an IwText
    clamped: int = 0  # timestamps raised to keep the log monotonic
    duration_s: float = 0.0
    link: LinkStats = field(default_factory=LinkStats)


def _scan_loop(
    scanner: Any,
    out: queue.Queue[Event],
    interval_s: float,
    stop: threading.Event,
    stats: RecordStats,
) -> None:
    """Run ``scanner.capture()`` every ``interval_s`` until ``stop``; enqueue each IwText."""
    while not stop.is_set():
        try:
            event = scanner.capture()
        except Exception:  # a broken scanner must not end the recording
            stats.scan_errors += 1
            log.exception("scanner failed")
        else:
            if isinstance(event, IwText):
                out.put(event)
        stop.wait(interval_s)


def record(
    port: str,
    out_path: str | Path,
    *,
    baudrate: int = DEFAULT_BAUD,
    iface: str | None = None,
    scan_interval_s: float = 5.0,
    duration_s: float | None = None,
    note: str | None = None,
    geometry: RobotGeometry = DEFAULT_GEOMETRY,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    scanner: Any = None,
    reader_options: dict[str, Any] | None = None,
) -> RecordStats:
    """Record a session to ``out_path`` until a signal, ``duration_s`` or ``stop`` is set.

    Raises ``DskLinkError`` when the port cannot be opened at the start (a later unplug is
    survived), ``OSError`` when the file cannot be written. SIGINT/SIGTERM handlers are
    installed only when called from the main thread (and restored afterwards). ``scanner``:
    an object with ``capture() -> IwText``; by default ``haskond.scanner.Scanner(iface)``.
    """
    stop = stop or threading.Event()
    stats = RecordStats()
    events: queue.Queue[Event] = queue.Queue(maxsize=QUEUE_SIZE)
    reader = SerialReader(port, queue=events, baudrate=baudrate, **(reader_options or {}))
    restore = _install_signal_handlers(stop)
    scan_thread: threading.Thread | None = None
    try:
        reader.start(require_open=True)  # before the file: a wrong port must not truncate it
        with open(out_path, "w", encoding="utf-8", newline="\n") as f:
            created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
            meta: dict[str, Any] = {
                "note": note or "",
                "serial": port,
                "baud": baudrate,
                "iface": iface or "",
                "scan_interval_s": scan_interval_s if iface else None,
                "clock": "monotonic",
                "writer": f"haskond {__version__}",
            }
            writer = SessionWriter(f, geometry, created, meta)
            if iface:
                if scanner is None:
                    from haskond.scanner import Scanner  # lazy: only record --iface needs iw

                    scanner = Scanner(iface)
                scan_thread = threading.Thread(
                    target=_scan_loop,
                    args=(scanner, events, scan_interval_s, stop, stats),
                    name=f"scanner {iface}",
                    daemon=True,
                )
                scan_thread.start()
            log.info("recording %s to %s", port, out_path)
            start = clock()
            deadline = None if duration_s is None else start + duration_s
            try:
                while not stop.is_set():
                    wait_s = 0.2 if deadline is None else min(0.2, deadline - clock())
                    if wait_s <= 0:
                        break
                    try:
                        event = events.get(timeout=wait_s)
                    except queue.Empty:
                        continue
                    _write(writer, event, stats)
            finally:
                stop.set()
                reader.stop()
                if scan_thread is not None:
                    scan_thread.join(timeout=10.0)  # an iw scan can take a few seconds
                while True:  # drain what the threads delivered before they stopped
                    try:
                        _write(writer, events.get_nowait(), stats)
                    except queue.Empty:
                        break
                stats.duration_s = clock() - start
                stats.clamped = writer.stats.clamped
    finally:
        stop.set()
        reader.stop()
        restore()
        stats.link = reader.snapshot()
    return stats


def _write(writer: SessionWriter, event: Event, stats: RecordStats) -> None:
    written = writer.write(event)
    stats.records += 1
    if isinstance(written, IwText):
        stats.scans += 1
    elif isinstance(written, DskBytes):
        stats.dsk_bytes += len(written.data)


def _install_signal_handlers(stop: threading.Event) -> Callable[[], None]:
    """Make SIGINT/SIGTERM set ``stop`` (main thread only); returns the undo function."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


class RotatingRecorder:
    """Session log of the consumed events, rotated by size: ``FILE``, ``FILE.1`` ... ``FILE.keep``.

    Each file is a complete session log (its own header, the same ``meta`` plus ``part``).
    A non-empty ``FILE`` from an earlier run is shifted to ``FILE.1`` first: never truncated.
    :meth:`write` returns the event as written (a timestamp may be raised to keep the log
    monotonic): the core consumes exactly that, so a replay gives the same poses.
    """

    def __init__(
        self,
        path: str | Path,
        geometry: RobotGeometry,
        meta: Mapping[str, Any],
        *,
        max_bytes: int,
        keep: int,
        created: Callable[[], str],
    ) -> None:
        self.path = Path(path)
        self.geometry = geometry
        self.meta = dict(meta)
        self.max_bytes = max_bytes
        self.keep = keep
        self._created = created
        self.part = 0
        self.rotations = 0
        self._f: IO[str] | None = None
        self._writer: SessionWriter | None = None
        if self.path.exists() and self.path.stat().st_size > 0:
            self._shift()  # a previous run's log: kept as FILE.1, never truncated
        self._open()

    def _open(self) -> None:
        self._f = open(self.path, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._writer = SessionWriter(
            self._f, self.geometry, self._created(), {**self.meta, "part": self.part}
        )

    def write(self, event: Event) -> Event:
        """Append ``event``; rotate when the file has reached ``max_bytes``."""
        assert self._writer is not None and self._f is not None
        written = self._writer.write(event)
        if self._f.tell() >= self.max_bytes:
            self.rotate()
        return written

    def rotate(self) -> None:
        """Close the current file, shift the old ones up by one, start a new file."""
        self.close()
        self._shift()
        self.part += 1
        self.rotations += 1
        self._open()

    def _shift(self) -> None:
        """``FILE.k`` -> ``FILE.k+1`` (the one beyond ``keep`` dropped), ``FILE`` -> ``FILE.1``."""
        for k in range(self.keep - 1, 0, -1):
            src = self.path.with_name(f"{self.path.name}.{k}")
            if src.exists():
                os.replace(src, self.path.with_name(f"{self.path.name}.{k + 1}"))
        os.replace(self.path, self.path.with_name(f"{self.path.name}.1"))

    def close(self) -> None:
        """Close the current file (idempotent)."""
        if self._f is not None:
            self._f.close()
        self._f = None
        self._writer = None
