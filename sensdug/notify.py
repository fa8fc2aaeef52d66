"""A minimal sd_notify client (READY, WATCHDOG, STATUS, STOPPING) for sensdug and konsens.

[IO] one datagram per call to ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace); a no-op without it. Used because ``haskond.service`` does not exist yet; when
it lands, sensdug should use that one instead (one way to talk to systemd).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier"]

log = logging.getLogger(__name__)


class Notifier:
    """Sends sd_notify states; ``watchdog_period_s`` is ``$WATCHDOG_USEC`` in s (or None)."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ours = not pid or pid == str(os.getpid())
        self.watchdog_period_s = int(usec) / 1e6 if usec.isdigit() and ours else None
        self._failed = False

    @property
    def enabled(self) -> bool:
        """True when a notify socket is configured."""
        return bool(self._addr)

    def notify(self, state: str) -> bool:
        """Send ``state`` (e.g. ``"READY=1"``); False when not sent (logged once)."""
        if not self._addr:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
                s.sendto(state.encode(), self._addr)
        except OSError as err:
            if not self._failed:
                log.warning("sd_notify to %r failed: %s", self._addr, err)
                self._failed = True
            return False
        return True

    def ready(self, status: str = "") -> bool:
        """READY=1 (with STATUS= when given)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        """WATCHDOG=1: call only when the main loop made progress."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """STATUS=text (shown by systemctl status)."""
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        """STOPPING=1."""
        return self.notify("STOPPING=1")
