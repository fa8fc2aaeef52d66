"""``haskond.mapupdate``: robot evidence is conservative (issue 14 §2, the no-runaway control).

A robot's scans sit at its own estimates, which on a real walk lie between the survey's
landmarks: each AP reads a few dB off its nearest landmark there, consistently. The update
must not take that for a change: robot scans alone shift an AP only for an alarm-size
change, or when fixed nodes agree; they never blend into known values by default; an AP is
retired only where the map heard it reliably; new APs are still learned from a walk.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_mapupdate import (
    APS,
    GRID_M,
    NEW_AP,
    base_map,
    column,
    scan,
    truth_rss,
)

from haskond.mapupdate import PositionedScan, UpdateOptions, update_map
from haskond.radiomap import RadioMap

CONFIDENT = (0.05, 0.0, 0.05)  # m²: a converged robot pose
# an update from scans of an unchanged world moves no value by more than this
UNCHANGED_TOL_DB = 0.05


def walk_between_landmarks(
    rng: np.random.Generator,
    change: dict[int, float] | None = None,
    extra: dict[str, np.ndarray] | None = None,
    per_point: int = 4,
) -> list[PositionedScan]:
    """Robot scans (confident poses) at the truth, halfway between landmark columns
    (x = 0.5, 1.5, ... 4.5 m): ``change`` dB added to AP columns, ``extra`` APs by position."""
    out = []
    for x in np.arange(0.5, 5.0, 1.0):
        for y in np.arange(0.0, 6.0, 1.0):
            xy = np.array([[x, y]])
            for _ in range(per_point):
                values = truth_rss(xy)[0] + rng.normal(0.0, 2.0, len(APS))
                for j, d in (change or {}).items():
                    values[j] += d
                readings = dict(zip(APS, map(float, values), strict=True))
                for b, pos in (extra or {}).items():
                    readings[b] = float(truth_rss(xy, pos[None, :])[0, 0])
                out.append(scan(float(x), float(y), readings, CONFIDENT, node="robot-1"))
    return out


def test_unchanged_world_seen_between_landmarks_changes_no_value() -> None:
    """Ten updates from a walk between the landmarks of an unchanged world: the spatial
    bias of each AP against its nearest landmark is no level change and no AP shift."""
    rng = np.random.default_rng(21)
    base = base_map()
    current = base
    for _ in range(10):
        done = update_map(current, walk_between_landmarks(rng))
        assert done.stats.count("shifted") == 0 and done.stats.level_shift_db == 0.0
        current = done.radio_map
    assert current.bssids == base.bssids
    assert np.nanmax(np.abs(current.rss - base.rss)) <= UNCHANGED_TOL_DB


def test_a_few_db_seen_by_robot_scans_alone_is_left_alone() -> None:
    """6 dB on one AP, seen by robot scans only: below the alarm, not followed."""
    base = base_map()
    done = update_map(base, walk_between_landmarks(np.random.default_rng(22), change={2: 6.0}))
    assert done.stats.count("shifted") == 0
    np.testing.assert_allclose(column(done.radio_map, APS[2]), column(base, APS[2]))


def test_a_few_db_seen_by_robot_scans_is_followed_when_fixed_nodes_agree() -> None:
    """The same 6 dB, also read by two fixed nodes (exact positions): followed, by the
    smaller of the two estimates, and only for that AP."""
    rng = np.random.default_rng(23)
    base = base_map()
    nodes = []
    for xy in (GRID_M[0], GRID_M[-1]):
        for _ in range(12):
            values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 1.0, len(APS))
            values[2] += 6.0
            readings = dict(zip(APS, map(float, values), strict=True))
            nodes.append(scan(float(xy[0]), float(xy[1]), readings, node="node-1"))
    scans = [*nodes, *walk_between_landmarks(rng, change={2: 6.0})]
    done = update_map(base, scans)
    assert [c.bssid for c in done.stats.changes if c.kind == "shifted"] == [APS[2]]
    shifted = column(done.radio_map, APS[2]) - column(base, APS[2])
    assert np.median(shifted) == pytest.approx(6.0, abs=1.5)
    for j in (0, 1, 3, 4, 5):
        np.testing.assert_allclose(column(done.radio_map, APS[j]), column(base, APS[j]))


def test_fixed_nodes_that_disagree_keep_the_robots_shift_out() -> None:
    """Robot scans see AP 2 6 dB hotter, the fixed nodes see no change: nothing moves."""
    rng = np.random.default_rng(24)
    base = base_map()
    nodes = []
    for xy in (GRID_M[0], GRID_M[-1]):
        for _ in range(12):
            values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 1.0, len(APS))
            readings = dict(zip(APS, map(float, values), strict=True))
            nodes.append(scan(float(xy[0]), float(xy[1]), readings, node="node-1"))
    done = update_map(base, [*nodes, *walk_between_landmarks(rng, change={2: 6.0})])
    assert done.stats.count("shifted") == 0
    np.testing.assert_allclose(column(done.radio_map, APS[2]), column(base, APS[2]))


def test_a_new_ap_is_learned_from_a_robot_walk() -> None:
    """A walk over the map that hears a new AP adds it, near where it stands."""
    base = base_map()
    pos = np.array([4.0, 4.0])
    done = update_map(base, walk_between_landmarks(np.random.default_rng(25), extra={NEW_AP: pos}))
    assert [c.bssid for c in done.stats.changes if c.kind == "added"] == [NEW_AP]
    new = column(done.radio_map, NEW_AP)
    assert np.isfinite(new).sum() >= len(GRID_M) // 2
    strongest = GRID_M[int(np.nanargmax(new))]
    assert np.hypot(*(strongest - pos)) <= 1.5


def test_a_removed_ap_is_retired_by_a_robot_walk() -> None:
    rng = np.random.default_rng(26)
    base = base_map()
    scans = walk_between_landmarks(rng)
    gone = [
        PositionedScan(
            s.node,
            s.t_s,
            s.x_m,
            s.y_m,
            s.floor,
            s.map_id,
            {b: v for b, v in s.readings.items() if b != APS[3]},
            s.cov_m2,
        )
        for s in scans
    ]
    done = update_map(base, gone)
    assert APS[3] not in done.radio_map.bssids
    assert [c.bssid for c in done.stats.changes if c.kind == "retired"] == [APS[3]]


def test_a_weak_ap_missed_by_the_robot_is_not_retired() -> None:
    """An AP the survey heard in 2 scans of 12 at every landmark, which the robot's receiver
    never hears: weak, not gone (another receiver misses it)."""
    base = base_map()
    weak = "02:00:00:00:02:00"
    rss = np.column_stack([base.rss, np.full(len(GRID_M), -88.0)])
    count = np.column_stack([base.count, np.full(len(GRID_M), 2, np.int64)])
    m = RadioMap(
        GRID_M,
        [*APS, weak],
        rss,
        std=np.full(rss.shape, 2.0),
        count=count,
        n_scans=base.n_scans,
    )
    done = update_map(m, walk_between_landmarks(np.random.default_rng(27), per_point=8))
    assert weak in done.radio_map.bssids
    assert done.stats.count("retired") == 0


def test_robot_scans_do_not_blend_into_known_values_by_default() -> None:
    """Robot scans reading 3 dB hot at a third of the landmarks (a local change the robot
    cannot prove): no known value moves; with robot_local_weight set they may."""
    rng = np.random.default_rng(28)
    base = base_map()
    scans = []
    for xy in np.repeat(GRID_M[:12], 4, axis=0):
        values = truth_rss(xy[None, :])[0] + 3.0 + rng.normal(0.0, 1.0, len(APS))
        scans.append(scan(*xy, dict(zip(APS, map(float, values), strict=True)), CONFIDENT))
    for xy in np.repeat(GRID_M[12:], 2, axis=0):
        values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 1.0, len(APS))
        scans.append(scan(*xy, dict(zip(APS, map(float, values), strict=True)), CONFIDENT))
    done = update_map(base, scans)
    np.testing.assert_allclose(done.radio_map.rss, base.rss)
    blended = update_map(base, scans, UpdateOptions(robot_local_weight=0.3))
    assert np.max(np.abs(blended.radio_map.rss - base.rss)) > 0.1
