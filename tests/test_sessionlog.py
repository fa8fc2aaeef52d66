"""haskond.sessionlog: format round trips, truncation, bad headers, monotonic writes, pacing."""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from haskond.dsk import FrameParser
from haskond.errors import SessionLogError
from haskond.events import DskBytes, IwText, MapSwap, PoseReset, Truth
from haskond.odometry import DEFAULT_GEOMETRY, RobotGeometry
from haskond.sessionlog import (
    FORMAT,
    VERSION,
    SessionWriter,
    UnknownSourceError,
    decode_header,
    decode_line,
    encode_event,
    encode_header,
    pace,
    read_session,
)

CREATED = "2026-01-02T03:04:05+00:00"

times = st.floats(0, 1e7, allow_nan=False)
finite = st.floats(-1e6, 1e6, allow_nan=False)
events_st = st.one_of(
    st.builds(DskBytes, times, st.binary(max_size=300)),
    st.builds(IwText, times, st.integers(-200, 255), st.text(), st.text(), st.text(max_size=16)),
    st.builds(Truth, times, finite, finite, finite),
    st.builds(
        PoseReset,
        times,
        finite,
        finite,
        finite,
        st.tuples(*[finite] * 9),
        st.text(max_size=20),
    ),
    st.builds(MapSwap, times, st.text(max_size=16), st.text(max_size=40)),
)


def write_log(events: list, meta: dict | None = None) -> str:
    buf = io.StringIO()
    writer = SessionWriter(buf, DEFAULT_GEOMETRY, CREATED, meta)
    for ev in events:
        writer.write(ev)
    return buf.getvalue()


def read_all(text: str) -> tuple:
    reader = read_session(io.StringIO(text))
    return reader, list(reader)


@given(events_st)
def test_event_round_trip(event: DskBytes | IwText | Truth | PoseReset | MapSwap) -> None:
    line = encode_event(event)
    assert "\n" not in line and line.isascii()
    assert decode_line(line) == event


def test_every_byte_value_survives() -> None:
    data = bytes(range(256)) * 2
    assert decode_line(encode_event(DskBytes(1.0, data))) == DskBytes(1.0, data)


@given(st.lists(events_st, max_size=20))
def test_log_round_trip_in_order(events: list) -> None:
    events = sorted(events, key=lambda e: e.t_s)
    reader, got = read_all(write_log(events, {"note": "hall B"}))
    assert got == events
    assert reader.header.robot == DEFAULT_GEOMETRY
    assert reader.header.meta == {"note": "hall B"}
    assert reader.header.created == CREATED
    assert reader.stats.records == len(events) and reader.stats.truncated == 0


def test_documented_example_lines_parse() -> None:
    # The record lines shown in docs/session-log.md.
    assert decode_line('{"t":12.5,"src":"dsk","data":"$ENC,1,20,0,0*7B\\r\\n"}') == DskBytes(
        12.5, b"$ENC,1,20,0,0*7B\r\n"
    )
    assert decode_line('{"t":1,"src":"dsk","data":"\\u0000\\u00ff"}') == DskBytes(1.0, b"\x00\xff")
    assert decode_line(
        '{"t":12.6,"src":"iw","rc":-16,"text":"","stderr":"command failed: Device or '
        'resource busy (-16)","iface":"wlan0"}'
    ) == IwText(12.6, -16, "", "command failed: Device or resource busy (-16)", "wlan0")
    assert decode_line('{"t":3,"src":"truth","x":1.5,"y":-2,"theta":0.25}') == Truth(
        3.0, 1.5, -2.0, 0.25
    )


def test_every_example_in_the_format_doc_parses() -> None:
    doc = (Path(__file__).resolve().parent.parent / "docs" / "session-log.md").read_text()
    headers = [ln for ln in doc.splitlines() if ln.startswith('{"format"')]
    records = [ln for ln in doc.splitlines() if ln.startswith('{"t"')]
    assert len(headers) == 1 and len(records) >= 5
    decode_header(headers[0])
    events = [decode_line(ln) for ln in records]
    frames = FrameParser().feed(b"".join(e.data for e in events if isinstance(e, DskBytes)))
    assert [f.seq for f in frames] == [1, 2]  # the documented checksums are right


def test_header_fields() -> None:
    line = encode_header(RobotGeometry(2048, 0.04, 0.3, 1.0), CREATED, {"k": [1, 2]})
    obj = json.loads(line)
    assert obj["format"] == FORMAT and obj["version"] == VERSION == 1
    assert obj["robot"] == {
        "ticks_per_rev": 2048,
        "wheel_radius_m": 0.04,
        "wheel_base_m": 0.3,
        "max_wheel_speed_mps": 1.0,
    }
    assert decode_header(line).meta == {"k": [1, 2]}


