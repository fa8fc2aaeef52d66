"""The receiver-offset estimate is applied only once it is well determined (issue 14 §3).

On the UJI month-02 static points (12 scans at one place each: the filter counts the n-th
scan at one place 1/n, about 3 scans of evidence) the receiver matches its survey, and the
pose-free estimate from so few scans is biased by a few dB: it must not be applied. The same
receiver 8 dB hotter on a walk is still found (tests/test_rssoffset.py).
"""

from __future__ import annotations

import numpy as np

from bench import uji
from haskond.filter import ParticleFilter
from haskond.radiomap import RadioMap

PARTICLES = 300


def test_few_scans_at_one_place_do_not_apply_an_offset() -> None:
    train, test = uji.training(5), uji.static_test(5)
    radio_map = RadioMap.from_samples(train.xy_m, list(train.bssids), train.rss_dbm)
    points, group = uji.group_positions(test.xy_m)
    applied = []
    for i in range(len(points)):
        rows = np.flatnonzero(group == i)
        rows = rows[np.argsort(test.tms[rows], kind="stable")]
        pf = ParticleFilter(radio_map, PARTICLES, seed=i, rss_offset="estimate")
        pf.reset_uniform()
        for j, r in enumerate(rows):
            if j:
                pf.predict(0.0, 0.0, 0.0)
            pf.update(test.scan(int(r)))
            applied.append(pf.rss_offset_db)
    assert applied and all(o == 0.0 for o in applied), sorted(set(applied))
