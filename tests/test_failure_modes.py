"""The failure modes behind the p95 on real floors (issue 16 §1), each from a real case: a
short stretch of WiFine floor 5's test walk 3 (``bench/data/wifine_floor5/``, MIT) on the
map of its 15 training walks, 300 particles, exact odometry from the ground truth.

* a near-empty scan (1, 2 or 5 of the ~50 APs a scan there hears, or none) must not move
  the belief beyond the robot's own motion: before the thin-scan rule
  (``thin_scan_fraction``) the misses of the ~45 APs the scan lacked pulled the belief
  towards places where little is heard (2-4 m on this walk; 33 m on floor 5's bench,
  ``bench/real_wifine.py --parts failure_modes``);
* a belief locked onto a wrong place (the other wing, 49 m off, or a landmark 6 m off)
  is left within a bounded number of scans (sensor resetting, ``haskond.recovery``);
* while such a wrong lock lasts, the reported covariance widens so that its 95 % ellipse
  holds the truth.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from haskond.filter import ParticleFilter
from haskond.radiomap import RadioMap

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench import real_wifine as rw  # noqa: E402
from bench.real_uji import headings, walk_odometry  # noqa: E402

WALK = 2  # floor 5's third test walk (53 scans)
PARTICLES = 300
SEED = 1
START_COV = np.diag([1.0, 1.0, 0.05])  # a confident pose (m^2, m^2, rad^2)
THIN_AT = 11  # the scan thinned (the belief has tracked the walk for 11 scans)
JUMP_BOUND_M = 0.3  # beyond the robot's own motion (before the rule: 0.9-1.1 m here)
BELIEF_JUMP_BOUND_M = 0.1  # the particles' weighted mean, beyond the motion
# Scored where the particles are. With the default lag (0.5) the glitch below is left
# within 3 scans without either recovery option (9.6, 8.8, 3.5, 1.3 m), so it could not
# tell a trigger from the lag.
NO_LAG = {"scan_lag_fraction": 0.0}
STRETCH_JUMP_BOUND_M = 1.0  # on each scan of a stretch of them (before: up to 9 m here)
LEFT_M = 3.0
LEFT_WITHIN_SCANS = 5
SD = [0.0]  # the last step's largest reported standard deviation (m)
POSE: list[Any] = [None]  # the last step's pose


@functools.cache
def floor5() -> tuple[RadioMap, list[str], rw.Walk]:
    d = rw.FLOOR_DIRS[5]
    train = rw.load("train", d)
    names = rw.bssids(train[0].rss_dbm.shape[1])
    pos, rss, _ = rw.cell_samples(train)
    return RadioMap.from_samples(pos, names, rss), names, rw.load("test", d)[WALK]


def scan(k: int, keep: int | None = None) -> dict[str, float]:
    """Scan ``k`` of the walk, or only its ``keep`` strongest APs."""
    _, names, walk = floor5()
    row = walk.rss_dbm[k]
    heard = np.flatnonzero(~np.isnan(row)) if keep is None else rw.strongest(row, keep)
    return {names[j]: float(row[j]) for j in heard}


def start(xy_m: np.ndarray, **options: Any) -> ParticleFilter:
    """The filter on floor 5 from a confident start at ``xy_m``, its scans scored where the
    particles are (``scan_lag_fraction`` 0, :data:`NO_LAG`): these tests isolate the
    failure-mode rules, and their figures are of that belief (the default's are in
    ``bench/real_wifine.py --parts failure_modes``)."""
    radio_map, _, walk = floor5()
    pf = ParticleFilter(radio_map, PARTICLES, seed=SEED, **{**NO_LAG, **options})
    pf.reset_gaussian(float(xy_m[0]), float(xy_m[1]), float(headings(walk.xy_m)[0]), START_COV)
    return pf


def belief_mean(pf: ParticleFilter) -> np.ndarray:
    """The particles' weighted mean position (m)."""
    p, w = pf.particles.astype(np.float64), pf.weights.astype(np.float64)
    return np.array([w @ p[:, 0], w @ p[:, 1]]) / w.sum()


