"""Quality report of a radio map: coverage, samples, APs, and the fixed nodes' drift alarms.

[P] pure: :func:`report_map` turns a :class:`~haskond.radiomap.RadioMap` into a
:class:`MapReport` (numbers, ``to_dict()`` for JSON, ``text()`` for people). Drawing it is
:mod:`haskond.mapplot`. What each figure means: ``docs/map-building.md``.

:func:`read_changes` validates the lines of ``konsens aps changes --json`` (one JSON object
a line; parsed here, haskond never imports sensdug) into :class:`DriftChange` records, and
``report_map(radio_map, changes)`` adds the drift section: per AP of the changes, known to
the map or not, what changed at which node and when (docs/map-maintenance.md).
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from haskond import jsontext
from haskond.errors import RadioMapError
from haskond.radiomap import RadioMap, is_bssid, normalize_bssid

MAX_GRID_CELLS = 1_000_000  # a coarser grid beyond this; a report must not eat the memory
MAX_CHANGE_LINE_BYTES = 64 * 1024  # a konsens change line is ~300 bytes; longer is not one
MAX_T_S = 253_402_300_799.0  # 9999-12-31T23:59:59Z: the last time ISO 8601 text can name
MAX_NAME_CHARS = 256  # node and map ids: longer is not an id
MAX_FLOOR = 2**31  # |floor| below this
CHANGE_KINDS = ("appeared", "vanished", "shifted")


class ChangeFormatError(ValueError):
    """A line of ``konsens aps changes --json`` is not a usable change; the text says why."""


@dataclass(frozen=True, slots=True)
class DriftChange:
    """One change of one AP at one fixed node, as ``konsens aps changes --json`` prints it:
    ``change`` one of :data:`CHANGE_KINDS`, ``t_s`` Unix seconds, levels in dBm (None where
    not heard), the node's position ``x_m, y_m`` (m), ``floor`` and ``map_id``."""

    t_s: float
    node: str
    mac: str
    change: str
    before_dbm: float | None
    after_dbm: float | None
    x_m: float
    y_m: float
    floor: int
    map_id: str

    @property
    def shift_db(self) -> float | None:
        """``after - before`` (dB) when both were heard."""
        if self.before_dbm is None or self.after_dbm is None:
            return None
        return self.after_dbm - self.before_dbm

    @property
    def when(self) -> str:
        """``t_s`` as ISO 8601 UTC text, to the second (``2026-12-21T19:00:00Z``)."""
        t = datetime.datetime.fromtimestamp(self.t_s, datetime.UTC)
        return t.strftime("%Y-%m-%dT%H:%M:%SZ")

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of one change in the report's drift section."""
        return {
            "t": self.when,
            "t_s": self.t_s,
            "node": self.node,
            "pos": {"x": self.x_m, "y": self.y_m, "floor": self.floor, "map": self.map_id},
            "change": self.change,
            "before_dbm": self.before_dbm,
            "after_dbm": self.after_dbm,
            "shift_db": self.shift_db,
        }

    def text(self) -> str:
        """``shifted -10.0 dB at node-a 2026-12-21T19:00:00Z`` (appeared/vanished alike)."""
        what = self.change
        if self.shift_db is not None and self.change == "shifted":
            what = f"shifted {self.shift_db:+.1f} dB"
        return f"{what} at {self.node} {self.when}"


@dataclass(slots=True)
class ChangeReadStats:
    """What :func:`read_changes` read: ``lines`` (not blank), ``skipped`` lines, and the
    first :attr:`MAX_ERRORS` reasons as ``"<where> N: why"``."""

    lines: int = 0
    skipped: int = 0
    errors: list[str] = field(default_factory=list)

    MAX_ERRORS = 10

    def skip(self, where: str, why: str) -> None:
        """Count one skipped line and keep its reason (the first few)."""
        self.skipped += 1
        if len(self.errors) < self.MAX_ERRORS:
            self.errors.append(f"{where}: {why}")


def _text_field(doc: Mapping[str, Any], key: str) -> str:
    v = doc.get(key)
    if not isinstance(v, str) or not v or len(v) > MAX_NAME_CHARS:
        raise ChangeFormatError(f"{key!r} must be a text of 1 to {MAX_NAME_CHARS} characters")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise ChangeFormatError(f"{key!r} holds a lone surrogate") from None
    if not v.isprintable():  # control characters would reach the operator's terminal
        raise ChangeFormatError(f"{key!r} holds control characters")
    return v


