"""``haskond view``: the pure view state, and the server against a real Mosquitto with real
HTTP event-stream clients (``docs/view.md``)."""

from __future__ import annotations

import base64
import http.client
import json
import math
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from realparts_mqtt import mosquitto, wait_for  # noqa: F401 - fixture

from haskond.config import parse_mqtt_url
from haskond.mqtt import MqttLink, Topics
from haskond.view.server import ViewServer, ViewSettings
from haskond.view.state import (
    CHI2_2D_95,
    FloorPlan,
    PoseFix,
    ViewState,
    aps_layer,
    ellipse_95,
    encode_event,
    parse_initialpose_request,
)

ROOT = Path(__file__).resolve().parent.parent


def pose_doc(robot: str, x: float, y: float, seq: int, **extra: Any) -> dict[str, Any]:
    doc = {
        "stamp": 1797292686.0 + seq,
        "robot": robot,
        "frame_id": "map",
        "x": x,
        "y": y,
        "theta": 0.5,
        "cov": [0.04, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.004],
        "converged": True,
        "lost": False,
        "localization": "converged",
        "scan_age_s": 0.25,
        "seq": seq,
    }
    doc.update(extra)
    return doc


def pose_bytes(robot: str, x: float, y: float, seq: int, **extra: Any) -> bytes:
    return json.dumps(pose_doc(robot, x, y, seq, **extra)).encode()


# ------------------------------------------------------------------------------ pure state


def test_ellipse_of_a_diagonal_covariance() -> None:
    a, b, angle = ellipse_95([4.0, 0, 0, 0, 1.0, 0, 0, 0, 0.1])
    assert a == pytest.approx(2.0 * math.sqrt(CHI2_2D_95))
    assert b == pytest.approx(math.sqrt(CHI2_2D_95))
    assert angle == pytest.approx(0.0)


def test_ellipse_of_a_correlated_covariance_is_along_the_diagonal() -> None:
    a, b, angle = ellipse_95([1.0, 0.9, 0, 0.9, 1.0, 0, 0, 0, 0.1])
    assert angle == pytest.approx(math.pi / 4)
    assert a**2 / CHI2_2D_95 == pytest.approx(1.9)
    assert b**2 / CHI2_2D_95 == pytest.approx(0.1)


def test_rows_of_two_robots_and_their_states() -> None:
    s = ViewState(trail_len=3)
    (ev,) = s.ingest("rfkon/robot1/pose", pose_bytes("robot1", 4.41, 1.24, 1), 10.0)
    assert ev[0] == "pose"
    row = ev[1]
    assert (row["id"], row["state"], row["x"], row["y"]) == ("robot1", "converged", 4.41, 1.24)
    assert row["theta_deg"] == pytest.approx(math.degrees(0.5))
    assert row["r95_m"] == pytest.approx(0.2 * math.sqrt(CHI2_2D_95))
    assert row["scan_age_s"] == 0.25
    s.ingest("rfkon/robot2/pose", pose_bytes("robot2", 1, 2, 1, localization="lost"), 10.1)
    assert s.robots["robot2"].colour != s.robots["robot1"].colour
    (ev,) = s.ingest("rfkon/robot2/status", b'{"state": "offline", "reason": "stopped"}', 11)
    assert ev[1]["state"] == "offline" and ev[1]["x"] == 1
    (ev,) = s.ingest("rfkon/robot1/pose", pose_bytes("robot1", 5, 1, 2, localization="global"), 12)
    assert ev[1]["state"] == "online"
    for i in range(3, 6):
        s.ingest("rfkon/robot1/pose", pose_bytes("robot1", i, 1, i), 12 + i)
    assert list(s.robots["robot1"].trail) == [(3, 1), (4, 1), (5, 1)]


