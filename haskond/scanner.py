"""Run ``iw`` to scan for WiFi access points.

[IO] thin shell: subprocess (a list argv, never a shell) with a timeout. Parsing, error
mapping and filtering are the pure :mod:`haskond.wifi`. Policies (docs/iw-scan.md):

* busy (another scanner is running) or ``scan aborted!``: retry with capped exponential
  backoff through the injected ``sleep``, then raise :class:`~haskond.wifi.ScanBusy`;
* not permitted (no CAP_NET_ADMIN): log the fix once and use ``scan dump`` from then on;
* interface down / no such device / anything else: raise the typed error; the daemon
  calls again at its scan interval, so it recovers when the interface returns;
* empty output: an empty :class:`~haskond.wifi.Scan` ("no measurement"), not an error.
"""

from __future__ import annotations

import logging
import os
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

from haskond.events import IwText
from haskond.wifi import (
    InterfaceDown,
    IwNotFound,
    NoSuchDevice,
    Scan,
    ScanBusy,
    ScanError,
    ScanNotPermitted,
    ScanTimeout,
    parse_scan_stats,
    raise_for_run,
    to_scan,
)

__all__ = [
    "InterfaceDown",
    "IwNotFound",
    "IwScanner",
    "NoSuchDevice",
    "ScanBusy",
    "ScanError",
    "ScanNotPermitted",
    "ScanTimeout",
    "Scanner",
    "ScannerStats",
]

log = logging.getLogger(__name__)

Mode = Literal["trigger", "dump"]

_FIX = (
    "give the daemon CAP_NET_ADMIN: AmbientCapabilities=CAP_NET_ADMIN (with "
    "CapabilityBoundingSet=CAP_NET_ADMIN) in the [Service] section of its unit file, "
    "or run it as root"
)


@dataclass(slots=True)
class ScannerStats:
    """Counters of a :class:`Scanner` (for logs, ``STATUS=`` and tests)."""

    runs: int = 0  # iw processes started
    scans: int = 0  # scan() calls that returned a Scan
    empty: int = 0  # ... of which with no record left (no measurement)
    bss: int = 0  # records returned, summed over scans
    stale: int = 0  # records dropped for age (max_age_ms)
    unlisted: int = 0  # records dropped by the allow-lists
    masked: int = 0  # records skipped by the parser (BSSID not a MAC)
    busy_retries: int = 0  # retries after busy / aborted
    fallbacks: int = 0  # switches from trigger to dump (not permitted)
    failures: dict[str, int] = field(default_factory=dict)  # scan() errors by kind

    def count_failure(self, kind: str) -> None:
        """Add one failure of ``kind`` (busy, not_permitted, interface_down, ...)."""
        self.failures[kind] = self.failures.get(kind, 0) + 1


_KINDS: tuple[tuple[type[ScanError], str], ...] = (
    (ScanTimeout, "timeout"),
    (IwNotFound, "not_found"),
    (ScanBusy, "busy"),
    (ScanNotPermitted, "not_permitted"),
    (InterfaceDown, "interface_down"),
    (NoSuchDevice, "no_such_device"),
)


def _kind(err: ScanError) -> str:
    for cls, kind in _KINDS:
        if isinstance(err, cls):
            return kind
    return "other"


