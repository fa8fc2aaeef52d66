"""The UJI real-data benchmark: loader, grouping, 3-NN baseline, walk odometry, smoke run."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench import real_uji, uji  # noqa: E402

N_APS = 620  # AP columns of the UJI library dataset, version 2.0
SPACING_M = 0.89  # tst04 points lie on lines 0.89 m apart (dataset README)


def _have(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:  # the parent package itself is missing
        return False


@pytest.fixture(scope="module")
def trn01() -> uji.Samples:
    return uji.load_set("trn01")


def test_bssids_are_distinct_lower_case_macs() -> None:
    assert uji.ap_bssid(0) == "02:00:00:00:00:00"
    assert uji.ap_bssid(619) == "02:00:00:00:02:6b"
    macs = {uji.ap_bssid(j) for j in range(N_APS)}
    assert len(macs) == N_APS
    assert all(m == m.lower() and len(m) == 17 for m in macs)
    with pytest.raises(ValueError, match="out of range"):
        uji.ap_bssid(-1)


def test_load_shapes_floors_and_nan(trn01: uji.Samples) -> None:
    assert trn01.xy_m.shape == (576, 2)
    assert trn01.rss_dbm.shape == (576, N_APS)
    assert len(trn01.bssids) == N_APS
    assert set(np.unique(trn01.floor)) == {3, 5}
    rss = trn01.rss_dbm
    assert not np.any(rss == uji.NOT_DETECTED_DBM)  # every 100 became NaN
    assert np.isnan(rss).any()
    heard = rss[~np.isnan(rss)]
    assert heard.max() < 0.0 and heard.min() > -120.0
    for floor in uji.FLOORS:
        f = uji.training(floor)
        assert len(f) == 288 and np.all(f.floor == floor)
        assert len(uji.group_positions(f.xy_m)[0]) == 24


def test_scan_holds_detected_aps_only(trn01: uji.Samples) -> None:
    scan = trn01.scan(0)
    row = trn01.rss_dbm[0]
    assert len(scan) == int(np.count_nonzero(~np.isnan(row)))
    assert scan[uji.ap_bssid(0)] == row[0] == -86.0  # first value of trn01rss.csv


def test_loader_rejects_mismatched_files(tmp_path: Path) -> None:
    (tmp_path / "xrss.csv").write_text("-50,100\n-60,-70\n")
    (tmp_path / "xcrd.csv").write_text("1.0,2.0,3\n")
    (tmp_path / "xtms.csv").write_text("20160714122432768\n20160714122436720\n")
    (tmp_path / "xids.csv").write_text("1\n2\n")
    with pytest.raises(ValueError, match="row counts differ"):
        uji.load_set("x", tmp_path)


def test_walk_is_in_time_order_with_small_steps() -> None:
    for floor in uji.FLOORS:
        w = uji.walk(floor)
        assert len(w) == 408 and np.all(w.floor == floor)
        assert np.all(np.diff(w.tms) > 0)
        steps = np.hypot(*np.diff(w.xy_m, axis=0).T)
        moves = steps[steps > 0]
        # 66 moves: 64 of one line spacing, 2 transfers of about 15 m between lines.
        assert moves.size == 66
        assert np.count_nonzero(np.isclose(moves, SPACING_M, atol=0.01)) == 64


def test_group_positions_first_appearance_order() -> None:
    xy = np.array([[1.0, 2.0], [0.0, 0.0], [1.0, 2.0 + 1e-9], [5.0, 5.0], [0.0, 0.0]])
    positions, group = uji.group_positions(xy)
    np.testing.assert_allclose(positions, [[1.0, 2.0], [0.0, 0.0], [5.0, 5.0]])
    assert group.tolist() == [0, 1, 0, 2, 1]


def _toy_samples() -> uji.Samples:
    nan = np.nan
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [4.0, 0.0], [4.0, 0.0]])
    rss = np.array(
        [
            [-40.0, nan, nan, -70.0],
            [-50.0, nan, -90.0, -80.0],
            [nan, nan, nan, -60.0],
            [nan, nan, nan, -62.0],
        ]
    )
    n = len(xy)
    return uji.Samples(
        xy,
        np.full(n, 3),
        rss,
        np.arange(n, dtype=np.int64),
        np.arange(n, dtype=np.int64),
        tuple(uji.ap_bssid(j) for j in range(4)),
    )


def test_fingerprints_mean_std_count_of_detected_only() -> None:
    fp = uji.fingerprints(_toy_samples())
    b = uji.ap_bssid
    assert fp.bssids == (b(0), b(2), b(3))  # AP 1 never detected: dropped
    np.testing.assert_allclose(fp.positions, [[0.0, 0.0], [4.0, 0.0]])
    np.testing.assert_array_equal(fp.count, [[2, 1, 2], [0, 0, 2]])
    np.testing.assert_allclose(fp.rss_dbm, [[-45.0, -90.0, -75.0], [np.nan, np.nan, -61.0]])
    np.testing.assert_allclose(fp.std_db, [[5.0, 0.0, 5.0], [np.nan, np.nan, 1.0]])


def test_fingerprints_of_the_real_floors() -> None:
    for floor in uji.FLOORS:
        fp = uji.fingerprints(uji.training(floor))
        assert fp.positions.shape == (24, 2)
        assert 0 < len(fp.bssids) < N_APS
        assert np.all(fp.count.sum(axis=0) > 0)  # every kept AP was heard on this floor
        assert fp.count.max() == 12  # 2 passes x 6 samples per position
        heard = fp.count > 0
        assert np.all(np.isnan(fp.rss_dbm) == ~heard)


def test_align_reorders_and_fills_unknown() -> None:
    rss = np.array([[-1.0, -2.0, -3.0]])
    out = uji.align(rss, ["a", "b", "c"], ["c", "x", "a"])
    np.testing.assert_array_equal(out[:, [0, 2]], [[-3.0, -1.0]])
    assert np.isnan(out[0, 1])


def test_knn_known_answer() -> None:
    # Four landmarks on a square, one AP each side: a scan next to landmark 0's fingerprint.
    positions = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    fp = np.array([[-40.0, -80.0], [-60.0, -60.0], [-70.0, -50.0], [-90.0, np.nan]])
    scans = np.array([[-41.0, -79.0], [-90.0, np.nan], [np.nan, np.nan]])
    est = uji.knn_locate(positions, fp, scans, k=3)
    # Scan 0: nearest 0, 1, 2 (landmark 3 is ~45 dB away) -> mean of those three positions.
    np.testing.assert_allclose(est[0], [10.0 / 3.0, 10.0 / 3.0])
    # Scan 1 equals landmark 3 exactly (NaN = -105 on both sides); then d^2 = 2925 (1),
    # 3125 (0), 3425 (2): nearest 3, 1, 0.
    np.testing.assert_allclose(est[1], [20.0 / 3.0, 10.0 / 3.0])
    assert np.all(np.isfinite(est[2]))  # a scan hearing nothing still gets a position
    # k = 1 picks the single nearest landmark.
    np.testing.assert_allclose(uji.knn_locate(positions, fp, scans[:1], k=1), [[0.0, 0.0]])
    with pytest.raises(ValueError, match="APs"):
        uji.knn_locate(positions, fp, scans[:, :1])


def test_knn_baseline_near_the_reference_on_floor_3() -> None:
    # The dataset README quotes about 2.8 m for single-scan 3-NN on floor 3.
    stats = real_uji.run(floors=[3], knn_only=True)["floor3"]
    assert 2.4 < stats["static"]["knn"]["mean_m"] < 3.2
    assert 2.4 < stats["walk"]["knn"]["mean_m"] < 3.2


def test_walk_odometry_exact_reconstructs_the_path() -> None:
    w = uji.walk(3)
    theta, odom = real_uji.walk_odometry(w.xy_m, rng=None)
    # Integrating the exact increments from the first true pose gives back the path.
    x, y, th = float(w.xy_m[0, 0]), float(w.xy_m[0, 1]), float(theta[0])
    for k, (dx, dy, dth) in enumerate(odom, start=1):
        x += math.cos(th) * dx - math.sin(th) * dy
        y += math.sin(th) * dx + math.cos(th) * dy
        th += dth
        assert x == pytest.approx(w.xy_m[k, 0], abs=1e-9)
        assert y == pytest.approx(w.xy_m[k, 1], abs=1e-9)
        assert math.cos(th - theta[k]) == pytest.approx(1.0)
    # Heading along the direction of travel: a move that does not turn is straight ahead in
    # the robot frame. Five moves turn: into and out of each transfer, and one U-turn.
    moved = np.hypot(*np.diff(w.xy_m, axis=0).T) > 0
    straight = moved & (odom[:, 2] == 0.0)
    assert np.count_nonzero(moved & ~straight) == 5
    np.testing.assert_allclose(odom[straight, 1], 0.0, atol=1e-9)
    assert np.all(odom[straight, 0] > 0)
    assert np.all(odom[~moved] == 0.0)  # stops: predict(0, 0, 0)


def test_walk_odometry_noise_is_seeded_and_about_5_percent() -> None:
    xy = np.column_stack([np.arange(2001, dtype=float), np.zeros(2001)])
    _, a = real_uji.walk_odometry(xy, np.random.default_rng(1))
    _, b = real_uji.walk_odometry(xy, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert np.std(a[:, 0] - 1.0) == pytest.approx(0.05, rel=0.1)
    assert np.std(a[:, 1]) == pytest.approx(0.05, rel=0.1)


def test_headings_before_first_move_and_when_still() -> None:
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 1.0], [-1.0, 1.0]])
    np.testing.assert_allclose(
        real_uji.headings(xy), [math.pi / 2, math.pi / 2, math.pi / 2, math.pi / 2, math.pi]
    )
    assert np.all(real_uji.headings(np.zeros((3, 2))) == 0.0)


def test_parse_filter_opts() -> None:
    opts = real_uji.parse_filter_opts(
        ["sigma_db=6", "paper=true", "model=interpolated", "tau=0.5", "x=None"]
    )
    assert opts == {"sigma_db": 6, "paper": True, "model": "interpolated", "tau": 0.5, "x": None}
    assert isinstance(opts["sigma_db"], int)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        real_uji.parse_filter_opts(["sigma_db"])


@pytest.mark.skipif(
    not (_have("haskond.filter") and _have("haskond.radiomap")),
    reason="haskond.filter / haskond.radiomap not written yet: no end-to-end smoke run",
)
def test_smoke_end_to_end_reduced() -> None:
    result = real_uji.run(floors=[3], n_particles=100, seed=0, max_points=2, max_steps=20)
    floor = result["floor3"]
    assert floor["static"]["filter"]["n"] == 2
    assert floor["walk"]["filter"]["n"] == 20
    for test in ("static", "walk"):
        for method in ("filter", "knn"):
            stats = floor[test][method]
            assert math.isfinite(stats["mean_m"]) and stats["mean_m"] >= 0.0
            assert stats["p95_m"] >= stats["median_m"] - 1e-12
    assert result["warnings"] == []
    again = real_uji.run(floors=[3], n_particles=100, seed=0, max_points=2, max_steps=20)
    assert again["floor3"]["walk"]["filter"] == floor["walk"]["filter"]  # seeded


@pytest.mark.skipif(
    not (_have("haskond.filter") and _have("haskond.radiomap")),
    reason="haskond.filter / haskond.radiomap not written yet: no end-to-end smoke run",
)
def test_wifine_smoke_reduced() -> None:
    from bench import real_wifine

    result = real_wifine.run(n_particles=200, seed=0, max_walks=2, max_scans=12)
    f = result["floor5"]
    assert f["map"] == {"landmarks": 195, "aps": 217}  # the README's 195 cells, 217 APs
    assert set(f["filter"]) == {
        "mean_m", "median_m", "p95_m", "inside_95_ellipse", "converged_fraction",
        "injected_per_scan",
    }  # fmt: skip
    assert set(f["knn"]) == set(f["knn_all_scans"]) == {"mean_m", "median_m", "p95_m"}
    assert f["filter_detail"]["n"] == 2 * (12 - real_wifine.SKIP_SCANS)
    for key in ("filter", "knn", "knn_all_scans"):
        s = f[key]
        assert math.isfinite(s["mean_m"]) and 0.0 <= s["median_m"] <= s["p95_m"] + 1e-12
    assert 0.0 <= f["filter"]["inside_95_ellipse"] <= 1.0
    assert 0.0 <= f["filter"]["converged_fraction"] <= 1.0
    again = real_wifine.run(n_particles=200, seed=0, max_walks=2, max_scans=12)
    assert again["floor5"]["filter"] == f["filter"]  # seeded


def test_wifine_map_cells_follow_the_protocol() -> None:
    from bench import real_wifine

    train = real_wifine.load("train")
    assert len(train) == 15 and sum(len(w.xy_m) for w in train) == 3008
    pos, rss, cell = real_wifine.cell_samples(train)
    # every row of a cell carries the cell's mean position, inside its 2 m cell
    xy = np.concatenate([w.xy_m for w in train])
    key = np.floor(xy / real_wifine.CELL_M)
    for c in np.unique(cell)[:20]:
        rows = cell == c
        np.testing.assert_allclose(
            pos[rows], np.broadcast_to(xy[rows].mean(axis=0), pos[rows].shape)
        )
        assert np.all(key[rows] == key[rows][0])
    # 3-NN on the all-scans means of the whole test set: the README's 2.17 m
    test = real_wifine.load("test")
    cell_pos, _, all_mean, keep = real_wifine.knn_maps(pos, rss, cell)
    scans = np.concatenate([w.rss_dbm for w in test])[:, keep]
    truth = np.concatenate([w.xy_m for w in test])
    est = uji.knn_locate(cell_pos, all_mean, scans, k=3, missing_dbm=-105.0)
    assert np.hypot(*(est - truth).T).mean() == pytest.approx(2.17, abs=0.01)
