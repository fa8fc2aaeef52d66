"""Accuracy of the AP position fit (sensdug.apfit) on simulated floors with known APs.

Each floor is a ``--width`` x ``--depth`` m room surveyed on a ``--grid`` m grid; APs are
placed uniformly inside it, each with its own RSS at 1 m and path-loss exponent. A survey
position hears an AP at the log-distance level (true AP height ``--ap-height`` m above the
receivers, so the fit's default 1 m height is slightly wrong, as it would be in a real
building) plus log-normal shadowing (``--shadowing`` dB, fixed per position and AP) plus the
mean of ``--scans`` scans' noise (``--scan-noise`` dB each); levels under ``--sensitivity``
dBm are not heard. Each AP's heard positions go through the real fit (landmark means, as
``konsens aps estimate`` gives them); the error is the distance of the fitted position from
the true one. Target (issue 8): median <= 1.5 m on a 1.5 m grid with 3 dB shadowing.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `python bench/...` works

import time

import numpy as np

from bench.common import emit, machine, parser
from sensdug.apfit import FitOptions, fit_ap


def simulate_floor(args: object, rng: np.random.Generator) -> list[tuple[np.ndarray, ...]]:
    """One floor: per AP (true xy, survey xy heard, mean RSS heard)."""
    a = args  # argparse namespace
    xs = np.arange(0.0, a.width + 1e-9, a.grid)
    ys = np.arange(0.0, a.depth + 1e-9, a.grid)
    grid = np.array([(x, y) for x in xs for y in ys])
    out = []
    for _ in range(a.aps_per_floor):
        ap = rng.uniform([0.0, 0.0], [a.width, a.depth])
        p0 = rng.uniform(-45.0, -30.0)
        n = rng.uniform(2.0, 3.5)
        r = np.sqrt(np.sum((grid - ap) ** 2, axis=1) + a.ap_height**2)
        level = p0 - 10.0 * n * np.log10(r)
        level += rng.normal(0.0, a.shadowing, len(grid))
        level += rng.normal(0.0, a.scan_noise, len(grid)) / np.sqrt(a.scans)
        heard = level >= a.sensitivity
        out.append((ap, grid[heard], np.clip(level[heard], -120.0, 0.0)))
    return out


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--floors", type=int, default=4, help="floors per seed (default 4)")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..S-1 (default 3)")
    p.add_argument("--aps-per-floor", type=int, default=8)
    p.add_argument("--width", type=float, default=30.0, help="m (default 30)")
    p.add_argument("--depth", type=float, default=20.0, help="m (default 20)")
    p.add_argument("--grid", type=float, default=1.5, help="survey spacing, m (default 1.5)")
    p.add_argument("--shadowing", type=float, default=3.0, help="dB (default 3)")
    p.add_argument("--scan-noise", type=float, default=2.0, help="dB per scan (default 2)")
    p.add_argument("--scans", type=int, default=3, help="scans per position (default 3)")
    p.add_argument("--ap-height", type=float, default=1.5, help="true AP height, m")
    p.add_argument("--sensitivity", type=float, default=-90.0, help="dBm (default -90)")
    args = p.parse_args()
    options = FitOptions()
    errors, sigmas, unidentifiable = [], [], 0
    started = time.perf_counter()
    for seed in range(args.seeds):
        for floor in range(args.floors):
            rng = np.random.default_rng([seed, floor])
            for ap, xy, rss in simulate_floor(args, rng):
                fit = fit_ap(xy, rss, options)
                if not fit.ok:
                    unidentifiable += 1
                    continue
                errors.append(float(np.hypot(fit.x_m - ap[0], fit.y_m - ap[1])))
                sigmas.append(fit.sigma_pos_m)
    elapsed_s = time.perf_counter() - started
    err = np.array(errors)
    sig = np.array(sigmas)
    result = {
        "median_error_m": float(np.median(err)),
        "p90_error_m": float(np.percentile(err, 90)),
        "aps": len(errors),
        "max_error_m": float(err.max()),
        "unidentifiable": unidentifiable,
        "median_sigma_pos_m": float(np.median(sig)),
        "within_2_sigma": float(np.mean(err <= 2.0 * sig)),
        "fit_ms_per_ap": 1000.0 * elapsed_s / max(1, len(errors) + unidentifiable),
        "params": {k: v for k, v in vars(args).items() if k != "json"},
        "machine": machine(),
    }
    text = (
        f"AP position fit: {len(errors)} APs ({unidentifiable} unidentifiable) on "
        f"{args.seeds * args.floors} floors of {args.width:g} x {args.depth:g} m, "
        f"{args.grid:g} m grid, {args.shadowing:g} dB shadowing\n"
        f"  error: median {result['median_error_m']:.3f} m, p90 {result['p90_error_m']:.3f} m, "
        f"max {result['max_error_m']:.3f} m (target: median <= 1.5 m)\n"
        f"  stated 1-sigma (semi-major): median {result['median_sigma_pos_m']:.3f} m; "
        f"error within 2 sigma: {100 * result['within_2_sigma']:.0f} %\n"
        f"  {result['fit_ms_per_ap']:.1f} ms per AP"
    )
    emit(result, args.json, text)


if __name__ == "__main__":
    main()
