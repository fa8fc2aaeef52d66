"""haskond.scanner through the real subprocess path, with a fake ``iw`` on PATH.

The fake (tests/fake_iw.py) is a real executable; each test programs what it prints,
its exit status and how long it sleeps. Backoff sleeps are injected (recorded, never
slept); only the timeout test waits, for half a second.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from haskond.errors import ScanError
from haskond.events import IwText
from haskond.scanner import (
    InterfaceDown,
    IwNotFound,
    NoSuchDevice,
    ScanBusy,
    Scanner,
    ScanNotPermitted,
    ScanTimeout,
)

Step = dict[str, Any]
HERE = Path(__file__).parent
IW = HERE / "data" / "iw"
BUSY = {"stderr": "command failed: Device or resource busy (-16)\n", "rc": 240}
EPERM = {"stderr": "command failed: Operation not permitted (-1)\n", "rc": 255}
DOWN = {"stderr": "command failed: Network is down (-100)\n", "rc": 156}
NODEV = {"stderr": (IW / "rinzlerlabs_no_such_device.stderr.txt").read_text(), "rc": 237}
SIX = {"stdout_file": str(IW / "booyaa_iw_dev_scan_01.txt")}  # 6 APs, ages 3.7-7.0 s
EMPTY = {"stdout_file": str(IW / "connectbox_iw_dev_scan_2.txt")}  # a 0-byte capture


class FakeIw:
    """Controls the fake ``iw`` installed first on PATH."""

    def __init__(self, root: Path) -> None:
        self.bin = root / "bin"
        self.bin.mkdir()
        self.control = root / "fake_iw.json"
        self.log = root / "fake_iw_calls.jsonl"
        exe = self.bin / "iw"
        exe.write_text(
            f"#!{sys.executable}\nimport runpy\n"
            f"runpy.run_path({str(HERE / 'fake_iw.py')!r}, run_name='__main__')\n"
        )
        exe.chmod(0o755)
        self.program()

    def program(self, trigger: Sequence[Step] = (), dump: Sequence[Step] = ()) -> None:
        """Steps for ``scan`` and ``scan dump`` calls; the last step of each repeats."""
        self.control.write_text(
            json.dumps({"log": str(self.log), "trigger": list(trigger), "dump": list(dump)})
        )

    def calls(self) -> list[list[str]]:
        """argv (after the program name) of every call so far."""
        if not self.log.exists():
            return []
        return [json.loads(line)["argv"] for line in self.log.read_text().splitlines()]


@pytest.fixture
def fake_iw(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> FakeIw:
    fake = FakeIw(tmp_path)
    monkeypatch.setenv("PATH", f"{fake.bin}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.setenv("FAKE_IW_CONTROL", str(fake.control))
    return fake


class Sleeps(list[float]):
    """An injected ``sleep`` that records instead of waiting."""

    def __call__(self, seconds: float) -> None:
        self.append(seconds)


def scanner(**kw: Any) -> Scanner:
    kw.setdefault("sleep", Sleeps())
    kw.setdefault("clock", lambda: 12.5)
    kw.setdefault("wall_clock", lambda: 1_700_000_000.0)
    return Scanner("wlan0", **kw)


# --------------------------------------------------------------------------- success paths


def test_success(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[SIX])
    s = scanner()
    scan = s.scan()
    assert (scan.t_s, scan.wall_s, scan.iface, len(scan.bss)) == (12.5, 1.7e9, "wlan0", 6)
    assert scan.rss()["22:33:44:55:66:77"] == -42.0 and len(scan.rss()) == 6
    assert fake_iw.calls() == [["dev", "wlan0", "scan"]]
    assert (s.stats.runs, s.stats.scans, s.stats.bss, s.stats.empty) == (1, 1, 6, 0)
    assert s.stats.failures == {}


def test_trigger_options_reach_iw(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[SIX])
    scanner(flush=True, freqs_mhz=[2412, 2437], passive=True).scan()
    assert fake_iw.calls() == [["dev", "wlan0", "scan", "flush", "freq", "2412", "2437", "passive"]]


def test_dump_mode(fake_iw: FakeIw) -> None:
    fake_iw.program(dump=[SIX])
    s = scanner(mode="dump", flush=True, passive=True)
    assert len(s.scan().bss) == 6
    assert fake_iw.calls() == [["dev", "wlan0", "scan", "dump"]]


def test_capture_is_raw_and_never_parses(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[{**BUSY, "stdout": "BSS not parsed\n"}])
    run = scanner().capture()
    assert run == IwText(12.5, 240, "BSS not parsed\n", BUSY["stderr"], "wlan0", t_start_s=12.5)


def test_empty_output_is_an_empty_scan(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[EMPTY])
    s = scanner()
    scan = s.scan()
    assert scan.bss == () and scan.rss() == {}
    assert (s.stats.scans, s.stats.empty, s.stats.failures) == (1, 1, {})


def test_non_utf8_output_does_not_break_the_scan(fake_iw: FakeIw, tmp_path: Path) -> None:
    # iw prints some element texts (WPS device names) raw: any bytes can come out
    out = tmp_path / "raw.txt"
    out.write_bytes(
        (IW / "ruwi_iw_one_network.txt").read_bytes() + b"\tWPS:\t * Device: \xff\xc3(\n"
    )
    fake_iw.program(trigger=[{"stdout_file": str(out)}])
    run = scanner().capture()
    assert "\\xff\\xc3(" in run.text
    assert [b.ssid for b in scanner().scan().bss] == ["Pee Pee Poo Poo Man"]


# --------------------------------------------------------------------------- busy


def test_busy_then_success_retries_with_backoff(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[BUSY, BUSY, SIX])
    sleeps = Sleeps()
    s = scanner(sleep=sleeps, backoff_s=0.25)
    assert len(s.scan().bss) == 6
    assert sleeps == [0.25, 0.5]
    assert (s.stats.busy_retries, s.stats.runs, s.stats.failures) == (2, 3, {})


def test_busy_forever_gives_up_after_the_budget(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[BUSY])
    sleeps = Sleeps()
    s = scanner(sleep=sleeps, busy_retries=3, backoff_s=1.0, backoff_max_s=2.5)
    with pytest.raises(ScanBusy) as info:
        s.scan()
    assert info.value.errno == 16 and info.value.rc == 240
    assert sleeps == [1.0, 2.0, 2.5]  # doubling, capped
    assert (s.stats.busy_retries, s.stats.runs, s.stats.failures) == (3, 4, {"busy": 1})


def test_aborted_scan_is_retried_like_busy(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[{"stdout": "scan aborted!\n"}, SIX])
    s = scanner()
    assert len(s.scan().bss) == 6
    assert s.stats.busy_retries == 1


# --------------------------------------------------------------------------- not permitted


def test_not_permitted_falls_back_to_dump(
    fake_iw: FakeIw, caplog: pytest.LogCaptureFixture
) -> None:
    fake_iw.program(trigger=[EPERM], dump=[SIX])
    s = scanner()
    with caplog.at_level(logging.WARNING, logger="haskond.scanner"):
        assert len(s.scan().bss) == 6
    assert s.mode == "dump" and s.stats.fallbacks == 1 and s.stats.failures == {}
    assert "CAP_NET_ADMIN" in caplog.text and "AmbientCapabilities=CAP_NET_ADMIN" in caplog.text
    assert len(s.scan().bss) == 6  # from then on: dump only
    assert fake_iw.calls() == [
        ["dev", "wlan0", "scan"],
        ["dev", "wlan0", "scan", "dump"],
        ["dev", "wlan0", "scan", "dump"],
    ]
    assert s.stats.fallbacks == 1


def test_not_permitted_in_dump_mode_is_raised(fake_iw: FakeIw) -> None:
    fake_iw.program(dump=[EPERM])
    s = scanner(mode="dump")
    with pytest.raises(ScanNotPermitted):
        s.scan()
    assert s.stats.failures == {"not_permitted": 1}


# --------------------------------------------------------------------------- interface problems


def test_no_such_device_raises_then_recovers(
    fake_iw: FakeIw, caplog: pytest.LogCaptureFixture
) -> None:
    fake_iw.program(trigger=[NODEV])
    s = scanner()
    with caplog.at_level(logging.INFO, logger="haskond.scanner"):
        for _ in range(3):  # the daemon calls again at each scan interval
            with pytest.raises(NoSuchDevice) as info:
                s.scan()
        fake_iw.program(trigger=[SIX])  # the USB dongle is back
        assert len(s.scan().bss) == 6
    assert info.value.errno == 19 and "No such device (-19)" in str(info.value)
    assert s.stats.failures == {"no_such_device": 3}
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1  # one warning per failure streak, not per interval
    assert "works again" in caplog.text


def test_interface_down(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[DOWN])
    s = scanner()
    with pytest.raises(InterfaceDown) as info:
        s.scan()
    assert info.value.errno == 100 and s.stats.failures == {"interface_down": 1}
    assert s.stats.busy_retries == 0 and len(fake_iw.calls()) == 1


def test_unknown_failure_is_a_plain_scan_error(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[{"stderr": "command failed: Invalid argument (-22)\n", "rc": 234}])
    s = scanner()
    with pytest.raises(ScanError) as info:
        s.scan()
    assert type(info.value) is ScanError
    assert "command failed: Invalid argument (-22)" in str(info.value)
    assert info.value.rc == 234  # type: ignore[attr-defined]
    assert s.stats.failures == {"other": 1}


# --------------------------------------------------------------------------- iw itself


def test_iw_missing_from_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    s = scanner()
    with pytest.raises(IwNotFound) as info:
        s.scan()
    assert "iw" in str(info.value) and "apt install iw" in str(info.value)
    assert isinstance(info.value.__cause__, FileNotFoundError)
    assert s.stats.failures == {"not_found": 1}
    with pytest.raises(IwNotFound):
        scanner(iw=str(tmp_path / "no" / "iw")).capture()


def test_timeout(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[{"sleep_s": 30, **SIX}])
    s = scanner(timeout_s=0.5)
    with pytest.raises(ScanTimeout) as info:
        s.scan()
    assert "0.5 s" in str(info.value)
    assert s.stats.failures == {"timeout": 1}


# --------------------------------------------------------------------------- filters


def test_max_age_filter(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[SIX])
    s = scanner(max_age_ms=6000)
    scan = s.scan()
    assert sorted(b.last_seen_ms or 0 for b in scan.bss) == [3725, 5939, 5948]
    assert scan.n_stale == 3 and s.stats.stale == 3


def test_max_age_equal_to_a_records_age_keeps_it(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[SIX])
    s = scanner(max_age_ms=5948)  # booyaa's third-freshest record is 5948 ms old
    scan = s.scan()
    assert sorted(b.last_seen_ms or 0 for b in scan.bss) == [3725, 5939, 5948]
    assert scan.n_stale == 3 and s.stats.stale == 3


def test_allow_lists(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[SIX])
    s = scanner(allow_bssids=["22:33:44:55:66:77".upper()], allow_ssids=["foo"])
    scan = s.scan()
    assert sorted(scan.rss()) == ["22:33:44:55:66:77", "33:44:55:66:77:88"]
    assert scan.n_unlisted == 4 and s.stats.unlisted == 4


def test_everything_filtered_counts_as_empty(fake_iw: FakeIw) -> None:
    fake_iw.program(trigger=[SIX])
    s = scanner(allow_ssids=["not-here"])
    assert s.scan().bss == () and s.stats.empty == 1


# --------------------------------------------------------------------------- construction


@pytest.mark.parametrize(
    "kw",
    [{"iface": ""}, {"iface": "wl an0"}, {"mode": "both"}, {"timeout_s": 0}, {"freqs_mhz": [0]},
     {"busy_retries": -1}],
)  # fmt: skip
def test_bad_options_are_refused(kw: dict[str, Any]) -> None:
    iface = kw.pop("iface", "wlan0")
    with pytest.raises(ValueError):
        Scanner(iface, **kw)


def test_style_guide_name_is_the_same_class() -> None:
    from haskond.scanner import IwScanner

    assert IwScanner is Scanner
