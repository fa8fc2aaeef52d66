"""Real walked trajectories: the particle filter against single-scan 3-NN on WiFine floor 5.

Data: ``bench/data/wifine_floor5/`` (IS2AI/WiFine, MIT; origin in its README.md): 15 training
walks (3008 scans) and 20 test walks (693 scans), one scan every ~5 s, 1-2 m apart.

Protocol (``bench/data/wifine_floor5/README.md``, issue 9):

* **Radio map**: training rows binned into 2 m cells ``[2i, 2i+2) x [2j, 2j+2)`` m; a cell's
  landmark is the mean position of its rows; ``RadioMap.from_samples`` then gives per AP the
  mean, std and count of the detected values and per landmark ``n_scans`` (APs never
  detected in training dropped). Bounds: the landmarks +- 1 m (the contract's default).
* **Walks**: each test walk in order, a fresh filter reset uniformly (global localisation);
  odometry = consecutive ground-truth differences in the previous pose's frame, heading
  from the motion direction, plus seeded Gaussian noise of 5 % of the step
  (``bench.real_uji.walk_odometry``); per scan predict (from the second on), update,
  estimate. 5,000 particles, default options (``--filter-opt`` to change).
* **Scored**: from the 6th scan of each walk on (``SKIP_SCANS`` = 5): mean, median, p95 of
  the 2-D error; ``inside_95_ellipse``: the fraction of those scans whose truth lies in the
  pose's 95 % ellipse (Mahalanobis distance squared under the x-y block of ``cov`` at most
  5.991); ``converged_fraction``: the fraction flagged ``converged``;
  ``injected_per_scan``: recovery injections (particles) per update over all scans.
  ``filter_detail`` adds ``n``, ``converged_p95_m`` (p95 error of the converged scans),
  ``converged_radius_m`` (what the flag promises on this map) and
  ``injected_per_scan_after_5``.
* **Baselines** on the same scans: ``knn``, 3-NN on the cell means of the detected values
  (-105 dBm for a missing value on either side); ``knn_all_scans``, 3-NN on cell means over
  all of a cell's rows with -105 dBm filled in for the misses.

Seeds: walk ``w``'s filter and odometry noise derive from ``--seed`` with
``numpy.random.SeedSequence([seed, w, stream])``.

    python bench/real_wifine.py [--particles 5000] [--seed 0] [--walks N] [--json]
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/real_wifine.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import uji
from bench.common import emit, machine, parser
from bench.real_uji import parse_filter_opts, walk_odometry

DATA_DIR = Path(__file__).resolve().parent / "data" / "wifine_floor5"
CELL_M = 2.0  # the protocol's map cell
SKIP_SCANS = 5  # scored from the 6th scan of each walk on
NOT_DETECTED_DBM = -100.0  # the dataset's marker
KNN_MISSING_DBM = -105.0
CHI2_2D_95 = 5.991464547107979  # 95 % quantile of chi-square with 2 degrees of freedom
TARGET_MEAN_M = 1.3  # issue 9 §4
TARGET_P95_M = 4.0
_STREAM_FILTER = 1
_STREAM_ODOM = 2


@dataclass(frozen=True, slots=True)
class Walk:
    """One CSV file: ``xy_m`` (S, 2) m, ``rss_dbm`` (S, A) dBm with NaN = not detected."""

    name: str
    xy_m: np.ndarray
    rss_dbm: np.ndarray


def load_walk(path: Path) -> Walk:
    """Read one WiFine CSV (436 AP columns, then num_visible_APs, timestamp, x, y, z, floorID)."""
    with path.open() as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    ix, iy = header.index("x"), header.index("y")
    n_ap = header.index("num_visible_APs")
    rss = data[:, :n_ap].copy()
    rss[rss == NOT_DETECTED_DBM] = np.nan
    return Walk(path.stem, data[:, [ix, iy]].copy(), rss)


def load(kind: str, data_dir: Path = DATA_DIR) -> list[Walk]:
    """The ``train`` or ``test`` walks, in numeric file order."""
    files = sorted((data_dir / kind).glob("*.csv"), key=lambda p: int(p.stem.rsplit("_", 1)[-1]))
    return [load_walk(p) for p in files]


def bssids(n: int) -> list[str]:
    """Invented BSSIDs of the anonymous AP columns (``bench.uji.ap_bssid``)."""
    return [uji.ap_bssid(j) for j in range(n)]


def cell_samples(train: Sequence[Walk]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training rows with each position replaced by its 2 m cell's mean position.

    Returns ``(positions (S, 2), rss (S, A), cell index (S,))``.
    """
    xy = np.concatenate([w.xy_m for w in train])
    rss = np.concatenate([w.rss_dbm for w in train])
    key = np.floor(xy / CELL_M).astype(np.int64)
    _, cell = np.unique(key, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    n_c = int(cell.max()) + 1
    mean_xy = np.zeros((n_c, 2))
    np.add.at(mean_xy, cell, xy)
    mean_xy /= np.bincount(cell, minlength=n_c)[:, None]
    return mean_xy[cell], rss, cell


def knn_maps(
    positions: np.ndarray, rss: np.ndarray, cell: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cell positions, detected-only means (NaN = never), means over all rows (-105 filled),
    and the kept AP columns (detected at least once)."""
    keep = np.flatnonzero((~np.isnan(rss)).any(axis=0))
    r = rss[:, keep]
    n_c = int(cell.max()) + 1
    heard = ~np.isnan(r)
    cnt = np.zeros((n_c, keep.size))
    tot = np.zeros((n_c, keep.size))
    all_tot = np.zeros((n_c, keep.size))
    np.add.at(cnt, cell, heard)
    np.add.at(tot, cell, np.where(heard, r, 0.0))
    np.add.at(all_tot, cell, np.where(heard, r, KNN_MISSING_DBM))
    rows = np.bincount(cell, minlength=n_c)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        det = tot / cnt
    det[cnt == 0] = np.nan
    pos = np.zeros((n_c, 2))
    pos[cell] = positions
    return pos, det, all_tot / rows, keep


def _seed(*key: int) -> int:
    return int(np.random.SeedSequence(list(key)).generate_state(1)[0])


def _inside_95(pose: Any, x_m: float, y_m: float) -> bool:
    c = np.asarray(pose.cov, dtype=np.float64)[:2, :2]
    e = np.array([x_m - pose.x, y_m - pose.y])
    try:
        d2 = float(e @ np.linalg.solve(c, e))
    except np.linalg.LinAlgError:
        return False
    return 0.0 <= d2 <= CHI2_2D_95


def run_walk(
    radio_map: Any,
    walk: Walk,
    names: Sequence[str],
    n_particles: int,
    seed: int,
    index: int,
    filter_opts: Mapping[str, Any],
) -> dict[str, Any]:
    """One test walk: per scan error (m), inside-95 and converged flags; injections."""
    from haskond.filter import ParticleFilter

    rng = np.random.default_rng(_seed(seed, index, _STREAM_ODOM))
    _, odom = walk_odometry(walk.xy_m, rng)
    pf = ParticleFilter(
        radio_map, n_particles, seed=_seed(seed, index, _STREAM_FILTER), **filter_opts
    )
    n = len(walk.xy_m)
    err, inside, conv = np.empty(n), np.zeros(n, bool), np.zeros(n, bool)
    injected_early = updates_early = 0
    for k in range(n):
        if k == SKIP_SCANS:
            injected_early, updates_early = pf.stats.injected, pf.stats.updates
        if k > 0:
            dx, dy, dth = odom[k - 1]
            pf.predict(float(dx), float(dy), float(dth))
        row = walk.rss_dbm[k]
        pf.update({names[j]: float(row[j]) for j in np.flatnonzero(~np.isnan(row))})
        pose = pf.estimate()
        tx, ty = walk.xy_m[k]
        err[k] = math.hypot(pose.x - tx, pose.y - ty)
        inside[k] = _inside_95(pose, tx, ty)
        conv[k] = pose.converged
    return {
        "errors": err,
        "inside": inside,
        "converged": conv,
        "injected": pf.stats.injected,
        "updates": pf.stats.updates,
        "injected_late": pf.stats.injected - injected_early if n > SKIP_SCANS else 0,
        "updates_late": pf.stats.updates - updates_early if n > SKIP_SCANS else 0,
        "converged_radius_m": getattr(pf, "converged_radius_m", None),
    }


def _stats(e: np.ndarray) -> dict[str, float | int]:
    return {k: v for k, v in uji.error_stats(e).items() if k not in ("max_m", "n")}


def run(
    n_particles: int = 5000,
    seed: int = 0,
    filter_opts: Mapping[str, Any] | None = None,
    max_walks: int | None = None,
    max_scans: int | None = None,
    data_dir: Path = DATA_DIR,
) -> dict[str, Any]:
    """The whole benchmark; returns the ``--json`` object (errors in metres)."""
    from haskond.radiomap import RadioMap

    t0 = time.perf_counter()
    opts = dict(filter_opts or {})
    train, test = load("train", data_dir), load("test", data_dir)
    if max_walks is not None:
        test = test[:max_walks]
    if max_scans is not None:
        test = [Walk(w.name, w.xy_m[:max_scans], w.rss_dbm[:max_scans]) for w in test]
    names = bssids(train[0].rss_dbm.shape[1])
    pos, rss, cell = cell_samples(train)
    radio_map = RadioMap.from_samples(pos, names, rss)
    cell_pos, det, all_mean, keep = knn_maps(pos, rss, cell)
    errs, inside, conv, knn_e, knn_all_e = [], [], [], [], []
    injected = updates = injected_late = updates_late = 0
    radius_m = None
    for w_i, walk in enumerate(test):
        r = run_walk(radio_map, walk, names, n_particles, seed, w_i, opts)
        radius_m = r["converged_radius_m"]
        injected_late += r["injected_late"]
        updates_late += r["updates_late"]
        errs.append(r["errors"][SKIP_SCANS:])
        inside.append(r["inside"][SKIP_SCANS:])
        conv.append(r["converged"][SKIP_SCANS:])
        injected += r["injected"]
        updates += r["updates"]
        scans = walk.rss_dbm[SKIP_SCANS:, keep]
        truth = walk.xy_m[SKIP_SCANS:]
        for out, fp in ((knn_e, det), (knn_all_e, all_mean)):
            if len(scans):
                est = uji.knn_locate(cell_pos, fp, scans, k=3, missing_dbm=KNN_MISSING_DBM)
                out.append(np.hypot(*(est - truth).T))
    e = np.concatenate(errs)
    c = np.concatenate(conv)
    filt: dict[str, Any] = {
        **_stats(e),
        "inside_95_ellipse": float(np.concatenate(inside).mean()),
        "converged_fraction": float(c.mean()),
        "injected_per_scan": injected / max(updates, 1),
    }
    detail = {
        "n": int(e.size),
        "converged_p95_m": float(np.percentile(e[c], 95)) if c.any() else None,
        "converged_radius_m": radius_m,
        "injected_per_scan_after_5": injected_late / max(updates_late, 1),
    }
    return {
        "floor5": {
            "map": {"landmarks": radio_map.n_landmarks, "aps": radio_map.n_aps},
            "filter": filt,
            "filter_detail": detail,
            "knn": _stats(np.concatenate(knn_e)),
            "knn_all_scans": _stats(np.concatenate(knn_all_e)),
            "time_s": round(time.perf_counter() - t0, 3),
        },
        "params": {
            "particles": n_particles,
            "seed": seed,
            "filter_opts": opts,
            "walks": len(test),
            "skip_scans": SKIP_SCANS,
            "cell_m": CELL_M,
            "dataset": "WiFine floor 5 (IS2AI/WiFine 53b4b72): map = 15 train walks, 20 test",
        },
        "machine": machine(),
    }


def _text(result: Mapping[str, Any]) -> str:
    f = result["floor5"]
    p = result["params"]
    lines = [
        f"WiFine floor 5: {f['map']['landmarks']} landmarks, {f['map']['aps']} APs; "
        f"{p['walks']} walks, {p['particles']} particles, seed {p['seed']}, "
        f"options {p['filter_opts'] or '{}'}; scored from scan {p['skip_scans'] + 1}",
        f"{'method':<15}{'mean_m':>8}{'median_m':>10}{'p95_m':>8}{'n':>6}",
    ]
    n = f["filter_detail"]["n"]
    for name, key in (("filter", "filter"), ("3-NN", "knn"), ("3-NN all scans", "knn_all_scans")):
        s = f[key]
        lines.append(f"{name:<15}{s['mean_m']:>8.3f}{s['median_m']:>10.3f}{s['p95_m']:>8.3f}{n:>6}")
    fl, d = f["filter"], f["filter_detail"]
    p95c = "-" if d["converged_p95_m"] is None else f"{d['converged_p95_m']:.2f} m"
    lines.append(
        f"filter: inside 95% ellipse {fl['inside_95_ellipse']:.3f}; converged "
        f"{fl['converged_fraction']:.3f} (p95 error when converged {p95c}, promised "
        f"{d['converged_radius_m'] or 0.0:.2f} m); injected/scan {fl['injected_per_scan']:.1f} "
        f"({d['injected_per_scan_after_5']:.1f} from scan {p['skip_scans'] + 1}); "
        f"targets mean <= {TARGET_MEAN_M} m, p95 <= {TARGET_P95_M} m"
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    ap = parser("Particle filter vs single-scan 3-NN on WiFine floor 5 (walked trajectories).")
    ap.add_argument("--particles", type=int, default=5000, help="particles per filter")
    ap.add_argument("--seed", type=int, default=0, help="seed of filters and odometry noise")
    ap.add_argument("--walks", type=int, default=None, help="only the first N test walks")
    ap.add_argument("--scans", type=int, default=None, help="only the first N scans of each")
    ap.add_argument(
        "--filter-opt", action="append", default=[], metavar="KEY=VALUE",
        help="keyword option for ParticleFilter (repeatable)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    try:
        opts = parse_filter_opts(args.filter_opt)
    except ValueError as err:
        ap.error(str(err))
    result = run(args.particles, args.seed, opts, args.walks, args.scans)
    emit(result, args.json, _text(result))


if __name__ == "__main__":
    main()
