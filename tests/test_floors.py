"""Several floors in one radio map (issue 16 §3): the map's floor data model and JSON,
the filter's per-particle floor (scoring, floor switches, estimate, resets, recovery), the
pose and its message. A map without floors keeps its old code path (goldens elsewhere)."""

from __future__ import annotations

import functools
import json
import math
from typing import Any

import numpy as np
import pytest

from haskond.cli_listen import _format_pose
from haskond.errors import RadioMapError
from haskond.filter import ParticleFilter
from haskond.measurement import FloorMeasurementModel, MeasurementModel, MeasurementOptions
from haskond.messages import Health, pose_message
from haskond.pose import Pose
from haskond.radiomap import RadioMap, Transition

SIGMA_DBM = 4.0

# -- a tiny two-floor map for hand-computed scores ----------------------------------------
#   floor 5: (0, 0) A -50, B -70 ; (2, 0) A -60, B -60
#   floor 6: (0, 0) A -80, B --- ; (2, 0) A -75, B -40


def tiny_map(**kw: Any) -> RadioMap:
    pos = [(0.0, 0.0), (2.0, 0.0), (0.0, 0.0), (2.0, 0.0)]
    rss = [[-50.0, -70.0], [-60.0, -60.0], [-80.0, np.nan], [-75.0, -40.0]]
    return RadioMap(pos, ["aa:00:00:00:00:01", "aa:00:00:00:00:02"], rss, floors=[5, 5, 6, 6], **kw)


def gaussian_ll(z: list[float], mu: list[float]) -> float:
    return sum(
        -((a - b) ** 2) / (2 * SIGMA_DBM**2) - math.log(SIGMA_DBM)
        for a, b in zip(z, mu, strict=True)
    )


def test_a_particle_is_scored_against_its_own_floors_landmarks_only() -> None:
    opts = MeasurementOptions(
        model="nearest",
        likelihood="gaussian",
        use_map_std=False,
        sigma_dbm=SIGMA_DBM,
        missing="ignore",
        temper=1.0,
    )
    model = FloorMeasurementModel(tiny_map(), 4, opts)
    # two particles near (0, 0) and two near (2, 0); one of each on floor 5, one on 6
    xy = np.array([[0.1, 0.2, 1.9, 2.1], [0.0, 0.1, 0.0, -0.1]], np.float32)
    floor_index = np.array([0, 1, 0, 1], np.intp)  # 5, 6, 5, 6
    model.units_of(xy)
    model.set_scan_all([0, 1], [-52.0, -68.0])
    out = np.empty(4 + model.n_probes, np.float32)
    ll = model.loglik(2, out, floor_index)
    want = [
        gaussian_ll([-52, -68], [-50, -70]),  # floor 5, (0, 0)
        gaussian_ll([-52, -68], [-80, -100]),  # floor 6, (0, 0): B never heard -> floor_dbm
        gaussian_ll([-52, -68], [-60, -60]),  # floor 5, (2, 0)
        gaussian_ll([-52, -68], [-75, -40]),  # floor 6, (2, 0)
    ]
    np.testing.assert_allclose(ll[:4], want, rtol=1e-5)
    # the probes are every floor's landmarks, each scored on its floor
    np.testing.assert_array_equal(model.probe_floors, [0, 0, 1, 1])
    np.testing.assert_allclose(ll[4:], [want[0], want[2], want[1], want[3]], rtol=1e-5)


# -- a synthetic building: two floors over the same 8 x 6 m, different radio ---------------

APS = np.array([(0.5, 0.5), (7.5, 0.5), (7.5, 5.5), (0.5, 5.5), (4.0, 3.0), (2.0, 5.0)])
BSSIDS = [f"02:00:00:00:01:{k:02x}" for k in range(len(APS))]


def floor_rss(xy: np.ndarray, floor: int) -> np.ndarray:
    """Path loss from APs on floor 5 (0-2) and floor 6 (3-5); a floor between costs 18 dB."""
    d = np.hypot(xy[:, None, 0] - APS[None, :, 0], xy[:, None, 1] - APS[None, :, 1])
    rss = -40.0 - 25.0 * np.log10(np.maximum(d, 1.0))
    other = np.array([k >= 3 for k in range(len(APS))]) != (floor == 6)
    rss[:, other] -= 18.0
    return rss


