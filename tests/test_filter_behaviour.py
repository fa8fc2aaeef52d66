"""Behaviour of the particle filter that the replay golden must not be the only guard of.

Each test holds for any correct implementation of the documented model (docs/filter.md,
the FilterOptions / MeasurementOptions docstrings) and uses only the public API:
``ParticleFilter`` (predict, update, estimate, reset_gaussian, particles, weights), ``Pose``
and ``MeasurementModel`` (units_of, set_scan_all, loglik). Options that shape a test's
numbers are passed explicitly, so retuning a default does not break it. Each was checked
to fail under a small deliberate bug (``scripts/mutation-check``, tests/README.md):

* motion: the sign of a lateral (dy) increment, in either preset; the AMCL noise scale;
* estimate: the heading's circular mean (atan2 argument order), the cluster radius;
* ``converged``: its heading rule for a moving robot;
* measurement: the ``sigma_max_dbm`` clip of a map's std; the Matérn-1/2 length of the
  default RSS field.
"""

from __future__ import annotations

import functools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from haskond.filter import ParticleFilter
from haskond.measurement import MeasurementModel, MeasurementOptions
from haskond.radiomap import RadioMap

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench.synthetic import PAPER_ROBOT_XY_M, SyntheticWorld, observe, paper_world  # noqa: E402


@functools.cache
def world(seed: int = 0) -> SyntheticWorld:
    """The Table 1 stand-in: 9 x 9 landmarks 1.2 m apart over 10 x 10 m, 5 APs."""
    return paper_world(seed)


@functools.cache
def world_map(seed: int = 0) -> RadioMap:
    return world(seed).radio_map()


def wrap(a: np.ndarray | float) -> Any:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def weighted_mean_xy(pf: ParticleFilter) -> tuple[float, float]:
    p, w = pf.particles.astype(np.float64), pf.weights.astype(np.float64)
    return float(w @ p[:, 0] / w.sum()), float(w @ p[:, 1] / w.sum())


TIGHT = np.diag([1e-10, 1e-10, 1e-10])  # a known pose: sd 10 um, 10 urad


# -- motion: the odometry increment is in the robot frame of the previous pose ----------------

HEADINGS_RAD = [0.0, math.pi / 2, 2.5, -2.0]
ALPHA = (0.02, 0.02, 0.01, 0.002)  # AMCL a1..a4, given explicitly
# The paper's jitter (+-0.05 m) averages out over 4000 particles (measured 0.0002 m). The
# AMCL model's heading noise of the motion's direction (sd 0.23 rad for a sideways move:
# rot1 = pi/2) shortens the mean displacement by exp(-sd^2 / 2): 0.013 m on 0.5 m, as
# measured. A flipped dy moves the mean by 2 x 0.5 m x |sin| or |cos| of the heading.
LATERAL_TOL_M = 0.03


@pytest.mark.parametrize("paper", [True, False], ids=["paper", "default"])
@pytest.mark.parametrize("theta_rad", HEADINGS_RAD)
@pytest.mark.parametrize("inc", [(0.0, 0.5, 0.0), (0.0, -0.5, 0.0), (0.3, 0.4, 0.2)])
def test_predict_moves_in_the_robot_frame(
    paper: bool, theta_rad: float, inc: tuple[float, float, float]
) -> None:
    # REP-103: x forward, y to the robot's left. A pure lateral increment (dx = 0) moves
    # the robot by dy along its left normal (-sin theta, cos theta), whatever the model.
    pf = ParticleFilter(
        world_map(), 4000, seed=1, paper=paper, **({} if paper else {"alpha": ALPHA})
    )
    x0, y0 = 5.0, 5.0
    pf.reset_gaussian(x0, y0, theta_rad, TIGHT)
    dx, dy, dth = inc
    pf.predict(dx, dy, dth)
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    want = (x0 + dx * c - dy * s, y0 + dx * s + dy * c)
    got = weighted_mean_xy(pf)
    assert math.hypot(got[0] - want[0], got[1] - want[1]) < LATERAL_TOL_M, (got, want)
    th = pf.particles[:, 2].astype(np.float64)
    mean_th = math.atan2(float(np.sin(th).mean()), float(np.cos(th).mean()))
    assert abs(float(wrap(mean_th - (theta_rad + dth)))) < 0.02


