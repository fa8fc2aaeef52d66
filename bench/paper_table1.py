"""The paper's Table 1, reproduced on a synthetic radio map: a stationary robot at (2.4, 3.6) m.

Yucel, Elibol, Yayan (2020), Table 1: 10 x 10 m area, 5 WiFi nodes, landmarks 1.2 m apart,
the robot standing at (2.4, 3.6) m; 10 runs per particle count; mean error 0.7606 m with
300 particles (two runs over 2 m: runs 2 and 8 ended 2.4 m and 2.7 m off) and 0.1495 m with
1000 particles. Their database is not public: ``bench/synthetic.py`` builds a stand-in
(parameters there and in docs/benchmarks.md).

Each run starts a filter (particles uniform over the area, as in the paper) and repeats, for
``--iterations`` iterations, ``predict(0, 0, 0)`` (the robot does not move), ``update(scan)``
with the landmark's fingerprint plus fresh noise, and ``estimate()``; the run's error is the
distance from the last estimate to (2.4, 3.6). Both presets and both particle counts of one
run see the same scans (a paired comparison); the filter seed of run ``r`` is
``RUN_SEED_STRIDE * seed + r``, the scans come from ``numpy.random.default_rng([seed, r])``.

    python bench/paper_table1.py [--runs 10] [--iterations 20] [--seed 0] [--json]
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `python bench/...` works

import numpy as np

from bench.common import emit, parser
from bench.synthetic import (
    AP_POSITIONS_M,
    LANDMARK_SPACING_M,
    P0_DBM,
    PAPER_ROBOT_XY_M,
    PATH_LOSS_EXPONENT,
    SIGMA_NOISE_DB,
    SIGMA_SHADOW_DB,
    SyntheticWorld,
    observe,
    paper_world,
)

if TYPE_CHECKING:
    from haskond.radiomap import RadioMap

PARTICLE_COUNTS = (300, 1000)
# Filter options per preset, on top of ParticleFilter(map, n, seed=run_seed).
PRESETS: dict[str, dict[str, Any]] = {"paper": {"paper": True}, "default": {}}
PRESET_TITLES = {
    "paper": "paper preset (nearest landmark, multinomial resampling, mean of particles)",
    "default": "project default (docs/filter.md)",
}
# How many scans a run of the paper used could not be confirmed from the sources we could
# reach; 20 is our choice: on this map a run's convergence (right or wrong landmark) is
# decided within the first few scans, later ones only tighten the cloud (docs/benchmarks.md).
DEFAULT_ITERATIONS = 20
DEFAULT_RUNS = 10
RUN_SEED_STRIDE = 100_000  # filter seed = RUN_SEED_STRIDE * seed + run: distinct for any run
OVER_M = (1.0, 2.0)  # error thresholds counted per preset and N [m]
# Yucel, Elibol, Yayan 2020, Table 1 (real RFKON data, 10 runs each); None = not stated.
PAPER_TABLE1: dict[int, dict[str, float | int | None]] = {
    300: {"mean_m": 0.7606, "max_m": 2.7, "over_1m": None, "over_2m": 2},  # runs 2, 8: 2.4, 2.7 m
    1000: {"mean_m": 0.1495, "max_m": None, "over_1m": None, "over_2m": None},
}
# The project's accuracy targets for its default filter, judged over --runs 100.
TARGET_MEAN_M = {300: 0.10, 1000: 0.05}
TARGET_MAX_M = 0.5


@dataclass(frozen=True, slots=True)
class RunResult:
    """One run: the final estimate (m) and its distance to the true position (m)."""

    run: int
    x_m: float
    y_m: float
    error_m: float


def run_once(
    world: SyntheticWorld,
    radio_map: RadioMap,
    n_particles: int,
    options: dict[str, Any],
    seed: int,
    run: int,
    iterations: int,
) -> RunResult:
    """One stationary run of ``iterations`` predict/update/estimate cycles; returns its error."""
    from haskond.filter import ParticleFilter

    pf = ParticleFilter(radio_map, n_particles, seed=RUN_SEED_STRIDE * seed + run, **options)
    scan_rng = np.random.default_rng([seed, run])
    landmark = world.landmark_index(PAPER_ROBOT_XY_M)
    pose = None
    for _ in range(iterations):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(observe(world, landmark, scan_rng))
        pose = pf.estimate()
    if pose is None:
        raise ValueError("iterations must be at least 1")
    x_m, y_m = float(pose.x), float(pose.y)
    error_m = math.hypot(x_m - PAPER_ROBOT_XY_M[0], y_m - PAPER_ROBOT_XY_M[1])
    return RunResult(run=run, x_m=x_m, y_m=y_m, error_m=error_m)


def summarise(results: list[RunResult]) -> dict[str, Any]:
    """Mean and max error (m), runs over 1 m and 2 m, and the per-run results."""
    errors = [r.error_m for r in results]
    return {
        "mean_m": float(np.mean(errors)),
        "max_m": float(np.max(errors)),
        "over_1m": sum(e > OVER_M[0] for e in errors),
        "over_2m": sum(e > OVER_M[1] for e in errors),
        "runs": len(results),
        "estimates": [
            {"run": r.run, "x_m": r.x_m, "y_m": r.y_m, "error_m": r.error_m} for r in results
        ],
    }


def reproduce(
    seed: int, runs: int, iterations: int, particle_counts: tuple[int, ...] = PARTICLE_COUNTS
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{preset: {str(N): summary}}`` for every preset and particle count."""
    world = paper_world(seed)
    radio_map = world.radio_map()
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for preset, options in PRESETS.items():
        out[preset] = {}
        for n in particle_counts:
            results = [
                run_once(world, radio_map, n, options, seed, run, iterations)
                for run in range(1, runs + 1)
            ]
            out[preset][str(n)] = summarise(results)
    return out