def test_malformed_messages_are_counted_by_reason_and_never_raise() -> None:
    s = ViewState()
    bad = [
        ("rfkon/robot1/pose", b"\xff\xfe"),
        ("rfkon/robot1/pose", b"{not json"),
        ("rfkon/robot1/pose", b"[1, 2]"),
        ("rfkon/robot1/pose", b'{"x": "a", "y": 1, "theta": 0}'),
        ("rfkon/robot1/pose", json.dumps(pose_doc("r", 1, 1, 1, cov=[1, 2])).encode()),
        ("rfkon/robot1/pose", b'{"x": NaN, "y": 1, "theta": 0, "cov": []}'),
        ("rfkon/robot1/status", b'{"state": "sleeping"}'),
        ("rfkon/robot1/particles", b'{"x": [1, 2], "y": [1]}'),
        ("rfkon/a/b/pose", b"{}"),
        ("rfkon/robot1/pose", b" " * (2 << 20)),
    ]
    for topic, payload in bad:
        (ev,) = s.ingest(topic, payload, 1.0)
        assert ev[0] == "stats"
    st = s.stats()
    assert st["malformed"] == len(bad)
    assert st["by_reason"] == {
        "bad_field": 5,
        "bad_topic": 1,
        "not_json": 2,
        "not_object": 1,
        "too_large": 1,
    }
    assert "robot1" not in s.robots or s.robots["robot1"].pose is None
    assert st["last_error"].startswith("rfkon/robot1/pose: too_large")


def test_only_the_chosen_robots_are_kept() -> None:
    s = ViewState(robots=("robot2",))
    assert s.ingest("rfkon/robot1/pose", pose_bytes("robot1", 1, 1, 1), 0) == []
    assert s.ingest("rfkon/robot2/pose", pose_bytes("robot2", 1, 1, 1), 0)[0][0] == "pose"
    assert list(s.robots) == ["robot2"] and s.stats()["ignored"] == 1


def test_snapshot_has_every_robot_with_trail_and_particles() -> None:
    s = ViewState()
    s.ingest("rfkon/robot1/pose", pose_bytes("robot1", 1, 2, 1), 0)
    s.ingest("rfkon/robot1/pose", pose_bytes("robot1", 2, 2, 2), 0)
    s.ingest("rfkon/robot2/pose", pose_bytes("robot2", 7, 7, 1), 0)
    s.ingest("rfkon/robot1/particles", b'{"x": [1.0, 1.5], "y": [2.0, 2.5], "w": [0.5, 0.5]}', 0)
    name, snap = s.snapshot()
    assert name == "snapshot"
    rows = {r["id"]: r for r in snap["robots"]}
    assert rows["robot1"]["trail"] == [[1, 2], [2, 2]] and rows["robot1"]["x"] == 2
    assert rows["robot1"]["particles"] == {"x": [1.0, 1.5], "y": [2.0, 2.5]}
    assert rows["robot2"]["y"] == 7


def test_replay_truth_is_in_the_row() -> None:
    s = ViewState()
    fix = PoseFix(5.0, 1.0, 1.0, 0.0, (0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01), "global", None, 1,
                  truth=(1.3, 1.4, 0.0))  # fmt: skip
    (ev,) = s.add_pose("replay", fix, 0.0)
    assert ev[1]["truth"]["error_m"] == pytest.approx(0.5)
    assert list(s.robots["replay"].truth_trail) == [(1.3, 1.4)]


def test_event_encoding_is_one_data_line() -> None:
    raw = encode_event(("pose", {"id": "a\nb", "x": 1.5}))
    assert raw == b'event: pose\ndata: {"id":"a\\nb","x":1.5}\n\n'


def test_floorplan_registration_round_trip() -> None:
    plan = FloorPlan.from_doc({"image": "plan.png", "px_per_m": 50, "origin_px": [20, 520]})
    assert plan.to_metres(20 + 50 * 2.5, 520 - 50 * 4.0) == pytest.approx((2.5, 4.0))
    for bad in ({"image": "plan.exe", "px_per_m": 1, "origin_px": [0, 0]},
                {"image": "p.png", "px_per_m": 0, "origin_px": [0, 0]},
                {"image": "p.png", "px_per_m": 5, "origin_px": [0]}):  # fmt: skip
        with pytest.raises(ValueError, match="floorplan"):
            FloorPlan.from_doc(bad)


