"""Real-data accuracy: the particle filter against single-scan 3-NN on the UJI library dataset.

Data: UJI library long-term WiFi dataset, month 02 (Mendoza-Silva et al., Data 2018, 3(1):3;
doi:10.5281/zenodo.1066041; CC-BY-4.0), bundled in ``bench/data/`` (see its README.md).

Per floor (3 and 5):

* **Radio map**: ``RadioMap.from_samples`` on the training set ``trn01`` (24 positions x 12
  samples): grouped by position, per AP mean/std/count of detected values, APs never detected
  on that floor dropped. Map bounds are the contract's default (landmarks +- 1 m margin).
* **(a) static** (the paper's stationary setting), test set ``tst01``: its rows are grouped by
  position (24 points x 12 samples). Each point gets a fresh filter, reset uniformly over the
  map, that takes the point's scans one after another in time order, with ``predict(0, 0, 0)``
  between two scans; the error of the final estimate is that point's error (n = 24 per floor).
  Had a point fewer than ``STATIC_MIN_SCANS`` scans, its scans would be cycled up to that
  number (not the case with tst01). 3-NN locates every single scan of tst01 (n = 288).
* **(b) walk**, test set ``tst04`` in time order (408 samples: 67 stops of 6 scans, 0.89 m
  apart, with two 15 m transfers between lines). Heading ``theta_rad`` (REP-103: counter-
  clockwise from the map's +x axis) of sample k is the direction of the last non-zero
  ground-truth displacement arriving at or before k; before the first move it is the first
  move's direction. Odometry for step k is the true displacement rotated into the frame of
  pose k-1, ``(dx, dy) = R(-theta[k-1]) (p[k] - p[k-1])``, ``dtheta = wrap(theta[k] -
  theta[k-1])``, plus seeded Gaussian noise: sigma = ``ODOM_NOISE_FRAC`` (5%) of the step
  length on each of dx and dy, and 5% of ``|dtheta|`` on dtheta (a stop adds no noise). The
  filter starts uniform over the map (global localisation); each step is predict (from the
  second sample on), update, estimate. The error counts **every** step, from the first scan
  on, for the filter and for 3-NN (n = 408), so the figure includes the filter's initial
  convergence. An extra key ``mean_m_after_warmup`` gives the mean without the first
  ``WALK_WARMUP_STEPS`` steps (two stops), for both methods.
* **Calibration** (issue 9 §3), in each filter entry, over the scans from the 6th of each
  static point (its 6th to 12th estimates) and of the walk: ``inside_95_ellipse``, the
  fraction whose truth lies in the pose's 95 % ellipse (Mahalanobis distance squared under
  the x-y block of ``cov`` at most 5.991); ``converged_fraction``, the fraction flagged
  ``converged``; ``converged_p95_m``, the p95 error of those; ``converged_radius_m``, the
  radius the flag promises on that map.

``--filter-opt KEY=VALUE`` (repeatable) passes keyword options to ``ParticleFilter``; values
``true``/``false``/``none`` and numbers are parsed, anything else stays a string. Seeds of
the per-point filters and of the odometry noise derive from ``--seed`` with
``numpy.random.SeedSequence([seed, floor, ...])``.

    python bench/real_uji.py [--particles 1000] [--seed 0] [--floors 3 5] [--json]
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/real_uji.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import uji
from bench.common import emit, machine, parser

ODOM_NOISE_FRAC = 0.05  # odometry noise sigma as a fraction of the true increment
STATIC_MIN_SCANS = 12  # a static point with fewer scans cycles through them up to this many
WALK_WARMUP_STEPS = 12  # the first two stops of the walk: left out of mean_m_after_warmup only
CALIB_SKIP_SCANS = 5  # issue 9 §3: the calibration figures count from the 6th scan on
CHI2_2D_95 = 5.991464547107979  # 95 % quantile of chi-square with 2 degrees of freedom
TARGET_RATIO = 0.75  # issue 2 §5: filter mean error at least 25% below 3-NN's
_STREAM_STATIC = 1  # SeedSequence stream tags: one per use of randomness
_STREAM_WALK_FILTER = 2
_STREAM_WALK_ODOM = 3


def _seed(*key: int) -> int:
    """A 32-bit seed from the integer key (independent streams for distinct keys)."""
    return int(np.random.SeedSequence(list(key)).generate_state(1)[0])


def parse_filter_opts(items: Sequence[str]) -> dict[str, Any]:
    """``["KEY=VALUE", ...]`` -> keyword options; bools, None, ints and floats are parsed.

    Raises ``ValueError`` for an item without ``=`` or with an empty key.
    """
    opts: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--filter-opt expects KEY=VALUE, got {item!r}")
        opts[key] = _parse_value(text.strip())
    return opts


def _parse_value(text: str) -> Any:
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def headings(xy_m: np.ndarray) -> np.ndarray:
    """Heading (rad, REP-103) at each of the (S, 2) positions: direction of travel.

    The direction of the last non-zero displacement arriving at or before each sample;
    before the first move, the first move's direction; 0 if the path never moves.
    """
    d = np.diff(np.asarray(xy_m, dtype=np.float64), axis=0)
    moved = np.hypot(d[:, 0], d[:, 1]) > 0.0
    theta = np.zeros(len(xy_m))
    if not moved.any():
        return theta
    step_heading = np.arctan2(d[:, 1], d[:, 0])
    current = float(step_heading[np.argmax(moved)])
    theta[0] = current
    for k in range(1, len(xy_m)):
        if moved[k - 1]:
            current = float(step_heading[k - 1])
        theta[k] = current
    return theta


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def walk_odometry(
    xy_m: np.ndarray, rng: np.random.Generator | None, noise_frac: float = ODOM_NOISE_FRAC
) -> tuple[np.ndarray, np.ndarray]:
    """Odometry increments along a ground-truth path, in the frame of the previous pose.

    ``xy_m`` (S, 2) m. Returns ``(theta_rad (S,), odom (S-1, 3))``, row k-1 of ``odom``
    being ``(dx_m, dy_m, dtheta_rad)`` from pose k-1 to pose k. With ``rng``, Gaussian noise
    of sigma ``noise_frac`` x step length is added to dx and dy, and ``noise_frac`` x
    ``|dtheta|`` to dtheta; ``rng=None`` gives the exact increments.
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    theta = headings(xy)
    d = np.diff(xy, axis=0)
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    odom = np.empty((len(d), 3))
    odom[:, 0] = c * d[:, 0] + s * d[:, 1]
    odom[:, 1] = -s * d[:, 0] + c * d[:, 1]
    odom[:, 2] = wrap_angle(np.diff(theta))
    if rng is not None:
        length = np.hypot(d[:, 0], d[:, 1])
        noise = rng.standard_normal((len(d), 3))
        odom[:, 0] += noise[:, 0] * noise_frac * length
        odom[:, 1] += noise[:, 1] * noise_frac * length
        odom[:, 2] += noise[:, 2] * noise_frac * np.abs(odom[:, 2])
    return theta, odom


