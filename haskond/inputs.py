"""The daemon's inputs: the DSK reader and the WiFi scanner, each in its own thread.

[IO] Both put timestamped raw events (``DskBytes``, ``IwText``) on the core loop's bounded
queue (``docs/daemon.md``). :class:`ScanThread` runs ``iw`` every interval and knows its
state (``starting``, ``ok`` or the failure kind), logged once when it changes.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from haskond.config import Config
from haskond.errors import ScanError
from haskond.events import Event
from haskond.serialio import LinkStats, SerialReader
from haskond.wifi import ScanNotPermitted, raise_for_run

log = logging.getLogger(__name__)

SERIAL_COALESCE_S = 0.04
"""The serial reader gathers bytes for this long after the first one (two DSK frames at 50
Hz): half as many events for the core, each stamped when its last byte was read."""


class ScanCounters(Protocol):
    """Where :class:`ScanThread` counts its own bugs (the daemon's stats)."""

    scan_thread_errors: int


class ScanThread:
    """Runs ``iw`` every interval; hands the raw ``IwText`` to ``put``. Knows its state."""

    def __init__(self, cfg: Config, put: Callable[[Event], bool], stats: ScanCounters) -> None:
        from haskond.scanner import Scanner  # lazy: only with an interface

        self._make = lambda mode: Scanner(
            cfg.wifi.iface, mode=mode, iw=cfg.wifi.iw, timeout_s=cfg.wifi.timeout_s
        )
        self.scanner = self._make(cfg.wifi.mode)
        self.interval_s = cfg.wifi.scan_interval_s
        self._put = put
        self._stats = stats
        self.state = "starting"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"scanner {cfg.wifi.iface}")
        self._thread.daemon = True

    def start(self) -> None:
        """Start the thread (the first scan at once)."""
        self._thread.start()

    def stop(self, timeout_s: float) -> None:
        """Tell the thread to stop; wait at most ``timeout_s`` (a running iw is not waited for)."""
        self._stop.set()
        self._thread.join(timeout_s)

    def _set_state(self, state: str, detail: str) -> None:
        if state != self.state:
            if state == "ok" and self.state == "starting":
                log.info("WiFi scans on %s work", self.scanner.iface)
            elif state == "ok":
                log.warning("WiFi scans on %s work again", self.scanner.iface)
            else:
                log.warning("WiFi scan on %s failing (%s): %s", self.scanner.iface, state, detail)
        self.state = state

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                run = self.scanner.capture()
            except ScanError as err:
                if self._stop.is_set():
                    break
                self._set_state(type(err).__name__, str(err))
            except Exception as err:  # a bug in a thread must not go silent
                self._stats.scan_thread_errors += 1
                log.exception("scanner thread error")
                self._set_state("error", str(err))
            else:
                if self._stop.is_set():
                    break  # stopping: an iw that SIGTERM killed is not a scan failure
                self._put(run)
                try:
                    raise_for_run(run)
                    self._set_state("ok", "")
                except ScanNotPermitted as err:
                    self._set_state("not_permitted", str(err))
                    if self.scanner.mode == "trigger":
                        log.warning(
                            "iw may not trigger scans on %s (needs CAP_NET_ADMIN); using "
                            "'scan dump' (cached results) from now on",
                            self.scanner.iface,
                        )
                        self.scanner = self._make("dump")
                except ScanError as err:
                    self._set_state(type(err).__name__, str(err))
            now = time.monotonic()
            next_t = max(next_t + self.interval_s, now)
            self._stop.wait(next_t - now)


class Inputs:
    """The DSK reader and (with ``wifi.iface``) the scanner, feeding one queue."""

    def __init__(
        self,
        cfg: Config,
        events: queue.Queue[Any],
        put: Callable[[Event], bool],
        stats: ScanCounters,
    ) -> None:
        self._cfg = cfg
        self._events = events
        self._put = put
        self._stats = stats
        self.reader: SerialReader | None = None
        self.scan_thread: ScanThread | None = None

    def start(self) -> None:
        """Open the serial reader (a missing port is retried by it) and start the scanner."""
        cfg = self._cfg
        self.reader = SerialReader(
            cfg.serial.port,
            queue=self._events,
            baudrate=cfg.serial.baud,
            silence_timeout_s=cfg.serial.silence_timeout_s,
            coalesce_s=SERIAL_COALESCE_S,
        )
        self.reader.start()
        if cfg.wifi.iface:
            self.scan_thread = ScanThread(cfg, self._put, self._stats)
            self.scan_thread.start()

    def stop(self) -> None:
        """Stop both threads (the port closed; a running iw child is left to finish)."""
        if self.reader is not None:
            self.reader.stop(timeout_s=0.5)
        if self.scan_thread is not None:
            self.scan_thread.stop(timeout_s=0.3)  # a running iw may outlive us; it is harmless

    def states(self) -> dict[str, str]:
        """``serial`` ok/down and ``wifi`` off/starting/ok/<failure kind> for the status."""
        serial_state = "ok" if self.reader is not None and self.reader.connected else "down"
        wifi = "off" if self.scan_thread is None else self.scan_thread.state
        return {"serial": serial_state, "wifi": wifi}

    @property
    def dropped_chunks(self) -> int:
        """DSK chunks the reader lost to a full queue."""
        return self.reader.stats.dropped_chunks if self.reader is not None else 0

    def link_snapshot(self) -> LinkStats | None:
        """The serial link's counters (None before the start)."""
        return self.reader.snapshot() if self.reader is not None else None
