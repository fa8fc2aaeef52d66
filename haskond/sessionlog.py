"""Session logs: versioned JSON Lines of raw timestamped input (``docs/session-log.md``).

[P] pure: text in, events out. :class:`SessionWriter` and :func:`read_session` work on file
objects the caller opened; :func:`pace` sleeps only through the ``sleep`` it is given.

Line 1 is the header, every further line one record::

    {"format":"rfkon-session","version":1,"robot":{...},"created":"...","meta":{...}}
    {"t":12.5,"src":"dsk","data":"$ENC,1,20,0,0*7B\\r\\n"}
    {"t":12.6,"src":"iw","rc":0,"text":"BSS ...","stderr":"","iface":"wlan0","t_start":10.1}
    {"t":12.6,"src":"truth","x":0.0,"y":0.0,"theta":0.0}
    {"t":13.0,"src":"pose","x":1.0,"y":2.0,"theta":0.5,"cov":[0.25,0,0,0,0.25,0,0,0,0.1],...}
    {"t":14.0,"src":"map","map_hash":"0123456789abcdef","source":"/var/lib/haskond/map.json"}

``data`` is the raw bytes decoded as latin-1 (one character per byte, so any byte string
round-trips; JSON escapes the non-printable ones).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import IO, Any

from haskond import jsontext
from haskond.errors import ConfigError, SessionLogError
from haskond.events import DskBytes, Event, IwText, MapSwap, PoseReset, Truth
from haskond.odometry import RobotGeometry

log = logging.getLogger(__name__)

FORMAT = "rfkon-session"
VERSION = 1
"""Format version written; a reader accepts exactly the versions in ``READABLE_VERSIONS``."""
READABLE_VERSIONS = frozenset({1})
RUN_WRITER = "haskond run"
"""The header ``meta.writer`` prefix of the logs ``haskond run --record`` writes; their
``meta`` also holds the daemon's settings, which ``haskond replay`` takes from it."""


class UnknownSourceError(SessionLogError):
    """A record whose ``src`` this reader does not know (skipped and counted by readers)."""


@dataclass(frozen=True, slots=True)
class SessionHeader:
    """The first line of a session log."""

    robot: RobotGeometry
    created: str  # ISO 8601 wall-clock time the recording started (UTC)
    meta: Mapping[str, Any] = field(default_factory=dict)  # free-form notes
    version: int = VERSION


@dataclass(slots=True)
class ReadStats:
    """What :class:`SessionReader` yielded and skipped."""

    records: int = 0  # events yielded
    unknown_src: int = 0  # records of an unknown source, skipped
    blank_lines: int = 0  # empty lines, skipped
    truncated: int = 0  # 1 if the last line was cut short (writer killed), else 0
    corrupt: int = 0  # lines before the last that do not parse, skipped
    corrupt_lines: list[int] = field(default_factory=list)  # their line numbers (first 10)
    headers: int = 0  # later headers of the same robot (a writer restarted), skipped


MAX_LISTED_LINES = 10
"""Corrupt lines whose number :class:`ReadStats` keeps and the reader warns about; the
rest are only counted."""


def _finite(name: str, value: Any) -> float:
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:  # beyond the float range (1.8e308)
            raise SessionLogError(
                f"{name} must be a finite number, got a too large integer"
            ) from None
    if not isinstance(value, float) or not math.isfinite(value):
        raise SessionLogError(f"{name} must be a finite number, got {repr(value)[:40]}")
    return float(value)


def _dumps(obj: Mapping[str, Any]) -> str:
    # Compact, ASCII-only (every byte of a dsk record escapes the same way everywhere),
    # floats as repr so they read back bit-exact; NaN/inf refused (not JSON).
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def encode_header(robot: RobotGeometry, created: str, meta: Mapping[str, Any] | None = None) -> str:
    """The header line (no newline). ``created``: ISO 8601 text; ``meta`` must be JSON-able."""
    obj = {
        "format": FORMAT,
        "version": VERSION,
        "robot": robot.to_dict(),
        "created": created,
        "meta": dict(meta or {}),
    }
    try:
        return _dumps(obj)
    except (TypeError, ValueError) as err:
        raise SessionLogError(f"header meta is not JSON-serialisable: {err}") from err


