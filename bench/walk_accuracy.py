"""Accuracy on simulated walks: the fused filter vs dead reckoning vs single-scan 3-NN.

Floor: ``bench.synthetic.paper_world(WORLD_SEED)`` (10 x 10 m, 81 landmarks on a 1.2 m grid,
5 APs, log-distance path loss + 4 dB shadowing; a scan reads the fingerprint of the landmark
nearest to the robot plus N(0, 3 dB) noise per AP), its radio map the one every method uses.
Walk (``haskond.walksim``, per seed): a random waypoint tour at ``--speed`` (0.5 m/s), turns
in place at 1.5 rad/s, from (2, 2) m heading +x, ``--duration`` s; DSK frames at 50 Hz from
the true wheels (1% short radius, 1% wide base, 2% per-frame slip: ``DEFAULT_ODOMETRY_ERROR``);
iw runs of 2-4 s, 0.2 s apart, each AP read at its own time inside the run (so ``last seen``
ages are meaningful).

Methods, each scored at every iw run's end against the truth then, after ``--warmup`` s:

* ``fused``: ``haskond.core.Localizer`` (default filter, ``--particles``), started with no
  pose (global localisation), scans placed at their measurement time;
* ``fused_no_lag_comp``: the same with ``lag_compensation=False`` (each scan applied when
  iw returned);
* ``dead_reckoning``: the same frames through ``FrameParser`` + ``DiffDrive``, composed
  from the true start pose (given to it for free);
* ``knn``: the run's readings alone, 3 nearest landmarks in signal space (RMS dB over the
  APs both have), their positions averaged.

``--json`` prints ``{"summary": {method: {"mean_m", "p95_m"}}, "seeds": {seed: {method:
{...}, "fused_beats_both": bool}}}``; summary figures pool every seed's errors.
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
from bench.synthetic import observe, paper_world
from haskond.core import Localizer
from haskond.dsk import FrameParser
from haskond.events import DskBytes, IwText, Truth
from haskond.odometry import DEFAULT_GEOMETRY, DiffDrive, compose
from haskond.radiomap import RadioMap
from haskond.walksim import Walk, walk, waypoint_commands
from haskond.wifi import parse_scan, to_scan

WORLD_SEED = 0
START_POSE = (2.0, 2.0, 0.0)  # x m, y m, theta rad
METHODS = ("fused", "dead_reckoning", "knn", "fused_no_lag_comp")
K = 3


def make_walk(seed: int, duration_s: float, speed_mps: float) -> Walk:
    """The walk of ``seed`` on the bench floor (deterministic)."""
    world = paper_world(WORLD_SEED)
    rng = np.random.default_rng([seed, 7])
    bounds = world.bounds
    cmds = waypoint_commands(rng, duration_s, bounds, speed_mps=speed_mps, start_pose=START_POSE)
    return walk(
        DEFAULT_GEOMETRY,
        cmds,
        duration_s,
        lambda xy, r: observe(world, xy, r),
        world.bssids,
        rng,
        start_pose=START_POSE,
    )


def fused_errors(
    w: Walk, radio_map: RadioMap, particles: int, seed: int, lag: bool
) -> dict[float, float]:
    """Error (m) of the Localizer's record at each scan end time."""
    loc = Localizer(radio_map, w.geometry, n_particles=particles, seed=seed, lag_compensation=lag)
    out: dict[float, float] = {}
    for rec in loc.run(w.events):
        e = rec.error_m()
        if e is not None:
            out[rec.t_s] = e
    return out


def dr_errors(w: Walk) -> dict[float, float]:
    """Dead reckoning from the true start pose, scored at each iw run's end."""
    fp, dd = FrameParser(), DiffDrive(w.geometry)
    pose = START_POSE
    truth: Truth | None = None
    out: dict[float, float] = {}
    for ev in w.events:
        if isinstance(ev, DskBytes):
            for frame in fp.feed(ev.data):
                d = dd.step(frame)
                if d is not None:
                    pose = compose(pose, d)
        elif isinstance(ev, Truth):
            truth = ev
        elif isinstance(ev, IwText) and truth is not None and truth.t_s == ev.t_s:
            out[ev.t_s] = math.hypot(pose[0] - truth.x, pose[1] - truth.y)
    return out


