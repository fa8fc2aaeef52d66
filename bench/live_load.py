"""Load of the real ``haskond run`` process: CPU, memory, scan-to-subscriber latency.

``python bench/live_load.py [--duration S] [--particles N] [--json]``

Real parts (bench/livesim.py): the DSK simulator at 50 Hz on a pty, a fake ``iw`` returning a
scan of 30 APs (``bench.synthetic.grid_world(21, 30)``: 441 landmarks 0.5 m apart) every
``--scan-interval`` s, a real Mosquitto, a subscriber on ``rfkon/<robot>/pose``. Figures:

* ``cpu_percent``: the daemon's own user + system time (``/proc/PID/stat``; the fake iw
  children are not counted: a real ``iw`` is a C program) over the measured window, in % of
  one core;
* ``rss_mb``: the daemon's VmRSS at the start and the end of the window (``params`` also
  has it every 5 s, to see whether it is flat);
* ``latency_ms``: from the fake iw's exit (its last act is to log the monotonic time) to the
  pose of that scan arriving at the subscriber (same machine, same CLOCK_MONOTONIC): p50, p99;
* ``poses``: pose messages received in the window.

The window starts after ``--warmup`` s (the first poses; global localisation) and lasts
``--duration`` s (default 60).

``--contrib``: contributions on (``[konsens]`` with ``send = "all"``, every scan) toward a
real ``konsens serve`` process on an nx-27017 started for the run (or ``--mongo URI``);
``contrib`` then gives the scans KONSENS stored from the robot. The KONSENS and MongoDB
processes are not counted in ``cpu_percent`` (they are the server's).
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from bench.livesim import (
    Mosquitto,
    PtyDsk,
    install_fake_iw,
    iw_exits,
    simulate_laps,
    world_map,
)

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` (not its children)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def rss_mb(pid: int) -> float:
    """VmRSS of ``pid`` in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class PoseSink:
    """Arrival times (monotonic) of pose messages that carry a scan update."""

    def __init__(self, port: int, topic: str) -> None:
        self.arrivals: list[float] = []
        self.all = 0
        self._lock = threading.Lock()
        c = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
        c.on_connect = lambda cl, u, f, rc, p: cl.subscribe(topic, 0)
        c.on_message = self._on_message
        c.connect("127.0.0.1", port)
        c.loop_start()
        self.client = c

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        now = time.monotonic()
        doc = json.loads(msg.payload)
        with self._lock:
            self.all += 1
            if doc.get("matched_aps", 0) > 0:
                self.arrivals.append(now)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def measure(args: argparse.Namespace) -> dict[str, Any]:
    if not args.contrib:
        return _measure(args, "")
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    import pymongo
    from realparts_mongo import MongoServer

    from bench.konsens_ingest import start_konsens

    server = MongoServer(args.mongo, use_env=False) if args.mongo else MongoServer(use_env=False)
    with server:
        konsens, port = start_konsens(server.uri, "bench_live_contrib")
        try:
            section = f'[konsens]\nenabled = true\naddress = "127.0.0.1:{port}"\nsend = "all"\n'
            r = _measure(args, section)
        finally:
            konsens.terminate()
            konsens.wait(10)
        with pymongo.MongoClient(server.uri) as c:
            docs = c["bench_live_contrib"]["RFKON_MB_WiFi"]
            r["contrib"] = {
                "stored": docs.count_documents({"node": "load"}),
                "with_cov": docs.count_documents({"node": "load", "pos.cov": {"$exists": True}}),
            }
    return r


