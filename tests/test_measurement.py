"""Measurement models: both scoring paths against a float64 reference, the interpolated
field at the landmarks, tempering, and the missing-AP policies.

Options are always given explicitly (their defaults are still being tuned).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import pytest

from haskond.measurement import (
    CHUNK_APS,
    MeasurementModel,
    MeasurementOptions,
    landmark_detection_rate,
)
from haskond.radiomap import RadioMap

N_APS = 40  # more than two chunks of CHUNK_APS


@functools.cache
def many_ap_map() -> RadioMap:
    """36 landmarks (a 6 x 6 grid, 1.5 m apart) and 40 APs; far APs unheard (NaN);
    per-cell std and counts, so the map-std path runs too."""
    rng = np.random.default_rng(42)
    axis = np.arange(6) * 1.5
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel()])
    aps = rng.uniform(-3.0, 10.5, (N_APS, 2))
    d_m = np.hypot(pos[:, None, 0] - aps[None, :, 0], pos[:, None, 1] - aps[None, :, 1])
    rss = -40.0 - 30.0 * np.log10(np.maximum(d_m, 1.0)) + rng.normal(0, 4.0, d_m.shape)
    rss[rss < -75.0] = np.nan
    count = np.where(np.isnan(rss), 0, rng.integers(1, 30, rss.shape))
    std = np.where(count > 1, rng.uniform(1.0, 6.0, rss.shape), np.nan)
    bssids = [f"0a:00:00:00:{k // 256:02x}:{k % 256:02x}" for k in range(N_APS)]
    return RadioMap(pos, bssids, rss, std=std, count=count)


def options(**kw: Any) -> MeasurementOptions:
    """Every option that shapes the numbers, explicitly; ``kw`` overrides."""
    base: dict[str, Any] = dict(
        model="interpolated",
        likelihood="student",
        nu=4.0,
        sigma_dbm=4.0,
        use_map_std=True,
        sigma_min_dbm=2.0,
        sigma_max_dbm=10.0,
        missing="detect",
        floor_dbm=-100.0,
        detect_mid_dbm=-88.0,
        detect_width_db=3.0,
        detect_p_min=0.03,
        temper=1.0,
        k_eff=6.0,
        gp_kernel="matern32",
        gp_length_factor=1.0,
        gp_sigma_db=6.0,
        gp_nugget=0.05,
        cells_per_spacing=3.0,
    )
    base.update(kw)
    return MeasurementOptions(**base)


def random_scan(m: RadioMap, k: int, rng: np.random.Generator) -> list[tuple[int, float]]:
    """``k`` distinct APs with plausible readings (some far from what the map expects)."""
    aps = rng.choice(m.n_aps, size=k, replace=False)
    return [(int(j), float(rng.uniform(-95.0, -30.0))) for j in aps]


def set_scan(model: MeasurementModel, scan: list[tuple[int, float]]) -> None:
    model.set_scan_all([j for j, _ in scan], [dbm for _, dbm in scan])


EPS32 = 2.0**-24  # float32 unit roundoff


def reference_loglik(
    model: MeasurementModel, units: np.ndarray, scan: list[tuple[int, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """The documented log-likelihood in float64 from the model's own field
    (``expected_rss_dbm``, ``sigma_dbm``), up to constants: per scanned AP
    ``-r^2/2 - log sigma`` (Gaussian) or ``-(nu+1)/2 log(1 + r^2/nu) - log sigma``
    (Student); with ``missing="detect"`` plus ``log p`` for each scanned AP and
    ``log(1 - p)`` for each AP not scanned, ``p`` the logistic detection probability of
    the expected RSS; all times the tempering exponent.

    Also returns a worst-case bound of the float32 error of the model's computation: the
    model stores z, mu, 1/sigma and the constant terms in float32 (one rounding each) and
    spends ~5 operations per term and one per addition. Rounding z and mu moves r by
    (|z| + |mu|) / sigma * eps, hence a term by |d kern / d r| times that; every other
    rounding is at most eps of the term's magnitude, and the running sum's (k + A)
    additions at most eps of the sum of magnitudes each."""
    o = model.options
    mu = model.expected_rss_dbm[units]  # (W, A)
    sigma = model.sigma_dbm[units]
    total = np.zeros(units.shape[0])
    size = np.zeros(units.shape[0])
    resid_err = np.zeros(units.shape[0])
    scanned = np.zeros(model.map.n_aps, bool)
    for j, z in scan:
        scanned[j] = True
        r = (z - mu[:, j]) / sigma[:, j]
        if o.likelihood == "gaussian":
            kern, slope = -0.5 * r * r, np.abs(r)
        else:
            kern = -(o.nu + 1.0) / 2.0 * np.log1p(r * r / o.nu)
            slope = (o.nu + 1.0) * np.abs(r) / (o.nu + r * r)
        total += kern - np.log(sigma[:, j])
        size += np.abs(kern) + np.abs(np.log(sigma[:, j]))
        resid_err += slope * (abs(z) + np.abs(mu[:, j])) / sigma[:, j] * EPS32
    if o.missing == "detect":
        p = o.detect_p_min + (1 - 2 * o.detect_p_min) / (
            1 + np.exp(-(mu - o.detect_mid_dbm) / o.detect_width_db)
        )
        det = np.where(scanned[None, :], np.log(p), np.log1p(-p))
        total += det.sum(axis=1)
        size += np.abs(det).sum(axis=1)
    t = model.temper_for(len(scan))
    n_terms = len(scan) + model.map.n_aps
    bound = t * (resid_err + (6 + n_terms) * EPS32 * size)
    return t * total, bound + 1e-6


@pytest.mark.parametrize("model_name", ["nearest", "interpolated"])
@pytest.mark.parametrize("likelihood", ["gaussian", "student"])
@pytest.mark.parametrize("missing", ["ignore", "detect"])
@pytest.mark.parametrize("k", [1, CHUNK_APS, CHUNK_APS + 1, 2 * CHUNK_APS + 5])
def test_per_unit_and_per_particle_paths_agree_with_the_reference(
    model_name: str, likelihood: str, missing: str, k: int
) -> None:
    m = many_ap_map()
    o = options(model=model_name, likelihood=likelihood, missing=missing)
    n_units = MeasurementModel(m, 1, o).n_units
    rng = np.random.default_rng(k)
    scan = random_scan(m, k, rng)
    x0, y0, x1, y1 = m.bounds
    results = {}
    for n in (max(1, n_units // 8), 8 * n_units):  # fewer, then more, particles than units
        model = MeasurementModel(m, n, o)
        xy = np.vstack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)]).astype(np.float32)
        model.units_of(xy)
        set_scan(model, scan)
        out = np.full(n + model.n_probes, np.nan, np.float32)
        got = model.loglik(k, out)
        assert got is out and np.all(np.isfinite(out))
        units = model.units.copy()
        # the other path of the same model: every unit's score, gathered at the units
        gathered = model.unit_loglik(k)[units]
        assert np.array_equal(out, gathered), "the two paths differ"
        want, bound = reference_loglik(model, units, scan)
        assert np.all(np.abs(out - want) <= bound)
        results[model.per_unit] = model
    assert set(results) == {False, True}, "both paths must have run"


def test_units_of_nearest_is_the_nearest_landmark() -> None:
    m = many_ap_map()
    model = MeasurementModel(m, 500, options(model="nearest"))
    rng = np.random.default_rng(1)
    x0, y0, x1, y1 = m.bounds
    xy = np.vstack([rng.uniform(x0, x1, 500), rng.uniform(y0, y1, 500)]).astype(np.float32)
    got = model.units_of(xy).copy()
    p = xy.T.astype(np.float64)
    d = np.hypot(p[:, None, 0] - m.positions[None, :, 0], p[:, None, 1] - m.positions[None, :, 1])
    # equal to brute force except where two landmarks are equally near (float32 ties)
    assert np.allclose(d[np.arange(500), got], d.min(axis=1), rtol=0, atol=1e-5)


# -- the interpolated field at the landmarks ------------------------------------------------


def matern32(d: np.ndarray, length_m: float) -> np.ndarray:
    s = math.sqrt(3.0) * d / length_m
    return (1.0 + s) * np.exp(-s)


def nugget_bound_db(m: RadioMap, o: MeasurementOptions) -> float:
    """Kriging with a unit-variance kernel K and nugget v leaves, at the landmarks, the
    residual v (K + v I)^-1 (y - prior) per AP, whose largest entry is at most
    v / (lambda_min(K) + v) * ||y - prior||_2 (prior: the AP's map-wide mean)."""
    y = np.where(np.isnan(m.rss), o.floor_dbm, m.rss)
    pos = m.positions
    d = np.hypot(pos[:, None, 0] - pos[None, :, 0], pos[:, None, 1] - pos[None, :, 1])
    lam_min = float(np.linalg.eigvalsh(matern32(d, o.gp_length_factor * m.median_spacing_m()))[0])
    v = o.gp_nugget
    spread = float(np.max(np.linalg.norm(y - y.mean(axis=0), axis=0)))
    return v / (max(lam_min, 0.0) + v) * spread


def grid_map(bounds: tuple[float, float, float, float]) -> RadioMap:
    """6 x 6 landmarks 1.2 m apart from the origin, 5 APs, shadowing, some NaN."""
    rng = np.random.default_rng(3)
    axis = np.round(np.arange(6) * 1.2, 9)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel()])
    aps = np.array([(0.5, 0.3), (6.0, 0.8), (5.5, 6.1), (0.2, 5.9), (3.1, 2.4)])
    d_m = np.hypot(pos[:, None, 0] - aps[None, :, 0], pos[:, None, 1] - aps[None, :, 1])
    rss = -40.0 - 28.0 * np.log10(np.maximum(d_m, 1.0)) + rng.normal(0, 4.0, d_m.shape)
    rss[rng.random(rss.shape) < 0.05] = np.nan
    bssids = [f"0b:00:00:00:00:{k:02x}" for k in range(5)]
    return RadioMap(pos, bssids, rss, bounds=bounds)


