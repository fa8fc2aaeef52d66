"""The filter's estimate stage: point estimate, covariance and the ``converged`` flag.

[P] pure: no randomness, no clock.

``"cluster"``: the weighted mean of the particles within 1.5 cluster cells of the
strongest mode, so it does not land between two modes (see :meth:`Estimator.estimate`);
``"mean"``: the weighted mean of all particles. Headings are averaged on the circle.
All buffers are allocated in ``__init__``.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from haskond.pose import Pose
from haskond.radiomap import CellIndexer, Raster

F32 = np.float32
CHI2_2D_95 = 5.991464547107979  # 95 % quantile of chi-square with 2 degrees of freedom


class Estimator:
    """Pose estimates of a weighted particle set.

    Args:
        bounds: the map bounds (xmin, ymin, xmax, ymax) m; estimates are clamped into them.
        n: particles.
        mode: ``"cluster"`` or ``"mean"``.
        cluster_cell_m: the cluster histogram's cell (m); the cluster radius is 1.5 cells.
        start_from_mean: the mean shift also starts from the whole set's weighted mean (two
            steps) and the heavier of the two clusters is the estimate; False: only from
            the last estimate, which was made before the last motion.
        map_var_m2: added to the x and y variances of every covariance (m^2): the map and
            model error the particle spread does not show (``FilterOptions.cov_map_factor``).
        converged_radius_m: the radius ``converged`` promises (m): the reported 95 %
            ellipse (of the cluster when the estimate is a cluster's) fits in a circle of
            this radius.
        converged_weight, converged_support, converged_heading_after_m,
            converged_heading_r: the rest of the ``converged`` rule (``FilterOptions``):
            the cluster must hold ``converged_weight`` of the weight *and*
            ``converged_support`` of the particles (unweighted), so one scan's weights
            cannot flag a mode most of the particles do not support.
    """

    def __init__(
        self,
        bounds: tuple[float, float, float, float],
        n: int,
        *,
        mode: Literal["cluster", "mean"],
        cluster_cell_m: float,
        spread_factor: float,
        map_var_m2: float,
        still_scans_cap: int = 1,
        start_from_mean: bool = False,
        converged_radius_m: float,
        converged_weight: float,
        converged_support: float,
        converged_heading_after_m: float,
        converged_heading_r: float,
    ) -> None:
        self.bounds = bounds
        self.n = n
        self.mode = mode
        self.spread_factor = spread_factor
        self.still_scans_cap = still_scans_cap
        self.start_from_mean = start_from_mean
        self.map_var_m2 = map_var_m2
        self.converged_radius_m = converged_radius_m
        # the 95 % ellipse's semi-major axis is sqrt(CHI2_95 * largest variance)
        self._var_max_m2 = converged_radius_m**2 / CHI2_2D_95
        self._radius_r2 = F32(converged_radius_m**2)
        self.converged_weight = converged_weight
        self.converged_support = converged_support
        self.converged_heading_after_m = converged_heading_after_m
        self.converged_heading_r = converged_heading_r
        cell = cluster_cell_m
        self._raster = Raster(bounds, cell)
        self._cells = CellIndexer(self._raster, n)
        self._cell_idx = np.empty(n, np.intp)
        nyc, nxc = self._raster.ny, self._raster.nx
        self._hist = np.zeros(nyc * nxc, F32)
        self._hist_pad = np.zeros((nyc + 2, nxc + 2), F32)
        self._hist_rows = np.zeros((nyc + 2, nxc), F32)
        self._hist_box = np.zeros((nyc, nxc), F32)
        self._center = np.zeros((2, 1), F32)
        self._center2 = np.zeros((2, 1), F32)
        self._have_center = False
        self._cluster_r2 = F32((1.5 * cell) ** 2)
        self._wm = np.empty(n, F32)
        self._d2 = np.empty(n, F32)
        self._tmp2 = np.empty((2, n), F32)
        self._mask = np.empty(n, bool)
        self._mom = np.empty(6, F32)
        self._mom_c = np.empty(6, F32)
        self._mom_h = np.empty(3, F32)
        self._dev = np.empty((3, n), F32)
        self._wdev = np.empty((3, n), F32)
        self._cov = np.empty((3, 3), F32)
        self._sin_coef = np.empty(2, F32)

    def reset(self) -> None:
        """Forget the last cluster centre (after a reset of the belief)."""
        self._have_center = False

    def estimate(
        self,
        b: NDArray[np.float32],
        w: NDArray[np.float32],
        ess: float,
        travel_m: float,
        still_scans: int = 1,
    ) -> Pose:
        """The point estimate with the whole set's 3 x 3 covariance (1-sigma squared).

        ``b`` is the ``(6, N)`` state (rows x, y, theta, then cos, sin written here, and a
        row of ones), ``w`` the weights, ``travel_m`` the distance moved since the last
        reset (the heading rule of ``converged``), ``still_scans`` the scans taken since the
        robot last moved to a new place (the covariance's inflation).

        ``"cluster"``: when the whole set is compact (1-sigma spread s at most a tenth of
        the cluster radius R) it is the whole set's mean: by Chebyshev at most s^2/R^2 (1%)
        of the weight lies beyond R, which moves the mean by less than s^2/R. Otherwise one
        mean-shift step from the last estimate (two after a reset); with
        ``start_from_mean`` also two from the whole set's mean, the heavier cluster
        winning; and when that cluster holds less than half the weight, a search from the
        densest 3 x 3 block of a weight histogram.
        """
        np.cos(b[2], out=b[3])
        np.sin(b[2], out=b[4])
        mom = np.dot(b, w, out=self._mom)
        total = float(mom[5])
        mx, my = self._inside(float(mom[0]) / total, float(mom[1]) / total)
        mth = math.atan2(float(mom[4]), float(mom[3]))
        cov = self._covariance(b, w, mx, my, mth, total)
        spread2 = float(cov[0, 0] + cov[1, 1])  # the particles' (before inflation)
        self._inflate(cov, still_scans)
        n = self.n
        if self.mode == "mean":
            converged = self._converged(b, w, mx, my, cov, travel_m, total)
            return Pose(mx, my, mth, cov, converged, ess, n, 1.0)
        r2 = float(self._cluster_r2)
        if spread2 <= 0.01 * r2:
            self._center[0, 0], self._center[1, 0] = mx, my
            self._have_center = True
            converged = self._converged(b, w, mx, my, cov, travel_m, total)
            return Pose(mx, my, mth, cov, converged, ess, n, 1.0 - spread2 / r2)
        if not self._have_center:
            self._center[0, 0], self._center[1, 0] = mx, my
        steps = 1 if self._have_center else 2
        cx, cy, cth, weight = self._mean_shift(b, w, steps, total)
        if self.start_from_mean and self._have_center:
            # the last estimate is a motion behind the particles: a window there holds the
            # cloud's trailing part only; from the set's mean the same mode is found whole
            self._center[0, 0], self._center[1, 0] = mx, my
            alt = self._mean_shift(b, w, 2, total)
            if alt[3] > weight:
                cx, cy, cth, weight = alt
            else:
                self._center[0, 0], self._center[1, 0] = cx, cy
        if weight < 0.5:  # another mode may be heavier: look for it
            self._densest_block(b, w)
            alt = self._mean_shift(b, w, 2, total)
            if alt[3] > weight:
                cx, cy, cth, weight = alt
            else:
                self._center[0, 0], self._center[1, 0] = cx, cy
        self._have_center = True
        cx, cy = self._inside(cx, cy)
        converged = self._converged(b, w, cx, cy, cov, travel_m, total)
        return Pose(cx, cy, cth, cov, converged, ess, n, weight)

    def _converged(
        self,
        b: NDArray[np.float32],
        w: NDArray[np.float32],
        x_m: float,
        y_m: float,
        cov: NDArray[np.float64],
        travel_m: float,
        total: float,
    ) -> bool:
        """The ``converged`` rule about the estimate ``(x_m, y_m)``: the reported 95 %
        ellipse fits in the promised radius R; within R lie ``converged_weight`` of the
        weight and ``converged_support`` of the particles; a moving robot's heading there
        is concentrated. The disc is only measured when the ellipse fits."""
        if not self._tight(_var_max(cov)):
            return False
        c, tmp2, d2, mask, wm = self._center2, self._tmp2, self._d2, self._mask, self._wm
        c[0, 0], c[1, 0] = x_m, y_m
        np.subtract(b[:2], c, out=tmp2)
        np.multiply(tmp2, tmp2, out=tmp2)
        np.add(tmp2[0], tmp2[1], out=d2)
        np.less_equal(d2, self._radius_r2, out=mask)
        if int(np.count_nonzero(mask)) < self.converged_support * self.n:
            return False
        np.multiply(w, mask, out=wm)
        mom = np.dot(b[3:6], wm, out=self._mom_h)  # cos, sin, ones
        weight = float(mom[2])
        if not weight > 0.0 or weight < self.converged_weight * total:
            return False
        heading_r = math.hypot(float(mom[0]), float(mom[1])) / weight
        return self._heading_ok(heading_r, travel_m)

    def fits(self, cov: NDArray[np.float64]) -> bool:
        """The 95 % ellipse of the reported covariance ``cov`` fits in the promised radius."""
        return self._tight(_var_max(cov))

    def _tight(self, var_m2: float) -> bool:
        """The 95 % ellipse of a reported covariance whose largest x-y variance is ``var_m2``
        (m^2) fits in the promised radius."""
        return var_m2 <= self._var_max_m2

    def _heading_ok(self, resultant: float, travel_m: float) -> bool:
        """Heading concentrated enough for ``converged`` (only asked of a moving robot)."""
        return travel_m < self.converged_heading_after_m or resultant >= self.converged_heading_r

    def _inside(self, x: float, y: float) -> tuple[float, float]:
        """A float32 mean of clamped particles can round past the bounds: clamp it too."""
        x0, y0, x1, y1 = self.bounds
        return min(max(x, x0), x1), min(max(y, y0), y1)

    def _covariance(
        self,
        b: NDArray[np.float32],
        w: NDArray[np.float32],
        mx: float,
        my: float,
        mth: float,
        total: float,
    ) -> NDArray[np.float64]:
        """Weighted covariance of (x, y, theta) about the means; the heading deviation is
        measured as sin(theta - mean), exact to third order for a concentrated heading and
        bounded (0.5 rad^2 at most) for a uniform one. Rows 3 and 4 must hold cos/sin."""
        dev = self._dev
        np.subtract(b[0], mx, out=dev[0])
        np.subtract(b[1], my, out=dev[1])
        # sin(theta - m) = cos(m) sin(theta) - sin(m) cos(theta)
        self._sin_coef[0], self._sin_coef[1] = -math.sin(mth), math.cos(mth)
        np.dot(self._sin_coef, b[3:5], out=dev[2])
        np.multiply(dev, w, out=self._wdev)
        c = np.dot(self._wdev, dev.T, out=self._cov)
        c64 = c.astype(np.float64)
        if total != 1.0:
            c64 *= 1.0 / total
        c64[1, 0], c64[2, 0], c64[2, 1] = c64[0, 1], c64[0, 2], c64[1, 2]  # exactly symmetric
        return c64

    def _inflate(self, cov: NDArray[np.float64], still_scans: int) -> None:
        """The particles' covariance to the reported one, in place: D cov D with
        D = diag(sqrt(a), sqrt(a), 1), a = ``spread_factor`` x sqrt(min(still_scans, cap))
        (x-y block x a, the x-theta and y-theta terms x sqrt(a): positive semi-definite
        kept), then the map term on the x and y variances."""
        a = self.spread_factor * math.sqrt(min(max(still_scans, 1), self.still_scans_cap))
        if a != 1.0:
            cov[:2, :2] *= a
            r = math.sqrt(a)
            cov[:2, 2] *= r
            cov[2, :2] *= r
        cov[0, 0] += self.map_var_m2
        cov[1, 1] += self.map_var_m2

    def _mean_shift(
        self, b: NDArray[np.float32], w: NDArray[np.float32], steps: int, total: float
    ) -> tuple[float, float, float, float]:
        """Mean-shift steps from the centre: (x, y, theta, weight fraction)."""
        c, wm, d2, tmp2 = self._center, self._wm, self._d2, self._tmp2
        mom = self._mom_c
        weight = 0.0
        for _ in range(steps):
            np.subtract(b[:2], c, out=tmp2)
            np.multiply(tmp2, tmp2, out=tmp2)
            np.add(tmp2[0], tmp2[1], out=d2)
            np.less_equal(d2, self._cluster_r2, out=self._mask)
            np.multiply(w, self._mask, out=wm)
            np.dot(b, wm, out=mom)
            weight = float(mom[5])
            if weight <= 0.0:
                return float(c[0, 0]), float(c[1, 0]), 0.0, 0.0
            c[0, 0] = float(mom[0]) / weight
            c[1, 0] = float(mom[1]) / weight
        cth = math.atan2(float(mom[4]), float(mom[3]))
        return float(c[0, 0]), float(c[1, 0]), cth, min(1.0, weight / total)

    def _densest_block(self, b: NDArray[np.float32], w: NDArray[np.float32]) -> None:
        """Put the centre at the centre of the heaviest 3 x 3 block of cluster cells."""
        raster = self._raster
        cells = self._cells.fill(b[:2], self._cell_idx)
        hist = self._hist
        hist.fill(0.0)
        np.add.at(hist, cells, w)
        ny, nx = raster.ny, raster.nx
        pad, rows, box = self._hist_pad, self._hist_rows, self._hist_box
        pad[1:-1, 1:-1] = hist.reshape(ny, nx)
        np.add(pad[:, :-2], pad[:, 1:-1], out=rows)
        rows += pad[:, 2:]
        np.add(rows[:-2], rows[1:-1], out=box)
        box += rows[2:]
        iy, ix = divmod(int(np.argmax(box)), nx)
        self._center[0, 0] = raster.x0 + (ix + 0.5) * raster.cell_m
        self._center[1, 0] = raster.y0 + (iy + 0.5) * raster.cell_m


def _var_max(cov: NDArray[np.float64]) -> float:
    """The largest eigenvalue of the x-y block of ``cov`` (m^2)."""
    a, b, d = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
    return 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b)
