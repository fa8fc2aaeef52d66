"""Particle filter: construction, invariants, the no-information and underflow policies,
reproducibility, fixed memory, convergence, tracking, recovery and the point estimate.

The filter's default option *values* are still being tuned, so no test here depends on
one: where a behaviour needs a particular setting the test passes it explicitly, and the
preset-level tests (convergence, tracking) keep wide, explained margins.
"""

from __future__ import annotations

import functools
import gc
import itertools
import math
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from haskond.filter import ParticleFilter
from haskond.pose import Pose
from haskond.radiomap import RadioMap

# -- a synthetic world, built inline (the Table 1 stand-in's shape, see docs/benchmarks.md) --

AREA_M = (0.0, 0.0, 10.0, 10.0)
SPACING_M = 1.2  # landmark grid step
AP_XY_M = np.array([(0.6, 0.9), (9.3, 0.5), (9.6, 9.1), (0.4, 9.4), (5.7, 4.4)])
BSSIDS = [f"02:00:00:00:00:{k + 1:02x}" for k in range(len(AP_XY_M))]
SCAN_NOISE_DB = 3.0  # fresh per-scan noise, also the map's std
PAPER_ROBOT_XY_M = (2.4, 3.6)  # a landmark of the grid


def path_loss_dbm(xy: np.ndarray, aps: np.ndarray) -> np.ndarray:
    """Log-distance path loss: -40 dBm at 1 m, exponent 2.8, near field clamped at 1 m."""
    d_m = np.hypot(xy[:, None, 0] - aps[None, :, 0], xy[:, None, 1] - aps[None, :, 1])
    return -40.0 - 28.0 * np.log10(np.maximum(d_m, 1.0))


@functools.cache
def world_map(seed: int = 0, holes: bool = False) -> RadioMap:
    """9 x 9 landmarks 1.2 m apart over the 10 x 10 m area, 5 APs, N(0, 4 dB) shadowing
    fixed by ``seed`` (without holes: the same map as ``bench.synthetic.make_paper_map``).
    ``holes``: some APs unheard (NaN) at a few landmarks."""
    axis = np.round(np.arange(9) * SPACING_M, 9)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel()])
    rng = np.random.default_rng(seed)
    rss = path_loss_dbm(pos, AP_XY_M) + rng.normal(0.0, 4.0, (pos.shape[0], len(BSSIDS)))
    if holes:
        rss[rng.random(rss.shape) < 0.1] = np.nan
    std = np.full(rss.shape, SCAN_NOISE_DB)
    return RadioMap(pos, BSSIDS, rss, std=std, bounds=AREA_M)


def nearest_landmark(radio_map: RadioMap, xy: tuple[float, float]) -> int:
    d2 = np.sum((radio_map.positions - np.asarray(xy)) ** 2, axis=1)
    return int(np.argmin(d2))


def scan_at(
    radio_map: RadioMap, xy: tuple[float, float], rng: np.random.Generator
) -> dict[str, float]:
    """The nearest landmark's fingerprint plus fresh N(0, 3 dB) noise, heard APs only."""
    row = radio_map.rss[nearest_landmark(radio_map, xy)]
    noisy = row + rng.normal(0.0, SCAN_NOISE_DB, row.shape)
    return {b: float(v) for b, v in zip(radio_map.bssids, noisy, strict=True) if np.isfinite(v)}


def snapshot(pf: ParticleFilter) -> tuple[np.ndarray, np.ndarray]:
    return pf.particles.copy(), pf.weights.copy()


def in_bounds(pf: ParticleFilter) -> bool:
    x0, y0, x1, y1 = pf.map.bounds
    p = pf.particles
    return bool(
        np.all(p[:, 0] >= x0) and np.all(p[:, 0] <= x1)
        and np.all(p[:, 1] >= y0) and np.all(p[:, 1] <= y1)
    )  # fmt: skip


# -- construction ---------------------------------------------------------------------------


def test_paper_preset_is_the_papers_algorithm() -> None:
    pf = ParticleFilter(world_map(), 300, seed=0, paper=True)
    fo, mo = pf.options, pf.measurement_options
    # the paper's choices (not tunable defaults): Yucel, Elibol, Yayan 2020, section 3
    assert (fo.resampling, fo.resample_threshold) == ("multinomial", 0.5)
    assert fo.jitter_m == 0.05 and fo.recovery == "off" and fo.estimate == "mean"
    assert fo.ess_floor == 0.0
    assert (mo.model, mo.likelihood, mo.missing, mo.temper) == (
        "nearest",
        "gaussian",
        "ignore",
        1.0,
    )
    assert mo.use_map_std is False