def test_aps_layer_takes_the_located_aps() -> None:
    doc = {
        "format": "rfkon-aps",
        "aps": [
            {"bssid": "02:00:00:00:00:0a", "status": "ok", "x_m": 4.0, "y_m": 2.5,
             "sigma_pos_m": 0.07},
            {"bssid": "02:00:00:00:00:0b", "status": "unidentifiable"},
        ],
    }  # fmt: skip
    assert aps_layer(doc) == [{"bssid": "02:00:00:00:00:0a", "x": 4.0, "y": 2.5, "sigma_m": 0.07}]
    with pytest.raises(ValueError, match="rfkon-aps"):
        aps_layer({"format": "rfkon-radiomap"})


def test_initialpose_request_is_validated() -> None:
    req = parse_initialpose_request(b'{"robot": "robot1", "x": 1, "y": 2, "theta": 7}', {"robot1"})
    assert req.robot == "robot1"
    assert req.payload["theta"] == pytest.approx(7 - 2 * math.pi)
    with pytest.raises(ValueError, match="unknown robot"):
        parse_initialpose_request(b'{"robot": "robot9", "x": 1, "y": 2, "theta": 0}', {"robot1"})
    with pytest.raises(ValueError, match="'x'"):
        parse_initialpose_request(b'{"robot": "robot1", "y": 2, "theta": 0}', {"robot1"})


# ------------------------------------------------------------------------------ the server


class EventStream:
    """An HTTP client of ``/events`` collecting ``(event, data)`` in a thread."""

    def __init__(self, port: int, *, read: bool = True, auth: str | None = None,
                 rcvbuf: int | None = None) -> None:  # fmt: skip
        self.events: list[tuple[str, Any]] = []
        self.closed = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        head = "GET /events HTTP/1.1\r\nHost: x\r\n"
        if auth:
            head += f"Authorization: Basic {base64.b64encode(auth.encode()).decode()}\r\n"
        self.sock.sendall((head + "\r\n").encode())
        self.status = b""
        if read:
            threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        f = self.sock.makefile("rb")
        try:
            self.status = f.readline()
            while f.readline() not in (b"\r\n", b""):
                pass
            name = ""
            for line in f:
                if line.startswith(b"event: "):
                    name = line[7:].strip().decode()
                elif line.startswith(b"data: "):
                    self.events.append((name, json.loads(line[6:])))
        except (OSError, ValueError):
            pass
        finally:
            self.closed.set()

    def named(self, name: str) -> list[Any]:
        return [d for n, d in list(self.events) if n == name]

    def poses(self, robot: str | None = None) -> list[dict[str, Any]]:
        return [d for d in self.named("pose") if robot is None or d["id"] == robot]

    def close(self) -> None:
        self.sock.close()


class Publisher:
    def __init__(self, port: int) -> None:
        self.client = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()

    def pose(self, robot: str, x: float, y: float, seq: int) -> None:
        self.client.publish(
            f"rfkon/{robot}/pose", pose_bytes(robot, x, y, seq), qos=1
        ).wait_for_publish(5)

    def raw(self, topic: str, payload: bytes) -> None:
        self.client.publish(topic, payload, qos=1).wait_for_publish(5)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def start_view(url: str | None, **settings: Any) -> ViewServer:
    server = ViewServer(ViewSettings(port=0, **settings), ViewState(trail_len=50))
    if url is not None:
        server.link = MqttLink(
            parse_mqtt_url(url),
            client_id=f"view-test-{id(server)}",
            reconnect_min_s=0.1,
            reconnect_max_s=0.5,
            subscriptions=tuple(
                (t, q) for t, q in ((Topics.of("+").pose, 0), (Topics.of("+").status, 1))
            ),
            on_message=server.on_mqtt,
        )
    return server.start()


def wait_subscribed(server: ViewServer) -> None:
    """Until the pump has (re)subscribed after the link's latest connect."""
    link = server.link
    wait_for(lambda: link.connected and link._served == link._generation, "the subscriptions")


@pytest.fixture
def view(mosquitto: Any) -> Iterator[tuple[ViewServer, Any]]:  # noqa: F811
    server = start_view(mosquitto.url, allow_initialpose=True)
    wait_subscribed(server)
    try:
        yield server, mosquitto
    finally:
        server.stop()


def port_of(server: ViewServer) -> int:
    return int(server.httpd.server_address[1])


