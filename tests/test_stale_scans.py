"""No stale evidence (issue 7 §2): a scan identical to the previous one, and readings iw last
saw before the previous applied scan, add nothing; the core skips and counts them.

Inputs: every captured iw output in tests/data/iw/ with at least one dBm reading (real
captures and our variants, byte for byte), replayed as a cache would return it, and
constructed sessions (``haskond.walksim`` with cache repeats).
"""

from __future__ import annotations

import importlib
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from haskond.core import Localizer
from haskond.dsksim import Command, simulate
from haskond.events import IwText
from haskond.odometry import DEFAULT_GEOMETRY
from haskond.radiomap import RadioMap
from haskond.walksim import walk, waypoint_commands
from haskond.wifi import format_scan, parse_scan

ROOT = Path(__file__).resolve().parent.parent
IW = ROOT / "tests" / "data" / "iw"
AGE = re.compile(r"last seen: (\d+) ms")


def _with_readings(path: Path) -> bool:
    text = path.read_text(encoding="utf-8", errors="surrogateescape")
    return any(b.signal_dbm is not None for b in parse_scan(text))


CAPTURES = sorted(p.name for p in IW.glob("*.txt") if _with_readings(p))


def capture(name: str) -> str:
    return (IW / name).read_text(encoding="utf-8", errors="surrogateescape")


def map_for(text: str) -> RadioMap:
    """A 2 x 2-landmark map over 10 x 10 m holding every BSSID of ``text`` (seeded RSS)."""
    bssids = sorted({b.bssid for b in parse_scan(text)})
    rng = np.random.default_rng(len(bssids))
    positions = np.array([[2.0, 2.0], [8.0, 2.0], [2.0, 8.0], [8.0, 8.0]])
    rss = rng.uniform(-85.0, -45.0, size=(4, len(bssids)))
    return RadioMap(positions, bssids, rss, bounds=(0.0, 0.0, 10.0, 10.0))


def localizer(radio_map: RadioMap, **kw: object) -> Localizer:
    return Localizer(
        radio_map,
        DEFAULT_GEOMETRY,
        n_particles=100,
        seed=1,
        filter_options={"model": "nearest"},
        **kw,  # type: ignore[arg-type]
    )


def readings(text: str) -> int:
    return len({b.bssid for b in parse_scan(text) if b.signal_dbm is not None})


def test_there_are_captures() -> None:
    assert len(CAPTURES) >= 20
    assert "booyaa_iw_dev_scan_01.txt" in CAPTURES and "connectbox_iw_dev_scan_0.txt" in CAPTURES


@pytest.mark.parametrize("strip_ages", [False, True], ids=["as-captured", "no-ages"])
@pytest.mark.parametrize("name", CAPTURES)
def test_a_repeated_capture_is_stale(name: str, strip_ages: bool) -> None:
    """The same output twice (``scan dump`` of a cache, or a driver without ages): the
    second adds nothing: no prediction, no update, no record, counted."""
    text = capture(name)
    if strip_ages:
        text = AGE.sub("", text)
    loc = localizer(map_for(text))
    assert len(loc.handle(IwText(10.0, 0, text, "", "wlan0", 8.0))) == 1
    predicts = loc.filter.stats.predicts
    assert loc.handle(IwText(12.0, 0, text, "", "wlan0", 11.0)) == []
    core = loc.stats["core"]
    assert core["stale_scans"] == 1 and core["stale_bss"] == readings(text)
    assert loc.filter.stats.updates == 1 and loc.filter.stats.predicts == predicts


AGED = [n for n in CAPTURES if AGE.search(capture(n))]