class Scanner:
    """Scans one interface with ``iw``; :meth:`scan` -> :class:`~haskond.wifi.Scan`.

    ``mode`` "trigger" runs ``iw dev IF scan [flush] [freq F ...] [passive]`` (needs
    CAP_NET_ADMIN; takes seconds), "dump" runs ``iw dev IF scan dump`` (the kernel's cached
    results; no privilege). ``freqs_mhz`` shortens a triggered scan to those channels.
    ``max_age_ms`` and the allow-lists are applied by :func:`haskond.wifi.to_scan`.
    ``timeout_s`` bounds one iw run. A busy scan is retried ``busy_retries`` times after
    ``backoff_s``, doubling up to ``backoff_max_s`` (``sleep`` is injected). ``clock`` and
    ``wall_clock`` stamp the results (monotonic and Unix seconds). Not thread-safe: one
    scanner thread owns it.
    """

    def __init__(
        self,
        iface: str,
        *,
        mode: Mode = "trigger",
        passive: bool = False,
        freqs_mhz: Iterable[int] = (),
        flush: bool = False,
        max_age_ms: int | None = None,
        allow_bssids: Iterable[str] | None = None,
        allow_ssids: Iterable[str] | None = None,
        iw: str = "iw",
        timeout_s: float = 15.0,
        busy_retries: int = 4,
        backoff_s: float = 0.25,
        backoff_max_s: float = 2.0,
        sleep: Callable[[float], object] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not iface or any(c.isspace() for c in iface):
            raise ValueError(f"bad interface name {iface!r}")
        if mode not in ("trigger", "dump"):
            raise ValueError(f"mode must be 'trigger' or 'dump', not {mode!r}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, not {timeout_s!r}")
        if busy_retries < 0 or backoff_s < 0 or backoff_max_s < 0:
            raise ValueError("busy_retries, backoff_s and backoff_max_s must be >= 0")
        freqs = tuple(int(f) for f in freqs_mhz)
        if any(f <= 0 for f in freqs):
            raise ValueError(f"frequencies must be positive MHz: {freqs!r}")
        self.iface = iface
        self.passive = passive
        self.freqs_mhz = freqs
        self.flush = flush
        self.max_age_ms = max_age_ms
        self.allow_bssids = None if allow_bssids is None else frozenset(allow_bssids)
        self.allow_ssids = None if allow_ssids is None else frozenset(allow_ssids)
        self.iw = iw
        self.timeout_s = timeout_s
        self.busy_retries = busy_retries
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.stats = ScannerStats()
        self._mode: Mode = mode
        self._sleep = sleep
        self._clock = clock
        self._wall_clock = wall_clock
        self._failing: str | None = None  # kind of the current failure streak

    @property
    def mode(self) -> Mode:
        """The mode in use: "dump" after a not-permitted fallback."""
        return self._mode

    def argv(self) -> list[str]:
        """The iw command line of the current mode."""
        cmd = [self.iw, "dev", self.iface, "scan"]
        if self._mode == "dump":
            cmd.append("dump")
            return cmd
        if self.flush:
            cmd.append("flush")
        if self.freqs_mhz:
            cmd += ["freq", *map(str, self.freqs_mhz)]
        if self.passive:
            cmd.append("passive")  # iw takes nothing after "passive"
        return cmd

    def capture(self) -> IwText:
        """Run iw once and return its raw result; never parses (the recorder logs this).

        ``t_s`` is the monotonic time iw returned, ``t_start_s`` the time it was started
        (the readings of a triggered scan lie between the two). stdout/stderr bytes that
        are not UTF-8 become ``\\xNN`` escapes. Raises IwNotFound when iw is missing,
        ScanTimeout when it runs longer than ``timeout_s`` (it is killed), ScanError for
        other OS errors.
        """
        argv = self.argv()
        env = dict(os.environ, LC_ALL="C")  # iw's strerror() texts in English
        self.stats.runs += 1
        t_start_s = self._clock()
        try:
            proc = subprocess.run(
                argv,
                stdin=subprocess.DEVNULL,
                capture_output=True,
                timeout=self.timeout_s,
                env=env,
                check=False,
            )
        except FileNotFoundError as err:
            raise IwNotFound(
                f"{argv[0]!r} not found (PATH={env.get('PATH', '')!r}): install iw "
                "(Debian/Raspberry Pi OS: apt install iw) or set the scanner's iw path, "
                "e.g. /usr/sbin/iw"
            ) from err
        except subprocess.TimeoutExpired as err:
            raise ScanTimeout(
                f"{' '.join(argv)} did not finish within {self.timeout_s:g} s; killed"
            ) from err
        except OSError as err:
            raise ScanError(f"cannot run {argv[0]!r}: {err}") from err
        return IwText(
            t_s=self._clock(),
            rc=proc.returncode,
            text=proc.stdout.decode("utf-8", "backslashreplace"),
            stderr=proc.stderr.decode("utf-8", "backslashreplace"),
            iface=self.iface,
            t_start_s=t_start_s,
        )

    def scan(self) -> Scan:
        """One measurement: capture, map failures, parse, filter. Empty output = empty Scan.

        Retries busy / aborted scans with backoff, falls back to ``scan dump`` when not
        permitted; raises the typed :class:`~haskond.errors.ScanError` otherwise (counted
        in ``stats.failures`` by kind).
        """
        attempt = 0
        while True:
            try:
                run = self.capture()
                if run.rc < 0:  # subprocess: killed by a signal
                    raise ScanError(f"iw was killed by signal {-run.rc}")
                raise_for_run(run)
            except ScanBusy as err:
                if attempt >= self.busy_retries:
                    self._failed(err)
                    raise
                delay = min(self.backoff_max_s, self.backoff_s * 2**attempt)
                attempt += 1
                self.stats.busy_retries += 1
                log.debug(
                    "scan on %s busy (%s); retry %d in %.2f s", self.iface, err, attempt, delay
                )
                self._sleep(delay)
                continue
            except ScanNotPermitted as err:
                if self._mode == "trigger":
                    self._fall_back(err)
                    continue
                self._failed(err)
                raise
            except ScanError as err:
                self._failed(err)
                raise
            return self._result(run)

    def _result(self, run: IwText) -> Scan:
        bsss, pstats = parse_scan_stats(run.text)
        scan = to_scan(
            bsss,
            run.t_s,
            self._wall_clock(),
            self.iface,
            max_age_ms=self.max_age_ms,
            allow_bssids=self.allow_bssids,
            allow_ssids=self.allow_ssids,
        )
        st = self.stats
        st.scans += 1
        st.bss += len(scan.bss)
        st.stale += scan.n_stale
        st.unlisted += scan.n_unlisted
        st.masked += pstats.masked
        if not scan.bss:
            st.empty += 1
        if self._failing is not None:
            log.info("scan on %s works again (after %s)", self.iface, self._failing)
            self._failing = None
        return scan

    def _fall_back(self, err: ScanError) -> None:
        self.stats.fallbacks += 1
        self._mode = "dump"
        log.warning(
            "iw may not trigger scans on %s (%s): it needs CAP_NET_ADMIN. Falling back to "
            "'iw dev %s scan dump' from now on: cached results, only as fresh as the last "
            "scan something else made. To fix, %s.",
            self.iface,
            err,
            self.iface,
            _FIX,
        )

    def _failed(self, err: ScanError) -> None:
        kind = _kind(err)
        self.stats.count_failure(kind)
        if kind != self._failing:  # log a streak once, not at every scan interval
            log.warning("scan on %s failed (%s): %s", self.iface, kind, err)
            self._failing = kind
        else:
            log.debug("scan on %s failed again (%s): %s", self.iface, kind, err)


IwScanner = Scanner  # the name in STYLE.md's module map
