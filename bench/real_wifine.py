"""Real walked trajectories: the particle filter against single-scan 3-NN on WiFine floors
5 and 6, sparser surveys of each, and real lift rides between them on a two-floor map.

Data (IS2AI/WiFine, MIT; origin in each README.md): ``bench/data/wifine_floor5/`` (15
training walks, 3008 scans; 20 test walks, 693 scans) and ``bench/data/wifine_floor6/`` (15
training walks, 1823 scans; 20 test walks, 679 scans), one scan every ~5 s, 1-2 m apart;
``bench/data/wifine_floor6/multifloor/`` 6 test and 6 validation walks that ride between
floors 5 and 6 (``floorID`` 1 = floor 5, 2 = floor 6).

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

* **Per floor** (``floor5``, ``floor6``): the above; ``sparse``: the same filter on maps
  built from a third (training walks 1, 4, 7, ...: ``walks[::3]``) and from two thirds
  (every walk but the third of each group of three) of the training walks.
* **Multifloor**: one map of both floors (``RadioMap.from_samples(..., floors=...)``, each
  floor binned as above, no transition areas declared), each ride walk in order with a
  fresh, uniformly initialised filter over both floors, default options. Scored from the
  6th scan: the errors as above and ``floor_correct`` (the fraction of scans whose reported
  floor is the true one); per floor change (the first scan on the new floor) the delay in
  scans until the reported floor is right (0: right at once), ``switch_delay_scans_max``
  their maximum. ``single_floor_mean_m``: the filter's mean error on floors 5 and 6 (their
  scored scans pooled), the figure the rides' error is held against (issue 16: at most
  1.1 x). ``known_floor_mean_m``: the mean error on the same test rides when the true floor
  is given to the filter before every scan (``ParticleFilter.set_floor``): the rides'
  single-floor figure. ``val``: the same on the validation rides.

* **Failure modes** (``failure_modes``, issue 16 §1; floors 5 and 6, full survey, the same
  test walks and seeds): ``thinned``, every ``THIN_EVERY``-th stretch of ``THIN_STRETCH``
  scans (from scan 10) keeps only its ``THIN_KEEP`` strongest APs (0: an empty scan); the
  *jump* of a scan, the estimate's displacement beyond the walk's true motion, on those
  scans against the untouched ones, and the errors (``run_thinned``). ``wrong_wing``, every
  test walk started with the whole belief on the other wing (``wrong_start``); the scans
  until the error is below ``LEFT_M`` and the coverage of the reported ellipse while it is
  not (``run_wrong_wing``). ``glitch``, every test walk longer than ``GLITCH_AT`` + 5 scans
  started on the truth with a phantom ``GLITCH_M`` forward odometry move before scan
  ``GLITCH_AT`` (``run_glitch``). ``sparse_start``, every test walk that gets ``HOLE_M``
  from its start, started globally on a map without the landmarks within ``HOLE_M`` of its
  first position (a place the survey did not cover; the full map's bounds): the errors
  while in that hole, the scans from leaving it until the error is below ``LEFT_M``, the
  ellipse's coverage while off, and the fraction of the hole's scans that are confidently
  wrong (error ``LEFT_M`` or more outside the 95 % ellipse; ``run_sparse_start``).

Seeds: walk ``w``'s filter and odometry noise derive from ``--seed`` with
``numpy.random.SeedSequence([seed, w, stream])``.

    python bench/real_wifine.py [--particles 5000] [--seed 0] [--walks N] [--scans N]
                                [--parts floor5 floor6 multifloor failure_modes]
                                [--no-sparse] [--json]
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

DATA_ROOT = Path(__file__).resolve().parent / "data"
DATA_DIR = DATA_ROOT / "wifine_floor5"
FLOOR_DIRS = {5: DATA_DIR, 6: DATA_ROOT / "wifine_floor6"}
MULTI_DIR = DATA_ROOT / "wifine_floor6" / "multifloor"
FLOOR_OF_ID = {1: 5, 2: 6}  # upstream floorID -> floor (the README)
PARTS = ("floor5", "floor6", "multifloor", "failure_modes")
DENSITIES = ("third", "two_thirds")
CELL_M = 2.0  # the protocol's map cell
SKIP_SCANS = 5  # scored from the 6th scan of each walk on
NOT_DETECTED_DBM = -100.0  # the dataset's marker
KNN_MISSING_DBM = -105.0
CHI2_2D_95 = 5.991464547107979  # 95 % quantile of chi-square with 2 degrees of freedom
TARGET_MEAN_M = 1.2  # issue 16 (issue 9 §4: 1.3 m, 4 m on floor 5)
TARGET_P95_M = 3.5
TARGET_SPARSE_MEAN_M = 2.0  # a third of the walks
TARGET_FLOOR_CORRECT = 0.98
TARGET_SWITCH_SCANS = 3
TARGET_MULTI_RATIO = 1.1
THIN_STRETCH = 5  # failure modes: scans per stretch of the thinned case
THIN_EVERY = 4  # every 4th stretch is thinned ...
THIN_PHASE = 2  # ... from the third (scans 10-14, 30-34, ...)
THIN_KEEP = (5, 4, 3, 1, 0)  # strongest APs kept on a thinned stretch's scans (0: empty)
WRONG_MIN_M = 10.0  # a wrong start is at least this far from the truth when it can be
WRONG_COV = (1.0, 1.0, 0.05)  # its pose covariance (m^2, m^2, rad^2): a confident lock
LEFT_M = 3.0  # a wrong lock is left once the error is below this
GLITCH_AT = 10  # the odometry glitch of the glitch case: before this scan ...
GLITCH_M = 8.0  # ... a phantom forward move of this length
HOLE_M = 6.0  # sparse start: the map's landmarks within this of the walk's start removed
_STREAM_FILTER = 1
_STREAM_ODOM = 2


@dataclass(frozen=True, slots=True)
class Walk:
    """One CSV file: ``xy_m`` (S, 2) m, ``rss_dbm`` (S, A) dBm with NaN = not detected,
    ``floor`` (S,) the floor of each scan (5 or 6; None when unknown)."""

    name: str
    xy_m: np.ndarray
    rss_dbm: np.ndarray
    floor: np.ndarray | None = None


def load_walk(path: Path) -> Walk:
    """Read one WiFine CSV (436 AP columns, then num_visible_APs, timestamp, x, y, z, floorID)."""
    with path.open() as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    ix, iy = header.index("x"), header.index("y")
    n_ap = header.index("num_visible_APs")
    rss = data[:, :n_ap].copy()
    rss[rss == NOT_DETECTED_DBM] = np.nan
    floor = np.array([FLOOR_OF_ID[int(v)] for v in data[:, header.index("floorID")]])
    return Walk(path.stem, data[:, [ix, iy]].copy(), rss, floor)


def load(kind: str, data_dir: Path = DATA_DIR) -> list[Walk]:
    """The ``train`` or ``test`` walks (multifloor: ``test`` or ``val``), in file order."""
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
    known_floor: bool = False,
    keep: np.ndarray | None = None,
    start: tuple[float, float, float, np.ndarray] | None = None,
    glitch: tuple[int, float] | None = None,
) -> dict[str, Any]:
    """One test walk: per scan error (m), estimate (m), inside-95 and converged flags,
    reported floor (-1 when the pose has none); injections. ``known_floor``: the walk's true
    floor is given to the filter before every scan (``ParticleFilter.set_floor``).
    ``keep`` (S,): per scan the number of its strongest APs kept (-1: all; 0: an empty
    scan); ``start``: ``(x, y, theta, cov 3 x 3)`` the filter starts from
    (``reset_gaussian``) instead of a uniform spread; ``glitch``: ``(k, metres)`` an
    odometry glitch, a phantom forward move of that length before scan ``k``."""
    from haskond.filter import ParticleFilter

    rng = np.random.default_rng(_seed(seed, index, _STREAM_ODOM))
    _, odom = walk_odometry(walk.xy_m, rng)
    pf = ParticleFilter(
        radio_map, n_particles, seed=_seed(seed, index, _STREAM_FILTER), **filter_opts
    )
    if start is not None:
        pf.reset_gaussian(*start)
    n = len(walk.xy_m)
    err, inside, conv = np.empty(n), np.zeros(n, bool), np.zeros(n, bool)
    est = np.empty((n, 2))
    floor = np.full(n, -1, np.int64)
    injected_early = updates_early = 0
    for k in range(n):
        if k == SKIP_SCANS:
            injected_early, updates_early = pf.stats.injected, pf.stats.updates
        if k > 0:
            dx, dy, dth = odom[k - 1]
            pf.predict(float(dx), float(dy), float(dth))
        if glitch is not None and k == glitch[0]:
            pf.predict(glitch[1], 0.0, 0.0)
        row = walk.rss_dbm[k]
        if known_floor and walk.floor is not None:
            pf.set_floor(int(walk.floor[k]))
        heard = np.flatnonzero(~np.isnan(row))
        if keep is not None and keep[k] >= 0:
            heard = strongest(row, int(keep[k]))
        pf.update({names[j]: float(row[j]) for j in heard})
        pose = pf.estimate()
        est[k] = pose.x, pose.y
        tx, ty = walk.xy_m[k]
        err[k] = math.hypot(pose.x - tx, pose.y - ty)
        inside[k] = _inside_95(pose, tx, ty)
        conv[k] = pose.converged
        if pose.floor is not None:
            floor[k] = pose.floor
    return {
        "floors": floor,
        "errors": err,
        "estimates": est,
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


def _cut(walks: list[Walk], max_walks: int | None, max_scans: int | None) -> list[Walk]:
    if max_walks is not None:
        walks = walks[:max_walks]
    if max_scans is not None:
        walks = [
            Walk(w.name, w.xy_m[:max_scans], w.rss_dbm[:max_scans], w.floor[:max_scans])
            if w.floor is not None
            else Walk(w.name, w.xy_m[:max_scans], w.rss_dbm[:max_scans])
            for w in walks
        ]
    return walks


def subset(train: Sequence[Walk], density: str) -> list[Walk]:
    """The training walks of a sparse survey: ``third`` = walks 1, 4, 7, ... (``[::3]``);
    ``two_thirds`` = all but walks 3, 6, 9, ...; ``full`` = all."""
    if density == "third":
        return list(train[::3])
    if density == "two_thirds":
        return [w for i, w in enumerate(train) if i % 3 != 2]
    if density == "full":
        return list(train)
    raise ValueError(f"unknown density {density!r}")


def run_filter(
    radio_map: Any,
    test: Sequence[Walk],
    names: Sequence[str],
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
    known_floor: bool = False,
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Every test walk through a fresh filter: (``filter`` figures, ``filter_detail``, raw
    per-walk results with the scored errors, floors and truth floors)."""
    errs, inside, conv, raws = [], [], [], []
    injected = updates = injected_late = updates_late = 0
    radius_m = None
    for w_i, walk in enumerate(test):
        r = run_walk(radio_map, walk, names, n_particles, seed, w_i, opts, known_floor)
        radius_m = r["converged_radius_m"]
        injected_late += r["injected_late"]
        updates_late += r["updates_late"]
        errs.append(r["errors"][SKIP_SCANS:])
        inside.append(r["inside"][SKIP_SCANS:])
        conv.append(r["converged"][SKIP_SCANS:])
        injected += r["injected"]
        updates += r["updates"]
        raws.append(r)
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
    return filt, detail, {"walks": raws, "errors": e}


