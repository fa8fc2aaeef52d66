"""The serial link to the DSK: a reader thread that survives unplug and replug.

[IO] Real pyserial (``serial.serial_for_url``, so ``loop://`` and ``socket://`` URLs work
too). The thread reads with a short timeout and hands each chunk, stamped with
``clock()``, to a callback or a bounded queue, as ``haskond.events.DskBytes``.

When the device goes away it closes the port, logs once, and retries opening the same path
with capped exponential backoff until the device is back; then it goes on delivering,
without a restart of the daemon. "Gone" is any of:

* a read or open error (an unplugged USB adapter, a pty whose master closed);
* the path now names a different device node (a udev ``by-id`` symlink re-pointed to a new
  ``/dev/ttyUSBn``), checked while the line is silent;
* no byte at all for ``silence_timeout_s`` (default 3 s; the DSK sends frames continuously,
  moving or not, so a silent line is a dead link). Reopening is safe for the data path;
  note it toggles DTR, which resets some boards: the odometry treats that as a DSK restart.
  ``None`` disables this check.

pyserial's ``open()`` flushes the input queue; this reader keeps it (``flush_on_open=False``,
the default), so what a replugged device sent between its node appearing and the reopen is
still read. A real USB adapter buffers nothing while its port is closed, so this costs no
stale data there; on ptys and virtual ports it means no frame sent after a replug is lost.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from queue import Full, Queue
from typing import Any

import serial

from haskond.errors import DskLinkError
from haskond.events import DskBytes

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115200


@dataclass(slots=True)
class LinkStats:
    """Counters of a :class:`SerialReader` (written by its thread; read a :meth:`snapshot`)."""

    connects: int = 0  # successful opens (the first one included)
    reconnects: int = 0  # successful opens after a loss
    disconnects: int = 0  # times the link was declared lost
    open_failures: int = 0  # failed open attempts
    errors: int = 0  # read errors (each one also a disconnect)
    silence_timeouts: int = 0  # disconnects because the line was silent too long
    path_changes: int = 0  # disconnects because the path names a new device
    bytes: int = 0  # bytes delivered
    chunks: int = 0  # chunks delivered
    dropped_chunks: int = 0  # chunks lost to a full queue
    dropped_bytes: int = 0


class SerialReader:
    """Reads the DSK serial port in a thread; delivers ``DskBytes(clock(), chunk)``.

    Exactly one of ``on_bytes`` (called in the reader thread: it must only hand off) or
    ``queue`` may be given; with neither, the reader makes a bounded ``queue.Queue`` of
    ``queue_size`` chunks, exposed as :attr:`queue`. A full queue drops the chunk and counts
    it (the reader never blocks on a slow consumer). 8N1, no flow control.
    """

    def __init__(
        self,
        port: str,
        on_bytes: Callable[[DskBytes], None] | None = None,
        *,
        queue: Queue[DskBytes] | None = None,
        queue_size: int = 1024,
        baudrate: int = DEFAULT_BAUD,
        read_timeout_s: float = 0.05,
        silence_timeout_s: float | None = 3.0,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 5.0,
        path_check_interval_s: float = 0.5,
        chunk_size: int = 4096,
        clock: Callable[[], float] = time.monotonic,
        exclusive: bool = True,
        flush_on_open: bool = False,
        coalesce_s: float = 0.0,
    ) -> None:
        if on_bytes is not None and queue is not None:
            raise ValueError("give on_bytes or queue, not both")
        if baudrate <= 0 or read_timeout_s <= 0 or backoff_initial_s <= 0:
            raise DskLinkError(f"bad serial settings for {port}: baud {baudrate}")
        self.port = port
        self.baudrate = baudrate
        self.read_timeout_s = read_timeout_s
        self.silence_timeout_s = silence_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = max(backoff_max_s, backoff_initial_s)
        self.path_check_interval_s = path_check_interval_s
        self.chunk_size = chunk_size
        self.exclusive = exclusive
        self.flush_on_open = flush_on_open
        self.coalesce_s = coalesce_s
        self._clock = clock
        self.queue: Queue[DskBytes] | None
        if on_bytes is None:
            self.queue = queue if queue is not None else _new_queue(queue_size)
        else:
            self.queue = None
        self._on_bytes = on_bytes
        self.stats = LinkStats()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._ser: Any = None
        self._node: tuple[int, int] | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # -- public ----------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Whether the port is open right now."""
        return self._connected.is_set()

    @property
    def running(self) -> bool:
        """Whether the reader thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def snapshot(self) -> LinkStats:
        """A copy of the counters."""
        return replace(self.stats)

    def start(self, require_open: bool = False) -> SerialReader:
        """Start the reader thread (returns ``self``).

        ``require_open``: open the port now, in the caller's thread, and raise
        ``DskLinkError`` if that fails (a wrong path at start-up is a configuration error);
        otherwise the thread keeps trying in the background.
        """
        if self._thread is not None:
            raise RuntimeError("SerialReader already started")
        if require_open:
            self._install(self._open())
        self._thread = threading.Thread(
            target=self._run, name=f"dsk-reader {self.port}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the port; waits up to ``timeout_s`` for the thread."""
        self._stop.set()
        with self._lock:
            ser = self._ser
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.cancel_read()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._close()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until the port is open (or ``timeout_s`` passes); returns whether it is."""
        return self._connected.wait(timeout_s)

    def __enter__(self) -> SerialReader:
        return self if self._thread is not None else self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- boundary: pyserial errors become DskLinkError here ---------------------------------

    def _open(self) -> Any:
        settings: dict[str, Any] = {
            "baudrate": self.baudrate,
            "bytesize": serial.EIGHTBITS,
            "parity": serial.PARITY_NONE,
            "stopbits": serial.STOPBITS_ONE,
            "timeout": self.read_timeout_s,
            "exclusive": self.exclusive,
        }
        try:
            if "://" in self.port or self.flush_on_open:
                return serial.serial_for_url(self.port, **settings)
            return _KeepInputSerial(self.port, **settings)
        except (serial.SerialException, OSError, ValueError) as err:
            raise DskLinkError(f"cannot open DSK port {self.port}: {err}") from err

    def _read(self, ser: Any) -> bytes:
        try:
            data: bytes = ser.read(1)  # waits up to read_timeout_s for the first byte
            if data:
                if self.coalesce_s > 0.0:  # let the frames behind it arrive: fewer, larger chunks
                    self._stop.wait(self.coalesce_s)
                waiting = ser.in_waiting
                if waiting:
                    data += ser.read(min(waiting, self.chunk_size))
            return data
        except (serial.SerialException, OSError, ValueError, TypeError) as err:
            # TypeError/ValueError: pyserial raises them when the port is closed under a read.
            raise DskLinkError(f"read failed on DSK port {self.port}: {err}") from err

    # -- thread --------------------------------------------------------------------------

    def _install(self, ser: Any) -> None:
        with self._lock:
            self._ser = ser
        self._node = _device_node(ser)
        self.stats.connects += 1
        self._connected.set()

    def _close(self) -> None:
        self._connected.clear()
        with self._lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _run(self) -> None:
        delay = self.backoff_initial_s
        lost = False  # a loss was logged; the next successful open is a reconnect
        attempts = 0
        while not self._stop.is_set():
            if self._ser is None:
                try:
                    ser = self._open()
                except DskLinkError as err:
                    self.stats.open_failures += 1
                    attempts += 1
                    if not lost:
                        lost = True
                        log.warning("%s; retrying, backoff up to %.1f s", err, self.backoff_max_s)
                    else:
                        log.debug("%s (attempt %d)", err, attempts)
                    self._stop.wait(delay)
                    delay = min(delay * 2.0, self.backoff_max_s)
                    continue
                if self._stop.is_set():
                    with contextlib.suppress(Exception):
                        ser.close()
                    break
                self._install(ser)
                if lost:
                    self.stats.reconnects += 1
                    log.warning("DSK port %s back after %d failed opens", self.port, attempts)
                lost, attempts = False, 0
            reason, got_data = self._pump()
            self._close()
            if reason is None:  # stopped
                break
            self.stats.disconnects += 1
            lost = True
            log.warning("DSK link lost on %s: %s; reconnecting", self.port, reason)
            if got_data:  # a healthy connection: start the backoff afresh
                delay = self.backoff_initial_s
            # Even the first reopen waits: a flapping device must not spin this loop.
            self._stop.wait(delay)
            delay = min(delay * 2.0, self.backoff_max_s)

    def _pump(self) -> tuple[str | None, bool]:
        """Read and deliver until the link is lost or a stop.

        Returns ``(why the link was declared lost or None when stopped, whether any byte came)``.
        """
        ser = self._ser
        got_data = False
        last_data = self._clock()
        last_check = last_data
        while not self._stop.is_set():
            try:
                data = self._read(ser)
            except DskLinkError as err:
                if self._stop.is_set():
                    break
                self.stats.errors += 1
                return str(err.__cause__ or err), got_data
            now = self._clock()
            if data:
                got_data = True
                last_data = now
                self._deliver(DskBytes(now, data))
                continue
            silent_s = now - last_data
            if self.silence_timeout_s is not None and silent_s >= self.silence_timeout_s:
                self.stats.silence_timeouts += 1
                return f"no data for {silent_s:.1f} s", got_data
            if now - last_check >= self.path_check_interval_s:
                last_check = now
                if self._node is not None and _path_node(self.port) != self._node:
                    self.stats.path_changes += 1
                    return "the path now names another device (or none)", got_data
        return None, got_data

    def _deliver(self, event: DskBytes) -> None:
        st = self.stats
        if self._on_bytes is not None:
            self._on_bytes(event)
        else:
            assert self.queue is not None
            try:
                self.queue.put_nowait(event)
            except Full:
                st.dropped_chunks += 1
                st.dropped_bytes += len(event.data)
                if st.dropped_chunks == 1 or st.dropped_chunks % 1000 == 0:
                    log.warning("DSK queue full: %d chunks dropped so far", st.dropped_chunks)
                return
        st.chunks += 1
        st.bytes += len(event.data)


class _KeepInputSerial(serial.Serial):
    """pyserial's ``Serial`` minus the input flush inside ``open()`` (see the module doc).

    Only the flush that ``open()`` itself does is skipped; ``reset_input_buffer()`` still
    works. On a platform whose ``open()`` does not call ``_reset_input_buffer`` this is the
    plain ``Serial``.
    """

    _opening = False

    def open(self) -> None:
        self._opening = True
        try:
            super().open()
        finally:
            self._opening = False

    def _reset_input_buffer(self) -> None:
        if not self._opening:
            super()._reset_input_buffer()


def _new_queue(size: int) -> Queue[DskBytes]:
    return Queue(maxsize=size)


def _device_node(ser: Any) -> tuple[int, int] | None:
    """``(st_rdev, st_ino)`` of the open port, or None when it is no file (a URL)."""
    try:
        st = os.fstat(ser.fileno())
    except (AttributeError, OSError, ValueError, serial.SerialException):
        return None
    return (st.st_rdev, st.st_ino)


def _path_node(path: str) -> tuple[int, int] | None:
    """``(st_rdev, st_ino)`` of what ``path`` names now (symlinks followed), None if nothing."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_rdev, st.st_ino)