def _finite_field(doc: Mapping[str, Any], key: str, lo: float, hi: float) -> float:
    v = doc.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ChangeFormatError(f"{key!r} must be a number")
    try:
        f = float(v)
    except OverflowError:  # a 400-digit integer
        raise ChangeFormatError(f"{key!r} is out of range") from None
    if not (math.isfinite(f) and lo <= f <= hi):
        raise ChangeFormatError(f"{key!r} must be a finite number in {lo:g}..{hi:g}")
    return f


def _level_field(doc: Mapping[str, Any], key: str) -> float | None:
    return None if doc.get(key) is None else _finite_field(doc, key, -120.0, 0.0)


def change_from_dict(doc: Any) -> DriftChange:
    """The change of one decoded line of ``konsens aps changes --json`` (extra keys are
    ignored; ``shift_db`` is recomputed from the levels).

    Raises:
        ChangeFormatError: not an object, or ``t`` (Unix s, 0..:data:`MAX_T_S`), ``node``,
            ``mac`` (a MAC address), ``change``, ``before_dbm``/``after_dbm`` (-120..0 or
            null; both needed for ``shifted``) or ``pos`` (``x, y, floor, map``) malformed.
    """
    if not isinstance(doc, Mapping):
        raise ChangeFormatError("a change must be a JSON object")
    t = _finite_field(doc, "t", 0.0, MAX_T_S)
    node = _text_field(doc, "node")
    mac = doc.get("mac")
    if not isinstance(mac, str) or not is_bssid(normalize_bssid(mac)):
        raise ChangeFormatError("'mac' must be a MAC address")
    change = doc.get("change")
    if change not in CHANGE_KINDS:
        raise ChangeFormatError(f"'change' must be one of {', '.join(CHANGE_KINDS)}")
    before, after = _level_field(doc, "before_dbm"), _level_field(doc, "after_dbm")
    if change == "shifted" and (before is None or after is None):
        raise ChangeFormatError("a shifted AP needs 'before_dbm' and 'after_dbm'")
    pos = doc.get("pos")
    if not isinstance(pos, Mapping):
        raise ChangeFormatError("'pos' must be an object with x, y, floor, map")
    x, y = (
        _finite_field(pos, "x", -math.inf, math.inf),
        _finite_field(pos, "y", -math.inf, math.inf),
    )
    floor = pos.get("floor")
    if isinstance(floor, bool) or not isinstance(floor, int) or abs(floor) >= MAX_FLOOR:
        raise ChangeFormatError("'pos.floor' must be a whole number")
    return DriftChange(
        t, node, normalize_bssid(mac), str(change), before, after, x, y, floor,
        _text_field(pos, "map"),
    )  # fmt: skip


def read_changes(
    lines: Iterable[str | bytes], stats: ChangeReadStats | None = None, where: str = "line"
) -> list[DriftChange]:
    """The changes of ``konsens aps changes --json`` output, one JSON object a line (blank
    lines skipped). A line that is longer than :data:`MAX_CHANGE_LINE_BYTES`, not UTF-8
    (lone surrogates included), not JSON (nested too deeply, an integer over 4,300 digits)
    or not a usable change is counted in ``stats`` with its line number and skipped."""
    st = stats if stats is not None else ChangeReadStats()
    out: list[DriftChange] = []
    for i, line in enumerate(lines, 1):
        overlong = len(line) > MAX_CHANGE_LINE_BYTES  # a cut one may look blank: check first
        if not overlong and not line.strip():
            continue
        st.lines += 1
        try:
            if overlong:
                raise ChangeFormatError(f"longer than {MAX_CHANGE_LINE_BYTES} bytes")
            out.append(change_from_dict(_decode_line(line)))
        except ChangeFormatError as err:
            st.skip(f"{where} {i}", str(err))
    return out


def _decode_line(line: str | bytes) -> Any:
    try:
        return jsontext.decode(line)
    except jsontext.JsonTextError as err:
        raise ChangeFormatError(str(err)) from None


@dataclass(frozen=True, slots=True)
class CoverageGrid:
    """The report's grid: ``nx`` x ``ny`` cells of ``cell_x_m`` x ``cell_y_m`` tiling the
    map bounds from ``(x0_m, y0_m)``; ``empty`` lists the centres (m) of cells with no
    landmark, row by row."""

    x0_m: float
    y0_m: float
    cell_x_m: float
    cell_y_m: float
    nx: int
    ny: int
    empty: tuple[tuple[float, float], ...]


