"""The estimate stage alone: the calibrated covariance and what ``converged`` promises."""

from __future__ import annotations

import math

import numpy as np
import pytest

from haskond.estimate import CHI2_2D_95, Estimator

BOUNDS = (0.0, 0.0, 20.0, 20.0)


def estimator(n: int, map_var_m2: float, radius_m: float) -> Estimator:
    return Estimator(
        BOUNDS, n, mode="cluster", cluster_cell_m=1.0, map_var_m2=map_var_m2,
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


def test_covariance_is_the_particles_plus_the_map_term() -> None:
    b, w = cloud(4000, 0.3)
    plain = estimator(4000, 0.0, 5.0).estimate(b, w, 4000.0, 0.0).cov
    calibrated = estimator(4000, 0.7, 5.0).estimate(b, w, 4000.0, 0.0).cov
    np.testing.assert_allclose(calibrated - plain, np.diag([0.7, 0.7, 0.0]), atol=1e-9)
    assert plain[0, 0] == pytest.approx(0.09, rel=0.1)


@pytest.mark.parametrize("sd_m", [0.05, 0.3])  # the compact path and the mean-shift path
def test_converged_when_the_95_ellipse_fits_the_promised_radius(sd_m: float) -> None:
    b, w = cloud(4000, sd_m)
    map_var = 0.2
    # the 95 % radius of the cluster: sqrt(chi2 * (particle variance + map term))
    need = math.sqrt(CHI2_2D_95 * (2 * sd_m**2 + map_var))
    assert estimator(4000, map_var, 1.2 * need).estimate(b, w, 4000.0, 0.0).converged
    assert not estimator(4000, map_var, 0.6 * need).estimate(b, w, 4000.0, 0.0).converged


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
    # 20 % of the weight on the 5 % at another place 6 m away. The particle support alone
    # would flag the cluster; its share of the weight (about 0.8) must keep it unflagged.
    n = 4000
    b, _ = cloud(n, sd_m)
    far = int(0.05 * n)
    b[0, :far] += 6.0
    w = np.empty(n, np.float32)
    w[:far] = 0.2 / far
    w[far:] = 0.8 / (n - far)
    pose = estimator(n, 0.0, 3.0).estimate(b, w, 1.0 / float(np.sum(w * w)), 0.0)
    assert math.hypot(pose.x - 10.0, pose.y - 10.0) < 0.2  # the cluster, not the mean
    assert pose.cluster_weight == pytest.approx(0.8, abs=0.02)
    assert not pose.converged
    w.fill(1.0 / n)  # the same particles, equal weights: 95 % of the weight, converged
    assert estimator(n, 0.0, 3.0).estimate(b, w, float(n), 0.0).converged
