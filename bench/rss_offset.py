"""Device calibration (issue 14): the filter's RSS offset estimate on the UJI long-term data.

Data: ``../shared/data/uji_longterm/MM/`` (months 01-15 of the UJI library long-term
dataset, CC-BY-4.0, see its README.md), files ``NNNxxx.csv.gz``. Per month ``MM`` (default
02-15), floor (3 and 5) and seed, the walk ``tst04`` of that month runs through
``bench.real_uji.run_walk`` (1,000 particles, global start, odometry from consecutive truth
with 5 % noise), the offset estimate on (``rss_offset="estimate"``) or off, on:

* ``no_offset``: the month's own map (``trn01``), the walk as measured, estimate on;
* ``no_offset_off``: the same with ``rss_offset="off"`` (the filter before issue 14);
* ``with_estimate``: the same map, ``--offset-db`` (default +8 dB) added to every detected
  reading of the walk (a robot adapter that reads hotter than the survey phone), estimate on;
* ``without_estimate``: the same offset walk with ``rss_offset="off"``;
* ``stale``: month 01's map, the month's walk as measured, estimate on; ``stale_off``: the
  same with ``rss_offset="off"`` (month 01's survey reads 3-5 dB lower than later months').

Each figure is the mean error (m) from the 13th scan of the walk on (``mean_m_after_warmup``
of ``bench/real_uji.py``), pooled over the months and seeds per floor and over both floors;
``rss_offset_db`` is the filter's final offset estimate (mean over runs). Targets (issue
14): ``with_estimate`` <= 1.15 x ``no_offset``; ``stale`` <= 1.5 x ``no_offset`` (fresh).

    python bench/rss_offset.py [--months 2 3 ... 15] [--seeds 0 1 2] [--floors 3 5]
        [--particles 1000] [--offset-db 8] [--cases ...] [--data-dir DIR] [--json]
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/rss_offset.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import real_uji, uji
from bench.common import emit, machine, parser

DATA_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "uji_longterm"
CASES = ("no_offset", "no_offset_off", "with_estimate", "without_estimate", "stale", "stale_off")
ON = {"rss_offset": "estimate"}
OFF = {"rss_offset": "off"}
TARGET_OFFSET_RATIO = 1.15
TARGET_STALE_RATIO = 1.5


def load_month_set(month: int, name: str, data_dir: Path = DATA_DIR) -> uji.Samples:
    """Set ``name`` (``trn01``, ``tst04``) of month ``month`` (1-15) as ``uji.Samples``."""
    return uji.load_set(name, data_dir / f"{month:02d}", suffix=".csv.gz")


def _map(train: uji.Samples) -> Any:
    from haskond.radiomap import RadioMap

    return RadioMap.from_samples(train.xy_m, list(train.bssids), train.rss_dbm)


def _shifted(walk: uji.Samples, offset_db: float) -> uji.Samples:
    """The walk with ``offset_db`` added to every detected reading."""
    return uji.Samples(
        walk.xy_m, walk.floor, walk.rss_dbm + offset_db, walk.tms, walk.ids, walk.bssids
    )


class _Walker:
    """The walk of ``bench/real_uji.py`` (same seeds, odometry and steps), keeping each
    run's final offset estimate."""

    def __init__(self) -> None:
        self.offsets: list[float] = []

    def run(self, radio_map: Any, walk: uji.Samples, n: int, seed: int, floor: int,
            opts: dict[str, Any]) -> float:  # fmt: skip
        """Mean error (m) from the 13th scan on."""
        from haskond.filter import ParticleFilter

        rng = np.random.default_rng(real_uji._seed(seed, floor, real_uji._STREAM_WALK_ODOM))
        _, odom = real_uji.walk_odometry(walk.xy_m, rng)
        pf = ParticleFilter(
            radio_map, n, seed=real_uji._seed(seed, floor, real_uji._STREAM_WALK_FILTER), **opts
        )
        pf.reset_uniform()  # as bench/real_uji.py does (the same random stream)
        errors = np.empty(len(walk))
        for k in range(len(walk)):
            if k > 0:
                pf.predict(*(float(v) for v in odom[k - 1]))
            pf.update(walk.scan(k))
            errors[k] = pf.estimate().error_m(walk.xy_m[k, 0], walk.xy_m[k, 1])
        self.offsets.append(pf.rss_offset_db)
        return float(errors[real_uji.WALK_WARMUP_STEPS :].mean())


