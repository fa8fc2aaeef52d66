"""The daemon's configuration: TOML text (+ environment + command-line overrides) -> Config.

[P] pure: :func:`parse_config` takes the file's text and an environment mapping; the caller
(``haskond.cli``) reads the file. This module is haskond's schema (sections, ranges,
whole-config checks); the mechanism is :mod:`haskond.configspec`, shared with sensdug.
Precedence, highest first: command-line overrides
(``overrides={"serial.port": ...}``), environment ``HASKOND_<SECTION>_<KEY>`` (e.g.
``HASKOND_MQTT_URL``), the TOML file, the documented defaults (``docs/config.md``). Unknown
sections or keys and bad values raise :class:`~haskond.errors.ConfigError` naming the key
path and what is allowed. Every key has a default except the radio map source
(``map.file`` or ``map.mongo_uri``), so ``haskond run --map FILE`` starts without a file.
"""

from __future__ import annotations

import functools
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from haskond.configspec import (
    FILE,
    Values,
    build_section,
    coerce,
    load_toml,
    merge_sources,
    show,
    source_label,
)
from haskond.errors import ConfigError
from haskond.konsenswire import NODE_ID
from haskond.odometry import DEFAULT_GEOMETRY, RobotGeometry

ENV_PREFIX = "HASKOND_"
_MQTT_URL = re.compile(r"(mqtts?)://(?:([^@/:]+)@)?(\[[0-9A-Fa-f:.]+\]|[^:/@\[\]]+)(?::(\d+))?/?")
_ROBOT_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")  # one MQTT topic level: no / + # or spaces
ALL_ROBOTS = "+"
"""The robot id of a listener of every robot (the MQTT single-level wildcard)."""


def check_robot_id(robot_id: str, key: str = "robot.id", *, allow_all: bool = False) -> str:
    """``robot_id`` if it is a robot id: 1-64 of ``A-Z a-z 0-9 _ . -`` (one MQTT topic level,
    ``rfkon/<id>/pose``), or :data:`ALL_ROBOTS` when ``allow_all`` (a listener). The one
    check of robot ids: the config's ``robot.id``, ``haskond listen --robot``, ``Topics.of``.
    Raises ConfigError naming ``key``."""
    if isinstance(robot_id, str) and (
        _ROBOT_ID.fullmatch(robot_id) or (allow_all and robot_id == ALL_ROBOTS)
    ):
        return robot_id
    everyone = f" or {ALL_ROBOTS!r} (every robot)" if allow_all else ""
    raise ConfigError(
        f"{key}: {show(robot_id)} must be 1-64 of A-Z a-z 0-9 _ . -{everyone} "
        "(it is an MQTT topic level)"
    )


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """``[robot]``: the id (the MQTT topic level) and the wheel geometry."""

    id: str = "robot1"
    ticks_per_rev: int = DEFAULT_GEOMETRY.ticks_per_rev
    wheel_radius_m: float = DEFAULT_GEOMETRY.wheel_radius_m
    wheel_base_m: float = DEFAULT_GEOMETRY.wheel_base_m
    max_wheel_speed_mps: float = DEFAULT_GEOMETRY.max_wheel_speed_mps

    @property
    def geometry(self) -> RobotGeometry:
        """The wheel geometry as the odometry takes it."""
        return RobotGeometry(
            self.ticks_per_rev, self.wheel_radius_m, self.wheel_base_m, self.max_wheel_speed_mps
        )


@dataclass(frozen=True, slots=True)
class SerialConfig:
    """``[serial]``: the DSK port (path or pyserial URL), 8N1."""

    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    silence_timeout_s: float = 3.0


@dataclass(frozen=True, slots=True)
class WifiConfig:
    """``[wifi]``: the scanned interface (``""``: no scanning) and how often."""

    iface: str = "wlan0"
    scan_interval_s: float = 2.0
    mode: Literal["trigger", "dump"] = "trigger"
    timeout_s: float = 15.0
    iw: str = "iw"
    max_scan_age_ms: int = 0  # 0: keep every record iw reports


