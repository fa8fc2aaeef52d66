"""WiFi scan records and everything about ``iw`` text.

[P] pure: text in, records out; no I/O, no clock. Running ``iw`` is :mod:`haskond.scanner`.

* :func:`parse_scan` reads ``iw dev IF scan`` / ``scan dump`` output (iw 3.x to 6.x) and
  also ``iw dev IF link`` ("Connected to ...") into :class:`BSS` records;
  :func:`parse_scan_stats` also returns the :class:`ParseStats` counters.
* :func:`format_scan` writes iw-style text back (the simulator and the fake ``iw`` of the
  tests use it); ``parse_scan(format_scan(x)) == x``.
* :func:`raise_for_iw` maps iw's exit status and stderr to the :class:`ScanError` tree.
* :func:`to_scan` turns records into a timestamped :class:`Scan`, applying the age and
  allow-list filters: the one way to filter, used by the scanner and the replay core.

docs/iw-scan.md lists the variants handled and why.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace

from haskond.errors import ScanError
from haskond.events import IwText

__all__ = [
    "BSS",
    "InterfaceDown",
    "IwNotFound",
    "NoSuchDevice",
    "ParseStats",
    "Scan",
    "ScanAborted",
    "ScanBusy",
    "ScanError",
    "ScanNotPermitted",
    "ScanTimeout",
    "format_scan",
    "freq_to_channel",
    "is_scan_aborted",
    "parse_scan",
    "parse_scan_stats",
    "raise_for_iw",
    "scan_from_iw",
    "to_scan",
]

# --------------------------------------------------------------------------- errors


class _IwDetail:
    """Attributes every error from :func:`raise_for_iw` carries (plain ``ScanError`` too)."""

    rc: int | None = None  # iw's exit status as given (e.g. 240), None when iw did not run
    errno: int | None = None  # positive errno (16 for busy), None when unknown
    iw_message: str = ""  # iw's own words, e.g. "command failed: ... (-16)"


class ScanBusy(_IwDetail, ScanError):  # noqa: N818 (names fixed by DESIGN.md)
    """EBUSY (-16): another scan (NetworkManager, wpa_supplicant) is running; retry later."""


class ScanAborted(ScanBusy):
    """iw printed ``scan aborted!``: the kernel cancelled the scan; retry later."""


class ScanNotPermitted(_IwDetail, ScanError):  # noqa: N818 (names fixed by DESIGN.md)
    """EPERM (-1): triggering a scan needs CAP_NET_ADMIN; ``scan dump`` does not."""


class InterfaceDown(_IwDetail, ScanError):  # noqa: N818 (names fixed by DESIGN.md)
    """ENETDOWN (-100): the interface exists but is down (``ip link set IF up``)."""


class NoSuchDevice(_IwDetail, ScanError):  # noqa: N818 (names fixed by DESIGN.md)
    """ENODEV (-19): no such interface (unplugged USB dongle, wrong name)."""


class IwNotFound(_IwDetail, ScanError):  # noqa: N818 (names fixed by DESIGN.md)
    """The ``iw`` program is not installed or not on PATH."""


class ScanTimeout(_IwDetail, ScanError):  # noqa: N818 (names fixed by DESIGN.md)
    """``iw`` did not finish within the scanner's ``timeout_s``; it was killed."""


_ERRNO_CLASS: dict[int, type[ScanError]] = {
    16: ScanBusy,
    1: ScanNotPermitted,
    100: InterfaceDown,
    19: NoSuchDevice,
}
# strerror() texts, for a stderr without the "(-N)" code. "No such device or address" is
# ENXIO, not ENODEV, hence the negative look-ahead.
_ERRNO_TEXT: tuple[tuple[re.Pattern[str], int], ...] = (
    (re.compile(r"device or resource busy", re.I), 16),
    (re.compile(r"operation not permitted", re.I), 1),
    (re.compile(r"network is down", re.I), 100),
    (re.compile(r"no such device(?! or address)", re.I), 19),
)
_ERRNO_IN_STDERR = re.compile(r"\((-\d{1,4})\)")


def _errno_of(returncode: int, stderr: str) -> int | None:
    """Positive errno from iw's "(-N)" text, else from the exit status, else from the words."""
    codes = _ERRNO_IN_STDERR.findall(stderr)
    if codes:
        return -int(codes[-1])
    if returncode < 0:  # handed iw's own negative return value
        return -returncode
    if 128 < returncode < 256:  # exit status = 256 - errno (main() returns -errno)
        return 256 - returncode
    for pattern, errno in _ERRNO_TEXT:
        if pattern.search(stderr):
            return errno
    return None


