"""The filter's recovery stage: sensor resetting when the belief explains the scans badly.

[P] pure: randomness from the caller's ``numpy.random.Generator``, no clock.

Each update the filter hands over the log-likelihood of the scan at the map's probe
landmarks and the belief's log evidence. The test statistic is the scan's *gap*: the best
probe's log-likelihood minus the belief's log evidence (nats, tempered). A correct belief
has a gap too (real scans fit no landmark exactly, the best of many landmarks wins by chance,
the robot is between landmarks), of a size that depends on the building, so the trigger is
calibrated against the gaps this filter has seen, as augmented MCL compares short- and
long-term averages of the measurement likelihood:

* a fast average of the gap (weight ``1 - memory`` on the newest scan);
* a slow running mean and standard deviation of the gap (rate ``slow_rate``, a plain mean
  over the first ``1 / slow_rate`` scans), starting after every reset from a prior of
  ``prior_scans`` pseudo-scans of gap 0 with the standard deviation ``gap_floor`` (a correct
  belief explains a scan about as well as the best landmark), and updated with each gap
  clipped to ``mean + gap_hi * std`` so a lost spell does not teach it that lost is normal;
* ``z = (fast - mean) / max(std, gap_floor)``: from ``z = gap_lo`` to ``gap_hi`` the
  injected fraction rises linearly to ``max_fraction``.

:meth:`Recovery.inject` replaces that many particles (at fixed random slots) by draws
around probe landmarks in proportion to their likelihood of the recent scans (each earlier
scan discounted by ``memory``), with uniform headings. All buffers are allocated in
``__init__``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from haskond.resample import Resampler

F32 = np.float32
TWO_PI = 2.0 * math.pi


class Recovery:
    """Sensor resetting around the probe landmarks, triggered by a calibrated gap test.

    Args:
        n: particles.
        probe_xy_m: ``(P, 2)`` positions of the probe landmarks (m).
        spacing_m: the map's median landmark spacing; injected particles are spread with
            a 1-sigma of half of it (at least 5 cm).
        rng: draws the fixed injection slots at construction.
        enabled: False for ``recovery="off"``.
        gap_lo, gap_hi: the calibrated statistic ``z`` (in standard deviations of the gap)
            where injection starts and saturates.
        max_fraction: the largest injected fraction of ``n``.
        memory: per-scan discount of the fast gap average and of the accumulated probe
            log-likelihoods.
        slow_rate: rate of the slow gap statistics.
        gap_floor: the smallest standard deviation of the gap (nats).
        prior_scans: weight (scans) of the prior of the slow statistics after a reset.
    """

    def __init__(
        self,
        n: int,
        probe_xy_m: NDArray[np.float64],
        spacing_m: float,
        rng: np.random.Generator,
        *,
        enabled: bool,
        gap_lo: float,
        gap_hi: float,
        max_fraction: float,
        memory: float,
        slow_rate: float = 0.05,
        gap_floor: float = 1.0,
        prior_scans: float = 3.0,
    ) -> None:
        if not gap_hi > gap_lo:
            raise ValueError("recovery_gap_hi must exceed recovery_gap_lo")
        if not 0.0 < slow_rate <= 1.0 or not 0.0 <= memory < 1.0 or not gap_floor > 0.0:
            raise ValueError("need 0 < slow_rate <= 1, 0 <= memory < 1, gap_floor > 0")
        self.n = n
        self.enabled = enabled
        self.gap_lo, self.gap_hi = gap_lo, gap_hi
        self.memory = memory
        self.slow_rate = slow_rate
        self.gap_floor = gap_floor
        self.prior_scans = prior_scans
        n_l = probe_xy_m.shape[0]
        self._probe_sum = np.zeros(n_l, F32)
        self._probe_w = np.empty(n_l, F32)
        self.max_count = int(max_fraction * n)
        m_inj = max(self.max_count, 1)
        self._resampler = Resampler(n_l, m_inj, "systematic")
        self._slots = rng.permutation(n).astype(np.intp)
        self._pick = rng.permutation(m_inj).astype(np.intp)
        self._anc = np.empty(m_inj, np.intp)
        self._inj = np.empty(3 * m_inj, F32)
        self._noise = np.empty(3 * m_inj, F32)
        self._lm_x = probe_xy_m[:, 0].astype(F32)
        self._lm_y = probe_xy_m[:, 1].astype(F32)
        self._sigma = F32(max(spacing_m / 2.0, 0.05))
        self.reset()

    def reset(self) -> None:
        """Forget the accumulated evidence and the gap statistics (after a reset)."""
        self._probe_sum.fill(0.0)
        self.scans = 0
        self.gap = 0.0  # the last scan's gap (nats)
        self.fast = 0.0
        self.mean = 0.0
        self.var = self.gap_floor**2
        self.z = 0.0  # the last scan's calibrated statistic

    def count(self, probe_ll: NDArray[np.float32], log_evidence: float) -> int:
        """How many particles to re-seed, given this scan's (tempered) log-likelihood at
        the probes and the belief's log evidence for it. No allocation."""
        if not self.enabled or self.max_count == 0:
            return 0
        acc = self._probe_sum
        np.multiply(acc, float(self.memory), out=acc)
        np.add(acc, probe_ll, out=acc)
        g = float(np.maximum.reduce(probe_ll)) - log_evidence
        self.gap = g
        self.fast = g if self.scans == 0 else self.memory * self.fast + (1.0 - self.memory) * g
        std = max(math.sqrt(self.var), self.gap_floor)
        self.z = z = (self.fast - self.mean) / std
        # slow statistics: a running mean over the prior and the first scans, then an EMA
        self.scans += 1
        rate = max(self.slow_rate, 1.0 / (self.scans + self.prior_scans))
        d = min(g, self.mean + self.gap_hi * std) - self.mean
        self.mean += rate * d
        self.var += rate * ((1.0 - rate) * d * d - self.var)
        frac = (z - self.gap_lo) / (self.gap_hi - self.gap_lo)
        count = int(min(1.0, frac) * self.max_count) if frac > 0.0 else 0
        if count:
            pw = self._probe_w
            np.subtract(acc, float(np.maximum.reduce(acc)), out=pw)
            np.exp(pw, out=pw)
        return count

    def inject(self, state: NDArray[np.float32], count: int, rng: np.random.Generator) -> None:
        """Replace ``count`` (from :meth:`count`) particles of ``state`` (rows x, y, theta)
        by draws around the probe landmarks weighted by the accumulated likelihood.
        Positions are not clamped."""
        anc_all = self._resampler.draw(self._probe_w, rng)
        anc = self._anc[:count]
        anc_all.take(self._pick[:count], out=anc, mode="clip")
        inj = self._inj[: 3 * count].reshape(3, count)
        noise = self._noise[: 3 * count].reshape(3, count)
        rng.standard_normal(out=noise, dtype=F32)
        self._lm_x.take(anc, out=inj[0], mode="clip")
        self._lm_y.take(anc, out=inj[1], mode="clip")
        noise[:2] *= self._sigma
        inj[:2] += noise[:2]
        rng.random(out=inj[2], dtype=F32)
        inj[2] *= float(TWO_PI)
        inj[2] -= float(math.pi)
        slots = self._slots[:count]
        for r in range(3):
            state[r][slots] = inj[r]
