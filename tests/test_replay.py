"""The localisation core and ``haskond replay``: golden replay, determinism, accuracy, units.

The golden files come from ``scripts/regen-goldens`` only (docs/replay.md); a failure names
the first differing record and its input time.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from haskond import cli
from haskond.core import Localizer, PoseRecord, summarize_errors
from haskond.dsk import EncoderFrame, FrameParser, encode_frame
from haskond.dsksim import Command, simulate
from haskond.events import DskBytes, Event, IwText, Truth
from haskond.odometry import DEFAULT_GEOMETRY, DiffDrive, compose
from haskond.pose import Pose
from haskond.radiomap import RadioMap
from haskond.sessionlog import read_session
from haskond.wifi import BSS, format_scan

ROOT = Path(__file__).resolve().parent.parent
SESSIONS = ROOT / "tests" / "data" / "sessions"
MAPS = ROOT / "tests" / "data" / "maps"
# session name -> radio map; scripts/regen-goldens has the same table
GOLDEN_SESSIONS = {"demo": "paper_synthetic"}
GOLDEN_SEED = 0
GOLDEN_PARTICLES = 1000

# The filter is float32 and bit-exact for a seed on one build (numpy + CPU); another BLAS
# or SIMD width changes the summation order of the float32 reductions over 1000 particles,
# a relative drift of ~1e-6 at most, i.e. ~1e-5 m on a 10 m map: 1e-4 m covers it with a
# margin and is far below anything a robot notices. (A drift that flips a resampling draw
# makes the run diverge outright; no tolerance hides that: regenerate on that build.)
POSE_ATOL_M = 1e-4
THETA_ATOL_RAD = 1e-4  # the same drift on headings
COV_ATOL = 1e-4  # m^2, m rad, rad^2: covariances are sums over the same particles
ESS_RTOL = 1e-4  # relative: the ESS is a ratio of float32 sums (1 ... N)
WEIGHT_ATOL = 1e-4  # cluster_weight is a fraction of the total weight
TOLERANCE = {
    "x": POSE_ATOL_M,
    "y": POSE_ATOL_M,
    "theta": THETA_ATOL_RAD,
    "cov": COV_ATOL,
    "cluster_weight": WEIGHT_ATOL,
}
# Fields copied from the log (t, truth) and counts must match exactly.

# Accuracy on the demo (1000 particles), measured over filter seeds 0-15. The scans are
# nearest-landmark fingerprints on a 1.2 m grid, so WiFi alone cannot do better than ~0.46 m
# (the mean distance of a point to its grid cell's centre); odometry brings it below that.
# The robot starts with an unknown pose and heading (global localisation while driving):
# in the first ~20 scans the posterior is multimodal and the estimate can jump between
# modes (over 6 m off for a few scans on 4 of 16 seeds), so the tracking bounds apply from
# scan DEMO_SETTLED_AFTER on. Measured there (scan timing + the issue-9 filter, 2026-12-15):
# max 0.66 m, mean <= 0.27 m (seed 0: see the golden); over all poses the mean is 0.25 ...
# 0.58 m, set by the transient (seed 0: 0.47 m; tests/test_demo_seeds.py checks all 16).
# Bounds = x ~1.3-1.5: they catch a regression (a lost robot, a biased filter) and leave
# room for retuning.
DEMO_SETTLED_AFTER = 30  # poses (about 30 s of driving)
DEMO_SETTLED_MAX_ERROR_M = 1.0
DEMO_SETTLED_MEAN_ERROR_M = 0.40
DEMO_MEAN_ERROR_BOUND_M = 0.75  # all poses, global localisation included
DEMO_CONVERGED_BY_S = 20.0  # first converged record within 20 s of the start

BUSY_STDERR = "command failed: Device or resource busy (-16)\n"


# --------------------------------------------------------------------------- helpers


def replay_lines(session: Path, radio_map: RadioMap, seed: int, particles: int) -> list[str]:
    """The JSON lines ``haskond replay`` writes for ``session`` (in-process, same core)."""
    return [r.to_json() for r in replay_records(session, radio_map, seed, particles)]


def replay_records(
    session: Path, radio_map: RadioMap, seed: int, particles: int
) -> Iterator[PoseRecord]:
    with session.open(encoding="utf-8") as f:
        log = read_session(f)
        loc = Localizer(radio_map, log.header.robot, n_particles=particles, seed=seed)
        yield from loc.run(log)


def _close(key: str, got: Any, want: Any, path: str) -> str | None:
    """None when ``got`` matches ``want`` (tolerances by top-level key), else why not."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or sorted(got) != sorted(want):
            return f"{path}: keys {sorted(got) if isinstance(got, dict) else got} != {sorted(want)}"
        for k in want:
            why = _close(key, got[k], want[k], f"{path}.{k}")
            if why:
                return why
        return None
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return f"{path}: {got} != {want}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            why = _close(key, g, w, f"{path}[{i}]")
            if why:
                return why
        return None
    if isinstance(want, float) and not isinstance(want, bool) and isinstance(got, float):
        if key == "ess":
            ok = math.isclose(got, want, rel_tol=ESS_RTOL)
        else:
            ok = math.isclose(got, want, rel_tol=0.0, abs_tol=TOLERANCE.get(key, 0.0))
        return None if ok else f"{path}: {got!r} != {want!r} (tolerance for {key!r})"
    if type(got) is not type(want) or got != want:
        return f"{path}: {got!r} != {want!r}"
    return None


