"""AP positions: the robust path-loss fit (sensdug.apfit), the Mongo read (sensdug.apstore)
and `konsens aps estimate` (sensdug.apcli) against a real wire server."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from realparts_mongo import MongoServer, free_port, mongo_db, mongo_server  # noqa: F401

from sensdug.apcli import main
from sensdug.apfit import FitOptions, fit_ap, predict_rss
from sensdug.apstore import ApStoreError, load_observations

EXACT_M = 1e-6  # noiseless data: LM converges to round-off (~1e-12 m seen)


def survey_grid(width_m: float = 12.0, depth_m: float = 9.0, step_m: float = 1.5) -> np.ndarray:
    xs = np.arange(0.0, width_m + 1e-9, step_m)
    ys = np.arange(0.0, depth_m + 1e-9, step_m)
    return np.array([(x, y) for x in xs for y in ys])


@settings(max_examples=30)
@given(
    x=st.floats(0.0, 12.0),
    y=st.floats(0.0, 9.0),
    p0=st.floats(-50.0, -25.0),
    n=st.floats(1.6, 4.0),
    height=st.sampled_from([0.5, 1.0, 2.0]),
)
def test_noiseless_data_is_recovered_exactly(
    x: float, y: float, p0: float, n: float, height: float
) -> None:
    xy = survey_grid()
    rss = predict_rss([x, y, p0, n], xy, height)
    fit = fit_ap(xy, rss, FitOptions(height_m=height))
    assert fit.ok and fit.flags == ()
    assert math.hypot(fit.x_m - x, fit.y_m - y) < EXACT_M
    assert fit.p0_dbm == pytest.approx(p0, abs=1e-6)
    assert fit.exponent == pytest.approx(n, abs=1e-6)
    assert fit.rms_db < 1e-6


def noisy(seed: int, xy: np.ndarray, truth: list[float], sigma_db: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return predict_rss(truth, xy) + rng.normal(0.0, sigma_db, len(xy))


@pytest.mark.parametrize("seed", range(5))
def test_outliers_do_not_move_the_fit_much(seed: int) -> None:
    xy = survey_grid()
    truth = [7.3, 4.1, -38.0, 2.6]
    clean = noisy(seed, xy, truth)
    dirty = clean.copy()
    rng = np.random.default_rng(100 + seed)
    bad = rng.choice(len(xy), size=len(xy) // 7, replace=False)  # ~14 %: walls, reflections
    dirty[bad] += rng.choice([-25.0, 25.0], size=len(bad))
    a, b = fit_ap(xy, clean), fit_ap(xy, dirty)
    moved_m = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
    assert moved_m < 0.5
    assert math.hypot(b.x_m - truth[0], b.y_m - truth[1]) < 1.0
    assert b.outliers >= len(bad) // 2
    # least squares without the robust weights moves much further
    plain = fit_ap(xy, dirty, FitOptions(huber_k=1e9))
    assert math.hypot(plain.x_m - a.x_m, plain.y_m - a.y_m) > moved_m


def test_uncertainty_shrinks_with_more_data() -> None:
    truth = [5.0, 4.0, -40.0, 2.5]
    sparse = survey_grid(12.0, 9.0, 3.0)  # 20 positions
    dense = survey_grid(12.0, 9.0, 0.75)  # 221 positions
    sig_sparse = [fit_ap(sparse, noisy(s, sparse, truth)).sigma_pos_m for s in range(4)]
    sig_dense = [fit_ap(dense, noisy(s, dense, truth)).sigma_pos_m for s in range(4)]
    assert max(sig_dense) < min(sig_sparse)
    assert np.median(sig_dense) < 0.5 * np.median(sig_sparse)  # ~ sqrt(20/221) = 0.3


def test_uncertainty_is_calibrated_roughly() -> None:
    """Over repeated surveys the position error is about the stated sigma (within 2x)."""
    xy = survey_grid()
    truth = [6.2, 3.3, -40.0, 2.7]
    fits = [fit_ap(xy, noisy(s, xy, truth)) for s in range(40)]
    err = np.array([[f.x_m - truth[0], f.y_m - truth[1]] for f in fits])
    rms_x = float(np.sqrt(np.mean(err[:, 0] ** 2)))
    sigma_x = float(np.median([f.sigma_x_m for f in fits]))
    assert 0.5 < rms_x / sigma_x < 2.0


def test_unidentifiable_aps_are_reported() -> None:
    line = np.column_stack([np.arange(10.0), 0.01 * np.arange(10.0)])
    fit = fit_ap(line, predict_rss([3.0, 2.0, -40.0, 2.0], line))
    assert not fit.ok and "collinear" in fit.reason and fit.cov is None
    few = survey_grid()[:4]
    fit = fit_ap(few, predict_rss([3.0, 2.0, -40.0, 2.0], few))
    assert not fit.ok and "4 distinct positions" in fit.reason
    repeated = np.repeat(few, 5, axis=0)  # many readings, still 4 places
    assert not fit_ap(repeated, predict_rss([3.0, 2.0, -40.0, 2.0], repeated)).ok
    with pytest.raises(ValueError, match="finite"):
        fit_ap(few, [math.nan, -50.0, -60.0, -70.0])
    with pytest.raises(ValueError, match="height_m"):
        FitOptions(height_m=0.0)


def test_far_ap_is_flagged() -> None:
    xy = survey_grid(6.0, 6.0)
    fit = fit_ap(xy, predict_rss([30.0, 3.0, -30.0, 2.0], xy))
    assert fit.ok and "outside_survey_area" in fit.flags


# -- through MongoDB and the command line -----------------------------------------------------


def stored(msg_id: str, x: float, y: float, readings: dict[str, float], **kw: Any) -> dict:
    d = {"_id": msg_id, "v": 1, "node": "survey", "tech": "wifi", "t": kw.get("t", 1000.0),
         "received_t": 1000.5, "n_readings": len(readings),
         "pos": {"x": x, "y": y, "floor": kw.get("floor", 0), "map": "lab"},
         "readings": [{"mac": m, "rss": r, "freq": 2437, "ssid": "lab"}
                      for m, r in readings.items()]}  # fmt: skip
    return d


@pytest.fixture
def seeded_db(mongo_server: MongoServer, mongo_db: str) -> str:  # noqa: F811
    """Two scans per grid position of two APs (one heard on a line of positions only)."""
    xy = survey_grid(9.0, 6.0)
    rng = np.random.default_rng(3)
    a = predict_rss([4.0, 2.5, -38.0, 2.4], xy)
    docs = []
    for i, (x, y) in enumerate(xy):
        for k in range(2):
            readings = {"02:00:00:00:00:0A": round(float(a[i] + rng.normal(0, 1.0)), 1)}
            if y == 0.0:
                readings["02:00:00:00:00:0b"] = -60.0 - x
            docs.append(stored(f"m{i}-{k}", float(x), float(y), readings, t=1000.0 + k))
    docs.append({"_id": "nopos", "t": 1.0, "readings": [{"mac": "02:00:00:00:00:0a", "rss": -1.0}]})
    with mongo_server.client() as client:
        client[mongo_db]["RFKON_MB_WiFi"].insert_many(docs)
    return mongo_db


def test_load_observations(mongo_server: MongoServer, seeded_db: str) -> None:  # noqa: F811
    obs = load_observations(mongo_server.uri, seeded_db)
    assert [o.bssid for o in obs] == ["02:00:00:00:00:0a", "02:00:00:00:00:0b"]
    a, b = obs
    assert a.xy.shape == (35, 2) and set(a.readings.tolist()) == {2}
    assert b.xy.shape == (7, 2)
    late = load_observations(mongo_server.uri, seeded_db, since=1000.5)
    assert set(late[0].readings.tolist()) == {1}


def test_cli_estimate(mongo_server: MongoServer, seeded_db: str, tmp_path: Path) -> None:  # noqa: F811
    out = tmp_path / "aps.json"
    argv = ["aps", "estimate", "--mongo", mongo_server.uri, "--db", seeded_db, "--out", str(out)]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "rfkon-aps" and doc["version"] == 1
    a, b = doc["aps"]
    assert a["status"] == "ok" and math.hypot(a["x_m"] - 4.0, a["y_m"] - 2.5) < 0.3
    assert a["sigma_pos_m"] < 0.3 and len(a["cov"]) == 4 and a["readings"] == 70
    assert b["status"] == "unidentifiable" and "collinear" in b["reason"]


def test_cli_estimate_unreachable_is_exit_1(tmp_path: Path) -> None:
    uri = f"mongodb://127.0.0.1:{free_port()}/?serverSelectionTimeoutMS=300"
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from sensdug.cli import konsens_main; "
         "sys.exit(konsens_main())", "aps", "estimate", "--mongo", uri, "--out",
         str(tmp_path / "aps.json")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1
    assert "konsens aps estimate: error: cannot reach MongoDB" in proc.stderr
    with pytest.raises(ApStoreError):
        load_observations(f"mongodb://127.0.0.1:{free_port()}", timeout_s=0.3)


def test_bench_runs_small_and_meets_the_target() -> None:
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, str(root / "bench" / "ap_positions.py"), "--json", "--seeds", "1",
         "--floors", "1", "--aps-per-floor", "6"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    result = json.loads(proc.stdout)
    assert result["aps"] == 6 and result["unidentifiable"] == 0
    assert result["median_error_m"] <= 1.5 and result["p90_error_m"] >= result["median_error_m"]
