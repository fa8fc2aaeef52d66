"""Reading KONSENS' MongoDB: one client per query, errors that name the server.

[IO] thin shell over pymongo, shared by haskond's map store (``haskond.mapstore``) and
sensdug's AP-position reader (``sensdug.apstore``): open a client with bounded timeouts,
hand out the collection, close the client, and turn a bad URI, an unreachable server or a
failed query into the caller's error type with the URI's password removed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import pymongo
import pymongo.errors

from haskond.configspec import mongo_timeout_options, redact_uri

DEFAULT_TIMEOUT_S = 5.0  # server selection: long enough for a slow start, short for a typo


@contextlib.contextmanager
def reading(
    uri: str, db: str, collection: str, timeout_s: float, error: type[Exception]
) -> Iterator[Any]:
    """The collection ``db.collection`` at ``uri`` to query inside the ``with`` block.

    ``timeout_s`` bounds server selection and connecting unless the URI sets
    ``serverSelectionTimeoutMS`` / ``connectTimeoutMS``. Raises ``error`` for a bad URI,
    an unreachable server and a failed query, naming the server without its password.
    """
    where = f"{redact_uri(uri)} {db}.{collection}"
    options = mongo_timeout_options(uri, timeout_s)
    try:
        client: pymongo.MongoClient[dict[str, Any]] = pymongo.MongoClient(uri, **options)
    except (pymongo.errors.ConfigurationError, pymongo.errors.InvalidURI, ValueError) as err:
        raise error(f"bad MongoDB URI {redact_uri(uri)}: {err}") from err
    try:
        yield client[db][collection]
    except pymongo.errors.ServerSelectionTimeoutError as err:
        # pymongo appends its whole topology description: keep the first part
        reason = str(err).split(", Topology Description")[0]
        raise error(f"cannot reach MongoDB at {where}: {reason}") from err
    except pymongo.errors.PyMongoError as err:
        raise error(f"MongoDB query failed on {where}: {err}") from err
    finally:
        client.close()