def raise_for_iw(returncode: int, stderr: str) -> None:
    """Raise the typed error for a failed ``iw`` run; return when ``returncode`` is 0.

    ``returncode`` is iw's exit status (iw exits with 256 minus the errno: 240 for -16) or
    iw's negative error (-16); the ``(-16)`` in stderr wins over both. Busy -> ScanBusy,
    EPERM -> ScanNotPermitted, ENETDOWN -> InterfaceDown, ENODEV -> NoSuchDevice, anything
    else -> a plain ScanError. Each carries ``rc``, ``errno`` and ``iw_message``.
    """
    if returncode == 0:
        return
    message = " ".join(stderr.split()) or "(no message on stderr)"
    errno = _errno_of(returncode, stderr)
    cls = _ERRNO_CLASS.get(errno, ScanError) if errno is not None else ScanError
    exc = cls(f"iw failed (exit status {returncode}): {message}")
    # through vars(): a plain ScanError declares no such attributes
    vars(exc).update(rc=returncode, errno=errno, iw_message=message)
    raise exc


def is_scan_aborted(text: str) -> bool:
    """True when iw's stdout says the scan was aborted (iw then exits 0 with no results)."""
    return text.lstrip().startswith("scan aborted!")


# --------------------------------------------------------------------------- records

_CAPABILITY_NAMES = (
    "ESS", "IBSS", "CfPollable", "CfPollReq", "Privacy", "ShortPreamble", "PBCC",
    "ChannelAgility", "SpectrumMgmt", "QoS", "ShortSlotTime", "APSD", "RadioMeasure",
    "DSSS-OFDM", "DelayedBACK", "ImmediateBACK",
)  # fmt: skip
_CAP_PRIVACY = 0x0010
_ASSOCIATED_STATES = frozenset({"associated", "joined"})


def freq_to_channel(freq_mhz: float) -> int | None:
    """IEEE 802.11 channel number of a centre frequency (MHz); None when off every band."""
    f = int(freq_mhz)
    if f != freq_mhz:
        return None
    if f == 2484:
        return 14
    if 2412 <= f < 2484:
        return (f - 2407) // 5
    if 4910 <= f <= 4980:
        return (f - 4000) // 5
    if 5000 < f < 5925:
        return (f - 5000) // 5
    if f == 5935:
        return 2
    if 5950 < f <= 7125:
        return (f - 5950) // 5
    if 58320 <= f <= 70200 and (f - 56160) % 2160 == 0:
        return (f - 56160) // 2160
    return None


@dataclass(frozen=True, slots=True)
class BSS:
    """One access point (or mesh / IBSS peer) as reported by ``iw``.

    ``bssid`` lower-case ``aa:bb:cc:dd:ee:ff``; ``ssid`` decoded text, ``""`` when hidden
    or all zero bytes; ``freq_mhz`` (0.0 when iw printed none); ``signal_dbm`` to 0.01 dB;
    ``last_seen_ms`` age when iw dumped it; ``associated`` is True for the ``-- associated``
    and ``-- joined`` (IBSS) states, and ``state`` keeps iw's word (``"authenticated"``,
    ``"unknown status: 5"``). ``capability`` is the 16-bit capability field;
    ``signal_unspec`` iw's ``N/100`` quality for drivers without dBm;
    ``last_seen_boottime_ms`` CLOCK_BOOTTIME of the last frame (newer iw); ``mesh_id``
    from a ``MESH ID:`` element.
    """

    bssid: str
    ssid: str = ""
    freq_mhz: float = 0.0
    signal_dbm: float | None = None
    last_seen_ms: int | None = None
    associated: bool = False
    state: str | None = None
    iface: str | None = None
    capability: int | None = None
    signal_unspec: int | None = None
    last_seen_boottime_ms: int | None = None
    mesh_id: str | None = None

    def __post_init__(self) -> None:
        # One truth for association: the state word and the flag always agree.
        if self.state in _ASSOCIATED_STATES:
            if not self.associated:
                object.__setattr__(self, "associated", True)
        elif self.associated:
            object.__setattr__(self, "state", "associated")

    @property
    def channel(self) -> int | None:
        """Channel number derived from ``freq_mhz`` (2.4, 4.9, 5, 6 and 60 GHz bands)."""
        return freq_to_channel(self.freq_mhz)

    @property
    def privacy(self) -> bool | None:
        """True when the capability field says the BSS is encrypted; None when unknown."""
        return None if self.capability is None else bool(self.capability & _CAP_PRIVACY)


@dataclass(slots=True)
class ParseStats:
    """What :func:`parse_scan_stats` met; data errors are counted, never raised."""

    blocks: int = 0  # BSS / "Connected to" headers seen
    records: int = 0  # BSS records returned
    masked: int = 0  # headers whose address is not a MAC (skipped unless keep_masked)
    no_freq: int = 0  # records without a top-level freq: line (freq_mhz = 0.0)
    bad_values: int = 0  # known fields whose value did not parse (field left None)
    orphan_lines: int = 0  # known field lines before any header
    forged: int = 0  # "BSS" lines inside a WPS string that cannot be iw's (not headers)


