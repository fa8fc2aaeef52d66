"""The localisation core: timestamped events in, pose records out. Live and replay share it.

[P] pure: no clock, no threads, no I/O; event time is the events' ``t_s`` and randomness is
the filter's own seeded generator, so a session log replays to the same records
(``docs/replay.md``).

:class:`Localizer` owns a :class:`~haskond.dsk.FrameParser`, a
:class:`~haskond.odometry.DiffDrive` and a :class:`~haskond.filter.ParticleFilter`.
The filter lives at the time of the last measurement it applied; the odometry after that
time waits in a short, bounded history of timestamped increments:

* ``DskBytes`` -> frames -> odometry increments, appended to the history. Increments older
  than ``history_s`` are merged into the oldest entry, which is predicted early once it
  exceeds ``flush_m`` / ``flush_rad`` (or when the history is full), so a long scan gap
  never becomes one huge, badly modelled step and memory stays fixed.
* ``IwText`` -> :func:`~haskond.wifi.scan_from_iw` -> :class:`~haskond.wifi.Scan`; a failed
  run is counted by kind and logged, never raised. Readings older than the previous applied
  scan (iw's ``last seen`` ages) and scans identical to the previous one are stale: skipped
  and counted. A scan with no fresh AP the map knows is no measurement. Otherwise the
  scan's measurement time is placed from its start/end times and the readings' ages
  (``lag_compensation``); the filter predicts the history up to that time (steps of at
  most ``flush_m`` / ``flush_rad``), updates, and the record's pose is the estimate
  carried forward by the odometry after the measurement: one :class:`PoseRecord`.
* ``Truth`` -> remembered; attached to the next record when at most ``max_truth_age_s`` old.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from haskond.dsk import FrameParser
from haskond.errors import ScanError
from haskond.events import DskBytes, Event, IwText, MapSwap, PoseReset, Truth
from haskond.filter import ParticleFilter
from haskond.odometry import DiffDrive, RobotGeometry, compose
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from haskond.wifi import BSS, Scan, scan_from_iw

log = logging.getLogger(__name__)

FLUSH_M = 0.5
"""Pending translation (m) that triggers a prediction without waiting for a scan."""
FLUSH_RAD = 0.5
"""Pending rotation (rad) that triggers a prediction without waiting for a scan."""
MAX_TRUTH_AGE_S = 1.0
"""A truth pose older than this (s) is not attached to a record."""
HISTORY_S = 5.0
"""Odometry kept at full resolution behind the newest increment (s): the oldest scan reading
that can still be placed exactly (an iw run takes 2-4 s)."""
HISTORY_LEN = 512
"""Most odometry increments kept (50 Hz x 5 s = 250); beyond it the oldest are merged."""
STALE_SLACK_S = 0.05
"""A reading iw last saw no later than this after the previous applied scan's end (s) is
stale: it covers the delay from iw's dump to the stamp and the kernel's jiffy rounding
(capped at the current run's start when that is later than the previous end)."""

Motion = tuple[float, float, float]  # dx_m, dy_m, dtheta_rad in the robot frame
_ZERO: Motion = (0.0, 0.0, 0.0)

Publish = Literal["scan", "predict"]


@dataclass(frozen=True, slots=True)
class PoseRecord:
    """One published estimate: what ``haskond replay`` writes, one JSON object a line.

    ``t_s`` is the time of the event that produced it (the scan's end) and the time the
    pose is for; ``t_meas_s`` the time the scan's readings were placed at (None for a
    record published after an odometry-only prediction); ``scan_aps`` the APs with a fresh
    dBm reading in the scan, ``matched_aps`` those the radio map knows (0 after an
    odometry-only prediction), ``truth`` the latest ground truth ``(x_m, y_m, theta_rad)``
    when recent enough, else None. A record of a scan also carries the scan's fresh
    readings (``scan``: one record per BSSID, as applied) and the estimate at ``t_meas_s``
    (``meas_pose``, before the pending odometry): what a contribution to KONSENS sends
    (``haskond.contrib``); neither is written by :meth:`to_dict` nor compared.
    """

    t_s: float
    pose: Pose
    scan_aps: int
    matched_aps: int
    truth: tuple[float, float, float] | None = None
    t_meas_s: float | None = None
    scan: Scan | None = field(default=None, repr=False, compare=False)
    meas_pose: Pose | None = field(default=None, repr=False, compare=False)

    def error_m(self) -> float | None:
        """Distance from the estimate to the truth, metres; None without truth."""
        if self.truth is None:
            return None
        return self.pose.error_m(self.truth[0], self.truth[1])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``t``, the pose fields of :meth:`Pose.to_dict`, ``aps``, ``truth``."""
        d = self.pose.to_dict()
        d["t"] = self.t_s
        d["t_meas"] = self.t_meas_s
        d["aps"] = {"heard": self.scan_aps, "matched": self.matched_aps}
        d["truth"] = (
            None
            if self.truth is None
            else {"x": self.truth[0], "y": self.truth[1], "theta": self.truth[2]}
        )
        return d

    def to_json(self) -> str:
        """One output line (no newline): sorted keys, compact, floats as ``repr``."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))


@dataclass(slots=True)
class CoreStats:
    """What :class:`Localizer` itself did. Counters only grow."""

    events: int = 0
    dsk_events: int = 0
    iw_events: int = 0
    truth_events: int = 0
    scans: int = 0  # iw runs that gave a scan (possibly empty)
    scans_empty: int = 0  # scans with no dBm reading at all
    scans_unmatched: int = 0  # scans with readings, none of an AP the map knows
    scan_failures: int = 0  # iw runs that failed (sum of scan_errors)
    scan_errors: dict[str, int] = field(default_factory=dict)  # failure class name -> count
    stale_scans: int = 0  # scans skipped: identical to the previous one, or no fresh reading
    stale_bss: int = 0  # readings skipped as already used (last seen before the last scan)
    late_scans: int = 0  # scans measured before the filter's time: applied at its time
    scan_lag_ms_max: int = 0  # largest scan end - measurement time seen (ms)
    predicts: int = 0  # predictions made (scan updates + early flushes)
    flushes: int = 0  # predictions made early: old history motion over flush_m / flush_rad
    history_merges: int = 0  # history entries merged into an older one (age or capacity)
    records: int = 0  # pose records returned
    records_with_truth: int = 0
    pose_resets: int = 0  # PoseReset events applied (initial poses, restarts)
    map_swaps: int = 0  # MapSwap events whose map was found and swapped in
    map_swaps_unresolved: int = 0  # MapSwap events whose map was not available: map kept

    def as_dict(self) -> dict[str, Any]:
        """The counters as a plain dict (``scan_errors`` copied)."""
        d = asdict(self)
        d["scan_errors"] = dict(sorted(self.scan_errors.items()))
        return d


class Localizer:
    """Events -> pose records, for one robot on one radio map.

    Args:
        radio_map: the map the filter localises against.
        geometry: the robot's wheel geometry (a session log's header has it).
        n_particles, seed: for the :class:`ParticleFilter` (same seed + same events =
            bit-identical records on one build).
        filter_options: keyword options of :class:`ParticleFilter` (``paper=True`` included).
        max_scan_age_ms: drop BSS records whose ``last seen`` is older (None: keep all).
        publish: ``"scan"`` returns a record per scan update; ``"predict"`` also one after
            each early (large-motion) prediction.
        flush_m, flush_rad: the largest motion predicted in one step (m, rad).
        max_truth_age_s: how old a truth pose may be to be attached to a record.
        lag_compensation: apply a scan at the time its readings were taken (True) or at
            the time iw returned (False: the robot is assumed to stand still while it scans).
        skip_stale: skip readings iw last saw before the previous applied scan, and scans
            identical to the previous one (True), or use them again (False). Counted either
            way only when skipped.
        history_s, history_len: the odometry history (s behind the newest increment, most
            entries; fixed memory).
        map_resolver: gives the radio map a :class:`MapSwap` event names (by its
            ``map_hash``), or None when it is not available (the swap is counted as
            unresolved and the current map kept). None: every swap is unresolved.

    :meth:`handle` never raises on input data: bad bytes, failed scans, stale readings and
    unknown APs are counted (:attr:`stats`) and logged.
    """

    def __init__(
        self,
        radio_map: RadioMap,
        geometry: RobotGeometry,
        *,
        n_particles: int = 1000,
        seed: int | None = 0,
        filter_options: Mapping[str, Any] | None = None,
        max_scan_age_ms: int | None = None,
        publish: Publish = "scan",
        flush_m: float = FLUSH_M,
        flush_rad: float = FLUSH_RAD,
        max_truth_age_s: float = MAX_TRUTH_AGE_S,
        lag_compensation: bool = True,
        skip_stale: bool = True,
        history_s: float = HISTORY_S,
        history_len: int = HISTORY_LEN,
        map_resolver: Callable[[MapSwap], RadioMap | None] | None = None,
    ) -> None:
        if publish not in ("scan", "predict"):
            raise ValueError(f"publish must be 'scan' or 'predict', got {publish!r}")
        if not (flush_m > 0 and flush_rad > 0):
            raise ValueError("flush_m and flush_rad must be > 0")
        if not (history_s >= 0 and math.isfinite(history_s)) or int(history_len) < 2:
            raise ValueError("history_s must be >= 0 and finite, history_len >= 2")
        self.map = radio_map
        self.geometry = geometry
        self.parser = FrameParser()
        self.odometry = DiffDrive(geometry)
        # each scan is applied at its own measurement time (_measurement_time, _advance_to)
        # and the pose carried to now by ahead(): the filter's own lag would count it twice
        self._filter_options = {**dict(filter_options or {}), "scan_lag_fraction": 0.0}
        self.filter = ParticleFilter(radio_map, n_particles, seed, **self._filter_options)
        self._seed = seed
        self._map_swaps = 0
        self.max_scan_age_ms = max_scan_age_ms
        self.publish = publish
        self.flush_m = float(flush_m)
        self.flush_rad = float(flush_rad)
        self.max_truth_age_s = float(max_truth_age_s)
        self.lag_compensation = bool(lag_compensation)
        self.skip_stale = bool(skip_stale)
        self.history_s = float(history_s)
        self.core_stats = CoreStats()
        self._known = frozenset(radio_map.bssids)
        # (t_end_s, dx_m, dy_m, dtheta_rad): entry i covers (end of entry i-1, t_end_s];
        # the first starts at self._t_filter. Bounded: full means merge, never drop.
        self._hist: deque[tuple[float, float, float, float]] = deque(maxlen=int(history_len))
        self._t_filter: float | None = None  # time the filter's belief is for
        self._truth: Truth | None = None
        self._last_scan_t: float | None = None  # end time of the last applied scan
        self._last_rss: dict[str, float] | None = None  # readings of the last parsed scan
        self._failing: str | None = None  # the kind of the scan failure spell under way
        self._failing_n = 0  # failed scans in it
        self._stale_n = 0  # stale scans since the last fresh one
        self._last_estimate: Pose | None = None  # at the filter's time, of the last record
        self._map_resolver = map_resolver

    # -- state ------------------------------------------------------------------------------

    @property
    def pending_motion(self) -> Motion:
        """Odometry not yet predicted: ``(dx_m, dy_m, dtheta_rad)`` in the robot frame of the
        pose at the filter's time (the history composed)."""
        p = _ZERO
        for _, dx, dy, dth in self._hist:
            p = compose(p, (dx, dy, dth))
        return p

    @property
    def history_size(self) -> int:
        """Odometry increments held now (at most ``history_len``)."""
        return len(self._hist)

    @property
    def filter_time_s(self) -> float | None:
        """The time the filter's belief is for (the last applied measurement or early
        prediction); None before any odometry or scan."""
        return self._t_filter

    @property
    def stats(self) -> dict[str, dict[str, Any]]:
        """Every counter, by part: ``dsk`` (parser), ``odometry``, ``filter``, ``core``
        (events, scans, stale and late scans, scan failures by kind, predictions, records).
        Plain, JSON-ready."""
        return {
            "dsk": self.parser.stats.as_dict(),
            "odometry": self.odometry.stats.as_dict(),
            "filter": asdict(self.filter.stats),
            "core": self.core_stats.as_dict(),
        }

    # -- resets (the daemon's initial pose, restart and map reload) --------------------------

    def set_pose(
        self, x_m: float, y_m: float, theta_rad: float, cov: Sequence[float] | np.ndarray
    ) -> None:
        """Re-draw the particles around a pose (3 x 3 ``cov``, m², m·rad, rad²) taken to hold
        at the latest odometry received; the pending odometry is dropped (it led to the old
        belief)."""
        hist = self._hist
        if hist:
            self._t_filter = hist[-1][0]
            hist.clear()
        self._last_estimate = None
        self.filter.reset_gaussian(x_m, y_m, theta_rad, cov)

    def set_map(self, radio_map: RadioMap, min_sigma_m: float = 0.1) -> None:
        """Localise against ``radio_map`` from now on, keeping the pose: a new filter (seeded
        from the seed and the swap count) drawn around the current estimate, each position
        sigma at least ``min_sigma_m``. Parser and odometry state carry over."""
        est = self.filter.estimate()
        self._map_swaps += 1
        seed = None if self._seed is None else [self._seed, self._map_swaps]
        offset_db = self.filter.rss_offset_db
        self.filter = ParticleFilter(radio_map, self.filter.n, seed, **self._filter_options)
        if self.filter.options.rss_offset == "estimate":  # the receiver's, not the map's
            self.filter.set_rss_offset(offset_db)
        self.map = radio_map
        self._known = frozenset(radio_map.bssids)
        cov = np.array(est.cov, dtype=np.float64)
        floor = np.diag([min_sigma_m**2, min_sigma_m**2, 0.05**2])
        cov = 0.5 * (cov + cov.T) + floor
        self._last_estimate = None
        self.filter.reset_gaussian(est.x, est.y, est.theta, cov)

    def record_now(self, t_s: float) -> PoseRecord:
        """A record of the filter's estimate now (after a reset), carried forward by the
        pending odometry like every record; it counts as a record."""
        return self._record(t_s, 0, 0, None)

    def pose_now(self) -> Pose | None:
        """The last record's estimate carried forward by the odometry pending *now*
        (between filter updates), without a new estimate (which would move the estimate
        stage's state and part live from replay); None before the first record or after
        a reset until the next record."""
        if self._last_estimate is None:
            return None
        return ahead(self._last_estimate, self.pending_motion, self.map.bounds)

    # -- events -----------------------------------------------------------------------------

    def handle(self, event: Event) -> list[PoseRecord]:
        """Consume one event; return the records it produced (usually none or one)."""
        st = self.core_stats
        st.events += 1
        if isinstance(event, DskBytes):
            st.dsk_events += 1
            return self._on_dsk(event)
        if isinstance(event, IwText):
            st.iw_events += 1
            return self._on_iw(event)
        if isinstance(event, Truth):
            st.truth_events += 1
            self._truth = event
            return []
        if isinstance(event, PoseReset):
            st.pose_resets += 1
            self.set_pose(event.x, event.y, event.theta, np.reshape(event.cov, (3, 3)))
            return [self.record_now(event.t_s)]
        if isinstance(event, MapSwap):
            radio_map = None if self._map_resolver is None else self._map_resolver(event)
            if radio_map is None:
                st.map_swaps_unresolved += 1
                log.warning(
                    "map swap at t=%.3f to map %s (%s): map not available, kept the current one",
                    event.t_s,
                    event.map_hash,
                    event.source or "no source",
                )
                return []
            st.map_swaps += 1
            self.set_map(radio_map)
            return [self.record_now(event.t_s)]
        raise TypeError(f"not an event: {type(event).__name__}")

    def run(self, events: Iterable[Event]) -> Iterator[PoseRecord]:
        """:meth:`handle` every event in order, yielding the records (the replay loop)."""
        for event in events:
            yield from self.handle(event)

    # -- odometry ---------------------------------------------------------------------------

    def _on_dsk(self, event: DskBytes) -> list[PoseRecord]:
        step = self.odometry.step
        deltas = [d for d in map(step, self.parser.feed(event.data)) if d is not None]
        if not deltas:
            return []
        # The chunk was read at t_s: its last frame is placed there, earlier ones back by
        # the DSK's own frame intervals (never before what the history already holds).
        hist = self._hist
        floor = hist[-1][0] if hist else self._t_filter
        t = event.t_s
        times = [0.0] * len(deltas)
        for i in range(len(deltas) - 1, -1, -1):
            times[i] = t
            t -= deltas[i].dt_s
        if self._t_filter is None:
            self._t_filter = t
            floor = t
        flushed = False
        for ti, d in zip(times, deltas, strict=True):
            if floor is not None and ti < floor:
                ti = floor
            floor = ti
            if len(hist) == hist.maxlen:  # full: merge the two oldest, never drop motion
                self._merge_oldest()
            hist.append((ti, d.dx_m, d.dy_m, d.dtheta_rad))
        horizon = event.t_s - self.history_s
        while len(hist) >= 2 and hist[1][0] < horizon:
            self._merge_oldest()
        while hist and hist[0][0] < horizon and self._big(hist[0][1:]):
            t0, dx, dy, dth = hist.popleft()
            self.core_stats.flushes += 1
            self._predict((dx, dy, dth))
            self._t_filter = t0
            flushed = True
        if flushed and self.publish == "predict":
            return [self._record(event.t_s, 0, 0, None)]
        return []

    def _merge_oldest(self) -> None:
        hist = self._hist
        _, dx0, dy0, dth0 = hist.popleft()
        t1, dx1, dy1, dth1 = hist.popleft()
        hist.appendleft((t1, *compose((dx0, dy0, dth0), (dx1, dy1, dth1))))
        self.core_stats.history_merges += 1

    def _big(self, m: tuple[float, ...]) -> bool:
        return math.hypot(m[0], m[1]) > self.flush_m or abs(m[2]) > self.flush_rad

    def _advance_to(self, t_s: float) -> None:
        """Predict the history up to ``t_s`` (steps of at most flush_m / flush_rad, and one
        step in any case: even a zero one keeps a standing robot's particles diverse)."""
        hist = self._hist
        chunk = _ZERO
        t_f = self._t_filter
        while hist and hist[0][0] <= t_s:
            t1, dx, dy, dth = hist.popleft()
            chunk = compose(chunk, (dx, dy, dth))
            t_f = t1
            if self._big(chunk) and hist and hist[0][0] <= t_s:
                self._predict(chunk)
                chunk = _ZERO
        if hist and t_f is not None and t_f < t_s:  # t_s falls inside the next increment
            t1, dx, dy, dth = hist[0]
            f = (t_s - t_f) / (t1 - t_f)
            head = (f * dx, f * dy, f * dth)  # a fraction f of the arc, to first order
            hist[0] = (t1, *between(head, (dx, dy, dth)))
            chunk = compose(chunk, head)
            t_f = t_s
        self._predict(chunk)
        self._t_filter = t_s if t_f is None else max(t_f, t_s)

    def _predict(self, m: Motion) -> None:
        self.core_stats.predicts += 1
        self.filter.predict(m[0], m[1], m[2])

    # -- scans ------------------------------------------------------------------------------

    def _on_iw(self, event: IwText) -> list[PoseRecord]:
        st = self.core_stats
        try:
            scan = scan_from_iw(event, max_age_ms=self.max_scan_age_ms)
        except ScanError as err:
            kind = type(err).__name__
            st.scan_failures += 1
            st.scan_errors[kind] = st.scan_errors.get(kind, 0) + 1
            if kind != self._failing:  # once at the start of a spell (or a change of kind)
                log.log(
                    logging.INFO if kind in ("ScanBusy", "ScanAborted") else logging.WARNING,
                    "t=%.3f: scan failed (%s): %s (said again when scans work)",
                    event.t_s,
                    kind,
                    err,
                )
                self._failing = kind
            self._failing_n += 1
            return []
        if self._failing is not None:  # and once at its end
            log.log(
                logging.INFO if self._failing in ("ScanBusy", "ScanAborted") else logging.WARNING,
                "t=%.3f: scans work again after %d failed",
                event.t_s,
                self._failing_n,
            )
            self._failing, self._failing_n = None, 0
        st.scans += 1
        raw = scan.rss()
        if not raw:
            st.scans_empty += 1
            log.info("t=%.3f: empty scan (%d records): no measurement", event.t_s, len(scan.bss))
            return []
        identical = raw == self._last_rss
        self._last_rss = raw
        if self.skip_stale and identical:
            st.stale_scans += 1
            st.stale_bss += len(raw)
            self._stale("scan identical to the previous one", event.t_s)
            return []
        rss, lags = self._fresh(event, scan)
        if not rss:
            st.stale_scans += 1
            self._stale("no reading newer than the previous scan", event.t_s)
            return []
        if self._stale_n:
            log.info("t=%.3f: a fresh scan after %d stale ones", event.t_s, self._stale_n)
            self._stale_n = 0
        matched = [b for b in rss if b in self._known or b.strip().lower() in self._known]
        if not matched:
            st.scans_unmatched += 1
            log.info("t=%.3f: scan of %d APs, none in the map: no measurement", event.t_s, len(rss))
            return []
        t_meas = self._measurement_time(event, [lags[b] for b in matched])
        if self._t_filter is not None and t_meas < self._t_filter:
            st.late_scans += 1
            log.debug("t=%.3f: scan measured at %.3f, before the filter's time", event.t_s, t_meas)
            t_meas = self._t_filter
        st.scan_lag_ms_max = max(st.scan_lag_ms_max, round((event.t_s - t_meas) * 1000.0))
        self._advance_to(t_meas)
        self.filter.update(rss)
        self._last_scan_t = event.t_s
        applied: dict[str, BSS] = {}  # the record of each BSSID the update used
        for b in scan.bss:
            if b.bssid in rss and b.signal_dbm == rss[b.bssid]:
                applied.setdefault(b.bssid, b)
        fresh = replace(scan, bss=tuple(applied.values()))
        return [self._record(event.t_s, len(rss), len(matched), t_meas, fresh)]

    def _stale(self, why: str, t_s: float) -> None:
        """A stale scan, skipped: logged once at the start of a spell of them."""
        if self._stale_n == 0:
            log.info("t=%.3f: %s: stale, skipped (said again at the next fresh scan)", t_s, why)
        self._stale_n += 1

    def _fresh(self, event: IwText, scan: Scan) -> tuple[dict[str, float], dict[str, float]]:
        """The scan's fresh readings (BSSID -> dBm, strongest record of a BSSID) and, for
        each, how long before the run's end it was taken (s): its ``last seen`` age, or half
        the run (0 when the start is unknown) for a record without an age."""
        t_end = event.t_s
        t_start = event.t_start_s
        half = 0.0
        started = t_start is not None and math.isfinite(t_start) and t_start <= t_end
        if started:
            half = 0.5 * (t_end - t_start)
        limit = None
        if self.skip_stale and self._last_scan_t is not None:
            limit = self._last_scan_t + STALE_SLACK_S
            if started and t_start > self._last_scan_t:  # a run started right after the
                limit = min(limit, t_start)  # last: what it read since its start is new
        rss: dict[str, float] = {}
        lags: dict[str, float] = {}
        stale = 0
        for b in scan.bss:
            s = b.signal_dbm
            if s is None:
                continue
            age = b.last_seen_ms
            lag = half if age is None else max(age, 0) * 0.001
            if limit is not None and age is not None and t_end - lag <= limit:
                stale += 1
                continue
            if b.bssid not in rss or s > rss[b.bssid]:
                rss[b.bssid] = s
                lags[b.bssid] = lag
        self.core_stats.stale_bss += stale
        return rss, lags

    def _measurement_time(self, event: IwText, lags_s: Sequence[float]) -> float:
        """One time for the whole scan: the mean of its readings' times (the filter applies
        a scan in one update; the mean minimises the squared timing error at constant
        speed). Without lag compensation: when iw returned."""
        if not self.lag_compensation:
            return event.t_s
        return event.t_s - math.fsum(lags_s) / len(lags_s)

    # -- output -----------------------------------------------------------------------------

    def _record(
        self,
        t_s: float,
        scan_aps: int,
        matched_aps: int,
        t_meas_s: float | None,
        scan: Scan | None = None,
    ) -> PoseRecord:
        truth = self._truth
        pair: tuple[float, float, float] | None = None
        if truth is not None and 0.0 <= t_s - truth.t_s <= self.max_truth_age_s:
            pair = (truth.x, truth.y, truth.theta)
            self.core_stats.records_with_truth += 1
        self.core_stats.records += 1
        self._last_estimate = self.filter.estimate()
        pose = ahead(self._last_estimate, self.pending_motion, self.map.bounds)
        meas_pose = None if scan is None else self._last_estimate
        return PoseRecord(t_s, pose, scan_aps, matched_aps, pair, t_meas_s, scan, meas_pose)


def between(a: Motion, b: Motion) -> Motion:
    """The increment ``c`` with ``compose(a, c) == b`` (robot-frame increments)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    ex, ey = b[0] - a[0], b[1] - a[1]
    return c * ex + s * ey, -s * ex + c * ey, b[2] - a[2]


def ahead(pose: Pose, motion: Motion, bounds: tuple[float, float, float, float]) -> Pose:
    """``pose`` carried forward by a robot-frame increment: the point composed with it
    (clamped into the map ``bounds``, heading wrapped to (-pi, pi]) and the covariance
    through the composition's Jacobian (the odometry's own noise is not added: over a few
    seconds it is small next to the filter's spread). Health fields unchanged."""
    dx, dy, dth = motion
    if dx == 0.0 and dy == 0.0 and dth == 0.0:
        return pose
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    x0, y0, x1, y1 = bounds
    x = min(max(pose.x + c * dx - s * dy, x0), x1)
    y = min(max(pose.y + s * dx + c * dy, y0), y1)
    theta = math.remainder(pose.theta + dth, 2.0 * math.pi)
    jac = np.eye(3)
    jac[0, 2] = -s * dx - c * dy
    jac[1, 2] = c * dx - s * dy
    cov = jac @ pose.cov @ jac.T
    cov[1, 0], cov[2, 0], cov[2, 1] = cov[0, 1], cov[0, 2], cov[1, 2]  # exactly symmetric
    return Pose(
        x,
        y,
        theta,
        cov,
        pose.converged,
        pose.ess,
        pose.n_particles,
        pose.cluster_weight,
        floor=pose.floor,
    )


# --------------------------------------------------------------------------- evaluation


@dataclass(frozen=True, slots=True)
class ErrorFigures:
    """Position error statistics of a set of records (metres)."""

    n: int
    mean_m: float
    median_m: float
    p95_m: float
    max_m: float

    @classmethod
    def of(cls, errors_m: Sequence[float]) -> ErrorFigures | None:
        """Figures of the errors, or None when there are none."""
        if not errors_m:
            return None
        e = np.asarray(errors_m, dtype=np.float64)
        return cls(
            int(e.size),
            float(e.mean()),
            float(np.median(e)),
            float(np.percentile(e, 95)),
            float(e.max()),
        )


@dataclass(frozen=True, slots=True)
class ErrorSummary:
    """Accuracy of a replay against its truth (figures are None when they cover no record).

    ``all`` covers every record with truth; ``converged`` the records with truth from the
    first one the filter reported ``converged`` on, whatever it reported later (the tracking
    accuracy once global localisation is over); ``flagged`` only the records that are
    themselves reported ``converged`` (how good the filter is when it says it is).
    ``t_converged_s`` is the time of that first converged record (None: never).
    """

    n_records: int
    n_truth: int
    all: ErrorFigures | None
    converged: ErrorFigures | None
    flagged: ErrorFigures | None
    t_converged_s: float | None


def summarize_errors(records: Iterable[PoseRecord]) -> ErrorSummary:
    """Error figures of ``records`` against the truth attached to them."""
    n = 0
    errs: list[float] = []
    after: list[float] = []
    flagged: list[float] = []
    t_conv: float | None = None
    for r in records:
        n += 1
        if t_conv is None and r.pose.converged:
            t_conv = r.t_s
        e = r.error_m()
        if e is None:
            continue
        errs.append(e)
        if t_conv is not None:
            after.append(e)
        if r.pose.converged:
            flagged.append(e)
    return ErrorSummary(
        n,
        len(errs),
        ErrorFigures.of(errs),
        ErrorFigures.of(after),
        ErrorFigures.of(flagged),
        t_conv,
    )
