"""Radio map: validation, file formats, builders and the exact nearest-landmark lookup."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from haskond.errors import RadioMapError
from haskond.radiomap import RadioMap, Raster

A, B, C = "02:00:00:00:00:0a", "02:00:00:00:00:0b", "02:00:00:00:00:0c"


def small_map(**kw: object) -> RadioMap:
    pos = [[0.0, 0.0], [2.0, 0.0], [0.0, 3.0]]
    rss = [[-40.0, np.nan], [-50.5, -70.0], [-60.0, -80.25]]
    return RadioMap(pos, ["AA:BB:CC:00:00:01", "aa:bb:cc:00:00:02"], rss, **kw)  # type: ignore[arg-type]


def test_basic_properties_and_defaults() -> None:
    m = small_map()
    assert m.n_landmarks == 3 and m.n_aps == 2
    assert m.bssids == ("aa:bb:cc:00:00:01", "aa:bb:cc:00:00:02")  # normalised
    assert m.bounds == (-1.0, -1.0, 3.0, 4.0)  # landmarks +- 1 m
    assert np.isnan(m.rss[0, 1])
    with pytest.raises(ValueError):
        m.rss[0, 0] = 1.0  # read-only


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"positions": np.zeros((3, 3))}, "L x 2"),
        ({"positions": np.zeros((0, 2)), "rss": np.zeros((0, 2))}, "at least one landmark"),
        ({"positions": [[0, 0], [1, math.nan], [2, 2]]}, "finite"),
        ({"bssids": [A, A.upper()]}, f"duplicate BSSIDs: {A}"),
        ({"rss": np.zeros((3, 3))}, "3 x 2"),
        ({"rss": [[-40, -50], [-50, 3.0], [-60, -60]]}, "outside -120..0"),
        ({"rss": [[-40, -50], [-50, -121], [-60, -60]]}, f"landmark 1, AP {B}"),
        ({"std": np.zeros((2, 2))}, "shape of rss"),
        ({"std": -np.ones((3, 2))}, "negative"),
        ({"count": [[1, 2], [3, 4], [5, 0.5]]}, "whole numbers"),
        ({"bounds": (0, 0, 1, 1)}, "outside the bounds"),
        ({"bounds": (0, 0, 0, 1)}, "non-empty"),
        ({"n_scans": [1, 2]}, "one number per landmark"),
        ({"n_scans": [1, 0, 2]}, "whole numbers >= 1"),
        ({"n_scans": [1, 1.5, 2]}, "whole numbers >= 1"),
        (
            {"count": [[1, 1], [3, 1], [1, 1]], "n_scans": [2, 2, 2]},
            f"count 3 at landmark 1, AP {A} exceeds the 2 scans",
        ),
        ({"count": [[1, 1], [0, 1], [1, 1]], "n_scans": [2, 2, 2]}, "detection count of 0"),
    ],
)
def test_validation_names_the_problem(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {
        "positions": [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]],
        "bssids": [A, B],
        "rss": [[-40.0, -50.0], [-50.0, -60.0], [-60.0, -70.0]],
    }
    args.update(kwargs)
    with pytest.raises(RadioMapError, match=message):
        RadioMap(**args)  # type: ignore[arg-type]


def test_json_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 20, (30, 2))
    rss = rng.uniform(-100, -30, (30, 4))
    rss[rng.random(rss.shape) < 0.2] = np.nan
    std = np.where(np.isnan(rss), np.nan, rng.uniform(0, 6, rss.shape))
    count = np.where(np.isnan(rss), 0, rng.integers(1, 20, rss.shape))
    m = RadioMap(pos, [f"02:00:00:00:00:{i:02x}" for i in range(4)], rss, std, count)
    path = tmp_path / "map.json"
    m.save(path)
    back = RadioMap.load(path)
    assert back == m
    assert back.bounds == m.bounds
    assert np.array_equal(back.positions, m.positions)  # bit for bit
    doc = json.loads(path.read_text())
    assert doc["format"] == "rfkon-radiomap" and doc["version"] == 2
    assert doc["landmarks"][0]["rss"].count(None) == int(np.isnan(rss[0]).sum())


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("not json", "not valid JSON"),
        ("[]", "JSON object"),
        ('{"format": "x"}', "not a radio map"),
        ('{"format": "rfkon-radiomap", "version": 9}', "unsupported radio map version"),
        ('{"format": "rfkon-radiomap", "version": 1, "bssids": [], "landmarks": []}', "at least"),
        (
            '{"format": "rfkon-radiomap", "version": 1, "bssids": ["a"],'
            ' "landmarks": [{"x": 0, "y": 0, "rss": [-40, -50]}]}',
            "list of 1 values",
        ),
        (
            '{"format": "rfkon-radiomap", "version": 1, "bssids": ["a"],'
            ' "landmarks": [{"y": 0, "rss": [-40]}]}',
            "landmark 0 is malformed",
        ),
    ],
)
def test_malformed_files_raise_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(RadioMapError, match=message) as info:
        RadioMap.load(path)
    assert str(path) in str(info.value)


def test_missing_file_is_a_radio_map_error(tmp_path: Path) -> None:
    with pytest.raises(RadioMapError, match="cannot read"):
        RadioMap.load(tmp_path / "nope.json")


def test_from_samples_groups_positions_and_drops_unheard_aps() -> None:
    pos = [[0, 0], [0, 0], [0, 0], [5, 5], [5, 5]]
    rss = [
        [-40, np.nan, np.nan],
        [-42, -70, np.nan],
        [-44, np.nan, np.nan],
        [np.nan, -80, np.nan],
        [-60, -82, np.nan],
    ]
    m = RadioMap.from_samples(pos, [A, B, C], rss)
    assert m.bssids == (A, B)  # C never detected
    assert np.array_equal(m.positions, [[0, 0], [5, 5]])
    assert m.rss[0, 0] == pytest.approx(-42.0)
    assert m.std is not None and m.std[0, 0] == pytest.approx(math.sqrt(8 / 3))
    assert m.count is not None and m.count.tolist() == [[3, 1], [1, 2]]
    assert m.rss[1, 1] == pytest.approx(-81.0)
    assert m.n_scans is not None and m.n_scans.tolist() == [3, 2]
    rate = m.detection_rate()
    assert rate is not None and rate.tolist() == [[1.0, 1 / 3], [0.5, 1.0]]


def test_version_2_round_trip_keeps_scans_and_version_1_still_loads(tmp_path: Path) -> None:
    m = RadioMap.from_samples(
        [[0, 0], [0, 0], [4, 0]], [A, B], [[-40, np.nan], [-41, -70], [-60, -65]]
    )
    path = tmp_path / "v2.json"
    m.save(path)
    doc = json.loads(path.read_text())
    assert [lm["n_scans"] for lm in doc["landmarks"]] == [2, 1]
    assert RadioMap.load(path) == m
    doc["version"] = 1  # a version-1 file has no n_scans: the field is not read
    path.write_text(json.dumps(doc))
    old = RadioMap.load(path)
    assert old.n_scans is None and old.detection_rate() is None
    assert np.array_equal(old.count, m.count)  # type: ignore[arg-type]
    doc["version"] = 2
    del doc["landmarks"][0]["n_scans"]
    path.write_text(json.dumps(doc))
    with pytest.raises(RadioMapError, match="'n_scans' must be given for every landmark"):
        RadioMap.load(path)


def test_csv_with_scan_column_counts_scans_and_misses() -> None:
    text = (
        "x_m,y_m,bssid,rss_dbm,scan\n"
        "0,0,aa:00:00:00:00:01,-40,s1\n"
        "0,0,aa:00:00:00:00:02,-70,s1\n"
        "0,0,aa:00:00:00:00:01,-44,s2\n"
        "0,0,aa:00:00:00:00:01,-42,s3\n"
        "3,0,aa:00:00:00:00:02,-60,s1\n"
    )
    m = RadioMap.from_csv_text(text)
    assert m.n_scans is not None and m.n_scans.tolist() == [3, 1]
    assert m.count is not None and m.count.tolist() == [[3, 1], [0, 1]]
    assert m.rss[0, 0] == pytest.approx(-42.0)
    with pytest.raises(RadioMapError, match="read twice in scan 's1'"):
        RadioMap.from_csv_text(text + "0,0,aa:00:00:00:00:02,-71,s1\n")
    plain = RadioMap.from_csv_text(text.replace(",scan", ",note"))
    assert plain.n_scans is None  # without scan ids the number of scans is unknown


def test_csv_import() -> None:
    text = (
        "x_m,y_m,bssid,rss_dbm,note\n"
        "0,0,AA:00:00:00:00:01,-40,x\n0,0,aa-00-00-00-00-01,-44,\n"
        "3,1,aa:00:00:00:00:02,-70,\n3,1,aa:00:00:00:00:01,-60,\n"
    )
    m = RadioMap.from_csv_text(text)
    assert m.bssids == ("aa:00:00:00:00:01", "aa:00:00:00:00:02")  # normalised
    assert m.rss[0].tolist()[0] == -42.0 and math.isnan(m.rss[0, 1])
    assert m.rss[1].tolist() == [-60.0, -70.0]
    with pytest.raises(RadioMapError, match="columns"):
        RadioMap.from_csv_text("x,y\n1,2\n")
    with pytest.raises(RadioMapError, match="CSV line 3"):
        RadioMap.from_csv_text(f"x_m,y_m,bssid,rss_dbm\n0,0,{A},-40\n0,zero,{A},-40\n")


def test_raster_cells_cover_the_bounds() -> None:
    r = Raster((0.0, 0.0, 10.0, 5.0), 1.0)
    # at least half a cell beyond the far edges: the far edge needs no clipping
    assert (r.nx, r.ny) == (11, 6)
    cells = r.cell_of([0.0, 9.999, 10.0, 0.5], [0.0, 4.999, 5.0, 1.5])
    assert cells.tolist() == [0, 4 * 11 + 9, 5 * 11 + 10, 11]
    odd = Raster((0.0, 0.0, 1.0, 1.0), 0.3)  # 1.0 / 0.3 = 3.33: four cells reach 1.2 m
    assert odd.nx * odd.cell_m >= 1.0 + odd.cell_m / 2 - 1e-12


def brute_nearest(pos: np.ndarray, pts: np.ndarray) -> np.ndarray:
    d = np.hypot(pts[:, None, 0] - pos[None, :, 0], pts[:, None, 1] - pos[None, :, 1])
    return np.argmin(d, axis=1)


@given(
    seed=st.integers(0, 2**32 - 1),
    n_landmarks=st.integers(1, 60),
    layout=st.sampled_from(["random", "grid", "clustered"]),
)
def test_nearest_lookup_equals_brute_force(seed: int, n_landmarks: int, layout: str) -> None:
    rng = np.random.default_rng(seed)
    if layout == "grid":
        side = max(1, int(math.sqrt(n_landmarks)))
        g = np.arange(side) * 1.2
        pos = np.column_stack([a.ravel() for a in np.meshgrid(g, g)])
    elif layout == "clustered":
        pos = rng.normal(5, 0.3, (n_landmarks, 2))
    else:
        pos = rng.uniform(0, 30, (n_landmarks, 2))
    m = RadioMap(pos, [A], np.full((pos.shape[0], 1), -50.0))
    x0, y0, x1, y1 = m.bounds
    pts = np.column_stack([rng.uniform(x0 - 2, x1 + 2, 2000), rng.uniform(y0 - 2, y1 + 2, 2000)])
    got = m.nearest_landmark(pts)
    want = brute_nearest(m.positions, pts)
    d_got = np.hypot(*(pts - m.positions[got]).T)
    d_want = np.hypot(*(pts - m.positions[want]).T)
    # identical except where two landmarks are equally near (ties)
    assert np.allclose(d_got, d_want, rtol=0, atol=1e-9)
    assert np.mean(got == want) > 0.99 or layout == "grid"


def test_nearest_index_is_o1_candidates() -> None:
    g = np.arange(21) * 0.5
    pos = np.column_stack([a.ravel() for a in np.meshgrid(g, g)])
    m = RadioMap(pos, [A], np.full((441, 1), -50.0))
    # a handful of candidates per cell, not all 441 landmarks
    assert m.nearest_index.k <= 9


# --------------------------------------------------------------------------- bad input


def test_negative_count_is_refused() -> None:
    """A negative detection count (the check was untested: a mutation removing it passed)."""
    with pytest.raises(RadioMapError, match="count must hold non-negative whole numbers"):
        small_map(count=[[1, 0], [-1, 2], [3, 1]])
    assert small_map(count=[[1, 0], [0, 2], [3, 1]]).count is not None


def test_duplicate_landmark_positions_are_refused(tmp_path: Path) -> None:
    """Before: two landmarks at one position loaded silently."""
    with pytest.raises(RadioMapError, match=r"landmarks 0 and 2 are both at \(1, 2\) m"):
        RadioMap([[1, 2], [3, 4], [1, 2]], [A], [[-40.0], [-50.0], [-60.0]])
    doc = small_map().to_dict()
    doc["landmarks"][2].update(x=2.0, y=0.0)
    path = tmp_path / "dup.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(RadioMapError, match=r"dup\.json: landmarks 1 and 2 are both at \(2, 0\)"):
        RadioMap.load(path)


@pytest.mark.parametrize("bssid", ["ap1", "aa:bb:cc:dd:ee", "aa:bb:cc:dd:ee:fg", "aabbccddeeff"])
def test_a_bssid_that_is_not_a_mac_is_refused(tmp_path: Path, bssid: str) -> None:
    """Before: any string loaded as a BSSID (and never matched a scan)."""
    with pytest.raises(RadioMapError, match="is not a MAC address"):
        RadioMap([[0, 0]], [bssid], [[-40.0]])
    doc = small_map().to_dict()
    doc["bssids"][1] = bssid
    path = tmp_path / "nonmac.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(RadioMapError, match=f"nonmac.json: BSSID '{bssid}' is not a MAC"):
        RadioMap.load(path)


HEAD = "x_m,y_m,bssid,rss_dbm,scan\n"
ROW = f"0,0,{A},-40,s1\n"


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ("0,0\n", "CSV line 3: too few fields: 2 of 5, no bssid, rss_dbm, scan"),
        (f"0,0,{A}\n", "CSV line 3: too few fields: 3 of 5, no rss_dbm, scan"),
        (f"0,0,{A},loud,s2\n", "CSV line 3: rss_dbm: 'loud' is not a number"),
        (f"nan,0,{A},-40,s2\n", "CSV line 3: x_m: 'nan' is not a finite number"),
        (f"0,0,{A},-140,s2\n", "CSV line 3: rss_dbm -140 is outside -120..0 dBm"),
        (
            "0,0,ap-one,-40,s2\n",
            "CSV line 3: bssid 'ap-one' is not a MAC address (aa:bb:cc:dd:ee:ff)",
        ),
        ("0,0,,-40,s2\n", "CSV line 3: empty bssid"),
        (f"0,0,{A},-40,\n", "CSV line 3: empty scan"),
        (
            f"\n\n0,0,{A},-41,s1\n",
            "CSV line 5: AP 02:00:00:00:00:0a read twice in scan 's1' at (0.0, 0.0)",
        ),
    ],
)
def test_csv_errors_name_the_line(rows: str, message: str) -> None:
    """Before: a short row gave "float() argument must be ... not 'NoneType'"; line numbers
    were off after blank lines."""
    with pytest.raises(RadioMapError) as err:
        RadioMap.from_csv_text(HEAD + ROW + rows)
    assert str(err.value) == message


def test_map_import_command(run_haskond: object, tmp_path: Path) -> None:
    """``haskond map import CSV --out MAP``: a CSV survey becomes a map without Python."""
    survey = tmp_path / "survey.csv"
    survey.write_text(HEAD + ROW + f"0,0,{B},-70,s1\n0,0,{A},-44,s2\n3,1,{B},-60,s1\n")
    out = tmp_path / "map.json"
    proc = run_haskond("map", "import", str(survey), "--out", str(out))  # type: ignore[operator]
    assert proc.returncode == 0, proc.stderr
    assert "2 landmarks, 2 APs, 3 scans" in proc.stderr
    assert RadioMap.load(out) == RadioMap.from_csv(survey)
    survey.write_text(HEAD + ROW + "0,0\n")
    bad = run_haskond("map", "import", str(survey), "--out", str(out))  # type: ignore[operator]
    assert bad.returncode == 1
    assert bad.stderr.strip() == (
        f"haskond map import: error: {survey}: CSV line 3: too few fields: 2 of 5, "
        "no bssid, rss_dbm, scan"
    )
