"""Scans applied at the time they were measured (issue 7 §2): the core's odometry history,
measurement times from iw's start/end times and last-seen ages, the scanner's stamps and
the session log's optional ``t_start``, and the gain on a moving robot (``haskond.walksim``).
"""

from __future__ import annotations

import importlib
import io
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from test_scanner import SIX, FakeIw, fake_iw  # noqa: F401 (the fixture, used by name)

from haskond.core import Localizer, PoseRecord, ahead, between
from haskond.dsk import EncoderFrame, FrameParser, encode_frame
from haskond.dsksim import Command, simulate
from haskond.errors import SessionLogError
from haskond.events import DskBytes, Event, IwText
from haskond.odometry import DEFAULT_GEOMETRY, DiffDrive, OdomDelta, RobotGeometry, compose
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from haskond.scanner import Scanner
from haskond.sessionlog import SessionWriter, decode_line, encode_event, read_session
from haskond.walksim import Walk, walk, waypoint_commands
from haskond.wifi import BSS, format_scan

ROOT = Path(__file__).resolve().parent.parent
MAPS = ROOT / "tests" / "data" / "maps"
START_POSE = (2.0, 2.0, 0.0)


def _bench(name: str) -> ModuleType:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module(f"bench.{name}")


@pytest.fixture(scope="module")
def paper_map() -> RadioMap:
    return RadioMap.load(MAPS / "paper_synthetic.json")


def localizer(radio_map: RadioMap, **kw: object) -> Localizer:
    kw.setdefault("n_particles", 200)
    kw.setdefault("seed", 3)
    kw.setdefault("filter_options", {"model": "nearest"})
    return Localizer(radio_map, DEFAULT_GEOMETRY, **kw)  # type: ignore[arg-type]


def straight(v_mps: float, duration_s: float) -> list[DskBytes]:
    """50 Hz frames of a robot driving straight along +x from t = 0."""
    return simulate(DEFAULT_GEOMETRY, [Command(0.0, v_mps, 0.0)], duration_s).dsk_events()


def scan(
    radio_map: RadioMap,
    t_end_s: float,
    ages_ms: Sequence[int | None],
    t_start_s: float | None = None,
    landmark: int = 40,
) -> IwText:
    """An iw run at ``t_end_s`` reading the map's APs (landmark's values) with these ages."""
    bss = [
        BSS(bssid=b, ssid="x", freq_mhz=2412.0, signal_dbm=float(v), last_seen_ms=a)
        for b, v, a in zip(radio_map.bssids, radio_map.rss[landmark], ages_ms, strict=False)
    ]
    return IwText(t_end_s, 0, format_scan(bss), "", "wlan0", t_start_s)


def spy_predict(loc: Localizer, monkeypatch: pytest.MonkeyPatch) -> list[tuple[float, ...]]:
    calls: list[tuple[float, ...]] = []
    real = loc.filter.predict
    monkeypatch.setattr(loc.filter, "predict", lambda *m: (calls.append(m), real(*m))[1])
    return calls


