"""sensdug.protocol: the KONSENS line format, its validation, acks and line framing."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sensdug.protocol import (
    MAX_LINE_BYTES,
    OVERLONG,
    Ack,
    LineSplitter,
    NodeMessage,
    Position,
    ProtocolError,
    Reading,
    clock_skew_s,
    clock_unset,
    decode_ack,
    decode_line,
    encode_ack,
    encode_line,
)
from sensdug.store import to_document

NOW = 1_765_000_000.0  # the receiver's clock in these tests (Unix s)


def good(**over: Any) -> dict[str, Any]:
    d: dict[str, Any] = {
        "v": 1,
        "msg_id": "n1-0001",
        "node": "n1",
        "tech": "wifi",
        "t": NOW - 5,
        "pos": {"x": 2.4, "y": 3.6, "floor": 0, "map": "lab"},
        "readings": [{"mac": "AA:bb:cc:dd:ee:01", "rss": -61, "freq": 2412, "ssid": "lab"}],
    }
    d.update(over)
    return d


def line(d: Any) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode() + b"\n"


def test_decode_normalises() -> None:
    m = decode_line(line(good()))
    assert m == NodeMessage(
        "n1-0001",
        "n1",
        "wifi",
        NOW - 5,
        (Reading("aa:bb:cc:dd:ee:01", -61.0, 2412, "lab"),),
        Position(2.4, 3.6, 0, "lab"),
    )
    assert isinstance(m.readings[0].rss, float)


def test_bt_message_has_no_freq_or_ssid() -> None:
    m = decode_line(line(good(tech="bt", readings=[{"mac": "aa:bb:cc:dd:ee:02", "rss": -80}])))
    assert m.readings == (Reading("aa:bb:cc:dd:ee:02", -80.0),)
    again = json.loads(encode_line(m))
    assert again["readings"] == [{"mac": "aa:bb:cc:dd:ee:02", "rss": -80.0}]


def test_pos_is_optional_and_token_is_carried() -> None:
    d = good(token="s3cret")
    del d["pos"]
    m = decode_line(line(d))
    assert m.pos is None and m.token == "s3cret"
    assert "pos" not in json.loads(encode_line(m))


BT_WITH_FREQ = [{"mac": "aa:bb:cc:dd:ee:02", "rss": -80, "freq": 2402}]
BAD: list[tuple[Any, str, str]] = [
    # (the line's object, expected code, words in the detail)
    ([1, 2], "invalid", "JSON object"),
    (good(v=2), "invalid", "version"),
    (good(v=True), "invalid", "version"),
    ({k: v for k, v in good().items() if k != "msg_id"}, "invalid", "msg_id is missing"),
    (good(msg_id=""), "invalid", "msg_id must not be empty"),
    (good(msg_id="x" * 129), "invalid", "msg_id longer than 128"),
    (good(msg_id="a\nb"), "invalid", "control character"),
    (good(msg_id=7), "invalid", "msg_id must be a string"),
    (good(node="bad node"), "invalid", "node must match"),
    (good(tech="lora"), "invalid", "tech must be one of"),
    (good(t="now"), "invalid", "t must be a number"),
    (good(t=-12.0), "invalid", "not a Unix time"),
    # numbers no float holds, strings no UTF-8 store holds: invalid, never another error
    (good(t=10**400), "invalid", "t is out of range"),
    (good(pos={"x": 10**400, "y": 2, "floor": 0, "map": "m"}), "invalid", "pos.x is out of range"),
    (good(pos={"x": 1, "y": -(10**400), "floor": 0, "map": "m"}), "invalid", "pos.y is out"),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": -(10**400), "freq": 1, "ssid": ""}]),
        "invalid",
        "readings[0].rss is out of range",
    ),
    (good(v=10**400), "invalid", "version"),
    (good(token="\udc80"), "invalid", "lone surrogate \\udc80"),
    (good(msg_id="\ud800"), "invalid", "lone surrogate \\ud800"),
    (good(pos={"x": 1, "y": 2, "floor": 0, "map": "\udfff"}), "invalid", "lone surrogate"),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": -50, "freq": 1, "ssid": "a\udc80"}]),
        "invalid",
        "lone surrogate \\udc80",
    ),
    ({**good(), "\udc80": 1}, "invalid", "lone surrogate"),
    (good(v=[[[[[[[[[[1]]]]]]]]]]), "invalid", "version [[[[[[[...]]]]]]] (this"),
    (good(readings={}), "invalid", "readings must be an array"),
    (good(readings=[{"mac": "zz", "rss": -50, "freq": 2412, "ssid": ""}]), "invalid", "not a MAC"),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": 5, "freq": 2412, "ssid": ""}]),
        "invalid",
        "outside [-120, 0]",
    ),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": -121, "freq": 2412, "ssid": ""}]),
        "invalid",
        "outside",
    ),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": True, "freq": 2412, "ssid": ""}]),
        "invalid",
        "rss must be a number",
    ),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": -50, "ssid": ""}]),
        "invalid",
        "freq is missing",
    ),
    (
        good(readings=[{"mac": "aa:bb:cc:dd:ee:01", "rss": -50, "freq": 2412.5, "ssid": ""}]),
        "invalid",
        "freq must be an integer",
    ),
    (good(tech="bt", readings=BT_WITH_FREQ), "invalid", "unknown field(s) in readings[0]: freq"),
    (good(pos={"x": 1, "y": 2, "floor": 0}), "invalid", "pos.map is missing"),
    (good(pos={"x": 1, "y": 2, "floor": 0.5, "map": "m"}), "invalid", "pos.floor"),
    (good(extra=1), "invalid", "unknown field(s) in message: extra"),
    (good(token=""), "invalid", "token must not be empty"),
    (
        good(tech="bt", readings=[{"mac": "aa:bb:cc:dd:ee:02", "rss": -80}] * 1001),
        "too_large",
        "1001 readings",
    ),
]


@pytest.mark.parametrize(("doc", "code", "words"), BAD, ids=[b[2] for b in BAD])
def test_bad_messages_name_the_problem(doc: Any, code: str, words: str) -> None:
    with pytest.raises(ProtocolError) as info:
        decode_line(line(doc))
    assert info.value.code == code
    assert words in info.value.detail
    readable = (
        isinstance(doc, dict)
        and isinstance(doc.get("msg_id"), str)
        and words != ("control character")
        and doc["msg_id"].isprintable()  # a lone surrogate is not: it cannot be echoed
    )
    if readable and 0 < len(doc["msg_id"]) <= 128:
        assert info.value.msg_id == doc["msg_id"]


@pytest.mark.parametrize(
    "raw",
    [b"", b"not json", b"\xff\xfe{}", b'{"v": NaN}', b'{"t": Infinity}', b"[" * 60_000, b"{",
     b'{"t": ' + b"9" * 5000 + b"}", b'{"msg_id": "a", "v": ' + b"[" * 900 + b"]" * 900 + b"}"],
)  # fmt: skip
def test_garbage_is_invalid_without_msg_id(raw: bytes) -> None:
    with pytest.raises(ProtocolError) as info:
        decode_line(raw)
    assert info.value.code == "invalid" and info.value.msg_id in (None, "a")


def test_a_valid_surrogate_pair_is_one_character() -> None:
    r = {"mac": "aa:bb:cc:dd:ee:01", "rss": -50, "freq": 2412, "ssid": "\U0001f600"}
    raw = json.dumps(good(readings=[r])).encode()  # ensure_ascii: "\\ud83d\\ude00"
    assert b"\\ud83d\\ude00" in raw
    assert decode_line(raw).readings[0].ssid == "\U0001f600"


def test_a_clock_never_set_is_flagged_not_refused() -> None:
    """Before: t = 12 s (a board without a real-time clock, before NTP) was ``invalid``, a
    do-not-resend code, so SensDug deleted a good scan."""
    m = decode_line(line(good(t=12.0)))
    assert m.t == 12.0 and clock_unset(m.t)
    assert not clock_unset(NOW)
    doc = to_document(m, received_t=NOW)
    assert doc["clock_unset"] is True and doc["received_t"] == NOW
    assert "clock_unset" not in to_document(decode_line(line(good())), received_t=NOW)


def test_a_clock_ahead_is_flagged_not_refused() -> None:
    m = decode_line(line(good(t=NOW + 3600)))  # no clock in decode_line: accepted
    assert m.t == NOW + 3600
    assert clock_skew_s(m.t, NOW) == 3600.0
    assert clock_skew_s(NOW + 300, NOW) is None  # within the default 300 s
    assert clock_skew_s(NOW + 301, NOW, max_future_s=300) == 301.0
    assert clock_skew_s(NOW - 9999, NOW) is None  # behind: not flagged (t is the scan's)


def test_line_limit() -> None:
    d = good(readings=[good()["readings"][0]] * 900)
    raw = line(d)
    assert len(raw) > 1000
    with pytest.raises(ProtocolError) as info:
        decode_line(raw, max_line_bytes=1000)
    assert info.value.code == "too_large"
    assert decode_line(raw, max_line_bytes=MAX_LINE_BYTES).msg_id == "n1-0001"


def test_encode_refuses_what_decode_would() -> None:
    bad = NodeMessage("m", "n1", "wifi", NOW, (Reading("aa:bb:cc:dd:ee:01", 3.0, 2412, ""),))
    with pytest.raises(ProtocolError, match="outside"):
        encode_line(bad)
    upper = NodeMessage("m", "n1", "wifi", NOW, (Reading("AA:BB:CC:DD:EE:01", -3.0, 2412, ""),))
    with pytest.raises(ProtocolError, match="normalised"):
        encode_line(upper)


# --------------------------------------------------------------------------- round trips

macs = st.lists(st.integers(0, 255), min_size=6, max_size=6).map(
    lambda b: ":".join(f"{x:02x}" for x in b)
)
rss = st.floats(-120.0, 0.0, allow_nan=False)
wifi_reading = st.builds(Reading, macs, rss, st.integers(1, 100_000), st.text(max_size=40))
bt_reading = st.builds(Reading, macs, rss)
positions = st.builds(
    Position,
    st.floats(-1e6, 1e6, allow_nan=False),
    st.floats(-1e6, 1e6, allow_nan=False),
    st.integers(-1000, 1000),
    st.text(min_size=1, max_size=20),
)
ids = st.text(min_size=1, max_size=128).filter(
    lambda s: not any(ord(c) < 32 or c == "\x7f" for c in s)
)
nodes = st.from_regex(r"\A[A-Za-z0-9][A-Za-z0-9._:@-]{0,20}\Z")


@st.composite
def messages(draw: st.DrawFn) -> NodeMessage:
    tech = draw(st.sampled_from(["wifi", "bt"]))
    readings = draw(st.lists(wifi_reading if tech == "wifi" else bt_reading, max_size=30))
    return NodeMessage(
        draw(ids),
        draw(nodes),
        tech,
        draw(st.floats(946_684_800.0, 4e9)),
        tuple(readings),
        draw(st.none() | positions),
        draw(st.none() | st.text(min_size=1, max_size=50)),
    )


@given(messages())
def test_round_trip(m: NodeMessage) -> None:
    raw = encode_line(m)
    assert raw.endswith(b"\n") and raw.count(b"\n") == 1
    assert decode_line(raw) == m


@given(
    st.one_of(
        st.builds(Ack, ids, st.just(True)),
        st.builds(
            Ack,
            st.none() | ids,
            st.just(False),
            st.sampled_from(["invalid", "too_large", "unauthorized", "busy", "db_unavailable"]),
            st.text(max_size=50),
        ),
    )
)
def test_ack_round_trip(a: Ack) -> None:
    raw = encode_ack(a)
    assert raw.count(b"\n") == 1
    assert decode_ack(raw) == a


def test_resend_says_which_errors_may_be_resent() -> None:
    assert Ack("m", False, "busy", "").resend and Ack("m", False, "db_unavailable", "").resend
    for code in ("invalid", "too_large", "unauthorized"):
        assert not Ack("m", False, code, "").resend
    assert not Ack("m", True).resend


# --------------------------------------------------------------------------- framing


@given(
    st.lists(st.binary(max_size=30).map(lambda b: b.replace(b"\n", b"")), max_size=20),
    st.lists(st.integers(1, 50), min_size=1, max_size=20),
)
def test_splitter_is_independent_of_chunk_boundaries(lines: list[bytes], cuts: list[int]) -> None:
    limit = 16
    stream = b"".join(x + b"\n" for x in lines)
    expected = [x if len(x) <= limit else OVERLONG for x in lines]
    sp = LineSplitter(limit)
    got: list[Any] = []
    i = 0
    k = 0
    while i < len(stream):
        n = cuts[k % len(cuts)]
        got += sp.feed(stream[i : i + n])
        i += n
        k += 1
    assert got == expected
    assert not sp.mid_line
    assert sp.overlong == sum(1 for x in lines if len(x) > limit)


def test_splitter_holds_at_most_the_limit() -> None:
    sp = LineSplitter(100)
    assert sp.feed(b"x" * 99) == [] and sp.pending == 99 and sp.mid_line
    assert sp.feed(b"yy") == [OVERLONG] and sp.pending == 0 and sp.mid_line
    assert sp.feed(b"z" * 10_000) == [] and sp.pending == 0  # discarding, nothing held
    assert sp.feed(b"tail\nok\n") == [b"ok"]