@functools.cache
def building(transitions: tuple[Transition, ...] = ()) -> RadioMap:
    gx, gy = np.meshgrid(np.arange(0.0, 8.01, 1.0), np.arange(0.0, 6.01, 1.0))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    rng = np.random.default_rng(7)
    pos, rss, floors = [], [], []
    for f in (5, 6):
        for _ in range(3):  # three scans per landmark
            pos.append(grid)
            rss.append(floor_rss(grid, f) + rng.normal(0.0, 2.0, (len(grid), len(APS))))
            floors.append(np.full(len(grid), f))
    return RadioMap.from_samples(
        np.concatenate(pos),
        BSSIDS,
        np.concatenate(rss),
        floors=np.concatenate(floors),
        transitions=list(transitions),
    )


def scan_at(xy: tuple[float, float], floor: int) -> dict[str, float]:
    r = floor_rss(np.array([xy]), floor)[0]
    return {b: float(v) for b, v in zip(BSSIDS, r, strict=True)}


def test_scans_of_the_other_floor_move_the_majority_there_within_a_few_updates() -> None:
    pf = ParticleFilter(building(), 2000, seed=1)
    pf.reset_gaussian(4.0, 3.0, 0.0, np.diag([0.5, 0.5, 0.1]), floor=5)
    for _ in range(5):  # on floor 5, floor-5 scans: it stays there
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at((4.0, 3.0), 5))
        assert pf.estimate().floor == 5
    switched_after = None
    for k in range(1, 6):  # the lift: floor-6 scans at the same x-y
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at((4.0, 3.0), 6))
        if pf.estimate().floor == 6:
            switched_after = k
            break
    assert switched_after is not None and switched_after <= 3
    pose = pf.estimate()
    assert math.hypot(pose.x - 4.0, pose.y - 3.0) < 1.5
    floors = pf.particle_floors
    assert floors is not None and pf.weights[floors == 6].sum() > 0.5


def _stuck_on_floor5(radio_map: RadioMap, scans: int) -> ParticleFilter:
    """A belief on floor 5 around (6, 3), fed floor-6 scans there (no recovery)."""
    pf = ParticleFilter(radio_map, 1000, seed=2, recovery="off")
    pf.reset_gaussian(6.0, 3.0, 0.0, np.diag([0.2, 0.2, 0.1]), floor=5)
    for _ in range(scans):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at((6.0, 3.0), 6))
    return pf


def test_declared_transition_areas_are_the_only_places_to_change_floor() -> None:
    far = building((Transition(5, 6, 0.5, 0.5, 1.0),))  # a lift in the far corner
    pf = _stuck_on_floor5(far, 8)
    floors = pf.particle_floors
    assert floors is not None and np.all(floors == 5) and pf.estimate().floor == 5
    here = building((Transition(5, 6, 6.0, 3.0, 1.5),))  # the lift is where the robot is
    assert _stuck_on_floor5(here, 3).estimate().floor == 6
    # without declared areas a switch can happen anywhere (a small probability per scan)
    assert _stuck_on_floor5(building(), 3).estimate().floor == 6
    # ... and not at all with that probability 0
    pf = ParticleFilter(building(), 500, seed=2, recovery="off", floor_switch_p=0.0)
    pf.reset_gaussian(6.0, 3.0, 0.0, np.diag([0.2, 0.2, 0.1]), floor=5)
    for _ in range(5):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at((6.0, 3.0), 6))
    assert pf.estimate().floor == 5


def test_recovery_injects_on_the_floor_of_its_probes() -> None:
    pf = ParticleFilter(building(), 1000, seed=4, floor_switch_p=0.0)
    pf.reset_gaussian(6.0, 3.0, 0.0, np.diag([0.2, 0.2, 0.1]), floor=5)
    for _ in range(10):
        pf.predict(0.0, 0.0, 0.0)
        pf.update(scan_at((6.0, 3.0), 6))
    assert pf.stats.injected > 0
    assert pf.estimate().floor == 6  # only injections could have brought particles there


