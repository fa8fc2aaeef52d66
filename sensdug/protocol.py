"""The KONSENS wire protocol: one JSON object a line over TCP, and its ack.

[P] pure: bytes in, records out; no I/O, no clock (the receiver passes its time to
:func:`clock_skew_s`).
docs/konsens-protocol.md is the reference. The records, the line encoding and the ack
parsing are the sender's, :mod:`haskond.konsenswire` (shared with haskond's
contributions), re-exported here; the receiver's validation lives here. In short:

* :class:`NodeMessage` (``v``, ``msg_id``, ``node``, ``tech``, ``t``, optional ``pos``,
  ``readings``, optional ``token``) <-> :func:`encode_line` / :func:`decode_line`;
  ``decode_line(encode_line(m)) == m`` for every valid ``m``.
* :class:`Ack` <-> :func:`encode_ack` / :func:`decode_ack`.
* Every violation raises :class:`ProtocolError` with an error ``code`` (``invalid``,
  ``too_large``, ...), a ``detail`` naming the field, and the ``msg_id`` when it was
  readable, so the receiver can answer ``{"ack": msg_id, "ok": false, ...}``. Nothing
  a line holds makes :func:`decode_line` raise anything else (huge numbers, deep
  nesting, lone surrogates: ``invalid``), and every accepted string is valid UTF-8, so
  MongoDB (BSON) can store every message it accepts.
* A node clock ahead of the receiver's is not the scan's fault: :func:`clock_skew_s`
  flags it, nothing refuses it.
* :class:`LineSplitter` cuts a byte stream into lines with a bounded buffer; an overlong
  line is reported once (:data:`OVERLONG`) and skipped up to its newline.
"""

from __future__ import annotations

import json
import math
import re
import reprlib
from typing import Any, Final

from haskond.konsenswire import (
    DO_NOT_RESEND,
    ERROR_CODES,
    MAX_LINE_BYTES,
    MAX_READINGS,
    NODE_ID,
    PROTOCOL_VERSION,
    RESEND_LATER,
    RSS_MAX_DBM,
    RSS_MIN_DBM,
    Ack,
    NodeMessage,
    Position,
    ProtocolError,
    Reading,
    decode_ack,
)
from haskond.konsenswire import loads as _loads
from haskond.konsenswire import to_line as _to_line

__all__ = [
    "DO_NOT_RESEND",
    "ERROR_CODES",
    "MAX_LINE_BYTES",
    "MAX_MSG_ID_CHARS",
    "MAX_READINGS",
    "OVERLONG",
    "PROTOCOL_VERSION",
    "RESEND_LATER",
    "TECHS",
    "Ack",
    "LineSplitter",
    "NodeMessage",
    "Position",
    "ProtocolError",
    "Reading",
    "clock_skew_s",
    "clock_unset",
    "decode_ack",
    "decode_line",
    "encode_ack",
    "encode_line",
]

MAX_MSG_ID_CHARS: Final = 128
MAX_NODE_CHARS: Final = 64
MAX_SSID_CHARS: Final = 256  # decoded SSIDs are <= 32 bytes; escapes make them longer
MAX_MAP_CHARS: Final = 128
MAX_TOKEN_CHARS: Final = 256
FREQ_MAX_MHZ: Final = 100_000  # 60 GHz band tops out near 70 GHz
T_MIN_S: Final = 946_684_800.0  # 2000-01-01: before it, the node's clock was never set
MAX_FUTURE_S: Final = 300.0  # default: a node clock further ahead is flagged (not refused)
MAX_ABS_COORD_M: Final = 1e6
MAX_COV_M2: Final = 1e12  # pos.cov entries: (1e6 m)², the coordinates' own bound
TECHS: Final = ("wifi", "bt")

_MAC = re.compile(r"[0-9a-f]{2}(?::[0-9a-f]{2}){5}")
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")
_SURROGATE = re.compile(r"[\ud800-\udfff]")
_MESSAGE_KEYS = frozenset({"v", "msg_id", "node", "tech", "t", "pos", "readings", "token"})
_POS_KEYS = frozenset({"x", "y", "floor", "map", "cov"})
_WIFI_KEYS = frozenset({"mac", "rss", "freq", "ssid"})
_BT_KEYS = frozenset({"mac", "rss"})


# --------------------------------------------------------------------------- checks


def _invalid(detail: str, msg_id: str | None) -> ProtocolError:
    return ProtocolError("invalid", detail, msg_id)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v: object, name: str, msg_id: str | None) -> float:
    if not _is_number(v):
        raise _invalid(f"{name} must be a number, not {type(v).__name__}", msg_id)
    try:
        f = float(v)  # type: ignore[arg-type]
    except OverflowError:  # an integer of hundreds of digits
        raise _invalid(f"{name} is out of range", msg_id) from None
    if not math.isfinite(f):
        raise _invalid(f"{name} must be finite", msg_id)
    return f