def decode_header(line: str | bytes) -> SessionHeader:
    """Parse and validate a header line; ``SessionLogError`` says what is wrong."""
    try:
        obj = jsontext.decode(line)
    except jsontext.JsonTextError as err:
        raise SessionLogError(f"header is {err}") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise SessionLogError(f"not an {FORMAT} log (header format is not {FORMAT!r})")
    version = obj.get("version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise SessionLogError(
            f"session log version {version!r} not supported (readable: {sorted(READABLE_VERSIONS)})"
        )
    robot = obj.get("robot")
    if not isinstance(robot, dict):
        raise SessionLogError("header has no robot geometry object")
    try:
        geometry = RobotGeometry.from_dict(robot)
    except (ConfigError, TypeError) as err:
        raise SessionLogError(f"header robot geometry: {err}") from err
    created = obj.get("created", "")
    meta = obj.get("meta", {})
    if not isinstance(created, str) or not isinstance(meta, dict):
        raise SessionLogError("header created must be a string and meta an object")
    return SessionHeader(robot=geometry, created=created, meta=meta, version=version)


def encode_event(event: Event) -> str:
    """One record line (no newline) for ``event``; ``SessionLogError`` for a non-finite value."""
    t = _finite("t", event.t_s)
    obj: dict[str, Any]
    if isinstance(event, DskBytes):
        obj = {"t": t, "src": "dsk", "data": bytes(event.data).decode("latin-1")}
    elif isinstance(event, IwText):
        obj = {
            "t": t,
            "src": "iw",
            "rc": int(event.rc),
            "text": event.text,
            "stderr": event.stderr,
            "iface": event.iface,
        }
        if event.t_start_s is not None:  # optional: logs without it stay as they were
            obj["t_start"] = _finite("t_start", event.t_start_s)
    elif isinstance(event, Truth):
        obj = {
            "t": t,
            "src": "truth",
            "x": _finite("x", event.x),
            "y": _finite("y", event.y),
            "theta": _finite("theta", event.theta),
        }
    elif isinstance(event, PoseReset):
        if len(event.cov) != 9:
            raise SessionLogError("pose record: 'cov' must have 9 values")
        obj = {
            "t": t,
            "src": "pose",
            "x": _finite("x", event.x),
            "y": _finite("y", event.y),
            "theta": _finite("theta", event.theta),
            "cov": [_finite("cov", c) for c in event.cov],
            "reason": event.reason,
        }
    elif isinstance(event, MapSwap):
        obj = {"t": t, "src": "map", "map_hash": event.map_hash, "source": event.source}
    else:
        raise SessionLogError(f"cannot log {type(event).__name__}")
    return _dumps(obj)


def _str(obj: Mapping[str, Any], key: str, default: str | None = None) -> str:
    value = obj.get(key, default)
    if not isinstance(value, str):
        raise SessionLogError(f"{obj.get('src')} record: {key!r} must be a string")
    return value


