"""The demo replay over filter seeds 0-15: accuracy bounds and what ``converged`` promises.

``tests/test_replay.py`` pins seed 0 against its golden; these tests hold for every seed, so
a regenerated golden cannot hide a filter that is right on seed 0 only. The figures come
from ``scripts/demo-seeds --seeds 0-15`` (``bench/demo_seeds.py``; docs/demo-seeds.md has
the table). Each seed replays in about 0.25 s.

What ``converged`` promises (docs/filter.md, FilterOptions): the reported 95 % ellipse
inside a circle of ``converged_radius_m`` (4 x the median landmark spacing: 4.8 m on this
1.2 m grid), at least 90 % of the weight and 90 % of the particles within it and, once the
robot has moved, a concentrated heading. A 95 % promise allows an error over the radius
now and then, but a flagged record more than the radius off on this small, well-covered map
is a confidently wrong filter (none measured over 16 seeds since the particle-support rule;
before it, seeds 10 and 13 were flagged 6.2 and 6.4 m off), so the tests allow none.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from haskond.core import PoseRecord
from haskond.radiomap import RadioMap

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench.demo_seeds import (  # noqa: E402
    DEMO_MAP,
    SETTLED_AFTER,
    DemoReplay,
    SeedFigures,
    figures,
    flagged_errors_m,
    parse_seeds,
    replay_demo,
)
from bench.demo_seeds import main as demo_main  # noqa: E402

SEEDS = range(16)

# Bounds, from the figures measured over seeds 0-15 (`scripts/demo-seeds --seeds 0-15`;
# docs/replay.md has the table) with headroom for retuning; each fails on a lost or biased
# filter (errors of metres).
ALL_MEAN_BOUND_M = 0.75  # all poses; measured 0.247-0.579 (seed 13: a wrong mode to ~15 s)
SETTLED_MAX_BOUND_M = 1.0  # from pose 30 on; measured <= 0.66 m on every seed
SETTLED_MEAN_BOUND_M = 0.40  # from pose 30 on; measured 0.21-0.27 m
FIRST_CONVERGED_BY_S = 20.0  # measured 0.5-2.5 s after the start
FLAGGED_MIN_FRACTION = 0.7  # of all records; measured 104-114 of 117 (0.89-0.97)
GROSS_FACTOR = 1.0  # a flagged error over the promised radius: confidently wrong (docstring)
FLAGGED_P95_BOUND_M = 1.0  # pooled p95 of flagged errors; measured 0.60 m (radius 4.8 m)


@functools.cache
def _paper_map() -> RadioMap:
    return RadioMap.load(DEMO_MAP)


@functools.cache
def _replay(seed: int) -> tuple[DemoReplay, SeedFigures]:
    run = replay_demo(seed, 1000, _paper_map())
    return run, figures(seed, run)


def replay(seed: int) -> tuple[list[PoseRecord], SeedFigures]:
    run, fig = _replay(seed)
    return run.records, fig


@pytest.mark.parametrize("seed", SEEDS)
def test_demo_accuracy_over_seeds(seed: int) -> None:
    records, fig = replay(seed)
    assert fig.n_records == len(records) > 100
    assert all(r.truth is not None for r in records)
    assert fig.mean_m < ALL_MEAN_BOUND_M, fig
    assert fig.settled_max_m < SETTLED_MAX_BOUND_M, fig
    assert fig.settled_mean_m < SETTLED_MEAN_BOUND_M, fig
    assert fig.t_first_converged_s is not None
    assert fig.t_first_converged_s <= FIRST_CONVERGED_BY_S, fig
    # once global localisation is over the flag is on for most records
    assert fig.n_flagged >= FLAGGED_MIN_FRACTION * fig.n_records, fig
    assert len(records) - SETTLED_AFTER > 80  # the settled part is most of the drive


@pytest.mark.parametrize("seed", SEEDS)
def test_converged_is_never_flagged_far_beyond_its_radius(seed: int) -> None:
    records, fig = replay(seed)
    limit_m = GROSS_FACTOR * fig.radius_m
    gross = [
        (round(r.t_s - _replay(seed)[0].t0_s, 2), round(float(r.error_m() or 0.0), 2))
        for r in records
        if r.pose.converged and (r.error_m() or 0.0) > limit_m
    ]
    assert not gross, f"seed {seed}: converged while over {limit_m} m off at (t, error) {gross}"


def test_flagged_errors_p95_within_the_radius_over_seeds() -> None:
    flagged: list[float] = []
    radius_m = 0.0
    for seed in SEEDS:
        run, fig = _replay(seed)
        radius_m = fig.radius_m
        flagged += flagged_errors_m(run)
    assert len(flagged) > 1000
    p95 = float(np.percentile(flagged, 95))
    assert p95 < min(FLAGGED_P95_BOUND_M, radius_m), (p95, radius_m)


def test_seed_figures_describe_the_records() -> None:
    """The summary the script prints is the records' own: recompute one seed by hand."""
    records, fig = replay(3)
    err = [float(r.error_m() or 0.0) for r in records]
    assert fig.mean_m == pytest.approx(float(np.mean(err)))
    assert fig.max_m == max(err)
    assert fig.settled_max_m == max(err[SETTLED_AFTER:])
    flagged = [e for r, e in zip(records, err, strict=True) if r.pose.converged]
    assert fig.n_flagged == len(flagged) and fig.flagged_max_m == max(flagged)
    assert fig.flagged_over_radius == sum(e > fig.radius_m for e in flagged)
    run, _ = _replay(3)
    first = next(r.t_s for r in records if r.pose.converged)
    assert fig.t_first_converged_s == first - run.t0_s
    assert 0.0 <= records[0].t_s - run.t0_s < 1.5  # the first scan comes within a second


def test_script_json_and_seed_ranges(capsys: pytest.CaptureFixture[str]) -> None:
    assert parse_seeds("0-3,7, 9-10") == [0, 1, 2, 3, 7, 9, 10]
    with pytest.raises(ValueError):
        parse_seeds("a-b")
    assert demo_main(["--seeds", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    (row,) = doc["per_seed"]
    _, fig = replay(3)
    assert row["seed"] == 3 and row["mean_m"] == fig.mean_m and row["n_flagged"] == fig.n_flagged
    assert doc["overall"]["mean_m_range"] == [fig.mean_m, fig.mean_m]
