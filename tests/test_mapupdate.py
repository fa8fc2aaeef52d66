"""``haskond map update``: a radio map brought up to date from positioned scans.

Crafted cases (issue 14 §2): a new AP, a removed AP, a 10 dB change, a robot scan with a
huge covariance that must change nothing, no runaway from the robot's own wrong poses; the
message reader, the offset hook, and the command line against files and the real MongoDB
wire server (tests/realparts_mongo.py).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pymongo
import pytest
from realparts_mongo import MongoServer, mongo_db, mongo_server  # noqa: F401

from haskond.cli import main
from haskond.errors import RadioMapError
from haskond.mapstore import build_radio_map
from haskond.mapupdate import (
    PositionedScan,
    ReadStats,
    UpdateOptions,
    read_lines,
    robot_weight,
    scan_from_message,
    update_map,
)
from haskond.radiomap import RadioMap

APS = [f"02:00:00:00:00:{j:02x}" for j in range(6)]
NEW_AP = "02:00:00:00:01:00"
AP_POS_M = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0], [2.5, 2.5], [2.5, -1.0]])
GRID_M = np.array([(x, y) for x in np.arange(0.0, 6.0, 1.0) for y in np.arange(0.0, 6.0, 1.0)])
# a shift estimated from many landmarks lands within this of the true one (median of
# noisy residuals, shrunk by shift_prior_weight / total weight)
SHIFT_ATOL_DB = 0.6
# drift allowed after ten updates from scans of an unchanged world (2 dB reading noise)
RUNAWAY_TOL_DB = 1.0


def truth_rss(xy: np.ndarray, aps: np.ndarray = AP_POS_M) -> np.ndarray:
    """Log-distance RSS (dBm) of each AP at each of the (N, 2) points."""
    d = np.hypot(xy[:, None, 0] - aps[None, :, 0], xy[:, None, 1] - aps[None, :, 1])
    return -40.0 - 25.0 * np.log10(np.maximum(d, 0.5))


def base_map(n_scans: int = 12) -> RadioMap:
    """The survey: every AP heard in every scan at every landmark of the 6 x 6 m grid."""
    rss = truth_rss(GRID_M)
    count = np.full(rss.shape, n_scans)
    return RadioMap(
        GRID_M, APS, rss, std=np.full(rss.shape, 2.0), count=count, n_scans=np.full(36, n_scans)
    )


def scan(
    x: float,
    y: float,
    readings: dict[str, float],
    cov: tuple[float, float, float] | None = None,
    node: str = "n1",
) -> PositionedScan:
    return PositionedScan(node, 1000.0, x, y, 0, "lab", readings, cov)


def survey_scans(
    rng: np.random.Generator,
    per_landmark: int = 3,
    change: dict[int, float] | None = None,
    drop: Sequence[int] = (),
    add_ap: bool = False,
) -> list[PositionedScan]:
    """Exact scans at every landmark of the true field, ``change`` dB added to AP columns,
    ``drop`` columns never heard, and optionally a new AP at (4, 4) m."""
    out = []
    for xy in GRID_M:
        for _ in range(per_landmark):
            values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 2.0, len(APS))
            readings = {b: float(v) for j, (b, v) in enumerate(zip(APS, values, strict=True))}
            for j, d in (change or {}).items():
                readings[APS[j]] += d
            for j in drop:
                del readings[APS[j]]
            if add_ap:
                readings[NEW_AP] = float(truth_rss(xy[None, :], np.array([[4.0, 4.0]]))[0, 0])
            out.append(scan(float(xy[0]), float(xy[1]), readings))
    return out


def column(m: RadioMap, bssid: str) -> np.ndarray:
    return m.rss[:, m.ap_index()[bssid]]


def test_new_ap_is_learned_where_exact_scans_heard_it() -> None:
    base = base_map()
    done = update_map(base, survey_scans(np.random.default_rng(1), add_ap=True))
    assert NEW_AP not in base.bssids
    assert NEW_AP in done.radio_map.bssids
    expected = truth_rss(GRID_M, np.array([[4.0, 4.0]]))[:, 0]
    np.testing.assert_allclose(column(done.radio_map, NEW_AP), expected, atol=1e-9)
    assert [c.bssid for c in done.stats.changes if c.kind == "added"] == [NEW_AP]


def test_new_ap_from_few_robot_scans_is_not_learned() -> None:
    """A robot's uncertain scans must agree in number before a new AP enters the map."""
    base = base_map()
    readings = {**dict(zip(APS, truth_rss(GRID_M[:1])[0], strict=True)), NEW_AP: -60.0}
    done = update_map(base, [scan(0.0, 0.0, readings, cov=(0.1, 0.0, 0.1))])
    assert NEW_AP not in done.radio_map.bssids


