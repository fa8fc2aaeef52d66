"""Where the daemon's radio map comes from: ``map.file`` or KONSENS' MongoDB, loaded off
the core loop.

[IO] :func:`load_map` reads the configured source; :class:`MapLoader` runs one load at a
time in a short-lived thread (a MongoDB that is down takes its server-selection timeout to
fail, and the loop must keep localising meanwhile); :class:`MapCache` keeps the last good
map of a MongoDB source in the state directory; ``docs/daemon.md``.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from haskond.config import Config
from haskond.configspec import redact_uri
from haskond.errors import HaskondError, RadioMapError
from haskond.radiomap import RadioMap
from haskond.statestore import write_atomic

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


# --------------------------------------------------------------------------- map cache

MAP_CACHE_FILE = "map-cache.json"
CACHE_FORMAT = "haskond-map-cache"


def cache_key(cfg: Config) -> str:
    """What a cached map must have been loaded from to stand in for ``cfg``'s source."""
    m = cfg.map
    return (
        f"{redact_uri(m.mongo_uri)} db={m.mongo_db} map_id={m.map_id} floor={m.floor} "
        f"min_samples={m.min_samples}"
    )


@dataclass(frozen=True, slots=True)
class CachedMap:
    """The last good map of a MongoDB source, as kept in the state directory."""

    radio_map: RadioMap
    saved_wall_s: float  # Unix seconds when it was loaded from its source


class MapCache:
    """The last good map of a MongoDB source in ``state_dir/map-cache.json``: a robot that
    boots before the database starts from it (``docs/daemon.md``). ``map.file`` sources are
    not cached (the file is its own cache)."""

    def __init__(self, state_dir: Path, wall_clock: Callable[[], float]) -> None:
        self.path = state_dir / MAP_CACHE_FILE
        self._wall = wall_clock
        self._lock = threading.Lock()
        self._written: tuple[str, str] | None = None  # (source key, map hash) on disk
        self._failed_logged = False

    def fetch(self, cfg: Config) -> RadioMap:
        """:func:`load_map`, keeping a MongoDB source's map in the cache (when it changed)."""
        radio_map = load_map(cfg)
        if cfg.map.mongo_uri:
            self.save(cfg, radio_map)
        return radio_map

    def save(self, cfg: Config, radio_map: RadioMap) -> None:
        """Write the cache atomically; a failure is logged once (the map is in use anyway)."""
        key = (cache_key(cfg), radio_map.content_hash())
        with self._lock:
            if key == self._written:
                return
            doc = {
                "format": CACHE_FORMAT,
                "source": key[0],
                "saved_wall_s": self._wall(),
                "map": radio_map.to_dict(),
            }
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(self.path, json.dumps(doc, separators=(",", ":")) + "\n")
            except (OSError, ValueError) as err:
                if not self._failed_logged:
                    self._failed_logged = True
                    log.warning("cannot keep the map cache %s: %s", self.path, err)
                return
            self._written = key

    def load(self, cfg: Config) -> CachedMap | None:
        """The cached map of ``cfg``'s source, or None (none, another source's, unreadable)."""
        try:
            doc = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, RecursionError) as err:
            log.warning("ignoring the map cache %s: %s", self.path, err)
            return None
        if not isinstance(doc, dict) or doc.get("format") != CACHE_FORMAT:
            log.warning("ignoring the map cache %s: not a %s file", self.path, CACHE_FORMAT)
            return None
        if doc.get("source") != cache_key(cfg):
            log.info("the map cache %s is of another source: not used", self.path)
            return None
        saved = doc.get("saved_wall_s")
        try:
            radio_map = RadioMap.from_dict(doc.get("map"))
        except RadioMapError as err:
            log.warning("ignoring the map cache %s: %s", self.path, err)
            return None
        if isinstance(saved, bool) or not isinstance(saved, int | float):
            return None
        return CachedMap(radio_map, float(saved))