class Calibration:
    """Per scored scan (from the 6th scan of a point or of the walk): the error (m), whether
    the truth lies in the pose's 95 % ellipse, whether the pose was ``converged``."""

    def __init__(self) -> None:
        self.errors: list[float] = []
        self.inside: list[bool] = []
        self.converged: list[bool] = []
        self.radius_m: float | None = None

    def add(self, pose: Any, x_m: float, y_m: float) -> None:
        """Score one pose against the truth ``(x_m, y_m)``."""
        ex, ey = x_m - pose.x, y_m - pose.y
        c = np.asarray(pose.cov, dtype=np.float64)[:2, :2]
        det = c[0, 0] * c[1, 1] - c[0, 1] * c[1, 0]
        # Mahalanobis distance squared under the x-y block (a degenerate ellipse holds nothing)
        d2 = (
            (c[1, 1] * ex * ex - 2 * c[0, 1] * ex * ey + c[0, 0] * ey * ey) / det
            if det > 0
            else math.inf
        )
        self.errors.append(math.hypot(ex, ey))
        self.inside.append(d2 <= CHI2_2D_95)
        self.converged.append(bool(pose.converged))

    def figures(self) -> dict[str, float | None]:
        """``inside_95_ellipse``, ``converged_fraction``, ``converged_p95_m`` (None when never
        converged) and the promised ``converged_radius_m``."""
        e, conv = np.asarray(self.errors), np.asarray(self.converged, bool)
        return {
            "inside_95_ellipse": float(np.mean(self.inside)) if self.inside else None,
            "converged_fraction": float(conv.mean()) if conv.size else None,
            "converged_p95_m": float(np.percentile(e[conv], 95)) if conv.any() else None,
            "converged_radius_m": self.radius_m,
        }


