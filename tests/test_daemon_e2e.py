"""End to end: the real ``haskond run`` process among real parts.

A DSK simulator writes frames in real time on a pty (reached through a symlink, as a udev
path), a fake ``iw`` on PATH prints scans of the same simulated floor at the robot's true
position, a real Mosquitto runs on a free loopback port, and the test binds NOTIFY_SOCKET.
One daemon run goes through: READY then WATCHDOG, poses converging near the truth (JSON
Schema checked), a broker restart, a serial unplug/replug, a map missing at reload and
coming back, a SIGHUP that swaps in a changed map keeping the pose, SIGTERM (offline,
exit 0). Then its recorded log replays to the published poses bit for bit, and a second
daemon starts from the persisted pose.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from realparts_mongo import MongoServer, own_mongo_server  # noqa: F401 - fixture
from realparts_mqtt import Subscriber, mosquitto  # noqa: F401 - fixture
from realparts_notify import NotifySocket

from bench.livesim import (
    Mosquitto,
    PtyDsk,
    install_fake_iw,
    set_iw_failure,
    simulate_laps,
    truth_at,
    world_map,
)
from haskond import cli
from haskond.core import Localizer
from haskond.events import PoseReset
from haskond.radiomap import RadioMap
from haskond.sessionlog import read_session
from sensdug.protocol import NodeMessage, Position, Reading
from sensdug.store import COLLECTIONS, to_document

ROOT = Path(__file__).resolve().parent.parent
SCHEMAS = ROOT / "docs" / "schemas"
HASKOND = [sys.executable, "-m", "haskond"]
CONVERGED_ERROR_M = 1.0  # the paper world's landmarks are 1.2 m apart; see docs/daemon.md
pytestmark = pytest.mark.timeout(150)


def schema(name: str) -> dict[str, Any]:
    return json.loads((SCHEMAS / name).read_text())


def write_config(work: Path, dsk_link: Path, map_toml: str) -> Path:
    path = work / "haskond.toml"
    path.write_text(
        f"""
[robot]
id = "e2e"

[serial]
port = "{dsk_link}"
silence_timeout_s = 1.0

[wifi]
iface = "wlan0"
scan_interval_s = 0.5

[map]
{map_toml}

[filter]
particles = 1000
seed = 7

[mqtt]
status_interval_s = 0.3
reconnect_min_s = 0.1
reconnect_max_s = 0.5
particles = true
particles_rate_hz = 2.0
particles_max = 100

