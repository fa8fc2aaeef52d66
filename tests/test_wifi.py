"""haskond.wifi: the iw parser, its inverse, the error mapping and the scan filters.

Golden tests run over ``tests/data/iw/NAME.txt`` beside ``NAME.json`` (the expected BSS
list, one object per record with every field): a new pair is a new test. Real captures
come from ../shared/data/iw (origins in tests/data/README.md); ``var_*`` are ours.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from haskond.errors import HaskondError, ScanError
from haskond.events import IwText
from haskond.wifi import (
    BSS,
    InterfaceDown,
    NoSuchDevice,
    Scan,
    ScanAborted,
    ScanBusy,
    ScanNotPermitted,
    format_scan,
    freq_to_channel,
    is_scan_aborted,
    parse_scan,
    parse_scan_stats,
    raise_for_iw,
    scan_from_iw,
    to_scan,
)

IW = Path(__file__).parent / "data" / "iw"
EXPECTED = sorted(IW.glob("*.json"))
CAPTURES = sorted(p for p in IW.glob("*.txt") if not p.name.endswith(".stderr.txt"))
REAL = [p for p in CAPTURES if not p.name.startswith("var_")]


def read(name: str) -> str:
    """A fixture as text, byte for byte (no newline translation: CRLF stays CRLF)."""
    return (IW / name).read_bytes().decode("utf-8")


# --------------------------------------------------------------------------- golden


@pytest.mark.parametrize("expected", EXPECTED, ids=lambda p: p.stem)
def test_golden(expected: Path) -> None:
    text = expected.with_suffix(".txt").read_bytes().decode("utf-8")
    got = [asdict(b) for b in parse_scan(text)]
    assert got == json.loads(expected.read_text(encoding="utf-8"))


@pytest.mark.parametrize("capture", CAPTURES, ids=lambda p: p.stem)
def test_every_capture_has_expected_records(capture: Path) -> None:
    assert capture.with_suffix(".json").exists(), f"add {capture.stem}.json beside it"


def test_all_real_captures_are_in_the_corpus() -> None:
    names = {p.name for p in IW.glob("*.txt")}
    shared = {
        "booyaa_iw_dev_scan_01.txt", "connectbox_iw_dev_scan_0.txt",
        "connectbox_iw_dev_scan_1.txt", "connectbox_iw_dev_scan_2.txt",
        "connectbox_iw_dev_scan_3.txt", "hnykda_iw_dev_link.txt", "jc_centos7_iw-scan0.txt",
        "jc_centos7_iw-scan2.txt", "rinzlerlabs_no_such_device.stderr.txt",
        "ruwi_iw_one_network.txt", "ruwi_iw_two_different_networks.txt",
    }  # fmt: skip
    assert shared <= names
    readme = (IW.parent / "README.md").read_text(encoding="utf-8")
    assert all(f"`{n}`" in readme for n in shared), "each copied capture needs its README row"


# --------------------------------------------------------------------------- real captures


def test_booyaa_one_associated_among_six() -> None:
    bss = parse_scan(read("booyaa_iw_dev_scan_01.txt"))
    assert len(bss) == 6
    (assoc,) = [b for b in bss if b.associated]
    assert (assoc.bssid, assoc.ssid, assoc.signal_dbm) == ("22:33:44:55:66:77", "world", -42.0)
    assert assoc.state == "associated" and assoc.iface == "wlp2s0"
    assert all(b.privacy for b in bss)


def test_connectbox_empty_file_is_no_records() -> None:
    assert read("connectbox_iw_dev_scan_2.txt") == ""
    assert parse_scan("") == []


def test_connectbox_space_indentation_and_5ghz() -> None:
    bss = {b.ssid: b for b in parse_scan(read("connectbox_iw_dev_scan_0.txt"))}
    assert len(bss) == 9
    assert bss["sevenm"].freq_mhz == 5180.0 and bss["sevenm"].channel == 36
    assert bss["one"].signal_dbm == -48.0 and bss["eight"].last_seen_ms == 4


def test_jc_old_header_with_space() -> None:
    bss = parse_scan(read("jc_centos7_iw-scan0.txt"))
    assert [(b.bssid, b.iface, b.last_seen_ms) for b in bss] == [
        ("00:19:a9:cd:c6:80", "wlan0", 429),
        ("d0:d0:fd:69:ca:70", "wlan0", 328),
    ]


def test_jc_masked_bssid_is_skipped_and_counted_or_kept() -> None:
    text = read("jc_centos7_iw-scan2.txt")
    bss, stats = parse_scan_stats(text)
    assert bss == [] and stats.masked == 1 and stats.blocks == 1
    (kept,), stats = parse_scan_stats(text, keep_masked=True)
    assert kept.bssid == "xx:xx:xx:xx:3e:41" and stats.masked == 1
    # both last-seen forms: the age is the "ms ago" one, the boottime one is kept apart
    assert kept.last_seen_ms == 1410 and kept.last_seen_boottime_ms == 4_206_107
    assert (kept.ssid, kept.freq_mhz, kept.signal_dbm) == ("Troubleshooting", 2412.0, -54.0)


def test_hnykda_link_output_decimal_freq() -> None:
    (b,) = parse_scan(read("hnykda_iw_dev_link.txt"))
    assert (b.bssid, b.ssid, b.freq_mhz, b.signal_dbm) == (
        "fe:dc:ba:98:76:02",
        "SSID-1",
        2412.0,
        -51.0,
    )
    assert b.associated and b.last_seen_ms is None


def test_ruwi_ssids_with_spaces() -> None:
    names = [b.ssid for b in parse_scan(read("ruwi_iw_two_different_networks.txt"))]
    assert names == ["Valparaiso_Guest_House 1", "Valparaiso_Guest_House 2"]
    assert parse_scan(read("ruwi_iw_one_network.txt"))[0].ssid == "Pee Pee Poo Poo Man"


def test_rinzlerlabs_stderr_is_no_such_device() -> None:
    stderr = read("rinzlerlabs_no_such_device.stderr.txt")
    with pytest.raises(NoSuchDevice) as info:
        raise_for_iw(256 - 19, stderr)
    assert info.value.errno == 19 and "No such device" in info.value.iw_message


# --------------------------------------------------------------------------- variants


def _crlf(text: str) -> str:
    return text.replace("\r\n", "\n").replace("\n", "\r\n")


def _spaces(text: str) -> str:
    return re.sub(r"(?m)^\t+", lambda m: " " * 8 * len(m.group()), text)


@pytest.mark.parametrize("capture", CAPTURES, ids=lambda p: p.stem)
def test_line_endings_and_indent_style_do_not_matter(capture: Path) -> None:
    text = capture.read_bytes().decode("utf-8").replace("\r\n", "\n")
    want = parse_scan(text)
    assert parse_scan(_crlf(text)) == want
    assert parse_scan(_spaces(text)) == want


def test_crlf_fixture_really_has_crlf() -> None:
    raw = (IW / "var_crlf.txt").read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n") > 0
    assert parse_scan(raw.decode()) == parse_scan(raw.decode().replace("\r\n", "\n"))


def test_masked_fixture_counts() -> None:
    text = read("var_masked_bssid.txt")
    bss, stats = parse_scan_stats(text)
    assert [b.bssid for b in bss] == ["0a:1b:2c:3d:4e:5f", "00:11:22:33:44:55"]
    assert (stats.blocks, stats.records, stats.masked) == (6, 2, 4)
    kept, _ = parse_scan_stats(text, keep_masked=True)
    assert len(kept) == 6 and kept[2].bssid == "<redacted>"


def test_bad_values_and_orphans_are_counted() -> None:
    _, stats = parse_scan_stats(read("var_preamble_noise.txt"))
    assert stats.orphan_lines == 1 and stats.bad_values == 1
    _, stats = parse_scan_stats(read("var_truncated.txt"))
    assert stats.no_freq == 1


def test_scan_aborted_and_not_connected() -> None:
    assert is_scan_aborted(read("var_scan_aborted.txt"))
    assert not is_scan_aborted(read("booyaa_iw_dev_scan_01.txt"))
    assert parse_scan(read("var_link_not_connected.txt")) == []


@pytest.mark.parametrize(
    ("freq", "channel"),
    [(2412, 1), (2484, 14), (2472, 13), (5180, 36), (5500, 100), (5955, 1), (6115, 33),
     (5935, 2), (4920, 184), (60480, 2), (920.5, None), (0, None), (2412.5, None)],
)  # fmt: skip
def test_channels(freq: float, channel: int | None) -> None:
    assert freq_to_channel(freq) == channel
    assert BSS("02:00:00:00:00:01", freq_mhz=float(freq)).channel == channel


def test_association_flag_and_state_agree() -> None:
    assert BSS("02:00:00:00:00:01", associated=True).state == "associated"
    assert BSS("02:00:00:00:00:01", state="joined").associated
    assert not BSS("02:00:00:00:00:01", state="authenticated").associated
    assert BSS("02:00:00:00:00:01", capability=0x0431).privacy is True
    assert BSS("02:00:00:00:00:01", capability=0x0421).privacy is False
    assert BSS("02:00:00:00:00:01").privacy is None


# --------------------------------------------------------------------------- format_scan


def test_format_scan_looks_like_iw() -> None:
    text = format_scan(
        [
            BSS(
                "02:00:00:00:00:01",
                " café\\",
                2412.0,
                -48.5,
                120,
                True,
                iface="wlan0",
                capability=0x0411,
            )
        ]
    )
    assert text.splitlines() == [
        "BSS 02:00:00:00:00:01(on wlan0) -- associated",
        "\tfreq: 2412",
        "\tbeacon interval: 100 TUs",
        "\tcapability: ESS Privacy ShortSlotTime (0x0411)",
        "\tsignal: -48.50 dBm",
        "\tlast seen: 120 ms ago",
        "\tInformation elements from Probe Response frame:",
        "\tSSID: \\x20caf\\xc3\\xa9\\x5c",
        "\tDS Parameter set: channel 1",
    ]
    assert format_scan([]) == ""


@pytest.mark.parametrize("capture", REAL, ids=lambda p: p.stem)
def test_format_scan_of_real_records_round_trips(capture: Path) -> None:
    bss = parse_scan(capture.read_bytes().decode())
    assert parse_scan(format_scan(bss)) == bss


# --------------------------------------------------------------------------- properties

_MAC = st.lists(st.integers(0, 255), min_size=6, max_size=6).map(
    lambda b: ":".join(f"{x:02x}" for x in b)
)
# Any text (control characters, non-ASCII, long ones too); an all-NUL SSID reads back as
# "" (iw's hidden-network convention), so the generator says so too.
_TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=40).map(
    lambda s: "" if s and set(s) == {"\x00"} else s
)
_FREQ = st.one_of(
    st.sampled_from([2412.0, 2484.0, 5180.0, 5955.0, 6115.0, 60480.0, 0.0]),
    st.integers(0, 100_000).map(float),
    st.integers(0, 10**7).map(lambda khz: khz / 1000),
)
_BSS = st.builds(
    BSS,
    bssid=_MAC,
    ssid=_TEXT,
    freq_mhz=_FREQ,
    signal_dbm=st.one_of(st.none(), st.integers(-12_000, 3_000).map(lambda mbm: mbm / 100)),
    last_seen_ms=st.one_of(st.none(), st.integers(0, 2**32)),
    associated=st.booleans(),
    state=st.sampled_from([None, "associated", "joined", "authenticated", "unknown status: 7"]),
    iface=st.one_of(st.none(), st.from_regex(r"[a-z][a-z0-9_.-]{0,14}", fullmatch=True)),
    capability=st.one_of(st.none(), st.integers(0, 0xFFFF)),
    signal_unspec=st.one_of(st.none(), st.integers(0, 100)),
    last_seen_boottime_ms=st.one_of(st.none(), st.integers(0, 10**12)),
    mesh_id=st.one_of(st.none(), _TEXT),
)


@settings(max_examples=400)
@given(st.lists(_BSS, max_size=6))
def test_parse_inverts_format(bsss: list[BSS]) -> None:
    text = format_scan(bsss)
    back, stats = parse_scan_stats(text)
    assert back == bsss
    assert stats.blocks == len(bsss) and stats.bad_values == stats.masked == 0


@settings(max_examples=300)
@given(st.text())
def test_parse_never_raises_on_any_text(text: str) -> None:
    bss, stats = parse_scan_stats(text)
    assert stats.records == len(bss) <= stats.blocks
    parse_scan_stats(text, keep_masked=True)


@settings(max_examples=200)
@given(
    st.sampled_from(CAPTURES),
    st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(["drop", "dup", "cut", "junk"]))),
    st.text(max_size=12),
)
def test_parse_never_raises_on_damaged_captures(
    capture: Path, edits: list[tuple[int, str]], junk: str
) -> None:
    lines = capture.read_bytes().decode().split("\n")
    for where, what in edits:
        if not lines:
            break
        i = where % len(lines)
        if what == "drop":
            del lines[i]
        elif what == "dup":
            lines.insert(i, lines[i])
        elif what == "cut":
            lines[i] = lines[i][: where % (len(lines[i]) + 1)]
        else:
            lines.insert(i, junk)
    bss, stats = parse_scan_stats("\n".join(lines))
    assert all(isinstance(b, BSS) for b in bss) and stats.records == len(bss)


# --------------------------------------------------------------------------- WPS strings

# iw prints these WPS attributes with printf("%.*s"): the AP's own bytes, unescaped.
WPS_STRING = re.compile(
    r"( \* (?:Device name|Manufacturer|Model|Model Number|Serial Number): )(.*)"
)
WITH_WPS = [p for p in REAL if WPS_STRING.search(p.read_text(encoding="utf-8"))]
FORGED = "var_booyaa_wps_forged_device_name.txt"


def test_forged_bss_in_a_wps_device_name_is_not_a_record() -> None:
    # booyaa's first Device name edited to a 97-byte fake record at -20 dBm: the parser
    # before the WPS rule returned it as a 7th AP, between the first two.
    text = read(FORGED)
    fake = text.split("Device name: ", 1)[1].split("\t\t * Config methods", 1)[0]
    assert len(fake.encode()) == 97 + 1 and "\nBSS 02:00:00:00:00:01(on wlp2s0)\n" in fake
    bss, stats = parse_scan_stats(text)
    assert bss == parse_scan(read("booyaa_iw_dev_scan_01.txt"))
    assert "02:00:00:00:00:01" not in {b.bssid for b in bss}
    assert (stats.blocks, stats.records, stats.forged) == (6, 6, 1)


@pytest.mark.parametrize("capture", CAPTURES, ids=lambda p: p.stem)
def test_no_header_of_a_capture_is_taken_for_a_forged_one(capture: Path) -> None:
    # the goldens pin every record of every capture; this says the WPS rule dropped none
    _, stats = parse_scan_stats(capture.read_bytes().decode("utf-8"))
    assert stats.forged == (1 if capture.name == FORGED else 0)


def test_the_real_captures_have_wps_strings_before_a_header() -> None:
    # the injection property below is only worth something on captures where a real
    # header follows a WPS string closely (81 to 160 bytes after a Device name)
    assert {p.name for p in WITH_WPS} >= {
        "booyaa_iw_dev_scan_01.txt",
        "connectbox_iw_dev_scan_0.txt",
        "connectbox_iw_dev_scan_3.txt",
        "ruwi_iw_two_different_networks.txt",
    }


_MAC_TEXT = st.lists(st.sampled_from("0123456789abcdef"), min_size=12, max_size=12).map(
    lambda h: ":".join("".join(h[i : i + 2]) for i in range(0, 12, 2))
)
_FAKE_LINE = st.one_of(
    _MAC_TEXT.map(lambda m: f"BSS {m}(on wlan0)"),
    _MAC_TEXT.map(lambda m: f"BSS {m} -- associated"),
    st.sampled_from(
        [
            "\tTSF: 0 usec (0d, 00:00:00)",
            "\tfreq: 2412",
            "\tbeacon interval: 100 TUs",
            "\tcapability: ESS (0x0001)",
            "\tsignal: -20.00 dBm",
            "\tlast seen: 0 ms ago",
            "\tlast seen: 12.345s [boottime]",
            "\tInformation elements from Probe Response frame:",
            "\tSSID: evil",
            "\tMESH ID: evil",
            "\tWPS:\t * Version: 1.0",
            "\t\t * Config methods: PBC",
            "\t\t * RF Bands: 0x1",
            "\t\t * Unknown TLV (0x1049, 6 bytes): 00 37 2a 00 01 20",
            "",
        ]
    ),
    st.text(st.characters(blacklist_characters="\x00\n"), max_size=20),
)
# one WPS attribute holds at most 247 bytes (WPS data <= 251, minus its 4-byte header);
# printf stops at a NUL, so iw never prints one
_WPS_VALUE = st.one_of(
    st.text(st.characters(blacklist_characters="\x00"), max_size=80),
    st.lists(_FAKE_LINE, max_size=12).map("\n".join),
).filter(lambda v: len(v.encode("utf-8", "surrogatepass")) <= 247)


@settings(max_examples=300)
@given(st.sampled_from(WITH_WPS), st.integers(0, 10**6), _WPS_VALUE)
def test_text_in_a_wps_string_never_adds_or_changes_a_bss(
    capture: Path, which: int, value: str
) -> None:
    text = capture.read_bytes().decode("utf-8")
    fields = list(WPS_STRING.finditer(text))
    m = fields[which % len(fields)]
    hostile = text[: m.start(2)] + value + text[m.end(2) :]
    want = parse_scan(text)
    got = parse_scan(hostile)
    # every record is one of the capture's own, in order: nothing added, nothing altered
    it = iter(want)
    assert all(any(g == w for w in it) for g in got), (value, got)
    if not WPS_STRING.search(value) and "\\" not in value and "\r" not in value:
        # a value that opens no second reach and is no longer than it looks drops nothing
        assert got == want


_NO_SIGNAL = (
    "BSS 02:00:00:00:00:0a(on wlan0)\n"
    "\tfreq: 2412\n"
    "\tbeacon interval: 100 TUs\n"
    "\tlast seen: 10 ms ago\n"
    "\tInformation elements from Probe Response frame:\n"
    "\tSSID: quiet\n"
    "\tWPS:\t * Version: 1.0\n"
    "\t\t * Device name: {}\n"
    "\t\t * Config methods: PBC\n"
    "\t\t * RF Bands: 0x1\n"
    "\t\t * Unknown TLV (0x1049, 6 bytes): 00 37 2a 00 01 20\n"
    "\tExtended capabilities:\n"
    "\t\t * HT Information Exchange Supported\n"
)


@settings(max_examples=200)
@given(_WPS_VALUE)
def test_text_in_a_wps_string_never_fills_a_field_the_record_lacks(value: str) -> None:
    # a record without a signal line is read by the general line walk, which would take
    # the first top-level "signal:" it meets: one in the AP's WPS text must not count.
    # (The lines after the Device name put booyaa's first header 160 bytes on, so its
    # "last seen:" line is beyond the string's 251-byte reach; see docs/iw-scan.md.)
    tail = read("booyaa_iw_dev_scan_01.txt")
    want = parse_scan(_NO_SIGNAL.format("X") + tail)
    assert want[0].signal_dbm is None and want[0].ssid == "quiet" and len(want) == 7
    got = parse_scan(_NO_SIGNAL.format(value) + tail)
    assert got[0] == want[0]
    it = iter(want)
    assert all(any(g == w for w in it) for g in got), (value, got)


# --------------------------------------------------------------------------- raise_for_iw


@pytest.mark.parametrize(
    ("rc", "stderr", "cls", "errno"),
    [
        (240, "command failed: Device or resource busy (-16)\n", ScanBusy, 16),
        (-16, "", ScanBusy, 16),
        (240, "", ScanBusy, 16),
        (255, "command failed: Operation not permitted (-1)\n", ScanNotPermitted, 1),
        (-1, "", ScanNotPermitted, 1),
        (156, "command failed: Network is down (-100)\n", InterfaceDown, 100),
        (237, "command failed: No such device (-19)\n", NoSuchDevice, 19),
        (-19, "command failed: No such device (-19)", NoSuchDevice, 19),
        (240, "command failed: Das Gerät oder die Ressource ist belegt (-16)", ScanBusy, 16),
        (2, "Device or resource busy", ScanBusy, 16),
        (1, "Operation not permitted", ScanNotPermitted, 1),
        (234, "command failed: Invalid argument (-22)\n", ScanError, 22),
        (250, "command failed: No such device or address (-6)\n", ScanError, 6),
        (1, "Usage:\tiw [options] command\n", ScanError, None),
        (161, "", ScanError, 95),
    ],
)
def test_raise_for_iw(rc: int, stderr: str, cls: type[ScanError], errno: int | None) -> None:
    with pytest.raises(ScanError) as info:
        raise_for_iw(rc, stderr)
    err = info.value
    assert type(err) is cls
    assert isinstance(err, HaskondError)
    assert (err.rc, err.errno) == (rc, errno)  # type: ignore[attr-defined]
    assert str(rc) in str(err)
    if stderr.strip():
        assert stderr.split()[-1] in str(err)


def test_raise_for_iw_success() -> None:
    assert raise_for_iw(0, "") is None
    assert raise_for_iw(0, "warning: something\n") is None


# --------------------------------------------------------------------------- Scan, to_scan


def _bss(n: int, ssid: str, signal: float | None, age: int | None) -> BSS:
    return BSS(f"02:00:00:00:00:{n:02x}", ssid, 2412.0, signal, age)


def test_to_scan_filters_by_age_and_allow_lists() -> None:
    bsss = [_bss(1, "a", -40.0, 100), _bss(2, "b", -50.0, 5000), _bss(3, "c", -60.0, None)]
    scan = to_scan(bsss, 12.5, 1.7e9, "wlan0", max_age_ms=1000)
    assert [b.ssid for b in scan.bss] == ["a", "c"] and scan.n_stale == 1
    assert (scan.t_s, scan.wall_s, scan.iface) == (12.5, 1.7e9, "wlan0")
    scan = to_scan(bsss, 0.0, allow_bssids=["02:00:00:00:00:02".upper()], allow_ssids=["c"])
    assert [b.ssid for b in scan.bss] == ["b", "c"] and scan.n_unlisted == 1
    assert to_scan(bsss, 0.0, allow_bssids=[]).bss == ()
    assert to_scan(bsss, 0.0).bss == tuple(bsss)


def test_an_age_equal_to_the_limit_is_kept() -> None:
    bsss = [_bss(1, "at", -40.0, 1000), _bss(2, "over", -50.0, 1001)]
    scan = to_scan(bsss, 0.0, max_age_ms=1000)
    assert [b.ssid for b in scan.bss] == ["at"] and scan.n_stale == 1


def test_rss_skips_missing_signals_and_keeps_strongest_duplicate() -> None:
    scan = Scan(
        1.0, None, "wlan0", (_bss(1, "a", -70.0, 1), _bss(1, "a", -60.0, 2), _bss(2, "b", None, 1))
    )
    assert scan.rss() == {"02:00:00:00:00:01": -60.0}


def test_scan_from_iw_replays_the_recorded_run() -> None:
    text = read("booyaa_iw_dev_scan_01.txt")
    scan = scan_from_iw(IwText(3.0, 0, text, "", "wlp2s0"), max_age_ms=6000)
    assert (scan.t_s, scan.iface, len(scan.bss), scan.n_stale) == (3.0, "wlp2s0", 3, 3)
    with pytest.raises(ScanBusy):
        scan_from_iw(IwText(3.0, 240, "", "command failed: Device or resource busy (-16)"))
    with pytest.raises(ScanAborted):
        scan_from_iw(IwText(3.0, 0, "scan aborted!\n"))
    assert scan_from_iw(IwText(3.0, 0, "")).bss == ()


def test_bytes_are_decoded_like_the_scanner_does() -> None:
    raw = (
        b"BSS 02:00:00:00:00:01(on wlan0)\n\tfreq: 2412\n\tsignal: -40.00 dBm\n"
        b"\tlast seen: 1 ms ago\n\tSSID: caf\xc3\xa9\\x21 \xff\n"
    )
    (b,) = parse_scan(raw)
    assert b.ssid == "café! \ufffd"  # raw UTF-8 kept, escapes decoded, bad byte replaced


@settings(max_examples=200)
@given(st.binary())
def test_parse_never_raises_on_any_bytes(raw: bytes) -> None:
    parse_scan_stats(raw)
