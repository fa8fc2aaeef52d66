"""Radio maps from KONSENS' stored messages: the aggregation pipeline and its result.

[P] pure: builds the MongoDB aggregation pipeline (plain dicts) and turns its output rows into
a :class:`~haskond.radiomap.RadioMap`; :mod:`haskond.mapstore` runs the pipeline. Document
schema and the rules: ``docs/map-building.md``.

One stored document is one scan at one place; a map id is a site (a building), whose
floors all go into one map unless a floor is asked for. Documents that carry a well-formed ``pos``
(numeric ``x``, ``y``, ``floor``, a string ``map``) are grouped into landmarks, one per
distinct position; per landmark and AP the pipeline computes the mean, the population
standard deviation (ddof 0, as :meth:`RadioMap.from_samples`) and the number of scans that
detected the AP, and per landmark the number of scans (``n_scans``).

Portability (real MongoDB and the nx-27017 test server compute alike; checked against
nx-27017 0.8.1):

* every ``$group`` key is a *string* built with ``$concat`` / ``$toString``, never a document
  (nx-27017 returns a document ``_id`` expression unevaluated); numeric position values are
  carried with ``$first``;
* positions are keyed after ``$toDouble`` and ``+ 0.0``, so ``1`` and ``1.0`` (and ``-0.0``
  and ``0.0``) are one landmark on both servers although they format doubles differently;
* no accumulator ever sees a ``null`` next to numbers (nx-27017 counts a ``null`` as 0 in
  ``$avg``; MongoDB skips it): malformed readings are diverted to the empty BSSID ``""``,
  whose rows carry only scan counts;
* ``n_scans`` comes from the same pass: ``$unwind`` with ``includeArrayIndex`` and
  ``preserveNullAndEmptyArrays`` yields exactly one row per scan with index 0 or null (the
  first reading, or the scan's only row when it heard nothing), flagged ``scan: 1``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from haskond.errors import RadioMapError
from haskond.radiomap import RSS_MAX_DBM, RSS_MIN_DBM, RadioMap, normalize_bssid

DEFAULT_DB = "rfkon"
DEFAULT_COLLECTION = "RFKON_MB_WiFi"
NO_AP = ""  # the BSSID of the rows that only count scans (empty scan or malformed reading)


@dataclass(frozen=True, slots=True)
class MapQuery:
    """Which stored messages a map is built from.

    ``floor`` / ``map_id``: only messages whose ``pos.floor`` / ``pos.map`` equal these;
    ``since``: only messages with node timestamp ``t >= since`` (Unix seconds);
    ``min_samples``: landmarks with fewer than this many scans are dropped (>= 1).
    """

    floor: int | None = None
    map_id: str | None = None
    since: float | None = None
    min_samples: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.min_samples, bool) or not isinstance(self.min_samples, int):
            raise RadioMapError(f"min_samples must be an integer, got {self.min_samples!r}")
        if self.min_samples < 1:
            raise RadioMapError(f"min_samples must be >= 1, got {self.min_samples}")
        if self.since is not None and not math.isfinite(self.since):
            raise RadioMapError(f"since must be a finite Unix time, got {self.since}")


@dataclass(frozen=True, slots=True)
class BuildStats:
    """What a map build used and left out (counts)."""

    scans: int  # positioned, well-formed messages on the chosen floor and map
    landmarks: int  # landmarks in the map
    landmarks_dropped: int  # landmarks with fewer than min_samples scans
    scans_dropped: int  # the scans of the dropped landmarks
    aps: int  # APs (columns) in the map
    readings: int  # readings behind the map's means
    readings_malformed: int  # readings without a string MAC or a numeric RSS in -120..0 dBm
    readings_repeated: int  # further readings of an AP already read in the same scan (dropped)
    messages_malformed_pos: int = 0  # messages with a pos that is not well formed (skipped)
    messages_without_pos: int = 0  # messages with no pos at all (not map data)
    messages_estimated_pos: int = 0  # robots' scans (pos.cov): for map update, not a build


@dataclass(frozen=True, slots=True)
class MapBuild:
    """A built map with its statistics."""

    radio_map: RadioMap
    stats: BuildStats


def positioned_filter(query: MapQuery, *, well_formed: bool = True) -> dict[str, Any]:
    """The ``$match`` filter of the messages a map is built from.

    With ``well_formed`` False, only the presence of ``pos`` and the query's conditions:
    the difference of the two counts is the number of messages with a malformed ``pos``.
    """
    # a position with a covariance is a robot's estimate, not a survey: ``haskond map
    # update`` weighs those scans; a build from them would make a landmark of every pose
    f: dict[str, Any] = {"pos": {"$exists": True}, "pos.cov": {"$exists": False}}
    if well_formed:
        for key in ("pos.x", "pos.y", "pos.floor"):
            f[key] = {"$type": "number"}
        f["pos.map"] = {"$type": "string"}
    if query.floor is not None:
        f["pos.floor"] = {**f.get("pos.floor", {}), "$eq": query.floor}
    if query.map_id is not None:
        f["pos.map"] = {**f.get("pos.map", {}), "$eq": query.map_id}
    if query.since is not None:
        f["t"] = {"$gte": query.since}
    return f


def _num_key(path: str) -> dict[str, Any]:
    # $toDouble, then + 0.0: ints and doubles of one value, and -0.0, format alike per server
    return {"$toString": {"$add": [{"$toDouble": path}, 0.0]}}


def build_pipeline(query: MapQuery) -> list[dict[str, Any]]:
    """The aggregation pipeline: one output row per (landmark, AP) plus scan-count rows.

    Output row fields: ``x``, ``y`` (m), ``floor``, ``map``, ``mac`` (normalised; ``""`` for
    rows that only count scans), ``mean`` (dBm), ``std`` (dB, ddof 0), ``count`` (scans that
    detected the AP), ``scans`` (scans whose flag row fell in this group), ``bad``
    (malformed readings), ``reads`` (readings including repeats within a scan).
    """
    landmark = {
        "$concat": [
            "$pos.map",
            "|",
            _num_key("$pos.floor"),
            "|",
            _num_key("$pos.x"),
            "|",
            _num_key("$pos.y"),
        ]
    }
    rss = "$readings.rss"
    valid = {
        "$and": [
            {"$isNumber": rss},
            {"$gte": [rss, RSS_MIN_DBM]},
            {"$lte": [rss, RSS_MAX_DBM]},
            {"$eq": [{"$type": "$readings.mac"}, "string"]},
        ]
    }
    carry = {k: f"${k}" for k in ("lm", "x", "y", "floor", "map")}
    return [
        {"$match": positioned_filter(query)},
        # the landmark key once per scan, not once per reading
        {
            "$project": {
                "lm": landmark,
                "x": "$pos.x",
                "y": "$pos.y",
                "floor": "$pos.floor",
                "map": "$pos.map",
                "readings": "$readings",
            }
        },
        {
            "$unwind": {
                "path": "$readings",
                "includeArrayIndex": "ri",
                "preserveNullAndEmptyArrays": True,
            }
        },
        {
            "$project": {
                **carry,
                "mac": {
                    "$cond": [valid, {"$trim": {"input": {"$toLower": "$readings.mac"}}}, NO_AP]
                },
                "rss": {"$cond": [valid, rss, 0.0]},
                "scan": {"$cond": [{"$lte": [{"$ifNull": ["$ri", 0]}, 0]}, 1, 0]},
                "bad": {"$cond": [{"$or": [valid, {"$eq": [{"$ifNull": ["$ri", -1]}, -1]}]}, 0, 1]},
            }
        },
        # one row per scan and AP: an AP read twice in one scan counts once (its strongest)
        {
            "$group": {
                "_id": {"$concat": [{"$toString": "$_id"}, "|", "$mac"]},
                "lm": {"$first": "$lm"},
                "x": {"$first": "$x"},
                "y": {"$first": "$y"},
                "floor": {"$first": "$floor"},
                "map": {"$first": "$map"},
                "mac": {"$first": "$mac"},
                "rss": {"$max": "$rss"},
                "scan": {"$max": "$scan"},
                "bad": {"$sum": "$bad"},
                "reads": {"$sum": 1},
            }
        },
        {
            "$group": {
                "_id": {"$concat": ["$lm", "|", "$mac"]},
                "x": {"$first": "$x"},
                "y": {"$first": "$y"},
                "floor": {"$first": "$floor"},
                "map": {"$first": "$map"},
                "mac": {"$first": "$mac"},
                "mean": {"$avg": "$rss"},
                "std": {"$stdDevPop": "$rss"},
                "count": {"$sum": 1},
                "scans": {"$sum": "$scan"},
                "bad": {"$sum": "$bad"},
                "reads": {"$sum": "$reads"},
            }
        },
    ]


def _num(row: Mapping[str, Any], key: str) -> float:
    value = row.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RadioMapError(f"aggregation row {row.get('_id')!r}: {key} is not a number: {value!r}")
    return float(value)


def rows_to_map(rows: Iterable[Mapping[str, Any]], query: MapQuery, **map_kwargs: Any) -> MapBuild:
    """Turn the pipeline's output rows into a radio map (landmarks sorted by floor, then
    x, then y; BSSIDs sorted). Messages on several floors of one map (no ``floor`` in the
    query) give one map with a ``floor`` per landmark; on one floor, a map without floors.

    Raises:
        RadioMapError: no positioned message; messages on more than one map when the query
        names none; a floor that is not a whole number; no landmark with ``min_samples``
        scans; a malformed row.
    """
    scans: dict[tuple[str, float, float, float], int] = {}
    cells: dict[tuple[tuple[str, float, float, float], str], tuple[float, float, int]] = {}
    bad = reads = 0
    for row in rows:
        where = (
            str(row.get("map")),
            _num(row, "floor"),
            _num(row, "x") + 0.0,
            _num(row, "y") + 0.0,
        )
        scans[where] = scans.get(where, 0) + int(_num(row, "scans"))
        bad += int(_num(row, "bad"))
        mac = row.get("mac")
        if mac == NO_AP:
            continue
        if not isinstance(mac, str):
            raise RadioMapError(f"aggregation row {row.get('_id')!r}: mac is not a string")
        count = int(_num(row, "count"))
        mean = _num(row, "mean")
        # a single sample has no spread: std 0 (ddof 0); guards a server's null/rounding
        std = 0.0 if count == 1 else max(_num(row, "std"), 0.0)
        key = (where, normalize_bssid(mac))
        if key in cells:  # only if two spellings of one MAC survived the pipeline's trim
            raise RadioMapError(f"BSSID {key[1]} appears twice at one landmark")
        cells[key] = (mean, std, count)
        reads += int(_num(row, "reads"))
    if not scans:
        raise RadioMapError("no positioned message matches (messages without 'pos' are ignored)")
    sites = sorted({w[0] for w in scans})
    if len(sites) > 1:
        listed = ", ".join(
            f"map {m!r} ({sum(n for w, n in scans.items() if w[0] == m)} scans)" for m in sites
        )
        raise RadioMapError(
            f"the positioned messages lie on {len(sites)} maps: {listed}; choose one (--map)"
        )
    floor_values = sorted({w[1] for w in scans})
    odd = [f for f in floor_values if f != round(f)]
    if odd:
        raise RadioMapError(f"floor {odd[0]:g} is not a whole number")
    several = len(floor_values) > 1  # a building: one map with a floor per landmark
    kept = sorted(
        (w for w, n in scans.items() if n >= query.min_samples), key=lambda w: (w[1], w[2], w[3])
    )
    dropped = [w for w in scans if scans[w] < query.min_samples]
    if not kept:
        raise RadioMapError(
            f"no landmark has at least {query.min_samples} scans "
            f"(most: {max(scans.values())}); lower --min-samples"
        )
    row_of = {w: i for i, w in enumerate(kept)}
    bssids = sorted({mac for (w, mac) in cells if w in row_of})
    if not bssids:
        raise RadioMapError("no AP was detected at any landmark")
    col_of = {b: j for j, b in enumerate(bssids)}
    shape = (len(kept), len(bssids))
    mean_a = np.full(shape, np.nan)
    std_a = np.full(shape, np.nan)
    count_a = np.zeros(shape, dtype=np.int64)
    used_reads = 0
    for (w, mac), (mean, std, count) in cells.items():
        i = row_of.get(w)
        if i is None:
            continue
        j = col_of[mac]
        mean_a[i, j], std_a[i, j], count_a[i, j] = mean, std, count
        used_reads += count
    positions = np.array([(w[2], w[3]) for w in kept], dtype=np.float64)
    n_scans = np.array([scans[w] for w in kept], dtype=np.int64)
    floors = np.array([int(w[1]) for w in kept], dtype=np.int64) if several else None
    radio_map = RadioMap(
        positions,
        bssids,
        mean_a,
        std=std_a,
        count=count_a,
        n_scans=n_scans,
        floors=floors,
        **map_kwargs,
    )
    total_count = sum(c for (_, _, c) in cells.values())
    stats = BuildStats(
        scans=sum(scans.values()),
        landmarks=len(kept),
        landmarks_dropped=len(dropped),
        scans_dropped=sum(scans[w] for w in dropped),
        aps=len(bssids),
        readings=used_reads,
        readings_malformed=bad,
        readings_repeated=reads - total_count,
    )
    return MapBuild(radio_map, stats)