def step(pf: ParticleFilter, k: int, keep: int | None = None) -> tuple[float, float, bool]:
    """Predict to scan ``k`` (exact odometry), update, estimate: (x, y, truth inside the
    reported 95 % ellipse); the pose's largest x-y standard deviation (m) in ``SD[0]``."""
    walk = floor5()[2]
    if k > 0:
        dx, dy, dth = walk_odometry(walk.xy_m, None)[1][k - 1]
        pf.predict(float(dx), float(dy), float(dth))
    pf.update(scan(k, keep))
    pose = POSE[0] = pf.estimate()
    e = walk.xy_m[k] - (pose.x, pose.y)
    SD[0] = math.sqrt(float(np.linalg.eigvalsh(np.asarray(pose.cov)[:2, :2])[-1]))
    d2 = float(e @ np.linalg.solve(np.asarray(pose.cov)[:2, :2], e))
    return pose.x, pose.y, d2 <= rw.CHI2_2D_95


@pytest.mark.parametrize("keep", [1, 2, 5])
def test_a_near_empty_scan_does_not_move_the_belief(keep: int) -> None:
    walk = floor5()[2]
    pf = start(walk.xy_m[0])
    for k in range(THIN_AT):
        x, y, _ = step(pf, k)
    before = np.array([x, y])
    mean_before = belief_mean(pf)
    assert math.dist(before, walk.xy_m[THIN_AT - 1]) < 1.5  # tracking before the thin scan
    x, y, _ = step(pf, THIN_AT, keep)
    motion = walk.xy_m[THIN_AT] - walk.xy_m[THIN_AT - 1]
    jump = float(np.hypot(*(np.array([x, y]) - before - motion)))
    assert jump <= JUMP_BOUND_M, f"{keep} APs moved the belief {jump:.2f} m beyond the motion"
    # the particles' own weighted mean, whatever the estimator makes of them: 0.03-0.07 m
    # here; scored with the detection terms of the missing APs, 0.15-0.22 m
    belief_jump = float(np.hypot(*(belief_mean(pf) - mean_before - motion)))
    assert belief_jump <= BELIEF_JUMP_BOUND_M, f"{keep} APs: belief mean {belief_jump:.2f} m"
    assert pf.stats.thin_scans == 1


def test_a_stretch_of_near_empty_scans_keeps_the_track() -> None:
    """Five scans in a row with 5, 4, 3, 1 and 0 APs, then full scans again."""
    walk = floor5()[2]
    pf = start(walk.xy_m[0])
    for k in range(THIN_AT):
        x, y, _ = step(pf, k)
    for k, keep in zip(range(THIN_AT, THIN_AT + 5), (5, 4, 3, 1, 0), strict=True):
        px, py = x, y
        x, y, _ = step(pf, k, keep)
        motion = walk.xy_m[k] - walk.xy_m[k - 1]
        assert float(np.hypot(x - px - motion[0], y - py - motion[1])) <= STRETCH_JUMP_BOUND_M
    assert pf.stats.no_common_ap == 1  # the empty scan: no update at all
    errors = [math.dist(step(pf, k)[:2], walk.xy_m[k]) for k in range(THIN_AT + 5, THIN_AT + 10)]
    assert max(errors) < LEFT_M  # before the rule: 5-8 m off after such a stretch


@pytest.mark.parametrize("min_offset_m", [6.0, None])  # None: the other wing (49 m)
def test_a_wrong_lock_is_left_and_widens_the_covariance(min_offset_m: float | None) -> None:
    """Left within ``LEFT_WITHIN_SCANS`` scans. Meanwhile the reported covariance widens:
    to hold the truth in its 95 % ellipse from the first scan when the lock is far off
    (the other wing); to a standard deviation of at least 0.3 x the offset when it is
    6 m off (the first scan cannot yet tell such a lock from a correct belief)."""
    radio_map, _, walk = floor5()
    lm = np.asarray(radio_map.positions)
    if min_offset_m is None:
        wrong = rw.wrong_start(radio_map, walk.xy_m[0])
    else:
        d = np.hypot(*(lm - walk.xy_m[0]).T)
        wrong = lm[int(np.argmin(np.where(d >= min_offset_m, d, np.inf)))]
    assert math.dist(wrong, walk.xy_m[0]) >= 6.0
    offset = math.dist(wrong, walk.xy_m[0])
    pf = start(wrong)
    widest = 0.0
    for k in range(LEFT_WITHIN_SCANS + 1):
        x, y, inside = step(pf, k)
        err = math.dist((x, y), walk.xy_m[k])
        if err < LEFT_M:
            break
        widest = max(widest, SD[0])
        # what the filter cannot yet avoid it must at least report
        if min_offset_m is None:
            assert inside, f"scan {k}: {err:.1f} m off outside the reported 95 % ellipse"
    assert err < LEFT_M, f"still {err:.1f} m off after {LEFT_WITHIN_SCANS + 1} scans"
    assert widest >= 0.3 * offset