@dataclass(frozen=True, slots=True)
class Scan:
    """One scan: ``t_s`` monotonic seconds, ``wall_s`` Unix seconds (or None), the records.

    ``n_stale`` / ``n_unlisted`` count the records :func:`to_scan` dropped for age and for
    the allow-lists.
    """

    t_s: float
    wall_s: float | None
    iface: str
    bss: tuple[BSS, ...]
    n_stale: int = 0
    n_unlisted: int = 0

    def rss(self) -> dict[str, float]:
        """BSSID -> signal in dBm; records without a dBm signal are skipped; a BSSID seen
        twice keeps its strongest signal."""
        out: dict[str, float] = {}
        for b in self.bss:
            s = b.signal_dbm
            if s is not None and (b.bssid not in out or s > out[b.bssid]):
                out[b.bssid] = s
        return out


def to_scan(
    bsss: Iterable[BSS],
    t_s: float,
    wall_s: float | None = None,
    iface: str = "",
    max_age_ms: int | None = None,
    allow_bssids: Iterable[str] | None = None,
    allow_ssids: Iterable[str] | None = None,
) -> Scan:
    """A :class:`Scan` of the records that pass the filters.

    ``max_age_ms`` drops records whose ``last_seen_ms`` is older (records without an age
    are kept). With ``allow_bssids`` and/or ``allow_ssids`` (None = no filter), a record
    is kept when its BSSID (case-insensitive) or its SSID is on a list.
    """
    bssids = None if allow_bssids is None else frozenset(b.lower() for b in allow_bssids)
    ssids = None if allow_ssids is None else frozenset(allow_ssids)
    filtered = bssids is not None or ssids is not None
    kept: list[BSS] = []
    stale = unlisted = 0
    for b in bsss:
        if max_age_ms is not None and b.last_seen_ms is not None and b.last_seen_ms > max_age_ms:
            stale += 1
            continue
        if filtered and not (
            (bssids is not None and b.bssid in bssids) or (ssids is not None and b.ssid in ssids)
        ):
            unlisted += 1
            continue
        kept.append(b)
    return Scan(t_s, wall_s, iface, tuple(kept), stale, unlisted)


def raise_for_run(event: IwText) -> None:
    """Raise the ScanError of a failed iw run: :func:`raise_for_iw` on its exit status and
    stderr, then ScanAborted when stdout says ``scan aborted!`` (iw exits 0 then).
    The live scanner and the replay core both judge a run with this."""
    raise_for_iw(event.rc, event.stderr)
    if is_scan_aborted(event.text):
        raise ScanAborted("iw: scan aborted! (the kernel cancelled the scan)")


def scan_from_iw(
    event: IwText,
    *,
    wall_s: float | None = None,
    max_age_ms: int | None = None,
    allow_bssids: Iterable[str] | None = None,
    allow_ssids: Iterable[str] | None = None,
) -> Scan:
    """Replay one recorded iw run: :func:`raise_for_iw`, :func:`parse_scan`, :func:`to_scan`.

    Raises the ScanError subclass the run failed with; ``scan aborted!`` is ScanAborted.
    """
    raise_for_run(event)
    return to_scan(
        parse_scan(event.text),
        event.t_s,
        wall_s,
        event.iface,
        max_age_ms=max_age_ms,
        allow_bssids=allow_bssids,
        allow_ssids=allow_ssids,
    )


# --------------------------------------------------------------------------- parsing

# The parser does not visit every line in Python: str.find (C speed) locates the record
# headers, then the few top-level fields of each record, which iw prints first. The long
# element sections (HT/VHT/HE/EHT capabilities, RSN, WPS, vendor elements, ...) are never
# looked at, which keeps a 60-AP scan (~4,000 lines) near 1 ms. A record whose layout is
# not iw's regular one is read by a general line walk (same rules, slower).
_LINK_WORDS = ("Connected to ", "Authenticated with ", "Joined IBSS ")
_HEADER = re.compile(r"(BSS|Connected to|Authenticated with|Joined IBSS)[ \t]+([^\s(]*)(.*)")
_HEADER_STATE = {
    "Connected to": "associated",
    "Authenticated with": "authenticated",
    "Joined IBSS": "joined",
}
_MAC = re.compile(r"[0-9a-f]{2}(?:([:-])[0-9a-f]{2})(?:\1[0-9a-f]{2}){4}")
_KEYS = ("freq:", "signal:", "last seen:", "SSID:", "capability:")
_FREQ = re.compile(r"[ \t]*(\d{1,9}(?:\.\d{1,9})?)", re.ASCII)
_SIGNAL = re.compile(r"[ \t]*(-?)(\d{1,6})(?:\.(-?)(\d{1,6}))?", re.ASCII)
_UNSPEC = re.compile(r"[ \t]*(\d{1,6})[ \t]*/[ \t]*100", re.ASCII)
_AGE = re.compile(r"[ \t]*(-?\d{1,12})[ \t]*ms", re.ASCII)
_BOOTTIME = re.compile(r"[ \t]*(\d{1,15})(?:\.(\d{1,9}))?[ \t]*s", re.ASCII)
_CAPA = re.compile(r"\(0x([0-9a-fA-F]{1,8})\)")
_ESCAPE = re.compile(r"\\x([0-9a-fA-F]{2})")
_INVALID_IE = re.compile(
    r"<invalid:[ \t]*(?:no data|[0-9]+ bytes?:((?:[ \t]*[0-9a-fA-F]{2})*))[ \t]*>$"
)
_ORPHAN = re.compile(r"^[ \t]*(?:freq|signal|last seen|SSID|MESH ID|capability):", re.MULTILINE)