def composed(steps: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    p = (0.0, 0.0, 0.0)
    for s in steps:
        p = compose(p, (s[0], s[1], s[2]))
    return p


# --------------------------------------------------------------------------- the core


def test_scan_is_applied_at_the_mean_reading_time(
    paper_map: RadioMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run from 1 s to 4 s whose APs were last seen 2.5 ... 0.5 s before its end: the
    filter is predicted to 2.5 s (1.25 m at 0.5 m/s), updated there, and the 0.75 m
    driven since stay pending; the record is carried forward by them."""
    loc = localizer(paper_map)
    calls = spy_predict(loc, monkeypatch)
    for ev in straight(0.5, 4.0):
        loc.handle(ev)
    (rec,) = loc.handle(scan(paper_map, 4.0, [2500, 2000, 1500, 1000, 500], 1.0))
    assert rec.t_s == 4.0 and rec.t_meas_s == pytest.approx(2.5)
    assert loc.filter_time_s == pytest.approx(2.5)
    dx, dy, dth = composed(calls)
    assert (dx, dy, dth) == pytest.approx((1.25, 0.0, 0.0), abs=2e-3)
    # steps of just over flush_m (the increment that crosses it is included): 3 of them
    assert all(math.hypot(c[0], c[1]) <= loc.flush_m + 0.5 / 50 + 1e-9 for c in calls)
    assert len(calls) == 3
    assert loc.pending_motion == pytest.approx((0.75, 0.0, 0.0), abs=2e-3)
    assert loc.stats["core"]["scan_lag_ms_max"] == 1500
    assert loc.stats["filter"]["updates"] == 1


def test_odometry_poses_carry_the_last_estimate_by_the_pending_motion_once(
    paper_map: RadioMap,
) -> None:
    """pose_now() (the daemon's poses between scans) is the last record's estimate moved on
    by the odometry pending *now*: right after a record it is the record's pose (the
    0.75 m pending then is not applied twice), and 1 s later 0.5 m further on."""
    loc = localizer(paper_map)
    assert loc.pose_now() is None
    events = straight(0.5, 5.0)
    before = [e for e in events if e.t_s <= 4.0]
    for ev in before:
        loc.handle(ev)
    (rec,) = loc.handle(scan(paper_map, 4.0, [2500, 2000, 1500, 1000, 500], 1.0))
    now = loc.pose_now()
    assert now is not None and (now.x, now.y) == (rec.pose.x, rec.pose.y)
    for ev in events[len(before) :]:
        loc.handle(ev)
    later = loc.pose_now()
    assert later is not None
    assert math.hypot(later.x - rec.pose.x, later.y - rec.pose.y) == pytest.approx(0.5, abs=0.02)


def test_set_pose_drops_the_pending_odometry(
    paper_map: RadioMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An initial pose holds at the latest odometry: the motion that led to the old belief
    is not predicted onto the new one, and the next record starts from it."""
    loc = localizer(paper_map)
    for ev in straight(0.5, 4.0):
        loc.handle(ev)
    assert loc.pending_motion[0] > 1.5
    loc.set_pose(5.0, 5.0, 0.0, np.diag([0.01, 0.01, 0.001]))
    assert loc.pending_motion == (0.0, 0.0, 0.0) and loc.pose_now() is None
    assert loc.filter_time_s == pytest.approx(4.0)
    calls = spy_predict(loc, monkeypatch)
    rec = loc.record_now(4.0)
    assert math.hypot(rec.pose.x - 5.0, rec.pose.y - 5.0) < 0.2
    assert calls == []


def test_without_compensation_the_scan_is_applied_when_iw_returned(
    paper_map: RadioMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    loc = localizer(paper_map, lag_compensation=False)
    calls = spy_predict(loc, monkeypatch)
    for ev in straight(0.5, 4.0):
        loc.handle(ev)
    (rec,) = loc.handle(scan(paper_map, 4.0, [2500, 2000, 1500, 1000, 500], 1.0))
    assert rec.t_meas_s == 4.0 and loc.filter_time_s == pytest.approx(4.0)
    assert composed(calls) == pytest.approx((2.0, 0.0, 0.0), abs=2e-3)
    assert loc.pending_motion == (0.0, 0.0, 0.0)


def test_readings_without_an_age_are_placed_mid_run(paper_map: RadioMap) -> None:
    loc = localizer(paper_map)
    for ev in straight(0.5, 4.0):
        loc.handle(ev)
    (rec,) = loc.handle(scan(paper_map, 4.0, [None] * 5, t_start_s=1.0))
    assert rec.t_meas_s == pytest.approx(2.5)
    assert loc.pending_motion == pytest.approx((0.75, 0.0, 0.0), abs=2e-3)
    # no start time either (an old log): the end, as before
    for ev in straight(0.5, 6.0)[201:]:
        loc.handle(ev)
    (rec,) = loc.handle(scan(paper_map, 6.0, [None] * 5, landmark=41))
    assert rec.t_meas_s == 6.0 and loc.pending_motion == (0.0, 0.0, 0.0)


def test_a_scan_older_than_the_filter_is_late(paper_map: RadioMap) -> None:
    loc = localizer(paper_map, skip_stale=False)
    for ev in straight(0.5, 5.0):
        loc.handle(ev)
    loc.handle(scan(paper_map, 4.0, [1500] * 5, 3.0))  # measured at 2.5 s
    (rec,) = loc.handle(scan(paper_map, 5.0, [3000] * 5, 4.0, landmark=41))  # at 2.0 s
    assert loc.stats["core"]["late_scans"] == 1
    assert rec.t_meas_s == pytest.approx(2.5)  # applied at the filter's time, not before it


def test_all_last_seen_zero_behaves_as_before(paper_map: RadioMap) -> None:
    """Ages all 0 and no start time: exactly the records of the uncompensated core."""
    w = walk_on(paper_map, seed=0, duration_s=40.0)
    zero_age = re.compile(r"last seen: \d+ ms")
    events: list[Event] = [
        IwText(e.t_s, e.rc, zero_age.sub("last seen: 0 ms", e.text), e.stderr, e.iface)
        if isinstance(e, IwText)
        else e
        for e in w.events
    ]
    assert sum(isinstance(e, IwText) and "last seen: 0 ms" in e.text for e in events) > 5
    on = [r.to_json() for r in localizer(paper_map).run(events)]
    off = [r.to_json() for r in localizer(paper_map, lag_compensation=False).run(events)]
    assert on == off and len(on) == len(w.scans)


def test_history_is_bounded_and_loses_no_motion(
    paper_map: RadioMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    """60 s of 50 Hz odometry and no scan: the history never holds more than history_len
    entries nor much more than history_s of them, and predicted + pending = all odometry."""
    loc = localizer(paper_map, history_len=64)
    calls = spy_predict(loc, monkeypatch)
    run = simulate(DEFAULT_GEOMETRY, [Command(0.0, 0.4, 0.3)], 60.0)
    sizes = []
    for ev in run.dsk_events():
        loc.handle(ev)
        sizes.append(loc.history_size)
    assert max(sizes) == 64 and loc.stats["core"]["history_merges"] > 0
    deltas = _deltas(run.dsk_events())  # the odometry, computed independently
    total = composed([(d.dx_m, d.dy_m, d.dtheta_rad) for d in deltas])
    assert composed([*calls, loc.pending_motion]) == pytest.approx(total, abs=1e-9)
    loc2 = localizer(paper_map)  # default: 512 entries, 5 s
    for ev in run.dsk_events():
        loc2.handle(ev)
        assert loc2.history_size <= 5.0 * 50 + 2


def _deltas(events: list[DskBytes]) -> list[OdomDelta]:
    fp, dd = FrameParser(), DiffDrive(DEFAULT_GEOMETRY)
    out: list[OdomDelta] = []
    for ev in events:
        for f in fp.feed(ev.data):
            d = dd.step(f)
            if d is not None:
                out.append(d)
    return out


def test_between_inverts_compose() -> None:
    a, b = (0.3, -0.1, 0.4), (1.1, 0.5, -0.2)
    c = between(a, b)
    assert compose(a, c) == pytest.approx(b, abs=1e-12)


def test_ahead_composes_the_pose_and_rotates_its_covariance() -> None:
    cov = np.diag([0.04, 0.01, 0.09])
    pose = Pose(2.0, 3.0, math.pi / 2, cov, True, 500.0, 1000, 0.9)
    out = ahead(pose, (1.0, 0.0, 0.1), (0.0, 0.0, 10.0, 10.0))
    assert (out.x, out.y, out.theta) == pytest.approx((2.0, 4.0, math.pi / 2 + 0.1))
    # heading uncertainty (0.3 rad) times the 1 m lever arm grows x's variance by 0.09
    assert out.cov[0, 0] == pytest.approx(0.04 + 0.09) and out.cov[1, 1] == pytest.approx(0.01)
    assert np.array_equal(out.cov, out.cov.T)
    assert (out.converged, out.ess, out.n_particles) == (True, 500.0, 1000)
    clamped = ahead(pose, (20.0, 0.0, 0.0), (0.0, 0.0, 10.0, 10.0))
    assert clamped.y == 10.0
    assert ahead(pose, (0.0, 0.0, 0.0), (0.0, 0.0, 10.0, 10.0)) is pose


# --------------------------------------------------------------------------- walks


def walk_on(radio_map: RadioMap, seed: int, duration_s: float, **kw: object) -> Walk:
    synthetic = _bench("synthetic")
    rng = np.random.default_rng([seed, 7])
    cmds = waypoint_commands(rng, duration_s, radio_map.bounds, start_pose=START_POSE)
    return walk(
        DEFAULT_GEOMETRY,
        cmds,
        duration_s,
        lambda xy, r: synthetic.observe(radio_map, xy, r),
        radio_map.bssids,
        rng,
        start_pose=START_POSE,
        **kw,  # type: ignore[arg-type]
    )


def test_walk_readings_carry_their_own_times(paper_map: RadioMap) -> None:
    w = walk_on(paper_map, seed=1, duration_s=30.0)
    runs = [e for e in w.events if isinstance(e, IwText)]
    assert len(runs) == len(w.scans) >= 5
    for ev, sc in zip(runs, w.scans, strict=True):
        assert ev.t_s == sc.t_end_s and ev.t_start_s == sc.t_start_s
        assert 2.0 <= sc.t_end_s - sc.t_start_s <= 4.0
        ages = [int(a) for a in re.findall(r"last seen: (\d+) ms", ev.text)]
        assert ages == [round((sc.t_end_s - t) * 1000) for _, t, _ in sc.reads]
        assert all(sc.t_start_s <= t <= sc.t_end_s for _, t, _ in sc.reads)
    ts = [e.t_s for e in w.events]
    assert ts == sorted(ts)


def tracking_errors(w: Walk, radio_map: RadioMap, seed: int, lag: bool) -> list[float]:
    """Errors of a localizer started at the true pose (tracking only, no global search)."""
    loc = localizer(radio_map, n_particles=300, seed=seed, lag_compensation=lag, filter_options={})
    loc.filter.reset_gaussian(*START_POSE, np.diag([0.01, 0.01, 0.0025]))
    errs = [r.error_m() for r in loc.run(w.events)]
    return [e for e in errs if e is not None]


def test_compensation_reduces_error_on_a_moving_robot(paper_map: RadioMap) -> None:
    """0.5 m/s, 2-4 s iw runs: placing each scan at its readings' time beats applying it
    when iw returned by >= 10 % pooled, and on at least 5 of 6 walks. Measured over seeds
    0-7 (mean m, with / without): 0.31/0.39, 0.32/0.39, 0.42/0.39, 0.22/0.38, 0.39/0.49,
    0.38/0.69, 0.33/0.53, 0.36/0.55: pooled -24 % over 0-5; one 90 s walk (seed 2) is 9 %
    worse, as a short walk's mean can be when the filter's own noise outweighs the lag."""
    on_all: list[float] = []
    off_all: list[float] = []
    better = 0
    for seed in range(6):
        w = walk_on(paper_map, seed=seed, duration_s=90.0)
        on, off = (
            tracking_errors(w, paper_map, seed, True),
            tracking_errors(w, paper_map, seed, False),
        )
        assert len(on) == len(off) == len(w.scans)
        better += int(np.mean(on) < np.mean(off))
        on_all += on
        off_all += off
    assert better >= 5, better
    assert np.mean(on_all) < 0.9 * np.mean(off_all)


def test_replay_of_a_walk_log_is_deterministic(paper_map: RadioMap) -> None:
    """The walk written as a session log (t_start included) and read back replays to the
    records of the in-memory events, twice alike."""
    w = walk_on(paper_map, seed=2, duration_s=30.0)
    buf = io.StringIO()
    w.write(buf, "2026-01-01T00:00:00+00:00", {"name": "t"})
    text = buf.getvalue()
    assert '"t_start":' in text

    def replay() -> list[str]:
        log = read_session(io.StringIO(text))
        return [r.to_json() for r in localizer(paper_map).run(log)]

    direct = [r.to_json() for r in localizer(paper_map).run(w.events)]
    assert replay() == replay() == direct
    records: list[PoseRecord] = list(localizer(paper_map).run(w.events))
    assert all(r.t_meas_s is not None and r.t_meas_s < r.t_s for r in records)


# --------------------------------------------------------------------------- stamps and log


def test_session_log_t_start_is_optional() -> None:
    old = IwText(12.0, 0, "BSS x", "", "wlan0")
    assert "t_start" not in encode_event(old)  # logs without it are written as before
    assert decode_line(encode_event(old)) == old
    new = IwText(12.0, 0, "BSS x", "", "wlan0", 9.25)
    line = encode_event(new)
    assert '"t_start":9.25' in line and decode_line(line) == new
    legacy = '{"t":12.0,"src":"iw","rc":0,"text":"","stderr":"","iface":"wlan0"}'
    assert decode_line(legacy).t_start_s is None
    with pytest.raises(SessionLogError, match="t_start"):
        decode_line('{"t":12.0,"src":"iw","rc":0,"text":"","t_start":"soon"}')


def test_writer_keeps_t_start_when_it_raises_t() -> None:
    buf = io.StringIO()
    w = SessionWriter(buf, DEFAULT_GEOMETRY, "2026-01-01T00:00:00+00:00")
    w.write(IwText(10.0, 0, "", "", "wlan0", 7.0))
    out = w.write(IwText(9.5, 0, "", "", "wlan0", 6.5))  # raced: raised to 10.0
    assert out == IwText(10.0, 0, "", "", "wlan0", 6.5)


def test_scanner_stamps_start_and_end(fake_iw: FakeIw) -> None:  # noqa: F811
    fake_iw.program(trigger=[SIX])
    ticks = iter([100.0, 103.25])
    run = Scanner("wlan0", clock=lambda: next(ticks), sleep=lambda s: None).capture()
    assert (run.t_start_s, run.t_s) == (100.0, 103.25)
    assert run.rc == 0 and run.text.startswith("BSS")


def test_a_scan_inside_one_increment_takes_its_share_of_it(
    paper_map: RadioMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Wheels of 1 m circumference, 1000 ticks a turn: two frames 1 s apart, both wheels
    # +1000 ticks, make one increment of exactly 1 m straight over (0, 1] s. A scan
    # returned at 1 s whose APs were last seen 750 ms before is measured at 0.25 s: a
    # quarter of the increment (0.25 m) is predicted, 0.75 m stay pending.
    geo = RobotGeometry(ticks_per_rev=1000, wheel_radius_m=1.0 / (2.0 * math.pi),
                        wheel_base_m=0.3, max_wheel_speed_mps=2.0)  # fmt: skip
    loc = Localizer(paper_map, geo, n_particles=200, seed=3, filter_options={"model": "nearest"})
    calls = spy_predict(loc, monkeypatch)
    frames = encode_frame(EncoderFrame(0, 0, 0, 0)) + encode_frame(
        EncoderFrame(1, 1000, 1000, 1000)
    )
    assert loc.handle(DskBytes(1.0, frames)) == []
    assert loc.filter_time_s == 0.0 and loc.history_size == 1
    (rec,) = loc.handle(scan(paper_map, 1.0, [750] * 5))
    assert rec.t_meas_s == pytest.approx(0.25)
    assert composed(calls) == pytest.approx((0.25, 0.0, 0.0), abs=1e-9)
    assert loc.pending_motion == pytest.approx((0.75, 0.0, 0.0), abs=1e-9)


def test_ahead_moves_the_heading_variance_into_x_and_y_with_the_right_signs() -> None:
    # theta = 0, motion (dx, dy) = (1, 0.5): x' = x + cos(t) dx - sin(t) dy and
    # y' = y + sin(t) dx + cos(t) dy, so dx'/dt = -sin(t) dx - cos(t) dy = -0.5 and
    # dy'/dt = cos(t) dx - sin(t) dy = 1. With cov = diag(0.04, 0.01, 0.09), J cov J^T:
    # xx 0.04 + 0.25 * 0.09 = 0.0625, yy 0.01 + 0.09 = 0.10, xy -0.5 * 1 * 0.09 = -0.045,
    # x-theta -0.5 * 0.09 = -0.045, y-theta 1 * 0.09 = 0.09, theta-theta 0.09.
    pose = Pose(2.0, 3.0, 0.0, np.diag([0.04, 0.01, 0.09]), True, 500.0, 1000, 0.9)
    out = ahead(pose, (1.0, 0.5, 0.1), (0.0, 0.0, 10.0, 10.0))
    assert (out.x, out.y, out.theta) == pytest.approx((3.0, 3.5, 0.1))
    want = np.array([[0.0625, -0.045, -0.045], [-0.045, 0.10, 0.09], [-0.045, 0.09, 0.09]])
    np.testing.assert_allclose(out.cov, want, rtol=0, atol=1e-12)