def test_poses_of_two_robots_arrive_in_order(view: tuple[ViewServer, Any]) -> None:
    server, broker = view
    stream = EventStream(port_of(server))
    wait_for(lambda: stream.named("snapshot"), "the snapshot")
    pub = Publisher(broker.port)
    try:
        for i in range(1, 21):
            pub.pose("robot1", 1.0 + 0.1 * i, 2.0, i)
            pub.pose("robot2", 8.0, 0.2 * i, i)
        wait_for(lambda: len(stream.poses()) >= 40, "40 poses on the stream")
    finally:
        pub.close()
        stream.close()
    assert stream.status.startswith(b"HTTP/1.1 200")
    assert [p["seq"] for p in stream.poses("robot1")] == list(range(1, 21))
    assert [p["seq"] for p in stream.poses("robot2")] == list(range(1, 21))
    last = stream.poses("robot1")[-1]
    assert (last["x"], last["y"], last["state"]) == (pytest.approx(3.0), 2.0, "converged")


def test_a_late_page_gets_every_robot_first(view: tuple[ViewServer, Any]) -> None:
    server, broker = view
    pub = Publisher(broker.port)
    pub.pose("robot1", 1.5, 2.5, 1)
    pub.pose("robot2", 6.5, 7.5, 1)
    pub.pose("robot1", 1.75, 2.5, 2)
    pub.close()
    wait_for(lambda: server.hub.stats_dict()["robots"] == 2 and
             server.hub.state.robots["robot1"].poses == 2, "both robots at the server")  # fmt: skip
    stream = EventStream(port_of(server))
    try:
        (snap,) = wait_for(lambda: stream.named("snapshot"), "the snapshot")
    finally:
        stream.close()
    rows = {r["id"]: r for r in snap["robots"]}
    assert (rows["robot1"]["x"], rows["robot2"]["y"]) == (1.75, 7.5)
    assert rows["robot1"]["trail"] == [[1.5, 2.5], [1.75, 2.5]]
    assert stream.events[0][0] == "snapshot"


def test_bad_payloads_are_counted_and_shown(view: tuple[ViewServer, Any]) -> None:
    server, broker = view
    stream = EventStream(port_of(server))
    pub = Publisher(broker.port)
    try:
        pub.raw("rfkon/robot1/pose", b"garbage")
        pub.raw("rfkon/robot1/pose", b'{"x": 1}')
        pub.raw("rfkon/robot1/status", b"[]")
        pub.pose("robot1", 3.0, 4.0, 1)
        stats = wait_for(
            lambda: [s for s in stream.named("stats") if s["malformed"] == 3], "stats with 3 bad"
        )[-1]
        wait_for(lambda: stream.poses("robot1"), "the good pose after the bad ones")
    finally:
        pub.close()
        stream.close()
    assert stats["by_reason"] == {"bad_field": 1, "not_json": 1, "not_object": 1}
    assert stats["last_error"].startswith("rfkon/robot1/status")
    assert stats["mqtt_connected"] is True


def test_the_view_survives_a_broker_restart(view: tuple[ViewServer, Any]) -> None:
    server, broker = view
    stream = EventStream(port_of(server))
    pub = Publisher(broker.port)
    pub.pose("robot1", 1.0, 1.0, 1)
    wait_for(lambda: stream.poses("robot1"), "a pose before the restart")
    pub.close()
    broker.stop()
    wait_for(lambda: any(s["mqtt_connected"] is False for s in stream.named("stats")),
             "the page told that MQTT is down")  # fmt: skip
    broker.start()
    wait_for(lambda: any(s["mqtt_connected"] for s in stream.named("stats")[-1:]),
             "the page told that MQTT is back")  # fmt: skip
    wait_subscribed(server)
    pub = Publisher(broker.port)
    try:
        pub.pose("robot1", 2.0, 2.0, 2)
        wait_for(lambda: stream.poses("robot1")[-1]["seq"] == 2, "a pose after the restart")
    finally:
        pub.close()
        stream.close()
    assert server.link.snapshot().connects >= 2


