"""haskond.jsontext: one decoder of untrusted JSON text, and the readers that use it.

Before it, each reader caught its own set of exceptions, and three missed one: a retained
MQTT message nested 100,000 deep crashed ``haskond listen`` (``RecursionError``), and the
same in a KONSENS ack or a view payload escaped ``decode_ack`` / ``decode_json``."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st
from realparts_mqtt import mosquitto, wait_for  # noqa: F401 - fixture

from bench.livesim import Mosquitto
from haskond import jsontext
from haskond.config import MqttEndpoint
from haskond.jsontext import JsonTextError
from haskond.konsenswire import ProtocolError, decode_ack
from haskond.mqtt import MqttLink
from haskond.view.state import BadMessageError, decode_json

DEEP = b"[" * 100_000 + b"]" * 100_000

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(), inner, max_size=4),
    max_leaves=20,
)


@given(json_values)
def test_any_json_value_decodes_from_str_and_utf8_bytes(value: object) -> None:
    text = json.dumps(value, ensure_ascii=False)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # st.text() can draw a lone surrogate: refused, below
        return
    assert jsontext.decode(text) == value
    assert jsontext.decode(text.encode("utf-8")) == value
    assert jsontext.decode(bytearray(text.encode("utf-8"))) == value


@given(st.binary(max_size=200))
def test_any_bytes_are_a_value_or_one_clear_error(data: bytes) -> None:
    try:
        jsontext.decode(data)
    except JsonTextError as err:
        assert str(err).startswith(("not JSON: ", "not UTF-8 text: "))
        assert "\n" not in str(err) and len(str(err)) <= 120


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (DEEP, "not JSON: nested too deeply"),
        (DEEP.decode(), "not JSON: nested too deeply"),
        (b'{"a": ' * 50_000, "not JSON: nested too deeply"),
        (b"1" * 5000, "not JSON: Exceeds the limit (4300 digits)"),
        (b"not json", "not JSON: Expecting value: line 1 column 1 (char 0)"),
        (b'{"a": "\xff"}', "not UTF-8 text: invalid start byte at byte 7"),
        (b'"\xed\xa0\x80"', "not UTF-8 text: invalid continuation byte at byte 1"),  # CESU
        ('"\ud800"', "not UTF-8 text: lone surrogate"),
        # UTF-16 with its BOM is not guessed (json.loads of bytes would decode it)
        ('{"a": 1}'.encode("utf-16"), "not UTF-8 text: invalid start byte at byte 0"),
    ],
    ids=[
        "deep-bytes", "deep-str", "deep-objects", "huge-int", "not-json", "bad-utf8",
        "encoded-surrogate", "lone-surrogate", "utf16",
    ],
)  # fmt: skip
def test_hostile_text_is_one_line_error(data: str | bytes, message: str) -> None:
    with pytest.raises(JsonTextError) as info:
        jsontext.decode(data)
    assert str(info.value).startswith(message)
    assert info.value.kind == ("utf8" if "UTF-8" in message else "json")


def test_a_long_decoder_message_is_cut() -> None:
    with pytest.raises(JsonTextError) as info:
        jsontext.decode(b'{"' + b"x" * 500 + b'": 1, }')
    assert len(info.value.detail) <= jsontext.DETAIL_CHARS


def test_nan_and_infinity_are_values_unless_refused() -> None:
    assert math.isnan(jsontext.decode("NaN")) and jsontext.decode("-Infinity") == -math.inf
    for text in ("NaN", "[Infinity]", '{"t": -Infinity}'):
        with pytest.raises(JsonTextError, match=r"not JSON: .* is not allowed"):
            jsontext.decode(text, allow_nan=False)


def test_a_deep_map_file_is_a_radio_map_error(tmp_path: pytest.TempPathFactory) -> None:
    from haskond.errors import RadioMapError
    from haskond.radiomap import RadioMap

    path = tmp_path / "map.json"  # type: ignore[operator]
    path.write_bytes(DEEP)
    with pytest.raises(RadioMapError, match="nested too deeply"):
        RadioMap.load(path)
    with pytest.raises(RadioMapError, match="cannot read"):
        RadioMap.load(tmp_path / "absent.json")  # type: ignore[operator]


def test_a_deep_ack_is_an_invalid_ack_not_a_recursion_error() -> None:
    with pytest.raises(ProtocolError, match="ack is not JSON: nested too deeply"):
        decode_ack(DEEP)
    with pytest.raises(ProtocolError, match=r"ack is not JSON: .* is not allowed"):
        decode_ack(b'{"ack": "m1", "ok": true, "t": NaN}')


def test_a_deep_view_payload_is_a_bad_message_not_a_recursion_error() -> None:
    with pytest.raises(BadMessageError, match="nested too deeply"):
        decode_json(DEEP[:60_000] + DEEP[-60_000:])


def test_haskond_listen_skips_a_retained_deep_pose_and_goes_on(
    mosquitto: Mosquitto,  # noqa: F811
) -> None:
    """A retained pose message nested 30,000 deep (under the broker's size limit) on the
    robot's topic: ``haskond listen`` says so in one line and prints the next good pose."""
    pub = MqttLink(MqttEndpoint(False, "127.0.0.1", mosquitto.port), client_id="pub").start()
    assert pub.wait_connected(10)
    deep = "[" * 30_000 + "]" * 30_000
    pub.publish("rfkon/r7/pose", deep, qos=1, retain=True)
    argv = [sys.executable, "-m", "haskond", "listen", "--mqtt", mosquitto.url]
    argv += ["--robot", "r7", "--count", "1", "--json"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pose = {"stamp": 1.0, "robot": "r7", "x": 1.0, "y": 2.0, "theta": 0.0, "converged": False}
    try:
        good = json.dumps(pose)
        wait_for(
            lambda: pub.publish("rfkon/r7/pose", good, qos=1) and proc.poll() is not None,
            "haskond listen to print one good pose and exit",
        )
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        pub.publish("rfkon/r7/pose", "", qos=1, retain=True)  # clear the retained message
        pub.stop()
    assert proc.returncode == 0, stderr
    assert "haskond listen: rfkon/r7/pose: not JSON: nested too deeply" in stderr
    assert "Traceback" not in stderr
    assert json.loads(stdout.splitlines()[-1]) == pose
