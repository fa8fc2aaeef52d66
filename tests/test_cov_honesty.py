"""The reported covariance widens during a divergence the filter cannot avoid and stays as it
was on a settled belief (issue 16 §2: the jump memory, ``cov_jump_*``), on real cases.

* UJI floor 3's walk (``bench/real_uji.py``, seed 0, 1,000 particles): at scan 257 sensor
  resetting carries the belief 6.8 m off, a jump of the estimate far beyond the odometry
  and the reported spread; for the 36 scans it takes to come back the covariance is wider
  than the rule-off one while particles and estimates are bit for bit the rule-off run's,
  and the truth lies in the widened ellipse on a part of them (on none without the rule).
* WiFine floor 5's test walk 3 (``bench/data/wifine_floor5/``, MIT) from a correct start,
  300 particles, the benches' 5 % noisy odometry: a tracked belief's ordinary jumps (up
  to 0.8 m) lie within its reported spread, so nothing is added and no ``converged`` flag
  is taken. Counting every jump whole (``cov_jump_allow=0``, the opt-in rule before)
  widened it on every scan.
"""

from __future__ import annotations

import functools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from haskond.filter import FilterOptions, ParticleFilter
from haskond.pose import Pose
from haskond.radiomap import RadioMap

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from test_failure_modes import PARTICLES, SEED, START_COV, floor5  # noqa: E402 (one case)

from bench import real_uji as ru  # noqa: E402
from bench import real_wifine as rw  # noqa: E402
from bench import uji  # noqa: E402
from bench.real_uji import headings, walk_odometry  # noqa: E402

SCANS = 25
OFF = {"cov_jump_factor": 0.0}  # the jump memory off: the covariance without it
JUMP_AT, BACK_AT = 257, 294  # UJI floor 3's walk, seed 0: off from the jump, back by then


def ride(xy_m: np.ndarray, **options: Any) -> list[Pose]:
    """The walk's first ``SCANS`` scans from a confident start at ``xy_m``: the poses."""
    radio_map, names, walk = floor5()
    _, odom = walk_odometry(walk.xy_m, np.random.default_rng(SEED))
    pf = ParticleFilter(radio_map, PARTICLES, seed=SEED, **options)
    th = float(headings(walk.xy_m)[0])
    pf.reset_gaussian(float(xy_m[0]), float(xy_m[1]), th, START_COV)
    poses = []
    for k in range(SCANS):
        if k:
            pf.predict(*(float(v) for v in odom[k - 1]))
        row = walk.rss_dbm[k]
        pf.update({names[j]: float(row[j]) for j in np.flatnonzero(~np.isnan(row))})
        poses.append(pf.estimate())
    return poses


def inside(pose: Pose, xy_m: np.ndarray) -> bool:
    e = np.asarray(xy_m) - (pose.x, pose.y)
    return float(e @ np.linalg.solve(np.asarray(pose.cov)[:2, :2], e)) <= rw.CHI2_2D_95


@functools.cache
def uji3_walk(steps: int, **options: Any) -> list[Pose]:
    """UJI floor 3's walk (``bench/real_uji.py``, seed 0, 1,000 particles): the poses of
    its first ``steps`` scans."""
    train = uji.load_set("trn01").on_floor(3)
    walk = uji.load_set("tst04").on_floor(3).in_time_order()
    radio_map = RadioMap.from_samples(train.xy_m, list(train.bssids), train.rss_dbm)
    rng = np.random.default_rng(ru._seed(0, 3, ru._STREAM_WALK_ODOM))
    _, odom = ru.walk_odometry(walk.xy_m, rng)
    pf = ParticleFilter(radio_map, 1000, seed=ru._seed(0, 3, ru._STREAM_WALK_FILTER), **options)
    pf.reset_uniform()
    poses = []
    for k in range(steps):
        if k:
            pf.predict(*(float(v) for v in odom[k - 1]))
        pf.update(walk.scan(k))
        poses.append(pf.estimate())
    return poses


def test_a_divergence_widens_the_covariance_while_it_lasts_not_the_belief() -> None:
    """UJI floor 3's walk at seed 0: at scan 257 sensor resetting carries the belief 6.8 m
    off and it comes back over 36 scans while its particles spread 1 m; without the jump
    memory not one of those scans holds the truth in the reported ellipse."""
    assert FilterOptions().cov_jump_factor > 0.0  # on by default
    walk = uji.load_set("tst04").on_floor(3).in_time_order()
    on, off = uji3_walk(BACK_AT), uji3_walk(BACK_AT, **OFF)
    # the belief is the rule-off run's, bit for bit
    assert [(p.x, p.y, p.theta) for p in on] == [(p.x, p.y, p.theta) for p in off]
    errors = np.array([math.dist((p.x, p.y), walk.xy_m[k]) for k, p in enumerate(off)])
    lost = range(JUMP_AT + 1, BACK_AT)  # the scans after the jump
    assert errors[JUMP_AT - 1] < 2.0 and errors[JUMP_AT] > 6.0  # the jump off
    assert all(errors[k] > 2.0 for k in lost)
    assert not any(inside(off[k], walk.xy_m[k]) for k in lost)
    assert all(on[k].cov[0, 0] > off[k].cov[0, 0] for k in lost)
    held = sum(inside(on[k], walk.xy_m[k]) for k in lost)
    assert held >= len(lost) // 4, f"the truth in the widened ellipse on {held} of {len(lost)}"


def test_a_settled_correct_belief_is_not_widened() -> None:
    assert FilterOptions().cov_jump_factor > 0.0  # on by default
    assert FilterOptions.paper().cov_jump_factor == 0.0  # the paper reports its particles
    _, _, walk = floor5()
    on, off = ride(walk.xy_m[0]), ride(walk.xy_m[0], **OFF)
    assert [(p.x, p.y) for p in on] == [(p.x, p.y) for p in off]
    errors = np.array([math.dist((p.x, p.y), walk.xy_m[k]) for k, p in enumerate(off)])
    assert errors.max() < 3.0  # tracked all along
    est = np.array([(p.x, p.y) for p in off])
    jumps = np.hypot(*(np.diff(est, axis=0) - np.diff(walk.xy_m[:SCANS], axis=0)).T)
    assert jumps.max() > 0.3  # it does jump, as a tracked belief does
    widened = [k for k, (a, b) in enumerate(zip(on, off, strict=True)) if a.cov[0, 0] > b.cov[0, 0]]
    assert not widened, f"widened on scans {widened}"
    assert [p.converged for p in on] == [p.converged for p in off]