def decode_line(line: str | bytes) -> Event:
    """Parse one record line into an event.

    Raises :class:`UnknownSourceError` for an unknown ``src`` and ``SessionLogError`` for
    anything else that is wrong (the message says what, without a line number).
    """
    try:
        obj = jsontext.decode(line)
    except jsontext.JsonTextError as err:
        raise SessionLogError(str(err)) from None
    if not isinstance(obj, dict):
        raise SessionLogError("record is not a JSON object")
    src = obj.get("src")
    t = _finite("t", obj.get("t"))
    if src == "dsk":
        data = _str(obj, "data")
        try:
            raw = data.encode("latin-1")
        except UnicodeEncodeError as err:
            raise SessionLogError("dsk record data has a character above U+00FF") from err
        return DskBytes(t, raw)
    if src == "iw":
        rc = obj.get("rc")
        if isinstance(rc, bool) or not isinstance(rc, int):
            raise SessionLogError("iw record: 'rc' must be an integer")
        t_start = obj.get("t_start")
        return IwText(
            t,
            rc,
            _str(obj, "text"),
            _str(obj, "stderr", ""),
            _str(obj, "iface", ""),
            None if t_start is None else _finite("t_start", t_start),
        )
    if src == "truth":
        return Truth(
            t,
            _finite("x", obj.get("x")),
            _finite("y", obj.get("y")),
            _finite("theta", obj.get("theta")),
        )
    if src == "pose":
        cov = obj.get("cov")
        if not isinstance(cov, list) or len(cov) != 9:
            raise SessionLogError("pose record: 'cov' must be a list of 9 numbers")
        return PoseReset(
            t,
            _finite("x", obj.get("x")),
            _finite("y", obj.get("y")),
            _finite("theta", obj.get("theta")),
            tuple(_finite("cov", c) for c in cov),
            _str(obj, "reason", ""),
        )
    if src == "map":
        return MapSwap(t, _str(obj, "map_hash"), _str(obj, "source", ""))
    raise UnknownSourceError(f"unknown record source {src!r}")


class SessionReader:
    """A session log opened for reading: :attr:`header` at once, then events by iteration.

    Events come in file order at full speed (pace them with :func:`pace`). Timestamps must
    not go backwards (``SessionLogError`` naming the line). A last line that does not parse
    is a truncated write (the writer was killed): it is logged, counted in
    ``stats.truncated`` and ends the iteration. A bad line before it is skipped with a
    warning naming its line number and counted in ``stats.corrupt`` (the first
    :data:`MAX_LISTED_LINES` numbers in ``stats.corrupt_lines``); unknown sources are skipped
    and counted. A later header line (a writer that restarted and appended) is skipped and
    counted in ``stats.headers`` when its format version and robot geometry are the first
    header's; one of another version or robot raises ``SessionLogError`` (another log was
    appended). Iterate once.
    """

    def __init__(self, lines: Iterable[str | bytes], name: str = "<session>") -> None:
        self.name = name
        self.stats = ReadStats()
        self._lines = iter(lines)
        first = next(self._lines, None)
        if first is None or not first.strip():
            raise SessionLogError(f"{name}: empty session log (no header)")
        try:
            self.header = decode_header(first)
        except SessionLogError as err:
            raise SessionLogError(f"{name}:1: {err}") from err

    def __iter__(self) -> Iterator[Event]:
        st = self.stats
        last_t = -math.inf
        lineno = 1
        pending = next(self._lines, None)
        while pending is not None:
            line = pending
            lineno += 1
            pending = next(self._lines, None)
            if not line.strip():
                st.blank_lines += 1
                continue
            try:
                event = decode_line(line)
            except UnknownSourceError:
                st.unknown_src += 1
                continue
            except SessionLogError as err:
                if self._later_header(line, lineno):
                    continue
                if pending is None:  # nothing follows: a write cut short by a kill
                    st.truncated = 1
                    log.warning("%s:%d: truncated last record ignored (%s)", self.name, lineno, err)
                    return
                st.corrupt += 1
                if len(st.corrupt_lines) < MAX_LISTED_LINES:
                    st.corrupt_lines.append(lineno)
                    log.warning("%s:%d: corrupt record skipped (%s)", self.name, lineno, err)
                continue
            if event.t_s < last_t:
                raise SessionLogError(
                    f"{self.name}:{lineno}: timestamp {event.t_s} goes back from {last_t}"
                )
            last_t = event.t_s
            st.records += 1
            yield event

    def _later_header(self, line: str | bytes, lineno: int) -> bool:
        """True (and counted) if ``line`` is a header matching the first; raises for a
        header of another robot or version; False for anything that is not a header."""
        try:
            header = decode_header(line)
        except SessionLogError:
            return False
        first = self.header
        if header.version != first.version or header.robot != first.robot:
            raise SessionLogError(
                f"{self.name}:{lineno}: a second header of another robot geometry or "
                f"version (another log appended?): {header.robot} v{header.version}, the "
                f"first is {first.robot} v{first.version}"
            )
        self.stats.headers += 1
        log.info("%s:%d: a later header (the writer restarted) skipped", self.name, lineno)
        return True