_WIDTHS: dict[str, int] = {}

Header = tuple[int, int, str, str, str]  # line start, line end, kind, address, rest


def _width(indent: str) -> int:
    """Columns of an indentation (tabs to 8), cached: there are only a handful of them."""
    w = _WIDTHS.get(indent)
    if w is None:
        w = len(indent.expandtabs(8))
        if len(_WIDTHS) < 256:
            _WIDTHS[indent] = w
    return w


def _normalize_mac(token: str) -> str | None:
    """``aa:bb:cc:dd:ee:ff`` from a MAC in any case, ``:`` or ``-`` separated; else None."""
    low = token.lower()
    if len(low) == 17 and _MAC.fullmatch(low):
        return low.replace("-", ":")
    return None


def _is_header(indent: str, kind: str, token: str, rest: str) -> bool:
    """Tell a record header from look-alikes such as ``BSS Load:`` (indentation stripped)."""
    if not token or token.endswith(":"):
        return False
    if kind != "BSS" or indent:
        return _normalize_mac(token) is not None
    return "(on" in rest or token.count(":") >= 2 or token.count("-") >= 2


def _header_at(text: str, i: int, indented: bool, found: list[Header]) -> None:
    """Append the header starting at ``i`` if it is one (whitespace-only before it)."""
    ls = text.rfind("\n", 0, i) + 1
    indent = text[ls:i]
    if indent and (not indented or indent.strip(" \t")):
        return
    eol = text.find("\n", i)
    if eol == -1:
        eol = len(text)
    m = _HEADER.match(text, i, eol)
    if m is not None:
        kind, token, rest = m.groups()
        if _is_header(indent, kind, token, rest):
            found.append((ls, eol, kind, token, rest))


def _find_all(text: str, word: str, lo: int, hi: int) -> Iterator[int]:
    i = text.find(word, lo, hi)
    while i != -1:
        yield i
        i = text.find(word, i + 1, hi)


# iw prints five WPS attributes with printf("%.*s"): the AP's bytes as they are, newlines
# included (scan.c, print_wifi_wps), so an AP can write lines, a whole "BSS ..." record
# included, into the scan text. One attribute holds at most 251 bytes (a vendor element
# carries 255; 4 are its OUI and type), so such a line can only start within the 251
# bytes after a label: the string's reach. Escaped bytes (\xNN, 4 characters) and CRLF
# line ends make a reach longer in characters, never past 4 per byte.
_WPS_STRING = re.compile(r" \* (?:Device name|Manufacturer|Model|Model Number|Serial Number): ")
_WPS_STRING_MAX_BYTES = 251
_PLAIN_WINDOW = 300  # > 251 plain bytes + the longest label (18)
_WIDE_WINDOW = 4 * _WPS_STRING_MAX_BYTES + 20


def _reach_end(text: str, start: int) -> int:
    """End of the text 251 bytes of a WPS string can cover from ``start``."""
    seg = text[start : start + _WPS_STRING_MAX_BYTES]
    if seg.isascii() and "\\" not in seg and "\r" not in seg:
        return start + len(seg)
    budget = _WPS_STRING_MAX_BYTES
    i, n = start, len(text)
    while i < n and budget > 0:
        if text[i] == "\\" and _ESCAPE.match(text, i):  # one byte, escaped by iw or the scanner
            i += 4
        elif text.startswith("\r\n", i):  # a newline written as CRLF
            i += 2
        else:
            budget -= len(text[i].encode("utf-8", "surrogatepass"))
            i += 1
            continue
        budget -= 1
    return i


