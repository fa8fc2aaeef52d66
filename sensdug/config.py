"""Configuration of ``konsens serve`` and ``sensdug run`` from TOML text.

[P] pure: text in, frozen dataclasses out (no file I/O here, cli.py reads the file). Only
the schemas live here; parsing, type checks, precedence and error messages are haskond's
one config mechanism, :mod:`haskond.configspec`. Precedence: command-line flags > the file
> the defaults below (no environment variables). Unknown keys and bad values raise
:class:`~haskond.errors.ConfigError` naming the key path and what is allowed (e.g.
``konsens.max_connections``). The commented examples are systemd/konsens.toml and
systemd/sensdug.toml.
"""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from haskond.config import parse_host_port
from haskond.configspec import TableParser, build_section, load_toml, merge_sources
from haskond.errors import ConfigError
from sensdug.protocol import MAX_LINE_BYTES, Position

MAX_LINE_LIMIT = 4 * 2**20  # the largest max_line_bytes: its document stays far below 16 MB

__all__ = [
    "KonsensConfig",
    "SensdugConfig",
    "parse_host_port",
    "parse_konsens_config",
    "parse_sensdug_config",
]


DEFAULT_NETWORK_HOLDOFF_S = 1.0
"""``holdoff_s`` when absent and KONSENS listens on the network."""


def _is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: assume the network


@dataclass(frozen=True, slots=True)
class KonsensConfig:
    """``konsens serve`` settings (units in the names; see systemd/konsens.toml)."""

    listen: str = "127.0.0.1:7447"
    mongo: str = "mongodb://127.0.0.1:27017"
    db: str = "rfkon"
    max_line_bytes: int = MAX_LINE_BYTES  # at most MAX_LINE_LIMIT (BSON holds 16 MB)
    max_connections: int = 256  # counted from accept, TLS handshakes included
    max_handshakes: int = 32  # TLS handshakes in progress at once; beyond: closed
    auth_grace_s: float = 10.0  # from accept to the first valid (authorized) message
    line_timeout_s: float = 10.0  # a started line must end within this (slowloris)
    idle_timeout_s: float = 900.0  # no non-blank line for this long: closed
    flood_window: int = 64  # of the last this many replies ...
    flood_errors: int = 32  # ... this many errors cut the connection off
    holdoff_s: float | None = None  # > 0: an address cut off for abuse is refused at accept
    # this long, doubling per repeat up to holdoff_max_s; 0: off; absent: 1 s when `listen`
    # is on the network, off on loopback (where every local client is 127.0.0.1)
    holdoff_max_s: float = 60.0
    holdoff_peers: int = 4096  # addresses held off or remembered at most (oldest forgotten)
    release_memory_s: float = 10.0  # after activity, freed heap goes back to the OS (0: off)
    max_pending: int = 20_000  # messages waiting for MongoDB; beyond: "busy"
    max_pending_bytes: int = 64 * 2**20  # their estimated memory; beyond: "busy"
    max_inflight_per_connection: int = 64  # unanswered lines read ahead (sensdug window)
    batch_max: int = 1000  # documents per insert_many
    writers: int = 2  # concurrent insert_many calls (worker threads)
    db_timeout_s: float = 5.0  # server selection / socket timeout of a write
    db_retry_s: float = 1.0  # while MongoDB is down: probe interval
    max_future_s: float = 300.0  # a scan further ahead of our clock is flagged (stored)
    tls_cert: str | None = None  # PEM certificate chain: TLS when set (with tls_key)
    tls_key: str | None = None
    tokens: Mapping[str, str] = field(default_factory=dict)  # node -> token; empty = no auth

    @property
    def first_holdoff_s(self) -> float:
        """The hold-off in effect, s: ``holdoff_s``, or when absent 1 s on a network
        ``listen`` and 0 (off) on a loopback one."""
        if self.holdoff_s is not None:
            return self.holdoff_s
        host, _ = parse_host_port(self.listen, "konsens.listen", any_port=True)
        return 0.0 if _is_loopback(host) else DEFAULT_NETWORK_HOLDOFF_S

    def __post_init__(self) -> None:
        parse_host_port(self.listen, "konsens.listen", any_port=True)
        for name in (
            "max_line_bytes", "max_connections", "flood_window", "flood_errors",
            "max_pending", "max_inflight_per_connection", "batch_max", "writers",
            "max_handshakes", "max_pending_bytes", "holdoff_peers",
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ConfigError(f"konsens.{name}: must be >= 1, not {getattr(self, name)!r}")
        if self.max_line_bytes > MAX_LINE_LIMIT:
            raise ConfigError(
                f"konsens.max_line_bytes: at most {MAX_LINE_LIMIT} (a MongoDB document holds"
                f" 16 MB), not {self.max_line_bytes}"
            )
        for name in ("line_timeout_s", "idle_timeout_s", "db_timeout_s", "db_retry_s",
                     "auth_grace_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"konsens.{name}: must be > 0 seconds, not {v!r}")
        if self.holdoff_s is not None and not (
            math.isfinite(self.holdoff_s) and self.holdoff_s >= 0
        ):
            raise ConfigError(f"konsens.holdoff_s: must be >= 0 seconds, not {self.holdoff_s!r}")
        first = self.first_holdoff_s
        if not (math.isfinite(self.holdoff_max_s) and self.holdoff_max_s >= first):
            raise ConfigError(
                f"konsens.holdoff_max_s: must be >= holdoff_s ({first}), not {self.holdoff_max_s!r}"
            )
        if not (math.isfinite(self.release_memory_s) and self.release_memory_s >= 0):
            raise ConfigError(
                f"konsens.release_memory_s: must be >= 0 seconds, not {self.release_memory_s!r}"
            )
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


def _parse(
    cls: type,
    section: str,
    text: str,
    overrides: Mapping[str, Any] | None,
    source: str,
    tables: Mapping[str, TableParser],
) -> Any:
    """One section ``[section]`` of TOML ``text`` with flag ``overrides`` (bare keys; None =
    not given), through haskond's config mechanism (:mod:`haskond.configspec`)."""
    merged = merge_sources(
        load_toml(text, source),
        (section,),
        name=source,
        overrides={f"{section}.{k}": v for k, v in (overrides or {}).items()},
    )
    try:
        return build_section(cls, section, merged.get(section, {}), tables=tables)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None


def _tokens(tokens: Any, key: str) -> dict[str, str]:
    if not isinstance(tokens, dict):
        raise ConfigError(f'{key}: must be a table of node = "token"')
    for node, tok in tokens.items():
        if not isinstance(tok, str) or not tok:
            raise ConfigError(f"{key}.{node}: must be a non-empty string")
    return dict(tokens)


def parse_konsens_config(
    text: str = "", overrides: Mapping[str, Any] | None = None, source: str = "config"
) -> KonsensConfig:
    """A :class:`KonsensConfig` from TOML text (section ``[konsens]``, sub-table
    ``[konsens.tokens]`` node = token), then ``overrides`` (flag values; None = not given)."""
    cfg: KonsensConfig = _parse(
        KonsensConfig, "konsens", text, overrides, source, {"tokens": _tokens}
    )
    return cfg


def parse_sensdug_config(
    text: str = "", overrides: Mapping[str, Any] | None = None, source: str = "config"
) -> SensdugConfig:
    """A :class:`SensdugConfig` from TOML text (section ``[sensdug]``, optional sub-table
    ``[sensdug.pos]`` with x, y, floor, map), then ``overrides``."""
    cfg: SensdugConfig = _parse(
        SensdugConfig, "sensdug", text, overrides, source, {"pos": _position}
    )
    return cfg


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
