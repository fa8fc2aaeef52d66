"""A real NOTIFY_SOCKET for tests: the AF_UNIX datagram socket systemd would bind.

A daemon started with ``NOTIFY_SOCKET=<path>`` in its environment sends its sd_notify
datagrams (through systemd-python, as under systemd) here; ``fields()`` lists every
``KEY=value`` line received so far, in order. Used by the haskond, sensdug and konsens
process tests.
"""

from __future__ import annotations

import socket
import threading
from pathlib import Path

__all__ = ["NotifySocket"]


class NotifySocket:
    """An AF_UNIX datagram socket as systemd's NOTIFY_SOCKET; keeps every datagram."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append(data.decode())

    def fields(self) -> list[str]:
        return [f for m in list(self.messages) for f in m.split("\n")]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()