def _in_wps_string(text: str, pos: int) -> bool:
    """True when ``pos`` lies inside a WPS string's reach (the text there may be the AP's).

    Only a label at most 300 characters back can reach ``pos`` when those characters are
    plain ASCII (they alone are 251 bytes and more); else the window is 1,024 back.
    """
    lo = pos - _PLAIN_WINDOW
    seg = text[max(lo, 0) : pos]
    if not (seg.isascii() and "\\" not in seg and "\r" not in seg):
        lo = pos - _WIDE_WINDOW
    m = _WPS_STRING.search(text, max(lo, 0), pos)
    while m is not None:
        if pos < _reach_end(text, m.end()):
            return True
        m = _WPS_STRING.search(text, m.end(), pos)
    return False


def _forged(text: str, head: Header, hi: int) -> bool:
    """True when a header inside a WPS string's reach cannot be iw's own.

    iw prints a ``last seen:`` line for every record, and only there (no element printer
    does); a record whose header lies inside a reach is iw's only if one of its
    ``last seen:`` lines starts outside every reach, before the next candidate header at
    ``hi``. A forged record's lines are all the AP's text, within the reach.
    """
    eol = head[1]
    for i in _find_all(text, "last seen:", eol, hi):
        ls = text.rfind("\n", 0, i) + 1
        if ls > eol and not text[ls:i].strip(" \t") and not _in_wps_string(text, ls):
            return False
    return True


def _headers(text: str) -> tuple[list[Header], int]:
    """Record headers in text order, and how many look-alikes inside WPS strings were
    dropped.

    iw starts them in column 0; only when there is none there (a capture pasted with
    indentation) are indented ``BSS`` lines considered. ``iw link`` headers ("Connected
    to ...") are looked for before the first ``BSS`` header. A header that starts inside
    a WPS string's reach is dropped when :func:`_forged` says it cannot be iw's.
    """
    found: list[Header] = []
    if text.startswith("BSS"):
        _header_at(text, 0, False, found)
    for i in _find_all(text, "\nBSS", 0, len(text)):
        _header_at(text, i + 1, False, found)
    if not found:
        for i in _find_all(text, "BSS", 0, len(text)):
            _header_at(text, i, True, found)
    hi = found[0][0] if found else len(text)
    links: list[Header] = []
    for word in _LINK_WORDS:
        for i in _find_all(text, word, 0, hi):
            _header_at(text, i, True, links)
    if links:
        found = sorted(links + found)
    if len(found) < 2 or "WPS:" not in text:  # iw prints the labels only inside a WPS element
        return found, 0
    kept = found[:1]
    for n in range(1, len(found)):
        head = found[n]
        hi = found[n + 1][0] if n + 1 < len(found) else len(text)
        if not _in_wps_string(text, head[0]) or not _forged(text, head, hi):
            kept.append(head)
    return kept, len(found) - len(kept)


def _top_level(text: str, key: str, lo: int, hi: int, base: int) -> Iterator[str]:
    """Values of ``key`` (e.g. ``"MESH ID:"``) on lines of [lo, hi) indented <= ``base``,
    lines that start inside a WPS string's reach left out."""
    n = len(key)
    for i in _find_all(text, key, lo, hi):
        ls = text.rfind("\n", 0, i) + 1
        indent = text[ls:i]
        if ls > lo and not indent.strip(" \t") and (not indent or _width(indent) <= base):
            if _in_wps_string(text, ls):
                continue
            eol = text.find("\n", i, hi)
            yield text[i + n : hi if eol == -1 else eol]


_FIRST_INDENT = re.compile(r"\n(?:[ \t\r]*\n)*([ \t]*)")
_ATTRS = (("freq:", "freq"), ("capability:", "capability"))
_TWO_FORMS = (
    ("signal:", "signal", "/", "signal/100"),
    ("last seen:", "last seen", "boottime", "boottime"),
)


def _block_fields(text: str, lo: int, hi: int) -> tuple[dict[str, str], int]:
    """Raw top-level field values of a record body, and its top-level indentation width.

    Fast path for iw's regular layout: one str.find per key of newline + the record's
    indentation + key (iw prints the record's attributes before its first element, the
    SSID), so no line of the long element sections is visited in Python. When a field
    that layout always has (freq, signal, last seen, SSID) is not found so, or the SSID
    comes after a WPS element, :func:`_walk_fields` applies the general rule instead.
    """
    m = _FIRST_INDENT.match(text, lo, hi)
    if m is None:
        return {}, 0
    ind = m.group(1)
    lead = "\n" + ind
    fields: dict[str, str] = {}
    at = text.find(lead + "SSID:", lo, hi)
    if at == -1 or text.find("WPS:", lo, at) != -1:  # no SSID before a WPS element
        return _walk_fields(text, lo, hi)
    limit = at
    eol = text.find("\n", at + 1, hi)
    fields["SSID"] = text[at + len(lead) + 5 : hi if eol == -1 else eol]
    for key, name in _ATTRS:
        i = text.find(lead + key, lo, limit)
        if i != -1:
            eol = text.find("\n", i + 1, limit)
            fields[name] = text[i + len(lead) + len(key) : limit if eol == -1 else eol]
    for key, plain, mark, other in _TWO_FORMS:
        i = text.find(lead + key, lo, limit)
        while i != -1:
            eol = text.find("\n", i + 1, limit)
            value = text[i + len(lead) + len(key) : limit if eol == -1 else eol]
            fields.setdefault(other if mark in value else plain, value)
            if plain in fields and other in fields:
                break
            i = -1 if eol == -1 else text.find(lead + key, eol, limit)
    if "freq" not in fields or "last seen" not in fields:
        return _walk_fields(text, lo, hi)
    if "signal" not in fields and "signal/100" not in fields:
        return _walk_fields(text, lo, hi)
    return fields, _width(ind)


