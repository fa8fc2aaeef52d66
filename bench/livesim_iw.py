"""The fake ``iw`` of bench/livesim.py: a scan of the simulated world at the true position now.

Run as ``iw dev IF scan [...]`` by the daemon's real scanner subprocess path. Reads
``$LIVESIM_IW_DIR/trajectory.json`` (written by :func:`bench.livesim.install_fake_iw`: the
trajectory's start on CLOCK_MONOTONIC, true positions, the world), prints
``haskond.wifi.format_scan`` of ``bench.synthetic.observe`` at the true position, and appends
its exit time to ``iw_exits.log``. With ``fail.json`` present it prints that stderr and exits
with that status instead (an interface going down, a busy radio).
"""

from __future__ import annotations

import bisect
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.synthetic import grid_world, observe, paper_world
from haskond.wifi import BSS, format_scan


def main(argv: list[str]) -> int:
    work = Path(os.environ["LIVESIM_IW_DIR"])
    fail = work / "fail.json"
    if fail.exists():
        f = json.loads(fail.read_text())
        sys.stderr.write(f.get("stderr", ""))
        return int(f["rc"])
    traj = json.loads((work / "trajectory.json").read_text())
    now = time.monotonic()
    t_rel = now - traj["t0"]
    k = min(max(bisect.bisect_left(traj["t"], t_rel), 0), len(traj["t"]) - 1)
    x, y = traj["x"][k], traj["y"][k]
    seed = int(traj["seed"])
    world = paper_world(seed) if traj["world"] == "paper" else grid_world(21, traj["n_aps"], seed)
    rng = np.random.default_rng([seed, int(now * 1000)])
    rss = observe(world, (x, y), rng)
    iface = argv[1] if len(argv) > 1 else "wlan0"
    records = [
        BSS(
            bssid=b,
            ssid=f"node-{i}",
            freq_mhz=2412.0 + 5.0 * (i % 11),
            signal_dbm=round(v, 2),
            last_seen_ms=int(rng.integers(0, 200)),
            iface=iface,
            capability=0x0431,
        )
        for i, (b, v) in enumerate(rss.items())
    ]
    out = format_scan(records).encode()
    sys.stdout.buffer.write(out)
    sys.stdout.buffer.flush()
    with (work / "iw_exits.log").open("a") as log:
        log.write(f"{time.monotonic():.6f}\n")
    return 0


if __name__ == "__main__":
    rc = main(sys.argv[1:])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)  # at once: the logged exit time is the exit (no interpreter teardown)
