"""The estimate's lead for scans that lag the odometry.

[P] pure (numpy). A scan's readings are gathered over the time it takes (a scanner sweeping
its channels, a phone handing out cached results), so a scan fed to the filter after the
whole odometry increment since the previous one says where the robot was some fraction of
that motion ago, and the belief trails the robot along its path. The filter does not move
its particles for it (a lead fed back into the belief would teach the belief its own
error): it reports its estimate ``fraction`` x the cloud's mean displacement since the
previous scan ahead of the particles' (:class:`ScanLag`).

The fraction cannot be learnt from the scans: at constant speed along a path, scans that
lag by a fixed fraction are the same evidence as scans that do not, on a map shifted along
the path (docs/filter.md, *Scans that lag*). So it is fixed: 0.5 when scans follow each
other with their readings spread evenly over the interval. A scan after an interval
without motion (the robot stood at the previous scan: a stop-and-go survey, a robot that
waits) gets no lead: its readings are taken as of its arrival. No allocation per step.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from haskond.odometry import compose

F32 = np.float32
SAMPLE = 256  # particles the cloud's mean displacement is taken from (at most about)


class ScanLag:
    """The lead (m, world frame) to add to the estimate after each scan."""

    def __init__(self, n_particles: int, fraction: float, sample: int = SAMPLE) -> None:
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"scan_lag_fraction must be in [0, 1], got {fraction}")
        self.fraction = float(fraction)
        # the mean displacement from every stride-th particle: a constant cost per scan
        self._stride = max(1, n_particles // max(1, sample))
        m = len(range(0, n_particles, self._stride))
        self._c = np.empty(m, F32)
        self._s = np.empty(m, F32)
        self._w = np.empty(m, F32)
        self.lead = [0.0, 0.0]
        self._since = (0.0, 0.0, 0.0)  # odometry since the previous scan, its start's frame
        self._moved_before = False  # the interval before the previous scan had motion
        self._noted: tuple[float, float] | None = None  # mean cos, sin at the increment's start
        self.led = 0  # scans given a lead

    def clear(self) -> None:
        """No lead and no motion since or before the previous scan (a reset belief)."""
        self.lead[0] = self.lead[1] = 0.0
        self._since = (0.0, 0.0, 0.0)
        self._moved_before = False
        self._noted = None

    def move(self, dx_m: float, dy_m: float, dtheta_rad: float) -> None:
        """An odometry increment (robot frame of the previous pose) since the previous scan."""
        self._since = compose(self._since, (dx_m, dy_m, dtheta_rad))

    def note(self, mean_cos: float, mean_sin: float) -> None:
        """An estimate's weighted mean of cos and sin of the headings, taken after the
        odometry's turn since the previous scan: the next :meth:`begin` uses it (turned
        back) instead of the particles, which is exact while nothing but motion happens
        between."""
        turned_rad = self._since[2]
        c, s = math.cos(turned_rad), math.sin(turned_rad)
        self._noted = (mean_cos * c + mean_sin * s, mean_sin * c - mean_cos * s)

    def begin(self, state: NDArray[np.float32], w: NDArray[np.float32]) -> None:
        """Before a scan is scored: the prior (``state`` rows x, y, theta; weights ``w``)
        and the odometry since the previous scan (:meth:`move`, then reset). Sets
        :attr:`lead`: the headings from the last :meth:`note` when there was one since the
        previous scan, else the weighted mean over every stride-th particle (about
        ``sample`` of them)."""
        dx, dy, dth = self._since
        self._since = (0.0, 0.0, 0.0)
        moved = dx != 0.0 or dy != 0.0
        moved_before, self._moved_before = self._moved_before, moved
        noted, self._noted = self._noted, None
        self.lead[0] = self.lead[1] = 0.0
        if self.fraction == 0.0 or not (moved and moved_before):
            return
        if noted is not None:
            mc, ms = noted
        else:
            k = self._stride
            ws = self._w
            np.copyto(ws, w[::k])
            total = float(np.add.reduce(ws))
            if not total > 0.0:
                return
            c, s = self._c, self._s
            np.subtract(state[2, ::k], F32(dth), out=c)  # each one's heading at the start
            np.sin(c, out=s)
            np.cos(c, out=c)
            mc, ms = float(np.dot(ws, c)) / total, float(np.dot(ws, s)) / total
        f = self.fraction
        self.lead[0] = f * (mc * dx - ms * dy)
        self.lead[1] = f * (ms * dx + mc * dy)
        if math.isfinite(self.lead[0]) and math.isfinite(self.lead[1]):
            self.led += 1
        else:
            self.lead[0] = self.lead[1] = 0.0