def _walk_fields(text: str, lo: int, hi: int) -> tuple[dict[str, str], int]:
    """Raw top-level field values of a record body, and its top-level indentation width.

    The general rule: ``lo`` is the header's line end, ``hi`` the next header's line
    start; top level = lines indented no deeper than the first non-blank line after the
    header (tabs count 8 columns); deeper lines belong to elements and are skipped; the
    first occurrence of a field wins. The body is read in growing windows and the walk
    stops once the SSID element and the record's own attributes have been seen. A line
    after the record's WPS element that starts inside a WPS string's reach is skipped.
    """
    fields: dict[str, str] = {}
    base = -1
    base_indent = ""
    keyed: tuple[str, ...] = ()  # base_indent + key: one C-level test per line
    start = lo + 1
    window = 768
    # a line after the record's own WPS element may be the AP's text (see _in_wps_string)
    wps_at = text.find("WPS:", lo, hi)
    while start < hi:
        stop = min(hi, start + window)
        chunk = text[start:stop]
        if stop < hi:
            nl = chunk.rfind("\n")
            if nl != -1:  # end the window on a line boundary
                chunk = chunk[:nl]
                stop = start + nl + 1
        next_at = start
        start = stop
        window *= 4
        for line in chunk.split("\n"):
            at = next_at
            next_at += len(line) + 1
            if line.startswith(keyed):
                body = line[len(base_indent) :]
            elif base_indent and line.startswith(base_indent):
                continue  # another top-level line, or one nested deeper
            else:  # the first line, a blank one, or another indentation style
                body = line.lstrip(" \t")
                if not body or body == "\r":
                    continue
                cut = len(line) - len(body)
                if base < 0:
                    base_indent = line[:cut]
                    base = _width(base_indent)
                    keyed = tuple(base_indent + k for k in _KEYS)
                elif cut and _width(line[:cut]) > base:
                    continue  # nested inside an element
                if not body.startswith(_KEYS):
                    continue
            key, _, value = body.partition(":")
            if key == "signal" and "/" in value:
                key = "signal/100"
            elif key == "last seen" and "boottime" in value:
                key = "boottime"
            if key not in fields:
                if wps_at != -1 and at > wps_at and _in_wps_string(text, at):
                    continue
                fields[key] = value
                if (
                    "SSID" in fields
                    and "freq" in fields
                    and "last seen" in fields
                    and ("signal" in fields or "signal/100" in fields)
                ):
                    start = hi
                    break
    return fields, max(base, 0)


def _mesh_id(text: str, lo: int, hi: int, base: int) -> str | None:
    """The raw ``MESH ID:`` value of a record body, if it has one at top level."""
    for v in _top_level(text, "MESH ID:", lo, hi, base):
        return v
    return None


def _decode_ssid(raw: str) -> str:
    """Text of an iw-escaped SSID: ``\\xNN`` bytes, UTF-8 with replacement; all-zero -> ""."""
    if raw.startswith("<invalid"):  # iw prints over-long SSIDs as hex bytes
        m = _INVALID_IE.match(raw.rstrip())
        if m is not None:
            data = bytes.fromhex("".join((m.group(1) or "").split()))
            return "" if data.count(0) == len(data) else data.decode("utf-8", "replace")
    if "\\" not in raw:
        if "\x00" not in raw:
            return raw
        data = raw.encode("utf-8", "surrogatepass")
    else:
        buf = bytearray()
        for i, part in enumerate(_ESCAPE.split(raw)):
            if i % 2:
                buf.append(int(part, 16))
            elif part:
                buf += part.encode("utf-8", "surrogatepass")
        data = bytes(buf)
    if data.count(0) == len(data):
        return ""
    return data.decode("utf-8", "replace")


def _ie_value(value: str) -> str:
    """An element's text after ``NAME:``: drop iw's one separating space and a CR."""
    if value.endswith("\r"):
        value = value.rstrip("\r")
    return value[1:] if value.startswith(" ") else value


