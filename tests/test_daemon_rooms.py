"""The daemon's rooms, each on its own: the state store, the recorder, the scanner thread,
the core's scan logging, and ``haskond run`` refusing a record file it cannot write."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from realparts_mqtt import Subscriber, wait_for

from bench.livesim import Mosquitto, PtyDsk, free_port, mosquitto_path, simulate_laps, world_map
from haskond.config import parse_config
from haskond.core import Localizer
from haskond.daemon import Daemon
from haskond.errors import MapStoreError
from haskond.events import DskBytes, IwText
from haskond.health import DaemonStats
from haskond.inputs import ScanThread
from haskond.mapsource import MAP_CACHE_FILE, MapCache, MapSource
from haskond.messages import Health, SavedPose
from haskond.odometry import DEFAULT_GEOMETRY
from haskond.pose import Pose
from haskond.publisher import Publisher
from haskond.radiomap import RadioMap
from haskond.recorder import RotatingRecorder
from haskond.service import Notifier
from haskond.sessionlog import read_session
from haskond.statestore import STATE_FILE, StateWriter, read_saved, write_atomic
from haskond.wifi import parse_scan

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(90)


def saved(x: float) -> SavedPose:
    return SavedPose("r1", "abc", 1000.0, x, 3.0, 0.5, (0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.001))


class Counters:
    persisted = 0
    persist_failures = 0


# --------------------------------------------------------------------------- state store


def test_concurrent_atomic_writes_never_rename_each_others_temp_file(tmp_path: Path) -> None:
    """Two writers of one file (the writer thread still in a slow fsync while the shutdown
    writes) each use their own temp name: no write fails, no temp file is left."""
    path = tmp_path / STATE_FILE
    errors: list[BaseException] = []

    def writer(k: int) -> None:
        for i in range(150):
            try:
                write_atomic(path, f"{k} {i}\n")
            except OSError as err:
                errors.append(err)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert [p.name for p in tmp_path.iterdir()] == [STATE_FILE]


def test_state_writer_close_writes_the_final_pose_through_its_one_thread(tmp_path: Path) -> None:
    stats = Counters()
    w = StateWriter(stats)  # type: ignore[arg-type]
    w.submit(tmp_path, saved(1.0))
    wait_for(lambda: stats.persisted == 1, "the first write")
    assert w.close((tmp_path, saved(2.0)))
    assert read_saved(tmp_path / STATE_FILE) == saved(2.0) and stats.persisted == 2
    assert not any(t.name == "state-writer" for t in threading.enumerate())
    # never started: close writes in the caller's thread
    other = StateWriter(Counters())  # type: ignore[arg-type]
    assert other.close((tmp_path / "b", saved(3.0)))
    assert read_saved(tmp_path / "b" / STATE_FILE) == saved(3.0)


# --------------------------------------------------------------------------- recorder


def test_a_restart_with_the_same_record_file_keeps_the_previous_log(tmp_path: Path) -> None:
    path = tmp_path / "run.jsonl"
    runs = []
    for run in range(2):
        rec = RotatingRecorder(
            path, DEFAULT_GEOMETRY, {"run": run}, max_bytes=10**6, keep=3, created=lambda: "x"
        )
        events = [DskBytes(100.0 * run + k, b"$ENC,%d,0,0,0*00\r\n" % k) for k in range(5)]
        for e in events:
            rec.write(e)
        rec.close()
        runs.append(events)
    for name, run in (("run.jsonl.1", 0), ("run.jsonl", 1)):
        with (tmp_path / name).open() as f:
            s = read_session(f)
            assert s.header.meta["run"] == run and list(s) == runs[run]


def test_run_refuses_a_record_file_in_a_missing_directory(tmp_path: Path) -> None:
    map_path = tmp_path / "map.json"
    world_map().save(map_path)
    target = tmp_path / "no" / "such" / "dir" / "rec.jsonl"
    argv = [sys.executable, "-m", "haskond", "run", "--map", str(map_path), "--iface", ""]
    argv += ["--state-dir", str(tmp_path / "st"), "--record", str(target)]
    argv += ["--serial", str(tmp_path / "nodsk"), "--mqtt", "mqtt://127.0.0.1:1"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2  # a config error: the unit does not restart for it
    assert f"record.file: cannot write {target}: No such file or directory" in done.stderr
    assert "Traceback" not in done.stderr


# --------------------------------------------------------------------------- scanner thread


def test_a_scan_ending_while_stopping_is_ignored(tmp_path: Path) -> None:
    """SIGTERM reaches the iw child too: its failed run must not be logged or enqueued."""
    started = tmp_path / "started"
    iw = tmp_path / "iw"
    iw.write_text(f"#!/bin/sh\ntouch {started}\nsleep 0.5\nkill -TERM $$\n")
    iw.chmod(0o755)
    cfg = parse_config(f'[wifi]\niface = "wlan0"\niw = "{iw}"\n[map]\nfile = "m.json"\n')
    got: list[object] = []

    class Stats:
        scan_thread_errors = 0

    t = ScanThread(cfg, lambda e: got.append(e) or True, Stats())
    t.start()
    wait_for(started.exists, "iw started")
    t.stop(timeout_s=5.0)
    assert got == [] and t.state == "starting"


# --------------------------------------------------------------------------- core logging


def scan_text() -> str:
    return (ROOT / "tests/data/iw/booyaa_iw_dev_scan_01.txt").read_text(errors="surrogateescape")


def test_a_failing_or_stale_spell_is_logged_once_at_its_start_and_once_at_its_end(
    caplog: pytest.LogCaptureFixture,
) -> None:
    text = scan_text()
    bssids = sorted({b.bssid for b in parse_scan(text)})
    rss = np.random.default_rng(0).uniform(-85, -45, size=(4, len(bssids)))
    positions = np.array([[2.0, 2.0], [8.0, 2.0], [2.0, 8.0], [8.0, 8.0]])
    loc = Localizer(
        RadioMap(positions, bssids, rss, bounds=(0.0, 0.0, 10.0, 10.0)),
        DEFAULT_GEOMETRY,
        n_particles=50,
        seed=1,
    )
    down = "command failed: Network is down (-100)\n"
    events = [IwText(float(t), 156, "", down, "wlan0") for t in range(10)]
    events.append(IwText(10.0, 0, text, "", "wlan0"))
    events += [IwText(11.0 + t, 0, text, "", "wlan0") for t in range(6)]  # identical: stale
    events += [IwText(20.0 + t, 156, "", down, "wlan0") for t in range(5)]
    with caplog.at_level(logging.INFO, logger="haskond.core"):
        for e in events:
            loc.handle(e)
    msgs = [r.getMessage() for r in caplog.records if r.name == "haskond.core"]
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert sum("scan failed (InterfaceDown)" in m for m in msgs) == 2, msgs
    assert sum("scans work again after 10 failed" in m for m in msgs) == 1, msgs
    assert sum("identical to the previous one" in m for m in msgs) == 1, msgs
    assert len(warnings) == 3  # two spells start, one ends
    assert loc.core_stats.scan_failures == 15 and loc.core_stats.stale_scans == 6


# --------------------------------------------------------------------------- in process


def daemon_config(tmp: Path, port: int, dsk: Path) -> str:
    return f"""
