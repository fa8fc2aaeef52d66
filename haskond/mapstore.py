"""Radio maps from KONSENS' MongoDB: runs :mod:`haskond.mapbuild`'s pipeline.

[IO] thin shell; haskond's only pymongo import. The aggregation runs in MongoDB (or the
nx-27017 test server); this module only connects, counts the skipped messages and hands the
rows to :func:`haskond.mapbuild.rows_to_map`. Rules and errors: ``docs/map-building.md``.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

from haskond.configspec import redact_uri
from haskond.errors import MapStoreError
from haskond.mapbuild import (
    DEFAULT_COLLECTION,
    DEFAULT_DB,
    MapBuild,
    MapQuery,
    build_pipeline,
    positioned_filter,
    rows_to_map,
)
from haskond.mongo import DEFAULT_TIMEOUT_S, reading
from haskond.radiomap import RadioMap

log = logging.getLogger(__name__)


def build_radio_map(
    uri: str,
    db: str = DEFAULT_DB,
    *,
    floor: int | None = None,
    map_id: str | None = None,
    since: float | None = None,
    min_samples: int = 1,
    collection: str = DEFAULT_COLLECTION,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    **map_kwargs: Any,
) -> MapBuild:
    """Aggregate the stored positioned messages into a radio map, with build statistics.

    Filters and the min-samples rule: :class:`haskond.mapbuild.MapQuery`; ``map_kwargs`` go
    to :class:`RadioMap` (``bounds``, ``margin_m``). ``timeout_s`` bounds server selection
    and connecting unless the URI sets ``serverSelectionTimeoutMS`` / ``connectTimeoutMS``.

    Raises:
        MapStoreError: MongoDB unreachable, or the query failed (the message names the
            server without its password).
        RadioMapError: no positioned message matches, several maps without ``map_id``,
            no landmark with ``min_samples`` scans. Several floors of one map without
            ``floor`` give one map with floors.
    """
    query = MapQuery(floor=floor, map_id=map_id, since=since, min_samples=min_samples)
    where = f"{redact_uri(uri)} {db}.{collection}"
    with reading(uri, db, collection, timeout_s, MapStoreError) as coll:
        rows = list(coll.aggregate(build_pipeline(query), allowDiskUse=True))
        loose = coll.count_documents(positioned_filter(query, well_formed=False))
        strict = coll.count_documents(positioned_filter(query))
        without_pos = coll.count_documents({"pos": {"$exists": False}})
        estimated = coll.count_documents({"pos.cov": {"$exists": True}})
    built = rows_to_map(rows, query, **map_kwargs)
    stats = dataclasses.replace(
        built.stats,
        messages_malformed_pos=loose - strict,
        messages_without_pos=without_pos,
        messages_estimated_pos=estimated,
    )
    if stats.messages_malformed_pos:
        log.warning(
            "%s: %d messages with a malformed pos skipped", where, stats.messages_malformed_pos
        )
    if stats.readings_malformed:
        log.warning("%s: %d malformed readings skipped", where, stats.readings_malformed)
    return MapBuild(built.radio_map, stats)


def load_radio_map(
    uri: str,
    db: str = DEFAULT_DB,
    *,
    floor: int | None = None,
    map_id: str | None = None,
    since: float | None = None,
    min_samples: int = 1,
    collection: str = DEFAULT_COLLECTION,
) -> RadioMap:
    """The radio map of :func:`build_radio_map` (same arguments and errors) without stats."""
    return build_radio_map(
        uri,
        db,
        floor=floor,
        map_id=map_id,
        since=since,
        min_samples=min_samples,
        collection=collection,
    ).radio_map


def read_scan_documents(
    uri: str,
    db: str = DEFAULT_DB,
    *,
    since: float | None = None,
    collection: str = DEFAULT_COLLECTION,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> list[dict[str, Any]]:
    """The stored positioned messages (``pos`` present, node time ``t >= since``) as
    documents, for :func:`haskond.mapupdate.read_messages`; the ``_id`` is not read (its
    form is KONSENS' business). Raises :class:`MapStoreError` as :func:`build_radio_map`."""
    query: dict[str, Any] = {"pos": {"$exists": True}}
    if since is not None:
        query["t"] = {"$gte": since}
    fields = {"_id": 0, "node": 1, "t": 1, "pos": 1, "readings": 1}
    with reading(uri, db, collection, timeout_s, MapStoreError) as coll:
        return list(coll.find(query, fields))