[state]
dir = "{work / "state"}"
persist_interval_s = 0.5
"""
    )
    return path


class Harness:
    """The live run's real parts; ``map_toml``: the ``[map]`` keys (default: the world's
    map as a JSON file, ``map_path``)."""

    def __init__(self, work: Path, broker: Mosquitto, map_toml: str | None = None) -> None:
        self.work = work
        self.broker = broker
        self.run = simulate_laps(300.0)
        self.dsk = PtyDsk(work / "dsk", self.run)
        self.t0 = time.monotonic()
        self.offset_s = time.time() - time.monotonic()
        self.iw_dir = work / "iw"
        self.env = dict(os.environ, **install_fake_iw(self.iw_dir, self.run, self.t0))
        self.map_path = work / "map.json"
        world_map().save(self.map_path)
        if map_toml is None:
            map_toml = f'file = "{self.map_path}"\nreload_retry_s = 0.3'
        self.config = write_config(work, work / "dsk", map_toml)
        self.dsk.start(self.t0)
        self.sub = Subscriber(broker.port, ["rfkon/e2e/#"])
        self.procs: list[subprocess.Popen[bytes]] = []

    def start_daemon(self, notify: NotifySocket, *extra: str) -> subprocess.Popen[bytes]:
        env = dict(self.env, NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="400000")
        with open(self.work / f"daemon{len(self.procs)}.log", "wb") as err:
            argv = [*HASKOND, "run", "--config", str(self.config), "--mqtt", self.broker.url]
            proc = subprocess.Popen(
                [*argv, *extra],
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
            )
        self.procs.append(proc)
        return proc

    def error_m(self, msg: dict[str, Any]) -> float:
        tx, ty = truth_at(self.run, msg["stamp"] - self.offset_s - self.t0)
        return math.hypot(msg["x"] - tx, msg["y"] - ty)

    def poses(self) -> list[dict[str, Any]]:
        return self.sub.json_of("/pose")

    def statuses(self) -> list[dict[str, Any]]:
        return self.sub.json_of("/status")

    def wait_status(self, pred: Any, what: str, after: int = 0) -> dict[str, Any]:
        def find() -> dict[str, Any] | None:
            for s in self.statuses()[after:]:
                if s["state"] == "online" and pred(s):
                    return s
            return None

        got: dict[str, Any] = self.sub.wait_for(find, what)
        return got

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        self.sub.close()
        self.dsk.stop()


def replay_records(
    record: Path, radio_map: RadioMap, *swap_maps: RadioMap
) -> dict[float, dict[str, Any]]:
    """The recorded log through a fresh core with the options in its header (its map swaps
    resolved from ``swap_maps`` by content hash): stamp -> pose."""
    maps = {m.content_hash(): m for m in swap_maps}
    with record.open(encoding="utf-8") as f:
        session = read_session(f)
        meta = session.header.meta
        loc = Localizer(
            radio_map,
            session.header.robot,
            n_particles=meta["particles"],
            seed=meta["seed"],
            filter_options=meta["filter_options"],
            max_scan_age_ms=meta["max_scan_age_ms"],
            publish=meta["publish"],
            lag_compensation=meta["lag_compensation"],
            skip_stale=meta["skip_stale"],
            map_resolver=lambda swap: maps.get(swap.map_hash),
        )
        offset = meta["wall_minus_monotonic_s"]
        return {r.t_s + offset: r.pose.to_dict() for r in loc.run(session)}


POSE_FIELDS = ("x", "y", "theta", "cov", "converged", "ess", "n_particles")


def pose_fields(message: dict[str, Any]) -> dict[str, Any]:
    return {k: message[k] for k in POSE_FIELDS}


def assert_replays(published: list[dict[str, Any]], replayed: dict[float, dict[str, Any]]) -> None:
    """Every published pose message is the replay's pose at its stamp, bit for bit."""
    for m in published:
        r = replayed.get(m["stamp"])
        assert r is not None, f"pose seq {m['seq']} (stamp {m['stamp']}) not in the replay"
        assert pose_fields(m) == {k: r[k] for k in POSE_FIELDS}, f"pose seq {m['seq']} differs"