@pytest.mark.parametrize("paper", [False, True])
def test_construction_starts_uniform_inside_the_bounds(paper: bool) -> None:
    m = world_map()
    pf = ParticleFilter(m, 4000, seed=1, paper=paper)
    assert pf.n == 4000 and pf.particles.shape == (4000, 3)
    assert in_bounds(pf)
    assert np.all(pf.weights == np.float32(1 / 4000))
    assert pf.ess == pytest.approx(4000, rel=1e-5)
    # uniform over the area and the headings: each quarter of the area holds 1000 +- 31
    # expected; 4000 draws put fewer than 800 in a quarter with probability < 1e-10
    x, y, th = pf.particles.T
    for qx in (x < 5, x >= 5):
        for qy in (y < 5, y >= 5):
            assert np.sum(qx & qy) > 800
    assert np.all(np.abs(th) <= math.pi) and np.sum(th > 0) > 1800
    with pytest.raises(ValueError):
        pf.particles[0, 0] = 1.0  # read-only views
    with pytest.raises(ValueError):
        pf.weights[0] = 1.0


def test_unknown_option_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="sigma"):
        ParticleFilter(world_map(), 10, seed=0, sigma=3.0)
    with pytest.raises(TypeError, match="bogus"):
        ParticleFilter(world_map(), 10, seed=0, paper=True, bogus=1)


@pytest.mark.parametrize("n", [0, -1])
def test_n_particles_below_one_is_a_value_error(n: int) -> None:
    with pytest.raises(ValueError, match="n_particles"):
        ParticleFilter(world_map(), n, seed=0)


# -- invariants over random step sequences ----------------------------------------------------

_known = st.sampled_from(BSSIDS)
_bssid = st.one_of(
    _known,
    _known.map(str.upper),
    _known.map(lambda b: f" {b.upper()} "),
    st.sampled_from(["de:ad:be:ef:00:01", "not a bssid", ""]),  # unknown to the map
)
_dbm = st.one_of(
    st.floats(-120.0, 0.0),
    # implausible and absurd readings too
    st.sampled_from([math.nan, math.inf, -math.inf, -150.0, 20.0, 1e6, -1e30, 1e30]),
)
_scan = st.dictionaries(_bssid, _dbm, max_size=8)  # includes the empty scan
_step_m = st.one_of(st.just(0.0), st.floats(-2.0, 2.0), st.sampled_from([-30.0, 30.0]))
_turn = st.one_of(st.just(0.0), st.floats(-math.pi, math.pi), st.sampled_from([-7.0, 7.0]))
_op = st.one_of(
    st.tuples(st.just("predict"), _step_m, _step_m, _turn),
    st.tuples(st.just("update"), _scan),
    st.tuples(st.just("update"), _scan),
    st.tuples(st.just("reset_uniform")),
    st.tuples(st.just("reset_gaussian"), st.floats(-5.0, 15.0), st.floats(-5.0, 15.0), _turn),
)


def check_invariants(pf: ParticleFilter) -> None:
    n = pf.n
    w = pf.weights
    p = pf.particles
    assert np.all(np.isfinite(p)), "non-finite particle"
    assert in_bounds(pf), "a particle left the map"
    assert np.all(w >= 0) and np.all(np.isfinite(w))
    # Each weight is a float32 product scaled by float32(1 / total), two roundings of at
    # most 2^-24 relative each, and total is a float32 pairwise sum (error <= log2(N) *
    # 2^-24 relative); for N <= 200: |sum - 1| <= (2 + 8) * 2^-24 ~ 6e-7.
    assert abs(float(np.sum(w, dtype=np.float64)) - 1.0) <= 1e-6
    ess = pf.ess
    assert 1.0 <= ess <= n
    # the property agrees with its definition (float64 here, float32 in the filter)
    ess_ref = 1.0 / float(np.sum(np.square(w, dtype=np.float64)))
    assert min(n, max(1.0, ess_ref)) == pytest.approx(ess, rel=1e-4)
    pose = pf.estimate()
    x0, y0, x1, y1 = pf.map.bounds
    assert x0 <= pose.x <= x1 and y0 <= pose.y <= y1, (pose.x, pose.y)
    assert -math.pi <= pose.theta <= math.pi
    cov = np.asarray(pose.cov)
    assert cov.shape == (3, 3) and np.all(np.isfinite(cov))
    diag = np.diag(cov)
    assert np.all(diag >= 0)
    # cov[i, j] and cov[j, i] are float32 sums of N products rounded in different orders
    # (w * a * b vs w * b * a); by Cauchy-Schwarz each is bounded by max(diag), so they
    # differ by at most ~2 * N * 2^-24 * max(diag) (a worst-case bound).
    assert np.all(np.abs(cov - cov.T) <= 2 * n * 2.0**-24 * float(diag.max()) + 1e-30)
    assert pose.n_particles == n and 1.0 <= pose.ess <= n


