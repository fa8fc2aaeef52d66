"""What ``haskond run`` would fail on at start-up, checked without starting it.

[IO] reads the filesystem: :func:`check_resources` takes a :class:`~haskond.config.Config`
that :func:`~haskond.config.parse_config` (pure: syntax, types, ranges) accepted and checks
what only the machine can tell: the radio map file exists, is readable and is a valid map;
the MQTT password, CA, certificate and key files are readable; the directory of the record
file and the state directory are writable (or can be created). ``haskond config check``
runs it after parsing; the daemon may call it before it opens anything.
"""

from __future__ import annotations

import os
from pathlib import Path

from haskond.config import Config
from haskond.errors import ConfigError, RadioMapError


def _readable(key: str, path: str) -> None:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{key}: {path} does not exist")
    if p.is_dir():
        raise ConfigError(f"{key}: {path} is a directory, not a file")
    try:
        with p.open("rb"):
            pass
    except OSError as err:
        raise ConfigError(f"{key}: {path} cannot be read: {err.strerror or err}") from None


def _writable_dir(key: str, directory: Path, what: str) -> None:
    """``directory`` is a writable directory, or the nearest existing parent is (so the
    daemon can create it)."""
    probe = directory
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{key}: {what} {directory}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        made = "" if probe == directory else f" (to create {directory})"
        raise ConfigError(f"{key}: {what} {probe} is not writable{made}")


def check_resources(cfg: Config) -> None:
    """Raise ConfigError (naming the key and the path) for the first file or directory of
    ``cfg`` that ``haskond run`` could not use; return None when all are usable. Checks the
    map file (loads it: a malformed map fails here too), ``mqtt.password_file``,
    ``ca_file``, ``cert_file``, ``key_file``, with contributions ``konsens.token_file`` and
    ``konsens.ca_file``, ``record.file``'s directory and ``state.dir``.
    Not checked: the serial port and the broker (the daemon waits for both), MongoDB."""
    if cfg.map.file:
        _readable("map.file", cfg.map.file)
        from haskond.radiomap import RadioMap  # numpy: only when there is a map to check

        try:
            RadioMap.load(cfg.map.file)
        except (RadioMapError, UnicodeDecodeError) as err:
            raise ConfigError(f"map.file: {err}") from None
    mq = cfg.mqtt
    for key, path in (
        ("mqtt.password_file", mq.password_file),
        ("mqtt.ca_file", mq.ca_file),
        ("mqtt.cert_file", mq.cert_file),
        ("mqtt.key_file", mq.key_file),
        ("konsens.token_file", cfg.konsens.token_file if cfg.konsens.enabled else ""),
        ("konsens.ca_file", cfg.konsens.ca_file if cfg.konsens.enabled else ""),
    ):
        if path:
            _readable(key, path)
    if cfg.record.file:
        record = Path(cfg.record.file)
        if record.is_dir():
            raise ConfigError(f"record.file: {record} is a directory, not a file")
        parent = record.parent
        if not parent.is_dir():
            raise ConfigError(f"record.file: the directory {parent} does not exist")
        _writable_dir("record.file", parent, "the directory")
    _writable_dir("state.dir", Path(cfg.state.dir), "the state directory")
