"""The sending side of the KONSENS wire protocol: message records, their line, the ack.

[P] pure: records in, bytes out (and an ack line in, a record out); no I/O, no clock.
One implementation for SensDug's agent and haskond's contributions (``haskond.contrib``);
the receiver's validation (``decode_line``) is ``sensdug.protocol``'s, which re-exports
these names. ``docs/konsens-protocol.md`` is the reference.

* :class:`NodeMessage` (``v``, ``msg_id``, ``node``, ``tech``, ``t``, optional ``pos``,
  ``readings``, optional ``token``) -> :func:`message_to_dict` / :func:`to_line`;
* :func:`message_from_scan`: one WiFi message from a :class:`~haskond.wifi.Scan`;
* :func:`decode_ack`: an ack line -> :class:`Ack`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, Final

from haskond import jsontext
from haskond.wifi import Scan

__all__ = [
    "DO_NOT_RESEND",
    "ERROR_CODES",
    "MAX_LINE_BYTES",
    "MAX_READINGS",
    "NODE_ID",
    "PROTOCOL_VERSION",
    "RESEND_LATER",
    "RSS_MAX_DBM",
    "RSS_MIN_DBM",
    "Ack",
    "NodeMessage",
    "Position",
    "ProtocolError",
    "Reading",
    "decode_ack",
    "message_from_scan",
    "message_to_dict",
    "to_line",
]

PROTOCOL_VERSION: Final = 1
MAX_LINE_BYTES: Final = 64 * 1024  # default line limit, newline excluded
MAX_READINGS: Final = 1000
RSS_MIN_DBM: Final = -120.0
RSS_MAX_DBM: Final = 0.0
NODE_ID: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:@-]{0,63}")  # a node id KONSENS takes

# Error codes: the first three say a resend cannot help, the last two say resend later.
DO_NOT_RESEND: Final = frozenset({"invalid", "too_large", "unauthorized"})
RESEND_LATER: Final = frozenset({"busy", "db_unavailable"})
ERROR_CODES: Final = DO_NOT_RESEND | RESEND_LATER


class ProtocolError(ValueError):
    """A line that breaks the protocol: ``code`` (one of :data:`ERROR_CODES`), ``detail``
    (what and where), ``msg_id`` (the message's id when readable, else None)."""

    def __init__(self, code: str, detail: str, msg_id: str | None = None) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.msg_id = msg_id


@dataclass(frozen=True, slots=True)
class Position:
    """Where the node stood: ``x``, ``y`` in m in map ``map``'s frame, on ``floor``;
    ``cov`` ``(var_x, cov_xy, var_y)`` in m² when the position is an estimate (a robot's
    pose), None when it is known (a fixed node, a survey point)."""

    x: float
    y: float
    floor: int
    map: str
    cov: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class Reading:
    """One heard transmitter: ``mac`` lower-case ``aa:bb:cc:dd:ee:ff``, ``rss`` in dBm;
    for WiFi ``freq`` (MHz) and ``ssid`` (``""`` when hidden), for BT both None."""

    mac: str
    rss: float
    freq: int | None = None
    ssid: str | None = None


@dataclass(frozen=True, slots=True)
class NodeMessage:
    """One scan of one node. ``t`` Unix seconds (the node's clock); ``token`` is the
    optional per-node secret (never stored)."""

    msg_id: str
    node: str
    tech: str
    t: float
    readings: tuple[Reading, ...]
    pos: Position | None = None
    token: str | None = None
    v: int = PROTOCOL_VERSION


@dataclass(frozen=True, slots=True)
class Ack:
    """The answer to one line: ``ok`` with the ``ack``'ed msg_id, or an error ``code``
    (then ``ack`` may be None when the line had no readable msg_id) and ``detail``."""

    ack: str | None
    ok: bool
    error: str | None = None
    detail: str | None = None

    @property
    def resend(self) -> bool:
        """True when the sender should keep the message and try again later."""
        return not self.ok and self.error in RESEND_LATER


def _invalid(detail: str, msg_id: str | None) -> ProtocolError:
    return ProtocolError("invalid", detail, msg_id)


def loads(line: bytes | str) -> Any:
    """JSON of one line; :class:`haskond.jsontext.JsonTextError` (a ValueError) for
    anything else, NaN / Infinity included, as on the wire."""
    return jsontext.decode(line, allow_nan=False)


def message_to_dict(m: NodeMessage) -> dict[str, Any]:
    """The wire object of ``m`` (no validation)."""
    d: dict[str, Any] = {"v": m.v, "msg_id": m.msg_id, "node": m.node, "tech": m.tech, "t": m.t}
    if m.pos is not None:
        p = m.pos
        d["pos"] = {"x": p.x, "y": p.y, "floor": p.floor, "map": p.map}
        if p.cov is not None:
            d["pos"]["cov"] = list(p.cov)
    if m.tech == "bt":
        d["readings"] = [{"mac": r.mac, "rss": r.rss} for r in m.readings]
    else:
        d["readings"] = [
            {"mac": r.mac, "rss": r.rss, "freq": r.freq, "ssid": r.ssid} for r in m.readings
        ]
    if m.token is not None:
        d["token"] = m.token
    return d


def to_line(m: NodeMessage, *, max_line_bytes: int = MAX_LINE_BYTES) -> bytes:
    """``m`` as one UTF-8 JSON line ending in ``\\n``, checking only that it can be
    encoded (``invalid``: NaN, a wrong type) and fits ``max_line_bytes`` (``too_large``);
    ``sensdug.protocol.encode_line`` adds the receiver's full validation."""
    mid = m.msg_id if isinstance(m.msg_id, str) else None
    try:
        body = json.dumps(
            message_to_dict(m), ensure_ascii=False, separators=(",", ":"), allow_nan=False
        ).encode("utf-8", "surrogatepass")
    except (ValueError, TypeError) as err:
        raise _invalid(f"cannot encode: {err}", mid) from err
    if len(body) > max_line_bytes:
        raise ProtocolError("too_large", f"line of {len(body)} bytes (limit {max_line_bytes})", mid)
    return body + b"\n"


def decode_ack(line: bytes | str) -> Ack:
    """Parse an ack line; raises :class:`ProtocolError` ("invalid") when it is not one."""
    try:
        d = loads(line)
    except jsontext.JsonTextError as err:
        raise _invalid(f"ack is {err}", None) from None
    if not isinstance(d, dict) or not isinstance(d.get("ok"), bool) or "ack" not in d:
        raise _invalid("an ack is an object with 'ack' and boolean 'ok'", None)
    ack = d["ack"]
    if ack is not None and not isinstance(ack, str):
        raise _invalid("ack must be a string or null", None)
    if d["ok"]:
        return Ack(ack, True)
    error, detail = d.get("error"), d.get("detail", "")
    if not isinstance(error, str) or not isinstance(detail, str):
        raise _invalid("an error ack carries string 'error' and 'detail'", ack)
    return Ack(ack, False, error, detail)


def message_from_scan(
    scan: Scan,
    node: str,
    msg_id: str,
    pos: Position | None = None,
    token: str | None = None,
    *,
    t_s: float | None = None,
) -> tuple[NodeMessage, int]:
    """One WiFi message from a scan (``t_s`` as ``t``, by default ``scan.wall_s``) and the
    number of BSS records left out: no dBm signal, RSS outside [-120, 0], no frequency. At
    most :data:`MAX_READINGS` readings (the strongest). Raises ValueError without a time."""
    t = scan.wall_s if t_s is None else t_s
    if t is None:
        raise ValueError("scan has no wall-clock time")
    readings: list[Reading] = []
    skipped = 0
    for b in scan.bss:
        s = b.signal_dbm
        freq = round(b.freq_mhz)
        if s is None or not RSS_MIN_DBM <= s <= RSS_MAX_DBM or freq <= 0:
            skipped += 1
            continue
        readings.append(Reading(b.bssid, float(s), int(freq), b.ssid[:256]))
    if len(readings) > MAX_READINGS:
        readings.sort(key=lambda r: -r.rss)
        skipped += len(readings) - MAX_READINGS
        readings = readings[:MAX_READINGS]
    return NodeMessage(msg_id, node, "wifi", float(t), tuple(readings), pos, token), skipped