def test_resets_spread_over_all_floors_or_put_every_particle_on_one() -> None:
    pf = ParticleFilter(building(), 4000, seed=5)
    floors = pf.particle_floors
    assert floors is not None
    assert abs(float(np.mean(floors == 6)) - 0.5) < 0.05  # global: both floors
    pf.reset_gaussian(4.0, 3.0, 0.0, np.diag([0.5, 0.5, 0.1]), floor=6)
    assert set(pf.particle_floors.tolist()) == {6}  # type: ignore[union-attr]
    pf.reset_gaussian(4.0, 3.0, 0.0, np.diag([0.5, 0.5, 0.1]))
    assert set(pf.particle_floors.tolist()) == {5, 6}  # type: ignore[union-attr]
    before = pf.particles.copy()
    with pytest.raises(ValueError, match="no floor 7"):
        pf.reset_gaussian(1.0, 1.0, 0.0, np.diag([0.5, 0.5, 0.1]), floor=7)
    np.testing.assert_array_equal(pf.particles, before)  # refused before anything moved


def test_set_floor_moves_every_particle_and_keeps_their_positions() -> None:
    pf = ParticleFilter(building(), 500, seed=8)
    xy = pf.particles.copy()
    pf.set_floor(6)
    assert set(pf.particle_floors.tolist()) == {6}  # type: ignore[union-attr]
    np.testing.assert_array_equal(pf.particles, xy)
    assert pf.estimate().floor == 6
    with pytest.raises(ValueError, match="no floor 4"):
        pf.set_floor(4)


def test_the_estimate_is_the_majority_floors_particles() -> None:
    pf = ParticleFilter(building(), 1000, seed=6, recovery="off", floor_switch_p=0.0)
    pf.reset_gaussian(2.0, 2.0, 0.0, np.diag([0.05, 0.05, 0.01]), floor=5)
    floors = pf._floors
    assert floors is not None
    # 40 % of the particles on floor 6 far away: the estimate ignores them
    floors.index[:400] = 1
    pf._buf[0, :400] = 7.0
    pf._buf[1, :400] = 5.0
    pose = pf.estimate()
    assert pose.floor == 5
    assert math.hypot(pose.x - 2.0, pose.y - 2.0) < 0.3
    assert pose.cov[0, 0] < 1.0  # not the spread of both clouds (about 6 m^2 in x)


def test_a_map_without_floors_has_no_floor_machinery() -> None:
    gx, gy = np.meshgrid(np.arange(0.0, 8.01, 1.0), np.arange(0.0, 6.01, 1.0))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    rss = floor_rss(grid, 5)
    plain = RadioMap.from_samples(grid, BSSIDS, rss)
    one = RadioMap.from_samples(grid, BSSIDS, rss, floors=np.full(len(grid), 5))
    a, b = ParticleFilter(plain, 300, seed=9), ParticleFilter(one, 300, seed=9)
    assert isinstance(a.model, MeasurementModel) and a.particle_floors is None
    assert b.particle_floors is None  # one floor: nothing to choose between
    for k in range(4):
        for pf in (a, b):
            pf.predict(0.3, 0.0, 0.05)
            pf.update(scan_at((1.0 + 0.3 * k, 2.0), 5))
    pa, pb = a.estimate(), b.estimate()
    assert pa.floor is None and pb.floor == 5  # a one-floor map with floors names it
    assert (pa.x, pa.y, pa.theta) == (pb.x, pb.y, pb.theta)  # the same code path
    np.testing.assert_array_equal(pa.cov, pb.cov)


# -- the map: floors, JSON, lookups ---------------------------------------------------------


def test_from_samples_makes_a_landmark_per_floor_and_position() -> None:
    pos = [(1.0, 1.0), (1.0, 1.0), (1.0, 1.0), (3.0, 1.0)]
    rss = [[-50.0, np.nan], [-54.0, -70.0], [-80.0, -40.0], [-60.0, np.nan]]
    m = RadioMap.from_samples(
        pos, ["aa:00:00:00:00:0a", "aa:00:00:00:00:0b"], rss, floors=[5, 5, 6, 5]
    )
    np.testing.assert_array_equal(m.floors, [5, 5, 6])  # ordered by floor, x, y
    np.testing.assert_array_equal(m.positions, [(1, 1), (3, 1), (1, 1)])
    np.testing.assert_array_equal(m.n_scans, [2, 1, 1])
    np.testing.assert_array_equal(m.rss[0], [-52.0, -70.0])
    assert m.floor_ids == (5, 6) and m.n_floors == 2
    # the same x-y on two floors is not a spacing of 0
    assert m.median_spacing_m() == pytest.approx(2.0)
    np.testing.assert_array_equal(m.nearest_landmark([(1.2, 1.0)], floor=5), [0])
    np.testing.assert_array_equal(m.nearest_landmark([(2.9, 1.0)], floor=6), [2])
    six = m.floor_map(6)
    assert six.floors is None and six.n_landmarks == 1 and six.bounds == m.bounds
    assert six.bssids == m.bssids
    with pytest.raises(RadioMapError, match="one floor per sample"):
        RadioMap.from_samples(
            pos, ["aa:00:00:00:00:0a", "aa:00:00:00:00:0b"], rss, floors=[5, 5, 6]
        )
    with pytest.raises(RadioMapError, match="whole numbers"):
        RadioMap.from_samples(
            pos, ["aa:00:00:00:00:0a", "aa:00:00:00:00:0b"], rss, floors=[5, 5.5, 6, 5]
        )


