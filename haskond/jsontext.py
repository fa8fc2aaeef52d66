"""Untrusted text to JSON values, one way for every reader of the project.

[P] pure. Everything the project reads as JSON (session logs, KONSENS lines, MQTT payloads,
radio maps, state and cache files, change lists) comes from outside: a file, a socket or a
broker's retained message. :func:`decode` turns any such text into its JSON value or a
:class:`JsonTextError` whose message says what is wrong in one line, so a reader never sees
a ``RecursionError`` (``[`` nested 100,000 deep), a ``UnicodeDecodeError`` or a ``str`` that
cannot be written back as UTF-8 (a lone surrogate):

* ``not UTF-8 text: <reason> at byte <n>`` (bytes) / ``not UTF-8 text: lone surrogate`` (str);
* ``not JSON: nested too deeply``;
* ``not JSON: <the decoder's message, at most 100 characters>`` (also an integer of more
  than 4,300 digits, and ``NaN`` / ``Infinity`` when ``allow_nan`` is False).

The project's formats are UTF-8 (RFC 8259 §8.1): bytes are decoded as UTF-8 only, never
guessed as UTF-16 or UTF-32 as ``json.loads`` does for bytes.
"""

from __future__ import annotations

import json
from typing import Any, Literal

DETAIL_CHARS = 100  # the decoder's message is cut there: it may quote the input


class JsonTextError(ValueError):
    """Text that is not a JSON document. ``kind``: ``"utf8"`` or ``"json"``; ``detail``:
    the message after its ``not UTF-8 text: `` / ``not JSON: `` prefix."""

    def __init__(self, kind: Literal["utf8", "json"], detail: str) -> None:
        prefix = "not UTF-8 text" if kind == "utf8" else "not JSON"
        super().__init__(f"{prefix}: {detail}")
        self.kind = kind
        self.detail = detail


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def decode(data: str | bytes | bytearray | memoryview, *, allow_nan: bool = True) -> Any:
    """The JSON value of ``data`` (UTF-8 bytes, or a str); :class:`JsonTextError` otherwise.
    ``allow_nan=False`` refuses ``NaN``, ``Infinity`` and ``-Infinity``."""
    if isinstance(data, str):
        text = data
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:
            raise JsonTextError("utf8", "lone surrogate") from None
    else:
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as err:
            raise JsonTextError("utf8", f"{err.reason} at byte {err.start}") from None
    try:
        if allow_nan:
            return json.loads(text)
        return json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise JsonTextError("json", "nested too deeply") from None
    except ValueError as err:  # JSONDecodeError, a 4,300-digit integer, a refused constant
        raise JsonTextError("json", str(err)[:DETAIL_CHARS]) from None
