"""haskond.dsk: frame encoding, the incremental parser, its counters, recorded streams."""

from __future__ import annotations

import functools
import importlib
import json
import operator
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from haskond.dsk import (
    I32_MAX,
    I32_MIN,
    MAX_LINE_BYTES,
    U32_MASK,
    EncoderFrame,
    FrameParser,
    checksum,
    encode_frame,
    wrap_i32,
    wrap_u32,
)

DSK_DATA = Path(__file__).parent / "data" / "dsk"

frames_st = st.builds(
    EncoderFrame,
    seq=st.integers(0, U32_MASK),
    t_ms=st.integers(0, U32_MASK),
    left_ticks=st.integers(I32_MIN, I32_MAX),
    right_ticks=st.integers(I32_MIN, I32_MAX),
)


def parse_all(data: bytes, cuts: list[int] | None = None) -> tuple[list[EncoderFrame], FrameParser]:
    """Feed ``data`` split at the sorted offsets ``cuts`` (one chunk without)."""
    parser = FrameParser()
    out: list[EncoderFrame] = []
    start = 0
    for cut in sorted(cuts or []):
        out += parser.feed(data[start:cut])
        start = cut
    out += parser.feed(data[start:])
    return out, parser


def test_worked_checksum_example() -> None:
    # docs/dsk-protocol.md works this one out by hand.
    assert encode_frame(EncoderFrame(1, 20, 0, 0)) == b"$ENC,1,20,0,0*7B\r\n"
    assert checksum(b"ENC,1,20,0,0") == 0x7B


@pytest.mark.parametrize("n", [0, 1, 2, 7, 8, 31, 32, 33, 64, 65, 127, 128, 129, 300])
def test_checksum_is_the_xor_of_the_bytes(n: int) -> None:
    body = bytes((i * 37 + 11) % 256 for i in range(n))
    assert checksum(body) == functools.reduce(operator.xor, body, 0)


@given(frames_st)
def test_parse_of_encode_is_identity(frame: EncoderFrame) -> None:
    out, parser = parse_all(encode_frame(frame))
    assert out == [frame]
    assert parser.stats.bytes_dropped == 0


def test_lower_case_checksum_and_bare_lf_accepted() -> None:
    wire = encode_frame(EncoderFrame(1, 20, 0, 0))  # *7B
    hh = wire[-4:-2]
    lower = wire[:-4] + hh.lower() + b"\n"
    assert hh != hh.lower()  # the example must really test lower case
    out, parser = parse_all(lower)
    assert out == [EncoderFrame(1, 20, 0, 0)]
    assert parser.stats.bare_lf == 1


def test_encode_refuses_out_of_range() -> None:
    with pytest.raises(ValueError):
        encode_frame(EncoderFrame(U32_MASK + 1, 0, 0, 0))
    with pytest.raises(ValueError):
        encode_frame(EncoderFrame(0, 0, I32_MAX + 1, 0))


def test_wrap_helpers() -> None:
    assert wrap_u32(-1) == U32_MASK
    assert wrap_i32(I32_MAX + 1) == I32_MIN
    assert wrap_i32(-5) == -5


@pytest.mark.parametrize(
    ("line", "counter"),
    [
        (b"$ENC,1,2,3,4*00\r\n", "bad_checksum"),
        (b"$ENC,1,2,3\r\n", "malformed"),
        (b"$ENC,1,2,3,4\r\n", "malformed"),
        (b"$ENC,1,2,3,4*G1\r\n", "malformed"),
        (b"$\r\n", "malformed"),
        (b"hello world\r\n", "noise_lines"),
        (b"$" + b"A" * 200 + b"\r\n", "overlong"),
    ],
)
def test_bad_lines_are_counted(line: bytes, counter: str) -> None:
    good = encode_frame(EncoderFrame(1, 2, 3, 4))
    out, parser = parse_all(line + good)
    assert out == [EncoderFrame(1, 2, 3, 4)]
    stats = parser.stats.as_dict()
    assert stats[counter] == 1
    assert stats["bytes_dropped"] == len(line)


