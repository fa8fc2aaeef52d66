"""Real-time factor of ``haskond replay`` on a long simulated session.

The session (``haskond.walksim``, written to a temporary session log): the bench floor of
``bench/walk_accuracy.py`` (``paper_world(0)``, 10 x 10 m, 5 APs), a random waypoint tour at
0.5 m/s for ``--duration`` s (3600), DSK frames at 10 Hz, an iw run every 2 s (each taking
1.5-2 s, readings with their own last-seen ages), truth every 0.2 s. Each particle count is
timed as a subprocess ``python -m haskond replay LOG --map MAP --particles N --out FILE``
(the real command: log reading, DSK and iw parsing, the core and the filter, JSON output;
interpreter start-up included), best of ``--repeat`` runs.
Real-time factor = session duration / wall-clock seconds of the replay.

``--json`` prints ``{"realtime_factor": {"1000": .., "10000": ..}}``.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from bench.common import ROOT, emit, parser
from bench.synthetic import observe, paper_world
from haskond.odometry import DEFAULT_GEOMETRY
from haskond.walksim import ScanTiming, Walk, walk, waypoint_commands

WORLD_SEED = 0
SEED = 0
FRAME_RATE_HZ = 10.0
TIMING = ScanTiming(duration_s=(1.5, 2.0), idle_s=0.0, period_s=2.0)
CREATED = "2026-01-01T00:00:00+00:00"


def make_session(duration_s: float) -> Walk:
    """The benchmark's walk (deterministic)."""
    world = paper_world(WORLD_SEED)
    rng = np.random.default_rng([SEED, 11])
    start = (2.0, 2.0, 0.0)
    cmds = waypoint_commands(rng, duration_s, world.bounds, speed_mps=0.5, start_pose=start)
    return walk(
        DEFAULT_GEOMETRY,
        cmds,
        duration_s,
        lambda xy, r: observe(world, xy, r),
        world.bssids,
        rng,
        frame_rate_hz=FRAME_RATE_HZ,
        start_pose=start,
        timing=TIMING,
    )


def time_replay(log: Path, radio_map: Path, particles: int, out: Path) -> float:
    """Wall-clock seconds of one ``haskond replay`` subprocess."""
    argv = [sys.executable, "-m", "haskond", "replay", str(log), "--map", str(radio_map)]
    argv += ["--particles", str(particles), "--seed", "0", "--out", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"haskond replay failed ({proc.returncode}): {proc.stderr}")
    return elapsed


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=3600.0, help="session length, s (3600)")
    p.add_argument("--particles", type=int, nargs="+", default=[1000, 10000])
    p.add_argument("--repeat", type=int, default=1, help="timed runs per count (best kept)")
    args = p.parse_args(argv)
    w = make_session(args.duration)
    with tempfile.TemporaryDirectory(prefix="rfkon-replay-speed-") as tmp:
        d = Path(tmp)
        log, map_path, out = d / "session.jsonl", d / "map.json", d / "poses.jsonl"
        paper_world(WORLD_SEED).radio_map().save(map_path)
        with log.open("w", encoding="utf-8", newline="\n") as f:
            records = w.write(f, CREATED, {"name": "replay_speed", "seed": SEED})
        size_mb = log.stat().st_size / 1e6
        elapsed: dict[str, float] = {}
        for n in args.particles:
            elapsed[str(n)] = min(time_replay(log, map_path, n, out) for _ in range(args.repeat))
        poses = sum(1 for _ in out.open(encoding="utf-8"))
    factor = {n: args.duration / s for n, s in elapsed.items()}
    lines = [
        f"session: {args.duration:g} s, {records} records ({size_mb:.1f} MB), "
        f"{len(w.scans)} scans, DSK at {FRAME_RATE_HZ:g} Hz; {poses} poses"
    ]
    lines += [
        f"{n:>6} particles: replay {elapsed[n]:.2f} s, real-time factor {factor[n]:.0f}x"
        for n in elapsed
    ]
    emit({"realtime_factor": factor}, args.json, "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
