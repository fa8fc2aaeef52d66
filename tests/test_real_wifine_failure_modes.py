"""bench/real_wifine.py's failure-mode cases (issue 16 §1): the thinning plan, the strongest
APs of a scan, the wrong start, and the part end to end on one short walk."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench import real_wifine as rw  # noqa: E402


def test_thin_plan_thins_every_fourth_stretch_from_scan_10() -> None:
    keep = rw.thin_plan(45)
    assert keep[:10].tolist() == [-1] * 10
    assert keep[10:15].tolist() == [5, 4, 3, 1, 0]
    assert keep[15:30].tolist() == [-1] * 15
    assert keep[30:35].tolist() == [5, 4, 3, 1, 0]
    assert keep[35:].tolist() == [-1] * 10


def test_strongest_keeps_the_n_strongest_detected_aps() -> None:
    row = np.array([-70.0, np.nan, -40.0, -90.0, -55.0, np.nan])
    assert rw.strongest(row, 2).tolist() == [2, 4]
    assert rw.strongest(row, 10).tolist() == [2, 4, 0, 3]
    assert rw.strongest(row, 0).tolist() == []


def test_wrong_start_is_a_landmark_in_the_other_wing() -> None:
    from haskond.radiomap import RadioMap

    train = rw.load("train")
    pos, rss, _ = rw.cell_samples(train)
    radio_map = RadioMap.from_samples(pos, rw.bssids(train[0].rss_dbm.shape[1]), rss)
    lm = np.asarray(radio_map.positions)
    x0, _, x1, _ = radio_map.bounds
    for walk in rw.load("test")[:5]:
        wrong = rw.wrong_start(radio_map, walk.xy_m[0])
        assert math.dist(wrong, walk.xy_m[0]) >= rw.WRONG_MIN_M
        assert np.min(np.hypot(*(lm - wrong).T)) == 0.0  # a landmark
        # mirrored across the vertical centre line when that is far enough
        mirrored = x0 + x1 - walk.xy_m[0, 0]
        if abs(mirrored - walk.xy_m[0, 0]) > 2 * rw.WRONG_MIN_M:
            near = math.dist(wrong, (mirrored, walk.xy_m[0, 1]))
            assert near < 0.5 * math.dist(wrong, walk.xy_m[0])


def test_failure_modes_part_end_to_end() -> None:
    result = rw.run(n_particles=100, seed=0, max_walks=1, max_scans=20, parts=["failure_modes"])
    fm = result["failure_modes"]
    assert set(fm) == {"floor5", "floor6"}
    for block in fm.values():
        t, w, g = block["thinned"], block["wrong_wing"], block["glitch"]
        assert t["thinned_scans"] == 5  # scans 10-14 of the one walk
        assert 0.0 <= t["jump_mean_m"] <= t["jump_max_m"]
        assert w["walks"] == 1 and len(w["scans_to_left"]) == 1
        assert w["start_offset_mean_m"] >= rw.WRONG_MIN_M
        assert g["walks"] == 1 and g["glitch_m"] == rw.GLITCH_M
        ss = block["sparse_start"]
        assert ss["walks"] <= 1 and len(ss["scans_to_left"]) == ss["walks"]
        if ss["walks"]:  # the walk got HOLE_M from its start within its 20 scans
            assert ss["hole_scans"] >= 1 and ss["removed_landmarks_mean"] >= 1
            assert 0.0 <= ss["hole_confident_wrong"] <= 1.0
    assert "floor5" not in result  # the other parts did not run


def test_hole_span_counts_the_scans_before_the_walk_is_hole_m_from_its_start() -> None:
    xy = np.array([[0.0, 0.0], [2.0, 0.0], [5.9, 0.0], [rw.HOLE_M, 0.0], [1.0, 0.0]])
    assert rw.hole_span(xy) == 3  # scans 0-2 in the hole; scan 3 is HOLE_M away
    assert rw.hole_span(xy[:3]) == 3  # never leaves: the whole walk


def test_holed_map_drops_the_landmarks_near_the_start_and_keeps_the_bounds() -> None:
    from haskond.radiomap import RadioMap

    train = rw.load("train")
    pos, rss, _ = rw.cell_samples(train)
    radio_map = RadioMap.from_samples(pos, rw.bssids(train[0].rss_dbm.shape[1]), rss)
    start = rw.load("test")[9].xy_m[0]
    holed = rw.holed_map((pos, rss), radio_map, start)
    full, left = np.asarray(radio_map.positions), np.asarray(holed.positions)
    near = np.hypot(*(full - start).T) < rw.HOLE_M
    assert near.sum() >= 5 and len(left) == len(full) - int(near.sum())
    assert np.min(np.hypot(*(left - start).T)) >= rw.HOLE_M
    assert holed.bounds == radio_map.bounds  # the robot can still be placed in the hole
