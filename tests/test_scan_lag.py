"""The estimate's lead for scans that lag (``scan_lag_fraction``, docs/filter.md, *Scans
that lag*): the filter reports its pose that fraction of the cloud's mean displacement since
the previous scan ahead of the particles, which it does not move; no lead for a scan after
an interval without motion. Expected values by hand, noise-free motion.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from haskond.core import Localizer
from haskond.filter import ParticleFilter
from haskond.odometry import DEFAULT_GEOMETRY

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench.synthetic import observe, paper_world  # noqa: E402

EXACT = {"alpha": (0.0, 0.0, 0.0, 0.0), "roughen_m": 0.0, "roughen_rad": 0.0}
TIGHT = np.diag([1e-10, 1e-10, 1e-10])


def two_filters(lag: float) -> tuple[ParticleFilter, ParticleFilter]:
    """The same filter (map, seed, start at (5, 5) heading 0) without and with the lead."""
    radio_map = paper_world(0).radio_map()
    out = []
    for f in (0.0, lag):
        pf = ParticleFilter(radio_map, 500, seed=7, scan_lag_fraction=f, **EXACT)
        pf.reset_gaussian(5.0, 5.0, 0.0, TIGHT)
        out.append(pf)
    return out[0], out[1]


def step(pf: ParticleFilter, move: tuple[float, float, float], scan_seed: int) -> None:
    world = paper_world(0)
    pf.predict(*move)
    pf.update(observe(world, world.landmark_index((5.0, 5.0)), np.random.default_rng(scan_seed)))


def lead_of(plain: ParticleFilter, led: ParticleFilter) -> tuple[float, float]:
    a, b = plain.estimate(), led.estimate()
    assert b.theta == pytest.approx(a.theta, abs=1e-6)  # float32 sums in another order
    return b.x - a.x, b.y - a.y


def test_the_lead_is_the_fraction_of_the_increment_in_its_start_frame() -> None:
    plain, led = two_filters(0.5)
    for pf in (plain, led):
        step(pf, (0.5, 0.0, 0.0), 1)  # moving before the measured scan
        # 1 m forward then a quarter turn, in the frame of the previous pose (heading 0):
        # the robot moved +1 m along x; a lead along the final heading (+y) would be wrong
        step(pf, (1.0, 0.0, math.pi / 2), 2)
    assert np.array_equal(plain.particles, led.particles)  # the belief itself is untouched
    assert lead_of(plain, led) == pytest.approx((0.5, 0.0), abs=1e-4)
    # the lead stays with the belief until the next scan: a move without a scan keeps it
    for pf in (plain, led):
        pf.predict(0.2, 0.0, 0.0)
    assert lead_of(plain, led) == pytest.approx((0.5, 0.0), abs=1e-4)
    assert led.scan_lag.led == 1 and plain.scan_lag.led == 0


def test_the_lead_from_an_estimate_between_scans_is_the_same() -> None:
    """The filter takes the headings from the last estimate when there was one since the
    previous scan (turned back by the odometry after it), else from the particles."""
    plain, led, noted = (*two_filters(0.5), two_filters(0.5)[1])
    for pf in (plain, led, noted):
        step(pf, (0.5, 0.0, 0.0), 1)
    noted.estimate()
    noted.predict(0.4, 0.0, math.pi / 2)
    noted.estimate()  # after a quarter turn: its headings are turned back for the lead
    noted.predict(0.6, 0.0, 0.0)  # in the turned frame: +y
    for pf in (plain, led):
        pf.predict(0.4, 0.0, math.pi / 2)
        pf.predict(0.6, 0.0, 0.0)
    world = paper_world(0)
    for pf in (plain, led, noted):
        pf.update(observe(world, world.landmark_index((5.0, 5.0)), np.random.default_rng(2)))
    # 0.4 m along x, then 0.6 m along y: half of it
    assert lead_of(plain, led) == pytest.approx((0.2, 0.3), abs=1e-4)
    # the extra estimates move the estimator's own search start (so its estimate), not the
    # particles or the lead
    assert np.array_equal(plain.particles, noted.particles)
    assert noted.scan_lag.lead == pytest.approx(led.scan_lag.lead, abs=1e-6)
    assert led.scan_lag.lead == pytest.approx([0.2, 0.3], abs=1e-4)


def test_no_lead_without_motion_since_or_before_the_last_scan() -> None:
    plain, led = two_filters(0.5)
    for pf in (plain, led):
        step(pf, (1.0, 0.0, 0.0), 1)  # the first move: nothing before it
    assert lead_of(plain, led) == (0.0, 0.0)
    for pf in (plain, led):
        step(pf, (0.0, 0.0, 0.0), 2)  # standing: the scan is where the robot is
    assert lead_of(plain, led) == (0.0, 0.0)
    for pf in (plain, led):
        step(pf, (1.0, 0.0, 0.0), 3)  # moved, but stood at the previous scan (stop and go)
    assert lead_of(plain, led) == (0.0, 0.0)
    for pf in (plain, led):
        step(pf, (1.0, 0.0, 0.0), 4)  # moving on: now it leads
    assert lead_of(plain, led) == pytest.approx((0.5, 0.0), abs=1e-4)


def test_the_lead_scales_with_the_fraction_and_a_reset_clears_it() -> None:
    plain, led = two_filters(0.25)
    for pf in (plain, led):
        step(pf, (0.0, -1.0, 0.0), 1)
        step(pf, (0.0, -2.0, 0.0), 2)  # 2 m to the right of heading 0: -y
    assert lead_of(plain, led) == pytest.approx((0.0, -0.5), abs=1e-4)
    for pf in (plain, led):
        pf.reset_gaussian(5.0, 5.0, 0.0, TIGHT)
    assert lead_of(plain, led) == pytest.approx((0.0, 0.0), abs=1e-9)
    for pf in (plain, led):  # and the motion before: the first move after it has no lead
        step(pf, (0.0, -2.0, 0.0), 3)
    assert lead_of(plain, led) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_the_fraction_is_checked_and_the_paper_has_none() -> None:
    radio_map = paper_world(0).radio_map()
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="scan_lag_fraction"):
            ParticleFilter(radio_map, 10, seed=1, scan_lag_fraction=bad)
    assert ParticleFilter(radio_map, 10, seed=1, paper=True).options.scan_lag_fraction == 0.0
    assert ParticleFilter(radio_map, 10, seed=1).options.scan_lag_fraction == 0.5


def test_the_localizer_times_scans_itself_so_its_filter_has_no_lead() -> None:
    radio_map = paper_world(0).radio_map()
    loc = Localizer(
        radio_map, DEFAULT_GEOMETRY, n_particles=50, seed=1,
        filter_options={"scan_lag_fraction": 0.5},
    )  # fmt: skip
    assert loc.filter.options.scan_lag_fraction == 0.0
    loc.set_map(radio_map)  # a map swap builds a new filter: still none
    assert loc.filter.options.scan_lag_fraction == 0.0