@pytest.mark.parametrize("nugget", [1e-6, 1e-4, 1e-3])
def test_interpolated_field_reproduces_fingerprints_at_landmark_centred_cells(
    nugget: float,
) -> None:
    # bounds start half a 0.4 m cell before the first landmark: with 3 cells per 1.2 m
    # spacing every landmark sits at its cell's centre, so only the nugget separates the
    # field there from the fingerprint (NaN = floor_dbm)
    m = grid_map((-0.2, -0.2, 6.2, 6.2))
    o = options(gp_nugget=nugget, cells_per_spacing=3.0, min_cell_m=0.1, max_cells=40_000)
    model = MeasurementModel(m, 10, o)
    assert model.raster.cell_m == pytest.approx(0.4)
    cells = model.raster.cell_of(m.positions[:, 0], m.positions[:, 1])
    centres = model.raster.centers()[cells]
    assert np.allclose(centres, m.positions, atol=1e-9)
    y = np.where(np.isnan(m.rss), o.floor_dbm, m.rss)
    err = np.abs(model.expected_rss_dbm[cells] - y)
    bound = nugget_bound_db(m, o)
    assert err.max() <= bound + 1e-9, (err.max(), bound)
    if nugget <= 1e-6:
        assert err.max() < 0.01  # (nearly) exact interpolation: the bound is meaningful
    # and the field is not a trivial copy: between landmarks it differs from both sides
    mid = model.raster.cell_of(np.array([0.6]), np.array([0.0]))
    assert not np.isclose(model.expected_rss_dbm[mid, 0], y[0, 0])