def _knn_errors(fp: uji.Fingerprints, test: uji.Samples) -> np.ndarray:
    """3-NN error (m) of every single scan of ``test`` on the map ``fp``."""
    scans = uji.align(test.rss_dbm, test.bssids, fp.bssids)
    est = uji.knn_locate(fp.positions, fp.rss_dbm, scans, k=3)
    return np.hypot(est[:, 0] - test.xy_m[:, 0], est[:, 1] - test.xy_m[:, 1])


def _walk_stats(errors_m: np.ndarray) -> dict[str, float | int | None]:
    """``uji.error_stats`` of all steps plus ``mean_m_after_warmup`` (None if none left)."""
    after = errors_m[WALK_WARMUP_STEPS:]
    return {
        **uji.error_stats(errors_m),
        "mean_m_after_warmup": float(after.mean()) if after.size else None,
    }


def _check_same_map(radio_map: Any, fp: uji.Fingerprints) -> str | None:
    """Why ``radio_map`` differs from the numpy grouping ``fp`` (None if it does not)."""
    if sorted(radio_map.bssids) != sorted(fp.bssids):
        return f"APs differ: RadioMap {len(radio_map.bssids)}, numpy {len(fp.bssids)}"
    pos = np.asarray(radio_map.positions, dtype=np.float64)
    if pos.shape != fp.positions.shape:
        return f"landmarks differ: RadioMap {pos.shape[0]}, numpy {fp.positions.shape[0]}"
    # Match landmarks by position and APs by BSSID before comparing means.
    li = np.array([int(np.argmin(np.hypot(*(pos - p).T))) for p in fp.positions])
    if not np.allclose(pos[li], fp.positions, atol=1e-6):
        return "landmark positions differ"
    col = {b: j for j, b in enumerate(radio_map.bssids)}
    aj = np.array([col[b] for b in fp.bssids])
    rss = np.asarray(radio_map.rss, dtype=np.float64)[np.ix_(li, aj)]
    if not np.allclose(rss, fp.rss_dbm, atol=1e-9, equal_nan=True):
        return "mean RSS differs"
    return None


def run_static(
    radio_map: Any,
    test: uji.Samples,
    n_particles: int,
    seed: int,
    floor: int,
    filter_opts: Mapping[str, Any],
    max_points: int | None = None,
    calib: Calibration | None = None,
) -> tuple[np.ndarray, int]:
    """(a): final-estimate error (m) of each static point, and the number of ignored scans."""
    from haskond.filter import ParticleFilter

    points, group = uji.group_positions(test.xy_m)
    n_points = len(points) if max_points is None else min(max_points, len(points))
    errors = np.empty(n_points)
    ignored = 0
    for i in range(n_points):
        rows = np.flatnonzero(group == i)
        rows = rows[np.argsort(test.tms[rows], kind="stable")]
        scans = [test.scan(int(r)) for r in rows]
        pf = ParticleFilter(
            radio_map, n_particles, seed=_seed(seed, floor, _STREAM_STATIC, i), **filter_opts
        )
        pf.reset_uniform()
        for j in range(max(len(scans), STATIC_MIN_SCANS)):
            if j > 0:
                pf.predict(0.0, 0.0, 0.0)
            if pf.update(scans[j % len(scans)]) is False:
                ignored += 1
            if calib is not None and j >= CALIB_SKIP_SCANS:
                calib.add(pf.estimate(), points[i, 0], points[i, 1])
        pose = pf.estimate()
        errors[i] = math.hypot(pose.x - points[i, 0], pose.y - points[i, 1])
    return errors, ignored