def run_floor(
    floor: int,
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
    max_walks: int | None,
    max_scans: int | None,
    sparse: bool,
    data_dir: Path | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """One floor: the full survey's filter and baselines, and its sparse surveys.
    Returns the ``floor<F>`` object and the full survey's scored filter errors (m)."""
    from haskond.radiomap import RadioMap

    t0 = time.perf_counter()
    d = data_dir or FLOOR_DIRS[floor]
    train, test = load("train", d), _cut(load("test", d), max_walks, max_scans)
    names = bssids(train[0].rss_dbm.shape[1])
    pos, rss, cell = cell_samples(train)
    radio_map = RadioMap.from_samples(pos, names, rss)
    cell_pos, det, all_mean, keep = knn_maps(pos, rss, cell)
    filt, detail, raw = run_filter(radio_map, test, names, n_particles, seed, opts)
    knn_e, knn_all_e = [], []
    for walk in test:
        scans = walk.rss_dbm[SKIP_SCANS:, keep]
        truth = walk.xy_m[SKIP_SCANS:]
        for out, fp in ((knn_e, det), (knn_all_e, all_mean)):
            if len(scans):
                est = uji.knn_locate(cell_pos, fp, scans, k=3, missing_dbm=KNN_MISSING_DBM)
                out.append(np.hypot(*(est - truth).T))
    result: dict[str, Any] = {
        "map": {"landmarks": radio_map.n_landmarks, "aps": radio_map.n_aps},
        "filter": filt,
        "filter_detail": detail,
        "knn": _stats(np.concatenate(knn_e)),
        "knn_all_scans": _stats(np.concatenate(knn_all_e)),
    }
    if sparse:
        result["sparse"] = {}
        for density in DENSITIES:
            part = subset(train, density)
            p_pos, p_rss, _ = cell_samples(part)
            p_map = RadioMap.from_samples(p_pos, names, p_rss)
            p_filt, p_detail, _ = run_filter(p_map, test, names, n_particles, seed, opts)
            result["sparse"][density] = {
                "map": {
                    "walks": len(part),
                    "landmarks": p_map.n_landmarks,
                    "aps": p_map.n_aps,
                },
                "filter": p_filt,
                "filter_detail": p_detail,
            }
    result["time_s"] = round(time.perf_counter() - t0, 3)
    return result, raw["errors"]


def strongest(row_dbm: np.ndarray, n: int) -> np.ndarray:
    """Column indexes of the ``n`` strongest detected APs of a scan (NaN = not detected),
    strongest first; ties broken by column (stable)."""
    heard = np.flatnonzero(~np.isnan(row_dbm))
    order = np.argsort(-row_dbm[heard], kind="stable")
    return heard[order[: max(n, 0)]]


def thin_plan(n_scans: int) -> np.ndarray:
    """Per scan of a walk the APs kept (-1: all): every ``THIN_EVERY``-th stretch of
    ``THIN_STRETCH`` scans, from stretch ``THIN_PHASE`` on, keeps ``THIN_KEEP`` strongest
    APs on its scans in turn (0: an empty scan)."""
    keep = np.full(n_scans, -1, np.int64)
    for k in range(n_scans):
        s, j = divmod(k, THIN_STRETCH)
        if s % THIN_EVERY == THIN_PHASE:
            keep[k] = THIN_KEEP[j]
    return keep


def run_thinned(
    radio_map: Any,
    test: Sequence[Walk],
    names: Sequence[str],
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
) -> dict[str, Any]:
    """Every test walk with stretches of near-empty scans (``thin_plan``): per thinned scan
    the *jump*, the estimate's displacement beyond the walk's own (true) motion,
    ``|(est_k - est_k-1) - (truth_k - truth_k-1)|``, against the same on the untouched
    scored scans; the errors on the thinned scans and on the ``THIN_STRETCH`` scans after."""
    jump_t, jump_n, err_t, err_after, err_all, inside_t = [], [], [], [], [], []
    for w_i, walk in enumerate(test):
        keep = thin_plan(len(walk.xy_m))
        r = run_walk(radio_map, walk, names, n_particles, seed, w_i, opts, keep=keep)
        est, truth = r["estimates"], walk.xy_m
        jump = np.zeros(len(truth))
        jump[1:] = np.hypot(*(np.diff(est, axis=0) - np.diff(truth, axis=0)).T)
        thin = keep >= 0
        after = np.zeros(len(truth), bool)
        for k in np.flatnonzero(thin[:-1] & ~thin[1:]) + 1:
            after[k : k + THIN_STRETCH] = True
        scored = np.arange(len(truth)) >= SKIP_SCANS
        jump_t.append(jump[thin & scored])
        jump_n.append(jump[~thin & ~after & scored])
        err_t.append(r["errors"][thin & scored])
        err_after.append(r["errors"][after & scored])
        err_all.append(r["errors"][scored])
        inside_t.append(r["inside"][thin & scored])
    jt, jn, et = (np.concatenate(a) for a in (jump_t, jump_n, err_t))
    return {
        "thinned_scans": int(jt.size),
        "jump_max_m": _fig(np.max, jt),
        "jump_mean_m": _fig(np.mean, jt),
        "jump_p95_m": _fig(_p95, jt),
        "untouched_jump_mean_m": _fig(np.mean, jn),
        "untouched_jump_p95_m": _fig(_p95, jn),
        "thinned_mean_m": _fig(np.mean, et),
        "thinned_p95_m": _fig(_p95, et),
        "thinned_inside_95_ellipse": _fig(np.mean, np.concatenate(inside_t)),
        "after_mean_m": _fig(np.mean, np.concatenate(err_after)),
        "mean_m": _fig(np.mean, np.concatenate(err_all)),
        "keep": list(THIN_KEEP),
    }


def _p95(a: np.ndarray) -> float:
    return float(np.percentile(a, 95))


def _fig(fn: Any, a: np.ndarray) -> float | None:
    """``fn(a)`` as a float, None for no values (walks cut shorter than a stretch)."""
    return float(fn(a)) if a.size else None


def wrong_start(radio_map: Any, xy_m: np.ndarray) -> np.ndarray:
    """A wrong place to start a walk from ``xy_m``: the landmark nearest the mirror image
    of it across the map's vertical centre line (the other wing), else across the
    horizontal one, else through the centre, the first at least ``WRONG_MIN_M`` away
    (the farthest of the three when none is)."""
    x0, y0, x1, y1 = radio_map.bounds
    x, y = float(xy_m[0]), float(xy_m[1])
    lm = np.asarray(radio_map.positions, dtype=np.float64)
    best = None
    for mx, my in ((x0 + x1 - x, y), (x, y0 + y1 - y), (x0 + x1 - x, y0 + y1 - y)):
        cand = lm[int(np.argmin(np.hypot(lm[:, 0] - mx, lm[:, 1] - my)))]
        d = math.hypot(cand[0] - x, cand[1] - y)
        if d >= WRONG_MIN_M:
            return cand
        if best is None or d > best[0]:
            best = (d, cand)
    assert best is not None
    return best[1]


def _leaving(e: np.ndarray) -> tuple[int, bool]:
    """Scans until the errors ``e`` (m) are first below ``LEFT_M`` (0: at once; their number
    + 1 when never), and whether they are."""
    ok = np.flatnonzero(e < LEFT_M)
    return (int(ok[0]), True) if ok.size else (len(e) + 1, False)


def _left_figures(
    scans: list[int], left: list[bool], inside_off: list[np.ndarray]
) -> dict[str, Any]:
    """The leaving figures of a failure-mode case: per walk ``_leaving``'s scans and flag,
    and the inside-95 flags of the scans still ``LEFT_M`` or more off."""
    io = np.concatenate(inside_off) if inside_off else np.zeros(0, bool)
    return {
        "left_fraction": float(np.mean(left)) if left else None,
        "scans_to_left_max": int(max(scans)) if scans else None,
        "scans_to_left_mean": float(np.mean(scans)) if scans else None,
        "scans_to_left": scans,
        "off_scans": int(io.size),
        "off_inside_95_ellipse": float(io.mean()) if io.size else None,
    }


def run_wrong_wing(
    radio_map: Any,
    test: Sequence[Walk],
    names: Sequence[str],
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
) -> dict[str, Any]:
    """Every test walk started with the whole belief locked on a wrong place
    (``wrong_start``, the true heading, pose covariance ``WRONG_COV``): per walk the scans
    until the error is first below ``LEFT_M`` (the walk's length + 1 when never), and
    whether the pose's 95 % ellipse held the truth while it was off."""
    from bench.real_uji import headings

    scans, offsets, inside_off, err_all, left = [], [], [], [], []
    for w_i, walk in enumerate(test):
        wx, wy = wrong_start(radio_map, walk.xy_m[0])
        th = float(headings(walk.xy_m)[0])
        start = (float(wx), float(wy), th, np.diag(WRONG_COV))
        r = run_walk(radio_map, walk, names, n_particles, seed, w_i, opts, start=start)
        e = r["errors"]
        n, ok = _leaving(e)
        scans.append(n)
        left.append(ok)
        offsets.append(math.hypot(wx - walk.xy_m[0, 0], wy - walk.xy_m[0, 1]))
        inside_off.append(r["inside"][e >= LEFT_M])
        err_all.append(e)
    return {
        "walks": len(scans),
        "start_offset_mean_m": float(np.mean(offsets)),
        **_left_figures(scans, left, inside_off),
        "mean_m": float(np.concatenate(err_all).mean()),
        "left_m": LEFT_M,
    }


def run_glitch(
    radio_map: Any,
    test: Sequence[Walk],
    names: Sequence[str],
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
) -> dict[str, Any]:
    """Every test walk longer than ``GLITCH_AT`` + 5 scans, started on the truth (pose
    covariance ``WRONG_COV``), with an odometry glitch before scan ``GLITCH_AT``: a phantom
    forward move of ``GLITCH_M`` that carries the belief off while the recovery has
    learnt a correct belief's gap (the wrong lock of a walk in progress). Per walk the scans
    from the glitch until the error is below ``LEFT_M`` (0: at once; the rest of the walk
    + 1 when never), and the ellipse's coverage while it is not."""
    from bench.real_uji import headings

    scans, inside_off, err_after, left = [], [], [], []
    walks = [w for w in test if len(w.xy_m) > GLITCH_AT + 5]
    for w_i, walk in enumerate(walks):
        th = float(headings(walk.xy_m)[0])
        start = (float(walk.xy_m[0, 0]), float(walk.xy_m[0, 1]), th, np.diag(WRONG_COV))
        r = run_walk(
            radio_map, walk, names, n_particles, seed, w_i, opts,
            start=start, glitch=(GLITCH_AT, GLITCH_M),
        )  # fmt: skip
        e = r["errors"][GLITCH_AT:]
        n, ok = _leaving(e)
        scans.append(n)
        left.append(ok)
        inside_off.append(r["inside"][GLITCH_AT:][e >= LEFT_M])
        err_after.append(e)
    return {
        "walks": len(scans),
        **_left_figures(scans, left, inside_off),
        "mean_m": float(np.concatenate(err_after).mean()) if err_after else None,
        "glitch_m": GLITCH_M,
        "left_m": LEFT_M,
    }


def holed_map(samples: tuple[np.ndarray, np.ndarray], radio_map: Any, xy_m: np.ndarray) -> Any:
    """The map of ``samples`` (cell positions, rss: ``cell_samples``) without its landmarks
    within ``HOLE_M`` of ``xy_m`` (a place the survey did not cover), with ``radio_map``'s
    bounds (the robot can still be there)."""
    from haskond.radiomap import RadioMap

    pos, rss = samples
    keep = np.hypot(pos[:, 0] - xy_m[0], pos[:, 1] - xy_m[1]) >= HOLE_M
    return RadioMap.from_samples(
        pos[keep], bssids(rss.shape[1]), rss[keep], bounds=radio_map.bounds
    )


def hole_span(xy_m: np.ndarray) -> int:
    """The scans of a walk (from its first) before its truth is first ``HOLE_M`` or more
    from its start: the part of the walk spent in the hole of ``holed_map``."""
    d = np.hypot(xy_m[:, 0] - xy_m[0, 0], xy_m[:, 1] - xy_m[0, 1])
    out = np.flatnonzero(d >= HOLE_M)
    return int(out[0]) if out.size else len(xy_m)


def run_sparse_start(
    samples: tuple[np.ndarray, np.ndarray],
    radio_map: Any,
    test: Sequence[Walk],
    names: Sequence[str],
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
) -> dict[str, Any]:
    """Every test walk that leaves its start by ``HOLE_M``, started globally (uniform) on
    a map without the landmarks within ``HOLE_M`` of its first position (``holed_map``):
    the errors while the walk is in that hole (``hole_span``), the scans from its leaving
    until the error is below ``LEFT_M`` (0: at once; the rest of the walk + 1 when never),
    the ellipse's coverage while it is not (in the hole and after); ``hole_confident_wrong``:
    the fraction of the hole's scans whose error is ``LEFT_M`` or more *and* whose 95 %
    ellipse misses the truth (a confident wrong lock), ``hole_converged_wrong`` the same for
    the ``converged`` flag."""
    scans, left, inside_off, err_hole, err_all, conf_wrong, conv_wrong = [], [], [], [], [], [], []
    removed = []
    for w_i, walk in enumerate(test):
        h = hole_span(walk.xy_m)
        if h >= len(walk.xy_m):
            continue
        holed = holed_map(samples, radio_map, walk.xy_m[0])
        removed.append(len(radio_map.positions) - len(holed.positions))
        r = run_walk(holed, walk, names, n_particles, seed, w_i, opts)
        e = r["errors"]
        off = e >= LEFT_M
        n, ok = _leaving(e[h:])
        scans.append(n)
        left.append(ok)
        inside_off.append(r["inside"][off])
        err_hole.append(e[:h])
        err_all.append(e)
        conf_wrong.append(off[:h] & ~r["inside"][:h])
        conv_wrong.append(off[:h] & r["converged"][:h])
    cat = lambda a: np.concatenate(a) if a else np.zeros(0)  # noqa: E731
    return {
        "walks": len(scans),
        "hole_m": HOLE_M,
        "removed_landmarks_mean": float(np.mean(removed)) if removed else None,
        "hole_scans": int(cat(err_hole).size),
        "hole_mean_m": _fig(np.mean, cat(err_hole)),
        "hole_confident_wrong": _fig(np.mean, cat(conf_wrong)),
        "hole_converged_wrong": _fig(np.mean, cat(conv_wrong)),
        **_left_figures(scans, left, inside_off),
        "mean_m": _fig(np.mean, cat(err_all)),
        "left_m": LEFT_M,
    }


def run_failure_modes(
    floor: int,
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
    max_walks: int | None,
    max_scans: int | None,
) -> dict[str, Any]:
    """Floor ``floor``'s full-survey map and test walks: the ``thinned``, ``wrong_wing``,
    ``glitch`` and ``sparse_start`` cases (issue 16 §1, near-empty scans, wrong locks and a
    start the survey did not cover)."""
    from haskond.radiomap import RadioMap

    t0 = time.perf_counter()
    d = FLOOR_DIRS[floor]
    train, test = load("train", d), _cut(load("test", d), max_walks, max_scans)
    names = bssids(train[0].rss_dbm.shape[1])
    pos, rss, _ = cell_samples(train)
    radio_map = RadioMap.from_samples(pos, names, rss)
    out = {
        "thinned": run_thinned(radio_map, test, names, n_particles, seed, opts),
        "wrong_wing": run_wrong_wing(radio_map, test, names, n_particles, seed, opts),
        "glitch": run_glitch(radio_map, test, names, n_particles, seed, opts),
        "sparse_start": run_sparse_start(
            (pos, rss), radio_map, test, names, n_particles, seed, opts
        ),
    }
    out["time_s"] = round(time.perf_counter() - t0, 3)
    return out


def two_floor_map(floors: Sequence[int] = (5, 6)) -> tuple[Any, list[str]]:
    """The building's map: each floor's training walks binned as on one floor, one map
    with a ``floor`` per landmark (no transition areas declared)."""
    from haskond.radiomap import RadioMap

    pos_l, rss_l, floor_l = [], [], []
    names: list[str] = []
    for f in floors:
        train = load("train", FLOOR_DIRS[f])
        names = bssids(train[0].rss_dbm.shape[1])
        pos, rss, _ = cell_samples(train)
        pos_l.append(pos)
        rss_l.append(rss)
        floor_l.append(np.full(len(pos), f))
    radio_map = RadioMap.from_samples(
        np.concatenate(pos_l), names, np.concatenate(rss_l), floors=np.concatenate(floor_l)
    )
    return radio_map, names


def switch_delays(reported: np.ndarray, truth: np.ndarray) -> list[int]:
    """Per floor change of ``truth`` (the first scan on the new floor): scans until
    ``reported`` is right (0: right at once); the rest of the walk + 1 when never."""
    out = []
    for k in np.flatnonzero(np.diff(truth) != 0) + 1:
        nxt = np.flatnonzero(np.diff(truth[k:]) != 0)
        end = len(truth) if nxt.size == 0 else k + int(nxt[0]) + 1
        ok = np.flatnonzero(reported[k:end] == truth[k])
        out.append(int(ok[0]) if ok.size else end - k + 1)
    return out


def run_multifloor(
    n_particles: int,
    seed: int,
    opts: Mapping[str, Any],
    max_walks: int | None,
    max_scans: int | None,
) -> dict[str, Any]:
    """The lift rides on the two-floor map: the ``multifloor`` object (without
    ``single_floor_mean_m``)."""
    t0 = time.perf_counter()
    radio_map, names = two_floor_map()
    out: dict[str, Any] = {
        "map": {
            "landmarks": radio_map.n_landmarks,
            "aps": radio_map.n_aps,
            "floors": list(radio_map.floor_ids),
        }
    }
    for kind in ("test", "val"):
        walks = _cut(load(kind, MULTI_DIR), max_walks, max_scans)
        filt, detail, raw = run_filter(radio_map, walks, names, n_particles, seed, opts)
        right, delays = [], []
        per_walk = {}
        for walk, r in zip(walks, raw["walks"], strict=True):
            assert walk.floor is not None
            right.append(r["floors"][SKIP_SCANS:] == walk.floor[SKIP_SCANS:])
            d = switch_delays(r["floors"], walk.floor)
            delays += d
            per_walk[walk.name] = {
                "floor_correct": float(right[-1].mean()) if right[-1].size else None,
                "switch_delays": d,
            }
        filt["floor_correct"] = float(np.concatenate(right).mean())
        filt["switch_delay_scans_max"] = max(delays) if delays else None
        detail["switches"] = len(delays)
        detail["walks"] = per_walk
        block = {"filter": filt, "filter_detail": detail}
        if kind == "test":
            out.update(block)
            # the same rides with the true floor given before every scan: their error
            # without the floor question
            known, _, _ = run_filter(
                radio_map, walks, names, n_particles, seed, opts, known_floor=True
            )
            out["known_floor_mean_m"] = known["mean_m"]
        else:
            out["val"] = block
    out["time_s"] = round(time.perf_counter() - t0, 3)
    return out


def run(
    n_particles: int = 5000,
    seed: int = 0,
    filter_opts: Mapping[str, Any] | None = None,
    max_walks: int | None = None,
    max_scans: int | None = None,
    data_dir: Path = DATA_DIR,
    parts: Sequence[str] = ("floor5",),
    sparse: bool = False,
) -> dict[str, Any]:
    """The benchmark's ``parts`` (default: floor 5's full survey only, as before floor 6;
    the command line runs every part); returns the ``--json`` object (errors in metres)."""
    opts = dict(filter_opts or {})
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f"unknown part(s) {unknown}; choose from {list(PARTS)}")
    result: dict[str, Any] = {}
    single: list[np.ndarray] = []
    for floor in (5, 6):
        if f"floor{floor}" in parts:
            d = data_dir if floor == 5 else None
            block, errors = run_floor(
                floor, n_particles, seed, opts, max_walks, max_scans, sparse, d
            )
            result[f"floor{floor}"] = block
            single.append(errors)
    if "multifloor" in parts:
        multi = run_multifloor(n_particles, seed, opts, max_walks, max_scans)
        both = len(single) == 2
        multi["single_floor_mean_m"] = float(np.concatenate(single).mean()) if both else None
        result["multifloor"] = multi
    if "failure_modes" in parts:
        result["failure_modes"] = {
            f"floor{f}": run_failure_modes(f, n_particles, seed, opts, max_walks, max_scans)
            for f in (5, 6)
        }
    result["params"] = {
        "particles": n_particles,
        "seed": seed,
        "filter_opts": opts,
        "walks": max_walks,
        "scans": max_scans,
        "parts": list(parts),
        "skip_scans": SKIP_SCANS,
        "cell_m": CELL_M,
        "dataset": "WiFine floors 5 and 6 (IS2AI/WiFine 53b4b72): map = 15 train walks "
        "per floor, 20 test walks per floor; 6 test + 6 val walks between floors 5 and 6",
    }
    result["machine"] = machine()
    return result


