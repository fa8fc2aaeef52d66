"""The one config mechanism of every RFKON program: TOML sections -> frozen dataclasses.

[P] pure: text and mappings in, dataclass instances out; the caller reads the file. Used by
``haskond.config`` (``haskond run``) and ``sensdug.config`` (``sensdug run``, ``konsens
serve``); each keeps only its schema (the dataclasses, range checks, sub-tables).

A schema is one dataclass per TOML section; a field's annotation is its type (``bool``,
``int``, ``float``, ``str``, a ``Literal[...]`` of choices, a tuple of numbers, or ``X |
None`` for "absent = None"). Precedence, highest first: command-line overrides
(``{"section.key": value}``; ``None`` = not given), environment variables
``<PREFIX><SECTION>_<KEY>`` (text, converted), the TOML file, the dataclass defaults. Keys
whose value is a TOML table (``tables``) come from the file only. Every error is a
:class:`~haskond.errors.ConfigError` naming the key path and what is allowed.
"""

from __future__ import annotations

import datetime
import math
import re
import tomllib
import typing
from collections.abc import Callable, Collection, Mapping
from dataclasses import fields
from typing import Any, Literal

from haskond.errors import ConfigError

__all__ = [
    "FILE",
    "TableParser",
    "Values",
    "allowed",
    "build_section",
    "coerce",
    "load_toml",
    "merge_sources",
    "mongo_timeout_options",
    "redact_uri",
    "show",
    "source_label",
    "unix_time",
]

FILE = "file"
"""The source of values read from the TOML file (others: ``environment VAR``,
``command line``)."""

Values = dict[str, dict[str, tuple[Any, str]]]
"""``{section: {key: (value, source)}}``: every given value and where it came from."""

TableParser = Callable[[Any, str], Any]
"""Parses a sub-table's value; arguments: the value and its key path."""


def load_toml(text: str, name: str) -> dict[str, Any]:
    """The TOML document of ``text``; ConfigError naming ``name`` (the file) when invalid."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{name}: not valid TOML: {err}") from err
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(f"{name}: not valid TOML: arrays or tables nested too deeply") from None
    except ValueError as err:  # an integer of more than 4300 digits (int() refuses it)
        raise ConfigError(f"{name}: not valid TOML: {err}") from None


def merge_sources(
    doc: Mapping[str, Any],
    sections: Collection[str],
    *,
    name: str = "<config>",
    env: Mapping[str, str] | None = None,
    env_prefix: str = "",
    overrides: Mapping[str, Any] | None = None,
) -> Values:
    """Every value of the file ``doc``, then the environment (``env_prefix`` + ``SECTION_KEY``
    variables; none when ``env_prefix`` is empty), then ``overrides``, each later one
    replacing an earlier one. Unknown sections raise ConfigError (a file's named with
    ``name``; keys are checked by :func:`build_section`)."""
    listed = ", ".join(sections)
    merged: Values = {}
    for sec, table in doc.items():
        if sec not in sections:
            raise ConfigError(f"{name}: [{sec}]: unknown section; allowed: {listed}")
        if not isinstance(table, dict):
            raise ConfigError(f"{name}: {sec}: must be a table ([{sec}])")
        merged[sec] = {k: (v, FILE) for k, v in table.items()}
    for var, value in sorted((env or {}).items()):
        if not env_prefix or not var.startswith(env_prefix):
            continue
        sec, _, key = var[len(env_prefix) :].lower().partition("_")
        if sec not in sections or not key:
            raise ConfigError(
                f"{var}: unknown variable; use {env_prefix}<SECTION>_<KEY>, sections: {listed}"
            )
        merged.setdefault(sec, {})[key] = (value, f"environment {var}")
    for path, value in (overrides or {}).items():
        if value is None:
            continue
        sec, _, key = path.partition(".")
        if sec not in sections:
            raise ConfigError(f"{path}: unknown section; allowed: {listed}")
        merged.setdefault(sec, {})[key] = (value, "command line")
    return merged


def build_section(
    cls: type,
    section: str,
    values: Mapping[str, tuple[Any, str]],
    *,
    tables: Mapping[str, TableParser] | None = None,
    check: Callable[[str, Any], None] | None = None,
    name: str | None = None,
) -> Any:
    """``cls(**values)`` with every value checked against its field's annotation.

    ``tables``: keys whose value is a TOML table, parsed by their own function (from the
    file only). ``check(path, value)``: the schema's range checks, after the type check.
    Raises ConfigError naming ``section.key``: unknown key (with the allowed keys), wrong
    type (with the allowed values); ``cls``'s own validation may raise more. With ``name``
    (the file), each message starts with where the bad value came from: ``name`` for the
    file, the variable for the environment (``HASKOND_MQTT_QOS: mqtt.qos: ...``), ``command
    line`` for a flag.
    """
    hints = typing.get_type_hints(cls)
    tables = tables or {}
    kwargs: dict[str, Any] = {}
    for key, (value, source) in values.items():
        path = f"{section}.{key}"
        try:
            if key not in hints or (key in tables and source != FILE):
                names = ", ".join(f.name for f in fields(cls))
                where = "" if source == FILE or name is not None else f" ({source})"
                raise ConfigError(f"{path}: unknown key{where}; allowed in [{section}]: {names}")
            if key in tables:
                kwargs[key] = tables[key](value, path)
                continue
            value = coerce(path, hints[key], value, from_text=source != FILE)
            if check is not None:
                check(path, value)
        except ConfigError as err:
            if name is None:
                raise
            raise ConfigError(f"{source_label(source, name)}: {err}") from None
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except ConfigError as err:
        if name is None:
            raise
        raise ConfigError(f"{name}: {err}") from None


def source_label(source: str, name: str) -> str:
    """Who to blame for a value from ``source`` (a :data:`Values` source): the file
    ``name``, the environment variable (``HASKOND_MQTT_QOS``), or ``command line``."""
    if source == FILE:
        return name
    return source.removeprefix("environment ")


def show(value: Any, limit: int = 40) -> str:
    """``repr(value)`` cut to about ``limit`` characters, for a one-line error message
    (a value may be a 400-digit number or an array nested a thousand deep)."""
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # an int over 4300 digits, a too-deep list
        text = f"<a {type(value).__name__} too large to show>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def allowed(tp: Any) -> str:
    """What a value of type ``tp`` may be, for an error message."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if args:
        tp = args[0]
    if origin is tuple:
        return "an array of numbers"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        tp, str(tp)
    )


