"""The demo replay's accuracy over filter seeds: what docs/replay.md and docs/demo-seeds.md quote.

Replays ``tests/data/sessions/demo.jsonl`` against ``tests/data/maps/paper_synthetic.json``
in-process through the same ``Localizer`` as ``haskond replay LOG --map MAP --seed S``
(1000 particles), once per seed, and prints per seed: the all-poses error (mean, p95, max),
the settled error (from pose ``SETTLED_AFTER`` on: mean, max), the time of the first
``converged`` record, and the errors of the records reported ``converged`` (max, and how many
exceed the filter's ``converged_radius_m`` and three times it).

    .venv/bin/python bench/demo_seeds.py [--seeds 0-15] [--particles 1000] [--json]
    scripts/demo-seeds --seeds 0-15 --json          (the same)
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as `python bench/demo_seeds.py` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import parser
from haskond.core import Localizer, PoseRecord
from haskond.radiomap import RadioMap
from haskond.sessionlog import read_session

ROOT = Path(__file__).resolve().parent.parent
DEMO_SESSION = ROOT / "tests" / "data" / "sessions" / "demo.jsonl"
DEMO_MAP = ROOT / "tests" / "data" / "maps" / "paper_synthetic.json"
SETTLED_AFTER = 30  # poses: the same split as tests/test_replay.py (about 30 s of driving)


@dataclass(frozen=True, slots=True)
class FlaggedMiss:
    """A record reported ``converged`` whose error exceeds the flag's radius."""

    t_s: float  # since the start of the session
    error_m: float


@dataclass(frozen=True, slots=True)
class SeedFigures:
    """One seed's replay of the demo (metres, seconds since the session start)."""

    seed: int
    n_records: int
    mean_m: float
    median_m: float
    p95_m: float
    max_m: float
    n_over_1m: int  # records more than 1 m off (global localisation, a wrong mode)
    settled_mean_m: float
    settled_max_m: float
    t_first_converged_s: float | None
    n_flagged: int
    flagged_max_m: float | None
    radius_m: float  # the filter's converged_radius_m
    flagged_over_radius: int
    flagged_over_3_radius: list[FlaggedMiss]


@dataclass(frozen=True, slots=True)
class DemoReplay:
    """One seed's replay: its records, the filter's ``converged_radius_m``, the session's
    first event time (s)."""

    records: list[PoseRecord]
    radius_m: float
    t0_s: float


def replay_demo(seed: int, particles: int = 1000, radio_map: RadioMap | None = None) -> DemoReplay:
    """Replay the demo session for one filter seed, as ``haskond replay --seed S`` does."""
    m = RadioMap.load(DEMO_MAP) if radio_map is None else radio_map
    with DEMO_SESSION.open(encoding="utf-8") as f:
        log = read_session(f)
        events = list(log)
        loc = Localizer(m, log.header.robot, n_particles=particles, seed=seed)
        records = list(loc.run(events))
    return DemoReplay(records, float(loc.filter.converged_radius_m), events[0].t_s)


def figures(seed: int, run: DemoReplay) -> SeedFigures:
    """Summarise one replay (every record of the demo carries truth)."""
    records, radius_m, t0 = run.records, run.radius_m, run.t0_s
    err = np.array([r.error_m() for r in records], dtype=np.float64)
    settled = err[SETTLED_AFTER:]
    flagged = [(r.t_s - t0, e) for r, e in zip(records, err, strict=True) if r.pose.converged]
    first = next((r.t_s - t0 for r in records if r.pose.converged), None)
    return SeedFigures(
        seed=seed,
        n_records=len(records),
        mean_m=float(err.mean()),
        median_m=float(np.median(err)),
        p95_m=float(np.percentile(err, 95)),
        max_m=float(err.max()),
        n_over_1m=int(np.sum(err > 1.0)),
        settled_mean_m=float(settled.mean()),
        settled_max_m=float(settled.max()),
        t_first_converged_s=first,
        n_flagged=len(flagged),
        flagged_max_m=max((e for _, e in flagged), default=None),
        radius_m=radius_m,
        flagged_over_radius=sum(1 for _, e in flagged if e > radius_m),
        flagged_over_3_radius=[
            FlaggedMiss(round(t, 2), round(float(e), 3)) for t, e in flagged if e > 3 * radius_m
        ],
    )


def flagged_errors_m(run: DemoReplay) -> list[float]:
    """Errors of the records reported ``converged``, metres."""
    return [float(r.error_m() or 0.0) for r in run.records if r.pose.converged]


def parse_seeds(text: str) -> list[int]:
    """``"0-15"``, ``"3"``, ``"0,2,5-7"`` -> the listed seeds, in order."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        seeds += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    if not seeds:
        raise ValueError(f"no seeds in {text!r}")
    return seeds


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-15", help="e.g. 0-15 or 0,3,10 (default 0-15)")
    ap.add_argument("--particles", type=int, default=1000)
    args = ap.parse_args(argv)
    m = RadioMap.load(DEMO_MAP)
    runs = [replay_demo(s, args.particles, m) for s in parse_seeds(args.seeds)]
    rows = [figures(s, run) for s, run in zip(parse_seeds(args.seeds), runs, strict=True)]
    means = [r.mean_m for r in rows]
    flagged = [e for run in runs for e in flagged_errors_m(run)]
    overall = {
        "seeds": [r.seed for r in rows],
        "particles": args.particles,
        "mean_m_range": [min(means), max(means)],
        "settled_max_m": max(r.settled_max_m for r in rows),
        "settled_mean_m_max": max(r.settled_mean_m for r in rows),
        "flagged_max_m": max((r.flagged_max_m or 0.0) for r in rows),
        "flagged_p95_m_pooled": float(np.percentile(flagged, 95)) if flagged else None,
        "seeds_flagged_over_3_radius": [r.seed for r in rows if r.flagged_over_3_radius],
    }
    if args.json:
        print(json.dumps({"per_seed": [asdict(r) for r in rows], "overall": overall}, indent=1))
        return 0
    print(f"demo replay, {args.particles} particles; errors in m, times in s from the start")
    print(
        "seed  mean  median  p95   max  >1m | settled mean  max  | 1st conv | flagged n  max"
        "   >r  >3r"
    )
    for r in rows:
        first = "-" if r.t_first_converged_s is None else f"{r.t_first_converged_s:.1f}"
        fmax = "-" if r.flagged_max_m is None else f"{r.flagged_max_m:.2f}"
        print(
            f"{r.seed:4d}  {r.mean_m:.3f} {r.median_m:.3f}  {r.p95_m:.2f}  {r.max_m:5.2f}"
            f" {r.n_over_1m:3d} |"
            f"   {r.settled_mean_m:.3f}    {r.settled_max_m:.2f} | {first:>8} |"
            f"  {r.n_flagged:4d}  {fmax:>5} {r.flagged_over_radius:4d} "
            f"{len(r.flagged_over_3_radius):4d}"
        )
    print(
        f"all-poses mean {min(means):.3f}-{max(means):.3f} m; settled max "
        f"{overall['settled_max_m']:.2f} m; flagged max {overall['flagged_max_m']:.2f} m, "
        f"pooled p95 {overall['flagged_p95_m_pooled'] or 0.0:.2f} m"
    )
    for r in rows:
        for miss in r.flagged_over_3_radius:
            print(
                f"seed {r.seed}: converged at t = {miss.t_s} s while {miss.error_m} m off "
                f"(radius {r.radius_m} m)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