@dataclass(frozen=True, slots=True)
class MapConfig:
    """``[map]``: the radio map source, a JSON file or KONSENS' MongoDB (exactly one)."""

    file: str = ""
    mongo_uri: str = ""
    mongo_db: str = "rfkon"
    floor: int | None = None
    map_id: str = ""
    min_samples: int = 1
    reload_retry_s: float = 10.0
    refresh_s: float = 0.0  # reload the source this often (as SIGHUP does); 0: only on SIGHUP


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """``[filter]``: particle count, seed, preset, the core's scan handling
    (``lag_compensation``, ``skip_stale``), and ``[filter.options]`` overrides."""

    particles: int = 1000
    seed: int = 0
    paper: bool = False
    publish: Literal["scan", "predict"] = "predict"
    lag_compensation: bool = True  # apply a scan at the time its readings were taken
    skip_stale: bool = True  # skip readings and scans already used (docs/replay.md)
    options: Mapping[str, Any] = field(default_factory=dict)

    def filter_options(self) -> dict[str, Any]:
        """Keyword options of ``ParticleFilter`` (``paper`` included)."""
        out = dict(self.options)
        if self.paper:
            out["paper"] = True
        return out


@dataclass(frozen=True, slots=True)
class MqttConfig:
    """``[mqtt]``: broker URL, security, rates and QoS."""

    url: str = "mqtt://127.0.0.1:1883"
    client_id: str = ""  # "" -> haskond-<robot id>
    qos: int = 0
    pose_rate_hz: float = 5.0
    odometry_poses: bool = True
    status_interval_s: float = 5.0
    keepalive_s: int = 30
    username: str = ""
    password_file: str = ""
    ca_file: str = ""
    cert_file: str = ""
    key_file: str = ""
    tls_insecure: bool = False
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 30.0
    particles: bool = False
    particles_rate_hz: float = 1.0
    particles_max: int = 200

    @property
    def endpoint(self) -> MqttEndpoint:
        """The parsed :attr:`url` (``username`` here wins over one in the URL)."""
        ep = parse_mqtt_url(self.url)
        if self.username:
            ep = MqttEndpoint(ep.tls, ep.host, ep.port, self.username)
        return ep


@dataclass(frozen=True, slots=True)
class StateConfig:
    """``[state]``: where the last pose is persisted, how often, how long it stays valid."""

    dir: str = "/var/lib/haskond"
    persist_interval_s: float = 5.0
    max_age_s: float = 600.0


@dataclass(frozen=True, slots=True)
class RecordConfig:
    """``[record]``: optional session log of the consumed events, rotated by size."""

    file: str = ""
    max_bytes: int = 64 * 1024 * 1024
    keep: int = 5


@dataclass(frozen=True, slots=True)
class LogConfig:
    """``[log]``: the log level."""

    level: Literal["debug", "info", "warning", "error"] = "info"


@dataclass(frozen=True, slots=True)
class KonsensConfig:
    """``[konsens]``: the robot contributes its own scans to KONSENS, tagged with its pose
    (``docs/daemon.md``, "Contributions"); off by default."""

    enabled: bool = False
    address: str = "127.0.0.1:7447"  # HOST:PORT
    token: str = ""
    token_file: str = ""  # first line: the token (wins over ``token``)
    tls: bool = False
    ca_file: str = ""  # "": the system's CAs
    server_name: str = ""  # "": the host of ``address``
    send: Literal["converged", "all"] = "converged"  # which scans go
    min_interval_s: float = 0.0  # at most one scan per this many seconds (0: every one)
    outbox_max_bytes: int = 20_000_000
    window: int = 32
    connect_timeout_s: float = 5.0
    ack_timeout_s: float = 10.0
    backoff_s: float = 0.5
    backoff_max_s: float = 60.0


@dataclass(frozen=True, slots=True)
class Config:
    """The whole configuration of ``haskond run``."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    wifi: WifiConfig = field(default_factory=WifiConfig)
    map: MapConfig = field(default_factory=MapConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    state: StateConfig = field(default_factory=StateConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    log: LogConfig = field(default_factory=LogConfig)
    konsens: KonsensConfig = field(default_factory=KonsensConfig)


@dataclass(frozen=True, slots=True)
class MqttEndpoint:
    """A parsed ``mqtt://[user@]host[:port]`` / ``mqtts://...`` URL."""

    tls: bool
    host: str
    port: int
    username: str = ""


_SECTIONS: dict[str, type] = {
    "robot": RobotConfig,
    "serial": SerialConfig,
    "wifi": WifiConfig,
    "map": MapConfig,
    "filter": FilterConfig,
    "mqtt": MqttConfig,
    "state": StateConfig,
    "record": RecordConfig,
    "log": LogConfig,
    "konsens": KonsensConfig,
}