def _measure(args: argparse.Namespace, konsens_section: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="live_load_") as tmp:
        work = Path(tmp)
        broker = Mosquitto(work / "broker").start()
        run = simulate_laps(args.warmup + args.duration + 30.0, rate_hz=args.rate_hz)
        dsk = PtyDsk(work / "dsk", run)
        t0 = time.monotonic()
        env = dict(
            os.environ, **install_fake_iw(work / "iw", run, t0, world="grid", n_aps=args.aps)
        )
        map_path = work / "map.json"
        world_map("grid", args.aps).save(map_path)
        config = work / "haskond.toml"
        config.write_text(
            f"""
[robot]
id = "load"
[serial]
port = "{work / "dsk"}"
[wifi]
iface = "wlan0"
scan_interval_s = {args.scan_interval}
[map]
file = "{map_path}"
[filter]
particles = {args.particles}
[mqtt]
url = "{broker.url}"
[state]
dir = "{work / "state"}"
{konsens_section}"""
        )
        dsk.start(t0)
        sink = PoseSink(broker.port, "rfkon/load/pose")
        proc = subprocess.Popen(
            [sys.executable, "-m", "haskond", "run", "--config", str(config)],
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            time.sleep(args.warmup)
            if proc.poll() is not None:
                raise RuntimeError(f"haskond run exited with {proc.returncode}")
            w0, c0, r0 = time.monotonic(), cpu_s(proc.pid), rss_mb(proc.pid)
            n0 = sink.all
            samples = [r0]
            while time.monotonic() < w0 + args.duration:
                time.sleep(min(5.0, max(0.0, w0 + args.duration - time.monotonic())))
                samples.append(rss_mb(proc.pid))
            w1, c1, r1 = time.monotonic(), cpu_s(proc.pid), rss_mb(proc.pid)
            n1 = sink.all
        finally:
            proc.terminate()
            proc.wait(10)
            sink.close()
            dsk.stop()
            broker.stop()
        exits = iw_exits(work / "iw")
        lat_ms = []
        for a in sink.arrivals:
            if not w0 <= a <= w1:
                continue
            k = bisect.bisect_right(exits, a) - 1
            if k >= 0 and a - exits[k] < args.scan_interval:
                lat_ms.append((a - exits[k]) * 1000.0)
        lat = np.array(lat_ms) if lat_ms else np.array([np.nan])
        return {
            "cpu_percent": round(100.0 * (c1 - c0) / (w1 - w0), 2),
            "rss_mb": {"start": round(r0, 1), "end": round(r1, 1)},
            "latency_ms": {
                "p50": round(float(np.percentile(lat, 50)), 2),
                "p99": round(float(np.percentile(lat, 99)), 2),
            },
            "poses": n1 - n0,
            "params": {
                "duration_s": args.duration,
                "warmup_s": args.warmup,
                "particles": args.particles,
                "aps": args.aps,
                "scan_interval_s": args.scan_interval,
                "dsk_rate_hz": args.rate_hz,
                "latency_samples": len(lat_ms),
                "rss_mb_every_5s": [round(v, 1) for v in samples],
                "contributions": bool(konsens_section),
            },
        }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds (60)")
    p.add_argument("--warmup", type=float, default=8.0, help="seconds before measuring (8)")
    p.add_argument("--particles", type=int, default=2000)
    p.add_argument("--aps", type=int, default=30)
    p.add_argument("--scan-interval", type=float, default=2.0)
    p.add_argument("--rate-hz", type=float, default=50.0, help="DSK frame rate")
    p.add_argument("--contrib", action="store_true", help="contributions on, to a KONSENS")
    p.add_argument("--mongo", help="with --contrib: MongoDB URI (default: an nx-27017)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    r = measure(args)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"haskond run, {args.particles} particles, {args.aps} APs, {args.duration:g} s:")
    print(f"  CPU            {r['cpu_percent']:.2f} % of one core (target <= 2 %)")
    print(f"  RSS            {r['rss_mb']['start']:.1f} -> {r['rss_mb']['end']:.1f} MB (<= 80)")
    lat = r["latency_ms"]
    print(f"  latency        p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms (p99 <= 20 ms)")
    print(f"  poses          {r['poses']}")
    if "contrib" in r:
        c = r["contrib"]
        print(
            f"  contributions  {c['stored']} scans stored by KONSENS ({c['with_cov']} with pos.cov)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
