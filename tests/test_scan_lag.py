"""Scans that lag (``scan_lag_fraction``, docs/filter.md, *Scans that lag*): each particle is
scored for a scan where its own path was ``fraction`` of its motion since the previous scan
ago (on the line back to where it was then), not where it is; the particles are not moved
and the estimate is theirs; a scan after an interval without motion is scored where the
particles are. Expected values by hand, noise-free motion.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from haskond.core import Localizer
from haskond.filter import ParticleFilter
from haskond.odometry import DEFAULT_GEOMETRY
from haskond.scanlag import ScanLag

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench.synthetic import grid_world, observe, paper_world  # noqa: E402

EXACT = {"alpha": (0.0, 0.0, 0.0, 0.0), "roughen_m": 0.0, "roughen_rad": 0.0}
TIGHT = np.diag([1e-10, 1e-10, 1e-10])


def state(xs: list[float], ys: list[float]) -> np.ndarray:
    """Particles' rows x, y, theta (heading 0) as the filter holds them."""
    return np.array([xs, ys, [0.0] * len(xs)], dtype=np.float32)


def test_each_particle_is_scored_the_fraction_of_its_own_way_back() -> None:
    lag = ScanLag(3, 0.5)
    lag.keep(state([0.0, 1.0, 2.0], [0.0, 0.0, 0.0]))  # after the previous scan
    lag.move(1.0, 0.0)
    assert lag.points(state([0.0, 1.0, 2.0], [0.0, 0.0, 0.0])) is None  # nothing before it
    lag.keep(state([1.0, 2.0, 3.0], [0.0, 0.0, 0.0]))
    lag.move(1.0, 0.0)
    lag.move(0.0, 0.5)  # two increments since: only where each particle was counts
    # particle 0 went 1 m along x, particle 1 turned (to +y, 2 m), particle 2 stood
    at = lag.points(state([2.0, 2.0, 3.0], [0.0, 2.0, 0.0]))
    assert at is not None
    assert at[0] == pytest.approx([1.5, 2.0, 3.0])
    assert at[1] == pytest.approx([0.0, 1.0, 0.0])
    assert lag.lagged == 1
    quarter = ScanLag(1, 0.25)
    quarter.keep(state([0.0], [0.0]))
    quarter.move(1.0, 0.0)
    assert quarter.points(state([0.0], [0.0])) is None
    quarter.keep(state([0.0], [0.0]))
    quarter.move(-4.0, 0.0)  # backwards: the same rule
    at = quarter.points(state([-4.0], [4.0]))
    assert at is not None
    assert at[:, 0] == pytest.approx([-3.0, 3.0])


def test_not_after_a_stop_nor_without_motion() -> None:
    lag = ScanLag(1, 0.5)
    here = state([1.0], [1.0])
    for moves, lagged in (
        ([(1.0, 0.0)], False),  # the first move: nothing before it
        ([], False),  # standing: the scan is where the robot is
        ([(1.0, 0.0)], False),  # moved, but stood at the previous scan (stop and go)
        ([(1.0, 0.0)], True),  # moving on
        ([(0.0, 0.0)], False),  # an increment without translation is no motion
    ):
        for m in moves:
            lag.move(*m)
        assert (lag.points(here) is not None) is lagged
        lag.keep(here)
    lag.move(1.0, 0.0)
    assert lag.points(here) is None  # the interval before was without motion
    lag.keep(here)
    lag.move(1.0, 0.0)
    lag.clear()  # a reset: no motion since or before
    assert lag.points(here) is None
    off = ScanLag(1, 0.0)
    for _ in range(3):
        off.move(1.0, 0.0)
        assert off.points(here) is None
        off.keep(here)


def two_filters(lag: float) -> tuple[ParticleFilter, ParticleFilter]:
    """The same filter (grid world, 0.5 m landmarks; seed; start around (2, 5) heading 0)
    without and with the lag."""
    radio_map = GRID.radio_map()
    out = []
    for f in (0.0, lag):
        pf = ParticleFilter(radio_map, 500, seed=7, scan_lag_fraction=f, **EXACT)
        pf.reset_gaussian(2.0, 5.0, 0.0, np.diag([0.5, 0.5, 1e-10]))
        out.append(pf)
    return out[0], out[1]


GRID = grid_world(21, 8, seed=3)


def scan_at(xy: tuple[float, float], seed: int) -> dict[str, float]:
    return observe(GRID, GRID.landmark_index(xy), np.random.default_rng(seed))


