"""Radio maps built in MongoDB's aggregation pipeline (haskond.mapstore / haskond.mapbuild).

Real pymongo against a real wire server (MONGODB_URI, else nx-27017; tests/realparts_mongo.py);
documents of the fixed KONSENS schema are inserted directly.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pymongo
import pytest
from realparts_mongo import MongoServer, free_port, mongo_db, mongo_server  # noqa: F401

from haskond.cli import main
from haskond.errors import MapStoreError, RadioMapError
from haskond.mapbuild import MapQuery, build_pipeline
from haskond.mapstore import build_radio_map, load_radio_map, redact_uri
from haskond.radiomap import RadioMap

COLL = "RFKON_MB_WiFi"
# $avg / $stdDevPop on the server and numpy's sums differ in summation order only
RSS_ATOL_DB = 1e-9


def doc(
    msg_id: str,
    readings: dict[str, float],
    *,
    pos: tuple[float, float] | None = (0.0, 0.0),
    floor: int = 0,
    map_id: str = "lab",
    t: float = 1000.0,
) -> dict[str, Any]:
    """A stored KONSENS document (mongo_schema: one per accepted message)."""
    d: dict[str, Any] = {
        "_id": msg_id,
        "v": 1,
        "node": "n1",
        "tech": "wifi",
        "t": t,
        "received_t": t + 0.5,
        "n_readings": len(readings),
        "readings": [
            {"mac": mac, "rss": rss, "freq": 2412, "ssid": "lab"} for mac, rss in readings.items()
        ],
    }
    if pos is not None:
        d["pos"] = {"x": pos[0], "y": pos[1], "floor": floor, "map": map_id}
    return d


@pytest.fixture
def coll(mongo_server: MongoServer, mongo_db: str) -> Iterator[pymongo.collection.Collection]:  # noqa: F811
    with mongo_server.client() as client:
        yield client[mongo_db][COLL]


def survey(seed: int, n_landmarks: int = 6, n_aps: int = 5, scans: int = 7) -> tuple:
    """Random scans: positions (S, 2), bssids, rss (S, A) with NaN for misses."""
    rng = np.random.default_rng(seed)
    spots = np.round(rng.uniform(0, 10, size=(n_landmarks, 2)), 2)
    bssids = [f"02:00:00:00:00:{j:02x}" for j in range(n_aps)]
    base = rng.uniform(-90, -35, size=(n_landmarks, n_aps))
    rows, pos = [], []
    for i in range(n_landmarks):
        for _ in range(int(rng.integers(1, scans + 1))):
            r = np.round(base[i] + rng.normal(0, 3, n_aps), 1)
            r[rng.random(n_aps) < 0.25] = np.nan
            rows.append(np.clip(r, -120, 0))
            pos.append(spots[i])
    return np.array(pos), bssids, np.array(rows)


def insert_survey(
    coll: Any, pos: np.ndarray, bssids: list[str], rss: np.ndarray, **kw: Any
) -> None:
    docs = []
    for s, (p, r) in enumerate(zip(pos, rss, strict=True)):
        readings = {b: float(v) for b, v in zip(bssids, r, strict=True) if not np.isnan(v)}
        docs.append(doc(f"s{s}-{kw.get('map_id', 'lab')}-{kw.get('floor', 0)}", readings,
                        pos=(float(p[0]), float(p[1])), **kw))  # fmt: skip
    coll.insert_many(docs)


def assert_maps_match(got: RadioMap, want: RadioMap) -> None:
    assert got.bssids == want.bssids
    np.testing.assert_array_equal(got.positions, want.positions)
    np.testing.assert_allclose(got.rss, want.rss, atol=RSS_ATOL_DB, equal_nan=True)
    assert got.std is not None and want.std is not None
    np.testing.assert_allclose(got.std, want.std, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(got.count, want.count)
    np.testing.assert_array_equal(got.n_scans, want.n_scans)
    assert got.bounds == want.bounds


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_build_equals_from_samples(mongo_server: MongoServer, coll: Any, seed: int) -> None:  # noqa: F811
    pos, bssids, rss = survey(seed)
    insert_survey(coll, pos, bssids, rss)
    got = load_radio_map(mongo_server.uri, coll.database.name)
    assert_maps_match(got, RadioMap.from_samples(pos, bssids, rss))


def test_n_scans_counts_scans_that_heard_nothing(mongo_server: MongoServer, coll: Any) -> None:  # noqa: F811
    coll.insert_many(
        [
            doc("a", {"02:00:00:00:00:01": -50.0}, pos=(1, 1)),
            doc("b", {}, pos=(1, 1)),  # a scan that heard nothing is still a scan
            doc("c", {"02:00:00:00:00:01": -54.0, "02:00:00:00:00:02": -70.0}, pos=(1, 1)),
            doc("d", {"02:00:00:00:00:02": -80.0}, pos=(4, 1)),
        ]
    )
    m = load_radio_map(mongo_server.uri, coll.database.name)
    np.testing.assert_array_equal(m.n_scans, [3, 1])
    np.testing.assert_array_equal(m.count, [[2, 1], [0, 1]])
    np.testing.assert_allclose(m.rss[0], [-52.0, -70.0])
    np.testing.assert_allclose(m.std[0], [2.0, 0.0])  # one sample: std 0 (ddof 0)
    assert m.detection_rate()[0, 0] == pytest.approx(2 / 3)


def test_document_without_pos_and_malformed_input_ignored(
    mongo_server: MongoServer,  # noqa: F811
    coll: Any,
) -> None:
    good = [
        doc("a", {"02:00:00:00:00:01": -50.0}, pos=(1, 1)),
        doc("b", {"02:00:00:00:00:01": -56.0}, pos=(1.0, 1)),  # 1 and 1.0: one landmark
    ]
    coll.insert_many(good)
    clean = build_radio_map(mongo_server.uri, coll.database.name)
    no_pos = doc("c", {"02:00:00:00:00:01": -10.0, "02:00:00:00:00:09": -20.0}, pos=None)
    bad_pos = doc("d", {"02:00:00:00:00:01": -10.0})
    bad_pos["pos"]["x"] = "one"
    bad_readings = doc("e", {}, pos=(1, 1))
    bad_readings["readings"] = [
        {"mac": "02:00:00:00:00:01", "rss": "loud"},
        {"mac": 7, "rss": -40.0},
        {"mac": "02:00:00:00:00:01", "rss": 12.0},  # above 0 dBm
    ]
    coll.insert_many([no_pos, bad_pos, bad_readings])
    built = build_radio_map(mongo_server.uri, coll.database.name)
    m = built.radio_map
    assert m.bssids == ("02:00:00:00:00:01",)
    np.testing.assert_allclose(m.rss, clean.radio_map.rss)
    np.testing.assert_array_equal(m.count, [[2]])
    np.testing.assert_array_equal(m.n_scans, [3])  # the bad-readings message is still a scan
    s = built.stats
    assert (s.messages_without_pos, s.messages_malformed_pos, s.readings_malformed) == (1, 1, 3)
    assert clean.stats.readings_malformed == 0


def test_repeated_and_mixed_case_mac_in_one_scan_counts_once(
    mongo_server: MongoServer,  # noqa: F811
    coll: Any,
) -> None:
    d = doc("a", {"02:00:00:00:00:01": -60.0}, pos=(2, 2))
    d["readings"].append({"mac": "02:00:00:00:00:01", "rss": -50.0})
    d["readings"].append({"mac": " 02:00:00:00:00:0A", "rss": -70.0})
    coll.insert_many([d, doc("b", {"02:00:00:00:00:01": -54.0}, pos=(2, 2))])
    built = build_radio_map(mongo_server.uri, coll.database.name)
    m = built.radio_map
    assert m.bssids == ("02:00:00:00:00:01", "02:00:00:00:00:0a")
    np.testing.assert_array_equal(m.count, [[2, 1]])
    np.testing.assert_allclose(m.rss, [[-52.0, -70.0]])  # the strongest of the repeat
    assert built.stats.readings_repeated == 1


def test_since_floor_and_map_filters(mongo_server: MongoServer, coll: Any) -> None:  # noqa: F811
    ap = "02:00:00:00:00:01"
    coll.insert_many(
        [
            doc("old", {ap: -90.0}, pos=(1, 1), t=100.0),
            doc("new", {ap: -50.0}, pos=(1, 1), t=200.0),
            doc("f1", {ap: -60.0}, pos=(1, 1), floor=1, t=300.0),
            doc("m2", {ap: -70.0}, pos=(1, 1), map_id="hall", t=300.0),
        ]
    )
    uri, db = mongo_server.uri, coll.database.name
    with pytest.raises(RadioMapError, match="2 maps: map 'hall' \\(1 scans\\), map 'lab'"):
        load_radio_map(uri, db)
    m = load_radio_map(uri, db, floor=0, map_id="lab")
    assert m.rss[0, 0] == pytest.approx(-70.0) and m.n_scans[0] == 2
    m = load_radio_map(uri, db, floor=0, map_id="lab", since=150.0)
    assert m.rss[0, 0] == pytest.approx(-50.0) and m.n_scans[0] == 1
    assert load_radio_map(uri, db, floor=1).rss[0, 0] == pytest.approx(-60.0)
    assert load_radio_map(uri, db, map_id="hall").rss[0, 0] == pytest.approx(-70.0)
    with pytest.raises(RadioMapError, match="no positioned message"):
        load_radio_map(uri, db, floor=0, map_id="lab", since=1e9)


def test_min_samples_drops_landmarks_with_fewer_scans(mongo_server: MongoServer, coll: Any) -> None:  # noqa: F811
    ap, ap2 = "02:00:00:00:00:01", "02:00:00:00:00:02"
    docs = [doc(f"a{k}", {ap: -50.0 - k}, pos=(0, 0)) for k in range(3)]
    docs += [doc(f"b{k}", {ap: -60.0, ap2: -70.0}, pos=(3, 0)) for k in range(2)]
    coll.insert_many(docs)
    uri, db = mongo_server.uri, coll.database.name
    assert load_radio_map(uri, db, min_samples=2).n_landmarks == 2
    built = build_radio_map(uri, db, min_samples=3)
    assert built.radio_map.n_landmarks == 1
    assert built.radio_map.bssids == (ap,)  # ap2 was heard only at the dropped landmark
    assert (built.stats.landmarks_dropped, built.stats.scans_dropped) == (1, 2)
    with pytest.raises(RadioMapError, match="no landmark has at least 4 scans"):
        load_radio_map(uri, db, min_samples=4)
    with pytest.raises(RadioMapError, match="min_samples must be >= 1"):
        MapQuery(min_samples=0)


def test_pipeline_groups_on_scalar_keys_only() -> None:
    """nx-27017's $group gap: a document _id is not evaluated; every key must be a string."""
    groups = [s["$group"] for s in build_pipeline(MapQuery(floor=1)) if "$group" in s]
    assert len(groups) == 2
    for g in groups:
        assert set(g["_id"]) == {"$concat"}


