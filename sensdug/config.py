"""Configuration of ``konsens serve`` and ``sensdug run`` from TOML text.

[P] pure: text in, frozen dataclasses out (``tomllib`` parses; no file I/O here, cli.py
reads the file). Precedence: command-line flags > the file > the defaults below. Unknown
keys and bad values raise :class:`~haskond.errors.ConfigError` naming the key path (e.g.
``konsens.max_connections``). The commented examples are systemd/konsens.toml and
systemd/sensdug.toml. (haskond will get its own parser, haskond/config.py, with the same
rules; when it lands, the shared parts can move there.)
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from haskond.errors import ConfigError
from sensdug.protocol import MAX_LINE_BYTES, Position

__all__ = [
    "KonsensConfig",
    "SensdugConfig",
    "parse_host_port",
    "parse_konsens_config",
    "parse_sensdug_config",
]


def parse_host_port(text: str, key: str = "address", any_port: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); ConfigError naming ``key``.
    ``any_port`` admits port 0 (bind: any free port)."""
    host, sep, port = text.rpartition(":")
    low = 0 if any_port else 1
    if not sep or not host or not port.isdigit() or not low <= int(port) < 65536:
        raise ConfigError(f"{key}: expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return host, int(port)


@dataclass(frozen=True, slots=True)
class KonsensConfig:
    """``konsens serve`` settings (units in the names; see systemd/konsens.toml)."""

    listen: str = "127.0.0.1:7447"
    mongo: str = "mongodb://127.0.0.1:27017"
    db: str = "rfkon"
    max_line_bytes: int = MAX_LINE_BYTES
    max_connections: int = 256
    line_timeout_s: float = 10.0  # a started line must end within this (slowloris)
    idle_timeout_s: float = 900.0  # a silent connection is closed after this
    flood_window: int = 64  # of the last this many replies ...
    flood_errors: int = 32  # ... this many errors cut the connection off
    max_pending: int = 20_000  # messages waiting for MongoDB; beyond: "busy"
    max_inflight_per_connection: int = 512  # unanswered lines read ahead per connection
    batch_max: int = 1000  # documents per insert_many
    writers: int = 2  # concurrent insert_many calls (worker threads)
    db_timeout_s: float = 5.0  # server selection / socket timeout of a write
    db_retry_s: float = 1.0  # while MongoDB is down: probe interval
    max_future_s: float = 300.0  # a node clock may run this far ahead
    tls_cert: str | None = None  # PEM certificate chain: TLS when set (with tls_key)
    tls_key: str | None = None
    tokens: Mapping[str, str] = field(default_factory=dict)  # node -> token; empty = no auth

    def __post_init__(self) -> None:
        parse_host_port(self.listen, "konsens.listen", any_port=True)
        for name in (
            "max_line_bytes", "max_connections", "flood_window", "flood_errors",
            "max_pending", "max_inflight_per_connection", "batch_max", "writers",
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ConfigError(f"konsens.{name}: must be >= 1, not {getattr(self, name)!r}")
        for name in ("line_timeout_s", "idle_timeout_s", "db_timeout_s", "db_retry_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"konsens.{name}: must be > 0 seconds, not {v!r}")
        if self.max_future_s < 0:
            raise ConfigError("konsens.max_future_s: must be >= 0")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("konsens.tls_cert / konsens.tls_key: give both or neither")
        if not self.db:
            raise ConfigError("konsens.db: must not be empty")


@dataclass(frozen=True, slots=True)
class SensdugConfig:
    """``sensdug run`` / ``sensdug survey`` settings (see systemd/sensdug.toml)."""

    konsens: str = "127.0.0.1:7447"
    node: str | None = None  # None: the host name (cli.py)
    iface: str = "wlan0"
    interval_s: float = 10.0
    state_dir: str = "/var/lib/sensdug"
    scan_mode: str = "trigger"  # "trigger" (needs CAP_NET_ADMIN) or "dump"
    max_age_ms: int | None = None  # drop BSS records older than this (dump mode)
    outbox_max_bytes: int = 100_000_000
    window: int = 64  # messages sent ahead of their acks
    backoff_s: float = 0.5  # first reconnect delay; doubles up to backoff_max_s
    backoff_max_s: float = 60.0
    connect_timeout_s: float = 10.0
    ack_timeout_s: float = 30.0
    token: str | None = None
    tls: bool = False
    tls_ca: str | None = None  # CA file to verify KONSENS; None: the system's
    tls_server_name: str | None = None  # None: the host of ``konsens``
    pos: Position | None = None  # a fixed node's known position

    def __post_init__(self) -> None:
        parse_host_port(self.konsens, "sensdug.konsens")
        for name in ("interval_s", "backoff_s", "backoff_max_s", "connect_timeout_s",
                     "ack_timeout_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"sensdug.{name}: must be > 0 seconds, not {v!r}")
        if self.scan_mode not in ("trigger", "dump"):
            raise ConfigError(f"sensdug.scan_mode: 'trigger' or 'dump', not {self.scan_mode!r}")
        if self.outbox_max_bytes < 65536:
            raise ConfigError("sensdug.outbox_max_bytes: must be >= 65536")
        if self.window < 1:
            raise ConfigError("sensdug.window: must be >= 1")
        if not self.iface or not self.state_dir:
            raise ConfigError("sensdug.iface / sensdug.state_dir: must not be empty")


_TYPES: dict[str, tuple[type, ...]] = {
    "str": (str,),
    "int": (int,),
    "float": (int, float),
    "bool": (bool,),
}


def _kind(annotation: str) -> str:
    base = annotation.replace(" | None", "")
    return {"str": "str", "int": "int", "float": "float", "bool": "bool"}.get(base, base)


def _coerce(value: Any, annotation: str, key: str) -> Any:
    optional = "| None" in annotation
    kind = _kind(annotation)
    if kind in _TYPES:
        ok = isinstance(value, _TYPES[kind]) and not (kind != "bool" and isinstance(value, bool))
        if not ok:
            raise ConfigError(
                f"{key}: expected {kind}{' (or absent)' if optional else ''}, "
                f"got {type(value).__name__} {value!r}"
            )
        return float(value) if kind == "float" else value
    raise ConfigError(f"{key}: unsupported key")  # pragma: no cover (tables handled apart)


def _scalars(cls: type, table: Mapping[str, Any], section: str, tables: set[str]) -> dict[str, Any]:
    known = {f.name: f.type for f in fields(cls)}
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{section}.{k}"
        if k in tables:
            continue
        if k not in known:
            raise ConfigError(f"{key}: unknown key")
        out[k] = _coerce(v, str(known[k]), key)
    return out


def _parse(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from err


def _only(doc: Mapping[str, Any], section: str) -> Mapping[str, Any]:
    extra = set(doc) - {section}
    if extra:
        raise ConfigError(f"{sorted(extra)[0]}: unknown section (expected [{section}])")
    table = doc.get(section, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{section}: must be a table")
    return table


def parse_konsens_config(
    text: str = "", overrides: Mapping[str, Any] | None = None, source: str = "config"
) -> KonsensConfig:
    """A :class:`KonsensConfig` from TOML text (section ``[konsens]``, sub-table
    ``[konsens.tokens]`` node = token), then ``overrides`` (flag values; None = not given)."""
    table = _only(_parse(text, source), "konsens")
    values = _scalars(KonsensConfig, table, "konsens", {"tokens"})
    if "tokens" in table:
        tokens = table["tokens"]
        if not isinstance(tokens, dict):
            raise ConfigError('konsens.tokens: must be a table of node = "token"')
        for node, tok in tokens.items():
            if not isinstance(tok, str) or not tok:
                raise ConfigError(f"konsens.tokens.{node}: must be a non-empty string")
        values["tokens"] = dict(tokens)
    cfg = KonsensConfig(**values)
    return _override(cfg, overrides, "konsens")


def parse_sensdug_config(
    text: str = "", overrides: Mapping[str, Any] | None = None, source: str = "config"
) -> SensdugConfig:
    """A :class:`SensdugConfig` from TOML text (section ``[sensdug]``, optional sub-table
    ``[sensdug.pos]`` with x, y, floor, map), then ``overrides``."""
    table = _only(_parse(text, source), "sensdug")
    values = _scalars(SensdugConfig, table, "sensdug", {"pos"})
    if "pos" in table:
        values["pos"] = _position(table["pos"], "sensdug.pos")
    cfg = SensdugConfig(**values)
    return _override(cfg, overrides, "sensdug")


def _position(p: Any, key: str) -> Position:
    if not isinstance(p, dict):
        raise ConfigError(f"{key}: must be a table with x, y, floor, map")
    extra = set(p) - {"x", "y", "floor", "map"}
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}: unknown key")
    try:
        x, y, floor, map_id = p["x"], p["y"], p.get("floor", 0), p.get("map", "default")
    except KeyError as err:
        raise ConfigError(f"{key}.{err.args[0]}: missing") from err
    for name, v in (("x", x), ("y", y)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{key}.{name}: must be a number (m)")
    if isinstance(floor, bool) or not isinstance(floor, int):
        raise ConfigError(f"{key}.floor: must be an integer")
    if not isinstance(map_id, str) or not map_id:
        raise ConfigError(f"{key}.map: must be a non-empty string")
    return Position(float(x), float(y), floor, map_id)


def _override(cfg: Any, overrides: Mapping[str, Any] | None, section: str) -> Any:
    if not overrides:
        return cfg
    known = {f.name for f in fields(cfg)}
    given = {k: v for k, v in overrides.items() if v is not None}
    for k in given:
        if k not in known:
            raise ConfigError(f"{section}.{k}: unknown key")
    return replace(cfg, **given)
