"""The particle filter: odometry prediction, WiFi RSS update, resampling, pose estimate.

[P] pure: randomness from the filter's own ``numpy.random.Generator(seed)``, no clock.

State per particle: ``x``, ``y`` (m, map frame), ``theta`` (rad), float32, stored as one
``(3, N)`` array. Every array is allocated in ``__init__``; ``predict``, ``update`` and
``estimate`` write into those buffers (numpy's ufunc machinery allocates a few small
constant-size objects; nothing scales with ``N`` and nothing grows, see tests).

The default configuration differs from the paper's (``paper=True``) as documented in
``docs/filter.md``: an AMCL-style differential-drive motion model, the interpolated
measurement model with a robust, tempered, detection-aware likelihood, systematic
resampling, sensor resetting when the belief explains the recent scans worse than the best
landmark by much more than a correct belief does, the mean of the strongest cluster as the
point estimate, and a covariance calibrated for real floors (``cov_spread_factor``,
``cov_map_factor``).

Floors (``docs/filter.md``): on a map with more than one floor each particle also carries a
floor (an index into ``radio_map.floor_ids``, a fixed buffer); it is scored against its own
floor's landmarks (:class:`haskond.measurement.FloorMeasurementModel`); once per scan, before
scoring, a particle changes floor with a small probability (inside the map's declared
transition areas when it has any, anywhere otherwise), so the scans decide the floor; the
estimate is on the weight-majority floor, from that floor's particles. On a map without
floors none of this exists: the code path, the random draws and the results are as before.

Stages, each owning its buffers: :class:`haskond.motion.MotionModel` (predict),
:class:`haskond.measurement.MeasurementModel` (score), :class:`haskond.resample.Resampler`,
:class:`haskond.recovery.Recovery` (recover), :class:`haskond.estimate.Estimator`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haskond.estimate import Estimator
from haskond.measurement import FloorMeasurementModel, MeasurementModel, MeasurementOptions
from haskond.motion import MotionModel, wrap_inplace
from haskond.odometry import compose
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from haskond.recovery import Recovery
from haskond.resample import Resampler
from haskond.rssoffset import RssOffsetEstimator
from haskond.scanlag import ScanLag

F32 = np.float32
TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
RSS_MIN_DBM = -150.0  # readings outside this range are not RSS: dropped and counted
RSS_MAX_DBM = 30.0


@dataclass(frozen=True, slots=True)
class FilterOptions:
    """Options of the filter proper (metres, radians). Measurement options are separate.

    Attributes:
        resampling: ``"systematic"`` (default) or ``"multinomial"`` (paper).
        resample_threshold: resample when ESS < threshold * N; 1.0 or more resamples
            after every update.
        alpha: AMCL odometry noise (a1 rot<-rot, a2 rot<-trans [rad^2/m^2], a3
            trans<-trans, a4 trans<-rot [m^2/rad^2]): variances proportional to the squared
            motion.
        roughen_m, roughen_rad: minimum extra noise (1-sigma) added on every predict, so
            a stationary robot's particles do not collapse onto copies of one.
        jitter_m: the paper's uniform +-jitter on x and y per predict (replaces the
            AMCL model when set).
        noise: ``"table"`` draws the Gaussian motion noise as a random window of a
            standard-normal table made at start-up (one random integer per predict instead
            of 5N normals: the dominant cost of a step), ``"fresh"`` draws new normals.
        ess_floor: when a scan would leave fewer than ``ess_floor * N`` effective particles
            (a sharp likelihood meeting a spread-out belief: global localisation), the scan's
            log-likelihood is scaled down (bisection on the exponent) until the ESS is that
            floor, so the set does not collapse onto the few particles that happened to be
            nearest the truth; 0 disables it (paper).
        recovery: ``"sensor"`` injects particles around the landmarks that explain the
            recent scans best when the belief explains them much worse than a correct
            belief does (sensor resetting); ``"off"`` (paper). The test
            (:mod:`haskond.recovery`) standardises the gap, in nats, between the best
            landmark's and the belief's log-likelihood of the recent scans (earlier scans
            discounted by ``recovery_memory`` per scan and per landmark spacing travelled)
            by its own running mean and standard deviation (at least
            ``recovery_gap_floor``; rate at least ``recovery_slow_rate``; the prior 0 +-
            ``recovery_gap_floor`` for the first ``recovery_prior_scans`` scans after a
            reset); from ``recovery_gap_lo`` to ``recovery_gap_hi`` standard deviations the
            injected fraction rises linearly to ``recovery_max_fraction``. A gap more than
            ``recovery_learn_z`` standard deviations above the mean (None: ``recovery_gap_lo``)
            teaches the statistics as an outlier (the mean creeps, the spread is kept).
            ``recovery_drop_z`` (None: off): when the belief's log evidence drops more
            than that many standard deviations below its running mean, the trigger uses
            the larger of that statistic and a robust one of the gap (clipped at
            ``recovery_clip_z`` std), so a lost spell is not learnt as normal.
        estimate: ``"cluster"`` (weighted mean of the strongest cluster) or ``"mean"``.
        cluster_cell_m: the cluster histogram's cell; the cluster is the particles within
            1.5 cells of its mode.
        estimate_from_mean: the mode is looked for by mean shift from the last estimate
            *and* from the whole set's weighted mean, the heavier cluster winning (True);
            from the last estimate only (False, the filter before issue 16). The last
            estimate was made before the last motion, so a window there holds only the
            trailing part of a moving robot's cloud (``docs/filter.md``).
        cov_spread_factor, cov_still_scans, cov_map_factor: the pose covariance is the
            particles' with its x-y block multiplied by ``cov_spread_factor`` x sqrt(min(n,
            ``cov_still_scans``)) (the x-theta and y-theta terms by its square root), n the
            scans since the robot last moved half a landmark spacing, plus
            ``cov_map_factor`` x (median landmark spacing)^2 on x and on y. Consecutive
            scans share the map's and the model's errors, most of all scans taken at one
            place, so the posterior is narrower than the error it makes; and a map known at
            landmarks has an error a particle cloud does not show (3.0, 4 and 0.10,
            calibrated for 95 % coverage on three real floors, ``docs/filter.md``; 1, 1
            and 0 in the paper preset).
        cov_jump_factor, cov_jump_memory, cov_jump_allow: a memory of the estimate's
            recent jumps widens the pose covariance: the first estimate after each update
            measures its displacement beyond the odometry's motion since the last such
            estimate; of its square, the part the last reported covariance does not
            explain, jump^2 - ``cov_jump_allow`` x that covariance's variance along the
            jump (at least 0), is learnt as J = max(``cov_jump_memory`` x J, part) (m^2),
            and ``cov_jump_factor`` x J is added to the x and y variances (``converged``
            is then judged on the widened ellipse). A jump beyond the reported spread means
            the estimate before or after it was off by about that much, and a divergence
            the filter cannot avoid shows as one (issue 16 §2). 1.0, 0.85 and 6 (about the
            95 % ellipse: a tracked belief's ordinary jumps add nothing), chosen offline on
            the real benches, seeds 0-2 (``bench/cov_calibration.py``, ``docs/filter.md``);
            off (factor 0) in the paper preset. It never moves a particle or an estimate.
        converged_radius_m: the radius (m) ``converged`` promises: the reported 95 %
            ellipse fits in it; None: ``converged_radius_spacings`` x the median landmark
            spacing (the map's resolution sets what can be promised). ``converged`` also
            needs at least ``converged_weight`` of the weight and ``converged_support`` of
            the particles (unweighted) within that radius of the estimate; once the robot
            has moved ``converged_heading_after_m`` since the last reset (a moving robot's
            heading matters and can be known), also a concentrated heading there: mean
            resultant length at least ``converged_heading_r`` (0.9: about 26 degrees).
        floor_switch_p: on a map with floors that declares no transition area, the
            probability per scan that a particle moves to another floor (anywhere); 0.03
            chosen on WiFine's validation rides (``docs/filter.md``, *Floors*).
        floor_transition_p: on a map that declares transition areas, that probability for
            a particle inside one (on one of its two floors); 0 elsewhere.
        rss_offset: ``"estimate"`` estimates the receiver's RSS offset against the map
            online (:mod:`haskond.rssoffset`) and subtracts it from every reading before
            scoring (``rss_offset_db``); ``"off"`` (default for now, and the paper) scores
            the readings as they come (``docs/filter.md``: it costs UJI month 02's own
            walk accuracy).
        scan_lag_fraction: scans fed without a time may lag (a scanner sweeping its
            channels, a phone returning cached results): their readings were taken along
            the motion since the previous scan, so each particle is scored for a scan where
            its own path was this fraction of its motion since the previous scan ago (on
            the straight line back to where it was then; :class:`haskond.scanlag.ScanLag`);
            the particles are not moved and the estimate is theirs. 0.5 (default): scans
            back to back, readings spread evenly over the interval; 0: off (the paper).
            A scan after an interval without motion is scored where the particles are.
            :class:`haskond.core.Localizer` times each scan itself (``last seen`` ages, the
            scan's run) and sets it to 0
            (``docs/filter.md``, *Scans that lag*).
    """

    resampling: Literal["systematic", "multinomial"] = "systematic"
    resample_threshold: float = 0.5
    alpha: tuple[float, float, float, float] = (0.02, 0.002, 0.01, 0.002)
    roughen_m: float = 0.02
    roughen_rad: float = 0.005
    jitter_m: float | None = None
    noise: Literal["table", "fresh"] = "table"
    recovery: Literal["sensor", "off"] = "sensor"
    recovery_gap_lo: float = 4.0
    recovery_gap_hi: float = 8.0
    recovery_max_fraction: float = 0.25
    recovery_memory: float = 0.7
    recovery_slow_rate: float = 0.05
    recovery_gap_floor: float = 0.75
    recovery_prior_scans: float = 5.0
    recovery_learn_z: float | None = None
    recovery_drop_z: float | None = None
    recovery_clip_z: float = 1.5
    ess_floor: float = 0.0
    estimate: Literal["cluster", "mean"] = "cluster"
    cluster_cell_m: float = 1.0
    estimate_from_mean: bool = True
    cov_spread_factor: float = 3.0
    cov_still_scans: int = 4
    cov_map_factor: float = 0.10
    cov_jump_factor: float = 1.0
    cov_jump_memory: float = 0.85
    cov_jump_allow: float = 6.0
    converged_radius_m: float | None = None
    converged_radius_spacings: float = 4.0
    converged_weight: float = 0.9
    converged_support: float = 0.9
    converged_heading_after_m: float = 0.5
    converged_heading_r: float = 0.9
    floor_switch_p: float = 0.03
    floor_transition_p: float = 0.25
    rss_offset: Literal["estimate", "off"] = "off"
    scan_lag_fraction: float = 0.5

    @classmethod
    def paper(cls) -> FilterOptions:
        """The paper: multinomial below N/2, +-0.05 m jitter, plain mean, no recovery."""
        return cls(
            resampling="multinomial",
            resample_threshold=0.5,
            jitter_m=0.05,
            noise="fresh",
            recovery="off",
            estimate="mean",
            cov_spread_factor=1.0,
            cov_still_scans=1,
            cov_map_factor=0.0,
            cov_jump_factor=0.0,
            scan_lag_fraction=0.0,
        )


@dataclass(slots=True)
class FilterStats:
    """Counters a daemon logs and exposes."""

    predicts: int = 0
    updates: int = 0
    no_common_ap: int = 0
    unknown_bssids: int = 0
    resamples: int = 0
    weight_resets: int = 0
    injected: int = 0
    capped_updates: int = 0
    invalid_rss: int = 0
    duplicate_aps: int = 0
    thin_scans: int = 0


_FILTER_FIELDS = {f.name for f in fields(FilterOptions)}
_MEAS_FIELDS = {f.name for f in fields(MeasurementOptions)}


def split_options(
    paper: bool, options: Mapping[str, Any]
) -> tuple[FilterOptions, MeasurementOptions]:
    """Both option sets from the preset and keyword overrides; unknown keys raise."""
    unknown = sorted(set(options) - _FILTER_FIELDS - _MEAS_FIELDS)
    if unknown:
        raise TypeError(f"unknown ParticleFilter option(s): {', '.join(unknown)}")
    fo = FilterOptions.paper() if paper else FilterOptions()
    mo = MeasurementOptions.paper() if paper else MeasurementOptions()
    fo = replace(fo, **{k: v for k, v in options.items() if k in _FILTER_FIELDS})
    mo = mo.with_overrides(**{k: v for k, v in options.items() if k in _MEAS_FIELDS})
    if "alpha" in options:
        fo = replace(fo, alpha=tuple(float(a) for a in fo.alpha))  # type: ignore[arg-type]
    return fo, mo


class ParticleFilter:
    """SIS particle filter over (x, y, theta) against a :class:`RadioMap`.

    Args:
        radio_map: the map; particles never leave its bounds.
        n_particles: N >= 1.
        seed: seeds the filter's generator; the same seed and inputs give bit-identical
            results.
        paper: the paper's algorithm (nearest landmark, Gaussian likelihood, multinomial
            resampling when ESS < N/2, +-0.05 m jitter, mean estimate, no recovery).
        **options: fields of :class:`FilterOptions` and
            :class:`haskond.measurement.MeasurementOptions` (e.g. ``model="nearest"``,
            ``sigma_dbm=3.0``, ``resampling="multinomial"``); unknown names raise
            ``TypeError``.

    Particles start uniform over the map bounds (global localisation).
    """

    def __init__(
        self,
        radio_map: RadioMap,
        n_particles: int,
        seed: int | None = None,
        *,
        paper: bool = False,
        **options: Any,
    ) -> None:
        n = int(n_particles)
        if n < 1:
            raise ValueError(f"n_particles must be >= 1, got {n_particles}")
        self.options, self.measurement_options = split_options(paper, options)
        fo = self.options
        if fo.resample_threshold < 0:
            raise ValueError("resample_threshold must be >= 0")
        if fo.cluster_cell_m <= 0:
            raise ValueError("cluster_cell_m must be > 0")
        if not fo.cov_spread_factor > 0:
            raise ValueError("cov_spread_factor must be > 0")
        if not fo.cov_map_factor >= 0:
            raise ValueError("cov_map_factor must be >= 0")
        if not (fo.cov_jump_factor >= 0.0 and 0.0 <= fo.cov_jump_memory < 1.0):
            raise ValueError("need cov_jump_factor >= 0 and 0 <= cov_jump_memory < 1")
        if not fo.cov_jump_allow >= 0.0:
            raise ValueError("cov_jump_allow must be >= 0")
        if fo.cov_still_scans < 1:
            raise ValueError("cov_still_scans must be >= 1")
        if not (0.0 <= fo.floor_switch_p <= 1.0 and 0.0 <= fo.floor_transition_p <= 1.0):
            raise ValueError("floor_switch_p and floor_transition_p must be in [0, 1]")
        self.map = radio_map
        self.n = n
        self.stats = FilterStats()
        self._rng = np.random.default_rng(seed)
        multi = radio_map.n_floors > 1
        self.model: MeasurementModel | FloorMeasurementModel = (
            FloorMeasurementModel(radio_map, n, self.measurement_options)
            if multi
            else MeasurementModel(radio_map, n, self.measurement_options)
        )
        x0, y0, x1, y1 = radio_map.bounds
        # float32 rounding must not put a particle beyond the bounds
        lo = np.array([[x0], [y0]], F32)
        hi = np.array([[np.nextafter(F32(x1), F32(x0))], [np.nextafter(F32(y1), F32(y0))]], F32)
        self._lo_hi = (
            (float(lo[0, 0]), float(lo[1, 0])),
            (float(hi[0, 0]), float(hi[1, 0])),
        )
        # rows: x, y, theta (the state), cos theta, sin theta, 1 (for weighted moments)
        self._buf = np.zeros((6, n), F32)
        self._spare = np.zeros((6, n), F32)
        self._buf[5] = 1.0
        self._spare[5] = 1.0
        self._w = np.empty(n, F32)
        self._ll = np.empty(n + self.model.n_probes, F32)
        self._tmp = np.empty(n, F32)
        self._resampler = Resampler(n, n, fo.resampling)
        self._units_stale = True
        self.motion = MotionModel(
            n,
            self._rng,
            alpha=fo.alpha,
            roughen_m=fo.roughen_m,
            roughen_rad=fo.roughen_rad,
            jitter_m=fo.jitter_m,
            noise=fo.noise,
        )
        self._ap_index = radio_map.ap_index()
        self._in_scan = np.zeros(radio_map.n_aps, bool)
        if fo.rss_offset not in ("estimate", "off"):
            raise ValueError(f"rss_offset must be 'estimate' or 'off', got {fo.rss_offset!r}")
        model = self.model
        if isinstance(model, FloorMeasurementModel):  # every floor's probes and units
            probe_mu, probe_sigma = model.stacked_probe_tables()
            unit_mu, unit_sigma = model.stacked_tables()
        else:
            probe_units = model.units[n:]
            probe_mu, probe_sigma = (
                model.expected_rss_dbm[probe_units],
                model.sigma_dbm[probe_units],
            )
            unit_mu, unit_sigma = model.expected_rss_dbm, model.sigma_dbm
        self.offset_estimator = RssOffsetEstimator(
            probe_mu,
            probe_sigma,
            unit_mu,
            unit_sigma,
            enabled=fo.rss_offset == "estimate",
            nu=self.measurement_options.nu,
            k_eff=self.measurement_options.k_eff,
        )
        m = min(n, self.offset_estimator.belief_points)
        self._belief_idx = np.linspace(0, n - 1, m).astype(np.intp)  # a fixed spread sample
        self._belief_units = np.empty(m, np.intp)
        self._belief_w = np.empty(m, F32)
        self._belief_scratch = (np.empty(m, np.intp), np.empty(m, np.intp), np.empty(m, bool))
        self._belief_ok = False  # the last estimate was converged: its belief may teach
        spacing_m = radio_map.median_spacing_m()
        self.recovery = Recovery(
            n,
            radio_map.positions[self.model.probe_landmarks],
            spacing_m,
            self._rng,
            enabled=fo.recovery != "off",
            gap_lo=fo.recovery_gap_lo,
            gap_hi=fo.recovery_gap_hi,
            max_fraction=fo.recovery_max_fraction,
            memory=fo.recovery_memory,
            slow_rate=fo.recovery_slow_rate,
            gap_floor=fo.recovery_gap_floor,
            prior_scans=fo.recovery_prior_scans,
            learn_z=fo.recovery_learn_z,
            drop_z=fo.recovery_drop_z,
            clip_z=fo.recovery_clip_z,
            probe_floor=self.model.probe_floors
            if isinstance(self.model, FloorMeasurementModel)
            else None,
        )
        self.scan_lag = ScanLag(n, fo.scan_lag_fraction)
        self.converged_radius_m = (
            fo.converged_radius_spacings * spacing_m
            if fo.converged_radius_m is None
            else float(fo.converged_radius_m)
        )
        self.estimator = Estimator(
            radio_map.bounds,
            n,
            mode=fo.estimate,
            cluster_cell_m=fo.cluster_cell_m,
            start_from_mean=fo.estimate_from_mean,
            spread_factor=fo.cov_spread_factor,
            still_scans_cap=fo.cov_still_scans,
            map_var_m2=fo.cov_map_factor * spacing_m**2,
            converged_radius_m=self.converged_radius_m,
            converged_weight=fo.converged_weight,
            converged_support=fo.converged_support,
            converged_heading_after_m=fo.converged_heading_after_m,
            converged_heading_r=fo.converged_heading_r,
        )
        self._last_log_evidence = 0.0
        self._thin_expected = 0.0
        self._uniform = True
        self._travel_m = 0.0
        self._moved_m = 0.0
        self._still_m = 0.0
        self._still_scans = 0
        self._still_after_m = 0.5 * spacing_m
        self._odo = [0.0, 0.0, 0.0]  # the odometry's own pose (m, m, rad), from predict
        self._last_est: tuple[float, float, float, float, float, float] | None = None
        self._jump_var_m2 = 0.0
        self._jump_due = False  # an update since the last estimate: the jump memory learns
        self._last_cov_xy = (0.0, 0.0, 0.0)  # that estimate's reported x-y covariance
        # the floor of a one-floor map with floors; a map without floors: None
        self._only_floor = radio_map.floor_ids[0] if len(radio_map.floor_ids) == 1 else None
        self._floors: _Floors | None = _Floors(radio_map, n) if multi else None
        self.reset_uniform()

    # -- state access -----------------------------------------------------------------------

    @property
    def particles(self) -> NDArray[np.float32]:
        """``(N, 3)`` read-only view of (x m, y m, theta rad); valid until the next step
        (resampling swaps the filter's buffers): copy it to keep it."""
        v = self._buf[:3].T.view()
        v.flags.writeable = False
        return v

    @property
    def particle_floors(self) -> NDArray[np.int64] | None:
        """``(N,)`` floor of each particle (the map's floor numbers; allocates), or None on
        a map with fewer than two floors."""
        f = self._floors
        return None if f is None else f.ids[f.index]

    @property
    def weights(self) -> NDArray[np.float32]:
        """``(N,)`` normalised weights (read-only view)."""
        v = self._w.view()
        v.flags.writeable = False
        return v

    @property
    def ess(self) -> float:
        """Effective sample size ``1 / sum(w^2)``, in [1, N]."""
        return float(min(self.n, max(1.0, 1.0 / float(np.dot(self._w, self._w)))))

    @property
    def rss_offset_db(self) -> float:
        """The receiver's RSS offset (dB, readings minus map) subtracted from every reading
        before scoring; 0.0 while unknown or with ``rss_offset="off"``."""
        return self.offset_estimator.offset_db

    def set_rss_offset(self, offset_db: float | None, weight_scans: float = 4.0) -> None:
        """Start the offset estimate from ``offset_db`` (a persisted one; None forgets it),
        as if ``weight_scans`` scans had said so. A pose reset keeps the offset: it is the
        receiver's, not the place's."""
        self.offset_estimator.reset(offset_db, weight_scans)

    @property
    def log_evidence(self) -> float:
        """log p(last scan | belief before it), tempered; 0 before any update."""
        return self._last_log_evidence

    # -- initialisation ---------------------------------------------------------------------

    def reset_uniform(self) -> None:
        """Particles uniform over the map bounds with uniform headings; equal weights."""
        x0, y0, x1, y1 = self.map.bounds
        s = self._buf[:3]
        self._rng.random(out=s, dtype=F32)
        s[0] *= F32(x1 - x0)
        s[0] += F32(x0)
        s[1] *= F32(y1 - y0)
        s[1] += F32(y0)
        s[2] *= F32(TWO_PI)
        s[2] -= F32(math.pi)
        if self._floors is not None:
            self._floors.spread(self._rng)
        self._after_reset()

    def reset_gaussian(
        self,
        x_m: float,
        y_m: float,
        theta_rad: float,
        cov: ArrayLike,
        floor: int | None = None,
    ) -> None:
        """Particles drawn around a pose with a 3 x 3 covariance (m^2, rad^2); equal weights.

        On a map with floors, all on ``floor`` (ValueError, before anything changes, for a
        floor the map lacks), or spread uniformly over the floors when it is None; a map
        with fewer than two floors ignores ``floor``.

        ``cov`` is a pose covariance in the sense :meth:`estimate` reports one (the
        particles' x-y spread x ``cov_spread_factor`` plus the map term ``cov_map_factor`` x
        spacing^2 on x and y), so a pose handed back (a map swap, a restart, an initial
        pose) is not widened twice: each position variance v becomes
        max(v - map term, v / 20) / ``cov_spread_factor`` (scaled as D cov D with a diagonal
        D, so the correlations and positive definiteness are kept).
        """
        on = None  # the floor index, checked before anything is drawn
        if self._floors is not None and floor is not None:
            on = self._floors.index_of(floor)
        c = np.array(cov, dtype=np.float64).reshape(3, 3)
        map_var = self.estimator.map_var_m2
        spread = self.estimator.spread_factor
        if map_var > 0.0 or spread != 1.0:
            scale = np.ones(3)
            for i in (0, 1):
                if c[i, i] > 0.0:
                    kept = max(c[i, i] - map_var, 0.05 * c[i, i]) / spread
                    scale[i] = math.sqrt(kept / c[i, i])
            c *= np.outer(scale, scale)
        chol = np.linalg.cholesky(c + 1e-12 * np.eye(3))
        draws = chol @ self._rng.standard_normal((3, self.n))
        self._buf[0] = x_m + draws[0]
        self._buf[1] = y_m + draws[1]
        self._buf[2] = theta_rad + draws[2]
        wrap_inplace(self._buf[2], self._tmp)
        if self._floors is not None:
            if on is None:
                self._floors.spread(self._rng)
            else:
                self._floors.index.fill(on)
        self._after_reset()

    def set_floor(self, floor: int) -> None:
        """Put every particle on ``floor`` and keep the rest of the belief (a floor known
        from elsewhere: a lift's controller, a barometer; the bench's known-floor reference).
        ValueError for a floor the map lacks; a map with fewer than two floors ignores it."""
        if self._floors is not None:
            self._floors.index.fill(self._floors.index_of(floor))

    def _after_reset(self) -> None:
        self._clamp()
        self._w.fill(F32(1.0 / self.n))
        self._uniform = True
        self._units_stale = True
        self._travel_m = 0.0
        self._moved_m = 0.0
        self._still_m = 0.0
        self._still_scans = 0
        self.estimator.reset()
        self.recovery.reset()
        self._last_est = None
        self._jump_var_m2 = 0.0
        self._jump_due = False
        self._belief_ok = False
        self.scan_lag.clear()

    def _clamp(self) -> None:
        b = self._buf
        lo, hi = self._lo_hi
        np.maximum(b[0], lo[0], out=b[0])
        np.minimum(b[0], hi[0], out=b[0])
        np.maximum(b[1], lo[1], out=b[1])
        np.minimum(b[1], hi[1], out=b[1])

    # -- predict ----------------------------------------------------------------------------

    def predict(self, dx_m: float, dy_m: float, dtheta_rad: float) -> None:
        """Move every particle by an odometry increment given in the robot frame of the
        previous pose (metres, radians), with noise (:class:`haskond.motion.MotionModel`).
        No allocation."""
        self.stats.predicts += 1
        step_m = math.hypot(dx_m, dy_m)
        self._travel_m += step_m
        self._moved_m += step_m
        self._still_m += step_m
        if self.options.cov_jump_factor > 0.0:
            o = self._odo
            o[:] = compose((o[0], o[1], o[2]), (dx_m, dy_m, dtheta_rad))
        self.scan_lag.move(dx_m, dy_m)
        self.motion.apply(self._buf, dx_m, dy_m, dtheta_rad, self._rng)
        self._clamp()
        self._units_stale = True

    # -- update -----------------------------------------------------------------------------

    def update(self, rss: Mapping[str, float]) -> bool:
        """Weight the particles by a scan (BSSID -> dBm); resample when ESS < threshold * N.

        BSSIDs the map does not know are ignored and counted (``stats.unknown_bssids``);
        readings that are NaN are skipped, ones outside -150..30 dBm skipped and counted
        (``stats.invalid_rss``); an AP given twice (two spellings of its BSSID) counts once,
        with its first reading (``stats.duplicate_aps``).
        A scan sharing no AP with the map leaves the filter unchanged and returns False.
        Weights that all underflow are reset to uniform (``stats.weight_resets``).
        """
        if not self._update(rss):
            return False
        self.scan_lag.keep(self._buf)
        return True

    def _update(self, rss: Mapping[str, float]) -> bool:
        model = self.model
        index = self._ap_index
        in_scan = self._in_scan
        aps: list[int] = []
        values: list[float] = []
        for bssid, dbm in rss.items():
            j = index.get(bssid)
            if j is None:
                j = index.get(bssid.strip().lower())
                if j is None:
                    self.stats.unknown_bssids += 1
                    continue
            if dbm is None or not RSS_MIN_DBM <= dbm <= RSS_MAX_DBM:  # NaN fails too
                if dbm is not None and not math.isnan(dbm):
                    self.stats.invalid_rss += 1
                continue
            if in_scan[j]:  # one AP under two spellings: the first reading counts
                self.stats.duplicate_aps += 1
                continue
            in_scan[j] = True
            aps.append(j)
            values.append(dbm)
        in_scan[aps] = False
        k = len(aps)
        if k == 0:
            self.stats.no_common_ap += 1
            return False
        self.stats.updates += 1
        self._jump_due = True
        if self._still_scans == 0 or self._still_m >= self._still_after_m:
            self._still_scans, self._still_m = 1, 0.0  # a new place: its own map error
        else:
            self._still_scans += 1
        offset = self.offset_estimator
        raw = values
        if offset.enabled:
            offset.observe(aps, raw, 1.0 / self._still_scans)  # raw readings, pose-free
            if offset.offset_db != 0.0:
                o = offset.offset_db
                values = [v - o for v in raw]
        model.set_scan_all(aps, values)
        lagged = self.scan_lag.points(self._buf)
        if lagged is not None:  # scored where each particle's path was at the scan
            model.units_of(lagged)  # the particles' own units stay stale (they moved)
        elif self._units_stale:
            model.units_of(self._buf[:2])
            self._units_stale = False
        thin = self._thin(k)
        if self._floors is not None and isinstance(model, FloorMeasurementModel):
            self._floors.switch(self._buf, self._rng, self.options)
            ll_all = model.loglik(k, self._ll, self._floors.index, thin)
        else:
            ll_all = model.loglik(k, self._ll, heard_only=thin)
        if thin:  # each AP weighs what it weighs in a full scan of the expected size
            t = model.temper_for(k)
            full = model.temper_for(max(k, math.ceil(self._thin_expected)))
            if full < t:
                np.multiply(ll_all, F32(full / t), out=ll_all)
        ll = ll_all[: self.n]
        w = self._w
        peak = float(np.maximum.reduce(ll))
        if not math.isfinite(peak):
            self.stats.weight_resets += 1
            self._w.fill(1.0 / self.n)
            self._uniform = True
            return True
        np.subtract(ll, peak, out=ll)
        log_scale = 0.0  # log of the factor by which the weights exceed w_old * lik
        if self.options.ess_floor > 0.0:
            total = self._capped_weights(ll)
        elif self._uniform:  # equal weights: the new weights are the likelihoods (x N)
            np.exp(ll, out=w)
            total = float(np.add.reduce(w))
            log_scale = math.log(self.n)
        else:
            np.exp(ll, out=ll)
            np.multiply(w, ll, out=w)
            total = float(np.add.reduce(w))
        self._uniform = False
        if not total > 0.0 or not math.isfinite(total):
            self.stats.weight_resets += 1
            self._w.fill(1.0 / self.n)
            self._uniform = True
            return True
        self._last_log_evidence = peak + math.log(total) - log_scale
        inject = self._recovery_count(ll_all[self.n :])
        if offset.enabled and self._belief_ok and not inject:
            # a converged belief that explains the scan teaches the offset (unbiased)
            if self._floors is not None and isinstance(model, FloorMeasurementModel):
                model.stacked_units(
                    self._belief_idx, self._floors.index, self._belief_units, self._belief_scratch
                )
            else:
                model.particle_units.take(self._belief_idx, out=self._belief_units, mode="clip")
            w.take(self._belief_idx, out=self._belief_w, mode="clip")
            offset.observe_belief(aps, raw, self._belief_units, self._belief_w)
        ess = total * total / float(np.dot(w, w))
        if inject or ess < self.options.resample_threshold * self.n:
            self._resample(inject)  # the resampler takes unnormalised weights
        else:
            np.multiply(w, float(1.0 / total), out=w)
        return True

    def _thin(self, k: int) -> bool:
        """Whether a scan of ``k`` known APs is *thin*: fewer than ``thin_scan_fraction`` of
        the APs a scan is expected to hear where the belief is (its weighted mean of the
        detection model's expected count). Such a scan is scored on the RSS of its APs
        alone: a truncated scan (a scanner that returned early, a blocked antenna) says
        nothing about the APs it lacks, which would otherwise pull the belief towards the
        places where little is heard; and tempered as a full scan of the expected size
        would be, so each of its APs weighs what it weighs in a full scan."""
        f = self.measurement_options.thin_scan_fraction
        if f <= 0.0:
            return False
        w, model = self._w, self.model
        total = float(np.add.reduce(w))
        if isinstance(model, FloorMeasurementModel) and self._floors is not None:
            expected = model.expected_at(w, total, self._floors.index)
        elif isinstance(model, MeasurementModel):
            expected = model.expected_at(w, total)
        else:
            return False
        if k >= f * expected:
            return False
        self._thin_expected = expected
        self.stats.thin_scans += 1
        return True

    def _capped_weights(self, ll: NDArray[np.float32]) -> float:
        """Multiply the weights by exp(phi * ll) (``ll`` <= 0, max 0), with phi = 1 unless
        that leaves an ESS below the floor; then the largest phi that keeps it (bisection).
        Returns the weights' new sum. ``ll`` is overwritten."""
        w, tmp = self._w, self._tmp
        floor = self.options.ess_floor * self.n

        def ess_at(phi: float) -> tuple[float, float]:
            np.multiply(ll, float(phi), out=tmp)
            np.exp(tmp, out=tmp)
            np.multiply(tmp, w, out=tmp)
            total = float(np.add.reduce(tmp))
            sq = float(np.dot(tmp, tmp))
            return (total * total / sq if sq > 0 else 0.0), total

        ess, total = ess_at(1.0)
        if ess < floor:
            lo, hi = 0.0, 1.0
            for _ in range(12):
                mid = 0.5 * (lo + hi)
                if ess_at(mid)[0] >= floor:
                    lo = mid
                else:
                    hi = mid
            ess, total = ess_at(lo)
            self.stats.capped_updates += 1
        np.copyto(w, tmp)
        return total

    def _recovery_count(self, probe: NDArray[np.float32]) -> int:
        """How many particles to re-seed around the best landmarks for the recent scans."""
        moved, self._moved_m = self._moved_m, 0.0
        return self.recovery.count(probe, self._last_log_evidence, moved)

    def _resample(self, inject: int) -> None:
        self.stats.resamples += 1
        anc = self._resampler.draw(self._w, self._rng)
        self._buf[:3].take(anc, axis=1, out=self._spare[:3], mode="clip")
        self._buf, self._spare = self._spare, self._buf
        floors = self._floors
        if floors is not None:
            floors.take(anc)
        if inject:
            self.stats.injected += inject
            if floors is None:
                self.recovery.inject(self._buf, inject, self._rng)
            else:
                self.recovery.inject(self._buf, inject, self._rng, floor=floors.index)
            self._clamp()
        self._w.fill(1.0 / self.n)
        self._uniform = True
        self._units_stale = True

    # -- estimate ---------------------------------------------------------------------------

    def estimate(self) -> Pose:
        """The point estimate with the whole set's 3 x 3 covariance (1-sigma squared):
        :meth:`haskond.estimate.Estimator.estimate`. On a map with floors, ``floor`` is the
        floor holding most of the weight, and the pose and covariance are those of that
        floor's particles (``ess`` stays the whole set's)."""
        floors = self._floors
        if floors is None:
            pose = self._widened(
                self.estimator.estimate(
                    self._buf, self._w, self.ess, self._travel_m, self._still_scans
                )
            )
            self._belief_ok = pose.converged  # lets a converged belief teach the RSS offset
            return pose if self._only_floor is None else replace(pose, floor=self._only_floor)
        best, w_best = floors.majority(self._w)
        pose = self._widened(
            self.estimator.estimate(self._buf, w_best, self.ess, self._travel_m, self._still_scans)
        )
        self._belief_ok = pose.converged
        return replace(pose, floor=int(floors.ids[best]))

    def _widened(self, pose: Pose) -> Pose:
        """``pose`` with the jump memory (``cov_jump_factor``) on its x and y variances."""
        factor = self.options.cov_jump_factor
        if factor <= 0.0:
            return pose
        measured = self._jump_due
        if measured:  # the first estimate after an update: measure its jump
            self._jump_due = False
            ox, oy, oth = self._odo
            last, self._last_est = self._last_est, (pose.x, pose.y, pose.theta, ox, oy, oth)
            if last is not None:
                ex, ey, eth, lx, ly, lth = last
                # the odometry's motion since the last estimate, in that estimate's frame
                rot = eth - lth
                c, s = math.cos(rot), math.sin(rot)
                dx, dy = ox - lx, oy - ly
                jx = pose.x - ex - (c * dx - s * dy)
                jy = pose.y - ey - (s * dx + c * dy)
                j = self.options.cov_jump_memory * self._jump_var_m2
                self._jump_var_m2 = max(j, self._jump_excess_m2(jx, jy))
        if self._jump_var_m2 > 0.0:
            cov = np.array(pose.cov, dtype=np.float64)
            extra = factor * self._jump_var_m2
            cov[0, 0] += extra
            cov[1, 1] += extra
            pose = replace(pose, cov=cov, converged=pose.converged and self.estimator.fits(cov))
        if measured:  # what the next jump is judged against: the covariance reported
            c_xy = pose.cov
            self._last_cov_xy = (float(c_xy[0, 0]), float(c_xy[0, 1]), float(c_xy[1, 1]))
        return pose

    def _jump_excess_m2(self, jx: float, jy: float) -> float:
        """The part of the squared jump ``(jx, jy)`` (m^2) the last reported covariance does
        not explain: jump^2 - ``cov_jump_allow`` x that covariance's variance along the
        jump, at least 0 (the whole jump^2 when ``cov_jump_allow`` is 0). Equivalently
        jump^2 x (1 - allow / d2), d2 the jump's Mahalanobis distance^2 under it."""
        j2 = jx * jx + jy * jy
        allow = self.options.cov_jump_allow
        if allow <= 0.0:
            return j2
        a, b, d = self._last_cov_xy
        det = a * d - b * b
        if not det > 0.0:
            return j2
        m2 = (d * jx * jx - 2.0 * b * jx * jy + a * jy * jy) / det
        if not m2 > allow:
            return 0.0
        return j2 * (1.0 - allow / m2)


class _Floors:
    """The particles' floors on a map with several: an index per particle into
    ``radio_map.floor_ids`` and the floor-switch move. Buffers allocated here."""

    def __init__(self, radio_map: RadioMap, n: int) -> None:
        self.ids = np.array(radio_map.floor_ids, dtype=np.int64)
        self.f = len(self.ids)
        self.n = n
        self.index = np.zeros(n, np.intp)
        self._spare = np.zeros(n, np.intp)
        self._new = np.zeros(n, np.intp)
        self._u = np.empty(n, F32)
        self._d2 = np.empty(n, F32)
        self._t = np.empty(n, F32)
        self._sw = np.empty(n, bool)
        self._on = np.empty(n, bool)
        self._src = np.empty(n, bool)
        self._wf = np.empty(n, F32)
        pos = {int(f): i for i, f in enumerate(self.ids)}
        # (index a, index b, x, y, radius^2) per declared transition area
        self.transitions = [
            (pos[t.floor_a], pos[t.floor_b], t.x_m, t.y_m, t.radius_m**2)
            for t in radio_map.transitions
        ]

    def spread(self, rng: np.random.Generator) -> None:
        """Every particle on a uniformly drawn floor (a global reset)."""
        self.index[:] = rng.integers(0, self.f, size=self.n)

    def index_of(self, floor: int) -> int:
        """The index of ``floor`` (a floor number of the map); ValueError when it has none."""
        hit = np.flatnonzero(self.ids == int(floor))
        if hit.size == 0:
            raise ValueError(f"the map has no floor {floor} (floors {self.ids.tolist()})")
        return int(hit[0])

    def take(self, ancestors: NDArray[np.intp]) -> None:
        """The resampled particles' floors (``ancestors`` as in the state's resampling)."""
        self.index.take(ancestors, out=self._spare, mode="clip")
        self.index, self._spare = self._spare, self.index

    def switch(
        self, state: NDArray[np.float32], rng: np.random.Generator, o: FilterOptions
    ) -> None:
        """The floor-switch move, once per scan: with no declared transition area a
        particle moves to another floor (uniform among them) with ``floor_switch_p``;
        with areas, a particle inside one on one of its floors moves to the other with
        ``floor_transition_p``."""
        u, sw, idx = self._u, self._sw, self.index
        rng.random(out=u, dtype=F32)
        if not self.transitions:
            p = o.floor_switch_p
            if p <= 0.0:
                return
            np.less(u, F32(p), out=sw)
            # for a switching particle u / p is uniform in [0, 1): the step to its new floor
            np.multiply(u, F32((self.f - 1) / p), out=u)
            new = self._new
            np.copyto(new, u, casting="unsafe")
            np.minimum(new, self.f - 2, out=new)
            new += 1
            new += idx
            np.remainder(new, self.f, out=new)
            np.copyto(idx, new, where=sw)
            return
        p = F32(o.floor_transition_p)
        np.less(u, p, out=sw)
        new, d2, t, on = self._new, self._d2, self._t, self._on
        np.copyto(new, idx)
        for a, b, x, y, r2 in self.transitions:
            np.subtract(state[0], F32(x), out=d2)
            np.multiply(d2, d2, out=d2)
            np.subtract(state[1], F32(y), out=t)
            np.multiply(t, t, out=t)
            np.add(d2, t, out=d2)
            np.less_equal(d2, F32(r2), out=on)
            np.logical_and(on, sw, out=on)
            mask = self._src
            for src, dst in ((a, b), (b, a)):
                np.equal(idx, src, out=mask)
                np.logical_and(mask, on, out=mask)
                np.copyto(new, dst, where=mask)
        np.copyto(idx, new)

    def majority(self, w: NDArray[np.float32]) -> tuple[int, NDArray[np.float32]]:
        """The floor index holding most of the weight ``w`` and ``w`` masked to it."""
        on, wf = self._on, self._wf
        best, best_w = 0, -1.0
        for i in range(self.f):
            np.equal(self.index, i, out=on)
            np.multiply(w, on, out=wf)
            total = float(np.add.reduce(wf))
            if total > best_w:
                best, best_w = i, total
        np.equal(self.index, best, out=on)
        np.multiply(w, on, out=wf)
        return best, wf