SPREAD_RTOL = 0.15  # sampling error of a std from 4000 draws is ~1.1 %; small-angle terms ~1 %


@pytest.mark.parametrize("noise", ["table", "fresh"])
def test_motion_noise_follows_the_odometry_model(noise: str) -> None:
    # The AMCL odometry model (Thrun, Burgard, Fox, Probabilistic Robotics, table 5.6) with
    # variances proportional to the squared motion: a straight 1 m move (rot1 = rot2 = 0,
    # trans = 1) has sd_trans = sqrt(a3) = 0.1 m along the motion, sd_rot1 = sd_rot2 =
    # sqrt(a2) = 0.141 rad, so a cross-track sd of ~sin(0.141) = 0.141 m and a heading sd
    # of sqrt(2 a2) = 0.2 rad. Without roughening nothing else adds noise.
    pf = ParticleFilter(
        world_map(), 4000, seed=2, alpha=ALPHA, roughen_m=0.0, roughen_rad=0.0, noise=noise
    )
    pf.reset_gaussian(3.0, 5.0, 0.0, TIGHT)
    pf.predict(1.0, 0.0, 0.0)
    p = pf.particles.astype(np.float64)
    a1, a2, a3, a4 = ALPHA
    assert np.std(p[:, 0]) == pytest.approx(math.sqrt(a3), rel=SPREAD_RTOL)
    assert np.std(p[:, 1]) == pytest.approx(math.sqrt(a2), rel=SPREAD_RTOL)
    assert np.std(wrap(p[:, 2])) == pytest.approx(math.sqrt(2 * a2), rel=SPREAD_RTOL)
    assert float(np.mean(p[:, 0])) == pytest.approx(4.0 - 0.01, abs=0.01)  # cos shortens a bit
    # a turn on the spot: sd_rot2 = sqrt(a1) * 1 rad; the position stays (sd_trans from a4)
    pf.reset_gaussian(3.0, 5.0, 0.0, TIGHT)
    pf.predict(0.0, 0.0, 1.0)
    p = pf.particles.astype(np.float64)
    assert np.std(wrap(p[:, 2] - 1.0)) == pytest.approx(math.sqrt(a1), rel=SPREAD_RTOL)
    assert np.hypot(p[:, 0] - 3.0, p[:, 1] - 5.0).max() < 6 * math.sqrt(a4)


def test_paper_jitter_is_uniform_005_m() -> None:
    # The paper's predict: a uniform +-0.05 m jitter on x and y (sd 0.05 / sqrt(3)).
    pf = ParticleFilter(world_map(), 4000, seed=3, paper=True)
    pf.reset_gaussian(5.0, 5.0, 0.3, TIGHT)
    pf.predict(0.0, 0.0, 0.0)
    p = pf.particles.astype(np.float64)
    for axis in (0, 1):
        d = p[:, axis] - 5.0
        assert np.abs(d).max() <= 0.05 + 1e-5
        assert np.std(d) == pytest.approx(0.05 / math.sqrt(3), rel=0.05)


# -- the heading estimate --------------------------------------------------------------------


@pytest.mark.parametrize("estimate", ["cluster", "mean"])
@pytest.mark.parametrize("spread_m", [0.01, 0.5], ids=["compact", "spread"])
@pytest.mark.parametrize("theta_rad", [0.4, 2.0, 3.1, -1.2, -3.1])
def test_estimate_heading_is_the_circular_mean(
    estimate: str, spread_m: float, theta_rad: float
) -> None:
    # Right after reset_gaussian the estimate's heading is the set's circular mean: the given
    # heading (sd 0.1 rad, 3000 particles: within 0.01 rad), also across +-pi. Both the
    # compact-set path and the cluster path (0.5 m spread) of the "cluster" estimate.
    pf = ParticleFilter(world_map(), 3000, seed=4, estimate=estimate)
    pf.reset_gaussian(5.0, 5.0, theta_rad, np.diag([spread_m**2, spread_m**2, 0.01]))
    pose = pf.estimate()
    assert abs(float(wrap(pose.theta - theta_rad))) < 0.02, pose.theta
    assert -math.pi <= pose.theta <= math.pi
    assert pose.error_m(5.0, 5.0) < 0.1


