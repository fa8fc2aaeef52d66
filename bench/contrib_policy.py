"""Which scans should a robot contribute to KONSENS: every one (with its covariance) or
only those taken while its pose is converged? (issue 14, ``[konsens] send``.)

A contributed scan is tagged with the filter's estimate at the scan's measurement time;
its error is how far that tag is from where the scan was really taken, i.e. how wrong the
position of a fingerprint added to the map would be. For each policy this prints how many
scans are sent and the error of their positions (mean, p95, share over 2 m) vs the truth.

* **Simulated walks** (``bench.walk_accuracy``'s floor and walks, ``--seeds``, global
  localisation from the start): the daemon's own path, ``haskond.core.Localizer``; a
  record of a scan carries ``meas_pose`` (what ``haskond.contrib`` sends) and ``t_meas_s``;
  the truth is interpolated at ``t_meas_s``. Every scan counts, from the first.
* **UJI library walk** (``bench.real_uji``'s floors 3 and 5, tst04, 408 scans each, the
  filter from uniform): ``ParticleFilter`` step by step as in ``real_uji.run_walk``; the
  estimate after each update is the tag.

    python bench/contrib_policy.py [--seeds 0 1 2] [--duration 300] [--json]
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from bench import uji
from bench.common import emit, machine, parser
from bench.real_uji import _STREAM_WALK_FILTER, _STREAM_WALK_ODOM, _seed, walk_odometry
from bench.synthetic import paper_world
from bench.walk_accuracy import WORLD_SEED, make_walk
from haskond.core import Localizer

POLICIES = ("all", "converged")
FAR_M = 2.0  # a fingerprint this far off lands on another landmark of a 1.2 m grid


def figures(errors: list[float], total: int) -> dict[str, Any]:
    """n sent (and the share of all scans), mean / p95 / share over FAR_M of their errors."""
    e = np.asarray(errors, dtype=np.float64)
    if not len(e):
        return {"sent": 0, "sent_fraction": 0.0, "mean_m": None, "p95_m": None, "over_2m": None}
    return {
        "sent": len(e),
        "sent_fraction": round(len(e) / max(total, 1), 3),
        "mean_m": round(float(e.mean()), 3),
        "p95_m": round(float(np.percentile(e, 95)), 3),
        "over_2m": round(float((e > FAR_M).mean()), 3),
    }


def simulated(seeds: list[int], duration_s: float, particles: int) -> dict[str, Any]:
    """The policies on the simulated walks, pooled over ``seeds``."""
    radio_map = paper_world(WORLD_SEED).radio_map()
    errs: dict[str, list[float]] = {p: [] for p in POLICIES}
    total = 0
    for seed in seeds:
        w = make_walk(seed, duration_s, 0.5)
        loc = Localizer(radio_map, w.geometry, n_particles=particles, seed=seed)
        for rec in loc.run(w.events):
            if rec.scan is None or rec.meas_pose is None or rec.t_meas_s is None:
                continue
            total += 1
            tx, ty, _ = w.truth_at(rec.t_meas_s)
            e = math.hypot(rec.meas_pose.x - tx, rec.meas_pose.y - ty)
            errs["all"].append(e)
            if rec.pose.converged:
                errs["converged"].append(e)
    return {p: figures(errs[p], total) for p in POLICIES} | {"scans": total}


def uji_walks(particles: int, seed: int) -> dict[str, Any]:
    """The policies on the UJI walk of floors 3 and 5, pooled."""
    from haskond.filter import ParticleFilter
    from haskond.radiomap import RadioMap

    trn, tst04 = uji.load_set("trn01"), uji.load_set("tst04")
    errs: dict[str, list[float]] = {p: [] for p in POLICIES}
    total = 0
    for floor in uji.FLOORS:
        train = trn.on_floor(floor)
        walk = tst04.on_floor(floor).in_time_order()
        radio_map = RadioMap.from_samples(train.xy_m, list(train.bssids), train.rss_dbm)
        rng = np.random.default_rng(_seed(seed, floor, _STREAM_WALK_ODOM))
        _, odom = walk_odometry(walk.xy_m, rng)
        pf = ParticleFilter(radio_map, particles, seed=_seed(seed, floor, _STREAM_WALK_FILTER))
        pf.reset_uniform()
        for k in range(len(walk)):
            if k > 0:
                dx, dy, dtheta = odom[k - 1]
                pf.predict(float(dx), float(dy), float(dtheta))
            pf.update(walk.scan(k))
            pose = pf.estimate()
            total += 1
            e = math.hypot(pose.x - walk.xy_m[k, 0], pose.y - walk.xy_m[k, 1])
            errs["all"].append(e)
            if pose.converged:
                errs["converged"].append(e)
    return {p: figures(errs[p], total) for p in POLICIES} | {"scans": total}


def _text(result: dict[str, Any]) -> str:
    lines = []
    for name in ("simulated", "uji"):
        r = result[name]
        lines.append(f"{name} ({r['scans']} scans):")
        for p in POLICIES:
            f = r[p]
            lines.append(
                f"  send={p:9s} sent {f['sent']:5d} ({f['sent_fraction']:.0%})  "
                f"mean {f['mean_m']} m  p95 {f['p95_m']} m  over 2 m {f['over_2m']}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--duration", type=float, default=300.0, help="walk length, s (300)")
    p.add_argument("--particles", type=int, default=1000)
    args = p.parse_args(argv)
    result = {
        "simulated": simulated(args.seeds, args.duration, args.particles),
        "uji": uji_walks(args.particles, args.seeds[0]),
        "params": {"seeds": args.seeds, "duration_s": args.duration, "particles": args.particles},
        "machine": machine(),
    }
    emit(result, args.json, _text(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