def coerce(path: str, tp: Any, value: Any, *, from_text: bool) -> Any:
    """``value`` checked against the annotation ``tp`` (ints become floats for ``float``);
    ``from_text``: a string from the environment or a flag, converted first. Raises
    ConfigError naming ``path`` and the allowed values."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{path}: {show(value)} is not {allowed(tp)}")
        return value
    args = typing.get_args(tp)
    if origin is not None and type(None) in args:  # X | None: TOML has no null; absent = None
        inner = next(a for a in args if a is not type(None))
        return coerce(path, inner, value, from_text=from_text)
    if origin is tuple:
        if not isinstance(value, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(f"{path}: {show(value)} is not {allowed(tp)}")
        if len(args) >= 2 and args[1] is not Ellipsis and len(value) != len(args):
            raise ConfigError(f"{path}: needs {len(args)} numbers, got {len(value)}")
        try:
            numbers = tuple(float(v) for v in value)
        except OverflowError:
            raise ConfigError(f"{path}: {show(value)} has a number too large") from None
        if not all(math.isfinite(v) for v in numbers):
            raise ConfigError(f"{path}: {show(value)} has a number that is not finite")
        return numbers
    if from_text and isinstance(value, str) and tp is not str:
        value = _from_text(path, tp, value)
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            try:
                value = float(value)
            except OverflowError:  # an integer beyond the float range (1.8e308)
                raise ConfigError(f"{path}: {show(value)} is too large for a number") from None
            ok = math.isfinite(value)
    elif tp is str:
        ok = isinstance(value, str)
    else:  # pragma: no cover - only the types above are declared
        ok = isinstance(value, tp)
    if not ok:
        raise ConfigError(f"{path}: {show(value)} is not {allowed(tp)}")
    return value


def _from_text(path: str, tp: Any, text: str) -> Any:
    t = text.strip()
    if tp is bool:
        low = t.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{path}: {show(text)} is not true or false")
    try:
        return int(t) if tp is int else float(t)
    except ValueError:
        raise ConfigError(f"{path}: {show(text)} is not {allowed(tp)}") from None


# --------------------------------------------------------------------------- value helpers
# Values that both haskond and sensdug take from flags and config files.


def unix_time(text: str) -> float:
    """A ``--since`` value: Unix seconds, or an ISO 8601 date/time (UTC when it names no
    zone). Raises ValueError saying what is wrong (argparse shows it)."""
    try:
        value = float(text)
    except ValueError:
        try:
            when = datetime.datetime.fromisoformat(text)
        except ValueError:
            raise ValueError(f"not Unix seconds or an ISO 8601 time: {text!r}") from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=datetime.UTC)
        return when.timestamp()
    if not math.isfinite(value):
        raise ValueError(f"not a finite time: {text!r}")
    return value


def redact_uri(uri: str) -> str:
    """``uri`` (e.g. ``mongodb://user:pw@host``) with any password replaced by ``***``, for
    messages and logs."""
    return re.sub(r"(//[^/:@]*):[^/@]*@", r"\1:***@", uri)


def mongo_timeout_options(uri: str, timeout_s: float) -> dict[str, int]:
    """``pymongo.MongoClient`` keyword options bounding server selection and connecting by
    ``timeout_s``, except where ``uri`` sets that timeout itself (the URI wins)."""
    return {
        name: int(timeout_s * 1000)
        for name in ("serverSelectionTimeoutMS", "connectTimeoutMS")
        if name.lower() not in uri.lower()
    }