def square_drive(step_m: float = 0.1, side_m: float = 4.0) -> list[tuple[float, float, float]]:
    """Odometry of a counter-clockwise square: forward steps, 90 degree turns on the spot."""
    incs: list[tuple[float, float, float]] = []
    for _ in range(4):
        incs += [(step_m, 0.0, 0.0)] * round(side_m / step_m)
        incs.append((0.0, 0.0, math.pi / 2))
    return incs


# Measured over seeds 0-5 on maps 0-2: mean 0.011-0.073 rad (paper), 0.077-0.105 rad (default,
# whose recovery injects particles with uniform headings: single-scan spikes up to 0.89 rad).
# A swapped atan2 reports pi/2 - theta: errors of pi/2 on every side of the square.
HEADING_MEAN_BOUND_RAD = 0.15
HEADING_MAX_BOUND_RAD = 1.2


@pytest.mark.parametrize("paper", [True, False], ids=["paper", "default"])
@pytest.mark.parametrize("seed", [0, 1])
def test_heading_estimate_follows_a_moving_robot(paper: bool, seed: int) -> None:
    # A square drive from a known start (tracking), odometry with 5 % scale noise, a scan of
    # the nearest landmark's fingerprint at every step: the robot faces 0, pi/2, pi, -pi/2
    # in turn, and the estimate's heading must follow within the bounds (HEADING_* above).
    w, m = world(seed), world_map(seed)
    pf = ParticleFilter(m, 1000, seed=seed, paper=paper)
    x, y, th = 3.0, 3.0, 0.0
    pf.reset_gaussian(x, y, th, np.diag([0.01, 0.01, 0.001]))
    rng = np.random.default_rng(2000 + seed)
    errs = []
    for dx, dy, dth in square_drive():
        x += dx * math.cos(th) - dy * math.sin(th)
        y += dx * math.sin(th) + dy * math.cos(th)
        th += dth
        pf.predict(dx * (1 + 0.05 * rng.standard_normal()), 0.0, dth * (1 + 0.05 * rng.normal()))
        assert pf.update(observe(w, (x, y), rng))
        errs.append(abs(float(wrap(pf.estimate().theta - th))))
    assert float(np.mean(errs)) < HEADING_MEAN_BOUND_RAD, float(np.mean(errs))
    assert max(errs) < HEADING_MAX_BOUND_RAD, max(errs)


# -- converged: a moving robot's heading must be known ------------------------------------------


def shuffle(pf: ParticleFilter, rng: np.random.Generator, moves: int = 8) -> list[bool]:
    """Forward and back by 0.1 m ``moves`` times each at the paper's robot position, a scan
    of its fingerprint after every move: 1.6 m driven, the position unchanged. Returns the
    ``converged`` flag after each move."""
    flags = []
    for k in range(2 * moves):
        pf.predict(0.1 if k % 2 == 0 else -0.1, 0.0, 0.0)
        assert pf.update(observe(world(), PAPER_ROBOT_XY_M, rng))
        flags.append(pf.estimate().converged)
    return flags


@pytest.mark.parametrize("paper", [True, False], ids=["paper", "default"])
def test_moving_robot_with_unknown_heading_is_not_converged(paper: bool) -> None:
    # Forward-and-back odometry brings every particle back to where it started whatever its
    # heading, and WiFi says nothing about headings: the position is known, the heading is
    # not, and the robot has moved 1.6 m (past converged_heading_after_m). So `converged`
    # must stay off. With a known heading the same run is converged (the control).
    # The radius is the default (3 x spacing, a 95 % ellipse with the map term): the
    # heading rule, not the radius, is what must keep the flag off here.
    opts: dict[str, Any] = dict(converged_weight=0.9, converged_heading_after_m=0.5)
    x, y = PAPER_ROBOT_XY_M
    unknown = ParticleFilter(world_map(), 2000, seed=6, paper=paper, **opts)
    unknown.reset_gaussian(x, y, 0.0, np.diag([0.01, 0.01, 1e4]))  # headings ~ uniform
    th = unknown.particles[:, 2].astype(np.float64)
    assert math.hypot(float(np.cos(th).mean()), float(np.sin(th).mean())) < 0.1  # precondition
    flags = shuffle(unknown, np.random.default_rng(6))
    pose = unknown.estimate()
    assert pose.error_m(x, y) < 0.5  # the position is known ...
    assert not any(flags[5:]), flags  # ... but from 0.6 m on, never converged
    known = ParticleFilter(world_map(), 2000, seed=6, paper=paper, **opts)
    known.reset_gaussian(x, y, 0.0, np.diag([0.01, 0.01, 0.003]))
    flags = shuffle(known, np.random.default_rng(6))
    assert all(flags[5:]), flags


