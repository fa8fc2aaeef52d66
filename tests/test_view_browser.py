"""The view's page in a real headless Chromium (Debian package ``chromium``): the legend
rows, the robot drawn at its pixel (read back from the canvas and from a screenshot), and
the demo replay's screenshot (``RFKON_VIEW_SCREENSHOT=docs/img/view-demo.png`` keeps it:
that is how the README's picture is made)."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from realparts_chromium import Browser, needs_chromium, png_pixel
from realparts_mqtt import mosquitto, wait_for  # noqa: F401 - fixture

ROOT = Path(__file__).resolve().parent.parent
MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"
DEMO = ROOT / "tests" / "data" / "sessions" / "demo.jsonl"

pytestmark = needs_chromium


class Proc:
    """A ``python -m haskond ...`` whose stderr names the view's URL."""

    def __init__(self, args: list[str], tmp: Path) -> None:
        self.err_path = tmp / "stderr.txt"
        self.err = open(self.err_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "haskond", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self.err,
            cwd=tmp,
        )

    def text(self) -> str:
        return self.err_path.read_text(errors="replace")

    def url(self) -> str:
        def found() -> str | None:
            assert self.proc.poll() is None, self.text()
            m = re.search(r"the view is at (http://\S+/)", self.text())
            return m.group(1) if m else None

        return str(wait_for(found, "the view's URL"))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.err.close()
        return self.proc.returncode


def pose(robot: str, x: float, y: float, theta: float, seq: int) -> bytes:
    return json.dumps(
        {"stamp": 1e9 + seq, "robot": robot, "frame_id": "map", "x": x, "y": y,
         "theta": theta, "cov": [0.02, 0, 0, 0, 0.02, 0, 0, 0, 0.01], "converged": True,
         "lost": False, "localization": "converged", "scan_age_s": 0.4, "seq": seq}
    ).encode()  # fmt: skip


def hex_rgb(colour: str) -> tuple[int, int, int]:
    return int(colour[1:3], 16), int(colour[3:5], 16), int(colour[5:7], 16)


def close_to(a: tuple[int, ...], b: tuple[int, ...], tol: int = 8) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def robot_pixel(b: Browser, robot: str) -> dict[str, Any]:
    """Where the page says ``robot`` is (from the canvas's published transform and the
    legend's numbers), and the canvas pixel read back there."""
    js = f"""(() => {{
      const c = document.getElementById('map');
      const tr = document.getElementById('row-{robot}');
      const x = Number(tr.querySelector('.c-x').textContent);
      const y = Number(tr.querySelector('.c-y').textContent);
      const row = window.rfkonView.robots.get('{robot}').row;
      const s = Number(c.dataset.scale);
      const u0 = Number(c.dataset.originU), v0 = Number(c.dataset.originV);
      const u = Math.round(u0 + row.x * s), v = Math.round(v0 - row.y * s);
      const dpr = c.width / c.clientWidth;
      const ctx = c.getContext('2d');
      const px = ctx.getImageData(Math.round(u * dpr), Math.round(v * dpr), 1, 1).data;
      const r = c.getBoundingClientRect();
      return {{x, y, u, v, left: r.left, top: r.top, colour: tr.dataset.colour,
               state: tr.querySelector('.c-state').textContent,
               pixel: [px[0], px[1], px[2]]}};
    }})()"""
    return dict(b.evaluate(js))


@pytest.fixture
def view_proc(mosquitto: Any, tmp_path: Path) -> Iterator[tuple[Proc, Any]]:  # noqa: F811
    p = Proc(
        ["view", "--mqtt", mosquitto.url, "--map", str(MAP), "--listen", "127.0.0.1:0"], tmp_path
    )
    try:
        yield p, mosquitto
    finally:
        p.stop()