def test_the_group_gap_is_real_on_nx(mongo_server: MongoServer, coll: Any) -> None:  # noqa: F811
    """What the scalar keys avoid: nx-27017 returns a document _id expression as it is."""
    if not mongo_server.restartable:
        pytest.skip("documents nx-27017's behaviour; MONGODB_URI names another server")
    coll.insert_many([doc("a", {"02:00:00:00:00:01": -50.0}, pos=(1, 1)),
                      doc("b", {"02:00:00:00:00:01": -52.0}, pos=(2, 1))])  # fmt: skip
    rows = list(coll.aggregate([{"$group": {"_id": {"x": "$pos.x"}, "n": {"$sum": 1}}}]))
    if len(rows) == 2:
        pytest.skip("this nx-27017 evaluates a document _id: the gap is closed upstream")
    assert rows == [{"_id": {"x": "$pos.x"}, "n": 2}]  # one group holding both documents


def test_unreachable_server_is_a_clear_error() -> None:
    uri = f"mongodb://127.0.0.1:{free_port()}"
    with pytest.raises(MapStoreError, match=r"cannot reach MongoDB at mongodb://127\.0\.0\.1"):
        build_radio_map(uri, timeout_s=0.3)


def test_redact_uri() -> None:
    assert redact_uri("mongodb://rfkon:s3cret@db:27017/x") == "mongodb://rfkon:***@db:27017/x"
    assert redact_uri("mongodb://127.0.0.1:27017") == "mongodb://127.0.0.1:27017"