def run_walk(
    radio_map: Any,
    walk: uji.Samples,
    n_particles: int,
    seed: int,
    floor: int,
    filter_opts: Mapping[str, Any],
    calib: Calibration | None = None,
) -> tuple[np.ndarray, int]:
    """(b): error (m) of the filter's estimate at every walk step, and the ignored scans."""
    from haskond.filter import ParticleFilter

    _, odom = walk_odometry(walk.xy_m, np.random.default_rng(_seed(seed, floor, _STREAM_WALK_ODOM)))
    pf = ParticleFilter(
        radio_map, n_particles, seed=_seed(seed, floor, _STREAM_WALK_FILTER), **filter_opts
    )
    pf.reset_uniform()
    errors = np.empty(len(walk))
    ignored = 0
    for k in range(len(walk)):
        if k > 0:
            dx, dy, dtheta = odom[k - 1]
            pf.predict(float(dx), float(dy), float(dtheta))
        if pf.update(walk.scan(k)) is False:
            ignored += 1
        pose = pf.estimate()
        errors[k] = math.hypot(pose.x - walk.xy_m[k, 0], pose.y - walk.xy_m[k, 1])
        if calib is not None and k >= CALIB_SKIP_SCANS:
            calib.add(pose, walk.xy_m[k, 0], walk.xy_m[k, 1])
    if calib is not None:
        calib.radius_m = getattr(pf, "converged_radius_m", None)
    return errors, ignored


def run(
    floors: Sequence[int] = uji.FLOORS,
    n_particles: int = 1000,
    seed: int = 0,
    filter_opts: Mapping[str, Any] | None = None,
    knn_only: bool = False,
    max_points: int | None = None,
    max_steps: int | None = None,
    data_dir: Path = uji.DATA_DIR,
) -> dict[str, Any]:
    """The whole benchmark; returns the ``--json`` object (errors in metres).

    ``max_points`` / ``max_steps`` cut (a) and (b) short for quick checks (3-NN is cut the
    same way: the static points' scans, the walk's first steps). ``knn_only`` skips the
    filter (``"filter": None``) and needs no haskond module.
    """
    opts = dict(filter_opts or {})
    trn, tst01, tst04 = (uji.load_set(n, data_dir) for n in ("trn01", "tst01", "tst04"))
    result: dict[str, Any] = {}
    warnings: list[str] = []
    for floor in floors:
        t0 = time.perf_counter()
        train = trn.on_floor(floor)
        static = tst01.on_floor(floor)
        walk = tst04.on_floor(floor).in_time_order()
        if max_points is not None:
            points, group = uji.group_positions(static.xy_m)
            static = static.select(group < min(max_points, len(points)))
        if max_steps is not None:
            walk = walk.select(np.arange(min(max_steps, len(walk))))
        fp = uji.fingerprints(train)
        floor_result: dict[str, Any] = {
            "map": {"landmarks": int(fp.positions.shape[0]), "aps": len(fp.bssids)},
            "static": {"filter": None, "knn": uji.error_stats(_knn_errors(fp, static))},
            "walk": {"filter": None, "knn": _walk_stats(_knn_errors(fp, walk))},
        }
        if not knn_only:
            from haskond.radiomap import RadioMap

            radio_map = RadioMap.from_samples(train.xy_m, list(train.bssids), train.rss_dbm)
            why = _check_same_map(radio_map, fp)
            if why is not None:
                warnings.append(f"floor {floor}: RadioMap.from_samples != numpy grouping: {why}")
            cal_a, cal_b = Calibration(), Calibration()
            err_a, ign_a = run_static(
                radio_map, static, n_particles, seed, floor, opts, calib=cal_a
            )
            err_b, ign_b = run_walk(radio_map, walk, n_particles, seed, floor, opts, calib=cal_b)
            cal_a.radius_m = cal_b.radius_m
            floor_result["static"]["filter"] = {
                **uji.error_stats(err_a),
                "ignored_scans": ign_a,
                **cal_a.figures(),
            }
            floor_result["walk"]["filter"] = {
                **_walk_stats(err_b),
                "ignored_scans": ign_b,
                **cal_b.figures(),
            }
        floor_result["time_s"] = round(time.perf_counter() - t0, 3)
        result[f"floor{floor}"] = floor_result
    result["params"] = {
        "particles": n_particles,
        "seed": seed,
        "filter_opts": opts,
        "odom_noise_frac": ODOM_NOISE_FRAC,
        "dataset": "UJI library month 02: map trn01, static tst01, walk tst04",
    }
    result["warnings"] = warnings
    result["machine"] = machine()
    return result