RELOADABLE = frozenset(
    {
        "map.*",
        "mqtt.pose_rate_hz",
        "mqtt.odometry_poses",
        "mqtt.status_interval_s",
        "mqtt.particles",
        "mqtt.particles_rate_hz",
        "mqtt.particles_max",
        "state.persist_interval_s",
        "state.max_age_s",
        "log.level",
    }
)
"""Key paths SIGHUP applies without a restart (``map.*``: the whole map section)."""

# Lower bounds (inclusive unless noted) of numeric keys; a value outside fails.
_POSITIVE = {
    "robot.ticks_per_rev",
    "robot.wheel_radius_m",
    "robot.wheel_base_m",
    "robot.max_wheel_speed_mps",
    "serial.baud",
    "serial.silence_timeout_s",
    "wifi.timeout_s",
    "map.min_samples",
    "map.reload_retry_s",
    "filter.particles",
    "mqtt.pose_rate_hz",
    "mqtt.status_interval_s",
    "mqtt.keepalive_s",
    "mqtt.reconnect_min_s",
    "mqtt.reconnect_max_s",
    "mqtt.particles_rate_hz",
    "mqtt.particles_max",
    "state.persist_interval_s",
    "state.max_age_s",
    "record.max_bytes",
    "record.keep",
    "konsens.window",
    "konsens.connect_timeout_s",
    "konsens.ack_timeout_s",
    "konsens.backoff_s",
    "konsens.backoff_max_s",
}
_MIN = {
    "wifi.scan_interval_s": 0.1,
    "wifi.max_scan_age_ms": 0,
    "map.refresh_s": 0,
    "konsens.min_interval_s": 0,
    "konsens.outbox_max_bytes": 65536,
}
_MAX = {  # beyond these a value is a typo or an attack, and would fail deep inside at start
    "filter.particles": 1_000_000,
    "konsens.window": 4096,
    "mqtt.particles_max": 100_000,
    "record.keep": 1000,
    "serial.baud": 4_000_000,
}
MAX_DURATION_S = 30 * 86400.0
"""Every ``*_s`` key at most this (30 days): larger ones overflow the OS's timeouts."""
_CHOICES = {"mqtt.qos": (0, 1, 2)}
MAX_HOST_CHARS = 253  # a DNS name's limit (RFC 1035)


