"""Inbound MQTT against the real daemon: one message must never stop a robot.

The real ``haskond run`` process (a pty DSK, a real Mosquitto), as the e2e test starts it.
Each hostile ``initialpose`` payload is published *retained*, so it arrives at every
subscribe: the daemon must count it as a rejection (visible in the status), keep
publishing poses, and start again after a restart (no crash loop under systemd). A retained
*valid* initial pose is an operator's one-time command: applied once, never again on a
restart or a broker reconnect (``docs/mqtt.md``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from realparts_mqtt import Subscriber, mosquitto, wait_for  # noqa: F401 - fixture

from bench.livesim import Mosquitto, PtyDsk, mosquitto_path, simulate_laps, world_map

pytestmark = pytest.mark.timeout(150)
ROBOT = "inb"
TOPIC = f"rfkon/{ROBOT}/initialpose"
HASKOND = [sys.executable, "-m", "haskond"]

HOSTILE = {
    "huge_integer": b'{"x": 1' + b"0" * 400 + b', "y": 1, "theta": 0}',
    "deep_nesting": b"[" * 50_000,
    "cov_1e300": b'{"x": 1, "y": 1, "theta": 0, "cov": [1e300,0,0, 0,1e300,0, 0,0,1e300]}',
    "not_utf8": b'\xff\xfe{"x": 1}',
    "lone_surrogate": b'{"x": 1, "y": 1, "theta": 0, "note": "\xed\xa0\x80"}',
    "nan": b'{"x": NaN, "y": 1, "theta": 0}',
    "oversized": b'{"x": 1, "y": 1, "theta": 0, "pad": "' + b"a" * 70_000 + b'"}',
    "cov_list_of_lists": b'{"x": 1, "y": 1, "theta": 0, "cov": [[1,0,0],[0,1,0],[0,0,1]]}',
}


def write_config(work: Path) -> Path:
    path = work / "haskond.toml"
    path.write_text(
        f"""
