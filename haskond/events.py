"""Timestamped input events: what the live readers produce and a session log replays.

[P] pure. ``t_s`` is monotonic seconds stamped by the source (``time.monotonic()`` live,
the recorded value in replay); the core never reads a clock itself.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class DskBytes:
    """Raw bytes as read from the DSK serial port (garbage included)."""

    t_s: float
    data: bytes


@dataclass(frozen=True, slots=True)
class IwText:
    """One run of ``iw``: its exit status, stdout text and stderr text, as captured.

    ``t_s`` is when iw returned (its output is as of then: iw's ``last seen: N ms`` ages
    count back from it); ``t_start_s`` when it was started (None: not recorded, e.g. a log
    written before the field existed). A triggered scan takes seconds, so its readings lie
    between the two (``docs/replay.md``, scan timing).
    """

    t_s: float
    rc: int
    text: str
    stderr: str = ""
    iface: str = ""
    t_start_s: float | None = None


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground-truth pose (simulator or motion capture): metres, radians (REP-103)."""

    t_s: float
    x: float
    y: float
    theta: float


Event = DskBytes | IwText | Truth
