"""What ``scan_lag_fraction`` gains and costs, on synthetic walks whose scans lag by a known amount.

World: ``bench.synthetic.grid_world(21, 8)`` (10 x 10 m, 441 landmarks 0.5 m apart, 8 APs,
log-distance path loss + 4 dB shadowing; a scan reads the fingerprint of the landmark
nearest to a point plus N(0, 3 dB) noise per AP), its radio map the filter's. Walks (per
seed): ``--scans`` scans ``--step`` m apart from a random start, the heading turning by
N(0, 25 deg) a step and reflected off a 1 m margin. The scan of step k is read at the point
``lag`` of the way back from the robot at k to the robot at k - 1 (``--lags``: 0 = taken where
the robot is, 0.5 = its readings spread over the step, 1 = a whole step late). Odometry from
the true path with 5 % noise (``bench.real_uji.walk_odometry``); the filter
(``--particles``, default options but ``scan_lag_fraction``) starts uniform; every scan
from the 6th is scored against the robot at k.

``--json`` prints ``{"lags": {lag: {fraction: {"mean_m", "p95_m", "n"}}}, "params": {...}}``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from bench.common import emit, parser
from bench.real_uji import walk_odometry
from bench.synthetic import AREA_M, SyntheticWorld, grid_world, observe
from haskond.filter import ParticleFilter
from haskond.radiomap import RadioMap

WORLD_SEED = 0
SKIP = 5
TURN_SD_RAD = math.radians(25.0)
MARGIN_M = 1.0


def path(seed: int, scans: int, step_m: float) -> np.ndarray:
    """A walk's true positions (scans, 2) m: fixed steps, a random turn each, reflected at
    the margin of the area."""
    rng = np.random.default_rng([seed, 11])
    x0, y0, x1, y1 = AREA_M
    lo, hi = np.array([x0 + MARGIN_M, y0 + MARGIN_M]), np.array([x1 - MARGIN_M, y1 - MARGIN_M])
    xy = np.empty((scans, 2))
    xy[0] = rng.uniform(lo, hi)
    heading = rng.uniform(-math.pi, math.pi)
    for k in range(1, scans):
        heading += rng.normal(0.0, TURN_SD_RAD)
        d = step_m * np.array([math.cos(heading), math.sin(heading)])
        nxt = xy[k - 1] + d
        for axis in (0, 1):
            if not lo[axis] <= nxt[axis] <= hi[axis]:
                d[axis] = -d[axis]
                heading = math.atan2(d[1], d[0])
        xy[k] = xy[k - 1] + d
    return xy


def run_walk(
    world: SyntheticWorld,
    radio_map: RadioMap,
    seed: int,
    lag: float,
    fraction: float,
    scans: int,
    step_m: float,
    n: int,
) -> list[float]:
    """Errors (m) of one walk on ``world`` (its ``radio_map``) from its 6th scan."""
    xy = path(seed, scans, step_m)
    _, odom = walk_odometry(xy, np.random.default_rng([seed, 12]))
    scan_rng = np.random.default_rng([seed, 13])
    pf = ParticleFilter(radio_map, n, seed=seed, scan_lag_fraction=fraction)
    errors = []
    for k in range(scans):
        if k > 0:
            pf.predict(*(float(v) for v in odom[k - 1]))
        at = xy[k] if k == 0 else xy[k] + lag * (xy[k - 1] - xy[k])
        pf.update(observe(world, (float(at[0]), float(at[1])), scan_rng))
        pose = pf.estimate()
        if k >= SKIP:
            errors.append(math.hypot(pose.x - xy[k, 0], pose.y - xy[k, 1]))
    return errors


def run(
    seeds: list[int], lags: list[float], fractions: list[float], scans: int, step_m: float, n: int
) -> dict[str, Any]:
    world = grid_world(21, 8, seed=WORLD_SEED)
    radio_map = world.radio_map()
    out: dict[str, Any] = {}
    for lag in lags:
        row = out.setdefault(f"{lag:g}", {})
        for fraction in fractions:
            walks = [run_walk(world, radio_map, s, lag, fraction, scans, step_m, n) for s in seeds]
            e = np.concatenate(walks)
            row[f"{fraction:g}"] = {
                "mean_m": float(e.mean()),
                "p95_m": float(np.percentile(e, 95)),
                "n": int(e.size),
            }
    return out


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    p.add_argument("--lags", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    p.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.5])
    p.add_argument("--scans", type=int, default=40)
    p.add_argument("--step", type=float, default=1.2, help="m per scan (1.2)")
    p.add_argument("--particles", type=int, default=2000)
    args = p.parse_args(argv)
    lags = run(args.seeds, args.lags, args.fractions, args.scans, args.step, args.particles)
    lines = [
        f"{len(args.seeds)} walks x {args.scans} scans, {args.step:g} m a scan, "
        f"{args.particles} particles; mean / p95 error (m) from the 6th scan",
        f"{'scans lag by':<14}" + "".join(f"{'fraction ' + f'{f:g}':>20}" for f in args.fractions),
    ]
    for lag, row in lags.items():
        cells = "".join(
            f"{row[f'{f:g}']['mean_m']:>12.3f} / {row[f'{f:g}']['p95_m']:<5.2f}"
            for f in args.fractions
        )
        lines.append(f"{lag + ' step':<14}{cells}")
    params = {
        "seeds": args.seeds,
        "scans": args.scans,
        "step_m": args.step,
        "particles": args.particles,
        "world": "grid_world(21, 8) seed 0",
    }
    emit({"lags": lags, "params": params}, args.json, "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