def test_legend_and_canvas_show_each_robot_where_it_is(view_proc: tuple[Proc, Any]) -> None:
    proc, broker = view_proc
    url = proc.url()
    pub = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
    pub.connect("127.0.0.1", broker.port)
    pub.loop_start()

    # robot1 before the page opens (the snapshot), robot2 after (the live stream)
    def robot1_known() -> bool:
        # published again until the view (a new process) has subscribed and got it
        pub.publish("rfkon/robot1/pose", pose("robot1", 2.4, 3.6, 0.0, 1), qos=1).wait_for_publish(
            5
        )
        return bool(json.loads(_get(url + "stats.json"))["robots"] == 1)

    wait_for(robot1_known, "robot1 at the view")
    b = Browser(url)
    try:
        b.wait_for(
            "document.querySelector('#row-robot1 .c-x')?.textContent === '2.40'", "robot1's row"
        )
        pub.publish(
            "rfkon/robot2/pose", pose("robot2", 7.5, 8.25, 1.5708, 1), qos=1
        ).wait_for_publish(5)
        b.wait_for(
            "document.querySelector('#row-robot2 .c-y')?.textContent === '8.25'", "robot2's row"
        )
        b.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        r1, r2 = robot_pixel(b, "robot1"), robot_pixel(b, "robot2")
        # idle (only the server's 2-s stats events arrive): no frame is drawn
        draws = b.evaluate("window.rfkonView.draws")
        b.wait_for("(() => { const s = window.rfkonView.stats; window.n = (window.n || 0) + 1;"
                   " return window.n > 25; })()", "a few seconds of an idle page")  # fmt: skip
        idle_draws = b.evaluate("window.rfkonView.draws") - draws
        # one pose: at most one more frame (redrawn at the pose rate)
        pub.publish(
            "rfkon/robot2/pose", pose("robot2", 7.5, 8.25, 1.5708, 2), qos=1
        ).wait_for_publish(5)
        b.wait_for("window.rfkonView.robots.get('robot2').row.seq === 2", "robot2's second pose")
        b.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        pose_draws = b.evaluate("window.rfkonView.draws") - draws
        shot = b.screenshot()
        theta2 = b.evaluate("document.querySelector('#row-robot2 .c-theta').textContent")
        empty = b.evaluate(
            "(() => { const c = document.getElementById('map'); const s = Number(c.dataset.scale);"
            " const u = Number(c.dataset.originU) + 5 * s, v = Number(c.dataset.originV) - 9.5 * s;"
            " return Array.from(c.getContext('2d').getImageData(u, v, 1, 1).data).slice(0, 3); })()"
        )
    finally:
        b.close()
        pub.disconnect()
        pub.loop_stop()
    assert idle_draws == 0 and pose_draws == 1
    assert (r1["x"], r1["y"], r1["state"]) == (2.4, 3.6, "converged")
    assert (r2["x"], r2["y"], theta2) == (7.5, 8.25, "90.0")
    assert r1["colour"] != r2["colour"]
    for r in (r1, r2):
        want = hex_rgb(r["colour"])
        assert close_to(tuple(r["pixel"]), want), (r, "canvas pixel")
        seen = png_pixel(shot, round(r["left"] + r["u"]), round(r["top"] + r["v"]))
        assert close_to(seen, want), (r, "screenshot pixel", seen)
    # the map's bounds are 10 x 10 m: robot1 at (2.4, 3.6) is left of and below robot2
    assert r1["u"] < r2["u"] and r1["v"] > r2["v"]
    assert not close_to(tuple(empty), hex_rgb(r1["colour"])) and not close_to(
        tuple(empty), hex_rgb(r2["colour"])
    )


def _get(url: str) -> bytes:
    import urllib.request

    with urllib.request.urlopen(url, timeout=10) as resp:
        return bytes(resp.read())


def test_demo_replay_in_the_view(tmp_path: Path) -> None:
    """``haskond replay demo --view``: the last pose and the truth in the legend, the robot
    at its pixel; the screenshot the README shows."""
    out = tmp_path / "poses.jsonl"
    proc = Proc(
        ["replay", str(DEMO), "--map", str(MAP), "--out", str(out), "--view", "--listen",
         "127.0.0.1:0"],
        tmp_path,
    )  # fmt: skip
    try:
        url = proc.url()
        wait_for(lambda: "replay done" in proc.text(), "the end of the replay")
        b = Browser(url)
        try:
            b.wait_for("document.querySelector('#row-replay .c-x') !== null", "the replay's row")
            b.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
            r = robot_pixel(b, "replay")
            err = b.evaluate("document.querySelector('#row-replay .c-err').textContent")
            n_particles = b.evaluate("window.rfkonView.robots.get('replay').particles.x.length")
            shot = b.screenshot()
        finally:
            b.close()
    finally:
        proc.stop()
    assert n_particles == 250  # every 4th of the 1000 particles (at most 300)
    last = json.loads(out.read_text().splitlines()[-1])
    assert (r["x"], r["y"]) == (round(last["x"], 2), round(last["y"], 2))
    truth = last["truth"]
    assert float(err) == pytest.approx(
        ((last["x"] - truth["x"]) ** 2 + (last["y"] - truth["y"]) ** 2) ** 0.5, abs=0.006
    )
    want = hex_rgb(r["colour"])
    assert close_to(tuple(r["pixel"]), want)
    assert close_to(png_pixel(shot, round(r["left"] + r["u"]), round(r["top"] + r["v"])), want)
    keep = os.environ.get("RFKON_VIEW_SCREENSHOT")
    if keep:
        Path(keep).write_bytes(shot)