@pytest.mark.parametrize(
    ("first_line", "message"),
    [
        ("", "empty"),
        ("not json", "not JSON"),
        ('{"format":"other","version":1}', "not an rfkon-session"),
        ('{"format":"rfkon-session","version":2,"robot":{}}', "version 2 not supported"),
        ('{"format":"rfkon-session","version":1}', "robot"),
        (
            '{"format":"rfkon-session","version":1,"robot":{"ticks_per_rev":-1,'
            '"wheel_radius_m":0.1,"wheel_base_m":0.2}}',
            "ticks_per_rev",
        ),
    ],
)
def test_bad_header_is_a_clear_error(first_line: str, message: str) -> None:
    with pytest.raises(SessionLogError, match=message):
        read_session(io.StringIO(first_line + "\n" if first_line else ""))


def test_truncated_last_line_is_a_counted_warning(caplog: pytest.LogCaptureFixture) -> None:
    events = [DskBytes(float(i), b"$ENC,%d,0,0,0*00\r\n" % i) for i in range(5)]
    text = write_log(events)
    cut = text[: len(text) - 7]  # the writer was killed inside the last record
    with caplog.at_level(logging.WARNING, logger="haskond.sessionlog"):
        reader, got = read_all(cut)
    assert got == events[:4]
    assert reader.stats.truncated == 1
    assert "truncated" in caplog.text


def test_last_line_without_newline_but_complete_is_kept() -> None:
    events = [Truth(1.0, 0.0, 0.0, 0.0), Truth(2.0, 1.0, 0.0, 0.0)]
    reader, got = read_all(write_log(events).rstrip("\n"))
    assert got == events and reader.stats.truncated == 0