def _floor_text(name: str, f: Mapping[str, Any]) -> list[str]:
    lines = [
        f"WiFine {name}: {f['map']['landmarks']} landmarks, {f['map']['aps']} APs",
        f"{'method':<22}{'mean_m':>8}{'median_m':>10}{'p95_m':>8}{'n':>6}",
    ]
    n = f["filter_detail"]["n"]
    rows = [("filter", f["filter"]), ("3-NN", f["knn"]), ("3-NN all scans", f["knn_all_scans"])]
    for density, block in f.get("sparse", {}).items():
        rows.append((f"filter, {density} ({block['map']['walks']} walks)", block["filter"]))
    for label, s in rows:
        lines.append(
            f"{label:<22}{s['mean_m']:>8.3f}{s['median_m']:>10.3f}{s['p95_m']:>8.3f}{n:>6}"
        )
    fl, d = f["filter"], f["filter_detail"]
    p95c = "-" if d["converged_p95_m"] is None else f"{d['converged_p95_m']:.2f} m"
    lines.append(
        f"filter: inside 95% ellipse {fl['inside_95_ellipse']:.3f}; converged "
        f"{fl['converged_fraction']:.3f} (p95 error when converged {p95c}, promised "
        f"{d['converged_radius_m'] or 0.0:.2f} m); injected/scan {fl['injected_per_scan']:.1f} "
        f"({d['injected_per_scan_after_5']:.1f} from scan {SKIP_SCANS + 1})"
    )
    for density, block in f.get("sparse", {}).items():
        lines.append(
            f"filter, {density}: inside 95% ellipse {block['filter']['inside_95_ellipse']:.3f}"
        )
    return lines