def test_initial_pose_tool_publishes_after_the_confirmation(
    mosquitto: Any,  # noqa: F811
    tmp_path: Path,
) -> None:
    """Click at a map point and drag towards +y: after the (accepted) confirmation the
    robot's initialpose topic gets that point and theta = 90 deg."""
    proc = Proc(
        ["view", "--mqtt", mosquitto.url, "--map", str(MAP), "--listen", "127.0.0.1:0",
         "--allow-initialpose"],
        tmp_path,
    )  # fmt: skip
    got: list[bytes] = []
    sub = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
    sub.on_message = lambda c, u, m: got.append(bytes(m.payload))
    sub.connect("127.0.0.1", mosquitto.port)
    sub.subscribe("rfkon/robot1/initialpose", 1)
    sub.loop_start()
    try:
        url = proc.url()

        def robot1_known() -> bool:
            sub.publish(
                "rfkon/robot1/pose", pose("robot1", 8.0, 8.0, 0.0, 1), qos=1
            ).wait_for_publish(5)
            return bool(json.loads(_get(url + "stats.json"))["robots"] == 1)

        wait_for(robot1_known, "robot1 at the view")
        b = Browser(url)
        try:
            b.wait_for("!document.getElementById('ip-tools').hidden", "the initial pose tool")
            b.evaluate("window.confirm = (text) => { window.confirmed = text; return true; }")
            b.evaluate("document.getElementById('ip-tool').click()")
            u, v, left, top = b.evaluate(
                "(() => { const p = window.rfkonView.toCanvas(2.4, 3.6);"
                " const r = document.getElementById('map').getBoundingClientRect();"
                " return [p[0], p[1], r.left, r.top]; })()"
            )
            x0, y0 = left + u, top + v
            for kind, y in (
                ("mousePressed", y0),
                ("mouseMoved", y0 - 30),
                ("mouseReleased", y0 - 60),
            ):
                b.call("Input.dispatchMouseEvent", type=kind, x=x0, y=y, button="left",
                       buttons=1 if kind != "mouseReleased" else 0, clickCount=1)  # fmt: skip
            confirmed = b.wait_for("window.confirmed", "the confirmation dialog")
        finally:
            b.close()
        wait_for(lambda: got, "the initial pose on MQTT")
    finally:
        sub.disconnect()
        sub.loop_stop()
        proc.stop()
    assert "robot1" in confirmed and "theta = 90 deg" in confirmed
    msg = json.loads(got[0])
    assert msg["x"] == pytest.approx(2.4, abs=0.05) and msg["y"] == pytest.approx(3.6, abs=0.05)
    assert msg["theta"] == pytest.approx(math.pi / 2, abs=0.02)


def test_the_page_reconnects_by_itself_after_a_server_restart(
    mosquitto: Any,  # noqa: F811
    tmp_path: Path,
) -> None:
    """The view stops: the page says so; the view starts again on the same port: the page
    reconnects (EventSource retry) and shows the robots without a reload."""
    port = _free_port()
    args = ["view", "--mqtt", mosquitto.url, "--map", str(MAP), "--listen", f"127.0.0.1:{port}"]
    pub = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
    pub.connect("127.0.0.1", mosquitto.port)
    pub.loop_start()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    proc = Proc(args, tmp_path / "a")
    b = None
    try:
        url = proc.url()
        b = Browser(url)
        b.wait_for("document.getElementById('conn').dataset.state === 'live'", "live")
        proc.stop()
        b.wait_for("document.getElementById('conn').dataset.state === 'reconnecting'",
                   "the page telling it lost the server")  # fmt: skip
        proc = Proc(args, tmp_path / "b")
        proc.url()

        def shown() -> bool:
            pub.publish(
                "rfkon/robot7/pose", pose("robot7", 5.0, 6.0, 0.0, 1), qos=1
            ).wait_for_publish(5)
            return bool(
                b.evaluate("document.querySelector('#row-robot7 .c-y')?.textContent === '6.00'")
            )

        wait_for(shown, "robot7 on the reconnected page")
        state = b.evaluate("document.getElementById('conn').dataset.state")
    finally:
        if b is not None:
            b.close()
        pub.disconnect()
        pub.loop_stop()
        proc.stop()
    assert state == "live"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