@pytest.mark.parametrize("cells_per_spacing", [4.0, 8.0])
def test_interpolated_field_at_off_centre_cells_within_slope_times_offset(
    cells_per_spacing: float,
) -> None:
    # bounds at the first landmark: every landmark sits on a corner of its cell, the
    # centre half a cell diagonal away. At the centre the field is off the fingerprint by
    # the nugget's share plus its slope times that offset: the tolerance is the nugget
    # bound plus twice the steepest slope from the landmark's cell to its 8 neighbours
    # times the offset (the factor 2 for curvature inside a cell). No NaN here: filling
    # an unheard cell with floor_dbm makes a 30 dB cliff whose slope says nothing.
    g = grid_map((0.0, 0.0, 6.0, 6.0))
    m = RadioMap(g.positions, g.bssids, np.where(np.isnan(g.rss), -85.0, g.rss), bounds=g.bounds)
    errs = {}
    for cps in (cells_per_spacing, 2 * cells_per_spacing):
        o = options(gp_nugget=1e-4, cells_per_spacing=cps, min_cell_m=0.01, max_cells=40_000)
        model = MeasurementModel(m, 10, o)
        r = model.raster
        assert r.cell_m == pytest.approx(1.2 / cps)
        field = np.pad(model.expected_rss_dbm.reshape(r.ny, r.nx, -1), ((1, 1), (1, 1), (0, 0)),
                       mode="edge")  # fmt: skip
        cells = r.cell_of(m.positions[:, 0], m.positions[:, 1])
        iy, ix = np.divmod(cells, r.nx)
        slope = np.zeros(cells.shape[0])  # dB per m, per landmark
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx or dy:
                    step = np.abs(field[iy + 1 + dy, ix + 1 + dx] - field[iy + 1, ix + 1])
                    slope = np.maximum(slope, step.max(axis=1) / (r.cell_m * math.hypot(dx, dy)))
        offset = np.hypot(*(r.centers()[cells] - m.positions).T)
        assert np.allclose(offset, r.cell_m / 2 * math.sqrt(2))
        err = np.abs(model.expected_rss_dbm[cells] - m.rss).max(axis=1)
        assert np.all(err <= nugget_bound_db(m, o) + 2.0 * slope * offset)
        errs[cps] = float(err.max())
    # and the error is the offset's: halving the cell (nearly) halves it
    assert errs[2 * cells_per_spacing] < 0.6 * errs[cells_per_spacing]


