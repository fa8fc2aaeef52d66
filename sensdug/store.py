"""KONSENS's MongoDB repository: one document per accepted message.

[IO] thin shell over pymongo (blocking: KONSENS calls it from worker threads). The
document schema is fixed (docs/konsens-protocol.md, "Stored document"): ``_id`` is the
message's ``msg_id``, so the built-in unique ``_id`` index makes a resend idempotent
(duplicate key -> acknowledged ok, stored once). Collections ``RFKON_MB_WiFi`` and
``RFKON_MB_BT``. Connection failures become :class:`StoreUnavailable`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import pymongo
from pymongo.errors import BulkWriteError, ConnectionFailure, OperationFailure, PyMongoError

from sensdug.protocol import NodeMessage

__all__ = ["COLLECTIONS", "InsertResult", "Store", "StoreUnavailable", "to_document"]

log = logging.getLogger(__name__)

COLLECTIONS = {"wifi": "RFKON_MB_WiFi", "bt": "RFKON_MB_BT"}
DUPLICATE_KEY = 11000
SCHEMA_VERSION = 1


class StoreUnavailable(Exception):  # noqa: N818 (a state, not a bug)
    """MongoDB could not be reached or did not acknowledge; resend later."""


def to_document(m: NodeMessage, received_t: float) -> dict[str, Any]:
    """The stored document of ``m``; ``received_t`` is KONSENS's Unix time at receipt.
    The token is never stored."""
    doc: dict[str, Any] = {
        "_id": m.msg_id,
        "v": SCHEMA_VERSION,
        "node": m.node,
        "tech": m.tech,
        "t": m.t,
        "received_t": received_t,
    }
    if m.pos is not None:
        p = m.pos
        doc["pos"] = {"x": p.x, "y": p.y, "floor": p.floor, "map": p.map}
        if p.cov is not None:  # an estimated position (a robot's pose): as given
            doc["pos"]["cov"] = list(p.cov)
    doc["n_readings"] = len(m.readings)
    if m.tech == "bt":
        doc["readings"] = [{"mac": r.mac, "rss": r.rss} for r in m.readings]
    else:
        doc["readings"] = [
            {"mac": r.mac, "rss": r.rss, "freq": r.freq, "ssid": r.ssid} for r in m.readings
        ]
    return doc


@dataclass(frozen=True, slots=True)
class InsertResult:
    """Outcome of one batch: ``inserted`` new documents, ``duplicates`` already stored
    (both acknowledged ok), ``failed`` indexes into the batch that were not written."""

    inserted: int
    duplicates: int
    failed: tuple[int, ...] = ()


class Store:
    """Writes message documents to database ``db`` at ``uri``.

    ``timeout_s`` bounds server selection, connecting and each socket operation, so a
    dead server turns into :class:`StoreUnavailable` within about that time. Write
    concern comes from the URI (``?w=majority&journal=true`` for a replica set);
    pymongo's default is an acknowledged write. Thread-safe (one MongoClient).
    """

    def __init__(self, uri: str, db: str, *, timeout_s: float = 5.0) -> None:
        ms = max(1, int(timeout_s * 1000))
        self.uri = uri
        self.db_name = db
        self._client: pymongo.MongoClient[dict[str, Any]] = pymongo.MongoClient(
            uri,
            serverSelectionTimeoutMS=ms,
            connectTimeoutMS=ms,
            socketTimeoutMS=ms,
            retryWrites=True,
            appname="konsens",
        )
        self._db = self._client[db]
        self.indexes_ready = False

    def ensure_indexes(self) -> None:
        """Create the secondary indexes (idempotent); raises StoreUnavailable."""
        try:
            for name in COLLECTIONS.values():
                col = self._db[name]
                col.create_index([("node", 1), ("t", 1)], name="node_t")
                col.create_index([("t", 1)], name="t")
                col.create_index(
                    [("pos.map", 1), ("pos.floor", 1), ("pos.x", 1), ("pos.y", 1)],
                    name="pos",
                    partialFilterExpression={"pos": {"$exists": True}},
                )
        except PyMongoError as err:
            raise StoreUnavailable(f"cannot create indexes on {self.db_name}: {err}") from err
        self.indexes_ready = True

    def ping(self) -> bool:
        """True when the server answers ``ping``."""
        try:
            self._client.admin.command("ping")
        except PyMongoError:
            return False
        return True

    def insert(self, tech: str, docs: Sequence[dict[str, Any]]) -> InsertResult:
        """``insert_many(ordered=False)`` into the collection of ``tech``.

        A duplicate ``_id`` counts as stored. Other per-document write errors are
        logged and returned in ``failed`` (their senders get ``db_unavailable``). Raises
        StoreUnavailable when the server is unreachable or the write concern failed
        (nothing of the batch may be acknowledged then; resends are idempotent).
        """
        if not docs:
            return InsertResult(0, 0)
        col = self._db[COLLECTIONS[tech]]
        try:
            result = col.insert_many(list(docs), ordered=False)
        except BulkWriteError as err:
            details = err.details
            if details.get("writeConcernErrors"):
                raise StoreUnavailable(
                    f"write concern failed: {details['writeConcernErrors'][0].get('errmsg')}"
                ) from err
            dups = 0
            failed: list[int] = []
            for we in details.get("writeErrors", []):
                if we.get("code") == DUPLICATE_KEY:
                    dups += 1
                else:
                    failed.append(int(we.get("index", -1)))
                    log.error("MongoDB refused document %s: %s", we.get("index"), we.get("errmsg"))
            inserted = int(details.get("nInserted", len(docs) - dups - len(failed)))
            return InsertResult(inserted, dups, tuple(failed))
        except (ConnectionFailure, OperationFailure, PyMongoError) as err:
            raise StoreUnavailable(f"insert into {col.name} failed: {err}") from err
        if not result.acknowledged:
            raise StoreUnavailable("unacknowledged write concern (w=0) cannot be used")
        return InsertResult(len(result.inserted_ids), 0)

    def close(self) -> None:
        """Close the client's connections."""
        self._client.close()
