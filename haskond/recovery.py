"""The filter's recovery stage: sensor resetting when the belief explains the scans badly.

[P] pure: randomness from the caller's ``numpy.random.Generator``, no clock.

Each update the filter hands over the log-likelihood of the scan at the map's probe
landmarks and the belief's log evidence. :meth:`Recovery.count` decides how many particles
to re-draw; :meth:`Recovery.inject` replaces that many (at fixed random slots) by draws
around landmarks in proportion to their accumulated likelihood, with uniform headings.
All buffers are allocated in ``__init__``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from haskond.resample import Resampler

F32 = np.float32
TWO_PI = 2.0 * math.pi


class Recovery:
    """Sensor resetting around the probe landmarks.

    Args:
        n: particles.
        probe_xy_m: ``(P, 2)`` positions of the probe landmarks (m).
        spacing_m: the map's median landmark spacing; injected particles are spread with
            a 1-sigma of half of it (at least 5 cm).
        rng: draws the fixed injection slots at construction.
        enabled: False for ``recovery="off"``.
        gap_lo, gap_hi: the evidence gap (nats) where injection starts and saturates.
        max_fraction: the largest injected fraction of ``n``.
        memory: per-scan discount of the accumulated log-likelihoods.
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
    ) -> None:
        self.n = n
        self.enabled = enabled
        self.gap_lo, self.gap_hi = gap_lo, gap_hi
        self.memory = memory
        n_l = probe_xy_m.shape[0]
        self._evidence_sum = 0.0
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

    def reset(self) -> None:
        """Forget the accumulated evidence (after a reset of the belief)."""
        self._evidence_sum = 0.0
        self._probe_sum.fill(0.0)

    def count(self, probe_ll: NDArray[np.float32], log_evidence: float) -> int:
        """How many particles to re-seed, given this scan's (tempered) log-likelihood at
        the probes and the belief's log evidence for it. No allocation."""
        if not self.enabled or self.max_count == 0:
            return 0
        acc = self._probe_sum
        np.multiply(acc, float(self.memory), out=acc)
        np.add(acc, probe_ll, out=acc)
        self._evidence_sum = self.memory * self._evidence_sum + log_evidence
        best = float(np.maximum.reduce(acc))
        gap = best - self._evidence_sum
        frac = (gap - self.gap_lo) / (self.gap_hi - self.gap_lo)
        count = int(min(1.0, frac) * self.max_count) if frac > 0.0 else 0
        if count:
            pw = self._probe_w
            np.subtract(acc, float(best), out=pw)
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
