"""KONSENS's MongoDB repository: one document per accepted message.

[IO] thin shell over pymongo (blocking: KONSENS calls it from worker threads). The
document schema is fixed (docs/konsens-protocol.md, "Stored document"): ``_id`` is
``<node>/<msg_id>`` (:func:`document_id`), so the built-in unique ``_id`` index makes a
resend from the same node idempotent (duplicate key -> acknowledged ok, stored once) and
no node can shadow another's message. Collections ``RFKON_MB_WiFi`` and ``RFKON_MB_BT``.
Writes are journaled unless the URI says otherwise. Connection failures become
:class:`StoreUnavailable`; a document BSON cannot hold fails alone (``unstorable``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import bson
import pymongo
from bson.errors import InvalidDocument
from pymongo.errors import (
    BulkWriteError,
    ConfigurationError,
    ConnectionFailure,
    OperationFailure,
    PyMongoError,
)
from pymongo.write_concern import WriteConcern

from haskond.errors import ConfigError
from sensdug.protocol import MAX_FUTURE_S, NodeMessage, clock_skew_s, clock_unset

__all__ = [
    "COLLECTIONS",
    "InsertResult",
    "Store",
    "StoreUnavailable",
    "document_id",
    "pending_bytes",
    "to_document",
]

log = logging.getLogger(__name__)

COLLECTIONS = {"wifi": "RFKON_MB_WiFi", "bt": "RFKON_MB_BT"}
DUPLICATE_KEY = 11000
SCHEMA_VERSION = 1
ID_SEPARATOR = "/"  # not allowed in a node id, so "<node>/<msg_id>" is unambiguous
# Upper bound of the Python memory of one pending document, measured with a deep
# sys.getsizeof (tests/test_konsens.py checks it): a fixed part, a part per reading, and
# the line's bytes for the strings' contents. A 1000-reading line: about 390 KB.
PENDING_BASE_BYTES = 2048
PENDING_READING_BYTES = 320
# Encoding errors of one document: its own fault, not the server's.
_ENCODE_ERRORS = (InvalidDocument, UnicodeError, OverflowError, TypeError, ValueError)


class StoreUnavailable(Exception):  # noqa: N818 (a state, not a bug)
    """MongoDB could not be reached or did not acknowledge; resend later."""


def document_id(node: str, msg_id: str) -> str:
    """The stored ``_id`` of message ``msg_id`` from ``node``: ``<node>/<msg_id>``."""
    return f"{node}{ID_SEPARATOR}{msg_id}"


def pending_bytes(m: NodeMessage, line_bytes: int) -> int:
    """An upper bound (bytes) of the Python memory of ``m``'s document while it waits
    for MongoDB; ``line_bytes`` is the length of the line it came in."""
    return PENDING_BASE_BYTES + PENDING_READING_BYTES * len(m.readings) + line_bytes


def to_document(
    m: NodeMessage, received_t: float, *, max_future_s: float = MAX_FUTURE_S
) -> dict[str, Any]:
    """The stored document of ``m``; ``received_t`` is KONSENS's Unix time at receipt.
    ``clock_skew_s`` (s, ``t - received_t``) is added when ``t`` is more than
    ``max_future_s`` ahead of ``received_t``; ``clock_unset`` (True) when ``t`` is before
    2000-01-01 (the node's clock was never set). The token is never stored."""
    doc: dict[str, Any] = {
        "_id": document_id(m.node, m.msg_id),
        "msg_id": m.msg_id,
        "v": SCHEMA_VERSION,
        "node": m.node,
        "tech": m.tech,
        "t": m.t,
        "received_t": received_t,
    }
    skew = clock_skew_s(m.t, received_t, max_future_s)
    if skew is not None:
        doc["clock_skew_s"] = skew
    if clock_unset(m.t):
        doc["clock_unset"] = True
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
    (both acknowledged ok), ``failed`` indexes into the batch that MongoDB refused (resend
    later), ``unstorable`` indexes of documents BSON cannot encode (a resend cannot help)."""

    inserted: int
    duplicates: int
    failed: tuple[int, ...] = ()
    unstorable: tuple[int, ...] = ()


class Store:
    """Writes message documents to database ``db`` at ``uri``.

    ``timeout_s`` bounds server selection, connecting and each socket operation, so a
    dead server turns into :class:`StoreUnavailable` within about that time. Writes are
    journaled (``j: true``: acknowledged only once in mongod's on-disk journal) unless
    the URI sets ``journal`` itself; ``w`` comes from the URI (``w=majority`` for a
    replica set). A malformed URI raises :class:`~haskond.errors.ConfigError`.
    Thread-safe (one MongoClient).
    """

    def __init__(self, uri: str, db: str, *, timeout_s: float = 5.0) -> None:
        ms = max(1, int(timeout_s * 1000))
        self.uri = uri
        self.db_name = db
        try:
            self._client: pymongo.MongoClient[dict[str, Any]] = pymongo.MongoClient(
                uri,
                serverSelectionTimeoutMS=ms,
                connectTimeoutMS=ms,
                socketTimeoutMS=ms,
                retryWrites=True,
                appname="konsens",
            )
        except (ConfigurationError, ValueError) as err:  # InvalidURI is a ConfigurationError
            raise ConfigError(f"konsens.mongo: {err}") from None
        concern = self._client.write_concern.document
        if "j" not in concern and concern.get("w") != 0:
            concern = {**concern, "j": True}
        self.write_concern = WriteConcern(**concern)
        self._db = self._client.get_database(db, write_concern=self.write_concern)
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
        logged and returned in ``failed`` (their senders get ``db_unavailable``). A
        document BSON cannot encode is returned in ``unstorable`` and the others are
        written all the same. Raises StoreUnavailable when the server is unreachable or
        the write concern failed (nothing of the batch may be acknowledged then; resends
        are idempotent).
        """
        if not docs:
            return InsertResult(0, 0)
        col = self._db[COLLECTIONS[tech]]
        try:
            result = col.insert_many(list(docs), ordered=False)
        except _ENCODE_ERRORS as err:  # pymongo encodes the whole batch before sending
            return self._insert_storable(tech, docs, err)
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

    def _insert_storable(
        self, tech: str, docs: Sequence[dict[str, Any]], err: Exception
    ) -> InsertResult:
        """Write the documents of ``docs`` that BSON can encode; report the others."""
        good: list[int] = []
        bad: list[int] = []
        for i, doc in enumerate(docs):
            try:
                bson.encode(doc)
            except _ENCODE_ERRORS as why:
                log.error("document %r cannot be stored (%s)", doc.get("_id"), why)
                bad.append(i)
            else:
                good.append(i)
        if not bad:  # not one document's fault: report the batch as refused
            log.error("MongoDB client refused a batch of %d documents: %s", len(docs), err)
            return InsertResult(0, 0, tuple(range(len(docs))))
        res = self.insert(tech, [docs[i] for i in good])
        return InsertResult(
            res.inserted,
            res.duplicates,
            tuple(good[i] for i in res.failed),
            tuple(sorted(bad + [good[i] for i in res.unstorable])),
        )

    def close(self) -> None:
        """Close the client's connections."""
        self._client.close()
