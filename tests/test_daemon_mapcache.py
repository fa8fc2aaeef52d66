"""MongoDB down when the robot boots: the daemon starts from the last good map it cached in
its state directory (the status says so, and how old), and switches to the source when
MongoDB answers. The real ``haskond run``, Mosquitto and nx-27017, as in the e2e test."""

from __future__ import annotations

from pathlib import Path

import pytest
from realparts_mongo import MongoServer, own_mongo_server  # noqa: F401 - fixture
from realparts_mqtt import mosquitto  # noqa: F401 - fixture
from realparts_notify import NotifySocket
from test_daemon_e2e import Harness, survey_documents

from bench.livesim import Mosquitto, world_map
from sensdug.store import COLLECTIONS

pytestmark = pytest.mark.timeout(150)


def test_mongodb_down_at_boot_starts_from_the_cached_map_then_switches(
    tmp_path: Path,
    mosquitto: Mosquitto,  # noqa: F811
    own_mongo_server: MongoServer,  # noqa: F811
) -> None:
    world = world_map()
    coll = own_mongo_server.client()["rfkon"][COLLECTIONS["wifi"]]
    coll.insert_many(survey_documents(world, list(range(world.n_landmarks - 1)), "s"))
    uri = own_mongo_server.uri.rstrip("/") + "/?serverSelectionTimeoutMS=1000"
    map_toml = f'mongo_uri = "{uri}"\nmongo_db = "rfkon"\nmap_id = "lab"\nreload_retry_s = 0.5'
    h = Harness(tmp_path, mosquitto, map_toml)
    notify = NotifySocket(tmp_path / "notify.sock")
    try:
        proc = h.start_daemon(notify)
        first = h.wait_status(lambda s: s["map_landmarks"] == 80, "started from MongoDB")
        assert first["inputs"]["map"] == "ok" and first["map_cache"] is None
        assert (tmp_path / "state" / "map-cache.json").exists()
        proc.terminate()
        assert proc.wait(timeout=10) == 0

        # a new landmark surveyed meanwhile; the robot boots while MongoDB is down: from
        # the cache (the 80-landmark map), and the status says so
        coll.insert_many(survey_documents(world, [world.n_landmarks - 1], "t"))
        own_mongo_server.stop()
        n = len(h.statuses())
        proc = h.start_daemon(notify)
        cached = h.wait_status(lambda s: s["inputs"]["map"] == "cached", "on the cached map", n)
        assert cached["map_hash"] == first["map_hash"] and cached["map_landmarks"] == 80
        assert cached["map_cache"]["age_s"] >= 0 and cached["map_cache"]["saved"] > 0
        assert proc.poll() is None
        # retries while down change nothing (not even a 'reload_failed')
        h.wait_status(
            lambda s: s["counters"]["map_reload_failures"] >= 2 and s["inputs"]["map"] == "cached",
            "retries on the cached map",
            n,
        )
        # MongoDB back: the daemon switches to its map (81 landmarks) by itself
        own_mongo_server.start()
        back = h.wait_status(lambda s: s["inputs"]["map"] == "ok", "switched to MongoDB", n)
        assert back["map_cache"] is None and back["map_landmarks"] == 81
        assert back["counters"]["map_reloads"] == 1
        proc.terminate()
        assert proc.wait(timeout=10) == 0
        text = (tmp_path / "daemon1.log").read_text()
        assert text.count("starting from the map cached") == 1, text
        assert "switching from the cached map" in text and "Traceback" not in text
    finally:
        coll.database.client.close()
        h.close()
        notify.close()
