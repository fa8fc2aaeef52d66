"""CPU of the real ``haskond view`` process under a robot fleet's pose stream.

``python bench/view_load.py [--duration S] [--robots N] [--rate-hz R] [--clients K] [--json]``

Real parts: a Mosquitto (bench/livesim.py), the ``haskond view`` process with the demo map,
``--robots`` publishers at ``--rate-hz`` poses/s each (defaults: 5 robots at 10 poses/s) and
``--clients`` event-stream readers (default 2, reading everything as a browser does).
Figures: ``cpu_percent``, the view's own user + system time (``/proc/PID/stat``) over the
window in % of one core (target <= 1 %); ``events`` received per client; ``rss_mb``.
"""

from __future__ import annotations

import json
import math
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from bench.common import emit, machine, parser
from bench.live_load import cpu_s, rss_mb
from bench.livesim import Mosquitto

ROOT = Path(__file__).resolve().parent.parent
MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"


class Reader(threading.Thread):
    """An event-stream client counting ``pose`` events."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.sendall(b"GET /events HTTP/1.1\r\nHost: bench\r\n\r\n")
        self.poses = 0
        self.start()

    def run(self) -> None:
        try:
            for line in self.sock.makefile("rb"):
                if line == b"event: pose\n":
                    self.poses += 1
        except (OSError, ValueError):
            pass


def measure(duration_s: float, robots: int, rate_hz: float, clients: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        broker = Mosquitto(Path(tmp) / "broker").start()
        err = open(Path(tmp) / "view.err", "w+b")  # noqa: SIM115 - closed below
        view = subprocess.Popen(
            [sys.executable, "-m", "haskond", "view", "--mqtt", broker.url, "--map", str(MAP),
             "--listen", "127.0.0.1:0"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
        )  # fmt: skip
        try:
            port = 0
            end = time.monotonic() + 20
            while not port and time.monotonic() < end:
                m = re.search(rb"http://127\.0\.0\.1:(\d+)/", (Path(tmp) / "view.err").read_bytes())
                port = int(m.group(1)) if m else 0
                time.sleep(0.1)
            readers = [Reader(port) for _ in range(clients)]
            pub = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
            pub.connect("127.0.0.1", broker.port)
            pub.loop_start()
            time.sleep(1.0)  # the view subscribes

            def publish(seq: int, t: float) -> None:
                for r in range(robots):
                    x = 5 + 3 * math.cos(0.1 * t + r)
                    y = 5 + 3 * math.sin(0.1 * t + r)
                    doc = {
                        "stamp": time.time(), "robot": f"robot{r + 1}", "frame_id": "map",
                        "x": x, "y": y, "theta": 0.1 * t, "converged": True, "lost": False,
                        "cov": [0.02, 0.001, 0, 0.001, 0.03, 0, 0, 0, 0.01],
                        "localization": "converged", "n_particles": 1000, "ess": 600.0,
                        "cluster_weight": 0.9, "scan_age_s": 0.2, "odom_age_s": 0.01,
                        "dropped_frames": 0, "failed_scans": 0, "matched_aps": 5,
                        "source": "filter", "seq": seq,
                    }  # fmt: skip
                    pub.publish(f"rfkon/robot{r + 1}/pose", json.dumps(doc))

            period = 1.0 / rate_hz
            t0 = time.monotonic()
            seq = 0
            c0 = None
            w0 = 0.0
            warmup_s = 3.0
            while True:
                now = time.monotonic() - t0
                if c0 is None and now >= warmup_s:
                    c0, w0 = cpu_s(view.pid), time.monotonic()
                    p0 = [r.poses for r in readers]
                if now >= warmup_s + duration_s:
                    break
                seq += 1
                publish(seq, now)
                time.sleep(max(0.0, t0 + seq * period - time.monotonic()))
            c1, w1 = cpu_s(view.pid), time.monotonic()
            events = [r.poses - a for r, a in zip(readers, p0, strict=True)]
            rss = rss_mb(view.pid)
            pub.disconnect()
            pub.loop_stop()
            for r in readers:
                r.sock.close()
        finally:
            view.terminate()
            view.wait(10)
            err.close()
            broker.stop()
    return {
        "cpu_percent": 100.0 * (c1 - c0) / (w1 - w0),
        "events_per_client": events,
        "expected_per_client": round(robots * rate_hz * (w1 - w0)),
        "rss_mb": rss,
        "params": {
            "duration_s": duration_s,
            "robots": robots,
            "rate_hz": rate_hz,
            "clients": clients,
        },
        "machine": machine(),
    }


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds (60)")
    p.add_argument("--robots", type=int, default=5)
    p.add_argument("--rate-hz", type=float, default=10.0, help="poses/s of each robot (10)")
    p.add_argument("--clients", type=int, default=2)
    args = p.parse_args(argv)
    r = measure(args.duration, args.robots, args.rate_hz, args.clients)
    text = (
        f"haskond view, {args.robots} robots x {args.rate_hz:g} poses/s, {args.clients} clients, "
        f"{args.duration:g} s:\n"
        f"  CPU     {r['cpu_percent']:.2f} % of one core (target <= 1 %)\n"
        f"  events  {r['events_per_client']} per client (published {r['expected_per_client']})\n"
        f"  RSS     {r['rss_mb']:.1f} MB"
    )
    emit(r, args.json, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