def test_the_filter_scores_the_lagged_points_and_keeps_its_particles() -> None:
    """Moving +1 m a scan, scans taken half a step back (on a landmark: 0.5 m grid): with
    the lag the belief is weighted by where each particle was then, so it keeps up with the
    robot; scored where the particles are, the same scans pull it back along the path."""
    plain, lagged = two_filters(0.5)
    start_x = np.sort(lagged.particles[:, 0].astype(np.float64))
    for pf in (plain, lagged):
        pf.update(scan_at((2.0, 5.0), 1))
    err_plain, err_lag = [], []
    for k in range(1, 7):
        x_truth = 2.0 + k
        for pf in (plain, lagged):
            pf.predict(1.0, 0.0, 0.0)
            pf.update(scan_at((x_truth - 0.5, 5.0), 10 + k))
        err_plain.append(plain.estimate().x - x_truth)
        err_lag.append(lagged.estimate().x - x_truth)
    assert lagged.scan_lag.lagged == 5 and plain.scan_lag.lagged == 0
    # from the third scan on: the plain belief trails by about the lag, the lagged one not
    assert np.mean(err_plain[2:]) < -0.25
    assert abs(np.mean(err_lag[2:])) < 0.15
    # the particles are where the motion put them: each one is a start draw moved 6 m
    moved = lagged.particles[:, 0].astype(np.float64) - 6.0
    at = np.clip(np.searchsorted(start_x, moved), 1, len(start_x) - 1)
    nearest = np.minimum(np.abs(start_x[at] - moved), np.abs(start_x[at - 1] - moved))
    assert nearest.max() < 1e-4


def test_a_reset_forgets_where_the_particles_were() -> None:
    _, pf = two_filters(0.5)
    pf.update(scan_at((2.0, 5.0), 1))
    for k in (1, 2):
        pf.predict(1.0, 0.0, 0.0)
        pf.update(scan_at((2.0 + k, 5.0), 1 + k))
    assert pf.scan_lag.lagged == 1
    pf.reset_gaussian(8.0, 8.0, 0.0, TIGHT)
    pf.predict(0.5, 0.0, 0.0)
    pf.update(scan_at((8.5, 8.0), 5))
    # the first scan after a reset is scored where the particles are (their place before
    # the reset is another belief's)
    assert pf.scan_lag.lagged == 1
    assert pf.estimate().x == pytest.approx(8.5, abs=1e-3)
    pf.predict(0.5, 0.0, 0.0)
    pf.update(scan_at((8.5, 8.0), 6))
    assert pf.scan_lag.lagged == 2


def test_a_scan_after_a_lagged_one_without_motion_is_scored_where_the_particles_are() -> None:
    """Two scans at one stop: the second is scored at the particles, not at the points the
    lagged one was scored at (the same as after a zero odometry increment)."""
    radio_map = GRID.radio_map()
    pair = []
    for zero_predict in (False, True):
        pf = ParticleFilter(radio_map, 500, seed=7, resample_threshold=0.0, recovery="off", **EXACT)
        pf.reset_gaussian(2.0, 5.0, 0.0, np.diag([0.5, 0.5, 1e-10]))
        pf.update(scan_at((2.0, 5.0), 1))
        for k in (1, 2):
            pf.predict(1.0, 0.0, 0.0)
            pf.update(scan_at((1.5 + k, 5.0), 1 + k))
        assert pf.scan_lag.lagged == 1 and pf.stats.resamples == 0
        if zero_predict:
            pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at((4.0, 5.0), 9))
        pair.append(pf.estimate())
    assert pair[0].x == pytest.approx(pair[1].x, abs=1e-6)
    assert pair[0].y == pytest.approx(pair[1].y, abs=1e-6)


def test_the_fraction_is_checked_and_the_paper_has_none() -> None:
    radio_map = paper_world(0).radio_map()
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="scan_lag_fraction"):
            ParticleFilter(radio_map, 10, seed=1, scan_lag_fraction=bad)
    assert ParticleFilter(radio_map, 10, seed=1, paper=True).options.scan_lag_fraction == 0.0
    assert ParticleFilter(radio_map, 10, seed=1).options.scan_lag_fraction == 0.5


def test_the_localizer_times_scans_itself_so_its_filter_has_no_lag() -> None:
    radio_map = paper_world(0).radio_map()
    loc = Localizer(
        radio_map, DEFAULT_GEOMETRY, n_particles=50, seed=1,
        filter_options={"scan_lag_fraction": 0.5},
    )  # fmt: skip
    assert loc.filter.options.scan_lag_fraction == 0.0
    loc.set_map(radio_map)  # a map swap builds a new filter: still none
    assert loc.filter.options.scan_lag_fraction == 0.0
