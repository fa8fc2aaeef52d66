"""WiFi RSS measurement models: the log-likelihood of a scan at each particle.

[P] pure. A model turns the radio map into tables over *units* once, at construction:

* ``nearest`` (the paper's eq. 6): a unit is a landmark; a particle takes the fingerprint
  of its nearest landmark, so the likelihood is piecewise constant over Voronoi cells.
* ``interpolated`` (default): a unit is a raster cell (a twelfth of the median landmark
  spacing, at least ``min_cell_m``, at most ``max_cells`` cells); the expected RSS of every
  AP in every cell comes from a Gaussian-process (kriging) interpolation of the landmark
  fingerprints (Matérn-1/2 kernel, length ``gp_length_factor`` x spacing): through the
  fingerprints up to the nugget's smoothing (about 1 dB RMS on the synthetic paper map) and
  the cell size, continuous in between, reverting to the AP's map-wide mean far from any
  landmark, where its posterior variance also widens the RSS sigma. So the likelihood
  follows the particle and is honest about where the map knows little.

Per AP and unit the tables hold ``mu`` (dBm), ``1/sigma`` and the constant terms, in
float32. Scoring a scan of ``k`` known APs costs ``O(k * min(U, 3N))``: when there are at
most three units per particle the log-likelihood of every unit is computed and gathered,
otherwise the tables are gathered per particle; both give the same numbers.

Likelihood of one AP (``r = (z - mu) / sigma``):

* ``gaussian``: ``-r^2/2 - log sigma`` (the paper, in the log domain);
* ``student`` (default): Student-t with ``nu`` degrees of freedom, whose heavy tails keep
  one wrong or moved AP from vetoing the right place.

Policy (``docs/filter.md``): BSSIDs the map does not know are ignored (counted by the
caller). An AP the map has but never heard at a landmark is expected there at ``floor_dbm``.
With ``missing="detect"`` (default) each AP also has a detection probability that rises
with its expected RSS, so an AP the map expects strongly but the scan lacks counts against
the place, and one heard where the map expects nothing counts a little too; with
``missing="ignore"`` (the paper) only APs in the scan count. The total is multiplied by a
tempering exponent ``min(1, k_eff / k)`` for ``k`` scored APs (``temper="auto"``), because
the APs of one scan are not independent: a plain product of dozens of per-AP terms is
wildly over-confident on real data.

No allocation per call: every buffer is allocated at construction for ``n_particles``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from haskond.radiomap import CellIndexer, RadioMap, Raster, choose_cell_m

F32 = np.float32
CHUNK_APS = 16  # APs scored per pass: bounds the per-particle buffers to CHUNK_APS x N


@dataclass(frozen=True, slots=True)
class MeasurementOptions:
    """Options of the measurement model (dBm, dB, metres). See the module docstring."""

    model: Literal["nearest", "interpolated"] = "interpolated"
    likelihood: Literal["gaussian", "student"] = "student"
    nu: float = 4.0
    sigma_dbm: float = 4.0
    use_map_std: bool = True
    sigma_min_dbm: float = 2.0
    sigma_max_dbm: float = 10.0
    missing: Literal["ignore", "detect"] = "detect"
    floor_dbm: float = -100.0
    detect_mid_dbm: float = -88.0
    detect_width_db: float = 3.0
    detect_p_min: float = 0.03
    detect_prior_scans: float = 2.0
    temper: float | Literal["auto"] = "auto"
    k_eff: float = 6.0
    thin_scan_fraction: float = 0.25
    gp_kernel: Literal["matern12", "matern32"] = "matern12"
    gp_length_factor: float = 2.0
    gp_sigma_db: float = 6.0
    gp_nugget: float = 0.05
    cells_per_spacing: float = 12.0
    min_cell_m: float = 0.1
    max_probes: int = 256
    max_cells: int = 40_000

    @classmethod
    def paper(cls) -> MeasurementOptions:
        """The paper's model: nearest landmark, Gaussian, scan APs only, no tempering."""
        return cls(
            model="nearest",
            likelihood="gaussian",
            use_map_std=False,
            missing="ignore",
            temper=1.0,
            thin_scan_fraction=0.0,
        )

    def with_overrides(self, **kw: Any) -> MeasurementOptions:
        """A copy with the given fields replaced (unknown names raise ``TypeError``)."""
        known = {f.name for f in fields(self)}
        bad = sorted(set(kw) - known)
        if bad:
            raise TypeError(f"unknown measurement option(s): {', '.join(bad)}")
        return replace(self, **kw)