def test_twenty_pages_and_a_stalled_one_does_not_hold_up_the_others(mosquitto: Any) -> None:  # noqa: F811
    """A page that stops reading is dropped once its bounded queue is full; the 19 others
    get every pose in order, and no MQTT message is lost at the server."""
    server = start_view(mosquitto.url, client_queue=8)  # queued writes (batches) per client
    wait_subscribed(server)
    stalled = EventStream(port_of(server), read=False, rcvbuf=4096)
    pages = [EventStream(port_of(server)) for _ in range(19)]
    wait_for(lambda: server.hub.n_clients == 20, "20 clients")
    pub = Publisher(mosquitto.port)
    n = 3000  # the stalled page holds ~64 kB of socket buffers + 8 batches, far fewer
    try:
        for first in range(1, n + 1, 100):
            for i in range(first, first + 100):
                pub.client.publish("rfkon/robot1/pose", pose_bytes("robot1", 1, 1, i))
            # the readers keep up (the stalled one does not): paced by what they received
            last = first + 99
            wait_for(lambda k=last: all(p.poses() and p.poses()[-1]["seq"] == k for p in pages),
                     f"pose {last} on all 19 reading pages")  # fmt: skip
    finally:
        pub.close()
        for p in [stalled, *pages]:
            p.close()
        server.stop()
    st = server.hub.stats_dict()
    assert st["clients_dropped"] == 1
    assert st["inbox_dropped"] == 0
    for p in pages:  # every reading page saw every pose, in order
        assert [d["seq"] for d in p.poses()] == list(range(1, n + 1))


def test_initial_pose_is_published_only_when_allowed(view: tuple[ViewServer, Any]) -> None:
    server, broker = view
    got: list[bytes] = []
    sub = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
    sub.on_message = lambda c, u, m: got.append(bytes(m.payload))
    sub.connect("127.0.0.1", broker.port)
    sub.subscribe("rfkon/robot1/initialpose", 1)
    sub.loop_start()
    pub = Publisher(broker.port)
    pub.pose("robot1", 1.0, 1.0, 1)
    pub.close()
    wait_for(lambda: "robot1" in server.hub.state.robots, "robot1 known")
    body = json.dumps({"robot": "robot1", "x": 2.4, "y": 3.6, "theta": 0.5})

    def post(headers: dict[str, str]) -> tuple[int, str]:
        c = http.client.HTTPConnection("127.0.0.1", port_of(server), timeout=10)
        c.request("POST", "/initialpose", body=body, headers=headers)
        try:
            r = c.getresponse()
            return r.status, r.read().decode()
        finally:
            c.close()

    try:
        assert post({"Content-Type": "application/json"})[0] == 403  # no X-Rfkon-View
        assert post({"X-Rfkon-View": "1"}) == (200, "published\n")
        wait_for(lambda: got, "the initial pose on MQTT")
        server.settings.allow_initialpose = False
        status, text = post({"X-Rfkon-View": "1"})
    finally:
        sub.disconnect()
        sub.loop_stop()
    assert json.loads(got[0]) == {"x": 2.4, "y": 3.6, "theta": 0.5}
    assert status == 403 and "--allow-initialpose" in text


def test_password_protects_every_url() -> None:
    server = start_view(None, password="s3cret")
    try:
        c = http.client.HTTPConnection("127.0.0.1", port_of(server), timeout=10)
        c.request("GET", "/")
        r = c.getresponse()
        r.read()
        c.close()
        assert r.status == 401 and "Basic" in r.headers["WWW-Authenticate"]
        denied = EventStream(port_of(server), auth="view:wrong")
        wait_for(lambda: denied.status, "the refused stream's status")
        assert denied.status.startswith(b"HTTP/1.1 401")
        denied.close()
        ok = EventStream(port_of(server), auth="anyone:s3cret")
        wait_for(lambda: ok.named("snapshot"), "the snapshot with the password")
        ok.close()
    finally:
        server.stop()


def test_the_page_files_come_from_the_package_and_name_no_other_host() -> None:
    server = start_view(None)
    try:
        files = (("/", "text/html"), ("/view.js", "text/javascript"), ("/view.css", "text/css"))
        for path, ctype in (*files, ("/map.json", "application/json")):
            c = http.client.HTTPConnection("127.0.0.1", port_of(server), timeout=10)
            c.request("GET", path)
            r = c.getresponse()
            text = r.read().decode()
            c.close()
            assert r.status == 200 and r.headers["Content-Type"].startswith(ctype)
            assert "http://" not in text and "https://" not in text and "//cdn" not in text
    finally:
        server.stop()