[robot]
id = "{ROBOT}"
[serial]
port = "{work / "dsk"}"
[wifi]
iface = ""
[map]
file = "{work / "map.json"}"
[filter]
particles = 200
publish = "predict"
[mqtt]
status_interval_s = 0.2
reconnect_min_s = 0.1
reconnect_max_s = 0.3
pose_rate_hz = 20.0
[state]
dir = "{work / "state"}"
persist_interval_s = 0.2
"""
    )
    return path


class Robot:
    """A pty DSK driving laps, a config, and the daemon processes started on them."""

    def __init__(self, work: Path, broker: Mosquitto) -> None:
        self.work = work
        self.broker = broker
        world_map().save(work / "map.json")
        self.config = write_config(work)
        self.dsk = PtyDsk(work / "dsk", simulate_laps(300.0, speed_mps=0.5))
        self.dsk.start(time.monotonic())
        self.sub = Subscriber(broker.port, [f"rfkon/{ROBOT}/#"])
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self) -> subprocess.Popen[bytes]:
        log = self.work / f"daemon{len(self.procs)}.log"
        with open(log, "wb") as err:
            proc = subprocess.Popen(
                [*HASKOND, "run", "--config", str(self.config), "--mqtt", self.broker.url],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
            )
        self.procs.append(proc)
        return proc

    def log_text(self, k: int) -> str:
        return (self.work / f"daemon{k}.log").read_text(errors="replace")

    def status_of(self, proc_index: int, pred: Any, what: str) -> dict[str, Any]:
        """The first ``online`` status of daemon ``proc_index`` (its own ``pid`` counter
        view: statuses after its start) that satisfies ``pred``; fails if it exits."""
        proc = self.procs[proc_index]

        def find() -> dict[str, Any] | None:
            assert proc.poll() is None, f"daemon exited {proc.returncode}: " + self.log_text(
                proc_index
            )
            for s in self.sub.json_of("/status")[self._seen_at_start[proc_index] :]:
                if s["state"] == "online" and pred(s):
                    return s
            return None

        got: dict[str, Any] = wait_for(find, what, 30.0)
        return got

    def run(self) -> subprocess.Popen[bytes]:
        """Start a daemon; its statuses are those after this call."""
        self._seen_at_start = getattr(self, "_seen_at_start", [])
        self._seen_at_start.append(len(self.sub.json_of("/status")))
        return self.start()

    def poses_after(self, n: int) -> list[dict[str, Any]]:
        return self.sub.json_of("/pose")[n:]

    def stop(self, proc: subprocess.Popen[bytes]) -> int:
        proc.send_signal(signal.SIGTERM)
        return proc.wait(timeout=15)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        self.sub.close()
        self.dsk.stop()


def publish_retained(port: int, payload: bytes) -> None:
    sender = Subscriber(port, [])
    try:
        wait_for(lambda: sender.connects, "the sender connected")
        info = sender.client.publish(TOPIC, payload, qos=1, retain=True)
        info.wait_for_publish(10.0)
        assert info.is_published()
    finally:
        sender.close()


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_retained_initial_pose_is_a_counted_rejection(
    name: str,
    tmp_path: Path,
    mosquitto: Mosquitto,  # noqa: F811
) -> None:
    publish_retained(mosquitto.port, HOSTILE[name])
    robot = Robot(tmp_path, mosquitto)
    try:
        for k in (0, 1):  # the second start: a restart must not crash-loop on the retained
            proc = robot.run()
            st = robot.status_of(
                k, lambda s: s["counters"]["initialposes_rejected"] == 1, "the rejection counted"
            )
            assert st["counters"]["initialposes"] == 0
            n = len(robot.sub.json_of("/pose"))
            wait_for(lambda n=n: len(robot.poses_after(n)) >= 3, "poses after the rejection")
            assert proc.poll() is None
            assert robot.stop(proc) == 0
            text = robot.log_text(k)
            assert text.count("initial pose rejected:") == 1, text
            assert "Traceback" not in text, text
    finally:
        robot.close()


def test_a_flood_of_bad_initial_poses_is_counted_and_logged_rate_limited(
    tmp_path: Path,
    mosquitto: Mosquitto,  # noqa: F811
) -> None:
    robot = Robot(tmp_path, mosquitto)
    try:
        proc = robot.run()
        robot.status_of(0, lambda s: s["inputs"]["mqtt"] == "ok", "the daemon online")
        for k in range(50):
            robot.sub.client.publish(TOPIC, b'{"x": %d}' % k, qos=1)
        robot.status_of(
            0, lambda s: s["counters"]["initialposes_rejected"] == 50, "all 50 rejections counted"
        )
        assert robot.stop(proc) == 0
        assert 1 <= robot.log_text(0).count("initial pose rejected:") < 5
    finally:
        robot.close()


def test_retained_valid_initial_pose_is_applied_once_not_at_restart_or_reconnect(
    tmp_path: Path,
) -> None:
    if mosquitto_path() is None:
        pytest.skip("mosquitto not installed (apt-get install mosquitto)")
    store = tmp_path / "broker-db"
    store.mkdir()
    # persistence on: the retained pose survives a broker restart, which is the reconnect
    broker = Mosquitto(
        tmp_path / "broker", extra_conf=f"persistence true\npersistence_location {store}/\n"
    ).start()
    robot = Robot(tmp_path, broker)
    pose = {"x": 7.0, "y": 8.0, "theta": 1.0, "cov": [0.04, 0, 0, 0, 0.04, 0, 0, 0, 0.01]}
    try:
        publish_retained(broker.port, json.dumps(pose).encode())  # while the robot is down
        proc = robot.run()
        robot.status_of(0, lambda s: s["counters"]["initialposes"] == 1, "applied once")
        # the broker restarts: the daemon reconnects, resubscribes, gets the retained copy
        broker.stop()
        broker.start()
        st = robot.status_of(
            0,
            lambda s: (
                s["counters"]["mqtt_connects"] == 2
                and s["counters"]["initialposes_retained_skipped"] == 1
            ),
            "the retained copy skipped after the reconnect",
        )
        assert st["counters"]["initialposes"] == 1
        assert robot.stop(proc) == 0
        # a restart: the saved pose is where it starts; the retained command is not re-run
        proc = robot.run()
        st = robot.status_of(
            1,
            lambda s: s["counters"]["initialposes_retained_skipped"] == 1,
            "the retained copy skipped after the restart",
        )
        assert st["counters"]["initialposes"] == 0
        assert st["started_from"].startswith("saved pose")
        # a new command, retained, while it runs: applied (live: not a stored copy)
        pose2 = dict(pose, x=3.0, y=2.0)
        publish_retained(broker.port, json.dumps(pose2).encode())
        robot.status_of(1, lambda s: s["counters"]["initialposes"] == 1, "the new pose applied")
        assert robot.stop(proc) == 0
    finally:
        robot.close()
        broker.stop()