def _text(result: Mapping[str, Any]) -> str:
    """The human-readable table of ``result``."""
    p = result["params"]
    lines = [
        f"UJI library month 02: {p['particles']} particles, seed {p['seed']}, "
        f"filter options {p['filter_opts'] or '{}'}",
        "static = tst01 (filter: final estimate per point; 3-NN: every scan); "
        "walk = tst04 in time order, every step",
        f"{'floor':<6}{'test':<8}{'method':<8}{'mean_m':>8}{'median_m':>10}{'p95_m':>8}"
        f"{'max_m':>8}{'n':>6}  vs 3-NN",
    ]
    for key, floor in result.items():
        if not key.startswith("floor"):
            continue
        for test in ("static", "walk"):
            knn = floor[test]["knn"]
            for method, stats in (("filter", floor[test]["filter"]), ("3-NN", knn)):
                if stats is None:
                    continue
                verdict = ""
                if method == "filter":
                    ratio = stats["mean_m"] / knn["mean_m"]
                    met = "target met" if ratio <= TARGET_RATIO else "target missed"
                    verdict = f"  {ratio:.2f} ({met}: <= {TARGET_RATIO:.2f})"
                lines.append(
                    f"{key[5:]:<6}{test:<8}{method:<8}{stats['mean_m']:>8.3f}"
                    f"{stats['median_m']:>10.3f}{stats['p95_m']:>8.3f}{stats['max_m']:>8.3f}"
                    f"{stats['n']:>6}{verdict}"
                )
    lines.extend(f"warning: {w}" for w in result["warnings"])
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    ap = parser("Particle filter vs single-scan 3-NN on the real UJI library dataset.")
    ap.add_argument("--particles", type=int, default=1000, help="particles per filter")
    ap.add_argument("--seed", type=int, default=0, help="seed of filters and odometry noise")
    ap.add_argument("--floors", type=int, nargs="+", choices=uji.FLOORS, default=list(uji.FLOORS))
    ap.add_argument(
        "--filter-opt",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword option for ParticleFilter (repeatable), e.g. sigma_db=6 paper=true",
    )
    ap.add_argument("--knn-only", action="store_true", help="only the 3-NN baseline")
    ap.add_argument("--max-points", type=int, default=None, help="(a): first N static points")
    ap.add_argument("--max-steps", type=int, default=None, help="(b): first N walk steps")
    args = ap.parse_args(argv)
    try:
        opts = parse_filter_opts(args.filter_opt)
    except ValueError as err:
        ap.error(str(err))
    result = run(
        args.floors,
        args.particles,
        args.seed,
        opts,
        knn_only=args.knn_only,
        max_points=args.max_points,
        max_steps=args.max_steps,
    )
    emit(result, args.json, _text(result))


if __name__ == "__main__":
    main()