@pytest.mark.parametrize("name", AGED)
def test_a_dump_whose_ages_grew_keeps_only_fresh_readings(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """2 s later the cache holds the same BSSs: half refreshed (new dBm, 100 ms old), half
    untouched (ages grown by 2 s). Only the refreshed ones reach the filter."""
    text = capture(name)
    bss = parse_scan(text)
    loc = localizer(map_for(text))
    loc.handle(IwText(10.0, 0, text, "", "wlan0"))
    later = []
    fresh: set[str] = set()
    aged: set[str] = set()
    n_aged = 0  # records with a reading whose age grew
    for i, b in enumerate(bss):
        if b.signal_dbm is not None and i % 2 == 0:
            later.append(replace(b, signal_dbm=b.signal_dbm - 1.0, last_seen_ms=100))
            fresh.add(b.bssid)
        elif b.last_seen_ms is not None:
            later.append(replace(b, last_seen_ms=b.last_seen_ms + 2000))
            if b.signal_dbm is not None:
                aged.add(b.bssid)
                n_aged += 1
        else:
            later.append(b)  # no age: cannot be told stale, kept
    seen: list[set[str]] = []
    real = loc.filter.update
    monkeypatch.setattr(loc.filter, "update", lambda rss: (seen.append(set(rss)), real(rss))[1])
    out = loc.handle(IwText(12.0, 0, format_scan(later), "", "wlan0"))
    core = loc.stats["core"]
    if fresh:
        assert len(out) == 1 and len(seen) == 1
        assert fresh <= seen[0] and not ((aged - fresh) & seen[0])
        assert core["stale_bss"] == n_aged and core["stale_scans"] == 0
    else:  # nothing refreshed: the same readings again, the whole scan is stale
        assert out == [] and seen == [] and core["stale_scans"] == 1


def test_ages_all_zero_with_new_readings_are_fresh() -> None:
    """A driver that always says ``last seen: 0 ms``: new values are a new measurement."""
    text = capture("connectbox_iw_dev_scan_0.txt")
    assert set(AGE.findall(text)) <= {"0", "4"}
    loc = localizer(map_for(text))
    loc.handle(IwText(10.0, 0, text, "", "wlan0"))
    moved = [
        replace(b, signal_dbm=None if b.signal_dbm is None else b.signal_dbm + 2.0)
        for b in parse_scan(text)
    ]
    assert len(loc.handle(IwText(12.0, 0, format_scan(moved), "", "wlan0"))) == 1
    core = loc.stats["core"]
    assert core["stale_scans"] == core["stale_bss"] == 0 and loc.filter.stats.updates == 2


def test_stale_skipping_can_be_turned_off() -> None:
    text = capture("booyaa_iw_dev_scan_01.txt")
    loc = localizer(map_for(text), skip_stale=False)
    assert len(loc.handle(IwText(10.0, 0, text, "", "wlan0"))) == 1
    assert len(loc.handle(IwText(12.0, 0, text, "", "wlan0"))) == 1
    assert loc.stats["core"]["stale_scans"] == loc.stats["core"]["stale_bss"] == 0
    assert loc.filter.stats.updates == 2


def test_a_stale_scan_leaves_the_odometry_pending() -> None:
    text = capture("var_iw4x_states.txt")
    loc = localizer(map_for(text))
    events = simulate(DEFAULT_GEOMETRY, [Command(0.0, 0.3, 0.0)], 3.0).dsk_events()
    for ev in events[:50]:
        loc.handle(ev)
    loc.handle(IwText(1.0, 0, text, "", "wlan0"))
    for ev in events[50:]:
        loc.handle(ev)
    pending = loc.pending_motion
    assert pending[0] > 0.5
    assert loc.handle(IwText(3.0, 0, text, "", "wlan0")) == []
    assert loc.pending_motion == pending


def test_walk_with_cache_repeats_counts_every_repeat() -> None:
    """A walk whose iw sometimes returns the previous run's cache (ages grown): exactly
    those runs are stale, every genuine run is applied."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    synthetic = importlib.import_module("bench.synthetic")
    world = synthetic.paper_world(0)
    radio_map = world.radio_map()
    rng = np.random.default_rng(5)
    cmds = waypoint_commands(rng, 120.0, radio_map.bounds)
    w = walk(
        DEFAULT_GEOMETRY,
        cmds,
        120.0,
        lambda xy, r: synthetic.observe(world, xy, r),
        world.bssids,
        rng,
        repeat_prob=0.3,
    )
    repeats = sum(s.repeated for s in w.scans)
    assert 5 <= repeats < len(w.scans) - 10
    loc = localizer(radio_map)
    records = list(loc.run(w.events))
    core = loc.stats["core"]
    assert core["stale_scans"] == repeats
    assert core["stale_bss"] == sum(len(s.reads) for s in w.scans if s.repeated)
    assert len(records) == loc.filter.stats.updates == len(w.scans) - repeats
    kept = localizer(radio_map, skip_stale=False)
    assert len(list(kept.run(w.events))) == len(w.scans)


def test_back_to_back_runs_keep_readings_taken_just_after_the_start() -> None:
    """A run started 10 ms after the previous one returned: what it read 20 ms after its
    start is new, although within STALE_SLACK_S of the previous end; what it lists from
    before its start is stale."""
    text = capture("var_iw4x_states.txt")  # 4 BSS, ages 100-400 ms
    bss = parse_scan(text)
    loc = localizer(map_for(text))
    loc.handle(IwText(10.0, 0, text, "", "wlan0", 8.0))
    later = [
        replace(b, signal_dbm=(b.signal_dbm or -70.0) - 1.0, last_seen_ms=age)
        for b, age in zip(bss, [1970, 1000, 1995, 2500], strict=True)
    ]  # read at 10.03, 11.0, 10.005 (before the start) and 9.5 (before the last scan)
    (rec,) = loc.handle(IwText(12.0, 0, format_scan(later), "", "wlan0", 10.01))
    assert loc.stats["core"]["stale_bss"] == 2 and rec.scan_aps == 2