def knn_xy(radio_map: RadioMap, rss: dict[str, float], k: int = K) -> tuple[float, float] | None:
    """Mean position of the ``k`` landmarks nearest to ``rss`` (RMS dB over common APs)."""
    index = radio_map.ap_index()
    cols = [index[b] for b in rss if b in index]
    if not cols:
        return None
    scan = np.array([rss[b] for b in rss if b in index])
    fp = np.asarray(radio_map.rss)[:, cols]
    diff = np.where(np.isfinite(fp), fp - scan, np.nan)
    heard = np.isfinite(diff).sum(axis=1)
    d = np.sqrt(np.nansum(diff * diff, axis=1) / np.maximum(heard, 1))
    d[heard == 0] = np.inf
    nearest = np.argsort(d, kind="stable")[:k]
    xy = np.asarray(radio_map.positions)[nearest].mean(axis=0)
    return float(xy[0]), float(xy[1])


def knn_errors(w: Walk, radio_map: RadioMap) -> dict[float, float]:
    """Single-scan 3-NN, scored at each iw run's end."""
    truth: Truth | None = None
    out: dict[float, float] = {}
    for ev in w.events:
        if isinstance(ev, Truth):
            truth = ev
        elif isinstance(ev, IwText) and truth is not None and truth.t_s == ev.t_s:
            xy = knn_xy(radio_map, to_scan(parse_scan(ev.text), ev.t_s).rss())
            if xy is not None:
                out[ev.t_s] = math.hypot(xy[0] - truth.x, xy[1] - truth.y)
    return out


def figures(errors: list[float]) -> dict[str, float]:
    e = np.asarray(errors, dtype=np.float64)
    return {"mean_m": float(e.mean()), "p95_m": float(np.percentile(e, 95))}


def run(
    seeds: list[int], duration_s: float, speed_mps: float, particles: int, warmup_s: float
) -> dict[str, Any]:
    radio_map = paper_world(WORLD_SEED).radio_map()
    pooled: dict[str, list[float]] = {m: [] for m in METHODS}
    per_seed: dict[str, Any] = {}
    for seed in seeds:
        w = make_walk(seed, duration_s, speed_mps)
        by_method = {
            "fused": fused_errors(w, radio_map, particles, seed, True),
            "dead_reckoning": dr_errors(w),
            "knn": knn_errors(w, radio_map),
            "fused_no_lag_comp": fused_errors(w, radio_map, particles, seed, False),
        }
        t_min = w.run.truth[0].t_s + warmup_s
        times = sorted(t for t in by_method["fused"] if t >= t_min)
        times = [t for t in times if all(t in errs for errs in by_method.values())]
        entry: dict[str, Any] = {}
        for m in METHODS:
            errs = [by_method[m][t] for t in times]
            pooled[m].extend(errs)
            entry[m] = figures(errs)
        f, dr, kn = entry["fused"], entry["dead_reckoning"], entry["knn"]
        entry["fused_beats_both"] = all(
            f[key] < min(dr[key], kn[key]) for key in ("mean_m", "p95_m")
        )
        entry["n"] = len(times)
        per_seed[str(seed)] = entry
    return {"summary": {m: figures(pooled[m]) for m in METHODS}, "seeds": per_seed}


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--duration", type=float, default=300.0, help="walk length, s (300)")
    p.add_argument("--speed", type=float, default=0.5, help="driving speed, m/s (0.5)")
    p.add_argument("--particles", type=int, default=1000)
    p.add_argument("--warmup", type=float, default=30.0, help="not scored before, s (30)")
    args = p.parse_args(argv)
    result = run(args.seeds, args.duration, args.speed, args.particles, args.warmup)
    lines = [
        f"walks: {len(args.seeds)} seeds x {args.duration:g} s at {args.speed:g} m/s, "
        f"{args.particles} particles, scored after {args.warmup:g} s",
        f"{'method':<20}{'mean m':>9}{'p95 m':>9}",
    ]
    for m in METHODS:
        s = result["summary"][m]
        lines.append(f"{m:<20}{s['mean_m']:>9.3f}{s['p95_m']:>9.3f}")
    for seed, e in result["seeds"].items():
        cells = "  ".join(f"{m} {e[m]['mean_m']:.2f}/{e[m]['p95_m']:.2f}" for m in METHODS)
        verdict = "fused beats both" if e["fused_beats_both"] else "fused does NOT beat both"
        lines.append(f"seed {seed} (n={e['n']}): {cells}: {verdict}")
    lines.append("(mean/p95 m)")
    json_result = {"summary": result["summary"], "seeds": result["seeds"]}
    emit(json_result, args.json, "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