@dataclass(frozen=True, slots=True)
class ApDrift:
    """The changes of one AP at the fixed nodes (by time, then node); ``landmarks``: how
    many of the map's landmarks hear it, None for an AP the map does not know."""

    mac: str
    landmarks: int | None
    changes: tuple[DriftChange, ...]

    def to_dict(self) -> dict[str, Any]:
        """``{"mac", "landmarks", "changes": [...]}`` (no ``landmarks`` for an unknown AP)."""
        doc: dict[str, Any] = {"mac": self.mac}
        if self.landmarks is not None:
            doc["landmarks"] = self.landmarks
        doc["changes"] = [c.to_dict() for c in self.changes]
        return doc


@dataclass(frozen=True, slots=True)
class DriftSection:
    """The report's drift section: the changes of ``konsens aps changes --json`` split into
    APs of the map (``map_aps``) and APs it does not know (``unknown_aps``), each by MAC;
    ``lines``/``skipped``/``errors`` from :class:`ChangeReadStats`; ``duplicates``: changes
    given more than once (overlapping runs of ``konsens aps changes``), listed once."""

    map_aps: tuple[ApDrift, ...]
    unknown_aps: tuple[ApDrift, ...]
    duplicates: int
    lines: int
    skipped: int
    errors: tuple[str, ...]

    @property
    def n_changes(self) -> int:
        """Changes listed (map and unknown APs)."""
        return sum(len(a.changes) for a in (*self.map_aps, *self.unknown_aps))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of the section."""
        return {
            "changes": self.n_changes,
            "duplicates": self.duplicates,
            "lines": self.lines,
            "lines_skipped": self.skipped,
            "skipped": list(self.errors),
            "map_aps": [a.to_dict() for a in self.map_aps],
            "unknown_aps": [a.to_dict() for a in self.unknown_aps],
        }

    def lines_of_text(self, n_landmarks: int, max_listed: int) -> list[str]:
        """The section as lines of text (lists cut after ``max_listed`` entries)."""
        n_map, n_unknown = len(self.map_aps), len(self.unknown_aps)
        out = [
            f"drift alarms: {self.n_changes} changes of {n_map} map AP{_s(n_map)} and "
            f"{n_unknown} AP{_s(n_unknown)} not in the map"
            + (f"; {self.skipped} of {self.lines} lines skipped" if self.skipped else "")
        ]
        groups = (("map AP", "map APs", self.map_aps), ("AP", "APs", self.unknown_aps))
        for one, many, aps in groups:
            where = "" if aps is self.map_aps else " not in the map"
            for a in aps[:max_listed]:
                heard = f" (heard at {a.landmarks} of {n_landmarks} landmarks)"
                heard = "" if a.landmarks is None else heard
                events = _listing([c.text() for c in a.changes], max_listed)
                out.append(f"  {one}{where} {a.mac}{heard}: {events}")
            if len(aps) > max_listed:
                out.append(f"  and {len(aps) - max_listed} more {many}{where}")
        return out


def drift_section(
    bssids: Sequence[str],
    landmarks_per_ap: Sequence[int],
    changes: Iterable[DriftChange],
    stats: ChangeReadStats | None = None,
) -> DriftSection:
    """Group ``changes`` by AP against a map's ``bssids`` (``landmarks_per_ap``: the
    landmarks hearing each, same order); a change given twice is listed once."""
    heard = dict(zip(bssids, landmarks_per_ap, strict=True))
    given = list(changes)
    unique = list(dict.fromkeys(given))
    by_mac: dict[str, list[DriftChange]] = {}
    for c in unique:
        by_mac.setdefault(c.mac, []).append(c)
    aps = [
        ApDrift(mac, heard.get(mac), tuple(sorted(cs, key=lambda c: (c.t_s, c.node))))
        for mac, cs in sorted(by_mac.items())
    ]
    st = stats if stats is not None else ChangeReadStats()
    return DriftSection(
        map_aps=tuple(a for a in aps if a.landmarks is not None),
        unknown_aps=tuple(a for a in aps if a.landmarks is None),
        duplicates=len(given) - len(unique),
        lines=st.lines,
        skipped=st.skipped,
        errors=tuple(st.errors),
    )


@dataclass(frozen=True, slots=True)
class MapReport:
    """Figures of one radio map.

    ``samples_per_landmark``: scans taken at each landmark (``n_scans``), else the largest
    detection count of its row (a version-1 map), else ``None`` (no counts in the file).
    ``aps_per_landmark``: APs heard at each landmark. ``landmarks_per_ap``: landmarks that
    heard each AP (``bssids`` order). ``single_landmark_aps``: APs heard at exactly one.
    """

    n_landmarks: int
    n_aps: int
    bounds: tuple[float, float, float, float]
    median_spacing_m: float
    bssids: tuple[str, ...]
    positions: tuple[tuple[float, float], ...]
    samples_known: str  # "n_scans", "count" or "none"
    samples_per_landmark: tuple[int, ...] | None
    aps_per_landmark: tuple[int, ...]
    landmarks_per_ap: tuple[int, ...]
    single_landmark_aps: tuple[str, ...]
    grid: CoverageGrid
    drift: DriftSection | None = None  # with the fixed nodes' changes only

    @property
    def most_heard_ap(self) -> str | None:
        """The AP heard at the most landmarks (the first of equals); None without APs."""
        if not self.bssids:
            return None
        return self.bssids[int(np.argmax(self.landmarks_per_ap))]

    def choose_ap(self, bssid: str | None) -> str:
        """``bssid`` normalised if the map has it; the most heard AP when ``None``.

        Raises:
            RadioMapError: the map has no such AP.
        """
        if bssid is None:
            if self.most_heard_ap is None:
                raise RadioMapError("the map has no AP")
            return self.most_heard_ap
        name = normalize_bssid(bssid)
        if name not in self.bssids:
            raise RadioMapError(f"the map has no AP {name}")
        return name

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every figure."""
        g = self.grid
        return {
            "landmarks": self.n_landmarks,
            "aps": self.n_aps,
            "bounds": list(self.bounds),
            "median_spacing_m": self.median_spacing_m,
            "samples_known": self.samples_known,
            "samples_per_landmark": _spread(self.samples_per_landmark),
            "aps_per_landmark": _spread(self.aps_per_landmark),
            "landmarks_without_ap": sum(1 for n in self.aps_per_landmark if n == 0),
            "grid": {
                "cell_m": [g.cell_x_m, g.cell_y_m],
                "cells": g.nx * g.ny,
                "empty_cells": len(g.empty),
                "empty_centers_m": [list(c) for c in g.empty],
            },
            "single_landmark_aps": list(self.single_landmark_aps),
            "most_heard_ap": self.most_heard_ap,
            "landmarks_per_ap": dict(zip(self.bssids, self.landmarks_per_ap, strict=True)),
        } | ({} if self.drift is None else {"drift": self.drift.to_dict()})

    def text(self, *, max_listed: int = 10) -> str:
        """The report as lines of text (lists cut after ``max_listed`` entries)."""
        b, g = self.bounds, self.grid
        lines = [
            f"landmarks: {self.n_landmarks}, APs: {self.n_aps}, bounds "
            f"({b[0]:g}, {b[1]:g})-({b[2]:g}, {b[3]:g}) m, median spacing "
            f"{self.median_spacing_m:.3g} m",
        ]
        what = {"n_scans": "scans", "count": "samples (most detections)"}
        if self.samples_per_landmark is None:
            lines.append("samples per landmark: unknown (the map has no counts)")
        else:
            spread = _spread_text(self.samples_per_landmark)
            lines.append(f"{what[self.samples_known]} per landmark: {spread}")
        lines.append(f"APs heard per landmark: {_spread_text(self.aps_per_landmark)}")
        deaf = [i for i, n in enumerate(self.aps_per_landmark) if n == 0]
        if deaf:
            lines.append(
                f"landmarks that heard no AP: {len(deaf)}: "
                + _listing(
                    [f"({self.positions[i][0]:g}, {self.positions[i][1]:g})" for i in deaf],
                    max_listed,
                )
            )
        lines.append(
            f"cells without data: {len(g.empty)} of {g.nx * g.ny} "
            f"({g.cell_x_m:.3g} x {g.cell_y_m:.3g} m cells)"
            + (
                ": centres " + _listing([f"({x:.3g}, {y:.3g})" for x, y in g.empty], max_listed)
                if g.empty
                else ""
            )
        )
        lines.append(
            f"APs heard at only one landmark: {len(self.single_landmark_aps)}"
            + (
                ": " + _listing(list(self.single_landmark_aps), max_listed)
                if self.single_landmark_aps
                else ""
            )
        )
        if self.most_heard_ap is not None:
            lines.append(
                f"most heard AP: {self.most_heard_ap} "
                f"({max(self.landmarks_per_ap)} of {self.n_landmarks} landmarks)"
            )
        if self.drift is not None:
            lines += self.drift.lines_of_text(self.n_landmarks, max_listed)
        return "\n".join(lines)