@settings(max_examples=60)
@given(
    paper=st.booleans(),
    model=st.sampled_from(["nearest", "interpolated"]),
    resampling=st.sampled_from(["systematic", "multinomial"]),
    extra=st.fixed_dictionaries(
        {},
        optional={
            "resample_threshold": st.sampled_from([0.0, 0.5, 2.0]),
            "recovery": st.sampled_from(["sensor", "off"]),
            "estimate": st.sampled_from(["cluster", "mean"]),
            "ess_floor": st.sampled_from([0.0, 0.5]),
        },
    ),
    n=st.one_of(st.integers(1, 4), st.integers(5, 200)),
    holes=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
    ops=st.lists(_op, max_size=10),
)
def test_invariants_hold_after_every_step(
    paper: bool,
    model: str,
    resampling: str,
    extra: dict[str, Any],
    n: int,
    holes: bool,
    seed: int,
    ops: list[tuple[Any, ...]],
) -> None:
    pf = ParticleFilter(
        world_map(0, holes), n, seed=seed, paper=paper, model=model, resampling=resampling, **extra
    )
    check_invariants(pf)
    for op in ops:
        if op[0] == "predict":
            pf.predict(*op[1:])
        elif op[0] == "update":
            pf.update(op[1])
        elif op[0] == "reset_uniform":
            pf.reset_uniform()
        else:
            pf.reset_gaussian(op[1], op[2], op[3], np.diag([0.5, 0.5, 0.1]))
        check_invariants(pf)


@pytest.mark.parametrize("estimate", ["cluster", "mean"])
def test_estimate_at_the_edge_stays_inside(estimate: str) -> None:
    # a float32 weighted mean of particles all clamped to the edge rounds past it by a few
    # ulps unless the estimate is clamped too (found by the invariants test)
    pf = ParticleFilter(world_map(), 81, seed=0, model="nearest", estimate=estimate)
    pf.reset_gaussian(0.0, 12.0, 0.0, np.diag([0.5, 0.5, 0.1]))  # y clamped to the edge
    assert in_bounds(pf)
    pose = pf.estimate()
    assert pose.y <= pf.map.bounds[3], pose.y


# -- update policies --------------------------------------------------------------------------


def _moved_and_weighted(paper: bool, seed: int = 3) -> ParticleFilter:
    """A filter with non-uniform weights and moved particles (resampling disabled)."""
    m = world_map()
    pf = ParticleFilter(m, 300, seed=seed, paper=paper, resample_threshold=0.0, recovery="off")
    rng = np.random.default_rng(seed)
    for _ in range(3):
        pf.predict(0.2, 0.0, 0.1)
        assert pf.update(scan_at(m, (5.0, 5.0), rng))
    assert np.ptp(pf.weights) > 0  # the scans did weight the particles
    return pf


@pytest.mark.parametrize("paper", [False, True])
@pytest.mark.parametrize(
    "scan",
    [
        {},
        {"de:ad:be:ef:00:01": -50.0, "de:ad:be:ef:00:02": -60.0},
        {BSSIDS[0]: math.nan, BSSIDS[1]: math.inf},  # known APs, no usable value
        {BSSIDS[0]: math.nan, "de:ad:be:ef:00:01": -50.0},
    ],
    ids=["empty", "unknown", "non-finite", "mixed"],
)
def test_scan_with_nothing_in_common_changes_nothing(paper: bool, scan: dict[str, float]) -> None:
    pf = _moved_and_weighted(paper)
    before = snapshot(pf)
    stats_before = pf.stats.updates, pf.stats.resamples, pf.stats.no_common_ap
    pose_before = pf.estimate()
    assert pf.update(scan) is False
    after = snapshot(pf)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert pf.stats.no_common_ap == stats_before[2] + 1
    assert (pf.stats.updates, pf.stats.resamples) == stats_before[:2]
    assert pf.estimate() == pose_before