# ------------------------------------------------------------------------------ the command


class ViewProc:
    """``python -m haskond view ...``; its URL from stderr."""

    def __init__(self, args: list[str], tmp: Path) -> None:
        import subprocess
        import sys

        self.err = tmp / "view.err"
        self.fh = open(self.err, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "haskond", "view", *args],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self.fh)  # fmt: skip

    def url(self) -> str:
        import re

        def found() -> str | None:
            text = self.err.read_text()
            assert self.proc.poll() is None, text
            m = re.search(r"the view is at (http://\S+/)", text)
            return m.group(1) if m else None

        return str(wait_for(found, "the view's URL"))

    def stop(self) -> int:
        self.proc.terminate()
        code = self.proc.wait(10)
        self.fh.close()
        return code


def _get(url: str) -> bytes:
    import urllib.request

    with urllib.request.urlopen(url, timeout=10) as resp:
        return bytes(resp.read())


MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"
PNG_1X1 = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg=="
)


def test_view_serves_map_aps_and_floorplan(mosquitto: Any, tmp_path: Path) -> None:  # noqa: F811
    aps = {"format": "rfkon-aps", "version": 1,
           "aps": [{"bssid": "02:00:00:00:00:01", "status": "ok", "x_m": 1.0, "y_m": 9.0,
                    "sigma_pos_m": 0.2}]}  # fmt: skip
    (tmp_path / "aps.json").write_text(json.dumps(aps))
    (tmp_path / "plan.png").write_bytes(PNG_1X1)
    (tmp_path / "plan.json").write_text(
        json.dumps({"image": "plan.png", "px_per_m": 40, "origin_px": [10, 410]})
    )
    p = ViewProc(["--mqtt", mosquitto.url, "--map", str(MAP), "--aps", str(tmp_path / "aps.json"),
                  "--floorplan", str(tmp_path / "plan.json"), "--listen", "127.0.0.1:0"],
                 tmp_path)  # fmt: skip
    try:
        url = p.url()
        layer = json.loads(_get(url + "map.json"))
        image = _get(url + "floorplan")
    finally:
        assert p.stop() == 0
    assert layer["bounds"] == [0.0, 0.0, 10.0, 10.0] and len(layer["landmarks"]) == 81
    assert layer["aps"] == [{"bssid": "02:00:00:00:00:01", "x": 1.0, "y": 9.0, "sigma_m": 0.2}]
    assert layer["floorplan"] == {"url": "/floorplan", "px_per_m": 40.0, "origin_px": [10.0, 410.0]}
    assert image == PNG_1X1
    assert layer["allow_initialpose"] is False