def _integer(v: object, name: str, msg_id: str | None) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _invalid(f"{name} must be an integer, not {type(v).__name__}", msg_id)
    if isinstance(v, float):
        if not v.is_integer():
            raise _invalid(f"{name} must be an integer, not {v!r}", msg_id)
        return int(v)
    return v


def _text(v: object, name: str, max_chars: int, msg_id: str | None, empty: bool = False) -> str:
    if not isinstance(v, str):
        raise _invalid(f"{name} must be a string, not {type(v).__name__}", msg_id)
    if not v and not empty:
        raise _invalid(f"{name} must not be empty", msg_id)
    if len(v) > max_chars:
        raise _invalid(f"{name} longer than {max_chars} characters", msg_id)
    return v


def _check_msg_id(v: object) -> str:
    s = _text(v, "msg_id", MAX_MSG_ID_CHARS, None)
    if _CONTROL.search(s):
        raise _invalid("msg_id contains a control character", None)
    return s


def _check_node(v: object, msg_id: str) -> str:
    s = _text(v, "node", MAX_NODE_CHARS, msg_id)
    if not NODE_ID.fullmatch(s):
        raise _invalid("node must match [A-Za-z0-9][A-Za-z0-9._:@-]*", msg_id)
    return s


def _check_t(v: object, msg_id: str) -> float:
    t = _finite(v, "t", msg_id)
    if t < 0:
        raise _invalid(f"t {t:.3f} is before 1970: not a Unix time", msg_id)
    return t


def clock_unset(t: float) -> bool:
    """True when a scan time ``t`` (Unix s) is before 2000-01-01: the node's clock was never
    set (a board without a real-time clock before NTP). The scan is stored flagged
    (``clock_unset``), never refused: its readings are good, only its time is not."""
    return t < T_MIN_S


def clock_skew_s(t: float, now_s: float, max_future_s: float = MAX_FUTURE_S) -> float | None:
    """How far (s) a scan time ``t`` is ahead of the receiver's clock ``now_s`` when that
    is more than ``max_future_s``, else None. The scan is stored either way (flagged):
    the clocks disagree, and either may be the wrong one (a collector booted before NTP)."""
    ahead = t - now_s
    return ahead if ahead > max_future_s else None


def _check_mac(v: object, name: str, msg_id: str) -> str:
    if not isinstance(v, str):
        raise _invalid(f"{name} must be a string, not {type(v).__name__}", msg_id)
    mac = v.lower()
    if not _MAC.fullmatch(mac):
        raise _invalid(f"{name} {v[:40]!r} is not a MAC aa:bb:cc:dd:ee:ff", msg_id)
    return mac


def _unknown_keys(
    d: dict[str, Any], allowed: frozenset[str], where: str, msg_id: str | None
) -> None:
    extra = set(d) - allowed
    if extra:
        raise _invalid(f"unknown field(s) in {where}: {', '.join(sorted(extra))[:200]}", msg_id)


def _reading(d: object, i: int, tech: str, msg_id: str) -> Reading:
    where = f"readings[{i}]"
    if not isinstance(d, dict):
        raise _invalid(f"{where} must be an object", msg_id)
    _unknown_keys(d, _WIFI_KEYS if tech == "wifi" else _BT_KEYS, where, msg_id)
    for key in ("mac", "rss"):
        if key not in d:
            raise _invalid(f"{where}.{key} is missing", msg_id)
    mac = _check_mac(d["mac"], f"{where}.mac", msg_id)
    rss = _finite(d["rss"], f"{where}.rss", msg_id)
    if not RSS_MIN_DBM <= rss <= RSS_MAX_DBM:
        raise _invalid(f"{where}.rss {rss:g} dBm outside [-120, 0]", msg_id)
    if tech == "bt":
        return Reading(mac, rss)
    for key in ("freq", "ssid"):
        if key not in d:
            raise _invalid(f"{where}.{key} is missing (wifi readings carry freq and ssid)", msg_id)
    freq = _integer(d["freq"], f"{where}.freq", msg_id)
    if not 0 < freq <= FREQ_MAX_MHZ:
        raise _invalid(f"{where}.freq {freq} MHz out of range", msg_id)
    ssid = _text(d["ssid"], f"{where}.ssid", MAX_SSID_CHARS, msg_id, empty=True)
    return Reading(mac, rss, freq, ssid)


