"""systemd integration for any RFKON daemon: sd_notify, the watchdog period, journald.

[IO] Uses systemd-python (``systemd.daemon.notify``, ``systemd.journal.JournalHandler``)
when it is importable; without it every notification is a no-op, said once in the log, and
logs go to stderr. Generic on purpose: haskond and sensdug both use :class:`Notifier`.

Truthful use (STYLE.md rule 11): :meth:`Notifier.ready` once the inputs are really open;
:meth:`Notifier.watchdog` from the loop that does the work, only while it makes progress, at
:meth:`Notifier.watchdog_period_s` (half of ``WATCHDOG_USEC``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

NotifyFn = Callable[[str], bool]


def _systemd_notify() -> NotifyFn | None:
    try:
        from systemd import daemon
    except ImportError:
        return None
    return lambda state: bool(daemon.notify(state))


class Notifier:
    """sd_notify messages to the service manager (no-op outside systemd).

    ``notify`` is injected in tests; by default systemd-python's ``daemon.notify``, which
    sends to ``$NOTIFY_SOCKET`` (nothing is sent when it is unset). ``env`` is read for
    ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``.
    """

    def __init__(
        self,
        env: Mapping[str, str] | None = None,
        *,
        notify: NotifyFn | None = None,
        pid: int | None = None,
    ) -> None:
        self._env = dict(os.environ if env is None else env)
        self._pid = os.getpid() if pid is None else pid
        self._notify = notify if notify is not None else _systemd_notify()
        self.enabled = bool(self._env.get("NOTIFY_SOCKET")) and self._notify is not None
        self.sent = 0
        self._last_status = ""
        if self._notify is None and self._env.get("NOTIFY_SOCKET"):
            log.warning(
                "NOTIFY_SOCKET is set but systemd-python is not installed: no sd_notify "
                "(READY/WATCHDOG/STATUS) will be sent; install rfkon[systemd]"
            )
        elif self._notify is None:
            log.info("systemd-python not installed: sd_notify is a no-op")

    def send(self, *fields: str) -> bool:
        """Send ``KEY=value`` fields in one datagram; False when disabled or it failed."""
        if not self.enabled or self._notify is None:
            return False
        try:
            ok = self._notify("\n".join(fields))
        except OSError as err:  # the manager went away: not our problem to die of
            log.debug("sd_notify failed: %s", err)
            return False
        self.sent += 1
        return ok

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (and a ``STATUS=``)."""
        return self.send("READY=1", *(() if status is None else (f"STATUS={status}",)))

    def reloading(self) -> bool:
        """``RELOADING=1``: follow with :meth:`ready` when the reload is done."""
        return self.send("RELOADING=1")

    def stopping(self) -> bool:
        """``STOPPING=1``."""
        return self.send("STOPPING=1")

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: call from the working loop only."""
        return self.send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """``STATUS=`` a one-line summary (newlines replaced); unchanged text is not resent."""
        line = " ".join(text.split())
        if line == self._last_status:
            return False
        self._last_status = line
        return self.send(f"STATUS={line}")

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC=``: more time for a slow start or stop."""
        return self.send(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    def watchdog_period_s(self) -> float | None:
        """Half of ``WATCHDOG_USEC`` in seconds, or None when no watchdog is set for us
        (unset, zero, malformed, or ``WATCHDOG_PID`` names another process)."""
        usec = self._env.get("WATCHDOG_USEC")
        if not usec:
            return None
        pid = self._env.get("WATCHDOG_PID")
        try:
            if pid is not None and int(pid) != self._pid:
                return None
            value = int(usec)
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_USEC=%r / WATCHDOG_PID=%r", usec, pid)
            return None
        return value / 2e6 if value > 0 else None


def under_journald(env: Mapping[str, str] | None = None) -> bool:
    """Whether stderr is connected to the journal (systemd sets ``JOURNAL_STREAM``)."""
    env = os.environ if env is None else env
    return bool(env.get("JOURNAL_STREAM"))


def journal_handler(identifier: str) -> logging.Handler | None:
    """A ``JournalHandler`` tagged ``identifier``, or None without systemd-python."""
    try:
        from systemd.journal import JournalHandler
    except ImportError:
        return None
    handler: logging.Handler = JournalHandler(SYSLOG_IDENTIFIER=identifier)
    return handler


def setup_logging(identifier: str, level: int, env: Mapping[str, str] | None = None) -> str:
    """Route the root logger to journald when running under it (else keep stderr).

    Returns where logs go: ``"journal"`` or ``"stderr"``.
    """
    root = logging.getLogger()
    root.setLevel(level)
    if under_journald(env):
        handler = journal_handler(identifier)
        if handler is not None:
            for h in list(root.handlers):
                root.removeHandler(h)
            root.addHandler(handler)
            return "journal"
        log.info("systemd-python not installed: logging to stderr (journald keeps it anyway)")
    return "stderr"


# --------------------------------------------------------------------------- process memory


def limit_arenas(n: int = 2) -> bool:
    """Cap glibc's malloc arenas (``M_ARENA_MAX``) before threads start: each thread that
    allocates would otherwise get its own arena and the RSS creeps up. False where
    unavailable."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-8, n))  # M_ARENA_MAX
    except (OSError, AttributeError):
        return False


def release_memory() -> bool:
    """Give freed heap back to the OS (glibc ``malloc_trim``); True when the trim ran (it
    may have found nothing to give back), False where the C library has none.

    Building the measurement model allocates and frees tens of MB of temporaries; glibc
    keeps that heap mapped, so without a trim the daemon's RSS stays ~25 MB above what it
    uses (measured with bench/live_load.py). Called after start-up and after a map swap.
    """
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        return False
    return True
