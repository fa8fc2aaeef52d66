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
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from haskond import jsontext
from haskond.config import Config
from haskond.configspec import redact_uri
from haskond.errors import HaskondError, MapStoreError, RadioMapError
from haskond.radiomap import RadioMap
from haskond.statestore import read_reload_nonce, write_atomic, write_reload_result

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
            doc = jsontext.decode(self.path.read_bytes())
        except FileNotFoundError:
            return None
        except (OSError, jsontext.JsonTextError) as err:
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


# --------------------------------------------------------------------------- the source


class MapSource:
    """The daemon's radio map as a source: the start-up load (falling back on the cache),
    reloads off the loop (SIGHUP, timed retries), the state the status shows, and the answer
    to a synchronous reload (``reload.json``).

    The daemon swaps a loaded map into the core itself (:meth:`loaded` says whether there
    is one to swap, :meth:`swapped` records it); counters are the daemon's.
    """

    def __init__(
        self,
        state_dir: Path,
        *,
        clock: Callable[[], float],
        wall_clock: Callable[[], float],
        load: Callable[[Config], RadioMap] | None = None,
    ) -> None:
        self.cache = MapCache(state_dir, wall_clock)
        self._load = load or self.cache.fetch  # the source, keeping the cache (injectable)
        self._loader = MapLoader(self._load)
        self._state_dir = state_dir
        self._clock = clock
        self._wall = wall_clock
        self.state = "ok"  # ok | reload_failed | cached
        self.map_hash = ""
        self.size = (0, 0)  # landmarks, APs of the map in use
        self.cached_wall_s: float | None = None  # on the cached map, saved then
        self._retry_at: float | None = None
        self.load_wanted = False  # a (re)load to start as soon as none is under way
        self._for_reload = False  # the wanted load is a SIGHUP's: it answers reload.json
        self._nonce: tuple[str | None] | None = None  # the running load's request
        self._next_refresh: float | None = None  # map.refresh_s: the next timed load

    def first(self, cfg: Config) -> RadioMap:
        """The start-up map: from its source, else (MongoDB unreachable) the cached last good
        one, switched from when the source answers (retried every ``map.reload_retry_s``).
        Other errors, and no cache, raise: there is nothing to localise against."""
        try:
            radio_map = self._load(cfg)
        except MapStoreError as err:
            cached = self.cache.load(cfg)
            if cached is None:
                raise
            log.error(
                "map source %s unreachable (%s): starting from the map cached %.0f s ago; "
                "switching when it answers (retry every %g s)",
                map_source(cfg),
                err,
                max(0.0, self._wall() - cached.saved_wall_s),
                cfg.map.reload_retry_s,
            )
            self.state = "cached"
            self.cached_wall_s = cached.saved_wall_s
            self._retry_at = self._clock() + cfg.map.reload_retry_s
            radio_map = cached.radio_map
        self.map_hash = radio_map.content_hash()
        self.size = (radio_map.n_landmarks, radio_map.n_aps)
        return radio_map

    def request_reload(self) -> None:
        """A SIGHUP: load again (after any load under way), answering ``reload.json``."""
        self._retry_at = None
        self.load_wanted = True
        self._for_reload = True

    def refresh(self, now: float, refresh_s: float) -> bool:
        """``map.refresh_s``: every ``refresh_s`` seconds (0: never) a load as a SIGHUP's
        (through :meth:`take` and the daemon's swap, the pose kept), without the config
        re-read and the ``reload.json`` answer. True when one became due now."""
        if refresh_s <= 0:
            self._next_refresh = None
            return False
        if self._next_refresh is None:
            self._next_refresh = now + refresh_s
        if now < self._next_refresh:
            return False
        self._next_refresh = now + refresh_s
        self.load_wanted = True
        return True

    def take(self, now: float) -> MapResult | None:
        """The loop's tick: a due retry becomes a wanted load; the finished load's result."""
        if self._retry_at is not None and now >= self._retry_at:
            self._retry_at = None
            self.load_wanted = True
        return self._loader.take()

    def start_wanted(self, cfg: Config) -> None:
        """Start the wanted load unless one runs (asked again at the next tick). A reload's
        load reads ``reload-request`` as it starts."""
        if self.load_wanted and self._loader.request(cfg):
            self.load_wanted = False
            if self._for_reload:
                self._for_reload = False
                self._nonce = (read_reload_nonce(self._state_dir),)

    def failed(self, cfg: Config, err: Exception | None) -> None:
        """A load failed: the map in use stays; retried after ``map.reload_retry_s``."""
        self._retry_at = self._clock() + cfg.map.reload_retry_s
        if self.state == "cached":  # said at the start; still on the cached map
            return
        if self.state == "ok":
            log.error(
                "map reload from %s failed (keeping the current map, retrying every %g s): %s",
                map_source(cfg),
                cfg.map.reload_retry_s,
                err,
            )
        self.state = "reload_failed"

    def loaded(self, cfg: Config, radio_map: RadioMap) -> str | None:
        """A load worked: the source is ``ok`` again. Returns the map's hash when its content
        differs from the map in use (to be swapped in), else None."""
        if self.state == "cached":
            log.warning("map source %s answers: switching from the cached map", map_source(cfg))
            self.cached_wall_s = None
        elif self.state != "ok":
            log.warning("map reload works again")
        self.state = "ok"
        new_hash = radio_map.content_hash()
        if new_hash == self.map_hash:
            log.info("map unchanged (hash %s)", new_hash)
            return None
        return new_hash

    def swapped(self, new_hash: str, size: tuple[int, int]) -> None:
        """The map of ``new_hash`` (landmarks, APs) is in use now."""
        self.map_hash = new_hash
        self.size = size

    def answer(self, ok: bool, detail: str) -> None:
        """The load just handled was a reload's: write its ``reload.json``."""
        if self._nonce is not None:
            (nonce,) = self._nonce
            self._nonce = None
            write_reload_result(self._state_dir, nonce, ok, detail, self._wall(), os.getpid())

    def status(self) -> dict[str, Any]:
        """The map fields of the status message."""
        cache = None
        if self.cached_wall_s is not None:
            age_s = round(max(0.0, self._wall() - self.cached_wall_s), 1)
            cache = {"saved": self.cached_wall_s, "age_s": age_s}
        return {
            "map_hash": self.map_hash,
            "map_landmarks": self.size[0],
            "map_aps": self.size[1],
            "map_cache": cache,
        }
