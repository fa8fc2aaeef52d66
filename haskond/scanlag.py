"""Where each particle is scored for a scan that lags the odometry.

[P] pure (numpy). A scan's readings are gathered over the time it takes (a scanner sweeping
its channels, a phone handing out cached results), so a scan fed to the filter after the
whole odometry increment since the previous one says where the robot was some fraction of
that motion ago. Scored at the particles' current positions, it pulls the belief back along
the path; at a corner it also favours the particles that turned too little, since their
current positions lie nearest the path before the corner, so the belief's heading lags
each turn. Each particle is a hypothesis of the whole path since the previous scan, so it
is scored where its own path was when the scan was taken: ``fraction`` of its own motion
back from its current position, on the straight line to where it was at the previous
scan. The particles themselves are not moved, and the estimate is theirs.

The fraction cannot be learnt from the scans: at constant speed along a path, scans that
lag by a fixed fraction are the same evidence as scans that do not, on a map shifted along
the path (docs/filter.md, *Scans that lag*). So it is fixed: 0.5 when scans follow each
other with their readings spread evenly over the interval. A scan after an interval
without motion (the robot stood at the previous scan: a stop-and-go survey, a robot that
waits) is scored where the particles are: its readings are taken as of its arrival. No
allocation per step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F32 = np.float32


class ScanLag:
    """The particles' positions (m, ``(2, N)``) a scan is scored at."""

    def __init__(self, n_particles: int, fraction: float) -> None:
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"scan_lag_fraction must be in [0, 1], got {fraction}")
        self.fraction = float(fraction)
        on = self.fraction > 0.0
        # where each particle was after the previous scan, and the scored points
        self._prev = np.zeros((2, n_particles if on else 0), F32)
        self._at = np.zeros((2, n_particles if on else 0), F32)
        self._moved = False  # odometry motion since the previous scan
        self._moved_before = False  # motion in the interval before the previous scan
        self.lagged = 0  # scans scored behind the particles

    def clear(self) -> None:
        """No motion since or before the previous scan (a reset belief)."""
        self._moved = self._moved_before = False

    def move(self, dx_m: float, dy_m: float) -> None:
        """An odometry increment's translation (m, robot frame) since the previous scan."""
        if dx_m != 0.0 or dy_m != 0.0:
            self._moved = True

    def points(self, state: NDArray[np.float32]) -> NDArray[np.float32] | None:
        """Before a scan is scored (``state`` rows x, y: the particles now): each particle's
        position ``fraction`` of its way back to where it was after the previous scan,
        ``(2, N)`` m (valid until the next call); None when the scan is scored where the
        particles are (fraction 0, no motion since the previous scan or in the interval
        before it)."""
        moved, moved_before = self._moved, self._moved_before
        self._moved, self._moved_before = False, moved
        if self.fraction == 0.0 or not (moved and moved_before):
            return None
        at = self._at
        np.subtract(self._prev, state[:2], out=at)
        np.multiply(at, F32(self.fraction), out=at)
        np.add(at, state[:2], out=at)
        self.lagged += 1
        return at

    def keep(self, state: NDArray[np.float32]) -> None:
        """After a scan (resampling and re-seeding done): where the particles are now, for
        the next scan's :meth:`points`."""
        if self.fraction > 0.0:
            np.copyto(self._prev, state[:2])