# -- the measurement model: what the filter's likelihood sees --------------------------------


def plain_options(**kw: Any) -> MeasurementOptions:
    """Gaussian, scan APs only, no tempering: a unit's log-likelihood of a one-AP scan is
    -(z - mu)^2 / (2 sigma^2) - log sigma, so mu and sigma can be read off it."""
    base: dict[str, Any] = dict(
        likelihood="gaussian", missing="ignore", temper=1.0, sigma_dbm=4.0, use_map_std=True
    )
    base.update(kw)
    return MeasurementOptions().with_overrides(**base)


def field_at(
    model: MeasurementModel, xy_m: np.ndarray, ap: int, z0_dbm: float = -60.0, h_db: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """(mu dBm, sigma dB) the model holds for AP column ``ap`` at points ``xy_m`` (P, 2),
    from its log-likelihood of three one-AP scans (a parabola in z: exact, up to float32)."""
    n = model.n
    assert xy_m.shape[0] <= n
    xy = np.zeros((2, n), np.float32)
    xy[:, :] = xy_m[0][:, None]
    xy[:, : xy_m.shape[0]] = xy_m.T
    model.units_of(xy)
    out = np.empty(n + len(model.probe_landmarks), np.float32)
    f = []
    for z in (z0_dbm - h_db, z0_dbm, z0_dbm + h_db):
        model.set_scan_all([ap], [z])
        f.append(model.loglik(1, out)[: xy_m.shape[0]].astype(np.float64))
    a = (f[2] + f[0] - 2 * f[1]) / (2 * h_db**2)  # -1 / (2 sigma^2)
    mu = z0_dbm - (f[2] - f[0]) / (4 * h_db * a)
    return mu, np.sqrt(-1.0 / (2 * a))


def noisy_map(std_db: float) -> RadioMap:
    """The paper map with a per-cell std of ``std_db`` everywhere (a noisy survey)."""
    m = world_map()
    return RadioMap(m.positions, list(m.bssids), m.rss, std=np.full(m.rss.shape, std_db),
                    bounds=m.bounds)  # fmt: skip


@pytest.mark.parametrize("model_name", ["nearest", "interpolated"])
@pytest.mark.parametrize(
    ("std_db", "bound", "at_bound_db"),
    [(25.0, "sigma_max_dbm", 6.0), (0.5, "sigma_min_dbm", 2.0)],
    ids=["above-max", "below-min"],
)
def test_map_std_beyond_the_sigma_bounds_is_scored_at_the_bound(
    model_name: str, std_db: float, bound: str, at_bound_db: float
) -> None:
    # docs/filter.md: sigma per AP from the map's std, kept within [sigma_min_dbm,
    # sigma_max_dbm]. So a map whose std is beyond a bound scores scans exactly as the same
    # map with its std at the bound (sigma_dbm, which the pooling shrinks towards, is set
    # to the bound too). The nearest model holds sigma as such (the bound itself); the
    # interpolated one adds its kriging variance, the same in both.
    lm = world_map().positions[[0, 20, 40, 80]]
    bounds = {"sigma_min_dbm": 2.0, "sigma_max_dbm": 6.0}
    o = plain_options(model=model_name, sigma_dbm=at_bound_db, **bounds)
    beyond = MeasurementModel(noisy_map(std_db), 8, o)
    at = MeasurementModel(noisy_map(at_bound_db), 8, o)
    for ap in range(5):
        mu_b, sigma_b = field_at(beyond, lm, ap)
        mu_a, sigma_a = field_at(at, lm, ap)
        np.testing.assert_allclose(sigma_b, sigma_a, rtol=1e-3)
        np.testing.assert_allclose(mu_b, mu_a, atol=1e-3)
        if model_name == "nearest":
            np.testing.assert_allclose(sigma_b, bounds[bound], rtol=1e-3)


def spread_m(pf: ParticleFilter) -> float:
    """The particle set's weighted 1-sigma radius about its mean, metres."""
    p, w = pf.particles.astype(np.float64), pf.weights.astype(np.float64)
    mx, my = weighted_mean_xy(pf)
    return math.sqrt(float(w @ ((p[:, 0] - mx) ** 2 + (p[:, 1] - my) ** 2)) / float(w.sum()))


def test_a_map_noisier_than_sigma_max_still_localises() -> None:
    # A survey whose std is 25 dB (a bad one) must not flatten the likelihood when the
    # operator caps sigma at 4 dB: 20 scans (3 dB noise) at the paper's robot then find it
    # as on a good map. Uncapped (sigma_max 40 dB) the same scans leave the set spread over
    # metres. Measured over seeds 0-7: capped error <= 0.07 m, set radius 0.09-0.12 m,
    # converged; uncapped radius 2.05-2.56 m, never converged.
    x, y = PAPER_ROBOT_XY_M
    result = {}
    for cap_db in (4.0, 40.0):
        pf = ParticleFilter(noisy_map(25.0), 1000, seed=7, sigma_max_dbm=cap_db)
        rng = np.random.default_rng(7)
        for _ in range(20):
            pf.predict(0.0, 0.0, 0.0)
            assert pf.update(observe(world(), PAPER_ROBOT_XY_M, rng))
        pose = pf.estimate()
        result[cap_db] = (pose.error_m(x, y), spread_m(pf), pose.converged)
    (err_c, spread_c, conv_c), (_, spread_u, conv_u) = result[4.0], result[40.0]
    assert err_c < 0.3 and spread_c < 0.3 and conv_c, result
    assert spread_u > 1.5 and not conv_u, result


def line_map(values_dbm: list[float]) -> RadioMap:
    """Landmarks 1 m apart on the line y = 0.5 (x = 0.5, 1.5, ...) of a 16 x 1 m strip,
    one AP with the given fingerprints: far along the strip no landmark is near."""
    x = 0.5 + np.arange(len(values_dbm), dtype=np.float64)
    pos = np.column_stack([x, np.full_like(x, 0.5)])
    rss = np.asarray(values_dbm, dtype=np.float64)[:, None]
    return RadioMap(pos, ["0e:00:00:00:00:01"], rss, bounds=(0.0, 0.0, 16.0, 1.0))


@pytest.mark.parametrize("length_factor", [1.0, 2.0, 3.0])
def test_matern12_field_reverts_to_the_mean_with_the_kernel_length(length_factor: float) -> None:
    # The default RSS field is kriging with a Matern-1/2 (exponential) kernel of length
    # L = gp_length_factor x median landmark spacing (docs/filter.md). Beyond the last of a
    # row of landmarks, on their line, every kernel term is exp(-(x - x_i) / L), so the
    # field's departure from the prior mean decays as exp(-x / L) exactly: three points
    # 2 m apart give L = 2 m / ln(ratio of the successive differences), whatever the prior
    # (the AP's mean) and the nugget. The raster puts the points 0.05 m off the line
    # (relative error ~1e-4).
    m = line_map([-70.0, -66.0, -58.0, -45.0])
    assert m.median_spacing_m() == pytest.approx(1.0)
    o = plain_options(
        model="interpolated", gp_kernel="matern12", gp_length_factor=length_factor,
        use_map_std=False,
    )  # fmt: skip
    model = MeasurementModel(m, 4, o)
    xs = np.array([6.04, 8.04, 10.04])
    mu, _ = field_at(model, np.column_stack([xs, np.full(3, 0.5)]), 0)
    ratio = (mu[0] - mu[1]) / (mu[1] - mu[2])
    length_m = 2.0 / math.log(ratio)
    assert length_m == pytest.approx(length_factor * 1.0, rel=0.02), (mu, length_m)
    assert abs(mu[2] - np.mean([-70.0, -66.0, -58.0, -45.0])) < abs(mu[0] + 45.0)  # reverting


def mirror_map() -> RadioMap:
    """Landmarks on a 0.8 m grid symmetric about x = 5 (0.6 ... 9.4 m) and three APs on the
    line x = 5: the fingerprint at (x, y) is exactly the one at (10 - x, y)."""
    axis = 5.0 + 0.8 * (np.arange(12) - 5.5)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel()])
    aps = np.array([(5.0, 0.3), (5.0, 9.7), (5.0, 5.0)])
    folded = np.abs(pos[:, None, 0] - aps[None, :, 0])  # |x - 5|: bit-identical mirror pairs
    d_m = np.hypot(folded, pos[:, None, 1] - aps[None, :, 1])
    rss = -40.0 - 28.0 * np.log10(np.maximum(d_m, 1.0))
    return RadioMap(pos, [f"0a:00:00:00:00:0{k}" for k in (1, 2, 3)], rss,
                    bounds=(0.0, 0.0, 10.0, 10.0))  # fmt: skip


