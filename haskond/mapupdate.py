"""Radio maps brought up to date from positioned scans, without a new survey.

[P] pure: KONSENS messages (dicts, or JSON lines) in, a new :class:`RadioMap` out. The I/O
shells are ``haskond map update`` (``haskond.cli_map``) and the MongoDB reader
(``haskond.mapstore.read_scan_documents``). The loop and its rules, for an operator:
``docs/map-maintenance.md``; the format of the messages: ``docs/konsens-protocol.md``.

Three kinds of scan, told apart by their position:

* **exact** (``pos`` without ``cov``): a survey scan or a fixed SensDug node. Weight 1.
* **robot** (``pos.cov`` = ``[var_x, cov_xy, var_y]`` m²): a robot's scan at its own pose
  estimate. Weight ``robot_weight * s² / (s² + sigma²)`` with ``s`` the landmark spacing and
  ``sigma² = (var_x + var_y) / 2``; zero when ``sigma > robot_max_sigma_factor * s`` (a
  robot that does not know where it is writes nothing).
* anything without ``pos`` is not map data (counted, skipped).

Why the update cannot run away with its own errors (a naive blend of a robot's scans at its
own estimates made a map that agreed with itself and was wrong; on the UJI walks, which run
between the survey's landmarks, every AP also reads a few dB off its nearest landmark,
consistently, so a robot's residuals are biased per AP however many there are):

* the base map is a **prior** per landmark with an effective sample count capped at
  ``prior_scans_cap``, so new data moves it, but a few scans cannot overwrite it;
* a **whole-map level shift** from robot scans alone (no survey covering the map) needs at
  least ``robot_level_min_db`` and ``level_agree`` of the landmarks on its side;
* **per-AP shifts** are decided by exact scans (a survey, fixed nodes) where they heard the
  AP: the median of (observed - map) over their landmarks, one vote each. Robot scans
  alone shift an AP only when the fixed nodes that hear it agree (same side; the smaller
  shift is applied), or, where no exact scan heard it, for a change of at least
  ``robot_alarm_db`` seen at ``robot_shift_min_landmarks`` landmarks with ``shift_agree``
  of them on its side; shifts are capped at ``max_shift_db``;
* robot scans move a landmark's known values only with ``robot_local_weight`` of their
  weight (default 0: never), and no update moves one value by more than
  ``max_local_move_db`` beyond the AP's shift;
* an AP is **retired** when the scans that should have heard it, counted where the map
  hears it reliably (rate >= ``retire_min_rate``), expected at least
  ``retire_min_expected`` detections and got fewer than ``retire_ratio`` of them (a weak AP
  another receiver misses is not gone); otherwise the detection rate of each landmark
  decays with the exact scans that did not hear it;
* a **new AP** enters from exact scans, or from robot scans when their weights sum to at
  least ``new_ap_min_weight`` over at least ``new_ap_min_landmarks`` landmarks, with a walk
  covering the map; a known AP gets a robot-only value where the survey did not hear it
  only if the robot heard it in ``robot_new_cell_rate`` of its scans there.

Receiver offset hook (issue 14 §3): ``offsets_db`` maps a node id to the dB its receiver
reads above the map's (the filter's ``rss_offset_db`` estimate); it is subtracted from that
node's robot readings before anything else.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from haskond import jsontext
from haskond.errors import HaskondError, RadioMapError
from haskond.konsenswire import NODE_ID
from haskond.radiomap import RSS_MAX_DBM, RSS_MIN_DBM, RadioMap, is_bssid, normalize_bssid


class ScanFormatError(HaskondError, ValueError):
    """A stored or sent KONSENS message is not a usable positioned scan (says why)."""


@dataclass(frozen=True, slots=True)
class PositionedScan:
    """One scan at a position: ``readings`` bssid -> dBm (the strongest per AP).

    ``cov_m2`` is ``(var_x, cov_xy, var_y)`` m² for a position that is an estimate (a
    robot's pose), None for an exact one (survey, fixed node).
    """

    node: str
    t_s: float
    x_m: float
    y_m: float
    floor: int
    map_id: str
    readings: Mapping[str, float]
    cov_m2: tuple[float, float, float] | None = None

    @property
    def exact(self) -> bool:
        """True for a surveyed or fixed-node position (no covariance)."""
        return self.cov_m2 is None


@dataclass(slots=True)
class ReadStats:
    """What reading messages skipped (counts); ``errors`` holds the first few reasons."""

    messages: int = 0
    scans: int = 0
    without_pos: int = 0
    malformed: int = 0
    readings_malformed: int = 0
    errors: list[str] = field(default_factory=list)

    MAX_ERRORS = 5

    def error(self, where: str, why: str) -> None:
        self.malformed += 1
        if len(self.errors) < self.MAX_ERRORS:
            self.errors.append(f"{where}: {why}")


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ScanFormatError(f"{what} is not a finite number: {value!r}")
    return float(value)


def _is_utf8(text: str) -> bool:
    """Whether ``text`` can be written out (no lone surrogate from a ``\\u`` escape)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def scan_from_message(
    doc: Mapping[str, Any], stats: ReadStats | None = None
) -> PositionedScan | None:
    """The positioned scan of one KONSENS message (the wire format, or KONSENS' stored
    document: ``_id`` and extra fields are ignored), or None when it has no ``pos``.

    A malformed reading (no MAC address, RSS outside -120..0 dBm) is skipped and counted
    in ``stats.readings_malformed``; an AP read twice keeps its strongest value.

    Raises:
        ScanFormatError: not an object, or ``pos``/``node``/``t``/``readings``/``cov``
            malformed.
    """
    if not isinstance(doc, Mapping):
        raise ScanFormatError("a message must be a JSON object")
    pos = doc.get("pos")
    if pos is None:
        return None
    if not isinstance(pos, Mapping):
        raise ScanFormatError("pos must be an object")
    node = doc.get("node")
    if not isinstance(node, str) or not NODE_ID.fullmatch(node):
        raise ScanFormatError("node must be a KONSENS node id ([A-Za-z0-9][A-Za-z0-9._:@-]*)")
    t_s = _number(doc.get("t"), "t")
    x_m, y_m = _number(pos.get("x"), "pos.x"), _number(pos.get("y"), "pos.y")
    floor = pos.get("floor")
    if isinstance(floor, bool) or not isinstance(floor, int):
        raise ScanFormatError(f"pos.floor must be an integer, got {floor!r}")
    map_id = pos.get("map")
    if not isinstance(map_id, str) or not _is_utf8(map_id):
        raise ScanFormatError(f"pos.map must be a string of UTF-8 text, got {map_id!r}")
    cov: tuple[float, float, float] | None = None
    if pos.get("cov") is not None:
        raw = pos["cov"]
        if not isinstance(raw, list | tuple) or len(raw) != 3:
            raise ScanFormatError("pos.cov must be [var_x, cov_xy, var_y] (m²)")
        vx, cxy, vy = (_number(v, "pos.cov") for v in raw)
        if vx < 0 or vy < 0 or cxy * cxy > vx * vy * (1 + 1e-9):
            raise ScanFormatError(f"pos.cov {list(raw)} is not a covariance")
        cov = (vx, cxy, vy)
    readings = doc.get("readings")
    if not isinstance(readings, list):
        raise ScanFormatError("readings must be a list")
    rss: dict[str, float] = {}
    for r in readings:
        mac = r.get("mac") if isinstance(r, Mapping) else None
        value = r.get("rss") if isinstance(r, Mapping) else None
        bssid = normalize_bssid(mac) if isinstance(mac, str) else ""
        if (
            not is_bssid(bssid)
            or isinstance(value, bool)
            or not isinstance(value, int | float)
            or not RSS_MIN_DBM <= value <= RSS_MAX_DBM
        ):
            if stats is not None:
                stats.readings_malformed += 1
            continue
        rss[bssid] = max(float(value), rss.get(bssid, -math.inf))
    return PositionedScan(node, t_s, x_m, y_m, floor, map_id, rss, cov)


def read_messages(
    docs: Iterable[Any], stats: ReadStats | None = None, where: str = "message"
) -> list[PositionedScan]:
    """The positioned scans among ``docs`` (dicts); a malformed one is counted in ``stats``
    with its reason and skipped, a message without ``pos`` is counted and skipped."""
    st = stats if stats is not None else ReadStats()
    out: list[PositionedScan] = []
    for i, doc in enumerate(docs, 1):
        st.messages += 1
        try:
            scan = scan_from_message(doc, st)
        except ScanFormatError as err:
            st.error(f"{where} {i}", str(err))
            continue
        if scan is None:
            st.without_pos += 1
            continue
        st.scans += 1
        out.append(scan)
    return out


def read_lines(
    lines: Iterable[str | bytes], stats: ReadStats | None = None, where: str = "line"
) -> list[PositionedScan]:
    """The positioned scans of KONSENS messages, one JSON object a line (blank lines
    skipped). A line that is not JSON, or not a usable message, is counted and skipped."""
    st = stats if stats is not None else ReadStats()
    out: list[PositionedScan] = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            doc = jsontext.decode(line)
        except jsontext.JsonTextError as err:
            st.messages += 1
            st.error(f"{where} {i}", str(err))
            continue
        out.extend(read_messages([doc], st, where=f"{where} {i}"))
    return out


@dataclass(frozen=True, slots=True)
class UpdateOptions:
    """Tuning of :func:`update_map` (defaults measured on ``bench/map_aging.py``).

    ``floor`` / ``map_id``: only scans whose ``pos`` names these (None: the scans must all
    be on one floor and map). ``offsets_db``: node id -> dB its receiver reads above the map,
    subtracted from that node's robot readings (issue 14 §3 hook).
    """

    floor: int | None = None
    map_id: str | None = None
    prior_scans_cap: float = 12.0  # the base map's evidence per landmark, in scans, at most
    robot_weight: float = 0.5  # weight of a robot scan with a perfectly known pose
    robot_max_sigma_factor: float = 1.0  # sigma beyond this x spacing: weight 0
    robot_gate_db: float = 5.0  # a robot scan that fits its landmark worse is left out
    robot_local_weight: float = 0.0  # share of a robot scan's weight in a landmark's own value
    assign_max_factor: float = 0.5  # an exact scan farther than this x spacing is off the map
    min_shift_db: float = 1.0  # smaller AP shifts are noise: left alone
    max_shift_db: float = 15.0  # an AP's shift per update, at most
    shift_prior_weight: float = 1.0  # shrinks a shift seen by little weight towards 0
    shift_min_landmarks: int = 3  # evidence of an AP's shift needs this many landmarks
    node_alarm_db: float = 8.0  # ... unless fixed nodes see a change at least this large
    level_min_cells: int = 20  # (landmark, AP) values needed to shift the whole map
    robot_level_min_db: float = 3.0  # a whole-map shift without a survey: at least this
    level_agree: float = 0.75  # ... and this share of the landmarks must see its sign
    robot_alarm_db: float = 9.0  # an AP's shift from robot scans alone: at least this
    robot_shift_min_landmarks: int = 5  # ... seen at this many landmarks
    shift_agree: float = 0.8  # ... with this share of them on the shift's side
    local_min_coverage: float = 0.5  # landmark values move only if this share is scanned
    max_local_move_db: float = 6.0  # one update moves one value at most this far (beyond shift)
    retire_min_expected: float = 5.0  # detections expected before an AP may be retired
    retire_ratio: float = 0.1  # retired when fewer than this share of them came
    retire_min_rate: float = 0.5  # ... counted where the map hears the AP this often
    new_ap_min_weight: float = 5.0  # robot scans' weight that must hear a new AP
    new_ap_min_landmarks: int = 2  # ... at this many landmarks
    new_cell_min_weight: float = 1.0  # a landmark's own weight to give a new value
    robot_new_cell_rate: float = 1.0  # robot detection rate for a known AP the survey missed
    offsets_db: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in (
            "prior_scans_cap",
            "robot_weight",
            "robot_max_sigma_factor",
            "assign_max_factor",
            "new_cell_min_weight",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise RadioMapError(f"{name} must be > 0, got {value}")
        for name in (
            "robot_local_weight",
            "retire_ratio",
            "level_agree",
            "shift_agree",
            "robot_new_cell_rate",
            "retire_min_rate",
        ):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise RadioMapError(f"{name} must be within 0..1, got {value}")


@dataclass(frozen=True, slots=True)
class ApChange:
    """What an update did to one AP: ``kind`` is ``added``, ``retired`` or ``shifted``;
    ``shift_db`` the level change applied (0 for the others); ``weight`` the evidence."""

    bssid: str
    kind: str
    shift_db: float
    weight: float


@dataclass(frozen=True, slots=True)
class UpdateStats:
    """What an update used and left out (counts)."""

    scans_exact: int
    scans_robot: int
    scans_weightless: int  # robot scans whose covariance is too large to count
    scans_inconsistent: int  # robot scans that do not fit the map where they claim to be
    scans_off_map: int  # exact scans too far from every landmark, or outside the bounds
    scans_other_place: int  # scans on another floor or map
    cells_changed: int  # (landmark, AP) values that moved by more than 0.05 dB or appeared
    level_shift_db: float  # the shift applied to the whole map (dB)
    changes: tuple[ApChange, ...]

    def count(self, kind: str) -> int:
        """How many APs were ``added``, ``retired`` or ``shifted``."""
        return sum(1 for c in self.changes if c.kind == kind)


@dataclass(frozen=True, slots=True)
class MapUpdate:
    """The updated map with its statistics."""

    radio_map: RadioMap
    stats: UpdateStats


def robot_weight(cov_m2: tuple[float, float, float], spacing_m: float, o: UpdateOptions) -> float:
    """The weight (0..``o.robot_weight``) of a robot scan whose pose has covariance
    ``cov_m2`` (var_x, cov_xy, var_y m²) on a map of landmark spacing ``spacing_m``."""
    sigma2 = 0.5 * (cov_m2[0] + cov_m2[2])
    s2 = spacing_m * spacing_m
    if sigma2 > (o.robot_max_sigma_factor**2) * s2:
        return 0.0
    return o.robot_weight * s2 / (s2 + sigma2)


def _spread_db(
    base: RadioMap, lm: int, readings: Mapping[str, float], col: Mapping[str, int]
) -> float:
    """How badly a scan fits its landmark: the median absolute deviation (dB) of (reading -
    map) about its median, over the APs the map has there (0 with fewer than 3). A level
    change moves the median, not the spread; a wrong place scatters the differences."""
    row = base.rss[lm]
    diff = [
        v - row[col[b]] for b, v in readings.items() if b in col and not math.isnan(row[col[b]])
    ]
    if len(diff) < 3:
        return 0.0
    d = np.asarray(diff)
    return float(np.median(np.abs(d - np.median(d))))


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values, kind="stable")
    v, w = values[order], weights[order]
    cum = np.cumsum(w)
    return float(v[int(np.searchsorted(cum, 0.5 * cum[-1]))])


def _vote(
    resid: np.ndarray, weight: np.ndarray, heard: np.ndarray, o: UpdateOptions
) -> tuple[float, int, float]:
    """One AP's shift from one kind of scan: the median of the residuals ``resid`` (L,) over
    the landmarks where the map has a value (``heard``) and the scans heard it
    (``weight`` > 0), one vote each, shrunk towards 0 by ``o.shift_prior_weight`` against the
    total weight; with the number of those landmarks and the total weight."""
    sel = heard & (weight > 0)
    n = int(np.count_nonzero(sel))
    if n == 0:
        return 0.0, 0, 0.0
    total = float(weight[sel].sum())
    med = float(np.median(resid[sel])) * total / (total + o.shift_prior_weight)
    return med, n, total


def _pooled(
    weights: tuple[float, float],
    scan_w: np.ndarray,
    det_w: np.ndarray,
    det_x: np.ndarray,
    det_xx: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The exact and the robot scans' sums (first axis: exact, robot) pooled with
    ``weights``: scan weight (L,), detection weight (L, A), mean and variance (L, A) dBm
    (NaN where nothing was detected)."""
    f_exact, f_robot = weights
    pooled_scan_w = f_exact * scan_w[0] + f_robot * scan_w[1]
    pooled_det_w = f_exact * det_w[0] + f_robot * det_w[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (f_exact * det_x[0] + f_robot * det_x[1]) / pooled_det_w
        var = np.maximum((f_exact * det_xx[0] + f_robot * det_xx[1]) / pooled_det_w - mean**2, 0.0)
    return pooled_scan_w, pooled_det_w, mean, var


def _choose_place(scans: list[PositionedScan], o: UpdateOptions) -> tuple[int | None, str | None]:
    if o.floor is not None or o.map_id is not None or not scans:
        return o.floor, o.map_id
    places = sorted({(s.map_id, s.floor) for s in scans})
    if len(places) > 1:
        listed = ", ".join(f"map {m!r} floor {f}" for m, f in places[:6])
        raise RadioMapError(
            f"the scans lie on {len(places)} floors/maps ({listed}); choose one (--floor, --map)"
        )
    return places[0][1], places[0][0]


def update_map(
    base: RadioMap, scans: Iterable[PositionedScan], options: UpdateOptions | None = None
) -> MapUpdate:
    """``base`` brought up to date by ``scans`` (rules: the module docstring).

    The landmarks stay those of ``base`` (same positions and bounds); APs may be added
    (sorted after the kept ones) and retired. A scan set that tells nothing (none, or only
    robot scans with huge covariances) returns a map equal to ``base``.

    Raises:
        RadioMapError: scans on several floors/maps while ``options`` names neither, or bad
            options.
    """
    o = options if options is not None else UpdateOptions()
    scans = list(scans)
    floor, map_id = _choose_place(scans, o)
    spacing = base.median_spacing_m()
    xmin, ymin, xmax, ymax = base.bounds
    n_l, n_a0 = base.n_landmarks, base.n_aps
    col = base.ap_index()
    new_cols: dict[str, int] = {}
    other = off_map = weightless = inconsistent = n_exact = n_robot = 0
    # per scan: landmark, weight, exact, readings (after the offset hook)
    used: list[tuple[int, float, bool, Mapping[str, float]]] = []
    for s in scans:
        if (floor is not None and s.floor != floor) or (map_id is not None and s.map_id != map_id):
            other += 1
            continue
        if not (xmin <= s.x_m <= xmax and ymin <= s.y_m <= ymax):
            off_map += 1
            continue
        lm = int(base.nearest_landmark([[s.x_m, s.y_m]])[0])
        if s.cov_m2 is None:
            d = math.hypot(*(base.positions[lm] - (s.x_m, s.y_m)))
            if d > o.assign_max_factor * spacing:
                off_map += 1
                continue
            w, readings = 1.0, s.readings
            n_exact += 1
        else:
            w = robot_weight(s.cov_m2, spacing, o)
            if w <= 0.0:
                weightless += 1
                continue
            offset = o.offsets_db.get(s.node, 0.0)
            readings = {b: v - offset for b, v in s.readings.items()} if offset else s.readings
            if _spread_db(base, lm, readings, col) > o.robot_gate_db:
                inconsistent += 1
                continue
            n_robot += 1
        for b in readings:
            if b not in col and b not in new_cols:
                new_cols[b] = n_a0 + len(new_cols)
        used.append((lm, w, s.cov_m2 is None, readings))
    n_a = n_a0 + len(new_cols)
    allcol = {**col, **new_cols}
    # sums per landmark (scans) and per (landmark, AP) (detections), exact and robot apart
    scan_w = np.zeros((2, n_l))  # [exact, robot]
    det_w = np.zeros((2, n_l, n_a))
    det_x = np.zeros((2, n_l, n_a))
    det_xx = np.zeros((2, n_l, n_a))
    for lm, w, exact, readings in used:
        k = 0 if exact else 1
        scan_w[k, lm] += w
        for b, v in readings.items():
            j = allcol[b]
            det_w[k, lm, j] += w
            det_x[k, lm, j] += w * v
            det_xx[k, lm, j] += w * v * v
    if not used:
        stats = UpdateStats(0, 0, weightless, inconsistent, off_map, other, 0, 0.0, ())
        return MapUpdate(base, stats)

    mean0 = np.full((n_l, n_a), np.nan)
    mean0[:, :n_a0] = base.rss
    std0 = np.full((n_l, n_a), np.nan)
    if base.std is not None:
        std0[:, :n_a0] = base.std
    n_scans0 = (
        base.n_scans.astype(np.float64)
        if base.n_scans is not None
        else np.full(n_l, o.prior_scans_cap)
    )
    rate0 = np.zeros((n_l, n_a))
    if base.count is not None and base.n_scans is not None:
        rate0[:, :n_a0] = base.count / n_scans0[:, None]
    else:
        rate0[:, :n_a0] = np.where(np.isnan(base.rss), 0.0, 1.0)
    heard0 = ~np.isnan(mean0)

    w_any = det_w[0] + det_w[1]  # (L, A)
    with np.errstate(invalid="ignore", divide="ignore"):
        obs_mean = (det_x[0] + det_x[1]) / w_any
    changes: list[ApChange] = []

    # 1a. one level shift of the whole map (a device or building-wide change): the
    # weighted median over every (landmark, AP) the scans heard where the map has a value.
    # Without a survey (exact scans covering the map) it is the robots' word, and a walk
    # that runs between the landmarks reads each AP a few dB off them: then only a shift
    # of at least robot_level_min_db that most landmarks see on the same side counts
    both = heard0 & (w_any > 0)
    surveyed = np.count_nonzero(scan_w[0] > 0) >= o.local_min_coverage * n_l
    level = 0.0
    if np.count_nonzero(both) >= o.level_min_cells:
        # plain weights: a fixed node is trusted for its APs (below), not for the building
        resid_all = obs_mean - mean0
        med = _weighted_median(resid_all[both], w_any[both])
        lm_med = np.array([np.median(resid_all[i, both[i]]) for i in range(n_l) if both[i].any()])
        agree = float(np.mean(np.sign(lm_med) == np.sign(med)))
        if abs(med) >= (o.min_shift_db if surveyed else o.robot_level_min_db) and (
            surveyed or agree >= o.level_agree
        ):
            level = float(np.clip(med, -o.max_shift_db, o.max_shift_db))
    mean0s = mean0 + level
    # 1b. per-AP level shift beyond that. Exact scans (a survey, fixed nodes) decide when
    # they saw the AP: the median of (observed - map) over their landmarks, from several
    # landmarks, or from fewer when the change is an alarm (node_alarm_db). Robot scans
    # alone are biased per AP (their places are estimates, between the landmarks): they
    # shift an AP only when the fixed nodes that hear it agree (same side; the smaller of
    # the two shifts), or, where no exact scan heard it, when the change is at least
    # robot_alarm_db at robot_shift_min_landmarks landmarks with shift_agree of them on
    # its side. Each landmark votes once, so many scans at one place do not decide
    shift = np.zeros(n_a)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_k = det_x / det_w  # (2, L, A): exact, robot
    for j in range(n_a0):
        e_med, e_n, e_tot = _vote(mean_k[0, :, j] - mean0s[:, j], det_w[0, :, j], heard0[:, j], o)
        r_med, r_n, r_tot = _vote(mean_k[1, :, j] - mean0s[:, j], det_w[1, :, j], heard0[:, j], o)
        r_res = (
            mean_k[1, heard0[:, j] & (det_w[1, :, j] > 0), j]
            - mean0s[heard0[:, j] & (det_w[1, :, j] > 0), j]
        )
        r_agree = float(np.mean(np.sign(r_res) == np.sign(r_med))) if r_n else 0.0
        robot_ok = (
            r_n >= o.robot_shift_min_landmarks
            and r_agree >= o.shift_agree
            and abs(r_med) >= o.min_shift_db
        )
        med = 0.0
        if e_n:
            if (e_n >= o.shift_min_landmarks and abs(e_med) >= o.min_shift_db) or abs(
                e_med
            ) >= o.node_alarm_db:
                med = e_med
            elif robot_ok and abs(e_med) >= o.min_shift_db and np.sign(e_med) == np.sign(r_med):
                med = math.copysign(min(abs(e_med), abs(r_med)), e_med)
        elif robot_ok and abs(r_med) >= o.robot_alarm_db:
            med = r_med
        if med == 0.0:
            continue
        shift[j] = float(np.clip(med, -o.max_shift_db - level, o.max_shift_db - level))
        changes.append(ApChange(base.bssids[j], "shifted", shift[j] + level, e_tot + r_tot))
    shift[:n_a0] += level
    mean1 = mean0 + shift[None, :]

    # 2. landmark values: the shifted prior blended with the local evidence. A landmark
    # fresher than its neighbours attracts every scan, so each kind of scan writes values,
    # detection rates and new APs only where it covers the map: a survey does, a robot's
    # walk does, a few fixed nodes do not (they correct levels, above)
    cover = np.count_nonzero(scan_w > 0, axis=1) / n_l  # [exact, robot]
    f_exact = 1.0 if cover[0] >= o.local_min_coverage else 0.0
    f_robot = o.robot_local_weight if cover[1] >= o.local_min_coverage else 0.0
    local_scan_w, local_det_w, local_mean, local_var = _pooled(
        (f_exact, f_robot), scan_w, det_w, det_x, det_xx
    )
    n0 = np.minimum(n_scans0, o.prior_scans_cap)  # (L,) prior evidence in scans
    c0 = rate0 * n0[:, None]  # prior detections (effective)
    seen = local_scan_w > 0
    n1 = np.where(seen, n0 + local_scan_w, n_scans0)
    c1 = np.where(seen[:, None], c0 + local_det_w, rate0 * n_scans0[:, None])
    mean2 = mean1.copy()
    std2 = std0.copy()
    # blend where the map had a value and the landmark's scans heard the AP
    blend = heard0 & (local_det_w > 0)
    c0b = np.where(blend, c0, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        blended = (c0b * mean1 + local_det_w * local_mean) / (c0b + local_det_w)
        move = np.clip(blended - mean1, -o.max_local_move_db, o.max_local_move_db)
        mean2 = np.where(blend, mean1 + move, mean2)
        s0 = np.nan_to_num(std0)
        var = (
            c0b * s0**2
            + local_det_w * local_var
            + c0b * local_det_w / (c0b + local_det_w) * (blended - mean1) ** 2
        ) / (c0b + local_det_w)
        std2 = np.where(blend, np.sqrt(var), std2)
    # new values: a landmark that had none for the AP and now has enough evidence of it
    robot_ap_w = det_w[1].sum(axis=0)
    robot_ap_ls = np.count_nonzero(det_w[1] > 0, axis=0)
    robot_ok = (robot_ap_w >= o.new_ap_min_weight) & (robot_ap_ls >= o.new_ap_min_landmarks)
    # an AP new to the map, heard at a single place, would pull every scan that hears it
    # there (the map says "not heard" everywhere else): it needs several landmarks
    any_ls = np.count_nonzero(w_any > 0, axis=0)
    admit = np.ones(n_a, dtype=bool)
    admit[n_a0:] = any_ls[n_a0:] >= o.new_ap_min_landmarks
    # a robot's walk that covers the map gives new values their full weight (they have no
    # prior to disagree with), whatever robot_local_weight gives the known ones
    g_robot = 1.0 if cover[1] >= o.local_min_coverage else 0.0
    new_scan_w, new_det_w, new_mean, new_var = _pooled(
        (f_exact, g_robot), scan_w, det_w, det_x, det_xx
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        # the detection rate of a new value is its own evidence's, not diluted by the
        # prior's silence (the AP may not have existed then)
        new_rate = new_det_w / new_scan_w[:, None]
    # where the survey did not hear a known AP, robot scans must hear it in most of theirs
    # (one weak detection at an estimated place is no reason to contradict a survey)
    with np.errstate(invalid="ignore", divide="ignore"):
        robot_rate_ok = np.ones((n_l, n_a), dtype=bool)
        robot_rate_ok[:, :n_a0] = det_w[1, :, :n_a0] >= o.robot_new_cell_rate * scan_w[1][:, None]
    fresh = (
        ~heard0
        & admit[None, :]
        & (
            ((det_w[0] > 0) & (f_exact > 0))
            | (
                robot_ok[None, :]
                & (g_robot > 0)
                & (new_det_w >= o.new_cell_min_weight)
                & robot_rate_ok
            )
        )
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        exact_mean = det_x[0] / det_w[0]
        exact_std = np.sqrt(np.maximum(det_xx[0] / det_w[0] - exact_mean**2, 0.0))
        fresh_mean = np.where(robot_ok[None, :], new_mean, exact_mean)
        fresh_std = np.where(robot_ok[None, :], np.sqrt(new_var), exact_std)
    fresh_rate = new_rate
    mean2 = np.where(fresh, fresh_mean, mean2)
    std2 = np.where(fresh, fresh_std, std2)
    c1 = np.where(fresh, fresh_rate * n1[:, None], c1)

    # 3. retirement: APs the scans should have heard and did not, counted only where the
    # map hears them reliably (detection rate at least retire_min_rate): a weak AP heard
    # in a few scans of a survey is missed by another receiver without having gone
    keep = np.ones(n_a, dtype=bool)
    all_scan_w = scan_w[0] + scan_w[1]
    for j in range(n_a0):
        per_lm = all_scan_w * rate0[:, j]
        strong = (rate0[:, j] >= o.retire_min_rate) & (per_lm >= 0.5)
        expected = float(per_lm[strong].sum())
        got = float(w_any[strong, j].sum())
        # silence at one place is a local change (the decay below handles it), not a retirement
        if (
            expected >= o.retire_min_expected
            and int(np.count_nonzero(strong)) >= o.shift_min_landmarks
            and got < o.retire_ratio * expected
        ):
            keep[j] = False
            changes = [c for c in changes if c.bssid != base.bssids[j]]
            changes.append(ApChange(base.bssids[j], "retired", 0.0, expected))

    n1_int = np.maximum(np.round(n1), 1.0)
    count1 = np.minimum(
        np.round(c1 * (n1_int / np.where(n1 > 0, n1, 1.0))[:, None]), n1_int[:, None]
    )
    has = ~np.isnan(mean2)
    count1 = np.where(has, np.maximum(count1, 0.0), 0.0)
    # a value whose detections decayed to nothing is no longer heard there
    gone = has & (count1 < 1.0)
    mean2[gone] = np.nan
    std2[gone] = np.nan
    has &= ~gone
    keep &= has.any(axis=0)
    for b, j in new_cols.items():
        if keep[j]:
            changes.append(ApChange(b, "added", 0.0, float(w_any[:, j].sum())))
    for j in range(n_a0):
        if not keep[j] and not any(
            c.bssid == base.bssids[j] and c.kind == "retired" for c in changes
        ):
            changes.append(ApChange(base.bssids[j], "retired", 0.0, 0.0))
    if not keep.any():
        raise RadioMapError("the update would retire every AP: check the scans' floor and map")
    mean2 = np.clip(mean2, RSS_MIN_DBM, RSS_MAX_DBM)
    bssids = [*base.bssids, *new_cols]
    kept = np.flatnonzero(keep)
    changed = np.where(
        heard0[:, kept],
        np.abs(np.nan_to_num(mean2[:, kept] - mean0[:, kept], nan=1.0)) > 0.05,
        has[:, kept],
    )
    radio_map = RadioMap(
        base.positions,
        [bssids[j] for j in kept],
        mean2[:, kept],
        std=std2[:, kept],
        count=count1[:, kept],
        n_scans=n1_int,
        bounds=base.bounds,
    )
    stats = UpdateStats(
        scans_exact=n_exact,
        scans_robot=n_robot,
        scans_weightless=weightless,
        scans_inconsistent=inconsistent,
        scans_off_map=off_map,
        scans_other_place=other,
        cells_changed=int(np.count_nonzero(changed)),
        level_shift_db=level,
        changes=tuple(sorted(changes, key=lambda c: (c.kind, c.bssid))),
    )
    return MapUpdate(radio_map, stats)