# -- tempering ------------------------------------------------------------------------------


@pytest.mark.parametrize("model_name", ["nearest", "interpolated"])
@pytest.mark.parametrize("k0", [2, 3, 5])
def test_auto_tempering_scores_4_k0_aps_with_exponent_one_quarter(model_name: str, k0: int) -> None:
    m = many_ap_map()
    rng = np.random.default_rng(k0)
    auto = MeasurementModel(m, 300, options(model=model_name, temper="auto", k_eff=float(k0)))
    plain = MeasurementModel(m, 300, options(model=model_name, temper=1.0, k_eff=float(k0)))
    x0, y0, x1, y1 = m.bounds
    xy = np.vstack([rng.uniform(x0, x1, 300), rng.uniform(y0, y1, 300)]).astype(np.float32)
    for k, exponent in ((4 * k0, 0.25), (2 * k0, 0.5), (k0, 1.0), (1, 1.0)):
        assert auto.temper_for(k) == exponent
        scan = random_scan(m, k, rng)
        outs = []
        for model in (auto, plain):
            model.units_of(xy)
            set_scan(model, scan)
            outs.append(model.loglik(k, np.empty(300 + model.n_probes, np.float32)).copy())
        # scaling by a power of two is exact in binary floating point
        assert np.array_equal(outs[0], outs[1] * np.float32(exponent))


# -- APs the scan lacks ---------------------------------------------------------------------


def test_expected_but_missing_ap_counts_against_a_place_only_with_detect() -> None:
    # Two places with the same two APs at the same levels; a third AP is strong (-40 dBm)
    # at A and never heard at B. A scan of the first two only.
    a, b = 0, 1
    m = RadioMap(
        [[0.0, 0.0], [8.0, 0.0]],
        ["0c:00:00:00:00:01", "0c:00:00:00:00:02", "0c:00:00:00:00:03"],
        [[-60.0, -70.0, -40.0], [-60.0, -70.0, np.nan]],
    )
    scan = [(0, -61.0), (1, -69.0)]
    ll = {}
    for missing in ("ignore", "detect"):
        o = options(model="nearest", missing=missing, use_map_std=False, temper=1.0)
        model = MeasurementModel(m, 2, o)
        model.units_of(np.array([[0.0, 8.0], [0.0, 0.0]], np.float32))
        assert model.particle_units.tolist() == [a, b]
        set_scan(model, scan)
        ll[missing] = model.loglik(2, np.empty(2 + model.n_probes, np.float32))[:2].copy()
    # ignore: only the scanned APs count, and they fit both places alike
    assert ll["ignore"][a] == ll["ignore"][b]
    # detect: the absence costs log(1 - p) with p the detection probability of the
    # expected RSS: at A -40 dBm (p ~ 1 - p_min = 0.97, log(1 - p) ~ -3.5), at B the floor
    # -100 dBm (p ~ 0.05, ~ -0.05). The scanned APs' terms are the same at both places.
    o = options()

    def p_detect(mu_dbm: float) -> float:
        p_min = o.detect_p_min
        return p_min + (1 - 2 * p_min) / (
            1 + math.exp(-(mu_dbm - o.detect_mid_dbm) / o.detect_width_db)
        )

    gap = float(ll["detect"][a] - ll["detect"][b])
    assert gap < -3.0
    # float32 terms of magnitude ~10: 1e-4 is ~100 ulps
    assert gap == pytest.approx(
        math.log1p(-p_detect(-40.0)) - math.log1p(-p_detect(o.floor_dbm)), abs=1e-4
    )


# -- detection rates from the survey's counts (map format version 2) ----------------------


def rate_map(n_scans: list[int] | None) -> RadioMap:
    """Two places 8 m apart whose detected-only means are identical (-60, -80 dBm); the
    weak AP was heard in 19 of 20 scans at A and in 1 of 20 at B (``n_scans`` None: the
    same map without scan counts, version 1)."""
    return RadioMap(
        [[0.0, 0.0], [8.0, 0.0]],
        ["0d:00:00:00:00:01", "0d:00:00:00:00:02"],
        [[-60.0, -80.0], [-60.0, -80.0]],
        std=[[3.0, 3.0], [3.0, 3.0]],
        count=[[20, 19], [20, 1]],
        n_scans=n_scans,
    )