def _pose(x: float) -> Pose:
    return Pose(x, 2.0, 0.5, np.eye(3) * 0.01, True, 900.0, 1000, 0.9)


def first_difference(got: list[str], want: list[str]) -> str | None:
    """A message naming the first record that differs, or None when all match."""
    for i, (g, w) in enumerate(zip(got, want, strict=False)):
        gd, wd = json.loads(g), json.loads(w)
        if sorted(gd) != sorted(wd):
            return f"record {i} (t={wd.get('t')}): keys {sorted(gd)} != {sorted(wd)}"
        for key in sorted(wd):
            why = _close(key, gd[key], wd[key], key)
            if why:
                return f"record {i} (t={wd['t']}, golden line {i + 1}): {why}"
    if len(got) != len(want):
        return f"{len(got)} records replayed, the golden has {len(want)}"
    return None


@pytest.fixture(scope="module")
def paper_map() -> RadioMap:
    return RadioMap.load(MAPS / "paper_synthetic.json")


@pytest.fixture(scope="module")
def demo_records(paper_map: RadioMap) -> list[PoseRecord]:
    return list(replay_records(SESSIONS / "demo.jsonl", paper_map, GOLDEN_SEED, GOLDEN_PARTICLES))


@pytest.fixture
def small(paper_map: RadioMap) -> Localizer:
    """A cheap localizer on the demo map (nearest-landmark model, 200 particles)."""
    return Localizer(
        paper_map, DEFAULT_GEOMETRY, n_particles=200, seed=3, filter_options={"model": "nearest"}
    )


def scan_event(t_s: float, rss: dict[str, float], rc: int = 0) -> IwText:
    bss = [BSS(bssid=b, ssid="x", freq_mhz=2412.0, signal_dbm=v) for b, v in rss.items()]
    return IwText(t_s, rc, format_scan(bss), "", "wlan0")


def map_scan(radio_map: RadioMap, landmark: int = 40) -> dict[str, float]:
    return {b: float(v) for b, v in zip(radio_map.bssids, radio_map.rss[landmark], strict=True)}


def drive(v_mps: float, omega_radps: float, duration_s: float) -> list[DskBytes]:
    run = simulate(DEFAULT_GEOMETRY, [Command(0.0, v_mps, omega_radps)], duration_s)
    return run.dsk_events()


# --------------------------------------------------------------------------- golden replay


def test_every_golden_has_a_session_and_a_map() -> None:
    goldens = sorted(p.name.removesuffix(".poses.jsonl") for p in SESSIONS.glob("*.poses.jsonl"))
    assert goldens == sorted(GOLDEN_SESSIONS)
    for name, map_name in GOLDEN_SESSIONS.items():
        assert (SESSIONS / f"{name}.jsonl").is_file()
        assert (MAPS / f"{map_name}.json").is_file()


@pytest.mark.parametrize("name", sorted(GOLDEN_SESSIONS))
def test_replay_matches_golden(name: str) -> None:
    radio_map = RadioMap.load(MAPS / f"{GOLDEN_SESSIONS[name]}.json")
    got = replay_lines(SESSIONS / f"{name}.jsonl", radio_map, GOLDEN_SEED, GOLDEN_PARTICLES)
    want = (SESSIONS / f"{name}.poses.jsonl").read_text(encoding="utf-8").splitlines()
    why = first_difference(got, want)
    assert why is None, f"{name}: {why} (if intended: scripts/regen-goldens, review the diff)"