def _position(d: object, msg_id: str) -> Position:
    if not isinstance(d, dict):
        raise _invalid("pos must be an object", msg_id)
    _unknown_keys(d, _POS_KEYS, "pos", msg_id)
    for key in ("x", "y", "floor", "map"):
        if key not in d:
            raise _invalid(f"pos.{key} is missing", msg_id)
    x = _finite(d["x"], "pos.x", msg_id)
    y = _finite(d["y"], "pos.y", msg_id)
    if abs(x) > MAX_ABS_COORD_M or abs(y) > MAX_ABS_COORD_M:
        raise _invalid("pos.x / pos.y beyond 1e6 m", msg_id)
    floor = _integer(d["floor"], "pos.floor", msg_id)
    if abs(floor) > 1000:
        raise _invalid("pos.floor beyond +-1000", msg_id)
    map_id = _text(d["map"], "pos.map", MAX_MAP_CHARS, msg_id)
    cov = None if d.get("cov") is None else _position_cov(d["cov"], msg_id)
    return Position(x, y, floor, map_id, cov)


def _position_cov(v: object, msg_id: str) -> tuple[float, float, float]:
    """``pos.cov`` ``[var_x, cov_xy, var_y]`` (m²): finite, bounded, positive semidefinite."""
    if not isinstance(v, list) or len(v) != 3:
        raise _invalid("pos.cov must be [var_x, cov_xy, var_y]", msg_id)
    vx, cxy, vy = (_finite(c, f"pos.cov[{i}]", msg_id) for i, c in enumerate(v))
    if max(abs(vx), abs(cxy), abs(vy)) > MAX_COV_M2:
        raise _invalid(f"pos.cov beyond {MAX_COV_M2:g} m²", msg_id)
    if vx < 0 or vy < 0:
        raise _invalid("pos.cov: var_x and var_y must be >= 0", msg_id)
    if cxy * cxy > vx * vy:
        raise _invalid("pos.cov is not positive semidefinite (cov_xy² > var_x·var_y)", msg_id)
    return (vx, cxy, vy)


def _message(d: dict[str, Any], *, max_readings: int) -> NodeMessage:
    raw_id = d.get("msg_id")
    msg_id = _check_msg_id(raw_id) if "msg_id" in d else None
    if msg_id is None:
        raise _invalid("msg_id is missing", None)
    _unknown_keys(d, _MESSAGE_KEYS, "message", msg_id)
    v = d.get("v")
    if isinstance(v, bool) or v != PROTOCOL_VERSION:
        shown = reprlib.repr(v)  # bounded: v may be a long string or nested deeply
        raise _invalid(f"unsupported protocol version {shown} (this server speaks 1)", msg_id)
    for key in ("node", "tech", "t", "readings"):
        if key not in d:
            raise _invalid(f"{key} is missing", msg_id)
    node = _check_node(d["node"], msg_id)
    tech = d["tech"]
    if tech not in TECHS:
        raise _invalid(f"tech must be one of {', '.join(TECHS)}", msg_id)
    t = _check_t(d["t"], msg_id)
    raw = d["readings"]
    if not isinstance(raw, list):
        raise _invalid("readings must be an array", msg_id)
    if len(raw) > max_readings:
        raise ProtocolError("too_large", f"{len(raw)} readings (limit {max_readings})", msg_id)
    readings = tuple(_reading(r, i, tech, msg_id) for i, r in enumerate(raw))
    pos = None if d.get("pos") is None else _position(d["pos"], msg_id)
    token = d.get("token")
    if token is not None:
        token = _text(token, "token", MAX_TOKEN_CHARS, msg_id)
    return NodeMessage(msg_id, node, tech, t, readings, pos, token)