def _spread(values: tuple[int, ...] | None) -> dict[str, float] | None:
    if values is None:
        return None
    a = np.asarray(values, dtype=np.float64)
    return {"min": float(a.min()), "median": float(np.median(a)), "max": float(a.max())}


def _spread_text(values: tuple[int, ...]) -> str:
    s = _spread(values)
    assert s is not None
    return f"min {s['min']:g}, median {s['median']:g}, max {s['max']:g}"


def _s(n: int) -> str:
    """The plural ending for ``n`` things."""
    return "" if n == 1 else "s"


def _listing(items: list[str], max_listed: int) -> str:
    more = len(items) - max_listed
    return ", ".join(items[:max_listed]) + (f" and {more} more" if more > 0 else "")


def coverage_grid(radio_map: RadioMap) -> CoverageGrid:
    """Cells of about the median landmark spacing tiling the bounds, and the empty ones.

    The bounds are split into ``max(1, round(width / spacing))`` columns (rows alike), so the
    cells tile them exactly and are within a factor 2/3..2 of the spacing; a landmark on a
    cell edge belongs to the cell above/right of it (the last cell keeps the far edge).
    """
    x0, y0, x1, y1 = radio_map.bounds
    spacing = radio_map.median_spacing_m()
    nx = max(1, round((x1 - x0) / spacing))
    ny = max(1, round((y1 - y0) / spacing))
    if nx * ny > MAX_GRID_CELLS:
        f = math.sqrt(nx * ny / MAX_GRID_CELLS)
        nx, ny = max(1, int(nx / f)), max(1, int(ny / f))
    cx, cy = (x1 - x0) / nx, (y1 - y0) / ny
    pos = radio_map.positions
    ix = np.clip(np.floor((pos[:, 0] - x0) / cx), 0, nx - 1).astype(np.intp)
    iy = np.clip(np.floor((pos[:, 1] - y0) / cy), 0, ny - 1).astype(np.intp)
    filled = np.zeros((ny, nx), dtype=bool)
    filled[iy, ix] = True
    ey, ex = np.nonzero(~filled)
    empty = tuple(
        (x0 + (i + 0.5) * cx, y0 + (j + 0.5) * cy)
        for j, i in zip(ey.tolist(), ex.tolist(), strict=True)
    )
    return CoverageGrid(x0, y0, cx, cy, nx, ny, empty)


