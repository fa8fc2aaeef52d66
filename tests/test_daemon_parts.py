"""The daemon's parts: messages, the persisted pose, recording rotation, and an in-process
daemon (a real pty DSK, a real Mosquitto) for the broker-down-at-start and initial-pose paths."""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from realparts_mqtt import Subscriber, wait_for

from bench.livesim import Mosquitto, PtyDsk, free_port, mosquitto_path, simulate_laps, world_map
from haskond.config import parse_config
from haskond.daemon import Daemon
from haskond.errors import MapStoreError
from haskond.events import DskBytes, IwText, Truth
from haskond.mapsource import MapLoader
from haskond.messages import (
    MessageError,
    SavedPose,
    decode_saved,
    encode_saved,
    parse_initial_pose,
    particles_message,
    restart_belief,
)
from haskond.odometry import DEFAULT_GEOMETRY
from haskond.recorder import RotatingRecorder
from haskond.service import Notifier
from haskond.sessionlog import read_session
from haskond.statestore import read_saved, write_atomic

ROOT = Path(__file__).resolve().parent.parent
BOUNDS = (0.0, 0.0, 10.0, 10.0)
pytestmark = pytest.mark.timeout(90)


# --------------------------------------------------------------------------- initial pose


def test_initial_pose_valid_and_default_cov() -> None:
    p = parse_initial_pose(b'{"x": 1, "y": 2.5, "theta": 7.0}', BOUNDS)
    assert (p.x, p.y) == (1.0, 2.5)
    assert math.isclose(p.theta, 7.0 - 2 * math.pi)
    assert p.cov[0] == 0.25
    schema = json.loads((ROOT / "docs/schemas/initialpose.schema.json").read_text())
    jsonschema.validate({"x": 1, "y": 2, "theta": 0, "cov": list(p.cov)}, schema)


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b"not json", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"x": 1, "y": 1}', "'theta' must be a finite number"),
        (b'{"x": "1", "y": 1, "theta": 0}', "'x' must be a finite number"),
        (b'{"x": 1e999, "y": 1, "theta": 0}', "'x' must be a finite number"),
        (b'{"x": 11, "y": 1, "theta": 0}', "outside the map bounds"),
        (b'{"x": 1, "y": 1, "theta": 0, "cov": [1, 0, 0]}', "list of 9 numbers"),
        (b'{"x": 1, "y": 1, "theta": 0, "cov": [1,2,0, 0,1,0, 0,0,1]}', "not symmetric"),
        (b'{"x": 1, "y": 1, "theta": 0, "cov": [1,0,0, 0,-1,0, 0,0,1]}', "positive definite"),
        (b"\xff\xfe", "not UTF-8"),
        (b"{" * 70000, "too large"),
        (b'{"x": 1' + b"0" * 400 + b', "y": 1, "theta": 0}', "integer of 401 digits"),
        (b"[" * 4000, "nested too deeply"),
        (b'{"x": 1, "y": 1, "theta": 0, "cov": [1e300,0,0, 0,1e300,0, 0,0,1e300]}', "extent"),
        (b'{"x": 1, "y": 1, "theta": 0, "cov": [101,0,0, 0,1,0, 0,0,1]}', "at most 100 m"),
        (b'{"x": 1, "y": 1, "theta": 0, "cov": [1,0,0, 0,1,0, 0,0,10]}', "9.87 rad"),
        (
            b'{"x": 1, "y": 1, "theta": 0, "cov": [1,0,0, 0,1,0, 0,0,1' + b"0" * 400 + b"]}",
            "finite",
        ),
        ('{"x": 1, "y": 1, "theta": 0, "n": "\ud800"}', "lone surrogate"),
        (b'{"x": 1, "y": 1, "theta": 0, "n": "\xed\xa0\x80"}', "not UTF-8"),
    ],
)
def test_initial_pose_rejected(payload: bytes | str, needle: str) -> None:
    with pytest.raises(MessageError, match=needle):
        parse_initial_pose(payload, BOUNDS)


# --------------------------------------------------------------------------- persisted pose


def saved(**kw: object) -> SavedPose:
    base: dict[str, object] = dict(
        robot="r1",
        map_hash="abc",
        wall_s=1000.0,
        x=2.0,
        y=3.0,
        theta=0.5,
        cov=(0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.001),
    )
    base.update(kw)
    return SavedPose(**base)  # type: ignore[arg-type]