[robot]
id = "rooms"
[serial]
port = "{dsk}"
[wifi]
iface = ""
[map]
file = "{tmp / "map.json"}"
reload_retry_s = 600
[filter]
particles = 300
publish = "predict"
[mqtt]
url = "mqtt://127.0.0.1:{port}"
status_interval_s = 0.2
reconnect_min_s = 0.1
reconnect_max_s = 0.3
pose_rate_hz = 50.0
[state]
dir = "{tmp / "state"}"
persist_interval_s = 0.1
"""


def start_daemon(tmp: Path, port: int, dsk: Path) -> tuple[Daemon, threading.Thread]:
    daemon = Daemon(parse_config(daemon_config(tmp, port, dsk)), notifier=Notifier({}))
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    wait_for(lambda: daemon.localizer is not None, "the daemon started")
    return daemon, thread


def stop_daemon(daemon: Daemon, thread: threading.Thread) -> None:
    daemon.request_stop()
    thread.join(10.0)
    assert not thread.is_alive()


def test_each_reload_answers_its_request_in_reload_json(tmp_path: Path) -> None:
    """The contract of a synchronous ``systemctl reload``: the nonce of ``reload-request``
    read when the load starts, ``reload.json`` written when it ends, good map or bad."""
    world_map().save(tmp_path / "map.json")
    state = tmp_path / "state"
    daemon, thread = start_daemon(tmp_path, free_port(), tmp_path / "nodsk")
    request, result = state / "reload-request", state / "reload.json"

    def reload(request_text: str | None) -> dict[str, object]:
        result.unlink(missing_ok=True)
        if request_text is None:
            request.unlink(missing_ok=True)
        else:
            state.mkdir(exist_ok=True)
            request.write_text(request_text)
        daemon.request_reload()
        got: dict[str, object] = wait_for(
            lambda: result.exists() and json.loads(result.read_text()), "reload.json"
        )
        return got

    try:
        first = reload('{"nonce": "ab12"}')
        assert first["nonce"] == "ab12" and first["ok"] is True and first["pid"] == os.getpid()
        assert "unchanged" in str(first["detail"]) and isinstance(first["t"], float)
        (tmp_path / "map.json").write_text("{not a map")
        bad = reload('{"nonce": "cd34"}')
        assert bad["nonce"] == "cd34" and bad["ok"] is False
        assert "map.json" in str(bad["detail"]) and "\n" not in str(bad["detail"])
        assert reload("garbage")["nonce"] is None
        world_map(seed=1).save(tmp_path / "map.json")
        swapped = reload(None)
        assert swapped["nonce"] is None and swapped["ok"] is True
        assert "reloaded" in str(swapped["detail"]) and daemon.stats.map_reloads == 1
    finally:
        stop_daemon(daemon, thread)


def test_retained_status_no_pose_saved_before_convergence_and_reset_is_not_lost(
    tmp_path: Path,
) -> None:
    if mosquitto_path() is None:
        pytest.skip("mosquitto not installed (apt-get install mosquitto)")
    world_map().save(tmp_path / "map.json")
    broker = Mosquitto(tmp_path / "broker").start()
    dsk = PtyDsk(tmp_path / "dsk", simulate_laps(120.0, speed_mps=0.5)).start(time.monotonic())
    daemon, thread = start_daemon(tmp_path, broker.port, tmp_path / "dsk")
    sub = Subscriber(broker.port, ["rfkon/rooms/#"])
    late = None
    try:
        # odometry only: never converged, so nothing may be persisted, tick after tick
        wait_for(lambda: len(sub.json_of("/pose")) >= 3, "poses")
        for _ in range(3):
            due = daemon._next_persist
            wait_for(lambda due=due: daemon._next_persist > due, "a persistence tick")
        assert not all(p["converged"] for p in sub.json_of("/pose"))
        assert not (tmp_path / "state" / "pose.json").exists() and daemon.stats.persisted == 0
        # a subscriber joining later gets the online status at once, retained
        late = Subscriber(broker.port, ["rfkon/rooms/status"])
        first = wait_for(lambda: late.messages, "the retained status")[0]
        assert first[3] is True and json.loads(first[2])["state"] == "online"
        # converged by a tight initial pose, then a wide one: not converged, and not lost
        tight = {"x": 7.0, "y": 8.0, "theta": 1.0, "cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]}
        sub.client.publish("rfkon/rooms/initialpose", json.dumps(tight).encode(), qos=1)
        wait_for(
            lambda: any(p["localization"] == "converged" for p in sub.json_of("/pose")),
            "a converged pose",
        )
        n = len(sub.json_of("/pose"))
        wide = {"x": 3.0, "y": 3.0, "theta": 0.0, "cov": [9.0, 0, 0, 0, 9.0, 0, 0, 0, 3.0]}
        sub.client.publish("rfkon/rooms/initialpose", json.dumps(wide).encode(), qos=1)
        after = wait_for(
            lambda: [p for p in sub.json_of("/pose")[n:] if not p["converged"]],
            "a pose after the wide initial pose",
        )
        assert after[0]["localization"] == "global" and after[0]["lost"] is False
    finally:
        stop_daemon(daemon, thread)
        for s in (sub, late):
            if s is not None:
                s.close()
        broker.stop()
        dsk.stop()


def test_a_pose_json_cannot_hold_is_dropped_and_counted_not_a_crash() -> None:
    cfg = parse_config('[map]\nfile = "m.json"\n')
    stats = DaemonStats()
    pub = Publisher(cfg, stats=stats, clock=lambda: 0.0, offset_s=0.0, on_inbound=lambda m: None)
    health = Health("global", None, None, 0, 0)
    pub.publish_pose(Pose(float("nan"), 1.0, 0.0), 1.0, 0, "filter", health)
    assert stats.unpublishable_poses == 1 and stats.offline_replaced == 0
    pub.publish_pose(Pose(1.0, 1.0, 0.0), 2.0, 0, "filter", health)  # waits for the broker
    pub.publish_pose(Pose(2.0, 1.0, 0.0), 3.0, 0, "filter", health)
    assert stats.offline_replaced == 1 and stats.unpublishable_poses == 1


# --------------------------------------------------------------------------- map source


def test_map_cache_serves_only_its_own_source_and_survives_garbage(tmp_path: Path) -> None:
    def cfg_for(db: str) -> object:
        return parse_config(f'[map]\nmongo_uri = "mongodb://u:secret@h:1"\nmongo_db = "{db}"\n')

    cache = MapCache(tmp_path, lambda: 1000.0)
    world = world_map()
    cache.save(cfg_for("rfkon"), world)  # type: ignore[arg-type]
    assert "secret" not in (tmp_path / MAP_CACHE_FILE).read_text()
    got = cache.load(cfg_for("rfkon"))  # type: ignore[arg-type]
    assert got is not None and got.saved_wall_s == 1000.0
    assert got.radio_map.content_hash() == world.content_hash()
    assert cache.load(cfg_for("other")) is None  # type: ignore[arg-type]
    (tmp_path / MAP_CACHE_FILE).write_text("[" * 50_000)
    assert cache.load(cfg_for("rfkon")) is None  # type: ignore[arg-type]


def test_map_source_retries_on_the_cached_map_and_answers_each_reload(tmp_path: Path) -> None:
    """MongoDB down at start: the cached map, retries at map.reload_retry_s; a reload reads
    its nonce when its load starts and answers when it ends."""
    now = [0.0]
    results: list[object] = []

    def load(cfg: object) -> RadioMap:
        item = results.pop(0)
        if isinstance(item, Exception):
            raise item
        return item  # type: ignore[return-value]

    cfg = parse_config(
        f'[map]\nmongo_uri = "mongodb://h:1"\nreload_retry_s = 5\n[state]\ndir = "{tmp_path}"\n'
    )
    world = world_map()
    MapCache(tmp_path, lambda: 900.0).save(cfg, world)
    src = MapSource(tmp_path, clock=lambda: now[0], wall_clock=lambda: 1000.0, load=load)
    results.append(MapStoreError("MongoDB unreachable"))
    assert src.first(cfg).content_hash() == world.content_hash()
    assert src.state == "cached" and src.status()["map_cache"] == {"saved": 900.0, "age_s": 100.0}
    assert src.take(4.9) is None and not src.load_wanted
    src.take(5.0)
    assert src.load_wanted  # the retry is due
    results.append(MapStoreError("still down"))
    src.start_wanted(cfg)
    failed = wait_for(lambda: src.take(5.0), "the failed retry")
    src.failed(cfg, failed.error)
    assert src.state == "cached"  # not 'reload_failed': still on the cache
    (tmp_path / "reload-request").write_text('{"nonce": "00ff"}')
    src.request_reload()
    results.append(world_map(seed=1))
    src.start_wanted(cfg)
    (tmp_path / "reload-request").write_text('{"nonce": "1111"}')  # after the start: not its
    loaded = wait_for(lambda: src.take(6.0), "the reload")
    assert src.loaded(cfg, loaded.radio_map) is not None and src.state == "ok"
    src.answer(True, "swapped")
    answer = json.loads((tmp_path / "reload.json").read_text())
    assert answer["nonce"] == "00ff" and answer["ok"] is True and src.status()["map_cache"] is None