def read_session(fileobj: Iterable[str | bytes], name: str | None = None) -> SessionReader:
    """Open a session log from a text (or binary) file object or any iterable of lines.

    Validates the header now (``SessionLogError`` if it is missing, bad or of an unknown
    version); iterate the result for the events.
    """
    return SessionReader(fileobj, name or str(getattr(fileobj, "name", "<session>")))


@dataclass(slots=True)
class WriteStats:
    """What :class:`SessionWriter` wrote."""

    records: int = 0
    clamped: int = 0  # events whose timestamp was raised to keep the log monotonic
    dsk_bytes: int = 0
    by_src: dict[str, int] = field(default_factory=dict)


class SessionWriter:
    """Writes a session log to an open text file object, one flushed line per record.

    The header goes out on construction. A timestamp earlier than the previous one (two
    reader threads racing to a queue) is raised to the previous one and counted, so the log
    never goes backwards. Not thread-safe: one thread writes.
    """

    def __init__(
        self,
        fileobj: IO[str],
        robot: RobotGeometry,
        created: str,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        self._f = fileobj
        self._last_t = -math.inf
        self.stats = WriteStats()
        self._put(encode_header(robot, created, meta))

    def _put(self, line: str) -> None:
        # One write call per line: a kill leaves at most one partial last line.
        self._f.write(line + "\n")
        self._f.flush()

    def write(self, event: Event) -> Event:
        """Append ``event`` (flushed); return it as written (with its possibly raised ``t_s``)."""
        t = _finite("t", event.t_s)
        if t < self._last_t:
            self.stats.clamped += 1
            event = replace(event, t_s=self._last_t)
        line = encode_event(event)
        self._put(line)
        self._last_t = event.t_s
        st = self.stats
        st.records += 1
        src = _SRC[type(event)]
        st.by_src[src] = st.by_src.get(src, 0) + 1
        if isinstance(event, DskBytes):
            st.dsk_bytes += len(event.data)
        return event


_SRC = {DskBytes: "dsk", IwText: "iw", Truth: "truth", PoseReset: "pose", MapSwap: "map"}


def pace(
    events: Iterable[Event],
    speed: float | None = None,
    *,
    sleep: Callable[[float], object] | None = None,
    clock: Callable[[], float] | None = None,
) -> Iterator[Event]:
    """Yield ``events`` no faster than their timestamps allow at ``speed``.

    ``speed`` None or 0: as fast as possible (``sleep``/``clock`` unused); 1.0: real time;
    k: k times faster. The first event goes out at once; event i waits until
    ``clock() >= start + (t_i - t_0) / speed``. ``sleep(seconds)`` and ``clock() -> seconds``
    are injected (``time.sleep``/``time.monotonic`` live, fakes in tests). A late consumer is
    not compensated by skipping: events are delayed, never dropped.
    """
    if not speed:
        yield from events
        return
    if speed < 0 or not math.isfinite(speed):
        raise ValueError(f"replay speed must be >= 0 and finite, got {speed}")
    if sleep is None or clock is None:
        raise ValueError("pace() with a speed needs sleep and clock")
    start_wall = 0.0
    start_t: float | None = None
    for event in events:
        if start_t is None:
            start_t = event.t_s
            start_wall = clock()
        else:
            delay = start_wall + (event.t_s - start_t) / speed - clock()
            if delay > 0:
                sleep(delay)
        yield event