def place_logliks(m: RadioMap, model_name: str, scan: list[tuple[int, float]]) -> np.ndarray:
    """Log-likelihood of ``scan`` at the two landmarks (their units)."""
    o = options(model=model_name, temper=1.0)
    model = MeasurementModel(m, 2, o)
    model.units_of(np.array([[0.0, 8.0], [0.0, 0.0]], np.float32))
    set_scan(model, scan)
    return model.loglik(len(scan), np.empty(2 + model.n_probes, np.float32))[:2].astype(float)


@pytest.mark.parametrize("model_name", ["nearest", "interpolated"])
def test_detection_rates_separate_places_with_identical_detected_means(model_name: str) -> None:
    both = [(0, -60.0), (1, -80.0)]  # the weak AP heard
    strong_only = [(0, -60.0)]  # the weak AP missed
    v2 = rate_map([20, 20])
    heard = place_logliks(v2, model_name, both)
    missed = place_logliks(v2, model_name, strong_only)
    # heard where it is nearly always heard (A) beats heard where it was rarely heard (B)
    # by about log(19.x / 1.x) ~ 2.6 nats at the landmarks; missed: the other way round by
    # about log(19 / 1); kriging two landmarks one correlation length apart smooths the
    # rates towards each other (measured: 1.8 nats for the miss), hence 1.5
    assert heard[0] - heard[1] > 1.5
    assert missed[1] - missed[0] > 1.5
    # the version-1 map (no scan counts) cannot tell them apart (interpolated: the raster
    # cells holding the landmarks are not placed alike around them; measured 0.008 nats)
    v1 = rate_map(None)
    for scan in (both, strong_only):
        ll = place_logliks(v1, model_name, scan)
        assert ll[0] == pytest.approx(ll[1], abs=1e-5 if model_name == "nearest" else 0.05)


def test_detection_rate_prior_keeps_single_scans_from_certainty() -> None:
    m = RadioMap(
        [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]],
        ["0d:00:00:00:00:01", "0d:00:00:00:00:02"],
        [[-70.0, np.nan], [-70.0, -75.0], [-70.0, -75.0]],
        count=[[1, 0], [1, 1], [40, 40]],
        n_scans=[1, 1, 40],
    )
    rate = landmark_detection_rate(m, prior_scans=2.0)
    assert rate is not None
    # 0 of 1 and 1 of 1 are not certainties (the AP is common here, so 0 of 1 stays likely)
    assert 0.0 < rate[0, 1] < rate[1, 1] < 1.0
    # 40 of 40: the landmark speaks for itself
    assert rate[2, 1] > 0.95
    # the prior is centred on the AP's map-wide rate ((41 + 0.5) / (42 + 1) for AP 2)
    p_ap = 41.5 / 43.0
    assert rate[0, 1] == pytest.approx(2.0 * p_ap / 3.0)
    assert (
        landmark_detection_rate(RadioMap([[0.0, 0.0]], ["0d:00:00:00:00:01"], [[-70.0]]), 2.0)
        is None
    )


def test_far_from_every_landmark_sigma_adds_the_gp_sigma_in_quadrature() -> None:
    # Two landmarks 1 m apart at the left end of a 30 m strip, one AP, no map std (so the
    # AP's sigma is sigma_dbm = 4 dB). Matérn-1/2 with length 1 x spacing = 1 m: 28 m away
    # the kriging weights are ~exp(-28), the correlation-scale variance 1 - ~1e-24 = 1,
    # so sigma = sqrt(4^2 + 6^2 * 1) = sqrt(52) = 7.2111 dB (6 instead of 6^2: 4.69 dB).
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])
    m = RadioMap(pos, ["0c:00:00:00:00:01"], np.array([[-50.0], [-52.0]]),
                 bounds=(-0.5, -0.5, 30.0, 0.5))  # fmt: skip
    o = options(use_map_std=False, gp_kernel="matern12", gp_length_factor=1.0,
                gp_sigma_db=6.0, sigma_dbm=4.0, missing="ignore")  # fmt: skip
    model = MeasurementModel(m, 10, o)
    (far,) = model.raster.cell_of(np.array([29.5]), np.array([0.0]))
    assert model.sigma_dbm[far, 0] == pytest.approx(math.sqrt(4.0**2 + 6.0**2), rel=1e-6)
    # and at a landmark the map's own value is nearly certain: sigma close to the AP's 4 dB
    (near,) = model.raster.cell_of(np.array([0.0]), np.array([0.0]))
    assert 4.0 <= model.sigma_dbm[near, 0] < 5.0