def report_map(
    radio_map: RadioMap,
    changes: Iterable[DriftChange] | None = None,
    change_stats: ChangeReadStats | None = None,
) -> MapReport:
    """The quality report of ``radio_map`` (allocates O(L x A) plus the grid); with
    ``changes`` (from :func:`read_changes`, which filled ``change_stats``) its drift
    section."""
    heard = ~np.isnan(radio_map.rss)
    if radio_map.n_scans is not None:
        samples: tuple[int, ...] | None = tuple(int(v) for v in radio_map.n_scans)
        known = "n_scans"
    elif radio_map.count is not None:
        samples = tuple(int(v) for v in radio_map.count.max(axis=1, initial=0))
        known = "count"
    else:
        samples, known = None, "none"
    per_ap = tuple(int(v) for v in heard.sum(axis=0))
    return MapReport(
        n_landmarks=radio_map.n_landmarks,
        n_aps=radio_map.n_aps,
        bounds=radio_map.bounds,
        median_spacing_m=radio_map.median_spacing_m(),
        bssids=radio_map.bssids,
        positions=tuple((float(x), float(y)) for x, y in radio_map.positions),
        samples_known=known,
        samples_per_landmark=samples,
        aps_per_landmark=tuple(int(v) for v in heard.sum(axis=1)),
        landmarks_per_ap=per_ap,
        single_landmark_aps=tuple(
            b for b, n in zip(radio_map.bssids, per_ap, strict=True) if n == 1
        ),
        grid=coverage_grid(radio_map),
        drift=None
        if changes is None
        else drift_section(radio_map.bssids, per_ap, changes, change_stats),
    )
