"""The receiver RSS offset estimate (issue 14): haskond.rssoffset and its filter hooks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import real_uji, uji
from bench.synthetic import observe, paper_world
from haskond.filter import ParticleFilter
from haskond.measurement import FloorMeasurementModel
from haskond.messages import SavedPose, decode_saved, encode_saved
from haskond.radiomap import RadioMap
from haskond.rssoffset import RssOffsetEstimator

LOOP_M = [(2.0, 2.0), (8.0, 2.0), (8.0, 8.0), (2.0, 8.0)]


def _loop(steps: int, step_m: float = 0.25) -> list[tuple[float, float]]:
    """Points along a closed rectangle in the paper's 10 x 10 m area."""
    pts = []
    for a, b in zip(LOOP_M, LOOP_M[1:] + LOOP_M[:1], strict=True):
        n = round(math.dist(a, b) / step_m)
        pts += [(a[0] + (b[0] - a[0]) * i / n, a[1] + (b[1] - a[1]) * i / n) for i in range(n)]
    return [pts[i % len(pts)] for i in range(steps)]


def _drive(pf: ParticleFilter, offset_db: float, steps: int, seed: int = 1) -> list[float]:
    """Drive the loop with exact odometry (in the robot frame, heading 0: world frame =
    robot frame since theta starts unknown and the filter's particles carry it; so the
    odometry is given as pure translation of a robot that never turns, heading +x)."""
    world = paper_world(0)
    rng = np.random.default_rng(seed)
    path = _loop(steps)
    errors = []
    for k, (x, y) in enumerate(path):
        if k:
            px, py = path[k - 1]
            pf.predict(x - px, y - py, 0.0)
        scan = {b: v + offset_db for b, v in observe(world, (x, y), rng).items()}
        pf.update(scan)
        errors.append(pf.estimate().error_m(x, y))
    return errors


def _filter(**kw: object) -> ParticleFilter:
    return ParticleFilter(
        paper_world(0).radio_map(), 500, seed=3, **{"rss_offset": "estimate", **kw}
    )


def test_estimator_recovers_a_known_offset_from_the_first_scan() -> None:
    pf = _filter()
    errors = _drive(pf, 6.0, 160)
    assert pf.rss_offset_db == pytest.approx(6.0, abs=1.5)  # the grid is 1 dB
    assert pf.offset_estimator.source == "belief"
    assert np.mean(errors[-60:]) < 1.0  # global localisation went through


def test_offset_estimate_helps_the_filter_against_an_offset() -> None:
    on = np.mean(_drive(_filter(), 8.0, 160)[-80:])
    off = np.mean(_drive(_filter(rss_offset="off"), 8.0, 160)[-80:])
    assert on < 0.7 * off, (on, off)


def test_no_offset_keeps_the_readings_exact() -> None:
    pf = _filter()
    _drive(pf, 0.0, 160)
    assert pf.rss_offset_db == 0.0  # within the dead band: not engaged


def test_option_off_never_estimates() -> None:
    pf = _filter(rss_offset="off")
    _drive(pf, 8.0, 60)
    assert pf.rss_offset_db == 0.0
    assert not pf.offset_estimator.enabled
    with pytest.raises(ValueError, match="rss_offset"):
        _filter(rss_offset="sometimes")


def test_default_and_paper_have_no_offset_estimate() -> None:
    for paper in (False, True):
        pf = ParticleFilter(paper_world(0).radio_map(), 10, paper=paper)
        assert pf.options.rss_offset == "off" and not pf.offset_estimator.enabled


def test_a_wrong_converged_pose_does_not_teach_a_wrong_offset() -> None:
    """The belief sits confidently 6 m from the truth (recovery off, so it stays there);
    the scans (no offset) must not move the offset: the belief explains them much worse
    than the best landmarks, so its evidence is refused."""
    pf = _filter(recovery="off")
    world = paper_world(0)
    rng = np.random.default_rng(5)
    pf.reset_gaussian(8.0, 8.0, 0.0, np.diag([0.05, 0.05, 0.01]))
    assert pf.estimate().converged
    worst = 0.0
    for _ in range(40):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(observe(world, (2.4, 3.6), rng))
        pf.estimate()
        worst = max(worst, abs(pf.rss_offset_db))
    assert pf.estimate().error_m(2.4, 3.6) > 4.0  # still wrong
    assert pf.offset_estimator.belief_rejected > 0
    assert worst == 0.0


def test_persisted_offset_is_applied_at_once_and_round_trips() -> None:
    pf = _filter()
    pf.set_rss_offset(5.5)
    assert pf.rss_offset_db == 5.5
    pf.reset_uniform()  # a pose reset keeps the receiver's offset
    assert pf.rss_offset_db == 5.5
    pf.set_rss_offset(None)
    assert pf.rss_offset_db == 0.0
    saved = SavedPose("r1", "abc", 10.0, 1.0, 2.0, 0.5, (1.0,) + (0.0,) * 8, rss_offset_db=-3.25)
    assert decode_saved(encode_saved(saved)) == saved
    legacy = SavedPose("r1", "abc", 10.0, 1.0, 2.0, 0.5, (1.0,) + (0.0,) * 8)
    assert "rss_offset_db" not in encode_saved(legacy)  # the old file format, unchanged
    assert decode_saved(encode_saved(legacy)).rss_offset_db is None


