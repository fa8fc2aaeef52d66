"""The daemon's health model: its counters, the localisation state, the health fields and
the one-line ``STATUS=``.

[P] pure: times are given (monotonic seconds), nothing is read from a clock.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from haskond.messages import Health, Localization

POSE_RATE_WINDOW_S = 10.0


@dataclass(slots=True)
class DaemonStats:
    """Counters of the core loop (shown in the status message)."""

    events: int = 0
    queue_dropped: int = 0  # scans / initial poses lost to a full queue
    poses: int = 0  # records the core produced
    published: int = 0  # pose messages published
    rate_limited: int = 0  # records not published: within 1/pose_rate_hz of the last one
    odometry_poses: int = 0  # extrapolated poses published between filter poses
    offline_replaced: int = 0  # pose messages replaced while the broker was unreachable
    unpublishable_poses: int = 0  # poses JSON cannot hold (NaN/inf): dropped
    initialposes: int = 0
    initialposes_rejected: int = 0  # bad payloads (the reason is logged, rate-limited)
    initialposes_retained_skipped: int = 0  # retained copies of a pose applied before
    map_reloads: int = 0  # maps swapped in
    map_reload_failures: int = 0
    map_refreshes: int = 0  # timed loads of map.refresh_s started
    reload_requests: int = 0
    persisted: int = 0
    persist_failures: int = 0
    unrecorded_events: int = 0  # events the session log format could not hold
    scan_thread_errors: int = 0
    particles_published: int = 0
    watchdog_pings: int = 0


class LocalizationState:
    """``global`` until the first converged pose since the start or a reset, then
    ``converged`` or ``lost`` (was converged, is not now)."""

    def __init__(self) -> None:
        self.localization: Localization = "global"
        self.ever_converged = False

    def on_pose(self, converged: bool) -> None:
        """A pose record of the filter."""
        if converged:
            self.ever_converged = True
            self.localization = "converged"
        else:
            self.localization = "lost" if self.ever_converged else "global"

    def reset(self) -> None:
        """A new belief set by hand (an initial pose): not converged, and never was."""
        self.ever_converged = False
        self.localization = "global"


class LogLimiter:
    """At most one log line per ``period_s`` for a recurring problem (a flood of bad
    messages must not flood the journal); the lines in between are counted."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next = -float("inf")
        self._suppressed = 0

    def allow(self, now: float) -> int | None:
        """None: do not log now (counted); else log, and this many were left out before."""
        if now < self._next:
            self._suppressed += 1
            return None
        self._next = now + self.period_s
        left_out, self._suppressed = self._suppressed, 0
        return left_out


class PoseRate:
    """Pose messages published in the last :data:`POSE_RATE_WINDOW_S`, per second."""

    def __init__(self) -> None:
        self._times: collections.deque[float] = collections.deque()

    def add(self, t_s: float) -> None:
        """A pose message published at monotonic ``t_s``."""
        self._times.append(t_s)

    def hz(self, now: float) -> float:
        """The rate at ``now`` (2 decimals)."""
        times = self._times
        while times and times[0] < now - POSE_RATE_WINDOW_S:
            times.popleft()
        return round(len(times) / POSE_RATE_WINDOW_S, 2)


def health(
    localization: Localization,
    now: float,
    *,
    last_scan_t: float | None,
    last_odom_t: float | None,
    localizer_stats: Mapping[str, Mapping[str, Any]],
    link_dropped: int,
) -> Health:
    """The health fields at monotonic ``now``: ages of the last scan that reached the filter
    and of the last DSK bytes, DSK frames lost (seq gaps, bad checksums, chunks dropped by
    the reader) and failed scans (``Localizer.stats``)."""
    dsk = localizer_stats["dsk"]
    return Health(
        localization=localization,
        scan_age_s=None if last_scan_t is None else now - last_scan_t,
        odom_age_s=None if last_odom_t is None else now - last_odom_t,
        dropped_frames=int(dsk["frames_missed"]) + int(dsk["bad_checksum"]) + link_dropped,
        failed_scans=int(localizer_stats["core"]["scan_failures"]),
    )


def status_line(h: Health | None, inputs: Mapping[str, str], pose_rate_hz: float) -> str:
    """systemd's ``STATUS=`` line: ``converged; 2.0 poses/s; scan 0.3 s ago; ...``."""
    if h is None:
        return "starting"
    scan = "none" if h.scan_age_s is None else f"{h.scan_age_s:.1f} s ago"
    down = [k for k, v in inputs.items() if v not in ("ok", "off")]
    return (
        f"{h.localization}; {pose_rate_hz:.1f} poses/s; scan {scan}; "
        f"{h.dropped_frames} dropped frames; {h.failed_scans} failed scans"
        + (f"; down: {', '.join(down)}" if down else "")
    )