def _sentence(body: bytes) -> bytes:
    return b"$%s*%02X\r\n" % (body, checksum(body))


def test_unknown_sentence_and_enc_with_bad_fields() -> None:
    data = (
        _sentence(b"BAT,12000,7400")
        + _sentence(b"ENC,1,2,3")  # right checksum, three fields
        + _sentence(b"ENC,4294967296,2,3,4")  # seq out of range
        + _sentence(b"ENC,1,2,2147483648,4")  # ticks out of range
        + encode_frame(EncoderFrame(9, 9, 9, 9))
    )
    out, parser = parse_all(data)
    assert out == [EncoderFrame(9, 9, 9, 9)]
    assert parser.stats.unknown_sentence == 1
    assert parser.stats.malformed == 3


def test_garbage_glued_before_a_frame_is_skipped() -> None:
    frame = EncoderFrame(3, 60, 10, -10)
    out, parser = parse_all(b"\x00\xff$EN$$garbage" + encode_frame(frame))
    assert out == [frame]
    assert parser.stats.bytes_dropped == len(b"\x00\xff$EN$$garbage")


def test_partial_line_is_bounded() -> None:
    parser = FrameParser()
    for _ in range(100):
        assert parser.feed(b"$" + b"x" * 999) == []
        assert parser.buffered < MAX_LINE_BYTES
    frame = EncoderFrame(1, 1, 1, 1)
    assert parser.feed(b"\r\n" + encode_frame(frame)) == [frame]
    assert parser.stats.overlong == 1  # one overlong line, however many chunks it spanned


@pytest.mark.parametrize("bytewise", [False, True], ids=["whole", "byte-by-byte"])
@pytest.mark.parametrize(("size", "counter"), [(128, "malformed"), (129, "overlong")])
def test_a_129_byte_sentence_is_overlong_and_a_128_byte_one_is_read(
    size: int, counter: str, bytewise: bool
) -> None:
    # "$" + body + "*HH" + "\r\n" = len(body) + 6 bytes; an ENC with a right checksum and
    # a fifth field: malformed when read, so the two counters tell the limit apart
    sentence = _sentence(b"ENC,1,2,3,4," + b"9" * (size - 6 - 12))
    assert len(sentence) == size
    frame = EncoderFrame(1, 2, 3, 4)
    data = sentence + encode_frame(frame)
    parser = FrameParser()
    out: list[EncoderFrame] = []
    for chunk in [data[k : k + 1] for k in range(len(data))] if bytewise else [data]:
        out += parser.feed(chunk)
        assert parser.buffered < MAX_LINE_BYTES  # the documented bound on what is kept
    assert out == [frame]
    stats = parser.stats.as_dict()
    errors = ("malformed", "overlong", "bad_checksum", "unknown_sentence", "noise_lines")
    assert {k: stats[k] for k in errors} == {k: int(k == counter) for k in errors}
    assert stats["bytes_dropped"] == size


def test_overlong_tail_never_becomes_a_frame() -> None:
    # A frame's tail after an overlong line start must not parse (it has no "$").
    frame = encode_frame(EncoderFrame(1, 2, 3, 4))
    out, parser = parse_all(b"$" + b"9" * 300 + frame[1:])
    assert out == []
    assert parser.stats.overlong == 1


def test_sequence_gaps_and_resets() -> None:
    seqs = [10, 11, 14, 15, 0, 1, U32_MASK, 0, 0]
    data = b"".join(encode_frame(EncoderFrame(s, 0, 0, 0)) for s in seqs)
    out, parser = parse_all(data)
    assert [f.seq for f in out] == seqs
    s = parser.stats
    # 11->14 gap of 2; 1->U32_MASK is a jump back (reset); U32_MASK->0 is a normal wrap;
    # 15->0 is a reset; 0->0 a repeat (reset).
    assert (s.seq_gap, s.frames_missed, s.seq_reset) == (1, 2, 3)