class MeasurementModel:
    """Scores scans against a radio map for ``n_particles`` particles plus probe points.

    ``units`` holds ``n_particles`` particle units followed by the units of the map's
    landmarks (the *probes*, used by the filter's recovery). Use: ``units_of(xy)`` after the
    particles moved; per scan, ``set_scan_all(aps, rss)``, then ``loglik(k, out)``, which
    writes the tempered log-likelihood of the particles and probes into ``out``
    (``n_particles + n_landmarks``,).
    """

    def __init__(self, radio_map: RadioMap, n_particles: int, options: MeasurementOptions) -> None:
        self.map = radio_map
        self.options = o = options
        self.n = n = int(n_particles)
        a = radio_map.n_aps
        if o.model == "nearest":
            index = radio_map.nearest_index
            self.raster = index.raster
            self._cand_cols = np.ascontiguousarray(index.candidates.T)  # (K, G)
            self._lx = index.lx.astype(F32)
            self._ly = index.ly.astype(F32)
            centers = radio_map.positions
            mu, extra_var = _nearest_field(radio_map, o)
        elif o.model == "interpolated":
            spacing = radio_map.median_spacing_m()
            cell = max(
                o.min_cell_m,
                choose_cell_m(radio_map.bounds, spacing, o.cells_per_spacing, o.max_cells),
            )
            self.raster = Raster(radio_map.bounds, cell)
            centers = self.raster.centers()
            mu, extra_var = _gp_field(radio_map, centers, spacing, o)
        else:
            raise ValueError(f"unknown measurement model {o.model!r}")
        self.n_units = u = centers.shape[0]
        sigma_ap = _sigma_per_ap(radio_map, o)  # (A,)
        sigma = np.sqrt(sigma_ap[None, :] ** 2 + extra_var)  # (U, A)
        sigma = np.clip(sigma, o.sigma_min_dbm, None)
        c_obs = -np.log(sigma)
        if o.missing == "detect":
            rate = _rate_field(radio_map, centers, o) if o.model == "nearest" else None
            if o.model == "interpolated":
                rate = _rate_field(radio_map, centers, o, spacing)
            if rate is not None:  # detection counts known (version-2 map): measured rates
                p_det = np.clip(rate, o.detect_p_min, 1.0 - o.detect_p_min)
            else:  # version-1 map: a detection probability rising with the expected RSS
                p_det = o.detect_p_min + (1 - 2 * o.detect_p_min) / (
                    1 + np.exp(-(mu - o.detect_mid_dbm) / o.detect_width_db)
                )
            self.detection_probability = p_det
            miss = np.log1p(-p_det)
            c_obs = c_obs + np.log(p_det) - miss
            miss_total = miss.sum(axis=1)
            expected = p_det.sum(axis=1)
        else:
            miss_total = np.zeros(u)
            expected = np.zeros(u)
        # The log-likelihood of one AP is scale * (kernel(r') + c'), with r' the residual
        # pre-scaled so that kernel is log1p(r'^2) (Student) or r'^2 (Gaussian).
        if o.likelihood == "gaussian":
            scale, pre = -1.0, 1.0 / math.sqrt(2.0)
            self._student = False
        elif o.likelihood == "student":
            scale, pre = -(o.nu + 1.0) / 2.0, 1.0 / math.sqrt(o.nu)
            self._student = True
        else:
            raise ValueError(f"unknown likelihood {o.likelihood!r}")
        self._scale = scale
        self._log_pre = F32(math.log(pre))
        # APs a scan at each unit is expected to hear (the detection model's; 0 without it)
        self.expected_detections = expected.astype(F32)  # (U,)
        self._e_units = np.empty(n, F32)
        self.expected_rss_dbm = mu  # (U, A) float64, for inspection and tests
        self.sigma_dbm = sigma
        self._mu = np.ascontiguousarray(mu.T, dtype=F32)  # (A, U)
        self._isig = np.ascontiguousarray((pre / sigma).T, dtype=F32)
        self._c = np.ascontiguousarray((c_obs / scale).T, dtype=F32)
        self._miss = (miss_total / scale).astype(F32)  # (U,)
        self._flat_mu = self._mu.reshape(-1)
        self._flat_isig = self._isig.reshape(-1)
        self._flat_c = self._c.reshape(-1)
        # particles' units, then the landmarks' units (probes)
        # per-unit path when there are no more units than particles (cheaper, same numbers)
        self.per_unit = u <= 3 * n
        # probes are free on the per-unit path; otherwise at most max_probes, spread out
        self.probe_landmarks = _spread_subset(
            radio_map, radio_map.n_landmarks if self.per_unit else o.max_probes
        )
        if o.model == "nearest":
            probe_units = self.probe_landmarks.copy()
        else:
            pos = radio_map.positions[self.probe_landmarks]
            probe_units = self.raster.cell_of(pos[:, 0], pos[:, 1])
        self.n_probes = n_p = probe_units.shape[0]
        self.units = np.zeros(n + n_p, np.intp)
        self.units[n:] = probe_units
        self.particle_units = self.units[:n]
        width = max(u, n + n_p)
        kc = min(CHUNK_APS, max(1, a))
        self._kc = kc
        self._m_buf = np.empty((kc + 1) * width, F32)
        self._s_buf = np.empty(kc * width, F32)
        self._cc_buf = np.empty(kc * width, F32)
        self._idx_buf = np.empty(kc * width, np.intp)
        self._acc2 = np.empty(width, F32)
        self._table = np.empty(u, F32)
        # the scan, filled by set_scan_all: AP row offsets and RSS as (A, 1) columns
        self._obs = np.zeros(max(a, 1), np.intp)
        self._obs_off = np.zeros((max(a, 1), 1), np.intp)
        self._z = np.zeros((max(a, 1), 1), F32)
        self._cells = CellIndexer(self.raster, n)
        if o.model == "nearest":
            self._cell = np.empty(n, np.intp)
            self._cand = np.empty(n, np.intp)
            self._d2 = np.empty(n, F32)
            self._t = np.empty(n, F32)
            self._best = np.empty(n, F32)
            self._closer = np.empty(n, bool)

    # -- unit lookup ------------------------------------------------------------------------

    def units_of(self, xy: NDArray[np.float32]) -> NDArray[np.intp]:
        """Fill and return the particles' units for positions ``xy`` ``(2, N)`` metres."""
        out = self.particle_units
        if self.options.model == "interpolated":
            return self._cells.fill(xy, out)
        cell = self._cells.fill(xy, self._cell)
        x, y = xy[0], xy[1]
        for k in range(self._cand_cols.shape[0]):
            self._cand_cols[k].take(cell, out=self._cand, mode="clip")
            self._lx.take(self._cand, out=self._d2, mode="clip")
            np.subtract(x, self._d2, out=self._d2)
            np.multiply(self._d2, self._d2, out=self._d2)
            self._ly.take(self._cand, out=self._t, mode="clip")
            np.subtract(y, self._t, out=self._t)
            np.multiply(self._t, self._t, out=self._t)
            np.add(self._d2, self._t, out=self._d2)
            if k == 0:
                np.copyto(self._best, self._d2)
                np.copyto(out, self._cand)
            else:
                np.less(self._d2, self._best, out=self._closer)
                np.copyto(self._best, self._d2, where=self._closer)
                np.copyto(out, self._cand, where=self._closer)
        return out

    # -- scoring ----------------------------------------------------------------------------

    def set_scan_all(self, aps: list[int], rss_dbm: list[float]) -> None:
        """Put the scored APs of a scan (column indexes, dBm) in order; ``len(aps) <= A``."""
        k = len(aps)
        self._obs[:k] = aps
        self._obs_off[:k, 0] = self._obs[:k]
        self._obs_off[:k, 0] *= self.n_units
        self._z[:k, 0] = rss_dbm

    def temper_for(self, k: int) -> float:
        """The tempering exponent applied to a scan with ``k`` scored APs."""
        t = self.options.temper
        if t == "auto":
            return min(1.0, self.options.k_eff / max(k, 1))
        return float(t)

    def expected_at(self, w: NDArray[np.float32], total: float) -> float:
        """The weighted mean (weights ``w`` summing to ``total``) over the particles of the
        number of APs a scan at their unit is expected to hear (``units_of`` current)."""
        e = self.expected_detections.take(self.particle_units, out=self._e_units, mode="clip")
        return float(np.dot(e, w)) / total

    def unit_loglik(self, k: int, heard_only: bool = False) -> NDArray[F32]:
        """Tempered log-likelihood of the scan (``set_scan_all``) at every unit.
        ``heard_only``: the RSS of the scan's APs alone, without the detection terms (a
        partial scan says nothing about the APs it lacks)."""
        u = self.n_units
        table = self._table
        for s in range(0, k, self._kc):
            e = min(k, s + self._kc) - s
            m, sg = self._rows(e, u)
            self._mu.take(self._obs[s : s + e], axis=0, out=m[:e], mode="clip")
            self._isig.take(self._obs[s : s + e], axis=0, out=sg, mode="clip")
            cc = self._cc_rows(e, u)
            if heard_only:
                self._sigma_only(sg, cc)
            else:
                self._c.take(self._obs[s : s + e], axis=0, out=cc, mode="clip")
            self._score(s, e, m, sg, cc)
            if s == 0:
                if heard_only:
                    m[e].fill(0.0)
                else:
                    np.copyto(m[e], self._miss)
            self._accumulate(s, e, m, table)
        np.multiply(table, self._scale * self.temper_for(k), out=table)
        return table

    def loglik(self, k: int, out: NDArray[F32], heard_only: bool = False) -> NDArray[F32]:
        """Tempered log-likelihood of the scan for every entry of ``units`` into ``out``
        (``heard_only``: as in :meth:`unit_loglik`).

        The particles' units must be current (``units_of``). ``k >= 1`` APs must be set.
        """
        if self.per_unit:
            return self.unit_loglik(k, heard_only).take(self.units, out=out, mode="clip")
        units = self.units
        w = units.shape[0]
        for s in range(0, k, self._kc):
            e = min(k, s + self._kc) - s
            idx = self._idx_buf[: e * w].reshape(e, w)
            np.add(self._obs_off[s : s + e], units, out=idx)
            m, sg = self._rows(e, w)
            cc = self._cc_rows(e, w)
            self._flat_mu.take(idx, out=m[:e], mode="clip")
            self._flat_isig.take(idx, out=sg, mode="clip")
            if heard_only:
                self._sigma_only(sg, cc)
            else:
                self._flat_c.take(idx, out=cc, mode="clip")
            self._score(s, e, m, sg, cc)
            if s == 0:
                if heard_only:
                    m[e].fill(0.0)
                else:
                    self._miss.take(units, out=m[e], mode="clip")
            self._accumulate(s, e, m, out)
        np.multiply(out, self._scale * self.temper_for(k), out=out)
        return out

    def _rows(self, e: int, w: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Contiguous ``(e + 1, w)`` residual rows (the last for the miss term) and
        ``(e, w)`` inverse-sigma rows."""
        return (
            self._m_buf[: (e + 1) * w].reshape(e + 1, w),
            self._s_buf[: e * w].reshape(e, w),
        )

    def _sigma_only(self, sg: NDArray[np.float32], cc: NDArray[np.float32]) -> None:
        """``cc`` = the constant term without detection, ``-log sigma / scale``, from the
        inverse-sigma rows ``sg`` (``pre / sigma``)."""
        np.log(sg, out=cc)
        np.subtract(cc, self._log_pre, out=cc)
        np.multiply(cc, F32(1.0 / self._scale), out=cc)

    def _cc_rows(self, e: int, w: int) -> NDArray[np.float32]:
        """Contiguous ``(e, w)`` rows for the constant terms."""
        return self._cc_buf[: e * w].reshape(e, w)

    def _score(
        self,
        s: int,
        e: int,
        m: NDArray[np.float32],
        sg: NDArray[np.float32],
        cc: NDArray[np.float32],
    ) -> None:
        """Rows ``m[:e]`` hold mu; leave ``kernel(r') + c'`` there."""
        r = m[:e]
        np.subtract(self._z[s : s + e], r, out=r)
        np.multiply(r, sg, out=r)
        np.multiply(r, r, out=r)
        if self._student:
            np.log1p(r, out=r)
        np.add(r, cc, out=r)

    def _accumulate(
        self, s: int, e: int, m: NDArray[np.float32], total: NDArray[np.float32]
    ) -> None:
        """First chunk (``s == 0``): ``total`` = column sums of ``m[:e + 1]`` (the AP rows
        and the miss row); later chunks: ``total`` += column sums of ``m[:e]``."""
        if s == 0:
            np.add.reduce(m, axis=0, out=total)
        else:
            acc = self._acc2[: m.shape[1]]
            np.add.reduce(m[:e], axis=0, out=acc)
            np.add(total, acc, out=total)


def _spread_subset(radio_map: RadioMap, limit: int) -> NDArray[np.intp]:
    """Indexes of at most ``limit`` landmarks spread over the map (all when there are fewer):
    the first landmark in each cell of a raster with about ``limit`` cells."""
    n_l = radio_map.n_landmarks
    if n_l <= limit:
        return np.arange(n_l, dtype=np.intp)
    x0, y0, x1, y1 = radio_map.bounds
    cell = math.sqrt((x1 - x0) * (y1 - y0) / max(limit, 1))
    while True:
        cells = Raster(radio_map.bounds, cell).cell_of(
            radio_map.positions[:, 0], radio_map.positions[:, 1]
        )
        _, first = np.unique(cells, return_index=True)
        if first.shape[0] <= limit:
            return np.sort(first).astype(np.intp)
        cell *= 1.1


def _sigma_per_ap(radio_map: RadioMap, o: MeasurementOptions) -> NDArray[np.float64]:
    """Per-AP RSS sigma (dB): pooled from the map's std where known, else ``sigma_dbm``."""
    a = radio_map.n_aps
    sigma = np.full(a, float(o.sigma_dbm))
    std = radio_map.std
    if o.use_map_std and std is not None:
        cnt = radio_map.count
        weights = np.where(np.isnan(std), 0.0, 1.0 if cnt is None else np.maximum(cnt - 1, 0))
        var = np.where(np.isnan(std), 0.0, std * std)
        wsum = weights.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            pooled = np.sqrt((weights * var).sum(axis=0) / wsum)
        # shrink towards sigma_dbm where the map holds few samples of an AP
        prior_w = 5.0
        shrunk = np.sqrt(
            (np.nan_to_num(pooled) ** 2 * wsum + o.sigma_dbm**2 * prior_w) / (wsum + prior_w)
        )
        sigma = np.where(wsum > 0, shrunk, sigma)
    return np.clip(sigma, o.sigma_min_dbm, o.sigma_max_dbm)


def _filled_rss(radio_map: RadioMap, o: MeasurementOptions) -> NDArray[np.float64]:
    return np.where(np.isnan(radio_map.rss), o.floor_dbm, radio_map.rss)


def _nearest_field(
    radio_map: RadioMap, o: MeasurementOptions
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Landmark fingerprints as they are (NaN -> floor), no extra variance."""
    mu = _filled_rss(radio_map, o)
    return mu, np.zeros_like(mu)


def _gp_field(
    radio_map: RadioMap, points: NDArray[np.float64], spacing_m: float, o: MeasurementOptions
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Kriging of every AP's fingerprint at ``points``: mean (G, A) dBm, variance (G, 1) dB^2."""
    y = _filled_rss(radio_map, o)  # (L, A)
    mean, var = _krige(radio_map.positions, y, points, spacing_m, o)
    lo = min(float(np.nanmin(radio_map.rss)) if np.any(~np.isnan(radio_map.rss)) else -100.0,
             o.floor_dbm)  # fmt: skip
    np.clip(mean, lo - 5.0, 0.0, out=mean)
    return mean, var * o.gp_sigma_db**2


def _krige(
    pos: NDArray[np.float64],
    y: NDArray[np.float64],
    points: NDArray[np.float64],
    spacing_m: float,
    o: MeasurementOptions,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Simple kriging of the columns of ``y`` (L, A) at landmarks ``pos`` to ``points``
    about each column's mean: (G, A) values and (G, 1) correlation-scale variance in [0, 1]."""
    length = max(o.gp_length_factor * spacing_m, 1e-3)
    prior = y.mean(axis=0)  # (A,)
    kernel = _KERNELS[o.gp_kernel]
    k_ll = kernel(_pairwise(pos, pos), length)
    k_ll[np.diag_indices_from(k_ll)] += o.gp_nugget
    chol = np.linalg.cholesky(k_ll)
    alpha = np.linalg.solve(chol.T, np.linalg.solve(chol, y - prior))  # (L, A)
    mean = np.empty((points.shape[0], y.shape[1]))
    var = np.empty((points.shape[0], 1))
    chunk = max(1, 250_000 // max(1, pos.shape[0]))  # (g, L) blocks of <= 2 MB: a low peak
    for s in range(0, points.shape[0], chunk):
        k_pl = kernel(_pairwise(points[s : s + chunk], pos), length)  # (g, L)
        mean[s : s + chunk] = prior + k_pl @ alpha
        v = np.linalg.solve(chol, k_pl.T)  # (L, g)
        var[s : s + chunk, 0] = np.clip(1.0 - np.sum(v * v, axis=0), 0.0, 1.0)
    return mean, var


def landmark_detection_rate(radio_map: RadioMap, prior_scans: float) -> NDArray[np.float64] | None:
    """Posterior-mean detection rate (L, A) of each AP at each landmark, or None when the
    map has no ``count`` and ``n_scans`` (version 1).

    Beta prior of strength ``prior_scans`` (in scans) centred on the AP's map-wide rate
    (its detections over all scans), so 0 of 1 and 1 of 1 are not certainties and a
    landmark with many scans speaks for itself: ``(c + s p_a) / (n + s)``.
    """
    cnt, n_scans = radio_map.count, radio_map.n_scans
    if cnt is None or n_scans is None:
        return None
    c = cnt.astype(np.float64)
    n = n_scans.astype(np.float64)[:, None]
    p_ap = (c.sum(axis=0) + 0.5) / (float(n.sum()) + 1.0)  # (A,), never exactly 0 or 1
    return (c + prior_scans * p_ap) / (n + prior_scans)


def _rate_field(
    radio_map: RadioMap,
    points: NDArray[np.float64],
    o: MeasurementOptions,
    spacing_m: float | None = None,
) -> NDArray[np.float64] | None:
    """Detection rate (U, A) per unit: the landmarks' own (``nearest``, ``spacing_m`` None)
    or kriged between them like the RSS field, clipped into [0, 1]. None for v1 maps."""
    rate = landmark_detection_rate(radio_map, o.detect_prior_scans)
    if rate is None or spacing_m is None:
        return rate
    field, _ = _krige(radio_map.positions, rate, points, spacing_m, o)
    return np.clip(field, 0.0, 1.0, out=field)


def _pairwise(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])


def _matern32(d: NDArray[np.float64], length_m: float) -> NDArray[np.float64]:
    s = math.sqrt(3.0) * d / length_m
    return (1.0 + s) * np.exp(-s)


def _matern12(d: NDArray[np.float64], length_m: float) -> NDArray[np.float64]:
    return np.exp(-d / length_m)


_KERNELS = {"matern12": _matern12, "matern32": _matern32}


class FloorMeasurementModel:
    """Scores scans on a map with several floors: one :class:`MeasurementModel` per floor
    (its landmarks only, the map's bounds and AP columns), each particle scored by its own
    floor's model. The probes are every floor's probes, floor by floor.

    Same use as :class:`MeasurementModel`, except that :meth:`loglik` also takes the
    particles' floor indexes (``0 .. F-1`` into ``floor_ids``). Costs F single-floor models;
    no allocation per call.
    """

    def __init__(self, radio_map: RadioMap, n_particles: int, options: MeasurementOptions) -> None:
        self.map = radio_map
        self.options = options
        self.n = n = int(n_particles)
        self.floor_ids = radio_map.floor_ids
        self.models = [MeasurementModel(radio_map.floor_map(f), n, options) for f in self.floor_ids]
        rows = [radio_map.floor_landmarks(f) for f in self.floor_ids]
        self.probe_landmarks = np.concatenate(
            [r[m.probe_landmarks] for r, m in zip(rows, self.models, strict=True)]
        ).astype(np.intp)
        self.probe_floors = np.concatenate(
            [np.full(m.n_probes, i, np.intp) for i, m in enumerate(self.models)]
        )
        self.n_probes = int(self.probe_landmarks.shape[0])
        self._outs = [np.empty(n + m.n_probes, F32) for m in self.models]
        self._mask = np.empty(n, bool)
        # every floor's units in one numbering, floor by floor (the receiver's RSS offset
        # reads the expected RSS of a particle on its floor from one table)
        self.unit_offsets = np.cumsum([0] + [m.n_units for m in self.models[:-1]]).astype(np.intp)

    def stacked_tables(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Every floor's expected RSS and sigma (dBm, dB) stacked floor by floor:
        ``(sum of the floors' units, A)`` each, in :meth:`stacked_units`' numbering."""
        return (
            np.concatenate([m.expected_rss_dbm for m in self.models]),
            np.concatenate([m.sigma_dbm for m in self.models]),
        )

    def stacked_probe_tables(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The probes' expected RSS and sigma, ``(n_probes, A)``, in the probes' order."""
        n = self.n
        return (
            np.concatenate([m.expected_rss_dbm[m.units[n:]] for m in self.models]),
            np.concatenate([m.sigma_dbm[m.units[n:]] for m in self.models]),
        )

    def stacked_units(
        self,
        idx: NDArray[np.intp],
        floor_index: NDArray[np.intp],
        out: NDArray[np.intp],
        scratch: tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]],
    ) -> NDArray[np.intp]:
        """The stacked unit (:meth:`stacked_tables`) of particles ``idx`` on their floors
        (``floor_index`` of all particles, ``units_of`` current) into ``out``; ``scratch``:
        two integer buffers and a boolean one of ``idx``'s length. No allocation."""
        floors, units, on = scratch
        floor_index.take(idx, out=floors, mode="clip")
        for i, m in enumerate(self.models):
            m.particle_units.take(idx, out=units, mode="clip")
            np.add(units, self.unit_offsets[i], out=units)
            np.equal(floors, i, out=on)
            np.copyto(out, units, where=on)
        return out

    def units_of(self, xy: NDArray[np.float32]) -> None:
        """Every floor model's units for positions ``xy`` ``(2, N)`` metres."""
        for m in self.models:
            m.units_of(xy)

    def set_scan_all(self, aps: list[int], rss_dbm: list[float]) -> None:
        """The scan for every floor (the floors share the AP columns)."""
        for m in self.models:
            m.set_scan_all(aps, rss_dbm)

    def temper_for(self, k: int) -> float:
        """The tempering exponent (the same on every floor)."""
        return self.models[0].temper_for(k)

    def expected_at(
        self, w: NDArray[np.float32], total: float, floor_index: NDArray[np.intp]
    ) -> float:
        """:meth:`MeasurementModel.expected_at`, each particle on its own floor."""
        acc = 0.0
        for i, m in enumerate(self.models):
            np.equal(floor_index, i, out=self._mask)
            e = m.expected_detections.take(m.particle_units, out=m._e_units, mode="clip")
            np.multiply(e, self._mask, out=e)
            acc += float(np.dot(e, w))
        return acc / total

    def loglik(
        self,
        k: int,
        out: NDArray[F32],
        floor_index: NDArray[np.intp],
        heard_only: bool = False,
    ) -> NDArray[F32]:
        """Tempered log-likelihood of the scan for each particle on its floor
        (``floor_index``, ``(N,)``), then each probe on its own floor, into ``out``
        (``heard_only``: :meth:`MeasurementModel.unit_loglik`)."""
        n, off = self.n, self.n
        for i, m in enumerate(self.models):
            o = m.loglik(k, self._outs[i], heard_only)
            np.equal(floor_index, i, out=self._mask)
            np.copyto(out[:n], o[:n], where=self._mask)
            out[off : off + m.n_probes] = o[n:]
            off += m.n_probes
        return out
