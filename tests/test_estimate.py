"""The estimate stage alone: the calibrated covariance and what ``converged`` promises."""

from __future__ import annotations

import math

import numpy as np
import pytest

from haskond.estimate import CHI2_2D_95, Estimator

BOUNDS = (0.0, 0.0, 20.0, 20.0)


def estimator(n: int, map_var_m2: float, radius_m: float, spread: float = 1.0) -> Estimator:
    return Estimator(
        BOUNDS, n, mode="cluster", cluster_cell_m=1.0, spread_factor=spread,
        map_var_m2=map_var_m2,
        converged_radius_m=radius_m, converged_weight=0.9, converged_support=0.9,
        converged_heading_after_m=0.5, converged_heading_r=0.9,
    )  # fmt: skip


def cloud(n: int, sd_m: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    b = np.zeros((6, n), np.float32)
    b[0] = 10.0 + sd_m * rng.standard_normal(n)
    b[1] = 10.0 + sd_m * rng.standard_normal(n)
    b[2] = 0.1 * rng.standard_normal(n)
    b[5] = 1.0
    return b, np.full(n, 1.0 / n, np.float32)


def test_covariance_is_the_particles_times_the_spread_factor_plus_the_map_term() -> None:
    b, w = cloud(4000, 0.3)
    b[2] += 0.2 * (b[0] - 10.0)  # a heading correlated with x: the x-theta term is not 0
    plain = estimator(4000, 0.0, 5.0).estimate(b, w, 4000.0, 0.0).cov
    calibrated = estimator(4000, 0.7, 5.0, spread=3.0).estimate(b, w, 4000.0, 0.0).cov
    assert plain[0, 0] == pytest.approx(0.09, rel=0.1)
    assert abs(plain[0, 2]) > 0.01
    want = plain.copy()
    want[:2, :2] = 3.0 * plain[:2, :2] + 0.7 * np.eye(2)
    want[:2, 2] *= math.sqrt(3.0)
    want[2, :2] *= math.sqrt(3.0)
    np.testing.assert_allclose(calibrated, want, rtol=1e-6, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(calibrated) > 0)  # D cov D keeps it positive definite


@pytest.mark.parametrize("sd_m", [0.05, 0.3])  # the compact path and the mean-shift path
@pytest.mark.parametrize("spread", [1.0, 3.0])
def test_converged_when_the_95_ellipse_fits_the_promised_radius(sd_m: float, spread: float) -> None:
    b, w = cloud(4000, sd_m)
    map_var = 0.2
    # the reported 95 % radius: sqrt(chi2 * (spread x particle variance + map term))
    need = math.sqrt(CHI2_2D_95 * (spread * sd_m**2 + map_var))
    assert estimator(4000, map_var, 1.15 * need, spread).estimate(b, w, 4000.0, 0.0).converged
    assert not estimator(4000, map_var, 0.85 * need, spread).estimate(b, w, 4000.0, 0.0).converged


def test_an_elongated_corridor_belief_converges_when_its_ellipse_fits() -> None:
    # A belief along a corridor (sd 1.0 m along x, 0.1 m across) holds under 90 % (87 %) of
    # its weight within any 1.5 m cluster, yet its 95 % ellipse (semi-major 2.45 m) fits a
    # 3 m promise: the flag is judged within the promised radius, not the cluster's.
    n = 4000
    rng = np.random.default_rng(1)
    b = np.zeros((6, n), np.float32)
    b[0] = 10.0 + 1.0 * rng.standard_normal(n)
    b[1] = 10.0 + 0.1 * rng.standard_normal(n)
    b[5] = 1.0
    w = np.full(n, 1.0 / n, np.float32)
    pose = estimator(n, 0.0, 3.0).estimate(b, w, float(n), 0.0)
    assert pose.cluster_weight < 0.9
    assert pose.converged
    assert not estimator(n, 0.0, 2.0).estimate(b, w, float(n), 0.0).converged


def test_a_map_term_beyond_the_promise_never_converges() -> None:
    b, w = cloud(1000, 0.01)
    est = estimator(1000, 1.0, math.sqrt(CHI2_2D_95 * 1.0) - 0.01)
    assert not est.estimate(b, w, 1000.0, 0.0).converged


@pytest.mark.parametrize("sd_m", [0.05, 0.3])  # the compact path and the mean-shift path
def test_converged_needs_the_particles_not_only_one_scans_weights(sd_m: float) -> None:
    # 84 % of the particles in a tight cluster holding 98.5 % of the weight, 16 % at another
    # place 6 m away (the demo's seed-10/13 failure: one scan favoured a wrong mode while
    # the set still carried the other): the weight rule alone would flag it.
    n = 4000
    b, _ = cloud(n, sd_m)
    far = int(0.16 * n)
    b[0, :far] += 6.0
    w = np.empty(n, np.float32)
    w[:far] = 0.015 / far
    w[far:] = 0.985 / (n - far)
    est = estimator(n, 0.0, 3.0)
    pose = est.estimate(b, w, 1.0 / float(np.sum(w * w)), 0.0)
    assert pose.cluster_weight >= 0.9 and math.hypot(pose.x - 10.0, pose.y - 10.0) < 0.2
    assert not pose.converged
    b[0, :far] -= 6.0  # the same weights with every particle in the cluster: converged
    assert estimator(n, 0.0, 3.0).estimate(b, w, float(n), 0.0).converged


@pytest.mark.parametrize("sd_m", [0.05, 0.3])
def test_converged_needs_the_weight_not_only_the_particles(sd_m: float) -> None:
    # The mirror case: 95 % of the particles in a tight cluster, but the last scans put
    # 12 % of the weight on the 5 % at another place 4.6 m away, just beyond the promised
    # 4 m. The whole set's 95 % ellipse still fits (variance about 0.12 x 0.88 x 4.6^2 =
    # 2.2 m^2: semi-major 3.7 m) and the particle support alone would flag it; the weight
    # within the radius (0.88) must keep it unflagged.
    n = 4000
    b, _ = cloud(n, sd_m)
    far = int(0.05 * n)
    b[0, :far] += 4.6
    w = np.empty(n, np.float32)
    w[:far] = 0.12 / far
    w[far:] = 0.88 / (n - far)
    pose = estimator(n, 0.0, 4.0).estimate(b, w, 1.0 / float(np.sum(w * w)), 0.0)
    assert math.hypot(pose.x - 10.0, pose.y - 10.0) < 0.2  # the cluster, not the mean
    assert pose.cluster_weight == pytest.approx(0.88, abs=0.02)
    assert not pose.converged
    w.fill(1.0 / n)  # the same particles, equal weights: 95 % of the weight, converged
    assert estimator(n, 0.0, 4.0).estimate(b, w, float(n), 0.0).converged


def test_scans_at_one_place_widen_the_reported_spread_up_to_the_cap() -> None:
    b, w = cloud(4000, 0.3)
    est = Estimator(
        BOUNDS, 4000, mode="cluster", cluster_cell_m=1.0, spread_factor=3.0, map_var_m2=0.0,
        still_scans_cap=4, converged_radius_m=5.0, converged_weight=0.9,
        converged_support=0.9, converged_heading_after_m=0.5, converged_heading_r=0.9,
    )  # fmt: skip
    plain = estimator(4000, 0.0, 5.0).estimate(b, w, 4000.0, 0.0).cov
    for still, factor in ((1, 3.0), (2, 3.0 * math.sqrt(2)), (4, 6.0), (9, 6.0)):
        cov = est.estimate(b, w, 4000.0, 0.0, still).cov
        np.testing.assert_allclose(cov[:2, :2], factor * plain[:2, :2], rtol=1e-6)
        assert cov[2, 2] == pytest.approx(plain[2, 2])


def corridor(var_long_m2: float, var_across_m2: float, angle_rad: float, copies: int = 50):
    """Four points (u, v) = (+-sqrt(L), +-sqrt(S)) about (10, 10), rotated by ``angle_rad``,
    each ``copies`` times, equal weights: along the corridor variance L exactly, across S,
    no correlation in (u, v)."""
    su, sv = math.sqrt(var_long_m2), math.sqrt(var_across_m2)
    uv = np.array([(su, sv), (su, -sv), (-su, sv), (-su, -sv)] * copies)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    n = uv.shape[0]
    b = np.zeros((6, n), np.float32)
    b[0] = 10.0 + c * uv[:, 0] - s * uv[:, 1]
    b[1] = 10.0 + s * uv[:, 0] + c * uv[:, 1]
    b[5] = 1.0
    return b, np.full(n, 1.0 / n, np.float32)


@pytest.mark.parametrize("var_long_m2", [1.0, 0.6])
def test_a_diagonal_corridor_is_judged_by_its_largest_variance(var_long_m2: float) -> None:
    # A promise of R = sqrt(5.99 * 0.75) = 2.12 m allows a largest variance of 0.75 m^2.
    # Rotated 45 deg, the corridor's x and y variances are (L + S) / 2 each and their
    # covariance (L - S) / 2: with L = 1, S = 0.01 that is 0.505 and 0.495, and the largest
    # eigenvalue 0.505 + 0.495 = 1.0 > 0.75: not converged (the diagonal alone, 0.505,
    # would pass). With L = 0.6 the largest is 0.6 <= 0.75: converged.
    n = 200
    radius = math.sqrt(CHI2_2D_95 * 0.75)
    b, w = corridor(var_long_m2, 0.01, math.pi / 4)
    est = Estimator(
        BOUNDS, n, mode="mean", cluster_cell_m=1.0, spread_factor=1.0, map_var_m2=0.0,
        converged_radius_m=radius, converged_weight=0.9, converged_support=0.9,
        converged_heading_after_m=0.5, converged_heading_r=0.9,
    )  # fmt: skip
    pose = est.estimate(b, w, float(n), 0.0)
    assert pose.cov[0, 0] == pytest.approx((var_long_m2 + 0.01) / 2, rel=1e-5)
    assert pose.cov[0, 1] == pytest.approx((var_long_m2 - 0.01) / 2, rel=1e-5)
    assert pose.converged is (var_long_m2 <= 0.75)


def test_the_densest_block_search_finds_the_heavier_of_two_modes() -> None:
    # 30 % of the weight at (2.25, 8.25), 70 % at (8.25, 2.25): transposed cells of a
    # 0.5 m raster (columns 4 / 16, rows 16 / 4). The weighted mean (6.45, 4.05) lies
    # 2.5 m from both, beyond the 0.75 m cluster radius, so the search starts from the
    # densest 3 x 3 block: the 70 % mode (column 16, row 4). Read with x and y swapped,
    # that block would be the 30 % mode's place.
    jitter = np.array([-0.1, 0.0, 0.1])
    heavy = [(8.25 + dx, 2.25 + dy) for dx in jitter for dy in jitter] * 7  # 63
    light = [(2.25 + dx, 8.25 + dy) for dx in jitter for dy in jitter] * 3  # 27
    xy = np.array(heavy + light)
    n = xy.shape[0]
    b = np.zeros((6, n), np.float32)
    b[0], b[1], b[5] = xy[:, 0], xy[:, 1], 1.0
    w = np.full(n, 1.0 / n, np.float32)
    est = Estimator(
        (0.0, 0.0, 10.0, 10.0), n, mode="cluster", cluster_cell_m=0.5, spread_factor=1.0,
        map_var_m2=0.0, converged_radius_m=1.0, converged_weight=0.9, converged_support=0.9,
        converged_heading_after_m=0.5, converged_heading_r=0.9,
    )  # fmt: skip
    pose = est.estimate(b, w, float(n), 0.0)
    assert (pose.x, pose.y) == pytest.approx((8.25, 2.25), abs=1e-5)
    assert pose.cluster_weight == pytest.approx(0.7, abs=1e-6)


def tracking_estimator(n: int, start_from_mean: bool) -> Estimator:
    return Estimator(
        BOUNDS, n, mode="cluster", cluster_cell_m=1.0, spread_factor=1.0, map_var_m2=0.0,
        start_from_mean=start_from_mean, converged_radius_m=3.0, converged_weight=0.9,
        converged_support=0.9, converged_heading_after_m=0.5, converged_heading_r=0.9,
    )  # fmt: skip


def corridor_cloud(n: int, x_m: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A walking robot's belief along a corridor (sd 0.8 m along x, 0.1 m across)."""
    rng = np.random.default_rng(seed)
    b = np.zeros((6, n), np.float32)
    b[0] = x_m + 0.8 * rng.standard_normal(n)
    b[1] = 10.0 + 0.1 * rng.standard_normal(n)
    b[5] = 1.0
    return b, np.full(n, 1.0 / n, np.float32)


@pytest.mark.parametrize("step_m", [0.6, 0.8, 1.0, 1.2])  # WiFine: 1.2 / 1.7 m per scan
def test_the_estimate_keeps_up_with_a_moving_belief(step_m: float) -> None:
    # The last estimate was made before the robot moved: the mean shift's window there
    # holds the cloud's trailing part, so the estimate lags behind the belief (issue 16:
    # WiFine's error is mostly along the walk; at larger steps the window holds under half
    # the weight every other scan and the densest-block search resets it, so the lag
    # alternates). From the set's mean the mode is found whole.
    n = 4000
    lag = {}
    for from_mean in (False, True):
        est = tracking_estimator(n, from_mean)
        behind = []
        for k in range(8):
            b, w = corridor_cloud(n, 4.0 + step_m * k, seed=k)
            pose = est.estimate(b, w, float(n), step_m * k)
            behind.append(float(b[0] @ w) - pose.x)
        lag[from_mean] = float(np.mean(behind[2:]))
    assert lag[False] > 0.2  # the window from the last estimate lags (0.23-0.49 m)
    assert abs(lag[True]) < 0.05
    assert lag[True] < 0.2 * lag[False]


def test_from_the_mean_a_far_mode_does_not_take_over_the_estimate() -> None:
    # Two modes 8 m apart (weights 0.6 / 0.4): the set's mean lies between them, where the
    # window holds little weight, so the mode tracked from the last estimate stays.
    n = 4000
    rng = np.random.default_rng(3)
    b = np.zeros((6, n), np.float32)
    heavy = rng.random(n) < 0.6
    b[0] = np.where(heavy, 6.0, 14.0) + 0.5 * rng.standard_normal(n)
    b[1] = 10.0 + 0.5 * rng.standard_normal(n)
    b[5] = 1.0
    w = np.full(n, 1.0 / n, np.float32)
    est = tracking_estimator(n, True)
    for _ in range(3):
        pose = est.estimate(b, w, float(n), 0.0)
        assert pose.x == pytest.approx(float(b[0][heavy].mean()), abs=0.05)
        assert pose.cluster_weight == pytest.approx(0.6, abs=0.05)