def test_stats_account_for_every_byte() -> None:
    good = [EncoderFrame(i, i, i, i) for i in range(5)]
    data = b"junk\r\n" + b"".join(encode_frame(f) + b"\x01\x02" for f in good) + b"$ENC,tail"
    out, parser = parse_all(data)
    assert out == good
    framed = sum(len(encode_frame(f)) for f in good)
    assert parser.stats.bytes_in == framed + parser.stats.bytes_dropped + parser.buffered


garbage_st = st.binary(max_size=40)


@given(
    st.lists(st.tuples(garbage_st, frames_st), max_size=12),
    garbage_st,
    st.lists(st.integers(0, 2000), max_size=10),
)
def test_frames_in_garbage_come_out_exactly_in_order(
    pieces: list[tuple[bytes, EncoderFrame]], tail: bytes, cuts: list[int]
) -> None:
    # Garbage may hold anything (newlines, "$", "*"), but a frame always follows its
    # garbage directly, so each frame is its line's last "$" sentence.
    data = b"".join(g + encode_frame(f) for g, f in pieces) + tail
    cuts = [c for c in cuts if c <= len(data)]
    garbage_frames = parse_all(b"".join(g + b"\n" for g, _ in pieces) + tail)[0]
    out, _ = parse_all(data, cuts)
    # Random garbage can (very rarely) hold a valid frame of its own; then it must be there too.
    expected = [f for _, f in pieces]
    if garbage_frames:
        assert all(f in out for f in expected)
    else:
        assert out == expected


@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=8))
def test_garbage_alone_never_yields_a_bad_frame(data: bytes, cuts: list[int]) -> None:
    out, parser = parse_all(data, [c for c in cuts if c <= len(data)])
    for frame in out:  # whatever came out re-encodes to bytes present in the input
        wire = encode_frame(frame)
        body = wire[1:-5]
        assert body in data
        assert checksum(body) == int(wire[-4:-2], 16)
    assert parser.stats.bytes_in == len(data)


@st.composite
def noisy_streams(draw: st.DrawFn) -> bytes:
    parts = []
    for _ in range(draw(st.integers(0, 10))):
        kind = draw(st.sampled_from(["frame", "garbage", "line", "bad", "long"]))
        if kind == "frame":
            parts.append(encode_frame(draw(frames_st)))
        elif kind == "garbage":
            parts.append(draw(st.binary(max_size=30)))
        elif kind == "line":
            parts.append(draw(st.binary(max_size=20)) + draw(st.sampled_from([b"\n", b"\r\n"])))
        elif kind == "bad":
            parts.append(encode_frame(draw(frames_st))[:-5] + b"*ZZ\r\n")
        else:
            parts.append(b"$" + b"7" * draw(st.integers(100, 400)))
    return b"".join(parts)


@given(noisy_streams(), st.lists(st.integers(0, 3000), max_size=20))
def test_chunk_boundaries_change_nothing(data: bytes, cuts: list[int]) -> None:
    one_out, one = parse_all(data)
    many_out, many = parse_all(data, [c for c in cuts if c <= len(data)])
    assert many_out == one_out
    assert many.stats == one.stats
    assert many.buffered == one.buffered


def _golden_cases() -> list[Path]:
    return sorted(DSK_DATA.glob("*.bin"))


@pytest.mark.parametrize("path", _golden_cases(), ids=lambda p: p.stem)
def test_recorded_streams(path: Path) -> None:
    expected = json.loads(path.with_suffix(".json").read_text())
    data = path.read_bytes()
    for chunk in expected.get("chunk_sizes", [len(data) or 1]):
        cuts = list(range(chunk, len(data), chunk))
        out, parser = parse_all(data, cuts)
        assert [[f.seq, f.t_ms, f.left_ticks, f.right_ticks] for f in out] == expected["frames"]
        stats = parser.stats.as_dict()
        for key, value in expected["stats"].items():
            assert stats[key] == value, key


def test_golden_cases_exist() -> None:
    assert len(_golden_cases()) >= 3


def test_benchmark_runs_small(capsys: pytest.CaptureFixture[str]) -> None:
    root = str(Path(__file__).resolve().parent.parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    bench = importlib.import_module("bench.dsk_parse")
    assert bench.main(["--mb", "0.02", "--repeat", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] > 400 and result["frames_per_s"] > 0