def test_unknown_bssids_are_counted_and_ignored() -> None:
    m = world_map()
    rng = np.random.default_rng(5)
    scan = scan_at(m, (3.0, 3.0), rng)
    a = ParticleFilter(m, 200, seed=9)
    b = ParticleFilter(m, 200, seed=9)
    assert a.update(scan)
    assert b.update({**scan, "de:ad:be:ef:00:01": -40.0, "12:34:56:78:9a:bc": -70.0})
    assert a.stats.unknown_bssids == 0 and b.stats.unknown_bssids == 2
    assert np.array_equal(a.weights, b.weights) and np.array_equal(a.particles, b.particles)
    assert b.update({"de:ad:be:ef:00:01": -40.0}) is False
    assert b.stats.unknown_bssids == 3


@pytest.mark.parametrize("spell", [str.upper, lambda s: f"  {s.upper()}\t"])
def test_bssids_match_case_insensitively(spell: Callable[[str], str]) -> None:
    m = world_map()
    rng = np.random.default_rng(6)
    scans = [scan_at(m, (6.0, 2.0), rng) for _ in range(3)]
    a = ParticleFilter(m, 200, seed=4)
    b = ParticleFilter(m, 200, seed=4)
    for s in scans:
        a.predict(0.1, 0.0, 0.0)
        b.predict(0.1, 0.0, 0.0)
        assert a.update(s)
        assert b.update({spell(k): v for k, v in s.items()})
    assert b.stats.unknown_bssids == 0
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.weights, b.weights)


@pytest.mark.parametrize("paper", [False, True])
def test_absurd_reading_is_ignored_quietly(paper: bool) -> None:
    m = world_map()
    a = ParticleFilter(m, 200, seed=1, paper=paper, recovery="off", resample_threshold=0.0)
    b = ParticleFilter(m, 200, seed=1, paper=paper, recovery="off", resample_threshold=0.0)
    assert a.update({BSSIDS[1]: -50.0})
    # 1e30 dBm once overflowed float32 (a RuntimeWarning) and reset the weights, losing
    # the sane AP's information too
    assert b.update({BSSIDS[0]: 1e30, BSSIDS[1]: -50.0})
    assert b.stats.weight_resets == 0 and b.stats.invalid_rss == 1
    # the garbage reading is dropped like NaN: the scan counts as its sane AP alone
    assert np.array_equal(a.weights, b.weights)


# float32 exp(x) is exactly 0 for x below about -103.97 (smallest subnormal 2^-149)
F32_EXP_UNDERFLOW = math.log(2.0**-149)


def test_weights_that_all_underflow_reset_to_uniform() -> None:
    m = world_map()
    opts: dict[str, Any] = dict(
        model="nearest",
        likelihood="gaussian",
        sigma_dbm=0.5,
        sigma_min_dbm=0.5,
        sigma_max_dbm=20.0,
        use_map_std=False,
        temper=1.0,
        missing="ignore",
        recovery="off",
        resample_threshold=0.0,
        ess_floor=0.0,
    )
    pf = ParticleFilter(m, 500, seed=2, **opts)
    a, b = nearest_landmark(m, (0.0, 0.0)), nearest_landmark(m, (9.6, 9.6))
    scan_a = dict(zip(m.bssids, m.rss[a].tolist(), strict=True))  # exact fingerprints
    scan_b = dict(zip(m.bssids, m.rss[b].tolist(), strict=True))
    assert pf.update(scan_a)
    assert pf.stats.weight_resets == 0
    w = pf.weights.astype(np.float64)
    assert not np.allclose(w, w[0])  # the first scan did weight the particles
    # Show that the second scan underflows every weight: in float64, with the paper's
    # Gaussian at sigma 0.5 dB, log w + (ll_b - max ll_b) is far below float32's limit for
    # every particle that still has weight.
    near = m.nearest_landmark(pf.particles[:, :2].astype(np.float64))
    resid = (np.array([scan_b[k] for k in m.bssids]) - m.rss[near]) / 0.5
    ll_b = -0.5 * np.sum(resid**2, axis=1)
    with np.errstate(divide="ignore"):
        logw = np.log(w)
    alive = w > 0
    assert np.all(logw[alive] + ll_b[alive] - ll_b.max() < 10 * F32_EXP_UNDERFLOW)
    assert pf.update(scan_b)
    assert pf.stats.weight_resets == 1
    assert np.all(pf.weights == np.float32(1 / 500))  # uniform, not NaN
    check_invariants(pf)