def test_live_daemon_end_to_end(tmp_path: Path, mosquitto: Mosquitto) -> None:  # noqa: F811
    pose_schema, status_schema = schema("pose.schema.json"), schema("status.schema.json")
    particles_schema = schema("particles.schema.json")
    h = Harness(tmp_path, mosquitto)
    notify = NotifySocket(tmp_path / "notify.sock")
    record = tmp_path / "run1.jsonl"
    try:
        proc = h.start_daemon(notify, "--record", str(record))

        # READY, then WATCHDOG from the running loop
        h.sub.wait_for(lambda: "READY=1" in notify.fields(), "READY=1")
        h.sub.wait_for(
            lambda: "WATCHDOG=1" in notify.fields()[notify.fields().index("READY=1") :],
            "WATCHDOG=1 after READY=1",
        )
        assert any(f.startswith("STATUS=") for f in notify.fields())

        # poses arrive and converge near the truth
        def converged_near() -> list[dict[str, Any]]:
            return [m for m in h.poses() if m["converged"] and h.error_m(m) < CONVERGED_ERROR_M][
                -3:
            ]

        h.sub.wait_for(lambda: len(converged_near()) >= 3, "3 converged poses near the truth", 40)
        for m in h.poses():
            jsonschema.validate(m, pose_schema)
        for s in h.statuses():
            jsonschema.validate(s, status_schema)
        clouds = h.sub.wait_for(lambda: h.sub.json_of("/particles"), "a particle cloud")
        jsonschema.validate(clouds[-1], particles_schema)
        assert 0 < len(clouds[-1]["x"]) <= 100

        # broker restart: the daemon keeps localising, reconnects, republishes status
        seq_before = h.poses()[-1]["seq"]
        mosquitto.stop()
        time.sleep(1.5)
        n_status = len(h.statuses())
        mosquitto.start()
        h.sub.wait_for(
            lambda: any(m["seq"] > seq_before + 1 for m in h.poses()), "poses after the restart"
        )
        back = h.wait_status(lambda s: s["counters"]["mqtt_connects"] >= 2, "status", n_status)
        jsonschema.validate(back, status_schema)

        # serial unplugged, then replugged: a state, shown in status, recovered by itself
        n_status = len(h.statuses())
        h.dsk.unplug()
        h.wait_status(lambda s: s["inputs"]["serial"] == "down", "serial down", n_status)
        time.sleep(0.5)
        h.dsk.replug()
        n_status = len(h.statuses())
        h.wait_status(
            lambda s: s["inputs"]["serial"] == "ok" and s["counters"]["serial_reconnects"] >= 1,
            "serial back",
            n_status,
        )
        n_pose = len(h.poses())
        h.sub.wait_for(
            lambda: any(m["odom_age_s"] < 0.5 for m in h.poses()[n_pose:]), "odometry again"
        )

        # iw failing is a state too
        n_status = len(h.statuses())
        set_iw_failure(h.iw_dir, 237, "command failed: Network is down (-100)\n")
        h.wait_status(lambda s: s["inputs"]["wifi"] == "InterfaceDown", "wifi down", n_status)
        set_iw_failure(h.iw_dir, None)
        n_status = len(h.statuses())
        h.wait_status(lambda s: s["inputs"]["wifi"] == "ok", "wifi back", n_status)

        # map missing at reload: kept, shown, recovers when the file is back
        hidden = tmp_path / "map.hidden"
        h.map_path.rename(hidden)
        n_status = len(h.statuses())
        proc.send_signal(signal.SIGHUP)
        h.wait_status(lambda s: s["inputs"]["map"] == "reload_failed", "map failed", n_status)
        hidden.rename(h.map_path)
        n_status = len(h.statuses())
        h.wait_status(lambda s: s["inputs"]["map"] == "ok", "map back", n_status)
        assert h.statuses()[-1]["counters"]["map_reloads"] == 0  # same content: no swap

        # SIGHUP with a changed map: swapped in, the pose kept
        old_hash = h.statuses()[-1]["map_hash"]
        doc = json.loads(h.map_path.read_text())
        changed = RadioMap.from_dict(doc)
        rss = np.array(changed.rss)
        rss[:, 0] += 0.5  # one AP re-surveyed half a dB stronger
        changed = RadioMap(changed.positions, list(changed.bssids), rss, changed.std)
        changed.save(h.map_path)
        stamp_swap = time.time()
        n_status, n_pose = len(h.statuses()), len(h.poses())
        proc.send_signal(signal.SIGHUP)
        swapped = h.wait_status(lambda s: s["counters"]["map_reloads"] == 1, "swap", n_status)
        assert swapped["map_hash"] != old_hash
        assert sum(1 for f in notify.fields() if f == "READY=1") >= 3  # after each reload
        # the swap publishes the new filter's estimate at once: the old pose, kept
        moved = h.poses()
        k = next(
            i
            for i in range(n_pose, len(moved))
            if moved[i]["stamp"] > stamp_swap
            and moved[i]["source"] == "filter"
            and moved[i]["matched_aps"] == 0
        )
        before, after = moved[k - 1], moved[k]
        assert math.hypot(after["x"] - before["x"], after["y"] - before["y"]) < 0.5
        # kept, not re-globalised (uniform would be ~18 m²): the new filter's cloud is a fresh
        # Gaussian draw of the old covariance (its map term not counted twice) plus a 0.1 m
        # floor and the motion since, so allow a quarter more and 0.2 m² (measured +0-10 %)
        trace = after["cov"][0] + after["cov"][4]
        trace_before = before["cov"][0] + before["cov"][4]
        assert trace < 1.25 * trace_before + 0.2, (before["cov"], after["cov"])
        h.sub.wait_for(
            lambda: [m for m in h.poses()[k:] if m["converged"] and m["stamp"] > after["stamp"]],
            "converged on the new map",
        )
        h.sub.wait_for(  # a scan applied on the new map (the replay check below needs one)
            lambda: [
                m
                for m in h.poses()[k:]
                if m["source"] == "filter" and m["matched_aps"] > 0 and m["stamp"] > after["stamp"]
            ],
            "a scan pose on the new map",
        )

        # the pose is persisted on the new map
        state_file = tmp_path / "state" / "pose.json"
        h.sub.wait_for(
            lambda: (
                state_file.exists()
                and json.loads(state_file.read_text())["map_hash"] == swapped["map_hash"]
            ),
            "the pose persisted on the new map",
        )

        # SIGTERM: offline published, exit 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "STOPPING=1" in notify.fields()
        last = h.sub.wait_for(
            lambda: h.statuses()[-1]["state"] == "offline" and h.statuses()[-1], "offline"
        )
        assert last["reason"] == "stopped"
        jsonschema.validate(last, status_schema)

        # the recorded log replays to every published filter pose, bit for bit: the map
        # swap is a record of the log, applied at the same point when its map is given
        published = [m for m in h.poses() if m["source"] == "filter"]
        assert any(m["stamp"] > stamp_swap and m["matched_aps"] > 0 for m in published)
        assert any(m["source"] == "odometry" for m in h.poses())
        assert_replays(published, replay_records(record, world_map(), changed))
        # without the swapped-in map the replay keeps the old one: it matches up to the swap
        partial = replay_records(record, world_map())
        assert_replays([m for m in published if m["stamp"] < stamp_swap - 1.0], partial)
        after_swap = [m for m in published if m["stamp"] > stamp_swap]
        replayed_after = [partial.get(m["stamp"]) for m in after_swap]
        assert [r and {k: r[k] for k in POSE_FIELDS} for r in replayed_after] != [
            pose_fields(m) for m in after_swap
        ]

        # a restarted daemon starts around the persisted pose
        saved = json.loads((tmp_path / "state" / "pose.json").read_text())
        n_pose, n_status = len(h.poses()), len(h.statuses())
        record2 = tmp_path / "run2.jsonl"
        proc2 = h.start_daemon(notify, "--record", str(record2))
        first = h.sub.wait_for(lambda: h.poses()[n_pose:], "a pose from the restarted daemon")[0]
        status2 = h.wait_status(lambda s: True, "status of the restarted daemon", n_status)
        assert status2["started_from"].startswith("saved pose"), status2["started_from"]
        # its first message is the belief it starts from: the saved pose, widened a little
        cov = first["cov"]
        # the saved covariance, widened by its few seconds of age and drawn afresh (2,000
        # particles: allow a quarter more and 0.2 m², as for the map swap above); and local,
        # not uniform over 10 x 10 m (reported about 3 x 16 m² + 0.29 m² of map term = 50 m²).
        # A saved pose was converged, so its trace is at most 2 R² / 5.991 = 7.7 m² (R 4.8 m).
        saved_trace = saved["cov"][0] + saved["cov"][4]
        assert cov[0] + cov[4] < 1.25 * saved_trace + 0.2, (saved["cov"], cov)
        assert cov[0] + cov[4] < 12.0, cov
        assert math.hypot(first["x"] - saved["x"], first["y"] - saved["y"]) < 0.5
        h.sub.wait_for(  # the robot drove on meanwhile; WiFi pulls the estimate along
            lambda: [
                m
                for m in h.poses()[n_pose:]
                if m["converged"] and m["matched_aps"] > 0 and h.error_m(m) < CONVERGED_ERROR_M
            ],
            "the restarted daemon converged near the truth",
        )
        proc2.send_signal(signal.SIGTERM)
        assert proc2.wait(timeout=10) == 0
        # its log starts with the restart's pose reset (the pose published on connect, unless
        # odometry poses replaced it while the broker was not yet connected), and the replay
        # matches every published filter pose from there
        with record2.open(encoding="utf-8") as f:
            first_event = next(iter(read_session(f)))
        assert isinstance(first_event, PoseReset) and first_event.reason == "saved"
        assert (first_event.x, first_event.y) == (saved["x"], saved["y"])
        published2 = [m for m in h.poses()[n_pose:] if m["source"] == "filter"]
        assert len(published2) >= 2
        assert_replays(published2, replay_records(record2, changed))
        # and so does the command line, its settings taken from the log's header
        cli_out = tmp_path / "run2.poses.jsonl"
        argv = ["replay", str(record2), "--map", str(h.map_path), "--out", str(cli_out)]
        assert cli.main(argv) == 0
        with record2.open(encoding="utf-8") as f:
            offset = read_session(f).header.meta["wall_minus_monotonic_s"]
        lines = [json.loads(line) for line in cli_out.read_text().splitlines()]
        assert_replays(published2, {r["t"] + offset: r for r in lines})
    finally:
        h.close()
        notify.close()
        shutil.rmtree(tmp_path / "broker", ignore_errors=True)


