"""The one exception tree of haskond. Each I/O boundary translates its errors into these.

[P] pure.
"""


class HaskondError(Exception):
    """Base of every error haskond raises on purpose."""


class ConfigError(HaskondError, ValueError):
    """A configuration value or file is wrong; the message names the key path."""


class RadioMapError(HaskondError, ValueError):
    """A radio map is malformed or inconsistent; the message names the problem."""


class SessionLogError(HaskondError, ValueError):
    """A session log cannot be read (bad header, unknown version, corrupt record)."""


class DskLinkError(HaskondError, OSError):
    """The serial link to the DSK failed (open, read or configuration)."""


class ScanError(HaskondError):
    """A WiFi scan failed. Subclasses in :mod:`haskond.wifi` say why."""


class MapStoreError(HaskondError, OSError):
    """The radio-map store (KONSENS' MongoDB) is unreachable or a query on it failed."""