# -- reproducibility --------------------------------------------------------------------------


def _run(seed: int, paper: bool, steps: int = 40) -> tuple[np.ndarray, np.ndarray, list[Pose]]:
    m = world_map()
    pf = ParticleFilter(m, 300, seed=seed, paper=paper)
    rng = np.random.default_rng(77)  # the inputs: the same for every filter seed
    poses = []
    for i in range(steps):
        pf.predict(0.1, 0.01, 0.05 if i % 7 else -0.4)
        # every 9th scan from elsewhere, so resampling and recovery are exercised
        where = (2.0 + 0.1 * i, 5.0) if i % 9 else (8.5, 1.0)
        pf.update(scan_at(m, where, rng))
        poses.append(pf.estimate())
    return pf.particles.copy(), pf.weights.copy(), poses


@pytest.mark.parametrize("paper", [False, True])
def test_same_seed_same_results_bit_for_bit(paper: bool) -> None:
    p1, w1, poses1 = _run(11, paper)
    p2, w2, poses2 = _run(11, paper)
    assert np.array_equal(p1, p2) and np.array_equal(w1, w2)
    assert poses1 == poses2  # Pose equality is exact, cov included
    p3, _, _ = _run(12, paper)
    assert not np.array_equal(p1, p3)


# -- fixed memory -----------------------------------------------------------------------------


def _stepper(pf: ParticleFilter, scan_every: int = 10) -> Callable[[int], Pose]:
    """One full step: predict, update (a foreign scan every ``scan_every``-th, so that
    sensor resetting and the cluster search run), estimate."""
    m = pf.map
    rng = np.random.default_rng(1)
    home = [scan_at(m, (3.0, 4.0), rng) for _ in range(16)]
    away = [scan_at(m, tuple(m.positions[i]), rng) for i in range(m.n_landmarks)]

    def step(i: int) -> Pose:
        pf.predict(0.05, 0.0, 0.02 if i % 2 else -0.02)
        pf.update(away[(7 * i) % len(away)] if i % scan_every == 0 else home[i % len(home)])
        return pf.estimate()

    return step


FIXED_MEMORY_CONFIGS = {
    # the default path: interpolated model, systematic, noise table, recovery, clusters
    "default": dict(paper=False, resample_threshold=2.0, recovery="sensor", estimate="cluster"),
    # the paper's path: nearest landmark, multinomial, fresh noise, jitter, mean
    "paper": dict(paper=True, resample_threshold=2.0),
}

# Python's small-object free lists and numpy's caches churn as objects are replaced and
# level off: what one-time caches take, and when, depends on what ran before in the same
# process (a rare branch's first call, e.g. the cluster search's np.add.at, fills numpy's
# caches whenever it first happens: seen as a one-off 2-5 kB in one window of a full suite
# run). A leak grows in every window. So the run is cut into four windows after the
# warm-up: their median growth must be flat and their total bounded. A leak of one 16-byte
# object per step shows 8 kB in each 500-step window (paper path) and 40 kB in each
# 2,500-step window (default path); flat windows measure -16 ... 400 bytes.
WINDOWS = 4
WINDOW_MEDIAN_BOUND_B = 1024
TOTAL_GROWTH_BOUND_B = 16 * 1024


@pytest.mark.slow
@pytest.mark.parametrize(
    ("config", "steps"),
    # tracemalloc makes a step ~4x slower; the paper's path shares most of the code, so
    # 2,000 of its steps suffice (a 16-byte-per-step leak would still show 32 kB)
    [("default", 10_000), ("paper", 2_000)],
)
def test_steps_do_not_grow_memory(config: str, steps: int) -> None:
    pf = ParticleFilter(world_map(), 200, seed=3, **FIXED_MEMORY_CONFIGS[config])
    step = _stepper(pf)
    gc.collect()
    tracemalloc.start()
    try:
        for i in range(50):  # warm-up: first-call caches of numpy and the filter
            pose = step(i)
        gc.collect()
        marks = [tracemalloc.get_traced_memory()[0]]
        per = steps // WINDOWS
        i = 50
        for _ in range(WINDOWS):
            for _ in range(per):
                pose = step(i)
                i += 1
            gc.collect()
            marks.append(tracemalloc.get_traced_memory()[0])
        del pose
    finally:
        tracemalloc.stop()
    assert pf.stats.resamples == pf.stats.updates == 50 + per * WINDOWS  # every step
    if config == "default":
        assert pf.stats.injected > 0  # the recovery path ran too
    growth = sorted(b - a for a, b in itertools.pairwise(marks))
    assert (growth[1] + growth[2]) / 2 < WINDOW_MEDIAN_BOUND_B, growth
    assert marks[-1] - marks[0] < TOTAL_GROWTH_BOUND_B, growth