def test_corrupt_line_in_the_middle_is_skipped_with_a_warning_naming_it(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Before: the first corrupt line ended the read with SessionLogError (the replay
    aborted, 51 of 117 poses written)."""
    events = [Truth(float(i), 0.0, 0.0, 0.0) for i in range(5)]
    lines = write_log(events).splitlines(True)
    lines[2] = lines[2][:10] + "\n"  # record 2 of 5, line 3 of the file
    reader = read_session(io.StringIO("".join(lines)), name="run.jsonl")
    with caplog.at_level(logging.WARNING, logger="haskond.sessionlog"):
        got = list(reader)
    assert got == [events[0], *events[2:]]
    assert (reader.stats.corrupt, reader.stats.corrupt_lines) == (1, [3])
    assert (reader.stats.records, reader.stats.truncated) == (4, 0)
    assert "run.jsonl:3: corrupt record skipped" in caplog.text


def test_many_corrupt_lines_are_all_counted_and_the_first_listed() -> None:
    events = [Truth(float(i), 0.0, 0.0, 0.0) for i in range(40)]
    lines = write_log(events).splitlines(True)
    for i in range(2, 40, 2):  # 19 corrupt lines (3, 5, ... of the file), the last intact
        lines[i] = "{garbage\n"
    reader, got = read_all("".join(lines))
    # line i of the file holds event i - 1: events 1, 3, ..., 37 are lost
    assert got == [e for k, e in enumerate(events) if k % 2 == 0 or k == 39]
    assert reader.stats.corrupt == 19
    assert reader.stats.corrupt_lines == list(range(3, 3 + 2 * 10, 2))


def test_a_line_that_is_not_utf8_is_one_corrupt_record() -> None:
    """Read as bytes (as ``haskond replay`` does), a bad byte spoils one line, not the log."""
    events = [Truth(float(i), 0.0, 0.0, 0.0) for i in range(3)]
    lines = write_log(events).encode().splitlines(True)
    lines.insert(2, b'{"t":1.5,"src":"truth","x":\xff}\n')
    reader = read_session(io.BytesIO(b"".join(lines)), name="run.jsonl")
    assert list(reader) == events
    assert reader.stats.corrupt_lines == [3]


def test_a_repeated_header_of_the_same_robot_is_skipped_and_counted() -> None:
    """A writer restarted on the same file appends its own header (another ``created``
    and ``meta``): the events on both sides are read."""
    first = write_log([Truth(1.0, 0.0, 0.0, 0.0)], meta={"writer": "a"})
    second = write_log([Truth(2.0, 1.0, 0.0, 0.0)], meta={"writer": "b", "run": 2})
    second = second.replace(CREATED, "2026-01-02T04:00:00+00:00")
    reader, got = read_all(first + second)
    assert [e.t_s for e in got] == [1.0, 2.0]
    assert (reader.stats.headers, reader.stats.corrupt) == (1, 0)
    assert reader.header.meta == {"writer": "a"}


def test_a_later_header_of_another_robot_is_a_clear_error() -> None:
    first = write_log([Truth(1.0, 0.0, 0.0, 0.0)])
    other = RobotGeometry(4096, 0.05, 0.3, 2.0)
    buf = io.StringIO()
    SessionWriter(buf, other, CREATED).write(Truth(2.0, 0.0, 0.0, 0.0))
    reader = read_session(io.StringIO(first + buf.getvalue()), name="run.jsonl")
    with pytest.raises(SessionLogError, match=r"run\.jsonl:3: a second header of another robot"):
        list(reader)


def test_unknown_source_is_skipped_and_counted() -> None:
    text = write_log([Truth(1.0, 0.0, 0.0, 0.0)]) + '{"t":2,"src":"imu","ax":0}\n'
    text += encode_event(Truth(3.0, 1.0, 1.0, 1.0)) + "\n"
    reader, got = read_all(text)
    assert [e.t_s for e in got] == [1.0, 3.0]
    assert reader.stats.unknown_src == 1
    with pytest.raises(UnknownSourceError):
        decode_line('{"t":2,"src":"imu"}')


@pytest.mark.parametrize(
    "line",
    [
        '{"t":1,"src":"dsk"}',
        '{"t":1,"src":"dsk","data":"\\u0100"}',
        '{"t":"x","src":"truth","x":0,"y":0,"theta":0}',
        '{"t":1,"src":"iw","rc":"0","text":""}',
        '{"t":1,"src":"truth","x":0,"y":0}',
        '{"t":1,"src":"pose","x":0,"y":0,"theta":0,"cov":[1,0,0,0,1,0,0,0]}',
        '{"t":1,"src":"pose","x":0,"y":0,"theta":0,"cov":[1,0,0,0,1,0,0,0,"a"]}',
        '{"t":1,"src":"pose","x":0,"y":0,"theta":0}',
        '{"t":1,"src":"map","source":"m.json"}',
        "[1, 2]",
    ],
)
def test_bad_records(line: str) -> None:
    with pytest.raises(SessionLogError):
        decode_line(line)


def test_writer_keeps_timestamps_monotonic_and_flushes() -> None:
    class Recorder(io.StringIO):
        flushes = 0

        def flush(self) -> None:
            self.flushes += 1
            super().flush()

    buf = Recorder()
    writer = SessionWriter(buf, DEFAULT_GEOMETRY, CREATED)
    written = [
        writer.write(DskBytes(10.0, b"a")),
        writer.write(IwText(9.5, 0, "BSS", "", "wlan0")),  # stamped earlier, arrived later
        writer.write(DskBytes(10.2, b"b")),
    ]
    assert [e.t_s for e in written] == [10.0, 10.0, 10.2]
    assert writer.stats.clamped == 1
    assert writer.stats.by_src == {"dsk": 2, "iw": 1}
    assert buf.flushes == 4  # header + one per record
    _, got = read_all(buf.getvalue())
    assert got == written


def test_reader_refuses_timestamps_going_back() -> None:
    text = write_log([Truth(5.0, 0, 0, 0)]) + encode_event(Truth(4.0, 0, 0, 0)) + "\n"
    text += encode_event(Truth(6.0, 0, 0, 0)) + "\n"
    with pytest.raises(SessionLogError, match="goes back"):
        read_all(text)


def test_non_finite_values_are_refused() -> None:
    with pytest.raises(SessionLogError):
        encode_event(Truth(1.0, float("nan"), 0.0, 0.0))
    with pytest.raises(SessionLogError):
        encode_event(DskBytes(float("inf"), b""))


class FakeClock:
    """Time that only moves when the code under test sleeps."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def _ticks(times: list[float]) -> list[Truth]:
    return [Truth(t, 0.0, 0.0, 0.0) for t in times]


@pytest.mark.parametrize(
    ("speed", "expected_sleeps"),
    [(1.0, [0.5, 1.5, 1.0]), (2.0, [0.25, 0.75, 0.5]), (0.5, [1.0, 3.0, 2.0])],
)
def test_pace_follows_the_timestamps(speed: float, expected_sleeps: list[float]) -> None:
    fake = FakeClock()
    events = _ticks([100.0, 100.5, 102.0, 103.0])
    assert list(pace(events, speed, sleep=fake.sleep, clock=fake.clock)) == events
    assert fake.sleeps == pytest.approx(expected_sleeps)


@pytest.mark.parametrize("speed", [None, 0])
def test_pace_as_fast_as_possible_never_sleeps(speed: float | None) -> None:
    events = _ticks([1.0, 50.0])
    assert list(pace(events, speed)) == events


def test_pace_does_not_sleep_for_a_late_consumer() -> None:
    fake = FakeClock()
    out = []
    for ev in pace(_ticks([0.0, 1.0, 2.0, 3.0]), 1.0, sleep=fake.sleep, clock=fake.clock):
        out.append(ev)
        if ev.t_s == 0.0:
            fake.now += 2.5  # the consumer took 2.5 s over the first event
    assert len(out) == 4
    assert fake.sleeps == pytest.approx([0.5])  # only event 3 had to wait


def test_pace_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        list(pace(_ticks([1.0]), -1.0, sleep=lambda s: None, clock=lambda: 0.0))
    with pytest.raises(ValueError):
        list(pace(_ticks([1.0]), 1.0))