def test_saved_pose_round_trip_and_atomic_write(tmp_path: Path) -> None:
    s = saved()
    assert decode_saved(encode_saved(s)) == s
    path = tmp_path / "pose.json"
    write_atomic(path, encode_saved(s))
    write_atomic(path, encode_saved(saved(x=4.0)))
    assert read_saved(path) == saved(x=4.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.json"]  # no temp left
    path.write_text('{"format": "haskond-pose", "version": 1, "x": ')  # torn by hand
    assert read_saved(path) is None
    assert read_saved(tmp_path / "none.json") is None


def test_restart_belief_decisions() -> None:
    kw = {"robot": "r1", "map_hash": "abc", "max_age_s": 600.0}
    near, why = restart_belief(saved(), now_wall_s=1010.0, **kw)  # type: ignore[arg-type]
    assert near is not None and why.startswith("saved pose 10.0 s old")
    assert (near.x, near.y, near.theta) == (2.0, 3.0, 0.5)
    sx = math.sqrt(near.cov[0])
    assert math.isclose(sx, 0.3)  # 0.1 + 0.01 * 10 = 0.2 -> the 0.3 m floor
    old, _ = restart_belief(saved(), now_wall_s=1300.0, **kw)  # type: ignore[arg-type]
    assert old is not None and math.isclose(math.sqrt(old.cov[0]), 0.1 + 0.01 * 300)
    assert np.all(np.linalg.eigvalsh(np.array(old.cov).reshape(3, 3)) > 0)
    for s, now, reason in (
        (None, 1010.0, "no saved pose"),
        (saved(robot="r2"), 1010.0, "robot 'r2'"),
        (saved(map_hash="zzz"), 1010.0, "another map"),
        (saved(), 1700.0, "700 s old"),
    ):
        got, why = restart_belief(s, now_wall_s=now, **kw)  # type: ignore[arg-type]
        assert got is None and reason in why


def test_map_hash_follows_content() -> None:
    a, b = world_map(), world_map()
    assert a.content_hash() == b.content_hash()
    assert a.content_hash() != world_map(seed=1).content_hash()


def test_map_loader_runs_one_load_at_a_time_off_the_caller() -> None:
    """The daemon's reloads (a MongoDB down takes its timeout to fail) run in a thread: one
    at a time, the result taken once; an error is a result, not a crash."""
    release = threading.Event()
    calls: list[str] = []
    world = world_map()

    def load(cfg: object) -> object:
        calls.append(str(cfg))
        release.wait(10.0)
        if cfg == "down":
            raise MapStoreError("cannot reach MongoDB")
        return world

    loader = MapLoader(load)  # type: ignore[arg-type]
    assert loader.request("up")  # type: ignore[arg-type]
    assert not loader.request("again") and loader.busy  # type: ignore[arg-type]
    assert loader.take() is None  # still loading: the caller goes on
    release.set()
    got = wait_for(loader.take, "the loaded map")
    assert got.radio_map is world and got.error is None
    assert not loader.busy and loader.take() is None and calls == ["up"]
    assert loader.request("down")  # type: ignore[arg-type]
    failed = wait_for(loader.take, "the failed load")
    assert failed.radio_map is None and isinstance(failed.error, MapStoreError)


def test_particles_message_downsamples_deterministically() -> None:
    p = np.column_stack([np.arange(1000.0), np.zeros(1000), np.zeros(1000)])
    w = np.full(1000, 1e-3)
    m = particles_message(p, w, robot="r", stamp=1.0, max_count=200)
    assert len(m["x"]) == 200 and m["x"][:3] == [0.0, 5.0, 10.0]
    assert math.isclose(sum(m["w"]), 1.0, rel_tol=1e-3)


# --------------------------------------------------------------------------- recording


def test_recorder_rotates_into_complete_logs(tmp_path: Path) -> None:
    path = tmp_path / "rec.jsonl"
    rec = RotatingRecorder(
        path, DEFAULT_GEOMETRY, {"seed": 1}, max_bytes=2000, keep=3, created=lambda: "2026"
    )
    events = []
    for k in range(200):
        t = 100.0 + 0.02 * k
        events.append(DskBytes(t, b"$ENC,%d,0,0,0*00\r\n" % k))
        if k % 50 == 0:
            events.append(IwText(t, 0, "BSS 02:00:00:00:00:01(on wlan0)\n", "", "wlan0"))
    events.append(Truth(104.5, 1.0, 2.0, 0.0))
    for e in events:
        rec.write(e)
    rec.close()
    files = sorted(tmp_path.iterdir())
    assert [f.name for f in files] == ["rec.jsonl", "rec.jsonl.1", "rec.jsonl.2", "rec.jsonl.3"]
    assert rec.rotations > 3  # older parts were dropped: only `keep` are kept
    back = []
    parts = []
    for name in ("rec.jsonl.3", "rec.jsonl.2", "rec.jsonl.1", "rec.jsonl"):
        with (tmp_path / name).open() as f:
            s = read_session(f)
            parts.append(s.header.meta["part"])
            assert s.header.meta["seed"] == 1
            back += list(s)
    assert parts == sorted(parts) and parts[-1] == rec.part
    assert back == events[-len(back) :]  # the newest events, in order, bit for bit


# --------------------------------------------------------------------------- in process


def _config(tmp: Path, port: int, map_path: Path, link: Path) -> str:
    return f"""
[robot]
id = "inproc"
[serial]
port = "{link}"
[wifi]
iface = ""
[map]
file = "{map_path}"
[filter]
particles = 300
publish = "predict"
skip_stale = false
[mqtt]
url = "mqtt://127.0.0.1:{port}"
status_interval_s = 0.2
reconnect_min_s = 0.1
reconnect_max_s = 0.3
pose_rate_hz = 50.0
[state]
dir = "{tmp / "state"}"
persist_interval_s = 0.2
"""


def test_broker_down_at_start_and_initial_pose_over_mqtt(tmp_path: Path) -> None:
    if mosquitto_path() is None:
        pytest.skip("mosquitto not installed (apt-get install mosquitto)")
    port = free_port()
    map_path = tmp_path / "map.json"
    world_map().save(map_path)
    run = simulate_laps(120.0, speed_mps=0.5)
    dsk = PtyDsk(tmp_path / "dsk", run)
    cfg = parse_config(_config(tmp_path, port, map_path, tmp_path / "dsk"))
    daemon = Daemon(cfg, notifier=Notifier({}))
    thread = threading.Thread(target=daemon.run, daemon=True)
    broker = Mosquitto(tmp_path / "broker", port)
    sub = None
    try:
        dsk.start(time.monotonic())
        thread.start()
        # no broker: the core runs (odometry-only predictions every 0.5 m), nothing queues
        wait_for(lambda: daemon.stats.poses >= 2, "poses made while the broker is down")
        assert daemon.localizer is not None  # [filter] scan handling reaches the core
        assert (daemon.localizer.skip_stale, daemon.localizer.lag_compensation) == (False, True)
        assert daemon.stats.published == 0
        assert daemon.stats.offline_replaced >= 1  # the newest pose replaced the older one
        broker.start()
        sub = Subscriber(port, ["rfkon/inproc/#"])
        st = sub.wait_for(lambda: sub.json_of("/status"), "the retained status")[0]
        assert st["state"] == "online" and st["inputs"]["serial"] == "ok"
        assert st["inputs"]["wifi"] == "off" and st["inputs"]["mqtt"] == "ok"
        sub.wait_for(lambda: sub.json_of("/pose"), "poses once the broker is up")
        # initial poses: a bad one is counted and ignored, a good one resets the filter
        sub.client.publish("rfkon/inproc/initialpose", b'{"x": 99, "y": 1, "theta": 0}', qos=1)
        wait_for(lambda: daemon.stats.initialposes_rejected == 1, "the bad pose rejected")
        good = {"x": 7.0, "y": 8.0, "theta": 1.0, "cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]}
        sub.client.publish("rfkon/inproc/initialpose", json.dumps(good).encode(), qos=1)
        wait_for(lambda: daemon.stats.initialposes == 1, "the initial pose applied")
        n = len(sub.json_of("/pose"))
        after = sub.wait_for(lambda: sub.json_of("/pose")[n:], "a pose after the reset")[0]
        assert math.hypot(after["x"] - 7.0, after["y"] - 8.0) < 1.0  # odometry moved it a bit
        assert after["localization"] in ("global", "converged")
    finally:
        daemon.request_stop()
        thread.join(5.0)
        assert not thread.is_alive()
        if sub is not None:
            offline = sub.wait_for(
                lambda: sub.json_of("/status")[-1]["state"] == "offline", "offline status"
            )
            assert offline
            sub.close()
        broker.stop()
        dsk.stop()
    # the pose set by hand is tight, hence converged, hence persisted (at shutdown at least)
    state = read_saved(tmp_path / "state" / "pose.json")
    assert state is not None and state.robot == "inproc"
    assert math.hypot(state.x - 7.0, state.y - 8.0) < 3.0
    # no temp file left; the applied initial pose remembered (a retained copy is not re-run)
    assert sorted(os.listdir(tmp_path / "state")) == ["initialpose.json", "pose.json"]


# --------------------------------------------------------------------------- the command


def test_run_start_up_errors_and_sigint(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    base = [sys.executable, "-m", "haskond", "run", "--state-dir", str(tmp_path / "st")]
    bad = subprocess.run(
        [*base, "--map", "m.json", "--robot", "a b"], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2 and "robot.id: 'a b' must be" in bad.stderr
    none = subprocess.run(base, capture_output=True, text=True, timeout=60)
    assert none.returncode == 2 and "give exactly one radio map source" in none.stderr
    missing = subprocess.run(
        [*base, "--map", str(tmp_path / "nope.json"), "--iface", ""],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode == 1 and "nope.json" in missing.stderr
    # flags alone (no --config), broker unreachable, serial absent: runs; SIGINT ends it, 0
    map_path = tmp_path / "map.json"
    world_map().save(map_path)
    argv = [*base, "--map", str(map_path), "--iface", "", "--serial", str(tmp_path / "nodsk")]
    argv += ["--mqtt", f"mqtt://127.0.0.1:{free_port()}"]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        wait_for(lambda: "haskond running" in proc.stderr.readline(), "the daemon to run")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