def _parse_signal(value: str) -> float | None:
    """dBm from ``-48.00 dBm`` / ``-51 dBm``; also iw's ``-48.-50`` (``%d.%.2d`` of -4850)."""
    word = value.split(None, 1)[0] if value.strip() else ""
    if word.isascii() and word.lstrip("-").replace(".", "", 1).isdigit() and len(word) < 12:
        return float(word)  # the usual "-67.00"
    m = _SIGNAL.match(value)
    if m is None:
        return None
    neg_int, whole, neg_frac, frac = m.groups()
    v = float(f"{whole}.{frac}" if frac else whole)
    return -v if (neg_int or neg_frac) else v


def _parse_freq(value: str) -> float | None:
    """MHz from ``2412`` or ``2412.0`` (iw 5.9+ prints the kHz offset after the point)."""
    word = value.strip()
    if word.isascii() and word.replace(".", "", 1).isdigit() and len(word) < 20:
        return float(word)
    m = _FREQ.match(value)
    return None if m is None else float(m.group(1))


def _parse_age(value: str) -> int | None:
    """Milliseconds from ``5939 ms ago``."""
    words = value.split(None, 1)
    if words and words[0].isascii() and words[0].isdigit() and len(words[0]) < 13:
        return int(words[0])
    m = _AGE.match(value)
    return None if m is None else int(m.group(1))


def _parse_capability(value: str) -> int | None:
    """The 16-bit field from ``ESS Privacy ShortSlotTime (0x0411)``."""
    m = _CAPA.search(value, value.rfind("(0x"))
    return None if m is None else int(m.group(1), 16)


def _head_rest(rest: str) -> tuple[str | None, str | None]:
    """(iface, state) from what follows the address: ``(on wlan0) -- associated``."""
    r = rest.strip()
    iface = state = None
    if r.startswith("(on"):
        j = r.find(")")
        if j != -1:
            iface = r[3:j].strip()
            r = r[j + 1 :].lstrip()
    if r.startswith("--"):
        state = r[2:].strip() or None
    return iface, state


def _build(
    kind: str,
    token: str,
    rest: str,
    fields: dict[str, str],
    stats: ParseStats,
    keep_masked: bool,
) -> BSS | None:
    """One record from its header and raw field values; bad values are counted as None."""
    bssid = _normalize_mac(token)
    if bssid is None:
        stats.masked += 1
        if not keep_masked:
            return None
        bssid = token.lower()
    iface, state = _head_rest(rest)
    if kind != "BSS":
        state = _HEADER_STATE[kind]

    freq_mhz = 0.0
    v = fields.get("freq")
    if v is None:
        stats.no_freq += 1
    else:
        f = _parse_freq(v)
        if f is None:
            stats.bad_values += 1
        else:
            freq_mhz = f

    signal_dbm = None
    if (v := fields.get("signal")) is not None:
        signal_dbm = _parse_signal(v)
        if signal_dbm is None:
            stats.bad_values += 1

    signal_unspec = None
    if (v := fields.get("signal/100")) is not None:
        if (m := _UNSPEC.match(v)) is None:
            stats.bad_values += 1
        else:
            signal_unspec = int(m.group(1))

    last_seen_ms = None
    if (v := fields.get("last seen")) is not None:
        last_seen_ms = _parse_age(v)
        if last_seen_ms is None:
            stats.bad_values += 1

    boottime_ms = None
    if (v := fields.get("boottime")) is not None:
        if (m := _BOOTTIME.match(v)) is None:
            stats.bad_values += 1
        else:
            boottime_ms = int(m.group(1)) * 1000 + int(((m.group(2) or "") + "000")[:3])

    capability = None
    if (v := fields.get("capability")) is not None:
        capability = _parse_capability(v)
        if capability is None:
            stats.bad_values += 1

    v = fields.get("SSID")
    ssid = "" if v is None else _decode_ssid(_ie_value(v))
    # positional, in field order: the parser's hot path
    return BSS(
        bssid,
        ssid,
        freq_mhz,
        signal_dbm,
        last_seen_ms,
        state in _ASSOCIATED_STATES,
        state,
        iface,
        capability,
        signal_unspec,
        boottime_ms,
        None,
    )