# --------------------------------------------------------------------------- MongoDB map

HELD_OUT = 40  # the world's centre landmark (4.8, 4.8): surveyed only during the run


def survey_documents(radio_map: RadioMap, landmarks: list[int], tag: str) -> list[dict[str, Any]]:
    """Stored KONSENS documents (``sensdug.store.to_document``) of a survey of ``landmarks``:
    two scans each, at the map's mean ± its std, so the built map is the world's."""
    assert radio_map.std is not None
    rss, std = np.asarray(radio_map.rss), np.asarray(radio_map.std)
    docs = []
    for i in landmarks:
        x, y = (float(v) for v in radio_map.positions[i])
        for k, sign in enumerate((-1.0, 1.0)):
            readings = tuple(
                Reading(b, float(rss[i, j] + sign * std[i, j]), 2412, "lab")
                for j, b in enumerate(radio_map.bssids)
                if np.isfinite(rss[i, j])
            )
            msg = NodeMessage(
                f"{tag}-{i}-{k}", "survey", "wifi", 1000.0 + i, readings, Position(x, y, 0, "lab")
            )
            docs.append(to_document(msg, received_t=1000.5 + i))
    return docs


def test_live_daemon_mongo_map_source(
    tmp_path: Path,
    mosquitto: Mosquitto,  # noqa: F811
    own_mongo_server: MongoServer,  # noqa: F811
) -> None:
    """``map.mongo_uri``: the daemon starts from KONSENS' MongoDB; SIGHUP after a new
    position was surveyed swaps in the map with the new landmark, keeping the pose; MongoDB
    down at SIGHUP keeps the old map (logged once, in the status, poses go on); a later
    SIGHUP with MongoDB back recovers."""
    world = world_map()
    coll = own_mongo_server.client()["rfkon"][COLLECTIONS["wifi"]]
    others = [i for i in range(world.n_landmarks) if i != HELD_OUT]
    coll.insert_many(survey_documents(world, others, "first"))
    uri = own_mongo_server.uri.rstrip("/") + "/?serverSelectionTimeoutMS=1000"
    # no timed retries: only SIGHUP reloads, so the recovery below is the SIGHUP's
    map_toml = f'mongo_uri = "{uri}"\nmongo_db = "rfkon"\nmap_id = "lab"\nreload_retry_s = 600'
    h = Harness(tmp_path, mosquitto, map_toml)
    notify = NotifySocket(tmp_path / "notify.sock")
    try:
        proc = h.start_daemon(notify)
        h.sub.wait_for(lambda: "READY=1" in notify.fields(), "READY=1")
        first = h.wait_status(lambda s: s["map_landmarks"] == 80, "started from the Mongo map")
        assert first["map_aps"] == 5 and first["inputs"]["map"] == "ok"
        h.sub.wait_for(lambda: len(h.poses()) >= 5, "poses")

        # a new position surveyed; SIGHUP: the map with it swapped in, the pose kept
        coll.insert_many(survey_documents(world, [HELD_OUT], "second"))
        stamp_swap = time.time()
        n_status, n_pose = len(h.statuses()), len(h.poses())
        proc.send_signal(signal.SIGHUP)
        swapped = h.wait_status(lambda s: s["counters"]["map_reloads"] == 1, "swap", n_status)
        assert swapped["map_landmarks"] == 81 and swapped["map_hash"] != first["map_hash"]
        moved = h.poses()
        k = next(
            i
            for i in range(max(n_pose, 1), len(moved))
            if moved[i]["stamp"] > stamp_swap
            and moved[i]["source"] == "filter"
            and moved[i]["matched_aps"] == 0
        )
        before, after = moved[k - 1], moved[k]
        assert math.hypot(after["x"] - before["x"], after["y"] - before["y"]) < 0.5

        # MongoDB down at SIGHUP (twice): the old map kept, logged once, shown; poses go on
        own_mongo_server.stop()
        for n in (1, 2):
            n_status = len(h.statuses())
            proc.send_signal(signal.SIGHUP)
            down = h.wait_status(
                lambda s, n=n: s["counters"]["map_reload_failures"] == n, "reload failed", n_status
            )
            assert down["inputs"]["map"] == "reload_failed"
            assert down["map_landmarks"] == 81 and down["map_hash"] == swapped["map_hash"]
        n_pose = len(h.poses())
        h.sub.wait_for(lambda: len(h.poses()) >= n_pose + 3, "poses while MongoDB is down")

        # MongoDB back; the next SIGHUP recovers (same content: no swap)
        own_mongo_server.start()
        n_status = len(h.statuses())
        proc.send_signal(signal.SIGHUP)
        back = h.wait_status(lambda s: s["inputs"]["map"] == "ok", "map back", n_status)
        assert back["counters"]["map_reloads"] == 1 and back["map_landmarks"] == 81
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        log_text = (tmp_path / "daemon0.log").read_text()
        assert log_text.count("map reload from") == 1, log_text
        assert "map reload works again" in log_text
    finally:
        coll.database.client.close()
        h.close()
        notify.close()
