"""``bench/cov_calibration.py`` scores covariance rules offline from recorded clouds; its
``default`` rule must be the filter's own, bit for bit, or the calibration it reports is
of another filter. Recorded on a real case: the first 300 scans of UJI's walks and two
static points per floor (``bench/real_uji.py``, seed 0, 1,000 particles), which include
floor 3's divergence at scan 257 (so the jump memory is exercised, not only the base)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `bench` is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench import cov_calibration as cc  # noqa: E402


def test_the_offline_rule_is_the_filters_own() -> None:
    rows = cc.record(0, {}, "uji", uji_particles=1000, max_walks=2, max_scans=30)
    assert set(rows["case"]) == {"uji3/static", "uji3/walk", "uji5/static", "uji5/walk"}
    default = cc.RULES["default"]()(rows)
    assert np.array_equal(default, cc.RULES["current"]()(rows))  # what the filter reported
    assert np.array_equal(cc.converged(rows, default), rows["conv"])
    # the jump memory is in it: wider than without on the scans after floor 3's jump
    without = cc.RULES["no_jump"]()(rows)
    wider = default[:, 0, 0] > without[:, 0, 0]
    assert wider.any() and np.all(default[:, 0, 0] >= without[:, 0, 0])
    walk3 = (rows["case"] == "uji3/walk") & rows["scored"]
    assert cc.inside(rows, default)[walk3].sum() > cc.inside(rows, without)[walk3].sum()
    figures = cc.score({0: rows}, cc.rule_current)["cases"]["uji3/walk"]["0"]
    assert 0.0 < figures["inside_95_ellipse"] < 1.0
