"""Drift alarms from fixed nodes: APs that appeared, vanished or changed level, and when.

[P] pure: stored KONSENS documents in, a list of :class:`ApChange` out; the I/O shell is
``konsens aps changes`` (``sensdug.apcli``). What the alarms mean: ``docs/map-maintenance.md``.

A SensDug node stands at a known position and scans all day: a reference receiver. Only
scans with an exact position count (``pos`` without ``cov``; a robot's estimate is not a
reference), grouped by node and position (a node moved is a new reference). Each node's
scans are cut into windows of ``window_s`` (a day by default) from its first scan; a window
with fewer than ``min_scans`` scans says nothing. Per AP and window: the detection rate
(scans that heard it / scans) and the median RSS of the detections. Between one usable
window and the next, an AP

* **appeared**: rate below ``rate_low`` before, at least ``rate_high`` after;
* **vanished**: rate at least ``rate_high`` before, below ``rate_low`` after;
* **shifted**: rate at least ``rate_high`` in both, and the median moved by ``shift_db`` or
  more (a fixed node's level is steady within a few dB; a replaced or moved AP is not).

``t_s`` of a change is the first scan of the window where it shows.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

DAY_S = 86400.0


@dataclass(frozen=True, slots=True)
class ChangeOptions:
    """Thresholds of :func:`detect_changes` (rates 0..1, dB, seconds, scans)."""

    window_s: float = DAY_S
    min_scans: int = 6
    rate_low: float = 0.1
    rate_high: float = 0.5
    shift_db: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"window_s must be > 0, got {self.window_s}")
        if not 0 <= self.rate_low < self.rate_high <= 1:
            raise ValueError("rates must satisfy 0 <= rate_low < rate_high <= 1")
        if self.min_scans < 1 or not self.shift_db > 0:
            raise ValueError("min_scans must be >= 1 and shift_db > 0")


@dataclass(frozen=True, slots=True)
class ApChange:
    """One change of one AP at one node: ``change`` is ``appeared``, ``vanished`` or
    ``shifted``; RSS medians in dBm (None where not heard), rates 0..1, ``t_s`` Unix s."""

    t_s: float
    node: str
    x_m: float
    y_m: float
    floor: int
    map_id: str
    mac: str
    change: str
    before_dbm: float | None
    after_dbm: float | None
    rate_before: float
    rate_after: float

    @property
    def shift_db(self) -> float | None:
        """``after - before`` (dB) when both were heard."""
        if self.before_dbm is None or self.after_dbm is None:
            return None
        return self.after_dbm - self.before_dbm

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of ``konsens aps changes --json``."""
        return {
            "t": self.t_s,
            "node": self.node,
            "pos": {"x": self.x_m, "y": self.y_m, "floor": self.floor, "map": self.map_id},
            "mac": self.mac,
            "change": self.change,
            "before_dbm": self.before_dbm,
            "after_dbm": self.after_dbm,
            "shift_db": self.shift_db,
            "rate_before": self.rate_before,
            "rate_after": self.rate_after,
        }


@dataclass(frozen=True, slots=True)
class _Window:
    t0_s: float
    scans: int
    rate: dict[str, float]
    median: dict[str, float]


def _reference_scans(
    docs: Iterable[Mapping[str, Any]],
) -> tuple[dict[tuple[str, float, float, int, str], list[tuple[float, dict[str, float]]]], int]:
    """Exact-position scans by (node, x, y, floor, map), and how many documents were skipped
    (no usable pos, an estimated pos, or a malformed field)."""
    refs: dict[tuple[str, float, float, int, str], list[tuple[float, dict[str, float]]]] = {}
    skipped = 0
    for d in docs:
        pos = d.get("pos")
        node, t = d.get("node"), d.get("t")
        readings = d.get("readings")
        if (
            not isinstance(pos, Mapping)
            or pos.get("cov") is not None
            or not isinstance(node, str)
            or isinstance(t, bool)
            or not isinstance(t, int | float)
            or not isinstance(readings, list)
        ):
            skipped += 1
            continue
        x, y, floor, map_id = pos.get("x"), pos.get("y"), pos.get("floor"), pos.get("map")
        if not (
            all(isinstance(v, int | float) and not isinstance(v, bool) for v in (x, y))
            and isinstance(floor, int)
            and not isinstance(floor, bool)
            and isinstance(map_id, str)
        ):
            skipped += 1
            continue
        rss: dict[str, float] = {}
        for r in readings:
            if not isinstance(r, Mapping):
                continue
            mac, value = r.get("mac"), r.get("rss")
            if isinstance(mac, str) and isinstance(value, int | float) and -120 <= value <= 0:
                key = mac.strip().lower()
                rss[key] = max(float(value), rss.get(key, -math.inf))
        refs.setdefault((node, float(x), float(y), floor, map_id), []).append((float(t), rss))
    return refs, skipped


def _windows(scans: list[tuple[float, dict[str, float]]], o: ChangeOptions) -> list[_Window]:
    scans = sorted(scans, key=lambda s: s[0])
    start = scans[0][0]
    groups: dict[int, list[tuple[float, dict[str, float]]]] = {}
    for t, rss in scans:
        groups.setdefault(int((t - start) // o.window_s), []).append((t, rss))
    out = []
    for k in sorted(groups):
        g = groups[k]
        if len(g) < o.min_scans:
            continue
        values: dict[str, list[float]] = {}
        for _, rss in g:
            for mac, v in rss.items():
                values.setdefault(mac, []).append(v)
        out.append(
            _Window(
                t0_s=g[0][0],
                scans=len(g),
                rate={m: len(v) / len(g) for m, v in values.items()},
                median={m: float(np.median(v)) for m, v in values.items()},
            )
        )
    return out


def detect_changes(
    docs: Iterable[Mapping[str, Any]],
    options: ChangeOptions | None = None,
    since: float | None = None,
) -> tuple[list[ApChange], int]:
    """The changes the fixed nodes saw (sorted by time, node, AP), only those at
    ``t_s >= since`` when given (earlier scans still serve as the reference), and the
    number of documents skipped (robots' estimates, no or malformed ``pos``)."""
    o = options if options is not None else ChangeOptions()
    refs, skipped = _reference_scans(docs)
    changes: list[ApChange] = []
    for (node, x, y, floor, map_id), scans in refs.items():
        wins = _windows(scans, o)
        for before, after in itertools.pairwise(wins):
            if since is not None and after.t0_s < since:
                continue
            for mac in sorted(set(before.rate) | set(after.rate)):
                r0, r1 = before.rate.get(mac, 0.0), after.rate.get(mac, 0.0)
                m0, m1 = before.median.get(mac), after.median.get(mac)
                kind = None
                if r0 < o.rate_low and r1 >= o.rate_high:
                    kind = "appeared"
                elif r0 >= o.rate_high and r1 < o.rate_low:
                    kind = "vanished"
                elif (
                    r0 >= o.rate_high
                    and r1 >= o.rate_high
                    and m0 is not None
                    and m1 is not None
                    and abs(m1 - m0) >= o.shift_db
                ):
                    kind = "shifted"
                if kind is not None:
                    changes.append(
                        ApChange(after.t0_s, node, x, y, floor, map_id, mac, kind, m0, m1, r0, r1)
                    )
    changes.sort(key=lambda c: (c.t_s, c.node, c.mac))
    return changes, skipped
