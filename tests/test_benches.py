"""Fast checks of the benchmarks: the synthetic radio map, and tiny end-to-end runs."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _bench(name: str) -> ModuleType:
    """Import ``bench.<name>`` from this checkout (``bench`` is not an installed package)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module(f"bench.{name}")


def _needs(module: str) -> None:
    """Skip, naming the missing part, when a haskond module cannot be imported yet."""
    try:
        importlib.import_module(module)
    except ImportError as err:
        pytest.skip(f"{module} is not importable yet ({err})")


@pytest.fixture(scope="module")
def synthetic() -> ModuleType:
    return _bench("synthetic")


@pytest.mark.parametrize("seed", [0, 1, 12345])
def test_paper_world_is_deterministic_per_seed(synthetic: ModuleType, seed: int) -> None:
    a, b = synthetic.paper_world(seed), synthetic.paper_world(seed)
    np.testing.assert_array_equal(a.rss, b.rss)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.bssids == b.bssids
    assert not np.array_equal(a.rss, synthetic.paper_world(seed + 1).rss)


def test_paper_landmarks_are_the_1_2_m_grid(synthetic: ModuleType) -> None:
    w = synthetic.paper_world(0)
    assert w.positions.shape == (81, 2)
    assert (w.positions == np.array([2.4, 3.6])).all(axis=1).sum() == 1  # exactly, not nearly
    axis = np.unique(w.positions[:, 0])
    np.testing.assert_allclose(axis, np.arange(9) * 1.2, atol=1e-12)
    assert len(w.bssids) == 5 and len(set(w.bssids)) == 5
    assert all(b == b.lower() and len(b) == 17 for b in w.bssids)


def test_aps_are_not_collinear(synthetic: ModuleType) -> None:
    aps = np.array(synthetic.AP_POSITIONS_M)
    for i in range(len(aps)):
        for j in range(i + 1, len(aps)):
            for k in range(j + 1, len(aps)):
                u, v = aps[j] - aps[i], aps[k] - aps[i]
                assert abs(u[0] * v[1] - u[1] * v[0]) / 2 > 1.0  # triangle area > 1 m²


@pytest.mark.parametrize("seed", [0, 7, 99])
def test_rss_within_valid_dbm_range(synthetic: ModuleType, seed: int) -> None:
    for w in (synthetic.paper_world(seed), synthetic.grid_world(21, 5, seed)):
        assert np.isfinite(w.rss).all()
        assert (w.rss >= -120).all() and (w.rss <= 0).all()
        scan = synthetic.observe(w, 0, np.random.default_rng(seed))
        assert all(-120 <= v <= 0 for v in scan.values())


def test_grid_world_is_441_landmarks_5_aps(synthetic: ModuleType) -> None:
    w = synthetic.grid_world()
    assert w.positions.shape == (441, 2) and w.rss.shape == (441, 5)
    assert w.positions.min() == 0.0 and w.positions.max() == 10.0
    assert synthetic.grid_world(21, 8, 3).rss.shape == (441, 8)


def test_observe_is_fingerprint_plus_seeded_noise(synthetic: ModuleType) -> None:
    w = synthetic.paper_world(0)
    k = w.landmark_index((2.4, 3.6))
    a = synthetic.observe(w, k, np.random.default_rng(5))
    b = synthetic.observe(w, (2.41, 3.58), np.random.default_rng(5))  # nearest landmark: k
    assert a == b and list(a) == list(w.bssids)
    scans = np.array(
        [list(synthetic.observe(w, k, np.random.default_rng(s)).values()) for s in range(400)]
    )
    # 400 draws of N(fingerprint, 3 dB): the mean is within 5 standard errors (0.75 dB).
    np.testing.assert_allclose(scans.mean(axis=0), w.rss[k], atol=5 * 3.0 / 20)


def test_make_paper_map_is_a_radio_map(synthetic: ModuleType) -> None:
    _needs("haskond.radiomap")
    m = synthetic.make_paper_map(0)
    w = synthetic.paper_world(0)
    np.testing.assert_array_equal(np.asarray(m.positions), w.positions)
    np.testing.assert_array_equal(np.asarray(m.rss), w.rss)
    assert tuple(m.bssids) == w.bssids
    assert tuple(m.bounds) == (0.0, 0.0, 10.0, 10.0)
    assert synthetic.observe(m, 21, np.random.default_rng(1)) == synthetic.observe(
        w, 21, np.random.default_rng(1)
    )