def test_json_with_floors_is_version_3_and_round_trips(tmp_path: Any) -> None:
    m = tiny_map(transitions=[{"floor_a": 5, "floor_b": 6, "x": 1.0, "y": 0.0, "radius_m": 2}])
    path = tmp_path / "building.json"
    m.save(path)
    doc = json.loads(path.read_text())
    assert doc["version"] == 3
    assert [lm["floor"] for lm in doc["landmarks"]] == [5, 5, 6, 6]
    assert doc["transitions"] == [{"floor_a": 5, "floor_b": 6, "x": 1.0, "y": 0.0, "radius_m": 2.0}]
    back = RadioMap.load(path)
    assert back == m and back.transitions == (Transition(5, 6, 1.0, 0.0, 2.0),)
    assert back.content_hash() == m.content_hash()
    assert back != RadioMap(m.positions, m.bssids, m.rss, bounds=m.bounds, floors=[6, 6, 5, 5])


def test_a_map_without_floors_is_still_written_as_version_2() -> None:
    m = RadioMap([(0.0, 0.0), (1.0, 0.0)], ["aa:00:00:00:00:0a"], [[-50.0], [-60.0]])
    doc = m.to_dict()
    assert doc["version"] == 2 and "transitions" not in doc
    assert all("floor" not in lm for lm in doc["landmarks"])
    # older files load as maps without floors; a version-2 file's floor keys mean nothing
    for version in (1, 2):
        old = {**doc, "version": version}
        old["landmarks"] = [{**lm, "floor": 3} for lm in doc["landmarks"]]
        assert RadioMap.from_dict(old).floors is None


@pytest.mark.parametrize(
    ("change", "error"),
    [
        (lambda d: d["landmarks"][0].pop("floor"), "'floor' must be given for every landmark"),
        (lambda d: d["landmarks"][1].update(floor=5.5), "landmark 1 is malformed: floor must"),
        (lambda d: d["landmarks"][1].update(floor=True), "landmark 1 is malformed: floor must"),
        (lambda d: d.update(transitions={}), "'transitions' must be a list"),
        (lambda d: d.update(transitions=[7]), "transition 0 must be an object"),
        (lambda d: d.update(transitions=[{"floor_a": 5}]), "transition 0 is malformed"),
        (
            lambda d: d.update(
                transitions=[{"floor_a": 5, "floor_b": 9, "x": 0, "y": 0, "radius_m": 1}]
            ),
            "two different floors of the map",
        ),
        (
            lambda d: d.update(
                transitions=[{"floor_a": 5, "floor_b": 6, "x": 0, "y": 0, "radius_m": 0}]
            ),
            "radius_m > 0",
        ),
    ],
)
def test_malformed_floors_are_clear_errors(change: Any, error: str) -> None:
    doc = tiny_map().to_dict()
    change(doc)
    with pytest.raises(RadioMapError, match=error):
        RadioMap.from_dict(doc)


def test_transitions_need_floors() -> None:
    with pytest.raises(RadioMapError, match="transitions need a map with floors"):
        RadioMap(
            [(0.0, 0.0)], ["aa:00:00:00:00:0a"], [[-50.0]], transitions=[Transition(5, 6, 0, 0, 1)]
        )
    with pytest.raises(RadioMapError, match="one floor per landmark"):
        RadioMap([(0.0, 0.0)], ["aa:00:00:00:00:0a"], [[-50.0]], floors=[5, 6])


# -- the pose and its message --------------------------------------------------------------