# -- the command line ------------------------------------------------------------------------


def test_cli_map_build_writes_the_map(
    mongo_server: MongoServer,  # noqa: F811
    coll: Any,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    pos, bssids, rss = survey(5)
    insert_survey(coll, pos, bssids, rss, floor=2, map_id="lab")
    out = tmp_path / "map.json"
    argv = ["map", "build", "--mongo", mongo_server.uri, "--db", coll.database.name]
    assert main([*argv, "--floor", "2", "--since", "1970-01-01T00:00:00", "--out", str(out)]) == 0
    assert_maps_match(RadioMap.load(out), RadioMap.from_samples(pos, bssids, rss))
    assert "6 landmarks, 5 APs" in capsys.readouterr().err
    assert main([*argv, "--floor", "3", "--out", str(tmp_path / "none.json")]) == 1
    assert "no positioned message" in capsys.readouterr().err
    assert not (tmp_path / "none.json").exists()


def test_cli_map_build_unreachable_exits_1(tmp_path: Path) -> None:
    """Through the console entry point in a subprocess: one error line, exit status 1."""
    uri = f"mongodb://u:pw@127.0.0.1:{free_port()}/?serverSelectionTimeoutMS=300"
    proc = subprocess.run(
        [sys.executable, "-m", "haskond", "map", "build", "--mongo", uri, "--out",
         str(tmp_path / "m.json")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1
    assert "haskond map build: error: cannot reach MongoDB" in proc.stderr
    assert ":pw@" not in proc.stderr and "u:***@" in proc.stderr
    assert not (tmp_path / "m.json").exists()


def test_build_without_floor_takes_every_floor_of_the_site(
    mongo_server: MongoServer,  # noqa: F811
    coll: Any,
    tmp_path: Path,
) -> None:
    pos5, bssids, rss5 = survey(6)
    pos6, _, rss6 = survey(7)
    pos6[: len(pos5) // 2] = pos5[: len(pos5) // 2]  # some places surveyed on both floors
    insert_survey(coll, pos5, bssids, rss5, floor=5, map_id="lab")
    insert_survey(coll, pos6, bssids, rss6, floor=6, map_id="lab")
    uri, db = mongo_server.uri, coll.database.name
    got = load_radio_map(uri, db)
    want = RadioMap.from_samples(
        np.concatenate([pos5, pos6]),
        bssids,
        np.concatenate([rss5, rss6]),
        floors=[5] * len(pos5) + [6] * len(pos6),
    )
    assert_maps_match(got, want)
    np.testing.assert_array_equal(got.floors, want.floors)
    assert got.floor_ids == (5, 6)
    one = load_radio_map(uri, db, floor=6)  # one floor asked for: a map without floors
    assert one.floors is None
    assert_maps_match(one, RadioMap.from_samples(pos6, bssids, rss6))
    out = tmp_path / "building.json"
    argv = ["map", "build", "--mongo", uri, "--db", db, "--out", str(out)]
    assert main(argv) == 0
    assert RadioMap.load(out).floor_ids == (5, 6)
