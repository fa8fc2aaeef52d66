"""Online estimate of the receiver's RSS offset against the radio map (device calibration).

[P] pure: no I/O, clock or randomness. Issue 14: the robot's adapter, the survey phone and a
SensDug dongle do not read the same dBm; a common offset ``o`` (dB, device minus map) shifts
every detected reading of a scan. The filter subtracts the current estimate from the
readings before scoring them.

An offset common to all APs is identifiable from one scan only jointly with the place. The
estimator therefore never uses the filter's belief (a wrong pose must not teach it a wrong
offset): it marginalises the place over the map's landmarks (the filter's probes), pose-free.
Per scan of ``k`` known APs with raw readings ``z_j``:

1. at every landmark ``l``, the residuals ``d_lj = z_j - mu_lj`` of the APs the map expects
   there above ``valid_min_dbm`` (far enough above the detection floor that an offset does
   not move them across it; weaker ones say nothing about the offset); the
   offset-invariant misfit ``sum w (d - mean d)^2`` (``w = 1 / sigma^2``), plus a penalty
   per AP heard where the map expects it below that level, ranks the landmarks;
2. at the ``top`` best, the tempered Student-t log-likelihood (the measurement model's
   ``nu``, ``k_eff``) of the residuals minus each offset of a fixed grid
   (``min_db`` .. ``max_db``, ``step_db``), ``log-sum-exp`` over those landmarks: the scan's
   log-evidence per offset;
3. the evidence is accumulated with the forgetting factor ``forget`` per scan (an adapter
   warms up, a dongle is swapped) under a Gaussian prior ``N(0, prior_sigma_db^2)``.

The offset applied (``offset_db``) is the posterior mode (refined between grid points) once
at least ``min_scans`` scans were seen and the posterior's standard deviation is at most
``max_std_db``; it is engaged when ``|mode| >= engage_db`` and released when ``|mode| <
release_db`` (hysteresis), so a receiver that matches the map keeps the exact readings.

The defaults keep an offset that is not well determined out (UJI month 02, where the walk
reads like its survey): the pose-free estimate is applied only after ``min_free_scans`` =
3.5 scans of evidence (12 scans at one place count about 3.1: a static point never applies
its biased few-scan estimate), the prior ``N(0, 4^2)`` shrinks it toward 0, the evidence is
forgotten slowly (``forget`` 0.995: a walk's local few-dB mismatches average out instead of
being tracked), and it engages from 3.5 dB (released under 2.5). Measured in
``docs/benchmarks.md`` (device calibration).

Every buffer is allocated at construction; :meth:`observe` allocates only numpy's small
constant-size temporaries.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

F32 = np.float32


class RssOffsetEstimator:
    """Receiver RSS offset (dB, device minus map) from scans, pose-free.

    Args:
        mu_dbm: ``(P, A)`` expected RSS at the ``P`` probe landmarks (dBm).
        sigma_dbm: ``(P, A)`` RSS sigma there (dB, > 0).
        enabled: False: ``observe`` does nothing and ``offset_db`` stays 0 (or what
            :meth:`reset` set).
        Other arguments: see the module docstring.
    """

    def __init__(
        self,
        mu_dbm: NDArray[np.floating],
        sigma_dbm: NDArray[np.floating],
        unit_mu_dbm: NDArray[np.float64] | None = None,
        unit_sigma_dbm: NDArray[np.float64] | None = None,
        *,
        enabled: bool = True,
        belief_points: int = 16,
        min_db: float = -20.0,
        max_db: float = 20.0,
        step_db: float = 1.0,
        forget: float = 0.995,
        top: int = 8,
        valid_min_dbm: float = -85.0,
        nu: float = 4.0,
        k_eff: float = 6.0,
        min_aps: int = 3,
        prior_sigma_db: float = 4.0,
        min_scans: int = 4,
        max_std_db: float = 1.5,
        engage_db: float = 3.5,
        release_db: float = 2.5,
        free_engage_db: float = 4.0,
        min_free_scans: float = 3.5,
        max_free_std_db: float = 2.5,
        max_gap_nats: float = 2.0,
        settled_stride: int = 8,
    ) -> None:
        mu = np.asarray(mu_dbm, dtype=np.float64)
        sig = np.asarray(sigma_dbm, dtype=np.float64)
        if mu.ndim != 2 or mu.shape != sig.shape:
            raise ValueError(
                f"mu_dbm and sigma_dbm must be (P, A) alike, got {mu.shape}, {sig.shape}"
            )
        if not (max_db > min_db and step_db > 0 and 0.0 < forget <= 1.0):
            raise ValueError("need max_db > min_db, step_db > 0 and 0 < forget <= 1")
        if not 0.0 <= release_db <= engage_db:
            raise ValueError("need 0 <= release_db <= engage_db")
        self.enabled = bool(enabled)
        p, a = mu.shape
        self.n_probes, self.n_aps = p, a
        self._mu = np.ascontiguousarray(mu.T, dtype=F32)  # (A, P)
        self._isig = np.ascontiguousarray(1.0 / np.maximum(sig, 1e-3).T, dtype=F32)
        self._valid = np.ascontiguousarray(np.greater_equal(mu.T, valid_min_dbm))  # (A, P)
        self.grid_db = np.arange(min_db, max_db + 0.5 * step_db, step_db, dtype=np.float64)
        g = self.grid_db.shape[0]
        self._grid32 = self.grid_db.astype(F32)
        self._grid2 = self.grid_db * self.grid_db
        self._step_db = float(step_db)
        self.forget = float(forget)
        self.top = q = max(1, min(int(top), p))
        self.nu = float(nu)
        self.k_eff = float(k_eff)
        self.min_aps = int(min_aps)
        self.min_scans = int(min_scans)
        self.max_std_db = float(max_std_db)
        self.engage_db = float(engage_db)
        self.release_db = float(release_db)
        self._pre = F32(1.0 / math.sqrt(self.nu))
        # a heard AP the map expects below valid_min_dbm: about a 2.5-sigma residual
        self._c_weak = F32(math.log1p(2.5**2 / self.nu))
        self._gauss_weak = F32(0.5 * 2.5**2)
        self._prior = -0.5 * (self.grid_db / float(prior_sigma_db)) ** 2  # (G,)
        ka = max(a, 1)
        self._z = np.zeros((ka, 1), F32)
        self._aps = np.zeros(ka, np.intp)
        self._d = np.empty((ka, p), F32)  # residuals
        self._s = np.empty((ka, p), F32)  # 1 / sigma
        self._v = np.empty((ka, p), bool)
        self._w = np.empty((ka, p), F32)
        self._t = np.empty((ka, p), F32)
        self._score = np.empty(p, F32)
        self._wsum = np.empty(p, F32)
        self._dsum = np.empty(p, F32)
        self._nweak = np.empty(p, F32)
        self._sel = np.zeros(q, np.intp)
        self._unit_mu = unit_mu_dbm
        self._unit_sig = unit_sigma_dbm
        self.valid_min_dbm = float(valid_min_dbm)
        mb = int(belief_points) if unit_mu_dbm is not None else 0
        self.belief_points = mb
        rows = max(q, mb)
        self._r = np.empty((rows, ka, g), F32)
        self._wq = np.empty((rows, ka, 1), bool)  # weak: the map expects the AP below valid
        self._dq = np.empty((ka, q), F32)
        self._sq = np.empty((ka, q), F32)
        self._vsel = np.empty((ka, q), bool)
        self._ll = np.empty((rows, g), F32)
        self._bw = np.empty((rows, 1), F32)
        self._bmu = np.empty((max(mb, 1), a), np.float64)
        self._bsig = np.empty((max(mb, 1), a), np.float64)
        self._b64 = np.empty((max(mb, 1), ka), np.float64)
        self._bd = np.empty((max(mb, 1), ka), F32)
        self._bs = np.empty((max(mb, 1), ka), F32)
        self._bv = np.empty((max(mb, 1), ka), bool)
        self._belief = np.zeros(g, np.float64)
        self.belief_scans = 0.0
        self.belief_rejected = 0
        self.max_gap_nats = float(max_gap_nats)
        self.free_engage_db = float(free_engage_db)
        self.min_free_scans = float(min_free_scans)
        self.max_free_std_db = float(max_free_std_db)
        self.settled_stride = max(1, int(settled_stride))
        self._tick = 0
        self._pending = 0.0
        self._observed = False
        self._weight = 1.0
        self.source = "none"  # what the applied offset comes from: "none", "free", "belief"
        self._free_peak = math.inf
        self._scan = np.empty(g, np.float64)
        self._evidence = np.zeros(g, np.float64)
        self._post = np.empty(g, np.float64)
        self.scans = 0.0
        self.offset_db = 0.0
        self.mode_db = 0.0
        self.std_db = math.inf

    def reset(self, offset_db: float | None = None, weight_scans: float = 0.0) -> None:
        """Forget the evidence. With ``offset_db`` (a persisted estimate): start from it,
        applied at once, with the evidence of ``weight_scans`` scans of about 1.5 dB each
        centred on it (0: only applied until the scans say otherwise)."""
        self._evidence.fill(0.0)
        self._belief.fill(0.0)
        self.scans = 0.0
        self.belief_scans = 0.0
        self._tick = 0
        self._pending = 0.0
        self.std_db = math.inf
        if offset_db is None or not math.isfinite(offset_db):
            self.offset_db = self.mode_db = 0.0
            return
        o = float(np.clip(offset_db, self.grid_db[0], self.grid_db[-1]))
        self.offset_db = self.mode_db = o
        if weight_scans > 0.0:
            self._belief[:] = -0.5 * weight_scans * ((self.grid_db - o) / 1.5) ** 2
            self.scans = self.belief_scans = self.min_scans

    def observe(self, aps: Sequence[int], rss_dbm: Sequence[float], weight: float = 1.0) -> bool:
        """Take one scan's raw readings (map AP columns, dBm, as the receiver reported them),
        counted as ``weight`` scans (the filter gives the n-th scan at one place 1/n: the
        map's error there is the same for all of them). Returns whether the scan counted
        (enabled and at least ``min_aps`` APs)."""
        k = len(aps)
        self._observed = False
        if not self.enabled or k < self.min_aps:
            return False
        self._pending += weight
        if self.belief_scans >= self.min_scans:  # settled: every settled_stride-th scan
            self._tick += 1
            if self._tick < self.settled_stride:
                return False
        self._tick = 0
        weight, self._pending = self._pending, 0.0
        self._observed = True
        self._weight = weight
        self._aps[:k] = aps
        self._z[:k, 0] = rss_dbm
        ix = self._aps[:k]
        d, s, v, w, t = self._d[:k], self._s[:k], self._v[:k], self._w[:k], self._t[:k]
        self._mu.take(ix, axis=0, out=d, mode="clip")
        self._isig.take(ix, axis=0, out=s, mode="clip")
        self._valid.take(ix, axis=0, out=v, mode="clip")
        np.subtract(self._z[:k], d, out=d)  # d = z - mu
        # rank landmarks by the offset-invariant Gaussian misfit of the valid APs
        np.multiply(s, s, out=w)
        np.multiply(w, v, out=w)  # w = v / sigma^2
        np.add.reduce(w, axis=0, out=self._wsum)
        np.multiply(w, d, out=t)
        np.add.reduce(t, axis=0, out=self._dsum)  # sum w d
        np.multiply(t, d, out=t)
        np.add.reduce(t, axis=0, out=self._score)  # sum w d^2
        np.maximum(self._wsum, F32(1e-6), out=self._wsum)
        np.multiply(self._dsum, self._dsum, out=self._dsum)
        np.divide(self._dsum, self._wsum, out=self._dsum)
        np.subtract(self._score, self._dsum, out=self._score)  # misfit
        np.add.reduce(v, axis=0, out=self._nweak, dtype=F32)
        np.subtract(F32(k), self._nweak, out=self._nweak)
        np.multiply(self._nweak, F32(2.0) * self._gauss_weak, out=self._nweak)
        np.add(self._score, self._nweak, out=self._score)  # 2 x the negative log-lik
        q = self.top
        if q < self.n_probes:
            self._sel[:] = np.argpartition(self._score, q - 1)[:q]
        else:
            self._sel[:] = np.arange(q)
        # Student-t log-likelihood of (d - o) / sigma on the offset grid at the chosen ones
        sel = self._sel
        dq, sq, vq = self._dq[:k, :q], self._sq[:k, :q], self._vsel[:k, :q]
        d.take(sel, axis=1, out=dq, mode="clip")
        s.take(sel, axis=1, out=sq, mode="clip")
        v.take(sel, axis=1, out=vq, mode="clip")
        r = self._r[:q, :k]
        np.subtract(dq.T[:, :, None], self._grid32, out=r)
        np.multiply(r, sq.T[:, :, None], out=r)
        np.logical_not(vq.T[:, :, None], out=self._wq[:q, :k])
        self._bw[:q].fill(1.0)
        self._free_peak = self._mixture(q, k)
        self._accumulate(self._evidence, weight)
        self.scans += weight
        self._decide()
        return True

    def observe_belief(
        self,
        aps: Sequence[int],
        rss_dbm: Sequence[float],
        units: NDArray[np.intp],
        weights: NDArray[np.float32],
    ) -> bool:
        """Take one scan's raw readings against a converged belief: the map's expected RSS
        at the raster ``units`` of ``belief_points`` particles with their ``weights``. The
        caller vouches that the belief is converged and explains the scan; the belief's
        evidence, once ``min_scans`` scans long, decides the offset (it is unbiased where the
        pose-free one is not: a landmark is rarely where the robot is)."""
        k = len(aps)
        m = units.shape[0]
        if not self._observed or self._unit_mu is None or m > self.belief_points:
            return False
        weight = self._weight  # the scans since the last observed one, as observe counted
        self._aps[:k] = aps
        self._z[:k, 0] = rss_dbm
        ix = self._aps[:k]
        bmu, bsig = self._bmu[:m], self._bsig[:m]
        self._unit_mu.take(units, axis=0, out=bmu, mode="clip")
        self._unit_sig.take(units, axis=0, out=bsig, mode="clip")
        bd, bs, bv = self._bd[:m, :k], self._bs[:m, :k], self._bv[:m, :k]
        b64 = self._b64[:m, :k]
        bmu.take(ix, axis=1, out=b64, mode="clip")
        np.copyto(bd, b64, casting="same_kind")  # small: (m, k) float32 from here on
        bsig.take(ix, axis=1, out=b64, mode="clip")
        np.copyto(bs, b64, casting="same_kind")
        np.greater_equal(bd, F32(self.valid_min_dbm), out=bv)
        np.subtract(self._z[:k, 0], bd, out=bd)  # z - mu
        np.maximum(bs, F32(1e-3), out=bs)
        r = self._r[:m, :k]
        np.subtract(bd[:, :, None], self._grid32, out=r)
        np.divide(r, bs[:, :, None], out=r)
        np.logical_not(bv[:, :, None], out=self._wq[:m, :k])
        np.copyto(self._bw[:m, 0], weights)
        peak = self._mixture(m, k)
        if peak < self._free_peak - self.max_gap_nats:  # the best landmarks explain it better
            self.belief_rejected += 1
            return False
        self._accumulate(self._belief, weight)
        self.belief_scans += weight
        self._decide()
        return True

    def _mixture(self, q: int, k: int) -> float:
        """The scan's log-evidence per offset, log sum_i bw_i exp(tempered Student-t
        log-likelihood of rows ``r[i]`` = (d - o) / sigma), up to the returned constant
        (the best row's best offset's log-likelihood)."""
        r = self._r[:q, :k]
        ll = self._ll[:q]
        np.multiply(r, self._pre, out=r)
        np.multiply(r, r, out=r)
        np.log1p(r, out=r)
        np.copyto(r, self._c_weak, where=self._wq[:q, :k])
        np.add.reduce(r, axis=1, out=ll)
        temper = min(1.0, self.k_eff / k)
        np.multiply(ll, F32(-0.5 * (self.nu + 1.0) * temper), out=ll)
        peak = float(ll.max())
        np.subtract(ll, F32(peak), out=ll)
        np.exp(ll, out=ll)
        np.multiply(ll, self._bw[:q], out=ll)
        np.add.reduce(ll, axis=0, out=self._scan)
        np.maximum(self._scan, 1e-300, out=self._scan)
        np.log(self._scan, out=self._scan)
        return peak

    def _accumulate(self, evidence: NDArray[np.float64], weight: float) -> None:
        """``evidence`` <- forget^weight x evidence + weight x the last scan's."""
        np.multiply(evidence, self.forget**weight, out=evidence)
        np.multiply(self._scan, weight, out=self._scan)
        np.add(evidence, self._scan, out=evidence)

    def _decide(self) -> None:
        """Posterior mode (parabolic refinement), its std, and the applied offset."""
        post = self._post
        use_belief = self.belief_scans >= self.min_scans
        np.add(self._belief if use_belief else self._evidence, self._prior, out=post)
        i = int(post.argmax())
        mode = float(self.grid_db[i])
        if 0 < i < post.shape[0] - 1:
            a, b, c = float(post[i - 1]), float(post[i]), float(post[i + 1])
            den = a - 2.0 * b + c
            if den < 0.0:
                mode += self._step_db * 0.5 * (a - c) / den
        peak = float(post[i])
        np.subtract(post, peak, out=post)
        np.exp(post, out=post)
        total = float(post.sum())
        mean = float(np.dot(post, self.grid_db)) / total
        var = float(np.dot(post, self._grid2)) / total - mean * mean
        self.std_db = math.sqrt(max(var, 0.0) + self._step_db**2 / 12.0)
        self.mode_db = mode
        if not use_belief and (
            self.scans < self.min_free_scans or self.std_db > self.max_free_std_db
        ):
            return
        if use_belief and self.std_db > self.max_std_db:
            return
        engage = self.engage_db if use_belief else self.free_engage_db
        held = self.offset_db != 0.0 and abs(mode) >= self.release_db  # hysteresis
        self.offset_db = mode if held or abs(mode) >= engage else 0.0
        self.source = "none" if self.offset_db == 0.0 else "belief" if use_belief else "free"