# numpy casts through fixed buffers of at most 8192 elements (its ufunc ``bufsize``), a
# few tens of kB whatever N (measured: 34 kB at N = 20,000 and at N = 100,000 alike, 24 kB
# at N = 200); one N-sized temporary at N = 100,000 is 100 kB even as a bool mask and
# 400 kB as float32.
STEP_PEAK_BOUND_B = 64 * 1024


@pytest.mark.parametrize("config", sorted(FIXED_MEMORY_CONFIGS))
@pytest.mark.parametrize("n", [200, 100_000])
def test_step_peak_does_not_scale_with_n(config: str, n: int) -> None:
    pf = ParticleFilter(world_map(), n, seed=3, **FIXED_MEMORY_CONFIGS[config])
    step = _stepper(pf, scan_every=3)
    for i in range(10):  # warm-up outside the trace
        step(i)
    gc.collect()
    worst = 0
    tracemalloc.start()
    try:
        for i in range(10, 50):
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            step(i)
            worst = max(worst, tracemalloc.get_traced_memory()[1] - before)
    finally:
        tracemalloc.stop()
    if config == "default":
        assert pf.stats.injected > 0
    assert worst < STEP_PEAK_BOUND_B, f"peak {worst} B above the pre-step level at N={n}"


# -- convergence and tracking -----------------------------------------------------------------


@pytest.mark.parametrize("paper", [False, True])
def test_stationary_robot_converges(paper: bool) -> None:
    # The Table 1 setting on the Table 1 stand-in map (seed 0): robot on the landmark
    # (2.4, 3.6), 20 scans of its fingerprint plus fresh 3 dB noise, N = 1000, 10 runs.
    # The nearest other fingerprint is 7.3 dB away over 5 APs (docs/benchmarks.md): an
    # ideal Gaussian log-likelihood ratio of ~3 nats per scan, so 20 scans identify the
    # landmark. 0.5 m is less than half the landmark spacing (measured over 30 seeds:
    # worst 0.2 m for either preset).
    m = world_map(0)
    errors = []
    for seed in range(10):
        pf = ParticleFilter(m, 1000, seed=seed, paper=paper)
        rng = np.random.default_rng(100 + seed)
        for _ in range(20):
            pf.predict(0.0, 0.0, 0.0)
            assert pf.update(scan_at(m, PAPER_ROBOT_XY_M, rng))
        pose = pf.estimate()
        errors.append(pose.error_m(*PAPER_ROBOT_XY_M))
        assert pose.converged
    assert max(errors) < 0.5, np.round(errors, 3)


def square_drive(step_m: float = 0.1, side_m: float = 6.0) -> list[tuple[float, float, float]]:
    """Odometry increments (dx, dy, dtheta) of a counter-clockwise square: forward in steps,
    turning 90 degrees on the spot at the corners."""
    incs: list[tuple[float, float, float]] = []
    for _ in range(4):
        incs += [(step_m, 0.0, 0.0)] * round(side_m / step_m)
        incs.append((0.0, 0.0, math.pi / 2))
    return incs


# A scan is the *nearest landmark's* fingerprint, so it cannot place the robot better than
# its 1.2 m Voronoi cell: the mean distance from a uniform point of a 1.2 m square to its
# centre is 0.383 * 1.2 = 0.46 m. Odometry can beat that, the scans alone cannot. 0.75 m
# leaves room for lag at the corners; a lost track costs metres (measured over 8 seeds on
# 3 maps: mean 0.13..0.51 m, worst single error 0.95 m).
TRACK_MEAN_BOUND_M = 0.75
TRACK_MAX_BOUND_M = 2.0