def test_removed_ap_is_retired() -> None:
    base = base_map()
    done = update_map(base, survey_scans(np.random.default_rng(2), drop=[3]))
    assert APS[3] not in done.radio_map.bssids
    assert set(done.radio_map.bssids) == set(APS) - {APS[3]}
    assert [c.bssid for c in done.stats.changes if c.kind == "retired"] == [APS[3]]


def test_ap_silent_at_one_place_is_not_retired_everywhere() -> None:
    """One fixed node that stops hearing an AP is a local change, not a retirement."""
    base = base_map()
    readings = dict(zip(APS[:3], truth_rss(GRID_M[:1])[0][:3], strict=True))
    done = update_map(base, [scan(0.0, 0.0, readings) for _ in range(12)])
    assert APS[4] in done.radio_map.bssids
    assert np.isfinite(column(done.radio_map, APS[4])[1:]).all()


def test_10_db_change_of_one_ap_is_followed_and_the_others_stay() -> None:
    base = base_map()
    done = update_map(base, survey_scans(np.random.default_rng(3), change={2: 10.0}))
    shifted = column(done.radio_map, APS[2]) - column(base, APS[2])
    assert np.median(shifted) == pytest.approx(10.0, abs=SHIFT_ATOL_DB)
    for j in (0, 1, 3, 4, 5):
        still = column(done.radio_map, APS[j]) - column(base, APS[j])
        assert abs(np.median(still)) < SHIFT_ATOL_DB
    assert done.stats.level_shift_db == 0.0


def test_10_db_change_seen_by_robot_scans_is_followed_despite_a_wrong_pose() -> None:
    """Robot scans (small covariance) at the right places see AP 2 read 10 dB hotter; one
    scan placed at a wrong landmark cannot move that landmark beyond the cap."""
    rng = np.random.default_rng(4)
    base = base_map()
    scans = []
    for xy in np.repeat(GRID_M, 3, axis=0):
        values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 2.0, len(APS))
        values[2] += 10.0
        scans.append(scan(*xy, dict(zip(APS, map(float, values), strict=True)), (0.05, 0, 0.05)))
    wrong = {b: -30.0 for b in APS}  # what a scan next to every AP would read
    scans.append(scan(5.0, 5.0, wrong, (0.05, 0.0, 0.05)))
    o = UpdateOptions()
    done = update_map(base, scans, o)
    shifted = column(done.radio_map, APS[2]) - column(base, APS[2])
    assert np.median(shifted) == pytest.approx(10.0, abs=SHIFT_ATOL_DB)
    corner = int(np.flatnonzero((GRID_M == (5.0, 5.0)).all(axis=1))[0])
    move = np.abs(done.radio_map.rss[corner] - base.rss[corner])
    assert move.max() <= o.max_shift_db + o.max_local_move_db


def test_robot_scan_with_huge_covariance_changes_nothing() -> None:
    base = base_map()
    readings = {b: -30.0 for b in APS} | {NEW_AP: -40.0}
    huge = (1e4, 0.0, 1e4)
    done = update_map(base, [scan(2.0, 2.0, readings, huge) for _ in range(50)])
    assert done.radio_map == base
    assert done.stats.scans_weightless == 50 and done.stats.scans_robot == 0
    assert robot_weight(huge, base.median_spacing_m(), UpdateOptions()) == 0.0


def test_robot_weight_falls_with_the_covariance() -> None:
    o = UpdateOptions()
    w = [robot_weight((v, 0.0, v), 1.0, o) for v in (0.0, 0.1, 0.5, 0.9)]
    assert w[0] == o.robot_weight
    assert all(a > b for a, b in itertools.pairwise(w))