def _text(result: Mapping[str, Any]) -> str:
    p = result["params"]
    lines = [
        f"{p['particles']} particles, seed {p['seed']}, options {p['filter_opts'] or '{}'}; "
        f"scored from scan {p['skip_scans'] + 1}; targets: mean <= {TARGET_MEAN_M} m, "
        f"p95 <= {TARGET_P95_M} m (a third of the walks: mean <= {TARGET_SPARSE_MEAN_M} m)"
    ]
    for name in ("floor5", "floor6"):
        if name in result:
            lines += _floor_text(name.replace("floor", "floor "), result[name])
    m = result.get("multifloor")
    if m is not None:
        single = m["single_floor_mean_m"]
        ref = "-" if single is None else f"{single:.3f} m"
        lines.append(f"WiFine lift rides, floors {m['map']['floors']}: {m['map']['landmarks']} "
                     f"landmarks; single-floor mean {ref}; these rides with the floor "
                     f"known {m['known_floor_mean_m']:.3f} m")  # fmt: skip
        for label, block in (("test", m), ("val", m["val"])):
            s = block["filter"]
            lines.append(
                f"{label}: mean {s['mean_m']:.3f} m, median {s['median_m']:.3f} m, p95 "
                f"{s['p95_m']:.3f} m (n {block['filter_detail']['n']}); floor correct "
                f"{s['floor_correct']:.3f}; switch delay max {s['switch_delay_scans_max']} "
                f"scans over {block['filter_detail']['switches']} changes"
            )
        lines.append(
            f"targets: floor correct >= {TARGET_FLOOR_CORRECT}, switch within "
            f"{TARGET_SWITCH_SCANS} scans, mean <= {TARGET_MULTI_RATIO} x single-floor"
        )
    for name, fm in result.get("failure_modes", {}).items():
        t, ww, g, ss = fm["thinned"], fm["wrong_wing"], fm["glitch"], fm["sparse_start"]
        floor = name.replace("floor", "floor ")
        lines.append(
            f"{floor} thinned ({t['thinned_scans']} scans kept to {t['keep']} APs): jump max "
            f"{_m(t['jump_max_m'])}, mean {_m(t['jump_mean_m'])}, p95 {_m(t['jump_p95_m'])} "
            f"(untouched scans: mean {_m(t['untouched_jump_mean_m'])}, p95 "
            f"{_m(t['untouched_jump_p95_m'])}); error on them {_m(t['thinned_mean_m'])}, "
            f"after {_m(t['after_mean_m'])}, all {_m(t['mean_m'])}"
        )
        for label, c in (("wrong wing", ww), (f"odometry glitch {GLITCH_M} m", g)):
            if not c["walks"]:
                continue
            lines.append(
                f"{floor} {label} ({c['walks']} walks): left (< {c['left_m']} m) on "
                f"{c['left_fraction']:.2f} of walks, scans to leave max "
                f"{c['scans_to_left_max']}, mean {c['scans_to_left_mean']:.1f}; inside 95% "
                f"while off {_m(c['off_inside_95_ellipse'], '')} ({c['off_scans']} scans)"
            )
        if ss["walks"]:
            lines.append(
                f"{floor} sparse start ({ss['walks']} walks, landmarks within {HOLE_M} m of "
                f"the start removed, {ss['removed_landmarks_mean']:.1f} on average): in the "
                f"hole ({ss['hole_scans']} scans) mean {_m(ss['hole_mean_m'])}, confidently "
                f"wrong {_m(ss['hole_confident_wrong'], '')}, converged and wrong "
                f"{_m(ss['hole_converged_wrong'], '')}; after it within {LEFT_M} m in max "
                f"{ss['scans_to_left_max']}, mean {ss['scans_to_left_mean']:.1f} scans; "
                f"inside 95% while off {_m(ss['off_inside_95_ellipse'], '')}; all "
                f"{_m(ss['mean_m'])}"
            )
    return "\n".join(lines)


def _m(v: float | None, unit: str = " m") -> str:
    """A figure for the text output: two decimals and ``unit``, ``-`` for None."""
    return "-" if v is None else f"{v:.2f}{unit}"


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    ap = parser("Particle filter vs single-scan 3-NN on WiFine floors 5 and 6, and lift rides.")
    ap.add_argument("--particles", type=int, default=5000, help="particles per filter")
    ap.add_argument("--seed", type=int, default=0, help="seed of filters and odometry noise")
    ap.add_argument("--walks", type=int, default=None, help="only the first N test walks")
    ap.add_argument("--scans", type=int, default=None, help="only the first N scans of each")
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to run")
    ap.add_argument("--no-sparse", action="store_true", help="skip the sparse surveys")
    ap.add_argument(
        "--filter-opt", action="append", default=[], metavar="KEY=VALUE",
        help="keyword option for ParticleFilter (repeatable)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    try:
        opts = parse_filter_opts(args.filter_opt)
    except ValueError as err:
        ap.error(str(err))
    result = run(
        args.particles, args.seed, opts, args.walks, args.scans,
        parts=args.parts, sparse=not args.no_sparse,
    )  # fmt: skip
    emit(result, args.json, _text(result))


if __name__ == "__main__":
    main()