def run(
    months: Sequence[int],
    seeds: Sequence[int],
    floors: Sequence[int] = uji.FLOORS,
    n_particles: int = 1000,
    offset_db: float = 8.0,
    cases: Sequence[str] = CASES,
    data_dir: Path = DATA_DIR,
) -> dict[str, Any]:
    """The whole benchmark; returns the ``--json`` object (errors in metres)."""
    per: dict[str, dict[str, list[float]]] = {c: {} for c in cases}
    walkers = {c: _Walker() for c in cases}
    month01 = load_month_set(1, "trn01", data_dir) if {"stale", "stale_off"} & set(cases) else None
    for month in months:
        trn = load_month_set(month, "trn01", data_dir)
        tst = load_month_set(month, "tst04", data_dir)
        for floor in floors:
            fresh = _map(trn.on_floor(floor))
            stale = _map(month01.on_floor(floor)) if month01 is not None else None
            walk = tst.on_floor(floor).in_time_order()
            hot = _shifted(walk, offset_db)
            runs = {
                "no_offset": (fresh, walk, ON),
                "no_offset_off": (fresh, walk, OFF),
                "with_estimate": (fresh, hot, ON),
                "without_estimate": (fresh, hot, OFF),
                "stale": (stale, walk, ON),
                "stale_off": (stale, walk, OFF),
            }
            for case in cases:
                m, w, opts = runs[case]
                for seed in seeds:
                    err = walkers[case].run(m, w, n_particles, seed, floor, opts)
                    per[case].setdefault(f"floor{floor}", []).append(err)
    result: dict[str, Any] = {"cases": {}}
    for case in cases:
        floors_out = {k: float(np.mean(v)) for k, v in per[case].items()}
        pooled = [e for v in per[case].values() for e in v]
        result["cases"][case] = {
            **floors_out,
            "pooled": float(np.mean(pooled)),
            "rss_offset_db": float(np.mean(walkers[case].offsets)),
            "runs": len(pooled),
        }
    c = result["cases"]
    ratios: dict[str, float] = {}
    if "no_offset" in c:
        for case, target in (("with_estimate", TARGET_OFFSET_RATIO), ("stale", TARGET_STALE_RATIO)):
            if case in c:
                ratios[f"{case}_vs_no_offset"] = c[case]["pooled"] / c["no_offset"]["pooled"]
                ratios[f"{case}_target"] = target
    result["ratios"] = ratios
    result["params"] = {
        "months": list(months),
        "seeds": list(seeds),
        "floors": list(floors),
        "particles": n_particles,
        "offset_db": offset_db,
        "dataset": "UJI library long-term: map trn01 (month's own, or month 01: stale), walk tst04",
    }
    result["machine"] = machine()
    return result


def _text(result: dict[str, Any]) -> str:
    p = result["params"]
    lines = [
        f"UJI long-term months {p['months']}, seeds {p['seeds']}, {p['particles']} particles, "
        f"offset {p['offset_db']:+g} dB; mean error (m) from the 13th scan",
        f"{'case':<18}"
        + "".join(f"{f'floor{f}':>9}" for f in p["floors"])
        + f"{'pooled':>9}{'offset_dB':>11}",
    ]
    for case, v in result["cases"].items():
        lines.append(
            f"{case:<18}"
            + "".join(f"{v[f'floor{f}']:>9.3f}" for f in p["floors"])
            + f"{v['pooled']:>9.3f}{v['rss_offset_db']:>11.2f}"
        )
    for k, v in result["ratios"].items():
        lines.append(f"{k}: {v:.3f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    ap = parser("The filter's RSS offset estimate on the UJI long-term walks (issue 14).")
    ap.add_argument("--months", type=int, nargs="+", default=list(range(2, 16)))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--floors", type=int, nargs="+", choices=uji.FLOORS, default=list(uji.FLOORS))
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--offset-db", type=float, default=8.0)
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--data-dir", type=Path, default=DATA_DIR, help="folder of MM/ month folders")
    args = ap.parse_args(argv)
    if any(not 1 <= m <= 15 for m in args.months):
        ap.error("--months must be in 1..15")
    if not (args.data_dir / "01").is_dir():
        ap.error(f"no UJI long-term data in {args.data_dir} (month folders 01..15)")
    result = run(
        args.months,
        args.seeds,
        args.floors,
        args.particles,
        args.offset_db,
        args.cases,
        args.data_dir,
    )
    emit(result, args.json, _text(result))


if __name__ == "__main__":
    main()