@pytest.mark.parametrize("paper", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_moving_robot_is_tracked(paper: bool, seed: int) -> None:
    m = world_map(seed)
    pf = ParticleFilter(m, 1000, seed=seed, paper=paper)
    x, y, th = 2.0, 2.0, 0.0
    pf.reset_gaussian(x, y, th, np.diag([0.1, 0.1, 0.01]))  # tracking from a known start
    rng = np.random.default_rng(1000 + seed)
    errors = []
    for dx, dy, dth in square_drive():
        x += dx * math.cos(th) - dy * math.sin(th)
        y += dx * math.sin(th) + dy * math.cos(th)
        th += dth
        # odometry with 5% scale noise on distance and turn
        pf.predict(dx * (1 + 0.05 * rng.standard_normal()), 0.0, dth * (1 + 0.05 * rng.normal()))
        assert pf.update(scan_at(m, (x, y), rng))
        errors.append(pf.estimate().error_m(x, y))
    assert float(np.mean(errors)) < TRACK_MEAN_BOUND_M
    assert max(errors) < TRACK_MAX_BOUND_M


# -- recovery from a wrong convergence ---------------------------------------------------------


def _kidnapped(recovery: str, map_seed: int, seed: int) -> tuple[int | None, ParticleFilter]:
    """Converged at (7.2, 7.2), 6 m from the truth (2.4, 3.6); 30 scans from the truth.
    Returns the number of updates until the estimate is within 1 m (None: never)."""
    m = world_map(map_seed)
    pf = ParticleFilter(m, 1000, seed=seed, recovery=recovery)
    pf.reset_gaussian(7.2, 7.2, 0.0, np.diag([0.05, 0.05, 0.01]))
    rng = np.random.default_rng(500 + seed)
    first = None
    for i in range(30):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at(m, PAPER_ROBOT_XY_M, rng))
        if first is None and pf.estimate().error_m(*PAPER_ROBOT_XY_M) < 1.0:
            first = i + 1
    return first, pf


@pytest.mark.parametrize(("map_seed", "seed"), [(0, 0), (0, 1), (1, 2), (2, 3)])
def test_sensor_resetting_recovers_from_a_wrong_convergence(map_seed: int, seed: int) -> None:
    # 6 m off, every scan from the truth favours the true landmark over the belief by many
    # nats (their fingerprints differ by 17-29 dB (norm over 5 APs) on maps 0-2, some 15-46
    # nats at the 3 dB scan noise before tempering and robust tails), so the 3..10 nat recovery
    # gap is crossed on the first or second scan and a quarter of the set lands at the
    # truth; the estimate follows a scan or two later. Measured 2..4 updates on 24 runs
    # (seeds 0-7 on maps 0-2); a recovery that waits for evidence to pile up (the gap
    # thresholds x 3: 2..16 updates, 6 for (0, 0)) fails the bound of 5.
    within_updates = 5
    first, pf = _kidnapped("sensor", map_seed, seed)
    assert first is not None and first <= within_updates, first
    assert pf.stats.injected > 0
    assert pf.estimate().error_m(*PAPER_ROBOT_XY_M) < 1.0  # and it stays there


@pytest.mark.parametrize(("map_seed", "seed"), [(0, 0), (1, 2)])
def test_without_recovery_the_wrong_convergence_persists(map_seed: int, seed: int) -> None:
    # particles only diffuse by the roughening noise (cm per step), so nothing reaches a
    # truth 6 m away in 30 steps: the mechanism is what recovers
    first, pf = _kidnapped("off", map_seed, seed)
    assert first is None
    assert pf.stats.injected == 0
    assert pf.estimate().error_m(*PAPER_ROBOT_XY_M) > 4.0


# -- the point estimate between two modes ---------------------------------------------------------


def mirror_map() -> RadioMap:
    """A 10 x 10 landmark grid (0.5 .. 9.5 m) with three APs on the line x = 5: every
    fingerprint at (x, y) equals the one at (10 - x, y), exactly."""
    axis = np.arange(10) + 0.5
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel()])
    aps = np.array([(5.0, 0.2), (5.0, 9.8), (5.0, 5.0)])
    # the mirror image of each landmark has the same distances, hence the same RSS; compute
    # from |x - 5| so the two are bit-identical
    folded = np.column_stack([5.0 + np.abs(pos[:, 0] - 5.0), pos[:, 1]])
    rss = path_loss_dbm(folded, aps)
    return RadioMap(pos, ["0a:00:00:00:00:01", "0a:00:00:00:00:02", "0a:00:00:00:00:03"], rss,
                    bounds=(0.0, 0.0, 10.0, 10.0))  # fmt: skip


