"""Readings with known positions, per access point, from KONSENS' MongoDB.

[IO] thin shell over pymongo through ``haskond.mongo.reading`` (sensdug may not use haskond's
map store). The aggregation runs
in MongoDB: one row per (map, floor, position, AP) with the mean RSS of the readings there.
Like haskond's map pipeline, every ``$group`` key is a string built with ``$concat`` /
``$toString`` (nx-27017 does not evaluate a document ``_id``) and positions are keyed after
``$toDouble`` so ``1`` and ``1.0`` are one place. Schema: the KONSENS document
(``docs/ap-positions.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haskond.mongo import DEFAULT_TIMEOUT_S, reading

DEFAULT_URI = "mongodb://127.0.0.1:27017"
DEFAULT_DB = "rfkon"
DEFAULT_COLLECTION = "RFKON_MB_WiFi"
RSS_MIN_DBM, RSS_MAX_DBM = -120.0, 0.0


class ApStoreError(OSError):
    """MongoDB is unreachable or the query failed (message without the URI's password)."""


@dataclass(frozen=True, slots=True)
class ApObservations:
    """One AP on one (map, floor): ``xy`` ``(k, 2)`` m, the distinct positions where it was
    heard; ``rss_dbm`` ``(k,)`` the mean RSS there; ``readings`` ``(k,)`` how many."""

    bssid: str
    map_id: str
    floor: float
    xy: NDArray[np.float64]
    rss_dbm: NDArray[np.float64]
    readings: NDArray[np.int64]


def _num_key(path: str) -> dict[str, Any]:
    return {"$toString": {"$add": [{"$toDouble": path}, 0.0]}}


def observations_pipeline(
    *, since: float | None = None, floor: int | None = None, map_id: str | None = None
) -> list[dict[str, Any]]:
    """The aggregation pipeline: rows ``x, y, floor, map, mac, rss (mean dBm), n``."""
    match: dict[str, Any] = {
        "pos.x": {"$type": "number"},
        "pos.y": {"$type": "number"},
        "pos.floor": {"$type": "number"},
        "pos.map": {"$type": "string"},
    }
    if since is not None:
        match["t"] = {"$gte": since}
    if floor is not None:
        match["pos.floor"]["$eq"] = floor
    if map_id is not None:
        match["pos.map"]["$eq"] = map_id
    mac = {"$trim": {"input": {"$toLower": "$readings.mac"}}}
    key = {
        "$concat": [
            "$pos.map", "|", _num_key("$pos.floor"), "|", _num_key("$pos.x"), "|",
            _num_key("$pos.y"), "|", mac,
        ]
    }  # fmt: skip
    return [
        {"$match": match},
        {"$unwind": "$readings"},
        {
            "$match": {
                "readings.rss": {"$type": "number", "$gte": RSS_MIN_DBM, "$lte": RSS_MAX_DBM},
                "readings.mac": {"$type": "string"},
            }
        },
        {
            "$group": {
                "_id": key,
                "x": {"$first": "$pos.x"},
                "y": {"$first": "$pos.y"},
                "floor": {"$first": "$pos.floor"},
                "map": {"$first": "$pos.map"},
                "mac": {"$first": mac},
                "rss": {"$avg": "$readings.rss"},
                "n": {"$sum": 1},
            }
        },
    ]


def group_observations(rows: list[dict[str, Any]]) -> list[ApObservations]:
    """Rows of :func:`observations_pipeline` -> one :class:`ApObservations` per (map, floor,
    AP), sorted by map, floor, BSSID; positions sorted by x, then y."""
    by_ap: dict[tuple[str, float, str], list[tuple[float, float, float, int]]] = {}
    for row in rows:
        k = (str(row["map"]), float(row["floor"]), str(row["mac"]))
        by_ap.setdefault(k, []).append(
            (float(row["x"]) + 0.0, float(row["y"]) + 0.0, float(row["rss"]), int(row["n"]))
        )
    out = []
    for (map_id, floor, mac), pts in sorted(by_ap.items()):
        pts.sort()
        a = np.array(pts, dtype=np.float64)
        out.append(ApObservations(mac, map_id, floor, a[:, :2], a[:, 2], a[:, 3].astype(np.int64)))
    return out


def load_observations(
    uri: str = DEFAULT_URI,
    db: str = DEFAULT_DB,
    *,
    since: float | None = None,
    floor: int | None = None,
    map_id: str | None = None,
    collection: str = DEFAULT_COLLECTION,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> list[ApObservations]:
    """Per-AP observations of the stored positioned readings (``t >= since`` when given).

    Raises:
        ApStoreError: MongoDB unreachable, a bad URI, or the query failed.
    """
    pipeline = observations_pipeline(since=since, floor=floor, map_id=map_id)
    with reading(uri, db, collection, timeout_s, ApStoreError) as coll:
        rows = list(coll.aggregate(pipeline, allowDiskUse=True))
    return group_observations(rows)