def test_compare_names_the_first_differing_record() -> None:
    a = PoseRecord(1.0, _pose(1.0), 5, 5, (1.0, 2.0, 0.0)).to_json()
    b = PoseRecord(2.0, _pose(1.0), 5, 5, None).to_json()
    c = PoseRecord(2.0, _pose(1.0 + 10 * POSE_ATOL_M), 5, 5, None).to_json()
    d = PoseRecord(2.0, _pose(1.0 + 0.1 * POSE_ATOL_M), 5, 5, None).to_json()
    assert first_difference([a, b], [a, b]) is None
    assert first_difference([a, d], [a, b]) is None
    why = first_difference([a, c], [a, b])
    assert why is not None and why.startswith("record 1 (t=2.0") and "x" in why
    assert "records replayed" in str(first_difference([a], [a, b]))


def test_replay_is_deterministic(paper_map: RadioMap, demo_records: list[PoseRecord]) -> None:
    again = replay_lines(SESSIONS / "demo.jsonl", paper_map, GOLDEN_SEED, GOLDEN_PARTICLES)
    assert again == [r.to_json() for r in demo_records]


def test_demo_accuracy_against_truth(demo_records: list[PoseRecord]) -> None:
    summary = summarize_errors(demo_records)
    assert summary.n_truth == summary.n_records == len(demo_records) > 100
    assert summary.t_converged_s is not None
    assert summary.t_converged_s - 5000.0 <= DEMO_CONVERGED_BY_S
    assert summary.all.mean_m < DEMO_MEAN_ERROR_BOUND_M, summary
    settled = [r.error_m() for r in demo_records[DEMO_SETTLED_AFTER:]]
    assert max(settled) < DEMO_SETTLED_MAX_ERROR_M, max(settled)
    assert sum(settled) / len(settled) < DEMO_SETTLED_MEAN_ERROR_M


def test_demo_counters(paper_map: RadioMap) -> None:
    """The demo's staged faults are all seen, and none derails the odometry."""
    with (SESSIONS / "demo.jsonl").open(encoding="utf-8") as f:
        log = read_session(f)
        loc = Localizer(paper_map, log.header.robot, n_particles=100, seed=0)
        n = sum(1 for _ in loc.run(log))
    st = loc.stats
    core, dsk, odo = st["core"], st["dsk"], st["odometry"]
    assert core["scan_errors"] == {"ScanBusy": 3}
    assert core["scans_empty"] == 1
    assert n == core["records"] == core["iw_events"] - 4 == st["filter"]["updates"]
    # a scan about every second consumes the odometry history: nothing is old enough to be
    # predicted early; the demo's last-seen ages (0-400 ms) never reach back to the
    # previous scan, so nothing is stale or late
    assert core["flushes"] == core["stale_scans"] == core["stale_bss"] == core["late_scans"] == 0
    assert dsk["bad_checksum"] > 0 and dsk["seq_gap"] > 0 and dsk["bytes_dropped"] > 0
    # both tick counters wrap during the run: seen as ordinary increments
    assert odo["implausible"] == odo["restarts"] == 0
    assert odo["deltas"] == dsk["frames"] - 1
    assert st["filter"]["unknown_bssids"] > 0  # the neighbour's AP


def test_record_json_form(demo_records: list[PoseRecord]) -> None:
    d = json.loads(demo_records[0].to_json())
    assert sorted(d) == sorted(
        [
            "t", "x", "y", "theta", "cov", "converged", "ess", "n_particles",
            "cluster_weight", "aps", "truth", "t_meas",
        ]
    )  # fmt: skip
    assert len(d["cov"]) == 9 and d["n_particles"] == GOLDEN_PARTICLES
    assert sorted(d["truth"]) == ["theta", "x", "y"]
    assert d["aps"] == {"heard": 5, "matched": 5}
    line = demo_records[0].to_json()
    assert line == json.dumps(json.loads(line), sort_keys=True, separators=(",", ":"))


# --------------------------------------------------------------------------- Localizer