def test_pose_floor_in_dict_and_message_only_when_known() -> None:
    plain = Pose(1.0, 2.0, 0.5, np.eye(3) * 0.01, True, 900.0, 1000, 0.9)
    assert "floor" not in plain.to_dict()  # the replay goldens' keys stay as they were
    on6 = Pose(1.0, 2.0, 0.5, np.eye(3) * 0.01, True, 900.0, 1000, 0.9, floor=6)
    assert on6.to_dict()["floor"] == 6 and Pose.from_dict(on6.to_dict()) == on6
    assert on6 != plain
    health = Health("converged", 0.5, 0.1, 0, 0)
    msgs = [pose_message(p, robot="r1", stamp=1.0, health=health, seq=1, matched_aps=4)
            for p in (plain, on6)]  # fmt: skip
    assert "floor" not in msgs[0] and msgs[1]["floor"] == 6
    assert "floor" not in _format_pose(msgs[0])
    assert _format_pose(msgs[1]).endswith(" floor=6")


# -- the bench's new parts, reduced ----------------------------------------------------------


@pytest.mark.slow
def test_wifine_bench_floor6_sparse_and_lift_rides_reduced() -> None:
    from bench import real_wifine

    result = real_wifine.run(
        n_particles=100, seed=0, max_walks=1, max_scans=9, parts=real_wifine.PARTS, sparse=True
    )
    f6 = result["floor6"]
    assert f6["map"] == {"landmarks": 143, "aps": 154}  # the floor-6 README's cells and APs
    for density, walks in (("third", 5), ("two_thirds", 10)):
        block = f6["sparse"][density]
        assert block["map"]["walks"] == walks
        assert block["map"]["landmarks"] < f6["map"]["landmarks"]
        assert set(block["filter"]) == set(f6["filter"])
    multi = result["multifloor"]
    assert multi["map"]["floors"] == [5, 6]
    assert multi["map"]["landmarks"] == 195 + 143
    s = multi["filter"]
    assert 0.0 <= s["floor_correct"] <= 1.0 and math.isfinite(s["mean_m"])
    assert math.isfinite(multi["known_floor_mean_m"])
    assert multi["filter_detail"]["n"] == 9 - real_wifine.SKIP_SCANS
    pooled = multi["single_floor_mean_m"]  # floors 5 and 6 pooled: between their means
    means = sorted(result[f]["filter"]["mean_m"] for f in ("floor5", "floor6"))
    assert means[0] - 1e-9 <= pooled <= means[1] + 1e-9


def test_switch_delays_count_scans_until_the_reported_floor_is_right() -> None:
    from bench.real_wifine import switch_delays

    truth = np.array([5, 5, 5, 6, 6, 6, 6, 5, 5])
    assert switch_delays(np.array([5, 5, 5, 6, 6, 6, 6, 5, 5]), truth) == [0, 0]
    assert switch_delays(np.array([5, 5, 5, 5, 5, 6, 6, 6, 5]), truth) == [2, 1]
    assert switch_delays(np.array([5, 5, 5, 5, 5, 5, 5, 6, 6]), truth) == [5, 3]  # never: +1


def test_the_pose_schema_takes_the_floor() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    from pathlib import Path

    schema = json.loads(
        (Path(__file__).resolve().parent.parent / "docs/schemas/pose.schema.json").read_text()
    )
    pose = Pose(1.0, 2.0, 0.5, np.eye(3) * 0.01, True, 900.0, 1000, 0.9, floor=6)
    msg = pose_message(
        pose, robot="r1", stamp=1.0, health=Health("converged", 0.5, 0.1, 0, 0), seq=1,
        matched_aps=4,
    )  # fmt: skip
    jsonschema.validate(msg, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**msg, "floor": "six"}, schema)


def test_one_position_is_one_landmark_per_floor() -> None:
    """The same x-y on two floors is two landmarks; twice on one floor is refused."""
    pos = [(0.0, 0.0), (0.0, 0.0)]
    rss = [[-50.0], [-60.0]]
    m = RadioMap(pos, ["aa:00:00:00:00:0a"], rss, floors=[5, 6])
    assert m.n_landmarks == 2
    with pytest.raises(RadioMapError, match=r"both at .* on floor 5"):
        RadioMap(pos, ["aa:00:00:00:00:0a"], rss, floors=[5, 5])
