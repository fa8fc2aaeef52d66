"""Timestamped input events: what the live readers produce and a session log replays.

Besides the inputs (DSK bytes, iw runs, truth), the daemon's own resets of the belief (an
initial pose, a restart from the saved pose, a map swap) are events too, so a replay of a
recorded session applies them at the same point of the stream.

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


@dataclass(frozen=True, slots=True)
class PoseReset:
    """The belief re-drawn around a pose (an initial pose, a restart from the saved pose):
    ``cov`` the 3 x 3 pose covariance row-major (9 floats: m², m·rad, rad²) as
    :meth:`haskond.filter.ParticleFilter.reset_gaussian` takes it; ``reason`` free text."""

    t_s: float
    x: float
    y: float
    theta: float
    cov: tuple[float, ...]
    reason: str = ""


@dataclass(frozen=True, slots=True)
class MapSwap:
    """The radio map replaced, the pose kept: ``map_hash`` is the new map's
    :meth:`haskond.radiomap.RadioMap.content_hash`, ``source`` where it came from (a file
    path, or a MongoDB URI without its password)."""

    t_s: float
    map_hash: str
    source: str = ""


Event = DskBytes | IwText | Truth | PoseReset | MapSwap