def test_cluster_estimate_is_the_strong_mode_only() -> None:
    # Two modes 2.4 m apart: the fingerprints at (3.8, 6.2) and (6.2, 6.2) are identical,
    # and the prior (a Gaussian around the first, sd 1.5 m) gives it ~3.5 x the particles.
    # The cluster is the particles within 1.5 cluster cells (1.5 m here) of the mode
    # (docs/filter.md), and every particle of the other mode's 0.8 m cell is over 1.9 m from
    # (3.8, 6.2): the estimate is the strong mode's mean, its weight only that mode's share.
    m = mirror_map()
    strong, weak = (3.8, 6.2), (6.2, 6.2)
    opts: dict[str, Any] = dict(
        model="nearest", likelihood="gaussian", sigma_dbm=1.0, sigma_min_dbm=0.5,
        use_map_std=False, temper=1.0, missing="ignore", resample_threshold=0.0,
        recovery="off", ess_floor=0.0, estimate="cluster", cluster_cell_m=1.0,
        cov_spread_factor=1.0, cov_map_factor=0.0,  # the prior handed over as it is
    )  # fmt: skip
    pf = ParticleFilter(m, 20_000, seed=9, **opts)
    pf.reset_gaussian(*strong, 0.0, np.diag([1.5**2, 1.5**2, 0.01]))
    d2 = np.sum((m.positions - np.asarray(strong)) ** 2, axis=1)
    scan = dict(zip(m.bssids, m.rss[int(np.argmin(d2))].tolist(), strict=True))
    for _ in range(5):
        pf.predict(0.0, 0.0, 0.0)
        assert pf.update(scan)
    p, w = pf.particles.astype(np.float64), pf.weights.astype(np.float64)
    share = {
        c: float(w[np.maximum(np.abs(p[:, 0] - c[0]), np.abs(p[:, 1] - c[1])) <= 0.45].sum())
        for c in (strong, weak)
    }
    assert share[strong] + share[weak] > 0.99 and 0.1 < share[weak] < 0.35, share  # precondition
    pose = pf.estimate()
    assert pose.error_m(*strong) < 0.1, (pose.x, pose.y)
    assert pose.cluster_weight == pytest.approx(share[strong], abs=0.01)