def test_the_jump_memory_widens_the_covariance_after_a_jump_and_forgets_it() -> None:
    """``cov_jump_factor`` with every jump counted whole (``cov_jump_allow=0``; the default
    counts only what the reported spread does not explain, and this lock's 6 m offset lay
    along a corridor the reported covariance already spanned): leaving it is a jump of the
    estimate beyond the odometry; the x and y variances grow by about its square, then the
    memory decays by ``cov_jump_memory`` per scan. The belief itself is the same with and
    without it (same seed: the same particles and estimates)."""
    radio_map, _, walk = floor5()
    lm = np.asarray(radio_map.positions)
    d = np.hypot(*(lm - walk.xy_m[0]).T)
    wrong = lm[int(np.argmin(np.where(d >= 6.0, d, np.inf)))]
    runs = []
    for factor in (0.0, 1.0):
        pf = start(wrong, cov_jump_factor=factor, cov_jump_memory=0.5, cov_jump_allow=0.0)
        poses = []
        for k in range(8):
            step(pf, k)
            poses.append(POSE[0])
        runs.append(poses)
    off, on = runs
    assert [(p.x, p.y) for p in off] == [(p.x, p.y) for p in on]
    extra = np.array([b.cov[0, 0] - a.cov[0, 0] for a, b in zip(off, on, strict=True)])
    assert np.allclose(extra, [b.cov[1, 1] - a.cov[1, 1] for a, b in zip(off, on, strict=True)])
    est = np.array([(p.x, p.y) for p in off])
    jumps = np.hypot(*(np.diff(est, axis=0) - np.diff(walk.xy_m[:8], axis=0)).T)
    k = int(np.argmax(jumps)) + 1  # the scan the lock is left on
    assert jumps[k - 1] > 3.0
    assert extra[k] >= 0.5 * jumps[k - 1] ** 2  # about the jump squared
    assert extra[0] == 0.0  # nothing to compare the first estimate with
    # afterwards it decays (halves per scan here) unless a larger jump comes
    later = extra[k + 1 :]
    assert later[-1] < 0.3 * extra[k]


GLITCH_WALK = 6  # floor 5's 7th test walk
GLITCH_AT = 10  # the phantom move comes before this scan


def glitch_walk(n_scans: int, **options: Any) -> Iterator[tuple[int, ParticleFilter, float]]:
    """Floor 5's test walk 7 from a confident start on its truth (:data:`NO_LAG`), exact
    odometry, and a phantom 8 m forward move before scan ``GLITCH_AT``: per scan ``k`` <
    ``n_scans``, the filter after its update and the estimate's error (m)."""
    radio_map, names, _ = floor5()
    walk = rw.load("test", rw.FLOOR_DIRS[5])[GLITCH_WALK]
    _, odom = walk_odometry(walk.xy_m, None)
    pf = ParticleFilter(radio_map, PARTICLES, seed=SEED, **{**NO_LAG, **options})
    th = float(headings(walk.xy_m)[0])
    pf.reset_gaussian(float(walk.xy_m[0, 0]), float(walk.xy_m[0, 1]), th, START_COV)
    for k in range(n_scans):
        if k:
            pf.predict(*(float(v) for v in odom[k - 1]))
        if k == GLITCH_AT:
            pf.predict(8.0, 0.0, 0.0)  # the glitch
        row = walk.rss_dbm[k]
        pf.update({names[j]: float(row[j]) for j in np.flatnonzero(~np.isnan(row))})
        pose = pf.estimate()
        yield k, pf, math.dist((pose.x, pose.y), walk.xy_m[k])


def test_a_wrong_lock_mid_walk_is_left_when_the_gap_statistics_learn_robustly() -> None:
    """An odometry glitch (a phantom 8 m forward move before scan 10) carries a tracked
    belief 9.5 m off on floor 5's test walk 7. By default the recovery learns the lost
    spell's gaps as normal within 3-4 scans (they are under 4 standard deviations of the
    statistics of 5 learnt scans), and with ``recovery_drop_z=None`` the belief stays
    5.5-9.5 m off for 20 scans; with ``recovery_learn_z=3`` (opt-in, ``docs/filter.md``)
    the gaps above 3 standard deviations only creep into the statistics, and it is left
    within 7 scans (the evidence-drop trigger off here, to test this one alone; the
    particles are the same with either estimate; the 6th scan after the glitch is 2.51 m
    off with the estimate before ``estimate_from_mean``, 3.01 m with it, the 7th 2.17 m)."""
    run = glitch_walk(10 + 8, recovery_learn_z=3.0, recovery_drop_z=None)
    errors = [e for _, _, e in run]
    assert errors[9] < LEFT_M  # tracking before the glitch
    assert errors[10] > 8.0  # carried off
    assert min(errors[10 : 10 + 8]) < LEFT_M, [round(e, 1) for e in errors[10:]]