def parse_host_port(text: str, key: str = "address", any_port: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); ConfigError naming ``key``.
    ``any_port`` admits port 0 (bind: any free port)."""
    host, sep, port = text.rpartition(":")
    low = 0 if any_port else 1
    if not sep or not host or not port.isdigit() or not low <= int(port) < 65536:
        raise ConfigError(f"{key}: expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if len(host) > MAX_HOST_CHARS or not host.isprintable() or " " in host:
        raise ConfigError(f"{key}: {show(host)} is not a host name or address")
    return host, int(port)


def parse_mqtt_url(url: str, key: str = "mqtt.url") -> MqttEndpoint:
    """``mqtt://[user@]host[:port]`` (port 1883) or ``mqtts://...`` (port 8883).

    No password in the URL (use ``mqtt.password_file``): one would end up in logs and
    ``ps``. Raises ConfigError naming ``key``.
    """
    m = _MQTT_URL.fullmatch(url)
    if not m:
        if re.match(r"mqtts?://[^@/]*:[^@/]*@", url):
            raise ConfigError(f"{key}: no password in the URL; use mqtt.password_file")
        raise ConfigError(
            f"{key}: {url!r} is not mqtt://[user@]host[:port] or mqtts://[user@]host[:port]"
        )
    scheme, user, host, port_text = m.groups()
    tls = scheme == "mqtts"
    port = int(port_text) if port_text else (8883 if tls else 1883)
    if not 0 < port < 65536:
        raise ConfigError(f"{key}: port {port} is not in 1..65535")
    return MqttEndpoint(tls, host.strip("[]"), port, user or "")


def _check_range(path: str, value: Any) -> None:
    if path in _POSITIVE and not value > 0:
        raise ConfigError(f"{path}: {show(value)} must be > 0")
    if path in _MIN and value < _MIN[path]:
        raise ConfigError(f"{path}: {show(value)} must be >= {_MIN[path]}")
    if path in _MAX and value > _MAX[path]:
        raise ConfigError(f"{path}: {show(value)} must be <= {_MAX[path]}")
    if path.endswith("_s") and isinstance(value, int | float) and value > MAX_DURATION_S:
        raise ConfigError(f"{path}: {show(value)} must be <= {MAX_DURATION_S:.0f} (30 days)")
    if path in _CHOICES and value not in _CHOICES[path]:
        allowed = ", ".join(map(str, _CHOICES[path]))
        raise ConfigError(f"{path}: {show(value)} is not one of {allowed}")


# Ranges of [filter.options] (what makes sense for the filter: docs/filter.md); an option
# outside fails at start-up instead of giving a filter that silently misbehaves.
_OPTION_POSITIVE = frozenset(
    [
        "nu",
        "sigma_dbm",
        "sigma_min_dbm",
        "sigma_max_dbm",
        "detect_width_db",
        "k_eff",
        "gp_length_factor",
        "gp_sigma_db",
        "cells_per_spacing",
        "min_cell_m",
        "max_probes",
        "max_cells",
        "cluster_cell_m",
        "cov_spread_factor",
        "cov_still_scans",
        "converged_radius_m",
        "converged_radius_spacings",
        "temper",
        "recovery_gap_floor",
        "recovery_learn_z",
        "recovery_drop_z",
        "recovery_clip_z",
    ]
)
_OPTION_NON_NEGATIVE = frozenset(
    [
        "resample_threshold",
        "roughen_m",
        "roughen_rad",
        "jitter_m",
        "cov_map_factor",
        "gp_nugget",
        "recovery_prior_scans",
        "detect_prior_scans",
        "converged_heading_after_m",
        "cov_jump_factor",
        "cov_jump_allow",
    ]
)
_OPTION_FRACTION = frozenset(  # 0 ... 1
    [
        "ess_floor",
        "recovery_max_fraction",
        "recovery_memory",
        "recovery_slow_rate",
        "detect_p_min",
        "converged_weight",
        "converged_support",
        "converged_heading_r",
        "thin_scan_fraction",
        "scan_lag_fraction",
    ]
)
_OPTION_BELOW_ONE = frozenset(["cov_jump_memory"])  # 0 ... 1, 1 excluded (a memory that decays)


def _check_option_range(path: str, key: str, value: Any) -> None:
    if key == "alpha":
        if not all(a >= 0 for a in value):
            raise ConfigError(f"{path}: {show(value)}: every value must be >= 0")
        return
    if not isinstance(value, int | float) or isinstance(value, bool):
        return
    if key in _OPTION_POSITIVE and not value > 0:
        raise ConfigError(f"{path}: {show(value)} must be > 0")
    if key in _OPTION_NON_NEGATIVE and not value >= 0:
        raise ConfigError(f"{path}: {show(value)} must be >= 0")
    if key in _OPTION_FRACTION and not 0 <= value <= 1:
        raise ConfigError(f"{path}: {show(value)} must be in 0 ... 1")
    if key in _OPTION_BELOW_ONE and not 0 <= value < 1:
        raise ConfigError(f"{path}: {show(value)} must be >= 0 and < 1")


@functools.cache
def _option_types() -> dict[str, Any]:
    """Field -> annotation of FilterOptions and MeasurementOptions. Imported here, not at
    the top: sensdug uses this module and need not load numpy for it."""
    from haskond.filter import FilterOptions
    from haskond.measurement import MeasurementOptions

    return {**typing.get_type_hints(FilterOptions), **typing.get_type_hints(MeasurementOptions)}


def _filter_options(table: Any, path: str = "filter.options") -> dict[str, Any]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{path}: must be a table")
    out: dict[str, Any] = {}
    for key, value in table.items():
        key_path = f"{path}.{key}"
        tp = _option_types().get(key)
        if tp is None:
            raise ConfigError(
                f"{key_path}: unknown option; allowed: {', '.join(sorted(_option_types()))}"
            )
        if key == "temper" and value == "auto":
            out[key] = value
            continue
        if key == "temper":
            tp = float
        out[key] = coerce(key_path, tp, value, from_text=False)
        _check_option_range(key_path, key, out[key])
    low, high = out.get("sigma_min_dbm"), out.get("sigma_max_dbm")
    if low is not None and high is not None and low > high:
        raise ConfigError(f"{path}: sigma_min_dbm {low} must be <= sigma_max_dbm {high}")
    return out


def parse_config(
    text: str = "",
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    name: str = "<config>",
) -> Config:
    """The :class:`Config` of TOML ``text``, ``HASKOND_*`` variables of ``env``, and
    ``overrides`` (``{"section.key": value}``, from command-line flags; ``None`` values
    are ignored). Raises ConfigError naming ``name`` (the file) and the key path."""
    merged = merge_sources(
        load_toml(text, name),
        _SECTIONS,
        name=name,
        env=env,
        env_prefix=ENV_PREFIX,
        overrides=overrides,
    )
    tables = {"filter": {"options": _filter_options}}
    parts: dict[str, Any] = {}
    for sec, cls in _SECTIONS.items():
        parts[sec] = build_section(
            cls, sec, merged.get(sec, {}), tables=tables.get(sec), check=_check_range, name=name
        )
    cfg = Config(**parts)
    _check_whole(cfg, name, merged)
    return cfg


def _blame(merged: Values, path: str, name: str) -> str:
    """Where the value of ``path`` came from: the file ``name``, a variable, the command line."""
    sec, _, key = path.partition(".")
    return source_label(merged.get(sec, {}).get(key, (None, FILE))[1], name)


def _check_whole(cfg: Config, name: str, merged: Values) -> None:
    try:
        check_robot_id(cfg.robot.id)
    except ConfigError as err:
        raise ConfigError(f"{_blame(merged, 'robot.id', name)}: {err}") from None
    try:
        cfg.robot.geometry  # noqa: B018 - RobotGeometry validates itself
    except ConfigError as err:
        raise ConfigError(f"{name}: {err}") from None
    m = cfg.map
    if bool(m.file) == bool(m.mongo_uri):
        raise ConfigError(
            f"{name}: map: give exactly one radio map source: map.file (a JSON file, or "
            "--map FILE) or map.mongo_uri (KONSENS' MongoDB)"
        )
    try:
        parse_mqtt_url(cfg.mqtt.url)
    except ConfigError as err:
        raise ConfigError(f"{_blame(merged, 'mqtt.url', name)}: {err}") from None
    mq = cfg.mqtt
    if mq.reconnect_max_s < mq.reconnect_min_s:
        raise ConfigError(f"{name}: mqtt.reconnect_max_s must be >= mqtt.reconnect_min_s")
    if (mq.cert_file == "") != (mq.key_file == ""):
        raise ConfigError(f"{name}: mqtt.cert_file and mqtt.key_file go together")
    k = cfg.konsens
    if k.enabled:
        try:
            parse_host_port(k.address, "konsens.address")
        except ConfigError as err:
            raise ConfigError(f"{_blame(merged, 'konsens.address', name)}: {err}") from None
        if not NODE_ID.fullmatch(cfg.robot.id):
            raise ConfigError(
                f"{_blame(merged, 'robot.id', name)}: robot.id {show(cfg.robot.id)} is not a "
                "KONSENS node id ([A-Za-z0-9][A-Za-z0-9._:@-]*), needed with konsens.enabled"
            )
    if k.backoff_max_s < k.backoff_s:
        raise ConfigError(f"{name}: konsens.backoff_max_s must be >= konsens.backoff_s")
    if cfg.wifi.iface and any(c.isspace() for c in cfg.wifi.iface):
        where = _blame(merged, "wifi.iface", name)
        raise ConfigError(f"{where}: wifi.iface: {show(cfg.wifi.iface)} has whitespace")


def changed_keys(old: Config, new: Config) -> tuple[list[str], list[str]]:
    """Key paths that differ: ``(reloadable, needing a restart)`` (see :data:`RELOADABLE`)."""
    reload: list[str] = []
    restart: list[str] = []
    for sec in _SECTIONS:
        a, b = getattr(old, sec), getattr(new, sec)
        for f in fields(a):
            if getattr(a, f.name) == getattr(b, f.name):
                continue
            path = f"{sec}.{f.name}"
            (reload if path in RELOADABLE or f"{sec}.*" in RELOADABLE else restart).append(path)
    return reload, restart


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The effective configuration as plain data (for ``haskond config check --show``)."""
    out: dict[str, dict[str, Any]] = {}
    for sec in _SECTIONS:
        part = getattr(cfg, sec)
        out[sec] = {}
        for f in fields(part):
            v = getattr(part, f.name)
            out[sec][f.name] = dict(v) if isinstance(v, Mapping) else v
    return out