def test_a_robot_standing_still_does_not_shrink_its_reported_spread_away() -> None:
    # Scans taken at one place share that place's map error, so the reported spread of a
    # standing robot is widened by sqrt(scans there), up to cov_still_scans (4: x 2); a
    # move of half a landmark spacing (0.6 m here) starts a new place. The options change
    # the reported covariance only: two filters with the same seed keep the same particles.
    m = world_map()
    scan = observe(world(), PAPER_ROBOT_XY_M, np.random.default_rng(3))
    pfs = [ParticleFilter(m, 2000, seed=5, cov_still_scans=k) for k in (4, 1)]
    map_var = pfs[0].estimator.map_var_m2

    def ratio() -> float:
        a, b = (pf.estimate() for pf in pfs)
        assert (a.x, a.y, a.theta) == (b.x, b.y, b.theta)
        return (a.cov[0, 0] - map_var) / (b.cov[0, 0] - map_var)

    for pf in pfs:
        pf.reset_gaussian(*PAPER_ROBOT_XY_M, 0.0, np.diag([0.5, 0.5, 0.01]))
    seen = []
    for _ in range(6):
        for pf in pfs:
            pf.predict(0.0, 0.0, 0.0)
            pf.update(scan)
        seen.append(ratio())
    np.testing.assert_allclose(seen, [1.0, math.sqrt(2), math.sqrt(3), 2.0, 2.0, 2.0], rtol=1e-5)
    for pf in pfs:
        pf.predict(0.7, 0.0, 0.0)
        pf.update(scan)
    assert ratio() == pytest.approx(1.0, rel=1e-5)