def test_uji_replay_recovers_the_added_offset() -> None:
    """The real UJI month-02 walk (floor 5) with +8 dB added to every detected reading: the
    estimate moves by the added 8 dB (the walk's own offset against its survey, a couple of
    dB, is in both)."""
    walk = uji.walk(5)
    train = uji.training(5)
    radio_map = RadioMap.from_samples(train.xy_m, list(train.bssids), train.rss_dbm)
    _, odom = real_uji.walk_odometry(walk.xy_m, np.random.default_rng(0))
    found = []
    for add_db in (0.0, 8.0):
        pf = ParticleFilter(radio_map, 300, seed=1, rss_offset="estimate")
        for k in range(len(walk)):
            if k:
                pf.predict(*(float(v) for v in odom[k - 1]))
            pf.update({b: v + add_db for b, v in walk.scan(k).items()})
            pf.estimate()
        assert pf.offset_estimator.source == "belief"
        found.append(pf.rss_offset_db)
    assert found[1] - found[0] == pytest.approx(8.0, abs=1.5), found


def test_estimator_validates_and_ignores_short_scans() -> None:
    mu = np.full((3, 4), -60.0)
    with pytest.raises(ValueError):
        RssOffsetEstimator(mu, np.ones((3, 5)))
    est = RssOffsetEstimator(mu, np.full((3, 4), 3.0))
    assert not est.observe([0, 1], [-50.0, -50.0])  # fewer than min_aps
    for _ in range(10):
        assert est.observe([0, 1, 2, 3], [-50.0, -50.0, -50.0, -50.0])
    assert est.offset_db == pytest.approx(10.0, abs=0.5)


def test_an_ap_given_twice_counts_once() -> None:
    """Regression: two spellings of one BSSID in a scan crashed update (ValueError)."""
    pf = _filter()
    b = paper_world(0).radio_map().bssids[0]
    scan = observe(paper_world(0), (2.4, 3.6), np.random.default_rng(0))
    scan[f" {b.upper()} "] = -50.0
    assert pf.update(scan)
    assert pf.stats.duplicate_aps == 1


def test_bench_rss_offset_runs_and_sees_the_added_offset() -> None:
    from bench import rss_offset

    if not (rss_offset.DATA_DIR / "02").is_dir():
        pytest.skip("no UJI long-term data next to the checkout")
    result = rss_offset.run(
        [2], [0], floors=[5], n_particles=200, cases=("no_offset", "with_estimate")
    )
    cases = result["cases"]
    assert cases["with_estimate"]["runs"] == cases["no_offset"]["runs"] == 1
    assert cases["with_estimate"]["rss_offset_db"] > cases["no_offset"]["rss_offset_db"] + 5.0
    assert set(result["ratios"]) == {"with_estimate_vs_no_offset", "with_estimate_target"}


def test_a_map_swap_keeps_the_receivers_offset() -> None:
    """Localizer.set_map builds a new filter: the offset is the receiver's, so it carries
    over (with the estimate off nothing is carried: the filter scores readings as they are)."""
    from haskond.core import Localizer
    from haskond.odometry import DEFAULT_GEOMETRY

    radio_map = paper_world(0).radio_map()
    for option, expected in (("estimate", 5.5), ("off", 0.0)):
        loc = Localizer(
            radio_map, DEFAULT_GEOMETRY, n_particles=300, seed=1,
            filter_options={"rss_offset": option},
        )  # fmt: skip
        loc.filter.set_rss_offset(5.5)
        loc.set_map(radio_map)
        assert loc.filter.rss_offset_db == expected


# -- a map with floors: every floor's probes and units -------------------------------------


def test_stacked_units_read_each_particle_on_its_own_floor() -> None:
    """The offset's belief path reads a particle's expected RSS from one stacked table: the
    row must be the particle's own floor's unit (floor 6 rows come after floor 5's)."""
    from tests.test_floors import building

    pf = ParticleFilter(building(), 40, seed=4, rss_offset="estimate")
    model = pf.model
    assert isinstance(model, FloorMeasurementModel)
    pf.reset_uniform()  # particles over both floors
    xy = pf._buf[:2]
    model.units_of(xy)
    floors = pf._floors.index
    assert 0 < floors.sum() < 40  # both floors hold particles
    idx = np.arange(40, dtype=np.intp)
    out = np.empty(40, np.intp)
    scratch = (np.empty(40, np.intp), np.empty(40, np.intp), np.empty(40, bool))
    model.stacked_units(idx, floors, out, scratch)
    mu, sigma = model.stacked_tables()
    for i in range(40):
        m = model.models[floors[i]]
        unit = m.particle_units[i]
        np.testing.assert_array_equal(mu[out[i]], m.expected_rss_dbm[unit])
        np.testing.assert_array_equal(sigma[out[i]], m.sigma_dbm[unit])
    probe_mu, _ = model.stacked_probe_tables()
    assert probe_mu.shape == (model.n_probes, building().n_aps)


def test_a_map_with_floors_estimates_the_offset_and_keeps_the_floor() -> None:
    """Two floors, the robot on floor 6 reading 7 dB hot from the first scan, global start
    over both floors: the offset is found, the floor and the place too."""
    from tests.test_floors import building, scan_at

    pf = ParticleFilter(building(), 1500, seed=2, rss_offset="estimate")
    pf.reset_uniform()
    path = [(1.0 + 6.0 * abs(math.sin(k / 12.0)), 1.5 + 3.0 * (k % 20) / 20.0) for k in range(80)]
    errors = []
    for k, (x, y) in enumerate(path):
        if k:
            pf.predict(x - path[k - 1][0], y - path[k - 1][1], 0.0)
        pf.update({b: v + 7.0 for b, v in scan_at((x, y), 6).items()})
        pose = pf.estimate()
        errors.append(pose.error_m(x, y))
    assert pf.rss_offset_db == pytest.approx(7.0, abs=1.5)
    assert pose.floor == 6
    assert np.mean(errors[-30:]) < 1.0