def test_no_runaway_from_the_robots_own_wrong_poses() -> None:
    """Ten updates from an unchanged world, the scans placed at the robot's estimates (0.5 m
    noise, 10 % of them at a random wrong place with a confident covariance): the map stays
    where it was."""
    rng = np.random.default_rng(5)
    truth = base_map()
    current = truth
    for _ in range(10):
        scans = []
        for _ in range(200):
            true_xy = rng.uniform(0.0, 5.0, 2)
            values = truth_rss(true_xy[None, :])[0] + rng.normal(0.0, 2.0, len(APS))
            est = true_xy + rng.normal(0.0, 0.5, 2)
            if rng.random() < 0.1:
                est = rng.uniform(0.0, 5.0, 2)
            est = np.clip(est, 0.0, 5.0)
            readings = dict(zip(APS, map(float, values), strict=True))
            scans.append(scan(float(est[0]), float(est[1]), readings, (0.25, 0.0, 0.25)))
        current = update_map(current, scans).radio_map
    assert current.bssids == truth.bssids
    drift = np.abs(current.rss - truth.rss)
    assert np.median(drift) < RUNAWAY_TOL_DB


def test_offset_hook_subtracts_the_robots_receiver_offset() -> None:
    rng = np.random.default_rng(6)
    base = base_map()
    scans = []
    for xy in GRID_M:
        values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 2.0, len(APS)) + 8.0
        scans.append(scan(*xy, dict(zip(APS, map(float, values), strict=True)), (0.05, 0, 0.05)))
    hot = update_map(base, scans)
    assert hot.stats.level_shift_db == pytest.approx(8.0, abs=SHIFT_ATOL_DB)
    fixed = update_map(base, scans, UpdateOptions(offsets_db={"n1": 8.0}))
    assert fixed.stats.level_shift_db == 0.0
    assert np.median(np.abs(fixed.radio_map.rss - base.rss)) < SHIFT_ATOL_DB


def test_scans_on_several_floors_need_a_choice() -> None:
    base = base_map()
    a = scan(0.0, 0.0, {APS[0]: -50.0})
    b = PositionedScan("n2", 1.0, 0.0, 0.0, 1, "lab", {APS[0]: -50.0})
    with pytest.raises(RadioMapError, match="choose one"):
        update_map(base, [a, b])
    done = update_map(base, [a, b], UpdateOptions(floor=1))
    assert done.stats.scans_other_place == 1


def message(**over: Any) -> dict[str, Any]:
    m: dict[str, Any] = {
        "v": 1,
        "msg_id": "m1",
        "node": "robot-1",
        "tech": "wifi",
        "t": 1000.0,
        "pos": {"x": 1.0, "y": 2.0, "floor": 0, "map": "lab", "cov": [0.1, 0.0, 0.2]},
        "readings": [
            {"mac": "02:00:00:00:00:00", "rss": -61.0, "freq": 2412, "ssid": "lab"},
            {"mac": "02:00:00:00:00:00", "rss": -55.0},
            {"mac": "not-a-mac", "rss": -50.0},
        ],
    }
    m.update(over)
    return m


def test_message_reader_keeps_the_strongest_reading_and_the_covariance() -> None:
    stats = ReadStats()
    s = scan_from_message(message(), stats)
    assert s is not None
    assert s.cov_m2 == (0.1, 0.0, 0.2) and not s.exact
    assert s.readings == {"02:00:00:00:00:00": -55.0}
    assert stats.readings_malformed == 1
    assert scan_from_message({k: v for k, v in message().items() if k != "pos"}) is None