def test_a_wrong_lock_mid_walk_is_left_when_the_belief_s_evidence_drops() -> None:
    """The same glitch as above with ``recovery_drop_z=3`` (opt-in, ``docs/filter.md``).
    The glitch moves the belief where the scans fit it worse than they fitted the tracked
    belief: its log evidence drops more than 3 standard deviations below its running mean
    (the best landmark, near the truth, fits as before), so the robust gap statistic (not
    the plain one, which does not reach 4 here) fires on the glitch scan itself, and the
    lock is left within 5 scans (by default, ``recovery_drop_z=None``: still 5.5-9.5 m off
    20 scans later)."""
    errors, injected = [], []
    before = 0  # particles injected before the scan (predict injects none)
    for k, pf, error in glitch_walk(10 + 10, recovery_drop_z=3.0):
        injected.append(pf.stats.injected - before)
        before = pf.stats.injected
        if k == GLITCH_AT:
            assert pf.recovery.drop > 3.0  # the belief's evidence fell
        errors.append(error)
    assert errors[9] < LEFT_M  # tracking before the glitch, with no injection
    assert not any(injected[5:10])
    assert errors[10] > 8.0  # carried off ...
    assert injected[10] > 0  # ... and found on that scan
    assert min(errors[10 : 10 + 6]) < LEFT_M, [round(e, 1) for e in errors[10:]]
    assert max(errors[10 + 6 :]) < LEFT_M  # and it stays left


SPARSE_WALK = 9  # floor 5's 10th test walk: 6 scans within HOLE_M (6 m) of its start


def test_a_start_the_survey_did_not_cover_is_not_locked_onto_confidently() -> None:
    """Floor 5's test walk 10 started globally on the map without the 11 landmarks within
    6 m of its start (``bench.real_wifine.holed_map``, the ``sparse_start`` case). In the
    hole no place of the map explains the scans as well as the landmarks do elsewhere:
    the best landmarks (the nearest ones left, 6-8 m off) keep outscoring the belief, the
    recovery keeps re-seeding around them (its prior phase) and the cloud stays wide, so
    the estimate is 6-8 m off but its 95 % ellipse holds the truth on every scan there and
    it never claims ``converged``; once the walk is out of the hole the scans fit the
    landmarks there and the belief is within 3 m within 2 scans. With ``recovery="off"``
    the cloud shrinks onto the wrong place (1-2 m spread, 6.5-6.9 m off) and is still 5 m
    off 6 scans after the hole."""
    radio_map, names, _ = floor5()
    d = rw.FLOOR_DIRS[5]
    pos, rss, _ = rw.cell_samples(rw.load("train", d))
    walk = rw.load("test", d)[SPARSE_WALK]
    holed = rw.holed_map((pos, rss), radio_map, walk.xy_m[0])
    assert len(radio_map.positions) - len(holed.positions) >= 10
    h = rw.hole_span(walk.xy_m)
    assert h == 6
    _, odom = walk_odometry(walk.xy_m, None)
    pf = ParticleFilter(holed, PARTICLES, seed=SEED)
    pf.reset_uniform()
    errors, inside, converged = [], [], []
    for k in range(h + 6):
        if k:
            pf.predict(*(float(v) for v in odom[k - 1]))
        row = walk.rss_dbm[k]
        pf.update({names[j]: float(row[j]) for j in np.flatnonzero(~np.isnan(row))})
        pose = pf.estimate()
        errors.append(math.dist((pose.x, pose.y), walk.xy_m[k]))
        inside.append(rw._inside_95(pose, *walk.xy_m[k]))
        converged.append(pose.converged)
    wrong = [e >= LEFT_M for e in errors[:h]]
    assert sum(wrong) >= 4  # the hole is real: the map cannot place the robot there
    for k in range(h):  # ... and the belief says so
        assert inside[k] or not wrong[k], f"scan {k}: {errors[k]:.1f} m off, outside the ellipse"
        assert not (converged[k] and wrong[k]), f"scan {k}: converged {errors[k]:.1f} m off"
    assert min(errors[h : h + 2]) < LEFT_M, [round(e, 1) for e in errors]
    assert max(errors[h + 2 :]) < LEFT_M