def test_paper_table1_runs_end_to_end(capsys: pytest.CaptureFixture[str]) -> None:
    _needs("haskond.filter")
    table1 = _bench("paper_table1")
    assert table1.main(["--runs", "2", "--iterations", "3", "--seed", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"paper", "default"}
    for preset in result.values():
        assert set(preset) == {"300", "1000"}
        for s in preset.values():
            assert s["runs"] == 2 and 0 <= s["over_1m"] <= 2
            assert 0 <= s["mean_m"] <= s["max_m"] <= 10 * 2**0.5


def test_paper_table1_text_names_the_paper_figures(capsys: pytest.CaptureFixture[str]) -> None:
    _needs("haskond.filter")
    table1 = _bench("paper_table1")
    assert table1.main(["--runs", "1", "--iterations", "2", "--particles", "300"]) == 0
    out = capsys.readouterr().out
    assert "0.7606" in out and "0.1495" in out and "mean error" in out


def test_filter_step_runs_end_to_end() -> None:
    _needs("haskond.filter")
    # A subprocess: the script sets thread env vars before importing numpy, and this also
    # checks the `python bench/filter_step.py` way of running it.
    args = ["--n", "300", "1000", "--steps", "30", "--repeat", "5", "--json"]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "filter_step.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert set(result) == {"300", "1000"}
    for r in result.values():
        assert r["step_us"] > 0 and r["baseline_step_us"] > 0
        # a step allocates temporaries (a forced resampling's indices at least), and the
        # ratio is the documented quotient of the two figures
        assert r["peak_bytes"] > 0 and isinstance(r["growth_bytes"], int)
        assert r["peak_ratio"] == pytest.approx(r["peak_bytes"] / r["filter_array_bytes"])
        assert r["memory_steps"] == 30
    # the filter's own arrays grow with the particle count
    assert result["1000"]["filter_array_bytes"] > result["300"]["filter_array_bytes"] > 0


def test_walk_accuracy_runs_end_to_end(capsys: pytest.CaptureFixture[str]) -> None:
    walk_accuracy = _bench("walk_accuracy")
    args = ["--seeds", "3", "--duration", "40", "--particles", "200", "--warmup", "10"]
    assert walk_accuracy.main([*args, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"summary", "seeds"}
    methods = {"fused", "dead_reckoning", "knn", "fused_no_lag_comp"}
    assert set(result["summary"]) == methods
    for fig in result["summary"].values():
        assert set(fig) == {"mean_m", "p95_m"} and 0 <= fig["mean_m"] <= 15
    seed = result["seeds"]["3"]
    assert set(seed) == methods | {"fused_beats_both", "n"} and seed["n"] >= 5
    assert result["summary"]["dead_reckoning"] == seed["dead_reckoning"]  # one seed: pooled


def test_scan_lag_runs_end_to_end(capsys: pytest.CaptureFixture[str]) -> None:
    scan_lag = _bench("scan_lag")
    args = ["--seeds", "0", "1", "--scans", "16", "--particles", "500", "--lags", "0", "0.5"]
    assert scan_lag.main([*args, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["lags"]) == {"0", "0.5"}
    for row in result["lags"].values():
        assert set(row) == {"0", "0.5"}
        for fig in row.values():
            assert fig["n"] == 2 * (16 - 5) and 0 <= fig["mean_m"] <= fig["p95_m"] <= 15
    # scans half a step late: scored where they were taken, the belief keeps up
    half = result["lags"]["0.5"]
    assert half["0.5"]["mean_m"] < half["0"]["mean_m"]
    # and the walks are the same walks for every setting: a path is fixed by its seed
    np.testing.assert_array_equal(scan_lag.path(3, 10, 1.2), scan_lag.path(3, 10, 1.2))


def test_replay_speed_runs_end_to_end() -> None:
    # A subprocess, as it is run: it times `python -m haskond replay` subprocesses itself.
    args = ["--duration", "60", "--particles", "200", "--json"]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "replay_speed.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert set(result) == {"realtime_factor"} and set(result["realtime_factor"]) == {"200"}
    assert result["realtime_factor"]["200"] > 0