def decode_line(
    line: bytes | str,
    *,
    max_line_bytes: int = MAX_LINE_BYTES,
    max_readings: int = MAX_READINGS,
) -> NodeMessage:
    """Parse and validate one line (trailing ``\\r\\n`` / ``\\n`` allowed).

    Raises :class:`ProtocolError` and nothing else: ``too_large`` for a line over
    ``max_line_bytes`` or more than ``max_readings`` readings, ``invalid`` for anything
    else (bad UTF-8 or JSON, nesting too deep, a lone surrogate escape such as
    ``"\\udc80"`` that no UTF-8 store can hold, a wrong type or range, an unknown field).
    MACs are lower-cased; integral floats become ints for ``freq`` and ``floor``. The
    node's ``t`` is not compared with any clock here (see :func:`clock_skew_s`).
    """
    data = line.encode("utf-8", "surrogatepass") if isinstance(line, str) else line
    data = data.rstrip(b"\r\n")
    if len(data) > max_line_bytes:
        raise ProtocolError("too_large", f"line of {len(data)} bytes (limit {max_line_bytes})")
    try:
        doc = _loads(data.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise _invalid(f"not UTF-8 at byte {err.start}", None) from err
    except ValueError as err:  # haskond.jsontext.JsonTextError: says what
        raise _invalid(str(err), None) from err
    if not isinstance(doc, dict):
        raise _invalid(f"a message is a JSON object, not {type(doc).__name__}", None)
    # Raw UTF-8 cannot hold a surrogate (strict decoding above); only a \\u escape can.
    if b"\\u" in data:
        _refuse_surrogates(doc)
    try:
        return _message(doc, max_readings=max_readings)
    except RecursionError as err:  # a defensive bound: nested values are refused above
        raise _invalid("nesting too deep", None) from err


def _refuse_surrogates(doc: dict[str, Any]) -> None:
    """Raise ``invalid`` when any key or string in ``doc`` holds a lone surrogate (JSON
    allows the escape, UTF-8 and BSON do not). Iterative: depth costs no stack."""
    raw_id = doc.get("msg_id")
    msg_id = raw_id if isinstance(raw_id, str) and not _SURROGATE.search(raw_id) else None
    stack: list[Any] = [doc]
    while stack:
        o = stack.pop()
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, list):
            stack.extend(o)
        elif isinstance(o, str) and (hit := _SURROGATE.search(o)):
            raise _invalid(
                f"a string holds the lone surrogate \\u{ord(hit.group()):04x} (not UTF-8)",
                msg_id if msg_id is not None and len(msg_id) <= MAX_MSG_ID_CHARS else None,
            )


def encode_line(m: NodeMessage, *, max_line_bytes: int = MAX_LINE_BYTES) -> bytes:
    """``m`` as one UTF-8 JSON line ending in ``\\n``.

    Validates ``m`` exactly as :func:`decode_line` would (without the future check, and
    ``m`` must already be normalised: lower-case MACs, int freq/floor, float rss/t/x/y);
    raises :class:`ProtocolError` otherwise, so a sender never queues what KONSENS would
    refuse.
    """
    line = _to_line(m, max_line_bytes=max_line_bytes)
    again = decode_line(line, max_line_bytes=max_line_bytes)
    if again != m:
        raise _invalid("message is not normalised (see NodeMessage)", again.msg_id)
    return line


def encode_ack(a: Ack) -> bytes:
    """One ack line: ``{"ack": id, "ok": true}`` or ``{"ack": id|null, "ok": false,
    "error": code, "detail": text}``."""
    if a.ok:
        d: dict[str, Any] = {"ack": a.ack, "ok": True}
    else:
        d = {"ack": a.ack, "ok": False, "error": a.error, "detail": a.detail or ""}
    return (
        json.dumps(d, ensure_ascii=False, separators=(",", ":")).encode("utf-8", "surrogatepass")
        + b"\n"
    )


# --------------------------------------------------------------------------- framing


class _Overlong:
    """Marker for a line longer than the splitter's limit (dropped, reported once)."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "OVERLONG"


OVERLONG: Final = _Overlong()


class LineSplitter:
    """Cuts a byte stream into ``\\n``-terminated lines, keeping at most ``max_line_bytes``
    of a partial line.

    :meth:`feed` returns the complete lines (newline stripped) and :data:`OVERLONG` once
    for each line that outgrew the limit; the rest of such a line, up to its newline, is
    discarded. ``pending`` is the number of buffered bytes of the current partial line.
    """

    def __init__(self, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        if max_line_bytes < 1:
            raise ValueError("max_line_bytes must be >= 1")
        self.max_line_bytes = max_line_bytes
        self._buf = bytearray()
        self._discarding = False
        self.overlong = 0  # count of overlong lines

    @property
    def pending(self) -> int:
        """Bytes of the current partial line held (0 between lines or while discarding)."""
        return len(self._buf)

    @property
    def mid_line(self) -> bool:
        """True while a line has started but not ended (also while discarding one)."""
        return bool(self._buf) or self._discarding

    def feed(self, chunk: bytes) -> list[bytes | _Overlong]:
        """Lines completed by ``chunk``, in order (see the class docstring)."""
        out: list[bytes | _Overlong] = []
        start = 0
        n = len(chunk)
        while start < n:
            nl = chunk.find(b"\n", start)
            end = n if nl < 0 else nl
            if self._discarding:
                if nl >= 0:
                    self._discarding = False
            else:
                self._buf += chunk[start:end]
                if len(self._buf) > self.max_line_bytes:
                    self._buf.clear()
                    self.overlong += 1
                    out.append(OVERLONG)
                    self._discarding = nl < 0
                elif nl >= 0:
                    out.append(bytes(self._buf))
                    self._buf.clear()
            if nl < 0:
                break
            start = nl + 1
        return out
