"""The filter's recovery stage: sensor resetting when the belief explains the scans badly.

[P] pure: randomness from the caller's ``numpy.random.Generator``, no clock.

Each update the filter hands over the log-likelihood of the scan at the map's probe
landmarks, the belief's log evidence and how far the odometry moved since the last scan.
The test statistic is the *gap*: the best probe's log-likelihood of the recent scans minus
the belief's (nats, tempered), each earlier scan discounted by ``memory`` per scan and by
``memory`` again per landmark spacing travelled (a scan taken elsewhere says little about
a landmark here). A correct belief has a gap too (real scans fit no landmark exactly, the
best of many landmarks wins by chance, the robot is between landmarks), of a size that
depends on the building, so the trigger is calibrated against the gaps this filter has seen,
as augmented MCL compares short- and long-term averages of the measurement likelihood:

* for the first ``prior_scans`` scans after a reset the reference is the prior: mean 0 (a
  correct belief explains the scans about as well as the best landmark), standard
  deviation ``gap_floor``; a wrong lock during global localisation is judged against it;
* then a running mean and standard deviation of the gap (a plain mean at first, an EMA of
  rate ``slow_rate`` later); a gap beyond ``mean + gap_lo * std`` moves the mean as if it
  were that value and leaves the spread alone, so one bad scan teaches little and a lost
  spell is learnt as normal only slowly (about 1 / (slow_rate * gap_lo) scans per
  standard deviation);
* ``z = (gap - mean) / max(std, gap_floor)``: from ``z = gap_lo`` to ``gap_hi`` the
  injected fraction rises linearly to ``max_fraction``.

A lost spell in a walk in progress (an odometry glitch after the prior phase) is learnt as
normal by those statistics before it reaches the trigger, but a correct belief's gap has a
heavy tail too (UJI floor 5: runs of 10-17 nats over 30 scans with the belief 0.4-1.4 m
from the truth, where a landmark 4-7 m away fits the scans better than the map's field at
the truth), so a more sensitive gap statistic alone pulls correct beliefs off. What tells
them apart is *why* the gap is high: in a lost spell the belief's own log evidence falls
below what it has been (the best landmark stays where it was), in the heavy tail a
landmark fits unusually well and the belief's evidence is as usual. With ``drop_z`` set
(opt-in), after the prior phase:

* a running mean and spread of the belief's log evidence per scan (from the first scan
  after a reset, rate at least ``slow_rate``; a drop beyond ``clip_z`` std is learnt as
  that much, so a lost spell's low evidence is learnt only slowly) gives the *drop*
  ``(mean - log_evidence) / max(std, gap_floor)``;
* a second, robust statistic of the gap (its mean and spread learnt from the gap clipped
  at ``clip_z`` std above the mean, both of them: one high gap moves them by at most
  ``clip_z`` std) gives ``z_robust``;
* when the drop exceeds ``drop_z`` and ``z`` does not reach ``gap_lo``, the trigger uses
  ``max(z, z_robust)`` (an extra trigger: where the plain statistic fires it alone sets
  the count).

:meth:`Recovery.inject` replaces that many particles (at fixed random slots) by draws
around probe landmarks in proportion to their likelihood of the recent scans, keeping their
headings. All buffers are allocated in ``__init__``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from haskond.resample import Resampler

F32 = np.float32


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
        memory: discount of earlier scans, per scan and per landmark spacing travelled.
        slow_rate: the smallest learning rate of the gap statistics.
        gap_floor: the smallest standard deviation of the gap (nats), also the prior's.
        prior_scans: scans after a reset judged against the prior before learning starts.
        probe_floor: on a map with floors, ``(P,)`` floor index of each probe: an injected
            particle takes its probe's floor (:meth:`inject`'s ``floor``).
        learn_z: a gap more than this many standard deviations above the running mean is
            an outlier for the statistics (the mean creeps by ``learn_z`` std, the spread
            is kept); None: ``gap_lo``.
        drop_z: the evidence drop (std) above which the robust gap statistic is used
            (module docstring); None: off.
        clip_z: the clip (std) of the robust gap statistic and of the evidence's drops.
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
        gap_floor: float = 0.75,
        prior_scans: float = 5.0,
        probe_floor: NDArray[np.intp] | None = None,
        learn_z: float | None = None,
        drop_z: float | None = None,
        clip_z: float = 1.5,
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
        self.learn_z = gap_lo if learn_z is None else float(learn_z)
        if not self.learn_z > 0.0:
            raise ValueError("recovery_learn_z must be > 0")
        self.drop_z = None if drop_z is None else float(drop_z)
        self.clip_z = float(clip_z)
        if not self.clip_z > 0.0:
            raise ValueError("recovery_clip_z must be > 0")
        n_l = probe_xy_m.shape[0]
        self._probe_sum = np.zeros(n_l, F32)
        self._probe_w = np.empty(n_l, F32)
        self.max_count = int(max_fraction * n)
        m_inj = max(self.max_count, 1)
        self._resampler = Resampler(n_l, m_inj, "systematic")
        self._slots = rng.permutation(n).astype(np.intp)
        self._pick = rng.permutation(m_inj).astype(np.intp)
        self._anc = np.empty(m_inj, np.intp)
        self._inj = np.empty(2 * m_inj, F32)
        self._noise = np.empty(2 * m_inj, F32)
        self._lm_x = probe_xy_m[:, 0].astype(F32)
        self._lm_y = probe_xy_m[:, 1].astype(F32)
        self.spacing_m = max(spacing_m, 1e-3)
        self._sigma = F32(max(spacing_m / 2.0, 0.05))
        self._probe_floor = probe_floor
        self._floor_inj = None if probe_floor is None else np.empty(m_inj, np.intp)
        self.reset()

    def reset(self) -> None:
        """Forget the accumulated evidence and the gap statistics (after a reset)."""
        self._probe_sum.fill(0.0)
        self._evidence_sum = 0.0
        self.scans = 0
        self.gap = 0.0  # the last scan's gap (nats)
        self.fast = 0.0
        self.mean = 0.0
        self.var = self.gap_floor**2
        self.z = 0.0  # the last scan's calibrated statistic (the one the trigger used)
        self.r_mean = 0.0  # the robust gap statistic (drop_z)
        self.r_var = self.gap_floor**2
        self.ev_mean = 0.0  # the belief's log evidence per scan (drop_z)
        self.ev_var = 0.0
        self.drop = 0.0  # the last scan's evidence drop (std)

    def count(self, probe_ll: NDArray[np.float32], log_evidence: float, moved_m: float) -> int:
        """How many particles to re-seed, given this scan's (tempered) log-likelihood at
        the probes, the belief's log evidence for it and the distance (m) the odometry
        moved since the previous scan. No allocation."""
        if not self.enabled or self.max_count == 0:
            return 0
        # earlier scans were taken elsewhere once the robot moves: discount them per
        # landmark spacing travelled, on top of the per-scan memory
        keep = self.memory ** (1.0 + moved_m / self.spacing_m)
        acc = self._probe_sum
        np.multiply(acc, float(keep), out=acc)
        np.add(acc, probe_ll, out=acc)
        self._evidence_sum = keep * self._evidence_sum + log_evidence
        best = float(np.maximum.reduce(acc))
        self.gap = g = best - self._evidence_sum
        std = max(math.sqrt(self.var), self.gap_floor)
        self.z = z = (g - self.mean) / std
        # slow statistics: the prior for the first prior_scans scans after a reset (the
        # belief is still forming), then a running mean and an EMA, robust to lost spells
        self.scans += 1
        learnt = self.scans - self.prior_scans
        if learnt > 0:
            rate = max(self.slow_rate, 1.0 / (learnt + 1.0))
            d = g - self.mean
            if d > self.learn_z * std:  # an outlier: the mean creeps, the spread is kept
                self.mean += rate * self.learn_z * std
            else:
                self.mean += rate * d
                self.var += rate * ((1.0 - rate) * d * d - self.var)
        if self.drop_z is not None:
            z = self._robust(g, float(log_evidence), z, learnt)
        frac = (z - self.gap_lo) / (self.gap_hi - self.gap_lo)
        count = int(min(1.0, frac) * self.max_count) if frac > 0.0 else 0
        if count:
            pw = self._probe_w
            np.subtract(acc, best, out=pw)
            np.exp(pw, out=pw)
        return count

    def _robust(self, g: float, ev: float, z: float, learnt: float) -> float:
        """The evidence-drop test (``drop_z``): learn the evidence's and the robust gap's
        statistics from this scan; returns the statistic the trigger uses."""
        clip, floor = self.clip_z, self.gap_floor
        # the evidence per scan, learnt from the first scan after a reset
        rate = max(self.slow_rate, 1.0 / self.scans)
        ev_std = max(math.sqrt(self.ev_var), floor)
        drop = (self.ev_mean - ev) / ev_std if self.scans > 1 else 0.0
        d = ev - self.ev_mean if self.scans > 1 else ev
        if self.scans > 1 and d < -clip * ev_std:
            d = -clip * ev_std
        self.ev_mean += rate * d
        if self.scans > 1:
            self.ev_var += rate * ((1.0 - rate) * d * d - self.ev_var)
        r_std = max(math.sqrt(self.r_var), floor)
        z_r = (g - self.r_mean) / r_std
        if learnt > 0:  # the robust gap, learnt after the prior phase like the plain one
            rate = max(self.slow_rate, 1.0 / (learnt + 1.0))
            d = min(g - self.r_mean, clip * r_std)
            self.r_mean += rate * d
            self.r_var += rate * ((1.0 - rate) * d * d - self.r_var)
        else:
            drop = 0.0
        self.drop = drop
        # an extra trigger: where the plain statistic fires, it decides the count alone
        if z <= self.gap_lo and drop > self.drop_z and z_r > z:  # type: ignore[operator]
            self.z = z = z_r
        return z

    def inject(
        self,
        state: NDArray[np.float32],
        count: int,
        rng: np.random.Generator,
        floor: NDArray[np.intp] | None = None,
    ) -> None:
        """Move ``count`` (from :meth:`count`) particles of ``state`` (rows x, y, theta) to
        draws around the probe landmarks weighted by the accumulated likelihood. They keep
        their headings: a moving robot's heading comes from odometry, and the belief's
        heading distribution is a better proposal than a uniform one (a stationary robot
        does not care). Positions are not clamped. ``floor`` (a map with floors): the
        particles' floor indexes, the injected ones set to their probe's. No allocation."""
        anc_all = self._resampler.draw(self._probe_w, rng)
        anc = self._anc[:count]
        anc_all.take(self._pick[:count], out=anc, mode="clip")
        inj = self._inj[: 2 * count].reshape(2, count)
        noise = self._noise[: 2 * count].reshape(2, count)
        rng.standard_normal(out=noise, dtype=F32)
        self._lm_x.take(anc, out=inj[0], mode="clip")
        self._lm_y.take(anc, out=inj[1], mode="clip")
        noise *= self._sigma
        inj += noise
        slots = self._slots[:count]
        for r in range(2):
            state[r][slots] = inj[r]
        if floor is not None and self._probe_floor is not None and self._floor_inj is not None:
            f = self._floor_inj[:count]
            self._probe_floor.take(anc, out=f, mode="clip")
            floor[slots] = f