def test_view_map_from_mongo(mosquitto: Any, mongo_server: Any, mongo_db: str,  # noqa: F811
                             tmp_path: Path) -> None:  # fmt: skip
    from test_mapstore import COLL, insert_survey, survey

    from haskond.mapstore import load_radio_map

    with mongo_server.client() as client:
        insert_survey(client[mongo_db][COLL], *survey(3))
    want = load_radio_map(mongo_server.uri, mongo_db)
    p = ViewProc(["--mqtt", mosquitto.url, "--mongo", mongo_server.uri, "--db", mongo_db,
                  "--listen", "127.0.0.1:0"], tmp_path)  # fmt: skip
    try:
        layer = json.loads(_get(p.url() + "map.json"))
    finally:
        p.stop()
    assert layer["landmarks"] == [[round(x, 4), round(y, 4)] for x, y in want.positions.tolist()]
    assert layer["bounds"] == list(want.bounds)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "nowhere"], "--listen: expected HOST:PORT, got 'nowhere'"),
        (["--aps", str(MAP)], "not an AP file of `konsens aps estimate`"),
        (["--floorplan", str(MAP)], "floorplan.image must be a file name"),
        (["--map", "/nonexistent.json"], "/nonexistent.json: cannot read"),
        (["--tls-key", str(MAP)], "--tls-key needs --tls-cert"),
        (["--listen", "192.0.2.1:8080"], "cannot listen on 192.0.2.1:8080"),
        (["--floorplan", "@deep"], "cannot read: not JSON: nested too deeply"),
        (["--aps", "@deep"], "cannot read: not JSON: nested too deeply"),
        (["--floorplan", "@huge"], "cannot read: not JSON: Exceeds the limit"),
        (["--floorplan", "@inf"], "'px_per_m' must be a finite number"),
    ],
)
def test_bad_flags_are_one_line_errors(args: list[str], message: str, tmp_path: Path) -> None:
    hostile = {  # files an attacker or an unlucky export could hand the view
        "@deep": "[" * 100_000,
        "@huge": '{"image": "plan.png", "px_per_m": ' + "9" * 5000 + "}",
        "@inf": '{"image": "plan.png", "px_per_m": 1e400}',
    }
    args = list(args)
    for i, a in enumerate(args):
        if a in hostile:
            args[i] = str(tmp_path / "hostile.json")
            Path(args[i]).write_text(hostile[a])
    import subprocess
    import sys

    res = subprocess.run(
        [sys.executable, "-m", "haskond", "view", "--mqtt", "mqtt://127.0.0.1:1", *args],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("haskond view: error: "), res.stderr
    assert message in lines[0]


def test_https_with_a_password(tmp_path: Path) -> None:
    """``--tls-cert``/``--tls-key`` and ``--http-password-file`` together: the event stream
    over TLS with the password; without it, 401."""
    from realparts_konsens import client_context, make_cert

    cert, key = make_cert(tmp_path)
    server = start_view(None, password="pw", tls_cert=str(cert), tls_key=str(key))
    try:
        assert server.url.startswith("https://127.0.0.1:")
        ctx = client_context(cert)
        for auth, want in ((None, 401), ("u:pw", 200)):
            c = http.client.HTTPSConnection("127.0.0.1", port_of(server), timeout=10, context=ctx)
            headers = {} if auth is None else {
                "Authorization": "Basic " + base64.b64encode(auth.encode()).decode()}  # fmt: skip
            c.request("GET", "/stats.json", headers=headers)
            r = c.getresponse()
            body = r.read()
            c.close()
            assert r.status == want
        assert json.loads(body)["clients"] == 0
        plain = http.client.HTTPConnection("127.0.0.1", port_of(server), timeout=10)
        with pytest.raises((http.client.HTTPException, OSError)):  # no HTTP without TLS
            plain.request("GET", "/stats.json")
            plain.getresponse()
        plain.close()
    finally:
        server.stop()


def test_a_tls_page_that_reads_late_gets_every_pose_intact(tmp_path: Path) -> None:
    """The pump writes event streams without blocking: over TLS, a page whose socket is full
    (it has not read yet) keeps its backlog, and the retried writes deliver every pose
    once, in order and intact, when it reads (more bytes than the socket buffers hold)."""
    from realparts_konsens import client_context, make_cert

    cert, key = make_cert(tmp_path)
    server = start_view(None, tls_cert=str(cert), tls_key=str(key), client_queue=1000)
    raw = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    raw.connect(("127.0.0.1", port_of(server)))
    s = client_context(cert).wrap_socket(raw, server_hostname="127.0.0.1")
    n = 800  # 800 batches of ~0.5 kB: more than the kernel's buffers (64 kB each way, doubled)
    try:
        s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
        wait_for(lambda: server.hub.n_clients == 1, "the event stream")
        for i in range(1, n + 1):
            server.hub.add_pose("robot1", PoseFix.from_doc(pose_doc("robot1", 1.0, 2.0, i)), 0.0)
        assert server.hub.n_clients == 1  # behind, but not dropped
        f = s.makefile("rb")
        seqs: list[int] = []
        name = ""
        while len(seqs) < n:
            line = f.readline()
            assert line, "the stream ended early"
            if line.startswith(b"event: "):
                name = line[7:].strip().decode()
            elif line.startswith(b"data: ") and name == "pose":
                seqs.append(json.loads(line[6:])["seq"])
    finally:
        s.close()
        server.stop()
    assert seqs == list(range(1, n + 1))
    assert server.hub.stats_dict()["clients_dropped"] == 0
