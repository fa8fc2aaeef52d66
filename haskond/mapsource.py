"""Where the daemon's radio map comes from: ``map.file`` or KONSENS' MongoDB, loaded off
the core loop.

[IO] :func:`load_map` reads the configured source; :class:`MapLoader` runs one load at a
time in a short-lived thread (a MongoDB that is down takes its server-selection timeout to
fail, and the loop must keep localising meanwhile); ``docs/daemon.md``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

from haskond.config import Config
from haskond.configspec import redact_uri
from haskond.errors import HaskondError, RadioMapError
from haskond.radiomap import RadioMap

log = logging.getLogger(__name__)


def load_map(cfg: Config) -> RadioMap:
    """The configured radio map: ``map.file`` (JSON) or KONSENS' MongoDB (lazy import)."""
    m = cfg.map
    if m.file:
        return RadioMap.load(m.file)
    from haskond.mapstore import load_radio_map  # type: ignore[import-not-found]

    radio_map: RadioMap = load_radio_map(
        m.mongo_uri, m.mongo_db, floor=m.floor, map_id=m.map_id or None, min_samples=m.min_samples
    )
    return radio_map


def map_source(cfg: Config) -> str:
    """The configured map source for logs: the file, or the MongoDB URI without password."""
    if cfg.map.file:
        return cfg.map.file
    return f"{redact_uri(cfg.map.mongo_uri)} {cfg.map.mongo_db}"


@dataclass(frozen=True, slots=True)
class MapResult:
    """A finished map load: the map, or the error that kept it out."""

    radio_map: RadioMap | None
    error: Exception | None


class MapLoader:
    """Loads the radio map off the core loop.

    One load at a time: :meth:`request` starts one (False while one runs); the loop collects
    the result with :meth:`take`. A load stuck in pymongo at shutdown is left to die with
    the process (daemon thread).
    """

    def __init__(self, load: Callable[[Config], RadioMap] = load_map) -> None:
        self._load = load
        self._lock = threading.Lock()
        self._busy = False
        self._result: MapResult | None = None

    @property
    def busy(self) -> bool:
        """True while a load runs or its result waits to be taken."""
        with self._lock:
            return self._busy

    def request(self, cfg: Config) -> bool:
        """Start loading ``cfg``'s map in a new thread; False when a load is under way."""
        with self._lock:
            if self._busy:
                return False
            self._busy = True
        threading.Thread(target=self._run, args=(cfg,), name="map loader", daemon=True).start()
        return True

    def take(self) -> MapResult | None:
        """The finished load's result (once), or None."""
        with self._lock:
            result, self._result = self._result, None
            if result is not None:
                self._busy = False
            return result

    def _run(self, cfg: Config) -> None:
        try:
            result = MapResult(self._load(cfg), None)
        except (HaskondError, RadioMapError, OSError, ImportError) as err:
            result = MapResult(None, err)
        except Exception as err:  # a bug here must not leave the loader busy forever
            log.exception("map loader error")
            result = MapResult(None, err)
        with self._lock:
            self._result = result