def test_line_reader_counts_bad_lines_and_keeps_going() -> None:
    bad_cov = message(pos={"x": 0, "y": 0, "floor": 0, "map": "lab", "cov": [1, 5, 1]})
    lines = [
        json.dumps(message()),
        "{not json",
        b"\xff\xfe\n",
        json.dumps(bad_cov),
        json.dumps({k: v for k, v in message().items() if k != "pos"}),
        "",
        json.dumps(message(msg_id="m2")),
    ]
    stats = ReadStats()
    scans = read_lines(lines, stats)
    assert len(scans) == 2
    assert (stats.malformed, stats.without_pos) == (3, 1)
    assert any("line 4" in e and "covariance" in e for e in stats.errors)


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("[" * 100_000 + "]" * 100_000, "not JSON"),  # nested far beyond the decoder's stack
        ('{"v": 1, "t": ' + "9" * 5000 + "}", "not JSON"),  # an int over 4300 digits
        (json.dumps(message()).replace('"x": 1.0', '"x": 1e400'), "finite"),
        (json.dumps(message()).replace('"node": "robot-1"', '"node": "\\udc80"'), "node"),
        (json.dumps(message()).replace('"map": "lab"', '"map": "\\ud800"'), "pos.map"),
    ],
)
def test_a_hostile_line_is_one_counted_skip(line: str, reason: str) -> None:
    stats = ReadStats()
    scans = read_lines([line, json.dumps(message(msg_id="ok"))], stats)
    assert len(scans) == 1 and stats.malformed == 1
    assert len(stats.errors) == 1 and "line 1" in stats.errors[0]
    assert reason in stats.errors[0]


def write_lines(path: Path, docs: Sequence[dict[str, Any]]) -> Path:
    path.write_text("".join(json.dumps(d) + "\n" for d in docs), encoding="utf-8")
    return path


def survey_messages(rng: np.random.Generator) -> list[dict[str, Any]]:
    """KONSENS messages of :func:`survey_scans` with AP 2 hotter by 10 dB and a new AP."""
    docs = []
    for k, s in enumerate(survey_scans(rng, change={2: 10.0}, add_ap=True)):
        docs.append(
            {
                "v": 1,
                "msg_id": f"s{k}",
                "node": "survey",
                "tech": "wifi",
                "t": 1000.0 + k,
                "pos": {"x": s.x_m, "y": s.y_m, "floor": 0, "map": "lab"},
                "readings": [{"mac": b, "rss": v} for b, v in s.readings.items()],
            }
        )
    return docs


def test_cli_updates_a_map_from_scan_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = tmp_path / "base.json"
    base_map().save(base)
    scans = write_lines(tmp_path / "scans.jsonl", survey_messages(np.random.default_rng(7)))
    with scans.open("a") as f:
        f.write("garbage\n")
    out = tmp_path / "new.json"
    assert main(["map", "update", str(base), "--out", str(out), "--scans", str(scans)]) == 0
    err = capsys.readouterr().err
    assert "added 1" in err and "shifted 1" in err and "1 malformed messages" in err
    new = RadioMap.load(out)
    assert NEW_AP in new.bssids
    assert np.median(column(new, APS[2]) - column(base_map(), APS[2])) == pytest.approx(
        10.0, abs=SHIFT_ATOL_DB
    )


@pytest.mark.parametrize(
    ("args", "message_part"),
    [
        (["--scans", "missing.jsonl"], "missing.jsonl"),
        (["--scans", "scans.jsonl", "--node-offset", "robot=hot"], None),
    ],
)
def test_cli_errors_are_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    args: list[str],
    message_part: str | None,
) -> None:
    monkeypatch.chdir(tmp_path)
    base_map().save(tmp_path / "base.json")
    write_lines(tmp_path / "scans.jsonl", [])
    try:
        rc = main(["map", "update", "base.json", "--out", "new.json", *args])
    except SystemExit as exit_:  # argparse: a bad flag value is exit 2 with usage
        rc = int(exit_.code or 0)
    err = capsys.readouterr().err
    assert rc in (1, 2)
    assert "Traceback" not in err
    if message_part is not None:
        assert rc == 1
        assert err.count("\n") == 1 and message_part in err
    assert not (tmp_path / "new.json").exists()


def test_cli_bad_base_map_is_one_line_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = tmp_path / "base.json"
    base.write_text("{}", encoding="utf-8")
    scans = write_lines(tmp_path / "s.jsonl", [])
    rc = main(
        ["map", "update", str(base), "--out", str(tmp_path / "n.json"), "--scans", str(scans)]
    )
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "not a radio map" in err


@pytest.fixture
def coll(mongo_server: MongoServer, mongo_db: str) -> Iterator[Any]:  # noqa: F811
    with mongo_server.client() as client:
        yield client[mongo_db]["RFKON_MB_WiFi"]