def test_cluster_estimate_picks_a_mode_where_the_mean_lands_between() -> None:
    m = mirror_map()
    left, right = (2.5, 6.5), (7.5, 6.5)
    opts: dict[str, Any] = dict(
        model="nearest",
        likelihood="gaussian",
        sigma_dbm=2.0,
        sigma_min_dbm=0.5,
        sigma_max_dbm=20.0,
        use_map_std=False,
        temper=1.0,
        missing="ignore",
        resample_threshold=0.0,  # keep both modes: no resampling
        recovery="off",
        ess_floor=0.0,
        converged_weight=0.8,
        converged_radius_m=1.0,
    )
    filters = {e: ParticleFilter(m, 5000, seed=8, estimate=e, **opts) for e in ("cluster", "mean")}
    rng = np.random.default_rng(8)
    lm = nearest_landmark(m, left)
    for _ in range(5):
        scan = dict(zip(m.bssids, (m.rss[lm] + rng.normal(0, 1.0, 3)).tolist(), strict=True))
        for pf in filters.values():
            pf.predict(0.0, 0.0, 0.0)
            assert pf.update(scan)
    cl, mean = filters["cluster"], filters["mean"]
    # the estimator is the only difference between the two filters
    assert np.array_equal(cl.particles, mean.particles) and np.array_equal(cl.weights, mean.weights)
    # precondition: the posterior is bimodal, each mode holding a good share of the weight
    p, w = cl.particles, cl.weights.astype(np.float64)
    share = [float(w[np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) < 1.0].sum()) for c in (left, right)]
    assert min(share) > 0.25 and sum(share) > 0.9, share
    pose_c, pose_m = cl.estimate(), mean.estimate()
    assert min(pose_c.error_m(*left), pose_c.error_m(*right)) < 1.0
    # the mean: between the modes (midpoint (5, 6.5); measured over 12 seeds: within
    # 0.5 m of it), more than 1.5 m from both
    assert pose_m.error_m(5.0, 6.5) < 1.0
    assert min(pose_m.error_m(*left), pose_m.error_m(*right)) > 1.5
    # both report the covariance of the whole set: it spans the 5 m between the modes
    assert np.array_equal(pose_c.cov, pose_m.cov) and pose_c.cov[0, 0] > 4.0
    assert not pose_c.converged and not pose_m.converged


# -- Pose ----------------------------------------------------------------------------------------


def test_pose_dict_round_trip() -> None:
    pf = _moved_and_weighted(paper=False)
    pose = pf.estimate()
    back = Pose.from_dict(pose.to_dict())
    assert back == pose
    assert back.to_dict() == pose.to_dict()
    assert len(pose.to_dict()["cov"]) == 9


@pytest.mark.parametrize("paper", [False, True])
def test_converged_flag(paper: bool) -> None:
    m = world_map()
    pf = ParticleFilter(m, 1000, seed=5, paper=paper)
    assert not pf.estimate().converged  # uniform over 10 x 10 m
    rng = np.random.default_rng(5)
    for _ in range(20):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at(m, PAPER_ROBOT_XY_M, rng))
    pose = pf.estimate()
    assert pose.converged and pose.error_m(*PAPER_ROBOT_XY_M) < 0.5
    pf.reset_uniform()
    assert not pf.estimate().converged


@pytest.mark.parametrize("sd_m", [0.3, 2.0])
def test_a_reported_pose_handed_back_is_not_widened_by_the_map_term(sd_m: float) -> None:
    # Map swaps, restarts and initial poses re-draw the particles from a pose covariance as
    # estimate() reports it (particles x cov_spread_factor + cov_map_factor x spacing^2):
    # neither term may be counted twice, or every hand-over would widen the belief (x 3 and
    # by the map term).
    pf = ParticleFilter(world_map(), 4000, seed=5)
    cov = np.diag([sd_m**2, sd_m**2, 0.01]) + np.diag([1, 1, 0]) * pf.estimator.map_var_m2
    pf.reset_gaussian(5.0, 5.0, 0.3, cov)
    back = pf.estimate().cov
    # sampling error of a 4,000-draw variance is about 2 % (sqrt(2 / 4000))
    np.testing.assert_allclose(np.diag(back)[:2], np.diag(cov)[:2], rtol=0.08)