def test_odometry_is_accumulated_and_predicted_once_per_scan(
    small: Localizer, paper_map: RadioMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[float, float, float]] = []
    real_predict = small.filter.predict

    def spy(dx: float, dy: float, dth: float) -> None:
        calls.append((dx, dy, dth))
        real_predict(dx, dy, dth)

    monkeypatch.setattr(small.filter, "predict", spy)
    events = drive(0.2, 0.2, 2.0)  # 0.4 m, 0.4 rad: under both flush thresholds
    expected = (0.0, 0.0, 0.0)
    parser, dd = FrameParser(), DiffDrive(DEFAULT_GEOMETRY)
    for ev in events:
        assert small.handle(ev) == []
        for frame in parser.feed(ev.data):
            delta = dd.step(frame)
            if delta is not None:
                expected = compose(expected, delta)
    assert calls == []
    assert small.pending_motion == pytest.approx(expected, abs=1e-12)
    assert expected[0] == pytest.approx(0.4 * math.sin(0.4) / 0.4, abs=2e-3)
    out = small.handle(scan_event(2.5, map_scan(paper_map)))
    assert len(out) == 1 and calls == [pytest.approx(expected, abs=1e-12)]
    assert small.pending_motion == (0.0, 0.0, 0.0)
    assert small.stats["core"]["predicts"] == small.stats["filter"]["predicts"] == 1
    small.handle(scan_event(3.5, map_scan(paper_map, 41)))  # no motion: one predict per scan
    assert calls[1] == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("v_mps", "omega_radps", "duration_s"),
    [(0.3, 0.0, 10.0), (0.0, 0.5, 10.0)],
    ids=["translation", "rotation"],
)
def test_large_motion_is_flushed_without_a_scan(
    small: Localizer,
    v_mps: float,
    omega_radps: float,
    duration_s: float,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """3 m or 5 rad with no scan: the motion older than history_s (5 s) is predicted in
    steps of at most ~0.5 m / 0.5 rad (plus up to two 20 ms frames: the horizon moves by a
    frame per event, and float rounding can let two frames in at once); the last 5 s stay
    pending."""
    steps: list[tuple[float, float, float]] = []
    real_predict = small.filter.predict
    monkeypatch.setattr(small.filter, "predict", lambda *m: (steps.append(m), real_predict(*m))[1])
    for ev in drive(v_mps, omega_radps, duration_s):
        assert small.handle(ev) == []  # publish="scan": a flush publishes nothing
    st = small.stats["core"]
    assert st["flushes"] == st["predicts"] == small.filter.stats.predicts == len(steps) >= 2
    for dx, dy, dth in steps:
        assert math.hypot(dx, dy) <= small.flush_m + 2 * 0.3 / 50 + 1e-9
        assert abs(dth) <= small.flush_rad + 2 * 0.5 / 50 + 1e-9
    dx, dy, dth = small.pending_motion
    old = (duration_s - small.history_s) * max(v_mps, omega_radps)  # motion beyond 5 s
    done = sum(math.hypot(a, b) if v_mps else abs(c) for a, b, c in steps)
    assert done == pytest.approx(old, abs=small.flush_m + 0.02)
    assert (math.hypot(dx, dy) if v_mps else abs(dth)) == pytest.approx(
        duration_s * max(v_mps, omega_radps) - done, abs=0.02
    )


def test_publish_predict_returns_a_record_per_flush(paper_map: RadioMap) -> None:
    loc = Localizer(
        paper_map,
        DEFAULT_GEOMETRY,
        n_particles=100,
        filter_options={"model": "nearest"},
        publish="predict",
    )
    out = [r for ev in drive(0.3, 0.0, 10.0) for r in loc.handle(ev)]
    assert len(out) == loc.stats["core"]["flushes"] >= 2
    assert all(r.matched_aps == 0 and r.scan_aps == 0 for r in out)
    with pytest.raises(ValueError, match="publish"):
        Localizer(paper_map, DEFAULT_GEOMETRY, publish="often")  # type: ignore[arg-type]


def test_scan_failure_is_counted_and_replay_goes_on(
    small: Localizer, paper_map: RadioMap, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level("INFO", logger="haskond.core")
    assert small.handle(IwText(1.0, 240, "", BUSY_STDERR, "wlan0")) == []
    assert small.handle(IwText(2.0, -16, "", BUSY_STDERR, "wlan0")) == []
    assert small.handle(IwText(3.0, 1, "", "something odd\n", "wlan0")) == []
    assert small.handle(IwText(4.0, 0, "scan aborted!\n", "", "wlan0")) == []
    out = small.handle(scan_event(5.0, map_scan(paper_map)))
    assert len(out) == 1
    core = small.stats["core"]
    assert core["scan_errors"] == {"ScanAborted": 1, "ScanBusy": 2, "ScanError": 1}
    assert core["scan_failures"] == 4 and core["records"] == 1
    assert small.filter.stats.updates == 1 and small.filter.stats.predicts == 1
    assert "ScanBusy" in caplog.text and "something odd" in caplog.text


def test_empty_scan_is_no_measurement(small: Localizer, paper_map: RadioMap) -> None:
    for ev in drive(0.2, 0.0, 1.0):
        small.handle(ev)
    pending = small.pending_motion
    assert small.handle(IwText(1.5, 0, "", "", "wlan0")) == []
    assert small.handle(scan_event(1.6, {"aa:bb:cc:00:00:01": -60.0})) == []  # no map AP
    st = small.stats
    assert st["core"]["scans"] == 2
    assert st["core"]["scans_empty"] == 1 and st["core"]["scans_unmatched"] == 1
    assert st["filter"]["updates"] == st["filter"]["predicts"] == 0
    assert small.pending_motion == pending  # still waiting for a real measurement
    out = small.handle(scan_event(2.0, {**map_scan(paper_map), "aa:bb:cc:00:00:01": -70.0}))
    assert len(out) == 1 and (out[0].scan_aps, out[0].matched_aps) == (6, 5)
    assert small.stats["filter"]["unknown_bssids"] == 1


def test_garbage_dsk_bytes_are_counted(small: Localizer) -> None:
    frame = encode_frame(EncoderFrame(1, 20, 0, 0))
    bad = bytearray(encode_frame(EncoderFrame(2, 40, 5, 5)))
    bad[-5] = ord("0") if bad[-5] != ord("0") else ord("1")  # break the checksum
    chunks = [b"\x00\xff boot noise\r\n", frame[:9], frame[9:] + bytes(bad), b"$XYZ,1*00\r\n"]
    for i, chunk in enumerate(chunks):
        assert small.handle(DskBytes(0.1 * i, chunk)) == []
    dsk = small.stats["dsk"]
    assert dsk["frames"] == 1
    assert dsk["noise_lines"] == 1 and dsk["bad_checksum"] >= 1
    assert dsk["bytes_dropped"] == sum(map(len, chunks)) - len(frame)
    assert small.stats["core"]["dsk_events"] == 4


def test_truth_is_attached_when_recent(small: Localizer, paper_map: RadioMap) -> None:
    rss = map_scan(paper_map)
    assert small.handle(Truth(1.0, 4.8, 4.8, 0.1)) == []
    (near,) = small.handle(scan_event(1.9, rss))
    (far,) = small.handle(scan_event(2.5, map_scan(paper_map, 41)))  # 1.5 s after the truth
    assert near.truth == (4.8, 4.8, 0.1) and far.truth is None
    assert near.error_m() == pytest.approx(math.hypot(near.pose.x - 4.8, near.pose.y - 4.8))
    assert far.to_dict()["truth"] is None
    assert small.stats["core"]["records_with_truth"] == 1


def test_handle_refuses_a_non_event(small: Localizer) -> None:
    with pytest.raises(TypeError):
        small.handle("BSS ...")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- command line


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first ~10 s of the demo session (header included)."""
    lines = (SESSIONS / "demo.jsonl").read_text(encoding="utf-8").splitlines(keepends=True)
    path = tmp_path_factory.mktemp("replay") / "short.jsonl"
    path.write_text("".join(lines[:560]), encoding="utf-8")
    return path


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_out_dash_writes_json_lines_to_stdout(
    short_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(
        ["replay", str(short_log), "--map", str(MAPS / "paper_synthetic.json"), "--out", "-"],
        capsys,
    )
    assert code == 0
    lines = out.splitlines()
    assert len(lines) >= 8
    golden = (SESSIONS / "demo.poses.jsonl").read_text(encoding="utf-8").splitlines()
    assert first_difference(lines, golden[: len(lines)]) is None  # defaults: seed 0, 1000
    assert all(json.loads(line)["n_particles"] == 1000 for line in lines)
    assert "poses in" in err and "mean=" in err and "ScanBusy" not in out


def test_cli_out_file_and_summary(
    short_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dest = tmp_path / "poses.jsonl"
    argv = ["replay", str(short_log), "--map", str(MAPS / "paper_synthetic.json")]
    argv += ["--particles", "200", "--seed", "5", "--out", str(dest)]
    code, out, err = _run([*argv, "--summary"], capsys)
    assert code == 0 and "error, after convergence" in out and "poses in" not in err
    first = dest.read_text(encoding="utf-8")
    assert all(json.loads(x)["n_particles"] == 200 for x in first.splitlines())
    code, out, err = _run([*argv, "--speed", "1000"], capsys)  # paced: same output
    assert code == 0 and out == "" and "poses in" in err
    assert dest.read_text(encoding="utf-8") == first


def test_cli_scan_handling_flags(
    short_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--no-lag-compensation applies each scan when iw returned; --no-skip-stale uses a
    repeated capture again (the default skips and counts it)."""
    argv = ["replay", "--map", str(MAPS / "paper_synthetic.json"), "--particles", "100"]
    code, out, _ = _run([*argv, str(short_log)], capsys)
    assert code == 0 and any(
        json.loads(x)["t_meas"] != json.loads(x)["t"] for x in out.splitlines()
    )
    code, out, _ = _run([*argv, "--no-lag-compensation", str(short_log)], capsys)
    assert code == 0 and all(
        json.loads(x)["t_meas"] == json.loads(x)["t"] for x in out.splitlines()
    )
    # the second scan of the log replaced by a copy of the first: iw's cache returned again
    lines = short_log.read_text(encoding="utf-8").splitlines(keepends=True)
    iw = [i for i, line in enumerate(lines) if '"src":"iw"' in line]
    first, second = json.loads(lines[iw[0]]), json.loads(lines[iw[1]])
    lines[iw[1]] = json.dumps({**first, "t": second["t"]}) + "\n"
    repeated = tmp_path / "repeated.jsonl"
    repeated.write_text("".join(lines), encoding="utf-8")
    code, skipped, err = _run([*argv, str(repeated)], capsys)
    assert code == 0 and "1 stale scans" in err
    code, used, err = _run([*argv, "--no-skip-stale", str(repeated)], capsys)
    assert code == 0 and "0 stale scans" in err
    assert len(used.splitlines()) == len(skipped.splitlines()) + 1


def test_cli_missing_map_exits_1(short_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(["replay", str(short_log), "--map", "/nonexistent/map.json"], capsys)
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and err.startswith("haskond replay: error:")
    assert "map.json" in err


@pytest.mark.parametrize(
    "content",
    [
        "not json at all\n",
        '{"format":"rfkon-session","version":99,"robot":{}}\n',
    ],
    ids=["no-header", "bad-version"],
)
def test_cli_corrupt_log_exits_1(
    content: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "bad.jsonl"
    log.write_text(content, encoding="utf-8")
    code, _, err = _run(["replay", str(log), "--map", str(MAPS / "paper_synthetic.json")], capsys)
    assert code == 1
    assert err.splitlines()[-1].startswith("haskond replay: error:")
    assert "bad.jsonl" in err.splitlines()[-1]


def _replay_cli(run_haskond: Any, log: Path, *extra: str) -> Any:
    proc = run_haskond("replay", str(log), "--map", str(MAPS / "paper_synthetic.json"), *extra)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.mark.parametrize(
    "bad_line",
    [
        b'{"t": "soon", "src": "dsk"}\n',
        b"\xff\xfe not UTF-8\n",
        b'{"t": 5000.1, "src\n',
        b"[" * 100_000 + b"\n",  # RecursionError in json.loads
        b'{"t": 1' + b"0" * 400 + b', "src": "truth", "x": 0, "y": 0, "theta": 0}\n',
    ],
    ids=["bad-record", "not-utf8", "cut-short", "nested-deep", "huge-time"],
)
def test_cli_corrupt_middle_line_is_skipped_and_counted(
    run_haskond: Any, short_log: Path, tmp_path: Path, bad_line: bytes
) -> None:
    """Before: the replay stopped at the corrupt line (exit 1 after the poses before it);
    now the line is skipped with a warning naming it, the summary counts it, and the poses
    are those of the log without it."""
    lines = short_log.read_bytes().splitlines(keepends=True)
    log = tmp_path / "bad.jsonl"
    log.write_bytes(b"".join([*lines[:50], bad_line, *lines[50:]]))
    want = _replay_cli(run_haskond, short_log).stdout
    got = _replay_cli(run_haskond, log)
    assert got.stdout == want and len(want.splitlines()) >= 8
    assert "bad.jsonl:51: corrupt record skipped" in got.stderr
    assert "1 corrupt lines skipped (line 51)" in got.stderr


def test_cli_truncated_last_line_is_read_up_to_it(
    run_haskond: Any, short_log: Path, tmp_path: Path
) -> None:
    """A crash mid-write: every complete record is replayed, with a warning."""
    log = tmp_path / "cut.jsonl"
    text = short_log.read_bytes()
    log.write_bytes(text + text.splitlines(keepends=True)[-1][:25])
    want = _replay_cli(run_haskond, short_log).stdout
    got = _replay_cli(run_haskond, log)
    assert got.stdout == want
    assert "cut.jsonl:561: truncated last record ignored" in got.stderr
    assert "1 truncated last line" in got.stderr


def test_cli_repeated_header_is_reported_in_the_summary(
    run_haskond: Any, short_log: Path, tmp_path: Path
) -> None:
    """A restarted writer appending to its log: the second header is skipped and counted."""
    lines = short_log.read_bytes().splitlines(keepends=True)
    log = tmp_path / "restarted.jsonl"
    log.write_bytes(b"".join([*lines[:300], lines[0], *lines[300:]]))
    got = _replay_cli(run_haskond, log)
    assert got.stdout == _replay_cli(run_haskond, short_log).stdout
    assert "1 repeated headers" in got.stderr


def test_cli_summary_with_out_dash_goes_to_stderr(run_haskond: Any, short_log: Path) -> None:
    """``--out - --summary``: stdout holds only pose lines, the summary is on stderr."""
    got = _replay_cli(run_haskond, short_log, "--out", "-", "--summary")
    assert all(json.loads(line)["n_particles"] == 1000 for line in got.stdout.splitlines())
    assert "haskond replay: " in got.stderr and "error, all poses" in got.stderr
    assert "global-localisation start" in got.stderr


def test_cli_missing_log_and_binary_log_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    map_arg = ["--map", str(MAPS / "paper_synthetic.json")]
    assert _run(["replay", str(tmp_path / "none.jsonl"), *map_arg], capsys)[0] == 1
    binary = tmp_path / "bin.jsonl"
    binary.write_bytes(b"\xff\xfe\x00garbage\n")
    code, _, err = _run(["replay", str(binary), *map_arg], capsys)
    assert code == 1 and err.startswith("haskond replay: error:")


@pytest.mark.parametrize(
    "extra",
    [["--particles", "0"], ["--particles", "many"], ["--speed", "-1"], ["--bogus"]],
)
def test_cli_bad_arguments_exit_2(
    extra: list[str], short_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["replay", str(short_log), "--map", str(MAPS / "paper_synthetic.json"), *extra])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["replay", str(short_log)])  # --map is required
    assert exc.value.code == 2
    capsys.readouterr()


def test_python_m_haskond_replay_subprocess(short_log: Path) -> None:
    """The real entry point: ``python -m haskond replay ... --out -``."""
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "haskond", "replay", str(short_log)),
            *("--map", str(MAPS / "paper_synthetic.json"), "--particles", "100", "--out", "-"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    records = [json.loads(line) for line in proc.stdout.splitlines()]
    assert records and all(r["n_particles"] == 100 for r in records)
    assert "poses in" in proc.stderr


def _events_of(path: Path) -> list[Event]:
    with path.open(encoding="utf-8") as f:
        return list(read_session(f))


def test_localizer_run_equals_handle_loop(short_log: Path, paper_map: RadioMap) -> None:
    events = _events_of(short_log)
    a = Localizer(paper_map, DEFAULT_GEOMETRY, n_particles=100, seed=1)
    b = Localizer(paper_map, DEFAULT_GEOMETRY, n_particles=100, seed=1)
    by_run = [r.to_json() for r in a.run(events)]
    by_handle = [r.to_json() for ev in events for r in b.handle(ev)]
    assert by_run == by_handle and by_run
    assert a.stats == b.stats


# -- the daemon's resets as records: pose resets and map swaps replay like the live run -------


def _with_resets(tmp_path: Path) -> tuple[Path, Path, list[Event]]:
    """The demo session with a pose reset after the 30th scan and a swap to a changed map
    (one AP half a dB stronger) after the 60th, as `haskond run` records them."""
    from haskond.events import MapSwap, PoseReset
    from haskond.sessionlog import SessionWriter

    base = RadioMap.load(MAPS / "paper_synthetic.json")
    rss = np.array(base.rss)
    rss[:, 0] += 0.5
    changed = RadioMap(base.positions, list(base.bssids), rss, base.std)
    changed_path = tmp_path / "changed.json"
    changed.save(changed_path)
    with (SESSIONS / "demo.jsonl").open(encoding="utf-8") as f:
        session = read_session(f)
        header, events = session.header, list(session)
    out: list[Event] = []
    scans = 0
    for ev in events:
        out.append(ev)
        if isinstance(ev, IwText):
            scans += 1
            if scans == 30:
                cov = (0.04, 0.0, 0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.01)
                out.append(PoseReset(ev.t_s, 5.0, 5.0, 0.0, cov, "initialpose"))
            elif scans == 60:
                out.append(MapSwap(ev.t_s, changed.content_hash(), str(changed_path)))
    log = tmp_path / "resets.jsonl"
    with log.open("w", encoding="utf-8") as f:
        writer = SessionWriter(f, header.robot, header.created, dict(header.meta))
        for ev in out:
            writer.write(ev)
    return log, changed_path, out


def test_pose_resets_and_map_swaps_in_a_log_replay_at_their_place(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from haskond.events import MapSwap, PoseReset

    log, changed_path, events = _with_resets(tmp_path)
    base = RadioMap.load(MAPS / "paper_synthetic.json")
    changed = RadioMap.load(changed_path)
    # what the daemon does at these points, called directly on a core
    live = Localizer(base, DEFAULT_GEOMETRY, n_particles=1000, seed=0)
    expected: list[dict[str, Any]] = []
    reset_pose: dict[str, Any] = {}
    for ev in events:
        if isinstance(ev, PoseReset):
            live.set_pose(ev.x, ev.y, ev.theta, np.reshape(ev.cov, (3, 3)))
            recs = [live.record_now(ev.t_s)]
            reset_pose = json.loads(recs[0].to_json())
        elif isinstance(ev, MapSwap):
            live.set_map(changed)
            recs = [live.record_now(ev.t_s)]
        else:
            recs = live.handle(ev)
        expected += [json.loads(r.to_json()) for r in recs]
    assert math.hypot(reset_pose["x"] - 5.0, reset_pose["y"] - 5.0) < 0.1  # the reset took

    argv = ["replay", str(log), "--map", str(MAPS / "paper_synthetic.json"), "--out", "-"]
    # the swap's map found at its recorded source: the replay is the live run, bit for bit
    code, out, err = _run(argv, capsys)
    assert code == 0
    assert [json.loads(line) for line in out.splitlines()] == expected
    assert "resets: 1 poses set, 1 map swaps, 0 map swaps unresolved" in err
    # the source gone: given by --swap-map (matched by content hash), the same poses
    moved = tmp_path / "elsewhere.json"
    changed_path.rename(moved)
    code, out2, err = _run([*argv, "--swap-map", str(moved)], capsys)
    assert code == 0 and out2 == out
    # not given at all: counted, the current map kept; the poses before it still match
    code, out3, err = _run(argv, capsys)
    assert code == 0 and "0 map swaps, 1 map swaps unresolved" in err
    got = [json.loads(line) for line in out3.splitlines()]
    swap_at = next(e.t_s for e in events if isinstance(e, MapSwap))
    before = [r for r in expected if r["t"] < swap_at]
    assert got[: len(before)] == before and got != expected


def _log_with_meta(short_log: Path, tmp_path: Path, meta: dict[str, Any]) -> Path:
    lines = short_log.read_text(encoding="utf-8").splitlines(keepends=True)
    header = json.loads(lines[0])
    header["meta"] = meta
    path = tmp_path / "meta.jsonl"
    path.write_text(json.dumps(header) + "\n" + "".join(lines[1:]), encoding="utf-8")
    return path


RUN_META = {
    "writer": "haskond run 0.1.0",
    "particles": 200,
    "seed": 3,
    "filter_options": {"cov_map_factor": 0.2},
    "publish": "scan",
    "lag_compensation": True,
    "skip_stale": True,
    "max_scan_age_ms": None,
}


@pytest.mark.parametrize(
    ("meta", "extra", "want"),
    [
        (RUN_META, [], "200 particles, seed 3, the header's filter options"),
        (RUN_META, ["--particles", "100", "--seed", "1"], "100 particles, seed 1, the header's"),
        (RUN_META, ["--no-header-options"], "1000 particles, seed 0, default options"),
        ({**RUN_META, "writer": "haskond record"}, [], "1000 particles, seed 0, default options"),
    ],
)
def test_replay_takes_the_live_settings_from_a_daemon_logs_header(
    short_log: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    meta: dict[str, Any],
    extra: list[str],
    want: str,
) -> None:
    log = _log_with_meta(short_log, tmp_path, meta)
    argv = ["replay", str(log), "--map", str(MAPS / "paper_synthetic.json"), "--out", "-"]
    code, out, err = _run([*argv, *extra], capsys)
    assert code == 0 and f"settings: {want}" in err
    n = int(want.split()[0])
    assert {json.loads(line)["n_particles"] for line in out.splitlines()} == {n}
    if want.endswith("the header's filter options") and "--seed" not in extra:
        # the same as the Python API with the header's settings
        with log.open(encoding="utf-8") as f:
            session = read_session(f)
            loc = Localizer(
                RadioMap.load(MAPS / "paper_synthetic.json"),
                session.header.robot,
                n_particles=200,
                seed=3,
                filter_options={"cov_map_factor": 0.2},
            )
            expected = [json.loads(r.to_json()) for r in loc.run(session)]
        assert [json.loads(line) for line in out.splitlines()] == expected


def test_a_bad_setting_in_a_daemon_logs_header_is_a_clear_error(
    short_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _log_with_meta(short_log, tmp_path, {**RUN_META, "filter_options": {"bogus": 1}})
    code, _, err = _run(["replay", str(log), "--map", str(MAPS / "paper_synthetic.json")], capsys)
    assert code == 1 and "header meta" in err and "bogus" in err, err