def test_cli_updates_from_mongo_and_build_leaves_robot_scans_out(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    mongo_server: MongoServer,  # noqa: F811
    mongo_db: str,  # noqa: F811
    coll: pymongo.collection.Collection,
) -> None:
    docs = survey_messages(np.random.default_rng(8))
    for d in docs:  # stored as KONSENS does: _id from the message, received_t
        coll.insert_one({"_id": f"survey/{d['msg_id']}", "received_t": d["t"], **d})
    robot = message(msg_id="r1", t=5000.0)
    robot["pos"] = {"x": 2.2, "y": 2.7, "floor": 0, "map": "lab", "cov": [0.04, 0.0, 0.04]}
    coll.insert_one({"_id": "robot-1/r1", **robot})
    base = tmp_path / "base.json"
    base_map().save(base)
    out = tmp_path / "new.json"
    argv = ["map", "update", str(base), "--out", str(out), "--mongo", mongo_server.uri]
    assert main([*argv, "--db", mongo_db]) == 0
    err = capsys.readouterr().err
    assert f"used {len(docs)} exact and 1 robot scans" in err
    assert NEW_AP in RadioMap.load(out).bssids
    assert main([*argv, "--db", mongo_db, "--since", "4000"]) == 0
    assert "used 0 exact and 1 robot scans" in capsys.readouterr().err
    # a build makes landmarks of surveyed positions only, not of the robot's estimate
    built = build_radio_map(mongo_server.uri, mongo_db)
    assert built.radio_map.n_landmarks == len(GRID_M)
    assert built.stats.messages_estimated_pos == 1


def test_a_few_fixed_nodes_shift_levels_but_do_not_rewrite_their_landmarks() -> None:
    """Two nodes (2 of 36 landmarks): a new AP they hear is not added (it would pull every
    scan to them), their landmarks' values and rates stay those of the map, and an AP both
    see 12 dB weaker (a drift alarm) is shifted across the whole map."""
    rng = np.random.default_rng(9)
    base = base_map()
    scans = []
    for xy in (GRID_M[0], GRID_M[-1]):
        for _ in range(12):
            values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 2.0, len(APS))
            values[1] -= 12.0
            readings = {**dict(zip(APS, map(float, values), strict=True)), NEW_AP: -60.0}
            del readings[APS[5]]
            scans.append(scan(float(xy[0]), float(xy[1]), readings))
    done = update_map(base, scans)
    new = done.radio_map
    assert NEW_AP not in new.bssids and APS[5] in new.bssids
    assert np.array_equal(new.count, base.count) and np.array_equal(new.n_scans, base.n_scans)
    shifted = column(new, APS[1]) - column(base, APS[1])
    np.testing.assert_allclose(shifted, shifted[0])  # one shift for the whole column
    assert shifted[0] == pytest.approx(-12.0, abs=1.5)
    for j in (0, 2, 3, 4):
        np.testing.assert_allclose(column(new, APS[j]), column(base, APS[j]))


def test_fixed_nodes_in_a_robot_update_do_not_make_their_landmarks_fresher() -> None:
    """Nodes at 2 landmarks with a robot's walk over all of them: the nodes' readings (their
    landmarks read 6 dB hotter than the map, locally) do not overwrite those landmarks."""
    rng = np.random.default_rng(10)
    base = base_map()
    corners = (0, len(GRID_M) - 1)
    scans = []
    for i in corners:
        for _ in range(12):
            values = truth_rss(GRID_M[i][None, :])[0] + 6.0 + rng.normal(0.0, 1.0, len(APS))
            scans.append(scan(*GRID_M[i], dict(zip(APS, map(float, values), strict=True))))
    for xy in np.repeat(GRID_M, 3, axis=0):
        values = truth_rss(xy[None, :])[0] + rng.normal(0.0, 2.0, len(APS))
        scans.append(scan(*xy, dict(zip(APS, map(float, values), strict=True)), (0.05, 0, 0.05)))
    new = update_map(base, scans).radio_map
    for i in corners:
        assert np.max(np.abs(new.rss[i] - base.rss[i])) < 2.0