def parse_scan_stats(
    text: str | bytes, *, keep_masked: bool = False
) -> tuple[list[BSS], ParseStats]:
    """Parse ``iw dev IF scan`` / ``scan dump`` / ``link`` output; also return the counters.

    A record's fields are taken from its top level only (lines no deeper than the first
    line after its header) and the first occurrence wins, so a ``signal:`` or ``freq:``
    nested in an element never overrides the record's own. A header whose address is not
    a MAC (submitters mask them: ``xx:xx:xx:xx:3e:41``) is skipped and counted in
    ``masked``, or kept with its address as written when ``keep_masked``. Never raises on
    any text. Allocates the returned records only. Bytes are decoded as UTF-8, invalid
    bytes becoming ``\\xNN`` escapes (as :mod:`haskond.scanner` does).
    """
    if not isinstance(text, str):
        text = bytes(text).decode("utf-8", "backslashreplace")
    stats = ParseStats()
    out: list[BSS] = []
    heads, stats.forged = _headers(text)
    preamble = text[: heads[0][0]] if heads else text
    if preamble:
        stats.orphan_lines = len(_ORPHAN.findall(preamble))
    stats.blocks = len(heads)
    mesh_at = text.find("MESH ID:")  # mesh points are rare: one scan finds them all
    for n, (_, eol, kind, token, rest) in enumerate(heads):
        hi = heads[n + 1][0] if n + 1 < len(heads) else len(text)
        fields, base = _block_fields(text, eol, hi)
        bss = _build(kind, token, rest, fields, stats, keep_masked)
        if mesh_at != -1 and mesh_at < hi:
            if bss is not None and (v := _mesh_id(text, eol, hi, base)) is not None:
                bss = replace(bss, mesh_id=_decode_ssid(_ie_value(v)))
            mesh_at = text.find("MESH ID:", hi)
        if bss is not None:
            out.append(bss)
    stats.records = len(out)
    return out, stats


def parse_scan(text: str | bytes) -> list[BSS]:
    """Parse ``iw dev IF scan`` / ``scan dump`` output into records, in iw's order.

    See :func:`parse_scan_stats` for the rules and the counters; never raises.
    """
    return parse_scan_stats(text)[0]


# --------------------------------------------------------------------------- formatting


def _escape_ssid(ssid: str) -> str:
    """iw's escaping of an SSID: printable ASCII as is, inner spaces as is, else ``\\xNN``.

    SSIDs over 32 bytes come out as iw prints an over-long element (``<invalid: ...>``).
    """
    data = ssid.encode("utf-8", "surrogatepass")
    if len(data) > 32:
        return f"<invalid: {len(data)} bytes: {data.hex(' ')}>"
    last = len(data) - 1
    parts: list[str] = []
    for i, byte in enumerate(data):
        if 0x21 <= byte <= 0x7E and byte != 0x5C:
            parts.append(chr(byte))
        elif byte == 0x20 and 0 < i < last:
            parts.append(" ")
        else:
            parts.append(f"\\x{byte:02x}")
    out = "".join(parts)
    if out.startswith("<invalid"):  # keep a literal "<invalid..." SSID apart from the hex form
        out = "\\x3c" + out[1:]
    return out


def _format_freq(freq_mhz: float) -> str:
    if freq_mhz == int(freq_mhz):
        return str(int(freq_mhz))
    return repr(freq_mhz)


def _capability_words(capability: int) -> str:
    return "".join(f" {n}" for i, n in enumerate(_CAPABILITY_NAMES) if capability & (1 << i))


def format_scan(bsss: Iterable[BSS]) -> str:
    """iw-style ``scan`` text for records (tab indentation, as iw 5.x/6.x prints it).

    Exact inverse of :func:`parse_scan` for records whose ``signal_dbm`` has at most two
    decimals (iw prints mBm) and whose ``freq_mhz`` is finite and non-negative.
    """
    lines: list[str] = []
    add = lines.append
    for b in bsss:
        head = f"BSS {b.bssid}"
        if b.iface is not None:
            head += f"(on {b.iface})"
        if b.state:
            head += f" -- {b.state}"
        add(head)
        if b.last_seen_boottime_ms is not None:
            s, ms = divmod(b.last_seen_boottime_ms, 1000)
            add(f"\tlast seen: {s}.{ms:03d}s [boottime]")
        add(f"\tfreq: {_format_freq(b.freq_mhz)}")
        add("\tbeacon interval: 100 TUs")
        if b.capability is not None:
            add(f"\tcapability:{_capability_words(b.capability)} (0x{b.capability:04x})")
        if b.signal_dbm is not None:
            add(f"\tsignal: {b.signal_dbm:.2f} dBm")
        if b.signal_unspec is not None:
            add(f"\tsignal: {b.signal_unspec}/100")
        if b.last_seen_ms is not None:
            add(f"\tlast seen: {b.last_seen_ms} ms ago")
        add("\tInformation elements from Probe Response frame:")
        add(f"\tSSID: {_escape_ssid(b.ssid)}")
        channel = b.channel
        if channel is not None and b.freq_mhz < 2500:
            add(f"\tDS Parameter set: channel {channel}")
        if b.mesh_id is not None:
            add(f"\tMESH ID: {_escape_ssid(b.mesh_id)}")
    return "\n".join(lines) + "\n" if lines else ""
