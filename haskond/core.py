"""The localisation core: timestamped events in, pose records out. Live and replay share it.

[P] pure: no clock, no threads, no I/O; event time is the events' ``t_s`` and randomness is
the filter's own seeded generator, so a session log replays to the same records
(``docs/replay.md``).

:class:`Localizer` owns a :class:`~haskond.dsk.FrameParser`, a
:class:`~haskond.odometry.DiffDrive` and a :class:`~haskond.filter.ParticleFilter`:

* ``DskBytes`` -> frames -> odometry increments, composed into one pending increment in the
  robot frame of the pose at the last prediction. ``predict`` runs once just before each
  scan update, and also early when the pending motion exceeds ``flush_m`` / ``flush_rad``
  (a long scan gap must not become one huge, badly modelled step).
* ``IwText`` -> :func:`~haskond.wifi.scan_from_iw` -> :class:`~haskond.wifi.Scan`; a failed
  run is counted by kind and logged, never raised; a scan with no AP the map knows is no
  measurement (nothing is predicted or published). Otherwise predict(pending), update,
  estimate -> one :class:`PoseRecord`.
* ``Truth`` -> remembered; attached to the next record when at most ``max_truth_age_s`` old.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from haskond.dsk import FrameParser
from haskond.errors import ScanError
from haskond.events import DskBytes, Event, IwText, Truth
from haskond.filter import ParticleFilter
from haskond.odometry import DiffDrive, RobotGeometry, compose
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from haskond.wifi import scan_from_iw

log = logging.getLogger(__name__)

FLUSH_M = 0.5
"""Pending translation (m) that triggers a prediction without waiting for a scan."""
FLUSH_RAD = 0.5
"""Pending rotation (rad) that triggers a prediction without waiting for a scan."""
MAX_TRUTH_AGE_S = 1.0
"""A truth pose older than this (s) is not attached to a record."""

Publish = Literal["scan", "predict"]


@dataclass(frozen=True, slots=True)
class PoseRecord:
    """One published estimate: what ``haskond replay`` writes, one JSON object a line.

    ``t_s`` is the time of the event that produced it (the scan's), ``scan_aps`` the APs with
    a dBm reading in the scan, ``matched_aps`` those the radio map knows (0 for a record
    published after an odometry-only prediction), ``truth`` the latest ground truth
    ``(x_m, y_m, theta_rad)`` when recent enough, else None.
    """

    t_s: float
    pose: Pose
    scan_aps: int
    matched_aps: int
    truth: tuple[float, float, float] | None = None

    def error_m(self) -> float | None:
        """Distance from the estimate to the truth, metres; None without truth."""
        if self.truth is None:
            return None
        return self.pose.error_m(self.truth[0], self.truth[1])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``t``, the pose fields of :meth:`Pose.to_dict`, ``aps``, ``truth``."""
        d = self.pose.to_dict()
        d["t"] = self.t_s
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
    predicts: int = 0  # predictions made (scan updates + early flushes)
    flushes: int = 0  # predictions made early because the pending motion was large
    records: int = 0  # pose records returned
    records_with_truth: int = 0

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
        flush_m, flush_rad: the early-prediction thresholds on the pending motion.
        max_truth_age_s: how old a truth pose may be to be attached to a record.

    :meth:`handle` never raises on input data: bad bytes, failed scans and unknown APs are
    counted (:attr:`stats`) and logged.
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
    ) -> None:
        if publish not in ("scan", "predict"):
            raise ValueError(f"publish must be 'scan' or 'predict', got {publish!r}")
        if not (flush_m > 0 and flush_rad > 0):
            raise ValueError("flush_m and flush_rad must be > 0")
        self.map = radio_map
        self.geometry = geometry
        self.parser = FrameParser()
        self.odometry = DiffDrive(geometry)
        self.filter = ParticleFilter(radio_map, n_particles, seed, **dict(filter_options or {}))
        self._seed = seed
        self._filter_options = dict(filter_options or {})
        self._map_swaps = 0
        self.max_scan_age_ms = max_scan_age_ms
        self.publish = publish
        self.flush_m = float(flush_m)
        self.flush_rad = float(flush_rad)
        self.max_truth_age_s = float(max_truth_age_s)
        self.core_stats = CoreStats()
        self._known = frozenset(radio_map.bssids)
        self._pending = (0.0, 0.0, 0.0)
        self._truth: Truth | None = None

    # -- state ------------------------------------------------------------------------------

    @property
    def pending_motion(self) -> tuple[float, float, float]:
        """Odometry not yet predicted: ``(dx_m, dy_m, dtheta_rad)`` in the robot frame of the
        pose at the last prediction."""
        return self._pending

    @property
    def stats(self) -> dict[str, dict[str, Any]]:
        """Every counter, by part: ``dsk`` (parser), ``odometry``, ``filter``, ``core``
        (events, scans, scan failures by kind, predictions, records). Plain, JSON-ready."""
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
        """Re-draw the particles around a pose (3 x 3 ``cov``, m², m·rad, rad²); pending
        odometry is dropped (it led to the old belief)."""
        self._pending = (0.0, 0.0, 0.0)
        self.filter.reset_gaussian(x_m, y_m, theta_rad, cov)

    def set_map(self, radio_map: RadioMap, min_sigma_m: float = 0.1) -> None:
        """Localise against ``radio_map`` from now on, keeping the pose: a new filter (seeded
        from the seed and the swap count) drawn around the current estimate, each position
        sigma at least ``min_sigma_m``. Parser and odometry state carry over."""
        est = self.filter.estimate()
        self._map_swaps += 1
        seed = None if self._seed is None else [self._seed, self._map_swaps]
        self.filter = ParticleFilter(radio_map, self.filter.n, seed, **self._filter_options)
        self.map = radio_map
        self._known = frozenset(radio_map.bssids)
        cov = np.array(est.cov, dtype=np.float64)
        floor = np.diag([min_sigma_m**2, min_sigma_m**2, 0.05**2])
        cov = 0.5 * (cov + cov.T) + floor
        self.filter.reset_gaussian(est.x, est.y, est.theta, cov)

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
        raise TypeError(f"not an event: {type(event).__name__}")

    def run(self, events: Iterable[Event]) -> Iterator[PoseRecord]:
        """:meth:`handle` every event in order, yielding the records (the replay loop)."""
        for event in events:
            yield from self.handle(event)

    def _on_dsk(self, event: DskBytes) -> list[PoseRecord]:
        out: list[PoseRecord] = []
        step = self.odometry.step
        for frame in self.parser.feed(event.data):
            delta = step(frame)
            if delta is None:
                continue
            self._pending = p = compose(self._pending, delta)
            if math.hypot(p[0], p[1]) > self.flush_m or abs(p[2]) > self.flush_rad:
                self.core_stats.flushes += 1
                self._predict()
                if self.publish == "predict":
                    out.append(self._record(event.t_s, 0, 0))
        return out

    def _on_iw(self, event: IwText) -> list[PoseRecord]:
        st = self.core_stats
        try:
            scan = scan_from_iw(event, max_age_ms=self.max_scan_age_ms)
        except ScanError as err:
            kind = type(err).__name__
            st.scan_failures += 1
            st.scan_errors[kind] = st.scan_errors.get(kind, 0) + 1
            log.log(
                logging.INFO if kind in ("ScanBusy", "ScanAborted") else logging.WARNING,
                "t=%.3f: scan failed (%s): %s",
                event.t_s,
                kind,
                err,
            )
            return []
        st.scans += 1
        rss = scan.rss()
        if not rss:
            st.scans_empty += 1
            log.info("t=%.3f: empty scan (%d records): no measurement", event.t_s, len(scan.bss))
            return []
        matched = sum(1 for b in rss if b in self._known or b.strip().lower() in self._known)
        if matched == 0:
            st.scans_unmatched += 1
            log.info("t=%.3f: scan of %d APs, none in the map: no measurement", event.t_s, len(rss))
            return []
        self._predict()
        self.filter.update(rss)
        return [self._record(event.t_s, len(rss), matched)]

    def _predict(self) -> None:
        dx, dy, dth = self._pending
        self._pending = (0.0, 0.0, 0.0)
        self.core_stats.predicts += 1
        self.filter.predict(dx, dy, dth)

    def _record(self, t_s: float, scan_aps: int, matched_aps: int) -> PoseRecord:
        truth = self._truth
        pair: tuple[float, float, float] | None = None
        if truth is not None and 0.0 <= t_s - truth.t_s <= self.max_truth_age_s:
            pair = (truth.x, truth.y, truth.theta)
            self.core_stats.records_with_truth += 1
        self.core_stats.records += 1
        return PoseRecord(t_s, self.filter.estimate(), scan_aps, matched_aps, pair)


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