def _cell(value: float | int | None, fmt: str, unit: str = "") -> str:
    return "?" if value is None else format(value, fmt) + unit


def render(
    result: dict[str, dict[str, dict[str, Any]]], seed: int, iterations: int, elapsed_s: float
) -> str:
    """The human-readable report: setting, per-run table, summary next to the paper's."""
    x0, y0 = PAPER_ROBOT_XY_M
    runs = next(iter(next(iter(result.values())).values()))["runs"]
    lines = [
        "Where is the robot? The paper's Table 1 (Yucel, Elibol, Yayan 2020) on a synthetic map",
        "",
        f"  A robot stands still at ({x0}, {y0}) m in a 10 x 10 m room with "
        f"{len(AP_POSITIONS_M)} WiFi nodes.",
        f"  The radio map holds the WiFi signal strengths at 81 landmarks {LANDMARK_SPACING_M} m "
        "apart (synthetic:",
        f"  path loss P0 {P0_DBM:g} dBm at 1 m, exponent {PATH_LOSS_EXPONENT:g}, shadowing "
        f"{SIGMA_SHADOW_DB:g} dB, scan noise {SIGMA_NOISE_DB:g} dB, seed {seed}).",
        "  Each run starts with particles spread over the whole room, then does "
        f"{iterations} iterations of",
        "  predict (no motion) + update (one noisy WiFi scan) + estimate.",
        "  Error = distance from the run's final estimate to the true position.",
    ]
    for preset, by_n in result.items():
        for n, summary in by_n.items():
            lines += [
                "",
                f"{PRESET_TITLES[preset]}, {n} particles",
                "   run   estimate (x, y) m   error m",
            ]
            for e in summary["estimates"]:
                flag = "  <- over 1 m" if e["error_m"] > OVER_M[0] else ""
                lines.append(
                    f"  {e['run']:4d}   ({e['x_m']:5.2f}, {e['y_m']:5.2f})      "
                    f"{e['error_m']:6.3f}{flag}"
                )
    header = f"{'':40} mean error   max error   runs > 1 m   runs > 2 m"
    lines += ["", f"Summary ({runs} runs each)", header]
    for preset, by_n in result.items():
        for n, s in by_n.items():
            label = f"{'paper preset' if preset == 'paper' else 'project default'}, {n} particles"
            lines.append(
                f"  {label:<38} {s['mean_m']:8.4f} m  {s['max_m']:8.3f} m"
                f"   {s['over_1m']:6d}       {s['over_2m']:6d}"
            )
    for n, ref in PAPER_TABLE1.items():
        label = f"the paper (real data), {n} particles"
        mean_txt, max_txt = _cell(ref["mean_m"], ".4f", " m"), _cell(ref["max_m"], ".3f", " m")
        lines.append(
            f"  {label:<38} {mean_txt:>10}  {max_txt:>10}"
            f"   {_cell(ref['over_1m'], '6d'):>6}       {_cell(ref['over_2m'], '6d'):>6}"
        )
    lines += [
        "",
        "  (the paper: 10 runs each; its 300-particle runs 2 and 8 ended 2.4 m and 2.7 m off)",
    ]
    if "default" in result:
        verdicts = []
        for n_txt, s in result["default"].items():
            target = TARGET_MEAN_M.get(int(n_txt))
            if target is not None:
                ok = s["mean_m"] <= target and s["max_m"] <= TARGET_MAX_M
                verdicts.append(
                    f"  {n_txt} particles: mean <= {target} m and no run over {TARGET_MAX_M} m: "
                    f"{'met' if ok else 'NOT met'} in these {s['runs']} runs"
                )
        if verdicts:
            lines += [
                "",
                "Accuracy targets of this project for its default filter (judged over --runs 100):",
                *verdicts,
                "  (few runs move the mean by a few cm; run with --runs 100 to judge)",
            ]
    lines += [
        "",
        f"({elapsed_s:.1f} s; rerun: python bench/paper_table1.py --runs {runs} --seed {seed})",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the reproduction and print the table (or one JSON object with ``--json``)."""
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=DEFAULT_RUNS, help="runs per preset and N")
    p.add_argument(
        "--iterations", type=int, default=DEFAULT_ITERATIONS, help="scans per run (>= 1)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the map and the scan noise")
    p.add_argument(
        "--particles",
        type=int,
        nargs="+",
        default=list(PARTICLE_COUNTS),
        help="particle counts (default: 300 1000, as in the paper)",
    )
    args = p.parse_args(argv)
    if args.runs < 1 or args.iterations < 1:
        p.error("--runs and --iterations must be at least 1")
    t0 = time.perf_counter()
    result = reproduce(args.seed, args.runs, args.iterations, tuple(args.particles))
    elapsed_s = time.perf_counter() - t0
    emit(result, args.json, render(result, args.seed, args.iterations, elapsed_s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
